"""The timing a deadline schedule plans with, estimated online from the requests served.

On the virtual clock the latency profile is the timing (:func:`faster.runtime.plan.plan_mode`
puts it in the plan). On the wall clock the client measures it: each finished streamed request
gives a sample

- ``t_ae``: one Euler step, ``(finish - ttfa) / (nfe - k)``, where ``k`` is the step that made
  the first action final (the steps after it, timed at their ends);
- ``t_vlm``: all that comes before the first step as this client sees it, ``ttfa - k t_ae``: the
  wire, the server's queue and its backbone pass.

:class:`~faster.serving.ws_client.WebsocketBackend` takes both from the server's ``backbone_ms``
and ``expert_ms``, adding the difference between the TTFA it measured and the server's (the wire);
:class:`~faster.runtime.wall_clock.WallClockBackend` from its own stream's report. The estimate
is a high percentile (by default the largest) of each over a sliding window, like the delay estimator's
(:mod:`faster.runtime.delay`); the first ``warmup`` samples are left out (a model's first calls
are slow). Until a sample is in, the requests plan with no slack at all (``t_vlm`` of
:data:`NO_SLACK`: the deadline schedule is then HAS exactly), unless ``cautious`` is off and the
initial timing (the profile's) stands: on the wall clock the wire and the queue come on top of a
profile's t_vlm (2-4 ms here), so its first requests would plan steps that end late.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

from ..errors import InvalidArgumentError

__all__ = ["TimingEstimatorConfig", "TimingEstimator", "timing_sample", "NO_SLACK", "DEADLINE_MARGIN", "PLAN_KEYS"]

#: A ``t_vlm`` (seconds) past any tick: the deadline schedule gives no index a step beyond HAS's.
NO_SLACK = 3600.0

#: The deadline schedule's default safety margin (s): what an action's delivery may take beyond
#: its Euler step (the wire, the jitter); a plan adds the profile's network delay to it.
DEADLINE_MARGIN = 0.002

#: What a client plans a deadline with (seconds); a request adds the control period
#: (:data:`faster.schedule.TIMING_KEYS`).
PLAN_KEYS = ("t_vlm", "t_ae", "margin")


def timing_sample(
    ttfa: float, finish: float, nfe: int, first_step: int, t_ae: float | None = None
) -> tuple[float, float] | None:
    """``(t_vlm, t_ae)`` from one request (seconds after it was sent: its TTFA and its end; its
    Euler steps, and the step of its first final action). A step is timed by the steps after the
    first action; where none came after it (an early stop at that step), by ``t_ae`` if given
    (a pace, or the steps' own times), else None (nothing to time a step by)."""
    if not (math.isfinite(ttfa) and math.isfinite(finish)):
        return None
    if nfe > first_step:
        t_ae = max(0.0, (finish - ttfa) / (nfe - first_step))
    elif t_ae is None:
        return None
    return max(0.0, ttfa - first_step * t_ae), t_ae


@dataclass(frozen=True)
class TimingEstimatorConfig:
    """``window``: samples kept; ``percentile`` of them taken (by default the largest: a step
    later than planned makes its action late, and on a loaded machine the 90th percentile with a
    2 ms margin let actions through late where FASTER's own plan had the slack); ``warmup``:
    samples left out at the start; ``margin``: the
    margin (s) every estimate carries, for the jitter beyond the percentile; ``cautious``: no slack
    until a sample is in (else the initial timing)."""

    window: int = 16
    percentile: float = 100.0
    warmup: int = 2
    margin: float = DEADLINE_MARGIN
    cautious: bool = True

    def __post_init__(self) -> None:
        if self.window < 1 or not 0 < self.percentile <= 100 or self.warmup < 0:
            raise InvalidArgumentError(f"need window >= 1, 0 < percentile <= 100, warmup >= 0; got {self}")
        if not (math.isfinite(self.margin) and self.margin >= 0):
            raise InvalidArgumentError(f"margin must be a finite number >= 0, got {self.margin}")


class TimingEstimator:
    """The online timing (see the module): ``initial`` (``t_vlm``, ``t_ae``, ``margin``) until
    samples are in, then the percentile of the window with the configured margin."""

    def __init__(self, initial: Mapping[str, float], config: TimingEstimatorConfig | None = None):
        self.config = config or TimingEstimatorConfig()
        self.initial = {k: float(initial[k]) for k in PLAN_KEYS}
        self._vlm: deque[float] = deque(maxlen=self.config.window)
        self._ae: deque[float] = deque(maxlen=self.config.window)
        self._seen = 0

    def add(self, t_vlm: float, t_ae: float) -> None:
        """One request's sample (seconds); the first ``warmup`` are left out."""
        self._seen += 1
        if self._seen <= self.config.warmup:
            return
        self._vlm.append(float(t_vlm))
        self._ae.append(float(t_ae))

    @property
    def samples(self) -> int:
        """Samples in the window."""
        return len(self._vlm)

    @property
    def timing(self) -> dict[str, float]:
        """``t_vlm``, ``t_ae`` and ``margin`` (seconds) a request plans with now."""
        if not self._vlm:
            return {**self.initial, "t_vlm": NO_SLACK} if self.config.cautious else dict(self.initial)
        q = self.config.percentile
        return {"t_vlm": _percentile(self._vlm, q), "t_ae": _percentile(self._ae, q), "margin": self.config.margin}


def _percentile(values, q: float) -> float:
    """numpy's linear percentile of a few values, in plain Python: this runs on the control
    thread before each request, and numpy's first ``percentile`` call costs about 14 ms (measured:
    a request sent that late had its deadline steps end after their ticks)."""
    s = sorted(values)
    pos = (len(s) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(s) - 1)
    return float(s[lo] + (s[hi] - s[lo]) * (pos - lo))
