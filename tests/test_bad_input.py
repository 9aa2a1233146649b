"""Every bad input raises a clear error rooted at faster.FasterError and changes nothing."""

import threading

import numpy as np
import pytest

import faster
from faster import errors


def test_hierarchy():
    for cls in (errors.InvalidArgumentError, errors.ShapeError, errors.DTypeError, errors.NonFiniteError):
        assert issubclass(cls, faster.FasterError) and issubclass(cls, ValueError)
    assert issubclass(errors.DTypeError, TypeError)
    assert issubclass(errors.BufferFullError, faster.FasterError)
    assert issubclass(errors.ConcurrencyError, RuntimeError)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: faster.HorizonAwareSchedule(0, 10), "horizon"),
        (lambda: faster.HorizonAwareSchedule(-3, 10), "horizon"),
        (lambda: faster.HorizonAwareSchedule(5, 0), "steps"),
        (lambda: faster.HorizonAwareSchedule(5, 10, alpha=0.0), "alpha"),
        (lambda: faster.HorizonAwareSchedule(5, 10, alpha=-1.0), "alpha"),
        (lambda: faster.HorizonAwareSchedule(5, 10, alpha=float("nan")), "alpha"),
        (lambda: faster.HorizonAwareSchedule(5, 10, u0=1.0), "u0"),
        (lambda: faster.HorizonAwareSchedule(5, 10, u0=0.0), "u0"),
        (lambda: faster.HorizonAwareSchedule(5, 10, u0=float("nan")), "u0"),
        (lambda: faster.HorizonAwareSchedule(5, 2, u0=0.0), "u0"),  # u0 = 0 is only the N = 1 default
        (lambda: faster.ConstantSchedule(0, 10), "horizon"),
        (lambda: faster.HorizonAwareSchedule(5, 10).hit_times(5), "delay"),
        (lambda: faster.HorizonAwareSchedule(5, 10).hit_times(-1), "delay"),
        (lambda: faster.HorizonAwareSchedule(5, 10).local_timesteps(1.5), "rho"),
        (lambda: faster.HorizonAwareSchedule(5, 10).local_timesteps(-0.1), "rho"),
        (lambda: faster.HorizonAwareSchedule(5, 10).local_timesteps(float("nan")), "rho"),
        (lambda: faster.HorizonAwareSchedule(5, 10).timestep_table(7), "delay"),
        (lambda: faster.HorizonAwareSchedule(5, 10).steps_to_finalize(2, 4), "execution horizon"),
        (lambda: faster.HorizonAwareSchedule(5, 10).steps_to_finalize(0, 0), "execution horizon"),
        (lambda: faster.HorizonAwareSchedule(5, 10).training_timesteps([0.5, 2.0], 0, True), "rho"),
        (lambda: faster.HorizonAwareSchedule(5, 10).training_timesteps([0.5, float("nan")], 0, True), "rho"),
        (lambda: faster.HorizonAwareSchedule(5, 10).training_timesteps([0.5], [5], True), "delay"),
        (lambda: faster.HorizonAwareSchedule(5, 10).training_timesteps([0.5], [-1], True), "delay"),
        (lambda: faster.SamplingRun(faster.HorizonAwareSchedule(5, 10), delay=5), "delay"),
        (lambda: faster.SamplingRun(faster.HorizonAwareSchedule(5, 10), delay=1, horizon=5), "execution horizon"),
        (lambda: faster.ActionBuffer(0), "action_dim"),
        (lambda: faster.ActionBuffer(3, capacity=0), "capacity"),
    ],
)
def test_invalid_arguments(make, match):
    with pytest.raises(faster.InvalidArgumentError, match=match):
        make()


def test_training_shapes_and_dtypes():
    s = faster.HorizonAwareSchedule(5, 10)
    with pytest.raises(faster.ShapeError):
        s.training_timesteps([0.5, 0.5], [0, 1, 2], True)
    with pytest.raises(faster.ShapeError):
        s.training_timesteps(np.zeros((2, 2)), 0, True)
    with pytest.raises(faster.DTypeError):
        s.training_timesteps(["a"], 0, True)
    with pytest.raises(faster.DTypeError):
        s.training_timesteps([0.5], [0.5], True)
    with pytest.raises(faster.DTypeError):
        s.training_timesteps([0.5], 0, [0.3])


def _run():
    return faster.SamplingRun(faster.HorizonAwareSchedule(6, 4), delay=1)


