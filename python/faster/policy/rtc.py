"""Inference-time RTC (Black et al. 2025), the inpainting baseline (docs/design.md section 7).

Real-Time Chunking samples a new chunk with the constant schedule and pulls its overlap with the
previous chunk toward the actions still to be executed, by guidance through the model:

    x0_hat = x - tau * v                        (clean estimate, tau = 1 noise, tau = 0 clean)
    g      = J^T [W * (Y - x0_hat)],  J = d x0_hat / d x    (a vector-Jacobian product)
    v'     = v - w(tau) * g                     (our Euler step x += v' * dtau has dtau < 0)

with prefix weights W (1 on the d frozen actions, an exponential decay to 0 at H - s) and the
guidance weight ``w = min(beta, (1 - t) / t / r^2)``, ``r^2 = (1 - t)^2 / (t^2 + (1 - t)^2)``
in the Kinetix convention ``t = 1 - tau`` (t = 1 clean), beta = 5. It needs autograd through
the model (no ``torch.inference_mode``), and the model sees no prefix tokens: every index gets
tau = rho.

``stop_gradient=True`` is the cheaper correction without the VJP: the clean estimate's
dependence on x through the model is cut (v is a constant), so J = I and

    g = W * (Y - x0_hat)

one model call per step and no backward pass. It equals the VJP version exactly where the
velocity does not depend on x (dv/dx = 0, so J = I), and approximates it elsewhere.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .._extras import requires

with requires("policy", __name__):
    import torch

from .._checks import check_delay, check_execution_horizon, check_prefix
from ..errors import InvalidArgumentError, ShapeError
from ..schedule import ConstantSchedule
from .sampler import Stream, StreamingSampler, VelocityFn, _as_tensor

__all__ = ["prefix_weights", "guidance_weight", "RTCSampler"]


def prefix_weights(delay: int, execution_horizon: int, horizon: int) -> np.ndarray:
    """W [H]: 1 for i < d, ``c (e^c - 1) / (e - 1)`` with ``c = (H - s - i) / (H - s - d + 1)``
    clipped to [0, 1] for d <= i < H - s, and 0 from H - s on (the Kinetix ``exp`` schedule)."""
    d, s, h = delay, execution_horizon, horizon
    end = h - s
    start = min(d, end)
    i = np.arange(h, dtype=np.float64)
    c = np.clip((end - i) / (end - start + 1), 0.0, 1.0)
    w = c * np.expm1(c) / (math.e - 1.0)
    w[i < start] = 1.0
    return w.astype(np.float32)


def guidance_weight(tau: float, beta: float = 5.0) -> float:
    """``min(beta, (1 - t)/t / r^2)`` with ``t = 1 - tau`` and ``r^2 = (1-t)^2 / (t^2 + (1-t)^2)``."""
    t = 1.0 - float(tau)
    if t <= 0.0:
        return beta
    if t >= 1.0:
        return 0.0
    inv_r2 = (t * t + (1.0 - t) ** 2) / ((1.0 - t) ** 2)
    return min(beta, (1.0 - t) / t * inv_r2)


class RTCSampler:
    """Streams a chunk with inference-time RTC guidance; same events and report as
    :class:`~faster.policy.sampler.StreamingSampler` (everything is final after the last step).

    ``stream(noise, delay=d, prefix=Y, horizon=s)``: Y [L, D] with L >= d is the previous
    chunk's actions over the overlap (its rows from the switch point on); rows past L get zero
    weight. Events start at index d (the first action the robot will execute from this chunk).
    """

    def __init__(
        self, velocity_fn: VelocityFn, schedule: ConstantSchedule, beta: float = 5.0, stop_gradient: bool = False
    ):
        if schedule.kind != "constant":
            raise InvalidArgumentError("inference-time RTC samples with the constant schedule")
        if not beta > 0:
            raise InvalidArgumentError(f"beta must be > 0, got {beta}")
        self.velocity_fn = velocity_fn
        self.schedule = schedule
        self.beta = float(beta)
        self.stop_gradient = bool(stop_gradient)

    def stream(
        self,
        noise: Any,
        delay: int = 0,
        prefix: Any = None,
        horizon: int | None = None,
        *,
        start_time: float | None = None,
        action_map=None,
    ) -> Stream:
        h = self.schedule.horizon
        delay = check_delay(delay, h)
        s = check_execution_horizon(horizon, delay, h)
        s = h - delay if s is None else s
        noise_t = _as_tensor(noise, "noise")
        y = None if prefix is None else _as_tensor(prefix, "prefix").detach().to(torch.float32)
        # the previous chunk's overlap: at least d rows (faster._checks), at most a chunk
        check_prefix(y, delay, noise_t.shape[-1], at_least=True, all_finite=lambda t: bool(torch.isfinite(t).all()))
        if y is None:
            return StreamingSampler(self.velocity_fn, self.schedule).stream(
                noise_t, 0, None, None, start_time=start_time, action_map=action_map
            )
        if y.shape[0] > h:
            raise ShapeError(f"prefix: its length {y.shape[0]} must be at most the horizon {h}")
        w = prefix_weights(delay, s, h)
        w[y.shape[0] :] = 0.0
        device = noise_t.device
        with torch.inference_mode(False):  # plain tensors: the guidance differentiates through them
            target = torch.zeros(h, y.shape[1], device=device)
            target[: y.shape[0]] = y.clone().to(device)
            weights = torch.from_numpy(w).to(device).unsqueeze(-1)
        base, beta = self.velocity_fn, self.beta

        def guided_stop_gradient(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
            v = base(x, tau)
            g = (target - (x - tau.unsqueeze(-1) * v)) * weights  # J = I: v held constant
            return v - guidance_weight(float(tau.reshape(-1)[-1]), beta) * g

        def guided(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
            # Works even inside a caller's torch.inference_mode(): RTC needs autograd.
            with torch.inference_mode(False), torch.enable_grad():
                xg = x.detach().clone().requires_grad_(True)
                tau = tau.clone()  # not an inference tensor: it is saved for the backward pass
                v = base(xg, tau)
                x0 = xg - tau.unsqueeze(-1) * v
                err = (target - x0) * weights
                (g,) = torch.autograd.grad(x0, xg, grad_outputs=err)
            gw = guidance_weight(float(tau.reshape(-1)[-1]), beta)
            return (v - gw * g).detach()

        sampler = StreamingSampler(guided_stop_gradient if self.stop_gradient else guided, self.schedule)
        return sampler.stream(noise, 0, None, None, start_time=start_time, emit_from=delay, action_map=action_map)
