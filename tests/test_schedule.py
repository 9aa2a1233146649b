"""The Rust schedule against the numpy reference (the spec), on random configurations."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import faster
from faster import reference as ref


@st.composite
def configs(draw):
    h = draw(st.integers(1, 64))
    n = draw(st.integers(1, 20))  # N = 1 (one-step policies) with the default u0 = (N-1)/N = 0 too
    alpha = draw(st.floats(0.05, 2.0))
    u0 = draw(st.one_of(st.none(), st.floats(0.01, 0.99)))
    d = draw(st.integers(0, h - 1))
    return h, n, alpha, u0, d


@settings(max_examples=200, deadline=None)
@given(configs())
def test_has_matches_reference(cfg):
    h, n, alpha, u0, d = cfg
    s = faster.HorizonAwareSchedule(h, n, alpha=alpha, u0=u0)
    u = ref.hit_times(h, n, alpha, u0, d)
    np.testing.assert_allclose(s.hit_times(d), u, rtol=1e-12, atol=1e-15)
    table = ref.timestep_table(u, n, d)
    got = s.timestep_table(d)
    assert got.dtype == np.float32 and got.shape == (n + 1, h)
    np.testing.assert_allclose(got, table, rtol=1e-6, atol=1e-7)
    f = ref.finalize_steps(table, d)
    np.testing.assert_array_equal(s.finalize_steps(d), f)
    for sh in {1, h - d, max(1, (h - d) // 2)}:
        assert s.steps_to_finalize(d, sh) == ref.steps_to_finalize(f, d, sh)
    for rho in (0.0, 0.25, 0.5, 1.0, (n - 1) / n):
        np.testing.assert_allclose(s.local_timesteps(rho, d), ref.local_timesteps(u, rho, d), rtol=1e-6, atol=1e-7)


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 64), st.integers(1, 20), st.data())
def test_constant_matches_reference(h, n, data):
    d = data.draw(st.integers(0, h - 1))
    s = faster.ConstantSchedule(h, n)
    u = ref.hit_times(h, n, delay=d, constant=True)
    table = ref.timestep_table(u, n, d)
    np.testing.assert_array_equal(s.timestep_table(d), table)
    np.testing.assert_array_equal(s.finalize_steps(d), ref.finalize_steps(table, d))
    assert set(s.finalize_steps(d)[d:]) == {n}


@settings(max_examples=100, deadline=None)
@given(configs(), st.integers(1, 12), st.integers(0, 2**32 - 1))
def test_training_timesteps_match_reference(cfg, b, seed):
    h, n, alpha, u0, _ = cfg
    rng = np.random.default_rng(seed)
    rho = rng.uniform(0, 1, b)
    delay = rng.integers(0, h, b)
    use_has = rng.uniform(size=b) < 0.5
    s = faster.HorizonAwareSchedule(h, n, alpha=alpha, u0=u0)
    tau, mask = s.training_timesteps(rho, delay, use_has)
    assert tau.dtype == np.float32 and tau.shape == (b, h)
    assert mask.dtype == np.bool_ and mask.shape == (b, h)
    rtau, rmask = ref.training_timesteps(lambda d: ref.hit_times(h, n, alpha, u0, d), rho, delay, use_has, h)
    np.testing.assert_allclose(tau, rtau, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(mask, rmask)


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 64), st.floats(0.05, 2.0), st.floats(1e-9, 0.999), st.data())
def test_one_step_schedule_finalizes_every_action_after_its_step(h, alpha, u0, data):
    """N = 1: u0 = (N - 1) / N = 0, every hit time 0, every action final after step 1 (eq. supp2-4),
    and the same table and hit steps as any u0 -> 0 of the general formula."""
    d = data.draw(st.integers(0, h - 1))
    s = faster.HorizonAwareSchedule(h, 1, alpha=alpha)
    assert s.u0 == 0.0 and s.steps == 1
    u = s.hit_times(d)
    np.testing.assert_array_equal(u[:d], 1.0)
    np.testing.assert_array_equal(u[d:], 0.0)
    np.testing.assert_array_equal(u, ref.hit_times(h, 1, alpha, None, d))
    table = s.timestep_table(d)
    expected = np.zeros((2, h), np.float32)
    expected[0, d:] = 1.0  # tau^1: noise beyond the prefix; tau^2: all final
    np.testing.assert_array_equal(table, expected)
    np.testing.assert_array_equal(s.finalize_steps(d), np.where(np.arange(h) < d, 0, 1))
    assert s.steps_to_finalize(d, h - d) == 1
    np.testing.assert_array_equal(table, faster.ConstantSchedule(h, 1).timestep_table(d))
    near = faster.HorizonAwareSchedule(h, 1, alpha=alpha, u0=u0)
    np.testing.assert_array_equal(near.timestep_table(d), table)
    np.testing.assert_array_equal(near.finalize_steps(d), s.finalize_steps(d))
    assert (near.hit_times(d)[d:] <= u0).all()
    run = faster.SamplingRun(s, delay=d, horizon=h - d)
    assert run.num_steps == 1
    x = np.ones((h, 2), np.float32)
    assert run.step(x, np.ones_like(x), np.zeros((d, 2), np.float32) if d else None) == list(range(d, h))
    assert run.done
    np.testing.assert_array_equal(x[d:], 0.0)  # x - v * 1: the whole step in one go


def test_paper_defaults():
    s = faster.HorizonAwareSchedule(50, 10)
    assert s.u0 == pytest.approx(0.9) and s.alpha == 0.6 and s.kind == "has"
    f = s.finalize_steps(0)
    assert f[0] == 1 and f[-1] == 10
    assert s.timestep_table().shape == (11, 50)
    assert faster.ConstantSchedule(50, 10).steps_to_finalize(0, 4) == 10
    assert s.steps_to_finalize(0, 4) < 10


def test_training_broadcasts_scalars_and_accepts_lists():
    s = faster.HorizonAwareSchedule(8, 10)
    tau, mask = s.training_timesteps([0.3, 0.7], 2, True)
    assert tau.shape == (2, 8)
    assert (tau[:, :2] == 0).all() and (~mask[:, :2]).all() and mask[:, 2:].all()
    c = faster.ConstantSchedule(8, 10)
    tau_c, _ = c.training_timesteps([0.3], [1], [True])
    np.testing.assert_array_equal(tau_c[0, 1:], np.float32(0.3))


def test_torch_cpu_tensors_are_accepted():
    torch = pytest.importorskip("torch")
    s = faster.HorizonAwareSchedule(8, 10)
    tau, _ = s.training_timesteps(torch.tensor([0.2, 0.9]), torch.tensor([0, 3]), torch.tensor([True, False]))
    np.testing.assert_allclose(tau, s.training_timesteps([0.2, 0.9], [0, 3], [True, False])[0])


# ------------------------------------------------------------------ hit times from deadlines
def _steps_by_search(i, s, n, dt, t_vlm, t_ae, margin):
    """The Euler steps index i can take and still be final by its due tick (and by the next
    request, s ticks on), found by trying each count in turn: the spec, by another route than
    the core's floor."""
    due = min(i, s) * dt
    return max([0] + [j for j in range(1, n + 1) if t_vlm + j * t_ae + margin <= due + 1e-12])


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_deadline_steps_are_the_most_each_due_tick_allows_and_never_fewer_than_has(data):
    h = data.draw(st.integers(2, 40))
    n = data.draw(st.integers(1, 16))
    d = data.draw(st.integers(0, h - 2))
    s = data.draw(st.integers(1, h - d))
    dt = data.draw(st.sampled_from([1 / 30, 1 / 50, 0.1]))
    t_vlm, t_ae, margin = (data.draw(st.floats(lo, hi)) for lo, hi in ((0, 0.4), (0.001, 0.05), (0, 0.01)))
    sched = faster.DeadlineSchedule(
        h, n, 0.6, None, dt_ctrl=dt, t_vlm=t_vlm, t_ae=t_ae, margin=margin, execution_horizon=s
    )
    has = faster.HorizonAwareSchedule(h, n, 0.6)
    k_has = ref.finalize_steps(ref.timestep_table(ref.hit_times(h, n, 0.6, None, d), n, d), d)
    want = [0] * d + [max(int(k_has[i]), _steps_by_search(i, s, n, dt, t_vlm, t_ae, margin)) for i in range(d, h)]
    got = sched.finalize_steps(d)
    # a count found by search and one by the floor may differ where a step ends exactly on a tick
    close = [abs(t_vlm + want[i] * t_ae + margin - min(i, s) * dt) < 1e-9 for i in range(h)]
    assert all(g == w or c for g, w, c in zip(got, want, close)), (list(got), want)
    u = sched.hit_times(d)
    assert all(u[i] >= u[i + 1] for i in range(d, h - 1))  # hit times fall with the index
    np.testing.assert_array_equal(ref.finalize_steps(ref.timestep_table(u, n, d), d), got)  # table agrees
    assert sched.steps_to_finalize(d, s) == max(got[d : d + s])
    assert all(g >= k for g, k in zip(got[d:], has.finalize_steps(d)[d:]))


