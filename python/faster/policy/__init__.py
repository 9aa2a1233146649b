"""The policy: a flow-matching VLA and its samplers (torch, the ``faster-vla[policy]`` extra).

- :mod:`~faster.policy.config`: :class:`PolicyConfig`, the presets, the training configuration
- :mod:`~faster.policy.model`: the network (VLM backbone + action expert, one flow time per token)
- :mod:`~faster.policy.observation`: the observation format and its checks
- :mod:`~faster.policy.sampler`: :class:`StreamingSampler` (Alg. 2: streaming, early stop)
- :mod:`~faster.policy.rtc`: inference-time RTC, the inpainting baseline
- :mod:`~faster.policy.checkpoint`: safetensors + JSON checkpoints
- :mod:`~faster.policy.policy`: :class:`Policy`, :func:`load_policy` and the shipped checkpoints
- :mod:`~faster.policy.timing`: the measured t_VLM and t_AE

The names of :mod:`faster.policy.policy` are also this package's (``from faster.policy import
load_policy``); they are loaded on first use, so that importing a light submodule (the config, the
observation checks) does not import torch.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["Policy", "load_policy", "default_checkpoint_path", "shipped_checkpoints", "resolve_checkpoint", "SCHEDULES"]


def __getattr__(name: str) -> Any:
    if name not in __all__:
        raise AttributeError(f"module 'faster.policy' has no attribute {name!r}")
    value = getattr(importlib.import_module(".policy", __name__), name)
    globals()[name] = value
    return value
