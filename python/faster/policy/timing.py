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

__all__ = ["ModelTiming", "measure_model_timing", "ideal_ttfa_ratio", "StepCosts", "measure_step_costs"]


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
    arrays = policy.check_observation(policy.example_observation(seed))
    x = torch.randn(cfg.horizon, policy.model_action_dim, generator=torch.Generator().manual_seed(seed))
    x = x.to(policy.device)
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


@dataclass(frozen=True)
class StepCosts:
    """An expert step's cost under the samplers that change it, over a plain batch-1 step
    (medians, interleaved): ``vjp`` inference-time RTC's step with its vector-Jacobian product;
    ``sample`` each further sample of a batched step of ``samples`` (BID)."""

    vjp: float
    sample: float
    samples: int
    repeats: int


def measure_step_costs(policy: Policy, samples: int = 15, repeats: int = 30, warmup: int = 5) -> StepCosts:
    """:class:`StepCosts` of ``policy`` on its device: one plain step, one step with the VJP
    (as :class:`~faster.policy.rtc.RTCSampler` takes it) and one batched step of ``samples``."""
    cfg = policy.config
    arrays = validate_observation(policy.example_observation(0), cfg)
    dev = policy.device
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    gen = torch.Generator().manual_seed(0)
    x1 = torch.randn(cfg.horizon, cfg.action_dim, generator=gen).to(dev)
    xk = torch.randn(samples, cfg.horizon, cfg.action_dim, generator=gen).to(dev)
    tau1 = torch.full((cfg.horizon,), 0.5, device=dev)
    tauk = torch.full((samples, cfg.horizon), 0.5, device=dev)
    plain = policy.velocity_fn(policy._encode(arrays, grad_ready=False))
    graded = policy.velocity_fn(policy._encode(arrays, grad_ready=True), grad_ready=True)

    def vjp_step() -> None:
        with torch.inference_mode(False), torch.enable_grad():
            xg = x1.detach().clone().requires_grad_(True)
            v = graded(xg, tau1.clone())
            torch.autograd.grad(xg - tau1.unsqueeze(-1) * v, xg, grad_outputs=torch.ones_like(v))

    runs: dict[str, list[float]] = {"plain": [], "vjp": [], "batch": []}
    for k in range(warmup + repeats):
        for name, call in (("plain", lambda: plain(x1, tau1)), ("vjp", vjp_step), ("batch", lambda: plain(xk, tauk))):
            sync()
            t0 = time.perf_counter()
            call()
            sync()
            if k >= warmup:
                runs[name].append(time.perf_counter() - t0)
    base = statistics.median(runs["plain"])
    batch = statistics.median(runs["batch"]) / base
    return StepCosts(
        statistics.median(runs["vjp"]) / base, max(0.0, (batch - 1.0) / max(1, samples - 1)), samples, repeats
    )