def test_deadline_schedule_worked_example_and_its_limits():
    # pi0.5 on an RTX 4060 as the profile has it (t_VLM 224.45 ms, t_AE 14.15 ms), FASTER's d = 8,
    # s = 10, N = 10, a 2 ms margin: index 8 is due at 266.7 ms, (266.7 - 226.45) / 14.15 = 2.8 ->
    # 2 steps (HAS: 1); index 9 at 300 ms -> 5 (HAS: 3); from index 10 on the next request at
    # s = 10 ticks caps them: (333.3 - 226.45) / 14.15 = 7.6 -> 7
    timing = dict(dt_ctrl=1 / 30, t_vlm=0.22445, t_ae=0.01415, margin=0.002, execution_horizon=10)
    sched = faster.DeadlineSchedule(30, 10, **timing)
    f = sched.finalize_steps(8)
    assert list(f[8:18]) == [2, 5, 7, 7, 7, 7, 7, 7, 7, 7]
    assert list(faster.HorizonAwareSchedule(30, 10).finalize_steps(8)[8:10]) == [1, 3]
    assert sched.kind == "deadline" and sched.timing == timing and sched.alpha == 0.6 and sched.u0 == 0.9
    assert "DeadlineSchedule(horizon=30" in repr(sched)
    # no slack: HAS exactly; unlimited slack: the constant schedule (from d = 1 on)
    none = faster.DeadlineSchedule(30, 10, **{**timing, "t_vlm": 5.0})
    np.testing.assert_array_equal(none.timestep_table(8), faster.HorizonAwareSchedule(30, 10).timestep_table(8))
    free = faster.DeadlineSchedule(30, 10, **{**timing, "t_ae": 0.0, "t_vlm": 0.0, "margin": 0.0})
    np.testing.assert_array_equal(free.timestep_table(1), faster.ConstantSchedule(30, 10).timestep_table(1))
    # training rows with the flag take the deadline table
    tau, mask = sched.training_timesteps([0.5], [8], [True])
    np.testing.assert_array_equal(tau[0], sched.local_timesteps(0.5, 8))
    for bad in ({"dt_ctrl": 0.0}, {"t_ae": -1.0}, {"margin": float("nan")}, {"execution_horizon": 0}):
        with pytest.raises(faster.InvalidArgumentError):
            faster.DeadlineSchedule(30, 10, **{**timing, **bad})
    with pytest.raises(faster.InvalidArgumentError, match="takes no timing"):
        faster.Schedule("has", 30, 10, t_vlm=0.1)
    with pytest.raises(faster.InvalidArgumentError, match="needs dt_ctrl"):
        faster.Schedule("deadline", 30, 10, t_vlm=0.1)


