"""`faster schedule-demo`: a HAS schedule and one streamed sample on a synthetic velocity field.

The velocity field is the exact flow toward a known chunk ``a`` (a smooth reaching trajectory): on
the path ``x_tau = tau * eps + (1 - tau) * a`` the velocity is ``(x - a) / tau``, so Euler
integration recovers ``a`` and the printout shows *when* each action is final, not model error.
`faster demo` runs the trained policies on the MuJoCo arm over websockets
(:mod:`faster.studies.demo`).
"""

from __future__ import annotations

import time

import numpy as np

from .. import ConstantSchedule, HorizonAwareSchedule, SamplingRun


def synthetic_chunk(horizon: int, action_dim: int) -> np.ndarray:
    """A smooth [H, D] trajectory (sinusoids with per-joint phase)."""
    t = np.linspace(0.0, 1.0, horizon, dtype=np.float32)[:, None]
    phase = np.linspace(0.0, np.pi, action_dim, dtype=np.float32)[None, :]
    return (0.5 * np.sin(2.0 * np.pi * t + phase)).astype(np.float32)


def exact_velocity(target: np.ndarray):
    """velocity_fn(x, tau) of the straight flow to ``target`` (tau = 1 noise, 0 clean)."""

    def velocity(x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        t = np.maximum(tau, 1e-6)[:, None]
        return ((x - target) / t).astype(np.float32)

    return velocity


def stream(schedule, target, noise, delay=0, horizon=None):
    """Runs Alg. 2 with the Rust bookkeeping; yields (step, newly_final, seconds)."""
    run = SamplingRun(schedule, delay=delay, horizon=horizon)
    velocity = exact_velocity(target)
    prefix = target[:delay].copy()
    x = noise.copy()
    x[:delay] = prefix
    start = time.perf_counter()
    while not run.done:
        step = run.next_step
        v = velocity(x, run.tau())
        new = run.step(x, v, prefix)
        yield step, new, time.perf_counter() - start, x


def grid(schedule, delay: int) -> str:
    """Which action is final after which step: P prefix, # finalized at this step, = final, . noisy."""
    f = schedule.finalize_steps(delay)
    h = schedule.horizon
    lines = ["step  rho   | " + " ".join(f"{i % 10}" for i in range(h))]
    for j in range(1, schedule.steps + 1):
        cells = []
        for i in range(h):
            if i < delay:
                cells.append("P")
            elif f[i] == j:
                cells.append("#")
            elif f[i] < j:
                cells.append("=")
            else:
                cells.append(".")
        lines.append(f"{j:>4}  {schedule.rho(j):.2f}  | " + " ".join(cells))
    return "\n".join(lines)


def main(
    horizon: int = 16,
    steps: int = 10,
    alpha: float = 0.6,
    delay: int = 2,
    execution_horizon: int = 5,
    action_dim: int = 7,
    seed: int = 0,
) -> int:
    has = HorizonAwareSchedule(horizon, steps, alpha=alpha)
    const = ConstantSchedule(horizon, steps)
    print(f"FASTER demo: {has!r}, delay d={delay}, execution horizon s={execution_horizon}\n")
    print("Hit times u_i (eq. supp2) and the Euler step after which each action is final:")
    u = has.hit_times(delay)
    f = has.finalize_steps(delay)
    print("index      " + " ".join(f"{i:>5}" for i in range(horizon)))
    print("u_i        " + " ".join("  pre" if i < delay else f"{u[i]:5.2f}" for i in range(horizon)))
    print("final@step " + " ".join("    -" if i < delay else f"{f[i]:5d}" for i in range(horizon)))
    print("\nHorizon-Aware Schedule (P prefix, # final at this step, = final, . still noisy):")
    print(grid(has, delay))
    print("\nConstant schedule, same chunk:")
    print(grid(const, delay))

    target = synthetic_chunk(horizon, action_dim)
    noise = np.random.default_rng(seed).standard_normal((horizon, action_dim)).astype(np.float32)
    print(f"\nStreamed sample on a synthetic velocity field (early stop at s={execution_horizon}):")
    print(f"{'schedule':<10} {'step':>4} {'t (us)':>8}  newly final")
    summary = []
    for name, sched in (("HAS", has), ("constant", const)):
        first_step = None
        for step, new, secs, x in stream(sched, target, noise, delay, execution_horizon):  # noqa: B007 - x: the last
            print(f"{name:<10} {step:>4} {secs * 1e6:>8.0f}  {new}")
            if new and first_step is None:
                first_step = step
        err = float(np.abs(x[delay : delay + execution_horizon] - target[delay : delay + execution_horizon]).max())
        summary.append((name, first_step, step, err))
    print(f"\n{'schedule':<10} {'steps to 1st action':>20} {'steps run (early stop)':>23} {'max |a - target|':>17}")
    for name, first, total, err in summary:
        print(f"{name:<10} {first:>20} {total:>23} {err:>17.2e}")
    return 0
