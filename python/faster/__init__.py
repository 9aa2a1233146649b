"""faster: FASTER (Horizon-Aware Schedule) sampling for flow-matching VLAs, on a Rust core.

Public API::

    faster.HorizonAwareSchedule(horizon, steps, alpha=0.6, u0=None)
    faster.ConstantSchedule(horizon, steps)
    faster.SamplingRun(schedule, delay=0, horizon=None)   # Alg. 2 bookkeeping, one call
    faster.ActionBuffer(action_dim, capacity=1024)         # receiver -> control thread
    faster.euler_step(x, v, dtau, prefix=None)
    faster.reference                                       # the same math in plain numpy
    faster.FasterError and its subclasses (faster.errors)
"""

from __future__ import annotations

from . import errors, reference
from ._core import HIT_TOLERANCE, ActionBuffer, SamplingRun, euler_step
from ._core import __version__ as __version__
from .errors import (
    BufferFullError,
    ConcurrencyError,
    DTypeError,
    FasterError,
    InvalidArgumentError,
    NonFiniteError,
    ShapeError,
    StateError,
)
from .schedule import ConstantSchedule, HorizonAwareSchedule, Schedule

__all__ = [
    "HorizonAwareSchedule",
    "ConstantSchedule",
    "Schedule",
    "SamplingRun",
    "ActionBuffer",
    "euler_step",
    "HIT_TOLERANCE",
    "reference",
    "errors",
    *errors.__all__,
]