# Worked by hand from the paper's eq. supp2 (hit times), eq. supp4 (local timesteps) and the
# finalization rule (index i is final after step N - floor(N u_i)), not from faster.reference:
# (H, N, d, alpha, u0, hit times, finalize steps, {s: early-stop steps}, (j, tau at rho^j))
HAND = [
    # span H - 1 - d = 4, alpha = 1: u_i = (1 - i / 4) * 3/4; N u = 3, 2.25, 1.5, 0.75, 0
    (
        5,
        4,
        0,
        1.0,
        None,
        [0.75, 0.5625, 0.375, 0.1875, 0.0],
        [1, 2, 3, 4, 4],
        {1: 1, 2: 2, 3: 3, 5: 4},
        # rho^2 = 3/4: (3/4 - u) / (1 - u) = 0, 3/7, 3/5, 9/13, 3/4
        (2, [0.0, 3 / 7, 0.6, 9 / 13, 0.75]),
    ),
    # span 3, alpha = 2, u0 = 9/10: u = 0.9, (8/9) 0.9, (5/9) 0.9, 0 = 0.9, 0.8, 0.5, 0; N u = 9, 8, 5, 0
    (
        6,
        10,
        2,
        2.0,
        None,
        [1.0, 1.0, 0.9, 0.8, 0.5, 0.0],
        [0, 0, 1, 2, 5, 10],
        {1: 1, 2: 2, 3: 5, 4: 10},
        # rho^3 = 8/10: prefix 0; 0.8 <= 0.9 and 0.8 <= 0.8 are final; (0.8 - 0.5) / 0.5 = 0.6; 0.8
        (3, [0.0, 0.0, 0.0, 0.0, 0.6, 0.8]),
    ),
    # span 3, alpha = 1/2: u = 0.75, 0.75 (1 - sqrt(1/3)), 0.75 (1 - sqrt(2/3)), 0; N u = 3, 1.27, 0.55, 0
    (
        5,
        4,
        1,
        0.5,
        None,
        [1.0, 0.75, 0.75 * (1 - 3**-0.5), 0.75 * (1 - (2 / 3) ** 0.5), 0.0],
        [0, 1, 3, 4, 4],
        {1: 1, 2: 3, 4: 4},
        # rho^2 = 3/4: index 1 is final; (0.75 - u) / (1 - u) for the others
        (
            2,
            [
                0.0,
                0.0,
                (0.75 - 0.75 * (1 - 3**-0.5)) / (1 - 0.75 * (1 - 3**-0.5)),
                (0.75 - 0.75 * (1 - (2 / 3) ** 0.5)) / (1 - 0.75 * (1 - (2 / 3) ** 0.5)),
                0.75,
            ],
        ),
    ),
]


