"""StreamingSampler on an exact velocity field: what streams, when, and what never does."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import faster  # noqa: E402
from faster import ConstantSchedule, HorizonAwareSchedule, StreamingSampler  # noqa: E402
from faster.errors import DTypeError, InvalidArgumentError, NonFiniteError, ShapeError, StateError  # noqa: E402

H, D, N = 12, 3, 10


def exact_field(target: torch.Tensor, calls: list | None = None):
    """The exact flow to a point mass: v = (x - target) / tau (0 where tau = 0)."""

    def velocity(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        if calls is not None:
            calls.append(tau.clone())
        t = tau.unsqueeze(-1)
        return torch.where(t > 0, (x - target) / t.clamp_min(1e-12), torch.zeros_like(x))

    return velocity


def schedules():
    return [HorizonAwareSchedule(H, N), HorizonAwareSchedule(H, N, alpha=1.0), ConstantSchedule(H, N)]


@pytest.mark.parametrize("update", ["auto", "torch"])
@pytest.mark.parametrize("sched", schedules(), ids=lambda s: f"{s.kind}-{s.alpha}")
@pytest.mark.parametrize("delay", [0, 3])
def test_streams_the_target_in_order_at_the_scheduled_step(sched, delay, update):
    gen = torch.Generator().manual_seed(delay)
    target = torch.randn(H, D, generator=gen)
    noise = torch.randn(H, D, generator=gen)
    prefix = target[:delay].clone() + 0.25  # any committed actions: they must come back as given
    calls: list = []
    sampler = StreamingSampler(exact_field(target, calls), sched, update=update)
    stream = sampler.stream(noise, delay=delay, prefix=prefix if delay else None)
    events = list(stream)
    finalize = sched.finalize_steps(delay)

    assert [e.index for e in events] == list(range(delay, H))
    for e in events:
        assert e.step == finalize[e.index]
        assert e.action.dtype == np.float32 and e.action.shape == (D,)
        np.testing.assert_allclose(e.action, target[e.index].numpy(), atol=2e-5)
    assert [e.step for e in events] == sorted(e.step for e in events)
    times = [e.time for e in events]
    assert times == sorted(times) and stream.report.ttfa == times[0]
    assert len(calls) == N == stream.report.nfe == len(stream.report.step_times)
    assert not stream.report.early_stopped
    chunk = stream.chunk()
    np.testing.assert_array_equal(chunk[:delay], prefix.numpy())
    if sched.kind == "constant":
        assert {e.step for e in events} == {N}
    else:
        assert events[0].step == 1  # the first action is out after one velocity call


@pytest.mark.parametrize("sched", schedules(), ids=lambda s: f"{s.kind}-{s.alpha}")
def test_step_returns_what_each_euler_step_made_final_and_iteration_yields_the_same(sched):
    target = torch.randn(H, D)
    noise = torch.randn(H, D)
    prefix = target[:2] + 1.0
    stepped = StreamingSampler(exact_field(target), sched).stream(noise, delay=2, prefix=prefix, horizon=3)
    stop = sched.steps_to_finalize(2, 3)
    finalize = sched.finalize_steps(2)
    per_step = []
    while not stepped.done:
        with pytest.raises(StateError):
            stepped.chunk()  # not before the run has ended
        events = stepped.step()
        j = len(per_step) + 1
        assert [e.index for e in events] == [i for i in range(2, H) if finalize[i] == j]  # eq. supp4: tau^j_i = 0
        assert all(e.step == j for e in events) and stepped.report.nfe == j
        per_step.append(events)
    assert len(per_step) == stop and stepped.report.finished
    with pytest.raises(StateError, match="no step left"):
        stepped.step()
    iterated = StreamingSampler(exact_field(target), sched).stream(noise, delay=2, prefix=prefix, horizon=3)
    flat = [e for events in per_step for e in events]
    got = list(iterated)
    assert [(e.index, e.step) for e in got] == [(e.index, e.step) for e in flat]
    for a, b in zip(got, flat):
        np.testing.assert_array_equal(a.action, b.action)
    np.testing.assert_array_equal(stepped.chunk(), iterated.chunk())
    assert list(iterated) == [] and iterated.done  # an ended stream yields nothing more


def test_a_failed_step_ends_the_stream():
    target = torch.randn(H, D)
    good = exact_field(target)
    calls = {"n": 0}

    def field(x, tau):
        calls["n"] += 1
        return good(x, tau) * (float("nan") if calls["n"] == 2 else 1.0)

    t0 = time.perf_counter()
    stream = StreamingSampler(field, HorizonAwareSchedule(H, N)).stream(torch.randn(H, D), start_time=t0)
    first = stream.step()
    assert first and not stream.done
    with pytest.raises(NonFiniteError, match="step 2"):
        stream.step()
    assert stream.done and not stream.report.finished and stream.report.nfe == 2
    assert stream.report.step_times[0] <= stream.report.total <= time.perf_counter() - t0  # timed to the failure
    assert list(stream) == [] and calls["n"] == 2  # no step runs after the failure
    for call in (stream.step, stream.velocity_input):
        with pytest.raises(StateError, match=r"^the stream has no step left \(a step failed\)$"):
            call()
    with pytest.raises(StateError):
        stream.chunk()


def test_velocity_fn_gets_the_schedule_taus_once_per_step():
    sched = HorizonAwareSchedule(H, N)
    calls: list = []
    target = torch.zeros(H, D)
    stream = StreamingSampler(exact_field(target, calls), sched).stream(
        torch.randn(H, D), delay=2, prefix=torch.zeros(2, D)
    )
    list(stream)
    table = sched.timestep_table(2)
    assert len(calls) == N
    for j, tau in enumerate(calls):
        assert tau.dtype == torch.float32 and tau.shape == (H,)
        np.testing.assert_array_equal(tau.numpy(), table[j])


@pytest.mark.parametrize("delay,s", [(0, 1), (0, 4), (2, 3), (4, 8)])
def test_early_stop_after_steps_to_finalize(delay, s):
    sched = HorizonAwareSchedule(H, N)
    target = torch.randn(H, D)
    calls: list = []
    stream = StreamingSampler(exact_field(target, calls), sched).stream(
        torch.randn(H, D), delay=delay, prefix=target[:delay], horizon=s
    )
    events = list(stream)
    stop = sched.steps_to_finalize(delay, s)
    assert len(calls) == stop == stream.report.nfe
    finalize = sched.finalize_steps(delay)
    expect = [i for i in range(delay, H) if finalize[i] <= stop]
    assert [e.index for e in events] == expect
    assert set(range(delay, delay + s)) <= {e.index for e in events}
    assert stream.report.early_stopped == (stop < N)
    for e in events:
        np.testing.assert_allclose(e.action, target[e.index].numpy(), atol=2e-5)


def test_constant_schedule_yields_nothing_before_the_last_step():
    target = torch.randn(H, D)
    calls: list = []
    stream = StreamingSampler(exact_field(target, calls), ConstantSchedule(H, N)).stream(torch.randn(H, D))
    first = next(stream)
    assert len(calls) == N and first.step == N and first.index == 0


def test_batch_streams_rows_together():
    b = 4
    target = torch.randn(b, H, D)
    calls: list = []
    stream = StreamingSampler(exact_field(target, calls), HorizonAwareSchedule(H, N)).stream(
        torch.randn(b, H, D), delay=1, prefix=target[:, :1]
    )
    events = list(stream)
    assert calls[0].shape == (b, H)
    assert all(e.action.shape == (b, D) for e in events)
    for e in events:
        np.testing.assert_allclose(e.action, target[:, e.index].numpy(), atol=2e-5)


def test_rust_and_torch_updates_agree_and_noise_is_not_written():
    sched = HorizonAwareSchedule(H, N)
    noise = torch.randn(H, D)
    kept = noise.clone()

    def field(x, tau):  # a non-trivial field: depends on x and tau per index
        return torch.sin(3 * x) + tau.unsqueeze(-1)

    a = StreamingSampler(field, sched, update="rust").stream(noise, delay=2, prefix=torch.ones(2, D))
    b = StreamingSampler(field, sched, update="torch").stream(noise, delay=2, prefix=torch.ones(2, D))
    ea, eb = list(a), list(b)
    assert [(e.index, e.step) for e in ea] == [(e.index, e.step) for e in eb]
    for x, y in zip(ea, eb):
        np.testing.assert_allclose(x.action, y.action, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(noise, kept, rtol=0, atol=0)


def test_numpy_noise_is_accepted():
    target = torch.randn(H, D)
    events = list(StreamingSampler(exact_field(target), HorizonAwareSchedule(H, N)).stream(np.random.randn(H, D)))
    assert len(events) == H


@pytest.mark.parametrize("bad_step", [1, 4])
def test_nan_from_the_model_is_reported_and_never_streamed(bad_step):
    target = torch.randn(H, D)
    good = exact_field(target)
    step = {"j": 0}

    def field(x, tau):
        step["j"] += 1
        v = good(x, tau)
        if step["j"] == bad_step:
            v = v.clone()
            v[H - 1, 0] = float("nan")
        return v

    got = []
    stream = StreamingSampler(field, HorizonAwareSchedule(H, N)).stream(torch.randn(H, D))
    with pytest.raises(NonFiniteError, match=f"step {bad_step}"):
        for e in stream:
            got.append(e)
    assert all(e.step < bad_step for e in got)
    assert all(np.isfinite(e.action).all() for e in got)
    with pytest.raises(StateError):
        stream.chunk()


def test_bad_arguments_raise_named_errors():
    sched = HorizonAwareSchedule(H, N)
    s = StreamingSampler(exact_field(torch.zeros(H, D)), sched)
    for rows in (H + 1, H - 1):  # refused when the stream is made, not at its first step
        with pytest.raises(ShapeError, match="noise"):
            s.stream(torch.randn(rows, D))
    with pytest.raises(DTypeError, match="noise"):
        s.stream(torch.zeros(H, D, dtype=torch.int64))
    with pytest.raises(NonFiniteError, match="noise"):
        s.stream(torch.full((H, D), float("inf")))
    with pytest.raises(ShapeError, match="prefix"):
        s.stream(torch.randn(H, D), delay=3, prefix=torch.zeros(2, D))
    with pytest.raises(NonFiniteError, match="prefix"):
        s.stream(torch.randn(H, D), delay=2, prefix=torch.full((2, D), float("nan")))
    with pytest.raises(InvalidArgumentError, match="prefix"):
        s.stream(torch.randn(H, D), delay=2)
    with pytest.raises(InvalidArgumentError):
        s.stream(torch.randn(H, D), delay=H, prefix=torch.zeros(H, D))
    with pytest.raises(InvalidArgumentError):
        s.stream(torch.randn(H, D), delay=2, prefix=torch.zeros(2, D), horizon=H - 1)
    with pytest.raises(InvalidArgumentError):
        s.stream(torch.randn(H, D), horizon=0)
    with pytest.raises(InvalidArgumentError):
        StreamingSampler(exact_field(torch.zeros(H, D)), "has")
    with pytest.raises(InvalidArgumentError):
        StreamingSampler(exact_field(torch.zeros(H, D)), sched, update="gpu")


def test_a_stream_reports_nothing_before_its_first_step_and_its_state_only_after_its_last():
    target = torch.randn(H, D, generator=torch.Generator().manual_seed(2))
    stream = StreamingSampler(exact_field(target), HorizonAwareSchedule(H, N)).stream(torch.randn(H, D))
    r = stream.report
    assert (r.ttfa, r.nfe, r.total, r.encode_time, r.step_times, r.finished) == (None, 0, 0.0, 0.0, [], False)
    with pytest.raises(StateError, match="not finished"):
        stream.state()
    with pytest.raises(StateError, match="not finished"):
        stream.chunk()
    stream.run()
    state = stream.state()
    np.testing.assert_array_equal(state.numpy(), stream.chunk())  # no early stop: every row is final
    state += 1  # a copy: the stream's buffer is not the caller's
    np.testing.assert_array_equal(stream.state().numpy(), stream.chunk())


def test_bad_velocity_outputs_raise():
    sched = HorizonAwareSchedule(H, N)
    for wrong in (lambda x, t: x[:-1], lambda x, t: torch.cat([x, x[:1]])):  # a row short, a row long
        with pytest.raises(ShapeError, match="velocity_fn returned shape"):
            next(StreamingSampler(wrong, sched).stream(torch.randn(H, D)))
    with pytest.raises(DTypeError, match="torch tensor"):
        next(StreamingSampler(lambda x, t: x.numpy(), sched).stream(torch.randn(H, D)))


def test_lazy_exports():
    assert faster.StreamingSampler is StreamingSampler
    with pytest.raises(AttributeError):
        faster.no_such_name  # noqa: B018


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_tensors_update_on_the_device():
    target = torch.randn(H, D, device="cuda")
    stream = StreamingSampler(exact_field(target), HorizonAwareSchedule(H, N)).stream(
        torch.randn(H, D, device="cuda"), delay=2, prefix=target[:2], horizon=4
    )
    events = list(stream)
    assert events and all(isinstance(e.action, np.ndarray) for e in events)
    for e in events:
        np.testing.assert_allclose(e.action, target[e.index].cpu().numpy(), atol=2e-5)
    with pytest.raises(InvalidArgumentError, match="update='rust' needs CPU tensors"):
        StreamingSampler(exact_field(target), HorizonAwareSchedule(H, N), update="rust").stream(
            torch.randn(H, D, device="cuda")
        )


def test_the_update_runs_where_it_is_asked_to():
    """On CPU tensors, ``auto`` and ``rust`` update in Rust on the buffer's memory, ``torch`` in torch."""
    field = exact_field(torch.zeros(H, D))
    for update, in_rust in (("auto", True), ("rust", True), ("torch", False)):
        stream = StreamingSampler(field, HorizonAwareSchedule(H, N), update=update).stream(torch.randn(H, D))
        assert stream._on_cpu is in_rust, update


