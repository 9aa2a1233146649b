"""A plain-numpy reference of the Rust core's math, short enough to read against the paper.

The tests use it as the specification: the core must agree with it on random configurations.
Equations are those of the paper's Section 3.3 and Appendix C, cited by name (eq. 5, eq. supp2,
eq. supp4; docs/design.md, "Citing the paper", says which equation each name is).

Conventions: ``tau = 1`` noise, ``tau = 0`` clean; ``rho^j = (N - j + 1) / N`` for j = 1..N+1.
"""

from __future__ import annotations

import numpy as np

#: Hit times within this distance of a grid point k/N count as on it (see ``finalize_steps``).
HIT_TOLERANCE = 1e-9


def default_u0(steps: int) -> float:
    """u0 = (N - 1) / N: the first valid action is final after one Euler step."""
    return (steps - 1) / steps


def hit_times(
    horizon: int, steps: int, alpha: float = 0.6, u0: float | None = None, delay: int = 0, constant: bool = False
) -> np.ndarray:
    """Hit times u_i, eq. supp2 (eq. 5 when delay = 0); 1 on the prefix, 0 under the constant schedule."""
    u0 = default_u0(steps) if u0 is None else u0
    i = np.arange(horizon)
    x = np.clip((i - delay) / max(horizon - 1 - delay, 1), 0.0, 1.0)
    u = (1.0 - x**alpha) * u0
    u[delay] = u0
    if constant:
        u[:] = 0.0
    u[:delay] = 1.0
    return u


def local_timesteps(u: np.ndarray, rho: float, delay: int = 0) -> np.ndarray:
    """tau_i = max(0, (rho - u_i) / (1 - u_i)) beyond the prefix, 0 on it (eq. supp4), as float32."""
    gap = rho - u
    tau = np.where(gap <= HIT_TOLERANCE, 0.0, gap / np.where(u < 1.0, 1.0 - u, 1.0))
    tau = np.minimum(tau, 1.0)
    tau[:delay] = 0.0
    return tau.astype(np.float32)


def timestep_table(u: np.ndarray, steps: int, delay: int = 0) -> np.ndarray:
    """tau^j for j = 1..N+1 as float32 [N+1, H]; row k holds tau^{k+1}, the last row is all 0."""
    rhos = [(steps - j + 1) / steps for j in range(1, steps + 2)]
    return np.stack([local_timesteps(u, rho, delay) for rho in rhos])


def finalize_steps(table: np.ndarray, delay: int = 0) -> np.ndarray:
    """The first Euler step j with tau^{j+1}_i == 0, per index (0 on the prefix), read off the table."""
    zero = table[1:] == 0.0  # zero[j - 1, i]  <=>  tau_i^{j+1} == 0
    steps = zero.argmax(axis=0) + 1
    steps[:delay] = 0
    return steps.astype(np.int64)


def steps_to_finalize(finalize: np.ndarray, delay: int, horizon: int) -> int:
    """Early stop: Euler steps until every index in [d, d + s - 1] is final (Alg. 2)."""
    return int(finalize[delay : delay + horizon].max())


def training_timesteps(
    u_of_delay, rho: np.ndarray, delay: np.ndarray, use_has: np.ndarray, horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """Alg. 1: per row, HAS (hit times ``u_of_delay(d)``) if flagged else constant; prefix tau = 0.

    Returns float32 tau [B, H] and the bool loss mask 1(i >= d) [B, H] (eq. supp3).
    """
    tau = np.zeros((len(rho), horizon), np.float32)
    for b, (r, d, has) in enumerate(zip(rho, delay, use_has)):
        u = u_of_delay(int(d)) if has else np.where(np.arange(horizon) < d, 1.0, 0.0)
        tau[b] = local_timesteps(u, float(r), int(d))
    mask = np.arange(horizon)[None, :] >= np.asarray(delay)[:, None]
    return tau, mask


def euler_step(x: np.ndarray, v: np.ndarray, dtau: np.ndarray, prefix: np.ndarray | None = None) -> np.ndarray:
    """x + v * dtau per index (eq. 3 with a per-index step), prefix rows held (Alg. 2); float32."""
    out = (x + v * dtau.astype(np.float32)[:, None]).astype(np.float32)
    if prefix is not None:
        out[: len(prefix)] = prefix
    return out


def dtau_table(table: np.ndarray) -> np.ndarray:
    """Per-step Euler increments tau^{j+1} - tau^j as float32 [N, H] (differences taken in float64)."""
    t = table.astype(np.float64)
    return (t[1:] - t[:-1]).astype(np.float32)


def newly_final(finalize: np.ndarray, step: int, delay: int = 0) -> list[int]:
    """Indices that become final after Euler step ``step`` (Alg. 2, dispatch), in index order."""
    return [i for i in range(delay, len(finalize)) if finalize[i] == step]
