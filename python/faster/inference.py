"""How each execution mode runs the policy for one request (DESIGN.md section 7).

One function serves every backend (the virtual clock, the wall clock, the websocket server):

- ``faster``: :meth:`Policy.stream` with HAS, the prefix of the request and early stop at
  ``[d, d + s)``; every action is delivered the moment its Euler step makes it final;
- ``sync`` and ``async``: :meth:`Policy.infer` with the constant schedule and no prefix;
- ``ttrtc``: the constant schedule conditioned on the prefix (Training-time RTC);
- ``rtc``: inference-time RTC, guided toward the prefix (the previous chunk's overlap), with
  the soft weights of Black et al. between d and s.

The whole-chunk modes deliver their chunk once, at the end.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from .client import Delivery, Request

__all__ = ["Produced", "run_request"]

_OBS_KEYS = ("images", "state", "prompt")


@dataclass(frozen=True)
class Produced:
    """A delivery as the policy produces it: ``step`` is the 1-based Euler step that made it
    final (None for a whole chunk, made by all N steps); ``nfe`` the velocity calls the request
    has cost so far."""

    delivery: Delivery
    step: int | None
    nfe: int


def run_request(policy, mode: str, request: Request, seed: int) -> Iterator[Produced]:
    """Runs ``request`` as ``mode`` does, lazily: each :class:`Produced` comes out when computed,
    the last one with ``delivery.done``."""
    obs = {k: request.observation[k] for k in _OBS_KEYS}
    if mode == "faster":
        stream = policy.stream(obs, delay=request.delay, prefix=request.prefix, horizon=request.horizon,
                               schedule="has", seed=seed)
        last = 0
        for event in stream:
            last = event.step
            yield Produced(Delivery(request.id, np.array([event.index]), event.action[None]), event.step,
                           stream.report.nfe)
        empty = np.zeros((0, policy.config.action_dim), np.float32)
        yield Produced(Delivery(request.id, np.zeros(0, np.int64), empty, done=True), last, stream.report.nfe)
        return
    if mode == "rtc":  # guided toward the overlap; its soft weights end at s (no early stop)
        stream = policy.stream(obs, delay=request.delay, prefix=request.prefix, horizon=request.horizon,
                               schedule="rtc", seed=seed)
        stream.run()
        chunk = stream.chunk()
    else:
        prefix = request.prefix if mode == "ttrtc" else None
        chunk = policy.infer(obs, delay=request.delay if prefix is not None else 0, prefix=prefix,
                             schedule="constant", seed=seed)
    yield Produced(Delivery(request.id, np.arange(len(chunk)), chunk, done=True), None, policy.config.num_steps)