def test_emit_from_leaves_out_the_indices_before_it():
    target = torch.randn(H, D, generator=torch.Generator().manual_seed(4))
    s = StreamingSampler(exact_field(target), HorizonAwareSchedule(H, N))
    prefix = target[:2]
    assert [e.index for e in s.stream(torch.randn(H, D), delay=2, prefix=prefix)] == list(range(2, H))
    events = list(s.stream(torch.randn(H, D), delay=2, prefix=prefix, emit_from=4))
    assert [e.index for e in events] == list(range(4, H))
    assert [e.index for e in s.stream(torch.randn(H, D), emit_from=H - 1)] == [H - 1]
    for bad in (1, H, H + 1):  # before the prefix ends, or past the chunk
        with pytest.raises(InvalidArgumentError, match=rf"^emit_from must be in \[2, {H - 1}\], got {bad}$"):
            s.stream(torch.randn(H, D), delay=2, prefix=prefix, emit_from=bad)
    with pytest.raises(TypeError):  # the options after the execution horizon are keyword-only
        s.stream(torch.randn(H, D), 0, None, None, 0.0)


def test_a_batched_prefix_needs_batched_noise():
    s = StreamingSampler(exact_field(torch.zeros(H, D)), HorizonAwareSchedule(H, N))
    with pytest.raises(ShapeError, match="prefix"):
        s.stream(torch.randn(H, D), delay=2, prefix=torch.zeros(H, 2, D))
    s.stream(torch.randn(4, H, D), delay=2, prefix=torch.zeros(4, 2, D))  # batched: fine