@pytest.mark.parametrize("case", HAND, ids=[f"H{c[0]}-N{c[1]}-d{c[2]}-a{c[3]}" for c in HAND])
def test_has_against_hand_worked_values(case):
    h, n, d, alpha, u0, hits, steps, early, (j, tau) = case
    s = faster.HorizonAwareSchedule(h, n, alpha=alpha, u0=u0)
    np.testing.assert_allclose(s.hit_times(d), hits, rtol=0, atol=1e-12)
    assert list(s.finalize_steps(d)) == steps
    for horizon, k in early.items():
        assert s.steps_to_finalize(d, horizon) == k
    assert s.rho(j) == (n - j + 1) / n
    np.testing.assert_allclose(s.local_timesteps(s.rho(j), d), tau, rtol=0, atol=1e-6)
    np.testing.assert_allclose(s.timestep_table(d)[j - 1], tau, rtol=0, atol=1e-6)  # row j - 1 is tau^j
    # the reference, too, with its defaults where d = 0 (delay 0)
    at_d = {"delay": d} if d else {}
    u = ref.hit_times(h, n, alpha, u0, **at_d)
    np.testing.assert_allclose(u, hits, rtol=0, atol=1e-12)
    table = ref.timestep_table(u, n, **at_d)
    finalize = ref.finalize_steps(table, **at_d)
    assert list(finalize) == steps
    assert {horizon: ref.steps_to_finalize(finalize, d, horizon) for horizon in early} == early
    np.testing.assert_allclose(table[j - 1], tau, rtol=0, atol=1e-6)
    for k in range(1, n + 1):  # step k hands out the indices its table row made final, in order
        assert ref.newly_final(finalize, k, **at_d) == [i for i in range(d, h) if steps[i] == k]


def test_the_reference_defaults_are_the_schedules():
    """The reference's defaults (alpha = 0.6, u0 = (N - 1) / N, delay 0) are those of the schedule."""
    s = faster.HorizonAwareSchedule(12, 10)
    np.testing.assert_allclose(ref.hit_times(12, 10), s.hit_times(), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(ref.timestep_table(ref.hit_times(12, 10), 10), s.timestep_table())


def test_a_gap_within_the_tolerance_counts_as_reached():
    """rho - u_i <= HIT_TOLERANCE gives tau exactly 0 (eq. supp4's max with a tolerance), in both."""
    s = faster.HorizonAwareSchedule(6, 4)
    assert s.hit_times()[-1] == 0.0
    for rho in (ref.HIT_TOLERANCE, 0.0):
        assert s.local_timesteps(rho)[-1] == 0.0 and ref.local_timesteps(np.zeros(1), rho)[0] == 0.0
    rho = 4 * ref.HIT_TOLERANCE  # beyond it: tau = rho / (1 - 0)
    assert s.local_timesteps(rho)[-1] == np.float32(rho) == ref.local_timesteps(np.zeros(1), rho)[0]
    for r in (1.0, 0.75, 0.5, 0.25, rho):  # the whole row, with the reference's default delay 0
        np.testing.assert_allclose(ref.local_timesteps(s.hit_times(), r), s.local_timesteps(r), rtol=0, atol=1e-7)
