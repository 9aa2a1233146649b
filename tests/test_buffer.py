"""The action buffer under two real threads, and its single-thread semantics."""

import threading
import time

import numpy as np
import pytest

import faster


def test_replace_drop_and_none():
    buf = faster.ActionBuffer(2, capacity=16)
    assert buf.take(0) is None
    assert buf.put(3, np.array([1, 1], np.float32))
    assert buf.put(3, np.array([2, 2], np.float32))
    assert buf.put_many(4, np.arange(6, dtype=np.float32).reshape(3, 2)) == 3
    np.testing.assert_array_equal(buf.take(3), [2, 2])
    np.testing.assert_array_equal(buf.take(6), [4, 5])
    assert buf.pending() == 1
    assert buf.floor() == 6
    assert buf.take(7) is None


def test_producer_and_consumer_threads_lose_nothing_and_never_tear():
    """A producer streams N actions (with rewrites) while a consumer ticks through the steps."""
    n, dim = 5000, 7
    buf = faster.ActionBuffer(dim, capacity=64)
    errors = []
    seen = {}
    final_state = {}
    # Both threads spin (as tight as they can, to interleave their calls finely) but only until
    # this deadline: a lost action fails the test instead of hanging it.
    deadline = time.monotonic() + 120

    def producer():
        try:
            for step in range(n + 1):  # step n: a single write, so that every step < n has a next one
                # A first (provisional) write, then the replacement; both carry the step number.
                for version in (0.25, 0.5) if step < n else (0.5,):
                    a = np.full(dim, step + version, np.float32)
                    while True:
                        try:
                            buf.put(step, a)
                            break
                        except faster.BufferFullError:  # the consumer drains on its next tick
                            if errors or time.monotonic() > deadline:  # the consumer gave up, or time is up
                                raise TimeoutError(f"the buffer stayed full at step {step}") from None
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    def consumer():
        t = 0
        while t < n:
            early = buf.peek(t)  # racing the rewrite: either version, never a mix
            if early is not None and (not (early == early[0]).all() or early[0] not in (t + 0.25, t + 0.5)):
                errors.append(AssertionError(f"torn or foreign action at step {t}: {early}"))
            if buf.peek(t + 1) is None:  # step t + 1 comes after both writes of step t
                if errors or time.monotonic() > deadline:  # the producer gave up, or time is up
                    errors.append(TimeoutError(f"step {t + 1} never came"))
                    return
                continue
            a = buf.take(t)
            if a is None or not (a == a[0]).all():
                errors.append(AssertionError(f"step {t} missing or torn: {a}"))
                return
            seen[t] = float(a[0])
            t += 1
        final_state["floor"] = buf.floor()
        final_state["pending"] = buf.pending()

    threads = [threading.Thread(target=producer, daemon=True), threading.Thread(target=consumer, daemon=True)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=max(0.0, deadline - time.monotonic()) + 10)
    assert not any(th.is_alive() for th in threads), "threads did not finish"
    assert not errors, errors[:3]
    assert sorted(seen) == list(range(n)), "every step was delivered"
    # the later write wins: taken after step t + 1 was in, step t holds its replacement
    wrong = {t: v for t, v in seen.items() if v != t + 0.5}
    assert not wrong, f"{len(wrong)} steps kept their first write, e.g. {list(wrong.items())[:3]}"
    # Older steps are gone once the consumer has moved on: the last taken and the sentinel remain.
    assert final_state == {"floor": n - 1, "pending": 2}


def test_older_steps_are_dropped_after_take():
    buf = faster.ActionBuffer(1, capacity=8)
    buf.put_many(0, np.arange(8, dtype=np.float32)[:, None])
    np.testing.assert_array_equal(buf.take(5), [5.0])
    assert buf.pending() == 3  # steps 5, 6, 7
    buf.put(4, np.zeros(1, np.float32))  # late: the consumer drops it
    assert buf.pending() == 3
    with pytest.raises(faster.InvalidArgumentError):
        buf.take(4)
