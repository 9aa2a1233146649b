"""Measured model cost: t_VLM (one backbone pass) and t_AE (one action-expert step).

Section 3.3: conventional TTFA ~ t_VLM + N t_AE, FASTER's ~ t_VLM + t_AE, so the ideal TTFA
ratio constant/HAS is ``(t_VLM + N t_AE) / (t_VLM + t_AE)``. Measure with one torch thread
(``torch.set_num_threads(1)``), after warm-up, as medians: a 2-core VM jitters.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass

from .._extras import requires

with requires("policy", __name__):
    import torch

from .observation import validate_observation
from .policy import Policy

__all__ = ["ModelTiming", "measure_model_timing", "ideal_ttfa_ratio"]


@dataclass(frozen=True)
class ModelTiming:
    t_vlm: float  # seconds, median of one encode (backbone) pass, batch 1
    t_ae: float  # seconds, median of one velocity (expert) step, batch 1
    repeats: int

    @property
    def ratio(self) -> float:
        """t_VLM / t_AE."""
        return self.t_vlm / self.t_ae


def ideal_ttfa_ratio(t_vlm: float, t_ae: float, steps: int) -> float:
    """``(t_VLM + N t_AE) / (t_VLM + t_AE)``: constant-schedule TTFA over FASTER's, model cost only."""
    return (t_vlm + steps * t_ae) / (t_vlm + t_ae)


def measure_model_timing(policy: Policy, repeats: int = 50, warmup: int = 10, seed: int = 0) -> ModelTiming:
    """Medians of t_VLM and t_AE on the policy's device, interleaved so drift hits both alike."""
    cfg = policy.config
    arrays = validate_observation(policy.example_observation(seed), cfg)
    x = torch.randn(cfg.horizon, cfg.action_dim, generator=torch.Generator().manual_seed(seed)).to(policy.device)
    tau = torch.full((cfg.horizon,), 0.5, device=policy.device)
    sync = torch.cuda.synchronize if policy.device.type == "cuda" else (lambda: None)
    t_vlm, t_ae = [], []
    for k in range(warmup + repeats):
        sync()
        t0 = time.perf_counter()
        cache = policy._encode(arrays, grad_ready=False)
        sync()
        t1 = time.perf_counter()
        policy.velocity_fn(cache)(x, tau)
        sync()
        t2 = time.perf_counter()
        if k >= warmup:
            t_vlm.append(t1 - t0)
            t_ae.append(t2 - t1)
    return ModelTiming(statistics.median(t_vlm), statistics.median(t_ae), repeats)
