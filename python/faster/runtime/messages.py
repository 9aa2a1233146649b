"""The messages between a robot client and its inference backend: a :class:`Request` goes out,
:class:`Delivery` frames of final actions come back.

They are the one vocabulary every backend speaks: the virtual clock
(:mod:`faster.runtime.virtual_clock`), the wall clock (:mod:`faster.runtime.wall_clock`), the
websocket client (:class:`faster.serving.ws_client.WebsocketBackend`) and, on the other side of
the wire, the server (:mod:`faster.serving.server`), which runs a request through
:mod:`faster.runtime.inference` without importing the robot client.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

__all__ = ["Request", "Delivery", "InferenceBackend"]


@dataclass(frozen=True)
class Request:
    """One inference: the observation of tick ``step`` (captured at ``time``), the delay, the
    prefix [d, D] (None for no conditioning; RTC: the previous chunk's overlap) and the
    execution horizon s (FASTER: stop early once [d, d + s) are final; RTC: where its soft
    guidance ends; None for the other modes); ``timing``: what a deadline schedule plans with
    (:data:`faster.schedule.TIMING_KEYS`; None for the other modes)."""

    id: int
    step: int
    time: float
    observation: dict[str, Any]
    delay: int
    prefix: np.ndarray | None
    horizon: int | None
    timing: dict[str, float] | None = None


@dataclass(frozen=True)
class Delivery:
    """Final actions of a request: chunk ``indices`` with their ``actions`` [n, D]; ``done``
    marks the request's last delivery; ``failed``: the request was given up (its connection
    was lost or it timed out): nothing more comes for it, and what came stays valid."""

    request_id: int
    indices: np.ndarray
    actions: np.ndarray
    done: bool = False
    failed: bool = False


class InferenceBackend(Protocol):
    """What a :class:`~faster.runtime.client.RobotClient` drives: ``submit`` a request, ``poll``
    the deliveries due by ``now``, ``busy`` while a request is in flight. A backend with an
    ``attach(sink)`` method pushes its deliveries instead (see :mod:`faster.runtime.client`)."""

    def submit(self, request: Request) -> None: ...

    def poll(self, now: float) -> list[Delivery]: ...

    def busy(self, now: float) -> bool: ...
