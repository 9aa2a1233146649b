"""An inference backend on the wall clock: the real policy runs in a worker thread while the
control loop keeps its 30 Hz pace, and each action arrives when this machine has computed it.

Times are seconds since :meth:`WallClockBackend.start` (the episode's t = 0, the capture time of
tick 0's observation), so they compare with the client's ``now = k * dt_ctrl``. The control loop
(:func:`pace`) waits until tick k's wall time before it ticks; a delivery computed after that is
kept for the next tick, as on a robot. An error in the worker is raised by the next
:meth:`poll`, so a failed inference is never lost silently.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from typing import Any

from .inference import Carry, run_request
from .messages import Delivery, Request
from .modes import get_mode
from .timing import timing_sample

__all__ = ["EpisodeClock", "WallClockBackend", "pace"]


class EpisodeClock:
    """Seconds since the episode's t = 0 (:meth:`start`), on ``self.clock``: the time base of
    the real-time backends, comparable with the client's ``now = k * dt_ctrl``."""

    clock: Callable[[], float] = staticmethod(time.perf_counter)
    _t0: float | None = None

    def start(self, t0: float | None = None) -> None:
        """Sets the episode's time origin (now, by default)."""
        self._t0 = self.clock() if t0 is None else t0

    def now(self) -> float:
        if self._t0 is None:
            raise RuntimeError(f"{type(self).__name__}.start() first")
        return self.clock() - self._t0


class WallClockBackend(EpisodeClock):
    def __init__(self, policy, mode: str, seed: int = 0, clock: Callable[[], float] = time.perf_counter):
        self.policy = policy
        self.mode = get_mode(mode).name  # an unknown mode is refused before the worker starts
        self.seed = seed
        self.clock = clock
        self._carry = Carry()  # pi-R^2's buffer between this client's calls (unused by the others)
        self._t0: float | None = None
        self._lock = threading.Lock()
        self._ready: list[tuple[float, Delivery]] = []
        self._in_flight = False
        self._finish = float("-inf")
        self._error: BaseException | None = None
        self._jobs: queue.Queue[Request | None] = queue.Queue()
        self._thread = threading.Thread(target=self._work, name="faster-inference", daemon=True)
        self._thread.start()
        self.reports: list[dict[str, Any]] = []  # per request: measured ttfa and finish (s after submit)

    # ----------------------------------------------------------------- backend protocol
    def busy(self, now: float) -> bool:
        with self._lock:
            return self._in_flight or now < self._finish

    def submit(self, request: Request) -> None:
        with self._lock:
            self._in_flight = True
        self._jobs.put(request)

    def poll(self, now: float) -> list[Delivery]:
        with self._lock:
            if self._error is not None:
                error, self._error = self._error, None
                raise error
            out = [d for t, d in self._ready if t <= now]
            self._ready = [(t, d) for t, d in self._ready if t > now]
        return out

    def close(self) -> None:
        self._jobs.put(None)
        self._thread.join(timeout=10)

    def __enter__(self) -> WallClockBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------- worker
    def _work(self) -> None:
        while (request := self._jobs.get()) is not None:
            start = float("nan")
            first = None
            first_step = None
            done = False
            try:
                start = self.now()
                for produced in run_request(
                    self.policy, self.mode, request, seed=self.seed * 1_000_003 + request.id, carry=self._carry
                ):
                    t = self.now()
                    if first is None and len(produced.delivery.indices):
                        first, first_step = t - start, produced.step
                    with self._lock:  # the last delivery and "not busy" become visible together
                        self._ready.append((t, produced.delivery))
                        if produced.delivery.done:
                            done = True
                            self._end(request, start, first, t, first_step, produced)
            except BaseException as exc:  # handed to the control loop by poll()
                with self._lock:
                    self._error = exc
            if not done:
                with self._lock:
                    self._end(request, start, first, self.now() if self._t0 is not None else start)

    def _end(self, request: Request, start: float, first: float | None, end: float, first_step=None, last=None) -> None:
        """Marks the request finished (call with the lock held); a streamed request's report
        (``last``: its last :class:`~faster.runtime.inference.Produced`) also has the ``t_vlm`` and
        ``t_ae`` it measured (:func:`~faster.runtime.timing.timing_sample`; a step timed by the
        stream's own step times where none came after the first action)."""
        self._finish = end
        self._in_flight = False
        report = {"request": request.id, "step": request.step, "ttfa": first, "finish": end - start}
        sample = None
        if first is not None and first_step is not None and last is not None:
            times = last.report.step_times if last.report is not None else []
            step = sum(times) / len(times) if times else None
            sample = timing_sample(first, end - start, last.nfe, first_step, t_ae=step)
        if sample is not None:  # t_vlm from the observation's capture: the wait for the worker too
            report["t_vlm"], report["t_ae"] = sample[0] + max(0.0, start - request.time), sample[1]
        self.reports.append(report)


def pace(backend: EpisodeClock, step: int, dt_ctrl: float) -> bool:
    """Waits until tick ``step``'s wall time; returns whether the loop was already late by a
    whole period (an overrun)."""
    target = step * dt_ctrl
    late = backend.now() - target
    if late < 0:
        time.sleep(-late)
    return late > dt_ctrl