@pytest.mark.parametrize(
    "x, v, prefix, exc",
    [
        (np.zeros((6, 2), np.float64), np.zeros((6, 2), np.float32), None, faster.DTypeError),
        (np.zeros((6, 2), np.float32), np.zeros((6, 2), np.float16), None, faster.DTypeError),
        (np.zeros((6, 2), np.float32), np.zeros((6, 3), np.float32), None, faster.ShapeError),
        (np.zeros((5, 2), np.float32), np.zeros((5, 2), np.float32), None, faster.ShapeError),
        (np.zeros((6,), np.float32), np.zeros((6,), np.float32), None, faster.ShapeError),
        (np.zeros((6, 2, 1), np.float32), np.zeros((6, 2), np.float32), None, faster.ShapeError),
        (np.zeros((2, 6), np.float32).T, np.zeros((6, 2), np.float32), None, faster.DTypeError),
        (np.zeros((6, 2), np.float32), np.full((6, 2), np.nan, np.float32), None, faster.NonFiniteError),
        (np.zeros((6, 2), np.float32), np.full((6, 2), np.inf, np.float32), None, faster.NonFiniteError),
        (np.zeros((6, 2), np.float32), np.zeros((6, 2), np.float32), np.zeros((2, 2), np.float32), faster.ShapeError),
        (
            np.zeros((6, 2), np.float32),
            np.zeros((6, 2), np.float32),
            np.full((1, 2), np.nan, np.float32),
            faster.NonFiniteError,
        ),
        ("x", np.zeros((6, 2), np.float32), None, faster.DTypeError),
        ([[0.0] * 2] * 6, np.zeros((6, 2), np.float32), None, faster.DTypeError),
    ],
)
def test_step_bad_input_changes_nothing(x, v, prefix, exc):
    run = _run()
    before = np.array(x, copy=True) if isinstance(x, np.ndarray) else None
    with pytest.raises(exc):
        run.step(x, v, prefix)
    assert run.next_step == 1, "a failed step must not advance the run"
    if before is not None:
        np.testing.assert_array_equal(x, before)


def test_readonly_buffer_is_refused():
    run = _run()
    x = np.zeros((6, 2), np.float32)
    x.flags.writeable = False
    with pytest.raises(faster.DTypeError, match="writable"):
        run.step(x, np.zeros((6, 2), np.float32))
    assert run.next_step == 1


def test_batched_nan_in_last_row_changes_no_row():
    run = faster.SamplingRun(faster.HorizonAwareSchedule(6, 4))
    x = np.ones((3, 6, 2), np.float32)
    v = np.ones((3, 6, 2), np.float32)
    v[2, 5, 1] = np.nan
    with pytest.raises(faster.NonFiniteError):
        run.step(x, v)
    assert (x == 1).all()


def test_buffer_bad_input():
    buf = faster.ActionBuffer(3, capacity=4)
    with pytest.raises(faster.ShapeError):
        buf.put(0, np.zeros(4, np.float32))
    with pytest.raises(faster.DTypeError):
        buf.put(0, np.zeros(3, np.float64))
    with pytest.raises(faster.NonFiniteError):
        buf.put(0, np.array([0, np.nan, 0], np.float32))
    with pytest.raises(faster.InvalidArgumentError):
        buf.put(-1, np.zeros(3, np.float32))
    with pytest.raises(faster.ShapeError):
        buf.put_many(0, np.zeros((2, 4), np.float32))
    with pytest.raises(faster.BufferFullError, match="too far ahead"):
        buf.put(4, np.zeros(3, np.float32))
    for k in range(4):
        assert buf.put(k, np.full(3, k, np.float32))
    with pytest.raises(faster.BufferFullError, match="full"):
        buf.put(0, np.zeros(3, np.float32))
    assert buf.pending() == 4, "a refused put loses nothing already stored"
    buf.take(2)
    with pytest.raises(faster.InvalidArgumentError, match="backwards"):
        buf.take(1)
    buf.put(1, np.zeros(3, np.float32))  # behind the consumer: never returned
    assert buf.take(2) is not None and buf.pending() == 2


def test_second_producer_thread_is_an_error():
    buf = faster.ActionBuffer(2)
    buf.put(0, np.zeros(2, np.float32))
    caught = []

    def other():
        try:
            buf.put(1, np.zeros(2, np.float32))
        except faster.ConcurrencyError as exc:
            caught.append(exc)

    t = threading.Thread(target=other, daemon=True)
    t.start()
    t.join(timeout=10)
    assert not t.is_alive() and len(caught) == 1 and "producer" in str(caught[0])
    buf.release_producer()
    t = threading.Thread(target=lambda: buf.put(1, np.ones(2, np.float32)), daemon=True)
    t.start()
    t.join(timeout=10)
    assert not t.is_alive()
    np.testing.assert_array_equal(buf.take(1), np.ones(2, np.float32))


def test_cuda_or_grad_tensors_are_refused():
    torch = pytest.importorskip("torch")
    run = _run()
    x = torch.zeros(6, 2, requires_grad=True)
    with pytest.raises(faster.DTypeError, match="grad"):
        run.step(x, torch.zeros(6, 2))
