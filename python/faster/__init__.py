"""faster: FASTER (Horizon-Aware Schedule) sampling for flow-matching VLAs, on a Rust core.

Public API::

    faster.HorizonAwareSchedule(horizon, steps, alpha=0.6, u0=None)
    faster.ConstantSchedule(horizon, steps)
    faster.DeadlineSchedule(horizon, steps, dt_ctrl=..., t_vlm=..., t_ae=..., margin=..., execution_horizon=...)
    faster.SamplingRun(schedule, delay=0, horizon=None)   # Alg. 2 bookkeeping, one call
    faster.ActionBuffer(action_dim, capacity=1024)         # receiver -> control thread
    faster.euler_step(x, v, dtau, prefix=None)
    faster.reference                                       # the same math in plain numpy
    faster.FasterError and its subclasses (faster.errors)

With torch (imported on first use, so the core above stays light)::

    faster.StreamingSampler(velocity_fn, schedule)         # Alg. 2, streaming + early stop
    faster.RTCSampler(velocity_fn, schedule, beta=5.0)     # inference-time RTC baseline (stop_gradient=True: no VJP)
    faster.load_policy(path=None, preset=None)             # -> faster.Policy ("lerobot:DIR": LeRobot's)
    faster.FlowPolicy(encode, velocity, horizon=..., ...)  # your own flow model as a faster.Policy
    faster.PolicyConfig, faster.policy_config(preset, ...) # presets: tiny, default, vlm-heavy, ae-heavy
    faster.training.train.train(TrainConfig(...))          # mixed-schedule training (Alg. 1)

Subpackages, by layer (each imports only the ones before it; README, "Layout"; docs/design.md section 2)::

    faster.policy     the torch VLA, its samplers, checkpoints, load_policy
    faster.runtime    the robot side of the closed loop: client, delay, backends, latency, plans
    faster.serving    the websocket server and clients (openpi's wire format, streaming)
    faster.sim        the MuJoCo arm, its tasks and scripted experts
    faster.training   demonstrations, mixed-schedule training (Alg. 1), on-policy aggregation
    faster.studies    closed-loop evaluation, the demo, the pilot study, open-loop error
"""

from __future__ import annotations

import importlib
from typing import Any

from . import errors, reference
from ._core import HIT_TOLERANCE, ActionBuffer, SamplingRun, __version__ as __version__, euler_step
from .errors import (  # re-exported: errors.__all__ is part of __all__
    BufferFullError as BufferFullError,
    CancelledError as CancelledError,
    CheckpointError as CheckpointError,
    ConcurrencyError as ConcurrencyError,
    DTypeError as DTypeError,
    FasterError as FasterError,
    InvalidArgumentError as InvalidArgumentError,
    MissingExtraError as MissingExtraError,
    NonFiniteError as NonFiniteError,
    ProtocolError as ProtocolError,
    ServerError as ServerError,
    ShapeError as ShapeError,
    StateError as StateError,
)
from .schedule import ConstantSchedule, DeadlineSchedule, HorizonAwareSchedule, Schedule

__all__ = [
    "HorizonAwareSchedule",
    "ConstantSchedule",
    "DeadlineSchedule",
    "Schedule",
    "SamplingRun",
    "ActionBuffer",
    "euler_step",
    "HIT_TOLERANCE",
    "reference",
    "errors",
    *errors.__all__,
    "StreamingSampler",
    "Stream",
    "StreamEvent",
    "StreamReport",
    "RTCSampler",
    "Policy",
    "FlowPolicy",
    "load_policy",
    "PolicyConfig",
    "policy_config",
    "PolicyServer",
    "ServerConfig",
    "PolicyClient",
]

# Names that need torch, loaded on first access (PEP 562).
_LAZY = {
    "StreamingSampler": "policy.sampler",
    "Stream": "policy.sampler",
    "StreamEvent": "policy.sampler",
    "StreamReport": "policy.sampler",
    "RTCSampler": "policy.rtc",
    "Policy": "policy.policy",
    "FlowPolicy": "policy.flow",
    "load_policy": "policy.policy",
    "PolicyConfig": "policy.config",
    "policy_config": "policy.config",
    "PolicyServer": "serving.server",
    "ServerConfig": "serving.server",
    "PolicyClient": "serving.ws_client",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'faster' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value
