"""The inference delay d, estimated online from counted control steps (Section 3.1;
docs/design.md section 6).

The delay is the number of leading actions of a chunk that cannot arrive in time. It is
counted in control steps, never taken from wall-clock latencies (the clocks of robot and
server differ, and a tick's position inside its period is what decides): for a request
triggered at tick ``k`` whose action at chunk index ``d_used + j`` was in the buffer for tick
``k + a_j`` (``a_j`` counted steps), index ``d_used + j`` was on time iff
``a_j <= d_used + j``. The sample a request gives is the smallest delay that would have made
every one of its first ``s`` actions after the prefix on time, with their arrival offsets
unchanged::

    d_sample = max_j (a_j - j),   j = 0 .. s - 1      (a_j: steps until index d_used + j arrived)

For a whole chunk every ``a_j`` is the same (the chunk's arrival), so ``d_sample = a_0``; for
a streamed chunk, later actions may need a larger d than the first one (an expert step slower
than a control period). The estimate is a high percentile of the samples in a sliding window;
the first ``warmup`` requests are left out (the first calls of a model are slow: allocation,
kernel selection, caches), and until the window has a sample the configured delay stands.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from ..errors import InvalidArgumentError

__all__ = ["DelayEstimatorConfig", "DelayEstimator", "delay_sample"]


def delay_sample(arrivals: list[int]) -> int:
    """``max_j (a_j - j)`` over the arrival offsets ``a_j`` (in control steps) of the actions
    ``d_used + j``; at least 0."""
    if not arrivals:
        raise InvalidArgumentError("a delay sample needs at least one arrival")
    return max(0, max(a - j for j, a in enumerate(arrivals)))


@dataclass(frozen=True)
class DelayEstimatorConfig:
    """``window``: samples kept; ``percentile`` of them taken (a high one: one late action is a
    stall); ``warmup``: requests left out at the start; ``max_delay``: the estimate's cap (the
    chunk must still hold ``s`` actions after the prefix: ``H - s``)."""

    window: int = 16
    percentile: float = 90.0
    warmup: int = 2
    max_delay: int | None = None

    def __post_init__(self) -> None:
        if self.window < 1 or self.warmup < 0 or not 0.0 <= self.percentile <= 100.0:
            raise InvalidArgumentError(f"need window >= 1, warmup >= 0, 0 <= percentile <= 100; got {self}")


class DelayEstimator:
    """Windowed percentile of :func:`delay_sample` over the requests so far."""

    def __init__(self, initial: int, config: DelayEstimatorConfig = DelayEstimatorConfig()):
        if initial < 0:
            raise InvalidArgumentError(f"the initial delay must be >= 0, got {initial}")
        self.config = config
        self.initial = int(initial)
        self._samples: deque[int] = deque(maxlen=config.window)
        self.seen = 0  # requests that gave a sample, warm-up included

    def add(self, arrivals: list[int]) -> None:
        """Adds the sample of one finished request (its arrival offsets, see the module)."""
        sample = delay_sample(arrivals)
        self.seen += 1
        if self.seen > self.config.warmup:
            self._samples.append(sample)

    @property
    def samples(self) -> list[int]:
        """The samples in the window (warm-up excluded), oldest first."""
        return list(self._samples)

    @property
    def delay(self) -> int:
        """The current estimate (the initial delay until a sample is in)."""
        if not self._samples:
            d = self.initial
        else:
            d = int(
                math.ceil(
                    float(np.percentile(np.asarray(self._samples, np.float64), self.config.percentile, method="higher"))
                )
            )
        cap = self.config.max_delay
        return d if cap is None else min(d, cap)
