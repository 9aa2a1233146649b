"""How each execution mode runs the policy for one request (docs/design.md section 7).

One function, :func:`generate`, runs every request of the virtual and the wall clock (the
websocket server runs many at once, :mod:`faster.runtime.batching`, with the same deliveries:
:func:`event_produced`, :func:`done_produced`, :func:`chunk_produced`); each mode's registry entry
(:meth:`faster.runtime.modes.ExecutionMode.request_arguments`) says what it asks of it:

- ``faster``: HAS, the prefix of the request, streamed, early stop at ``[d, d + s)``: every
  action is delivered the moment its Euler step makes it final;
- ``sync`` and ``async``: the constant schedule, no prefix, the whole chunk;
- ``ttrtc``: the constant schedule conditioned on the prefix (Training-time RTC);
- ``rtc``: inference-time RTC, guided toward the prefix (the previous chunk's overlap), with
  the soft weights of Black et al. between d and s; ``rtc-sg`` the same with a stop-gradient
  (no VJP through the expert);
- ``pir2``: pi-R^2's staircase, one step per call from the buffer the client's previous call
  left (:class:`Carry`), its d final actions streamed; ``bid``: the chunk Bidirectional
  Decoding chooses among the plain policy's and its weak checkpoint's samples.

A whole chunk is delivered once, at the end, and holds only final actions: after an early
stop its unfinished tail is cut off, never sent as if it were valid.

:func:`padded_time` says when a latency profile (a :class:`~faster.runtime.latency.LatencyProfile`)
makes a delivery available (the backbone ``t_vlm`` plus ``j * t_ae`` for an action final after
Euler step ``j``; the chunk's latency for a whole chunk), as the virtual clock assumes: the
server holds each frame to it. ``cancel`` (a :class:`threading.Event`) stops the generation at
its next Euler step.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..schedule import sampling_schedule
from .messages import Delivery, Request
from .modes import get_mode

__all__ = [
    "Produced",
    "Carry",
    "generate",
    "carried_stream",
    "mode_arguments",
    "run_request",
    "event_produced",
    "done_produced",
    "chunk_produced",
    "padded_time",
]

_OBS_KEYS = ("images", "state", "prompt")


@dataclass(frozen=True)
class Produced:
    """A delivery as the policy produces it: ``step`` is the 1-based Euler step that made it final
    (None for a whole chunk, made by every step run); ``nfe`` the velocity calls the request has
    cost so far; ``report`` the sampler's :class:`~faster.policy.sampler.StreamReport`."""

    delivery: Delivery
    step: int | None
    nfe: int
    report: Any = None


def carried_stream(
    policy,
    observation: Mapping[str, Any],
    *,
    schedule: str = "has",
    delay: int = 0,
    prefix: Any = None,
    horizon: int | None = None,
    seed: int | None = None,
    cancel: threading.Event | None = None,
    carry: Carry | None = None,
    step: int = 0,
    timing: Mapping[str, float] | None = None,
) -> tuple[Any, bool]:
    """``policy.stream`` for one request, given what the client's :class:`Carry` holds for it
    when its schedule continues the previous call's buffer (pi-R^2; ``step`` its control step).
    Returns the stream and whether it carries: then the carry is forgotten now (a failed call
    leaves nothing to carry) and the caller keeps ``stream.carry()`` once the stream has run."""
    keys = getattr(policy, "observation_keys", _OBS_KEYS)  # the model's inputs (None: all of them)
    obs = dict(observation) if keys is None else {k: observation[k] for k in keys if k in observation}
    extra: dict[str, Any] = {} if timing is None else {"timing": timing}
    carries = carry is not None and sampling_schedule(schedule).carried
    if carries:
        extra["carry"] = carry.rows_for(step, delay)
    stream = policy.stream(
        obs, delay=delay, prefix=prefix, horizon=horizon, schedule=schedule, seed=seed, cancel=cancel, **extra
    )
    if carries:
        carry.forget()
    return stream, carries