def test_a_float64_velocity_is_taken_as_float32():
    target = torch.randn(H, D, generator=torch.Generator().manual_seed(5))
    noise = torch.randn(H, D, generator=torch.Generator().manual_seed(6))
    field = exact_field(target)
    chunks = []
    for dtype in (torch.float32, torch.float64):
        for update in ("auto", "torch"):
            velocity = lambda x, tau, t=dtype: field(x, tau).to(t)  # noqa: E731
            stream = StreamingSampler(velocity, HorizonAwareSchedule(H, N), update=update).stream(noise)
            stream.run()
            chunks.append(stream.chunk())
    for c in chunks[1:]:
        np.testing.assert_allclose(c, chunks[0], rtol=0, atol=1e-6)
    assert all(c.dtype == np.float32 for c in chunks)


def test_a_done_stream_refuses_another_step_and_its_report_adds_up():
    s = StreamingSampler(exact_field(torch.zeros(H, D)), HorizonAwareSchedule(H, N))
    t0 = time.perf_counter()
    stream = s.stream(torch.randn(H, D), start_time=t0)
    assert stream.report.as_dict()["step_time_median"] is None  # no step yet
    stream.run()
    elapsed = time.perf_counter() - t0
    for call in (stream.step, stream.velocity_input):
        with pytest.raises(StateError, match="^the stream has no step left$"):
            call()
    r = stream.report
    assert len(r.step_times) == r.nfe == N and r.finished
    # every time is measured from the call's start on one clock: none exceeds the call itself
    assert all(t >= 0 for t in r.step_times) and sum(r.step_times) <= r.total <= elapsed
    assert 0 <= r.ttfa <= r.total
    assert r.as_dict()["step_time_median"] == float(np.median(r.step_times))


def test_non_contiguous_noise_streams_like_its_contiguous_copy():
    target = torch.randn(H, D, generator=torch.Generator().manual_seed(7))
    noise = torch.randn(D, H, generator=torch.Generator().manual_seed(8)).T  # [H, D], not contiguous
    assert not noise.is_contiguous()
    chunks = []
    for n in (noise, noise.contiguous()):
        stream = StreamingSampler(exact_field(target), HorizonAwareSchedule(H, N)).stream(n, delay=2, prefix=target[:2])
        events = list(stream)
        chunks.append(stream.chunk())
    np.testing.assert_array_equal(chunks[0], chunks[1])
    with pytest.raises(dataclasses.FrozenInstanceError):  # an event handed out cannot be changed
        events[0].index = 5
