"""SamplingRun (Alg. 2 bookkeeping) and euler_step against the reference."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import faster
from faster import reference as ref


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 50), st.integers(1, 12), st.floats(0.1, 1.5), st.integers(1, 9), st.data())
def test_run_matches_reference_step_by_step(h, n, alpha, dim, data):
    d = data.draw(st.integers(0, h - 1))
    s_exec = data.draw(st.one_of(st.none(), st.integers(1, h - d)))
    seed = data.draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    sched = faster.HorizonAwareSchedule(h, n, alpha=alpha)
    u = ref.hit_times(h, n, alpha, None, d)
    table = ref.timestep_table(u, n, d)
    dtaus = ref.dtau_table(table)
    fin = ref.finalize_steps(table, d)
    expected_steps = n if s_exec is None else ref.steps_to_finalize(fin, d, s_exec)

    run = faster.SamplingRun(sched, delay=d, horizon=s_exec)
    assert run.num_steps == expected_steps
    prefix = rng.standard_normal((d, dim)).astype(np.float32)
    x = rng.standard_normal((h, dim)).astype(np.float32)  # x[:d] is not the prefix: the step must write it
    x_ref = x.copy()
    dispatched = []
    while not run.done:
        j = run.next_step
        np.testing.assert_array_equal(run.tau(), table[j - 1])
        v = rng.standard_normal((h, dim)).astype(np.float32)
        new = run.step(x, v, prefix if d else None)
        x_ref = ref.euler_step(x_ref, v, dtaus[j - 1], prefix if d else None)
        np.testing.assert_array_equal(x, x_ref)
        np.testing.assert_array_equal(x[:d], prefix)  # every prefix row held, whatever x had there
        assert new == ref.newly_final(fin, j, d)
        dispatched += new
    assert sorted(set(dispatched)) == dispatched
    window = range(d, d + (s_exec or h - d))
    assert all(i in dispatched for i in window)
    with pytest.raises(faster.StateError):
        run.step(x, x.copy())


def test_batched_step_and_device_style_advance(rng):
    sched = faster.HorizonAwareSchedule(10, 5)
    run_a = faster.SamplingRun(sched, delay=2)
    run_b = faster.SamplingRun(sched, delay=2)
    x = rng.standard_normal((3, 10, 4)).astype(np.float32)
    prefix = rng.standard_normal((3, 2, 4)).astype(np.float32)
    x_dev = x.copy()
    while not run_a.done:
        v = rng.standard_normal(x.shape).astype(np.float32)
        dtau = run_b.dtau()
        new_a = run_a.step(x, v, prefix)
        x_dev = x_dev + v * dtau[None, :, None]
        x_dev[:, :2] = prefix
        assert run_b.advance() == new_a
    np.testing.assert_allclose(x, x_dev, rtol=1e-6, atol=1e-6)


def test_euler_step_function(rng):
    x = rng.standard_normal((6, 3)).astype(np.float32)
    v = rng.standard_normal((6, 3)).astype(np.float32)
    dtau = np.linspace(-0.1, -0.5, 6).astype(np.float32)  # no zero step: an unheld prefix row would move
    prefix = rng.standard_normal((2, 3)).astype(np.float32)  # and differs from x[:2]
    x0 = x.copy()
    expected = ref.euler_step(x, v, dtau, prefix)
    faster.euler_step(x, v, dtau, prefix)
    np.testing.assert_array_equal(x, expected)
    np.testing.assert_array_equal(x[:2], prefix)  # both prefix rows held
    np.testing.assert_array_equal(x[2:], (x0[2:] + v[2:] * dtau[2:, None]).astype(np.float32))  # eq. 3 beyond


def test_first_action_after_one_velocity_call():
    sched = faster.HorizonAwareSchedule(50, 10)
    run = faster.SamplingRun(sched, delay=3, horizon=4)
    x = np.zeros((50, 2), np.float32)
    assert run.step(x, np.ones_like(x)) == [3]
    const = faster.SamplingRun(faster.ConstantSchedule(50, 10), delay=3, horizon=4)
    calls = 0
    while not const.done:
        calls += 1
        if const.step(x, np.ones_like(x)):
            break
    assert calls == 10