def generate(
    policy,
    observation: Mapping[str, Any],
    request_id: int,
    *,
    schedule: str = "has",
    streamed: bool = True,
    delay: int = 0,
    prefix: Any = None,
    horizon: int | None = None,
    seed: int | None = None,
    cancel: threading.Event | None = None,
    carry: Carry | None = None,
    step: int = 0,
    timing: Mapping[str, float] | None = None,
) -> Iterator[Produced]:
    """Runs one request lazily: each :class:`Produced` comes out when computed, the last one
    with ``delivery.done``. Streamed: one delivery per final action, then an empty one that is
    done. Not streamed: one delivery with the chunk's final actions (all ``H`` rows, or
    ``[0, d + s)`` after an early stop). ``carry``: the client's :class:`Carry` for a schedule
    that continues its previous call's buffer (pi-R^2), with ``step`` the request's control
    step; ``timing``: a deadline schedule's (``Policy.stream``). Raises
    :class:`~faster.errors.CancelledError` when ``cancel`` is set."""
    stream, carried = carried_stream(
        policy,
        observation,
        schedule=schedule,
        delay=delay,
        prefix=prefix,
        horizon=horizon,
        seed=seed,
        cancel=cancel,
        carry=carry,
        step=step,
        timing=timing,
    )
    report = stream.report
    if streamed:
        last = 0
        for event in stream:
            last = event.step
            yield event_produced(request_id, event, report)
        if carried:
            carry.keep(step, delay, stream.carry())
        yield done_produced(request_id, policy.config.action_dim, last, report)
        return
    stream.run()  # with ``cancel`` set, the next step raises
    yield chunk_produced(request_id, stream)


def event_produced(request_id: int, event, report) -> Produced:
    """A streamed action's delivery: the :class:`~faster.policy.sampler.StreamEvent` ``event``."""
    return Produced(Delivery(request_id, np.array([event.index]), event.action[None]), event.step, report.nfe, report)


def done_produced(request_id: int, action_dim: int, last_step: int, report) -> Produced:
    """The empty, done delivery that ends a streamed request."""
    empty = Delivery(request_id, np.zeros(0, np.int64), np.zeros((0, action_dim), np.float32), done=True)
    return Produced(empty, last_step, report.nfe, report)


def chunk_produced(request_id: int, stream) -> Produced:
    """A finished stream's whole chunk: its final rows only (``[0, d + s)`` after an early stop)."""
    report = stream.report
    chunk = stream.chunk()
    valid = int(np.isfinite(chunk).all(axis=1).sum()) if report.early_stopped else len(chunk)
    return Produced(Delivery(request_id, np.arange(valid), chunk[:valid], done=True), None, report.nfe, report)


def padded_time(pad, schedule: str, step: int | None) -> float:
    """When ``pad`` (a :class:`~faster.runtime.latency.LatencyProfile`) makes a delivery
    available, in seconds after the request began: ``t_vlm + step * t_ae`` for an action final
    after Euler step ``step``, the chunk's latency (without the network) for a whole chunk (None)."""
    if step is None:
        return pad.chunk_latency(schedule) - pad.network
    return pad.t_vlm + step * pad.t_ae


class Carry:
    """What a client's calls of a carrying schedule (pi-R^2) pass on, never executed: a steady
    call's rows that were not final (valid for the call exactly d steps later with the same d),
    or the warm call's whole chunk (slid to wherever the next call starts; its missing tail NaN).
    Anything else warm-starts again. One per client."""

    def __init__(self) -> None:
        self._kept: tuple[int, int, str, np.ndarray] | None = None

    def rows_for(self, step: int, delay: int) -> tuple[str, np.ndarray] | None:
        """``(kind, rows)`` in robot units for a call at control ``step`` with delay d, or None."""
        if self._kept is None:
            return None
        at, d, kind, rows = self._kept
        k = step - at
        if kind == "staircase":
            return (kind, rows) if (k, delay) == (d, d) else None
        if not 0 < k < len(rows):
            return None
        slid = np.full_like(rows, np.nan)
        slid[: len(rows) - k] = rows[k:]
        return kind, slid

    def keep(self, step: int, delay: int, carried: tuple[str, np.ndarray]) -> None:
        kind, rows = carried
        self._kept = (step, delay, kind, np.asarray(rows, np.float32))

    def forget(self) -> None:
        self._kept = None


def mode_arguments(mode: str, request: Request) -> dict[str, Any]:
    """The arguments of :func:`generate` (and the fields of a wire request) by which ``mode``
    runs ``request``: its schedule, streaming, and the delay, prefix and horizon it uses
    (:meth:`faster.runtime.modes.ExecutionMode.request_arguments`)."""
    return get_mode(mode).request_arguments(request)


def run_request(
    policy,
    mode: str,
    request: Request,
    seed: int,
    cancel: threading.Event | None = None,
    carry: Carry | None = None,
) -> Iterator[Produced]:
    """Runs ``request`` as ``mode`` does (:func:`mode_arguments`), lazily; ``carry``: the
    client's :class:`Carry` (pi-R^2)."""
    return generate(
        policy,
        request.observation,
        request.id,
        seed=seed,
        cancel=cancel,
        carry=carry,
        step=request.step,
        **mode_arguments(mode, request),
    )
