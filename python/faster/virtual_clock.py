"""An inference backend on a virtual clock: the policy runs at once, its actions are released at
the times a :class:`~faster.latency.LatencyProfile` says a GPU would have produced them.

Request at time t (the observation's capture time):

- ``faster``: :meth:`Policy.stream` with HAS, the prefix and early stop at ``[d, d + s)``;
  each Euler step's newly final actions arrive at ``t + t_vlm + step * t_ae + network``;
- ``sync`` / ``async`` / ``ttrtc``: :meth:`Policy.infer` (the constant schedule; ``ttrtc`` with
  the prefix), the whole chunk at ``t + t_full + network``;
- ``rtc``: inference-time RTC guided toward the prefix (the previous chunk's overlap), at
  ``t + t_full * rtc_factor + network``.

The backend is busy (no new inference can start) until the last Euler step of the request
would have ended. Results do not depend on how fast this machine is.
"""

from __future__ import annotations

import heapq
from typing import Any

import numpy as np

from .client import Delivery, Request
from .latency import LatencyProfile

__all__ = ["VirtualClockBackend"]

_OBS_KEYS = ("images", "state", "prompt")


class VirtualClockBackend:
    def __init__(self, policy, profile: LatencyProfile, mode: str, seed: int = 0):
        self.policy = policy
        self.profile = profile
        self.mode = mode
        self.seed = seed
        self._queue: list[tuple[float, int, Delivery]] = []
        self._order = 0
        self._busy_until = -np.inf
        self.reports: list[dict[str, Any]] = []  # per request: ttfa and finish time on the virtual clock

    def busy(self, now: float) -> bool:
        return now < self._busy_until - 1e-12

    def submit(self, request: Request) -> None:
        obs = {k: request.observation[k] for k in _OBS_KEYS}
        p = self.profile
        seed = self.seed * 1_000_003 + request.id
        t0 = request.time
        if self.mode == "faster":
            stream = self.policy.stream(obs, delay=request.delay, prefix=request.prefix, horizon=request.horizon,
                                        schedule="has", seed=seed)
            by_step: dict[int, list] = {}
            for event in stream:
                by_step.setdefault(event.step, []).append(event)
            steps = sorted(by_step)
            for n, step in enumerate(steps):
                events = by_step[step]
                t = t0 + float(p.stream_times([step])[0])
                self._push(t, Delivery(request.id, np.array([e.index for e in events]),
                                       np.stack([e.action for e in events]), done=n == len(steps) - 1))
            finish = t0 + p.t_vlm + stream.report.nfe * p.t_ae
            ttfa = float(p.stream_times([steps[0]])[0]) if steps else None
        else:
            schedule = "rtc" if self.mode == "rtc" else "constant"
            prefix = request.prefix if self.mode in ("ttrtc", "rtc") else None
            delay = request.delay if prefix is not None else 0
            chunk = self.policy.infer(obs, delay=delay, prefix=prefix, schedule=schedule, seed=seed)
            latency = p.chunk_latency(self.mode)
            self._push(t0 + latency, Delivery(request.id, np.arange(len(chunk)), chunk, done=True))
            finish = t0 + latency - p.network
            ttfa = latency
        self._busy_until = finish
        self.reports.append({"request": request.id, "step": request.step, "ttfa": ttfa, "finish": finish - t0})

    def poll(self, now: float) -> list[Delivery]:
        out = []
        while self._queue and self._queue[0][0] <= now + 1e-12:
            out.append(heapq.heappop(self._queue)[2])
        return out

    def _push(self, t: float, delivery: Delivery) -> None:
        heapq.heappush(self._queue, (t, self._order, delivery))
        self._order += 1
