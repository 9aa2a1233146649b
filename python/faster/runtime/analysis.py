"""The paper's reaction model (Section 2, Table 1; Section 4.1, Tables 2-3; Appendix, Table 10).

An event (a ball is launched) happens at a uniformly random moment of the inference cycle; the
robot reacts with the first executed action computed from an observation after it. With
inference latency ``t_infer`` and execution duration ``t_exec = s * dt_ctrl`` (Table 1):

- sync (a mode that waits for its chunk, :attr:`~faster.runtime.modes.Switch.WAIT`): the cycle
  is ``t_infer + t_exec`` long, ``t_react ~ U(t_infer, 2 t_infer + t_exec)``;
- async (naive async, RTC, Training-time RTC) and FASTER (the modes whose new chunk takes over
  while the robot executes): a new inference starts every ``t_exec``,
  ``t_react ~ U(t_infer, t_infer + t_exec)``; for FASTER ``t_infer`` is the TTFA.

``E[t_react]`` is the midpoint. ``delay(t_infer) = floor(t_infer / dt_ctrl)`` (Appendix B) and
``s_min(t_infer) = ceil(t_infer / dt_ctrl)``, the smallest execution horizon whose inference
interval covers the latency. With early stopping, FASTER's inference ends once the actions
``[d, d + s)`` are final, so its ``s_min`` is the smallest ``s`` for which that fits in ``s``
control periods (:func:`early_stop_s_min`).

Times are in any one unit (the tables use ms); ``dt_ctrl`` defaults to 1000 / 30 ms (30 Hz).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from .modes import MODES, get_mode

__all__ = [
    "DT_CTRL_MS",
    "MODES",
    "delay",
    "ticks_to_cover",
    "s_min",
    "early_stop_s_min",
    "reaction_bounds",
    "expected_reaction_time",
    "prob_faster",
]

DT_CTRL_MS = 1000.0 / 30.0
_EPS = 1e-9  # t_infer = 3 control periods exactly is 3 periods, not ceil(3.0000000001) = 4


def _ratio(t_infer: float, dt_ctrl: float) -> float:
    if not (math.isfinite(t_infer) and t_infer >= 0):
        raise ValueError(f"t_infer must be finite and >= 0, got {t_infer}")
    if not (math.isfinite(dt_ctrl) and dt_ctrl > 0):
        raise ValueError(f"dt_ctrl must be finite and > 0, got {dt_ctrl}")
    return t_infer / dt_ctrl


def delay(t_infer: float, dt_ctrl: float = DT_CTRL_MS) -> int:
    """Inference delay in actions, ``d = floor(t_infer / dt_ctrl)`` (Appendix B)."""
    return int(math.floor(_ratio(t_infer, dt_ctrl) + _EPS))


def ticks_to_cover(t_infer: float, dt_ctrl: float = DT_CTRL_MS) -> int:
    """``ceil(t_infer / dt_ctrl)``: the control ticks that pass while an inference of
    ``t_infer`` runs (the delay d of Table 1; 0 for an instant one)."""
    return int(math.ceil(_ratio(t_infer, dt_ctrl) - _EPS))


def s_min(t_infer: float, dt_ctrl: float = DT_CTRL_MS) -> int:
    """Minimum execution horizon, ``ceil(t_infer / dt_ctrl)`` (Table 1); at least 1."""
    return max(1, ticks_to_cover(t_infer, dt_ctrl))


def early_stop_s_min(finish_time: Callable[[int], float], dt_ctrl: float = DT_CTRL_MS, s_max: int = 1024) -> int:
    """FASTER's minimum execution horizon with early stopping (Section 3.4).

    ``finish_time(s)`` is the latency of an inference that stops once the actions
    ``[d, d + s)`` are final (for a profile: ``t_VLM + steps_to_finalize(d, d + s) * t_AE``);
    the result is the smallest ``s`` with ``finish_time(s) <= s * dt_ctrl``.
    """
    for s in range(1, s_max + 1):
        if finish_time(s) <= s * dt_ctrl * (1 + _EPS):
            return s
    raise ValueError(f"no execution horizon up to {s_max} fits its own early-stopped inference")


def reaction_bounds(mode: str, t_infer: float, t_exec: float) -> tuple[float, float]:
    """``(a, b)`` of ``t_react ~ U(a, b)`` (Table 1 / Table 10), for ``mode`` (a name of
    :data:`faster.runtime.modes.REGISTRY`; an unknown one raises a ``ValueError``)."""
    waits = get_mode(mode).waits
    if not (math.isfinite(t_exec) and t_exec >= 0):
        raise ValueError(f"t_exec must be finite and >= 0, got {t_exec}")
    _ratio(t_infer, 1.0)
    if waits:
        return (t_infer, 2.0 * t_infer + t_exec)
    return (t_infer, t_infer + t_exec)


def expected_reaction_time(mode: str, t_infer: float, t_exec: float) -> float:
    """``E[t_react]``, the midpoint of :func:`reaction_bounds` (sync ``1.5 t_infer + 0.5 t_exec``,
    the others ``t_infer + 0.5 t_exec``)."""
    a, b = reaction_bounds(mode, t_infer, t_exec)
    return 0.5 * (a + b)


def _survival_integral(lo: float, hi: float, b: tuple[float, float]) -> float:
    """Integral over [lo, hi] of P(Y > x) for Y ~ U(b) (piecewise linear, exact)."""
    b1, b2 = b
    total = 0.0
    # x < b1: P(Y > x) = 1
    left = min(hi, b1)
    if left > lo:
        total += left - lo
    # b1 <= x <= b2: P(Y > x) = (b2 - x) / (b2 - b1)
    x1, x2 = max(lo, b1), min(hi, b2)
    if x2 > x1 and b2 > b1:
        total += ((b2 - x1) ** 2 - (b2 - x2) ** 2) / (2.0 * (b2 - b1))
    return total


def prob_faster(bounds_a: tuple[float, float], bounds_b: tuple[float, float]) -> float:
    """``P(X < Y)`` for independent ``X ~ U(bounds_a)``, ``Y ~ U(bounds_b)``, exactly (Table 3).

    A zero-width interval is a point mass; ties between point masses count one half.
    """
    a1, a2 = (float(v) for v in bounds_a)
    b1, b2 = (float(v) for v in bounds_b)
    for lo, hi in ((a1, a2), (b1, b2)):
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ValueError(f"bounds must be finite with lo <= hi, got {(lo, hi)}")
    if a2 > a1:
        return _survival_integral(a1, a2, (b1, b2)) / (a2 - a1)
    # X is a point x: P(Y > x), with P(Y = x) = 1/2 credit only for a point-mass Y
    x = a1
    if b2 > b1:
        return min(1.0, max(0.0, (b2 - x) / (b2 - b1)))
    return 1.0 if x < b1 else (0.5 if x == b1 else 0.0)
