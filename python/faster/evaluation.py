"""Closed-loop evaluation under latency (the paper's Section 4.1 in simulation).

    faster eval --task reaction --modes sync,async,rtc,ttrtc,faster --profile xvla-4060 --episodes 50

Each mode drives the same seeded episodes through a :class:`~faster.client.RobotClient` at the
30 Hz control rate, with a :class:`~faster.virtual_clock.VirtualClockBackend`: inference takes
the time the latency profile says, whatever this machine's speed. Per mode: d and s (the
paper's rules unless overridden), TTFA, the reaction-time samples (launch to the first executed
action computed from an observation after the launch) next to the analytic model
(:mod:`faster.analysis`), the fraction of stalled ticks, smoothness (jerk and the jump at chunk
switches) and the score with a bootstrap CI.

Policies per mode: ``sync``, ``async`` and ``rtc`` run the plain policy (``TASK/plain``: p = 0,
no prefix training), ``ttrtc`` the prefix-conditioned p = 0 policy (``TASK/rtc-train``),
``faster`` the mixed-schedule policy (``TASK/faster``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import analysis
from .client import MODES, ClientConfig, RobotClient
from .latency import LatencyProfile
from .virtual_clock import VirtualClockBackend

__all__ = ["ModePlan", "plan_mode", "evaluate_mode", "POLICY_FOR_MODE"]

POLICY_FOR_MODE = {"sync": "plain", "async": "plain", "rtc": "plain", "ttrtc": "rtc-train", "faster": "faster"}


@dataclass(frozen=True)
class ModePlan:
    """What a mode runs with: ``ttfa`` (s), the client's ``delay`` (leading actions that cannot
    arrive in time, ``ceil(ttfa / dt)``), ``delay_paper`` (``floor(ttfa / dt)``, the paper's
    count from the next tick), ``execution_horizon`` s; the analytic model's ``t_infer`` is
    the TTFA and ``t_exec = s * dt_ctrl``."""

    mode: str
    ttfa: float
    delay: int
    delay_paper: int
    execution_horizon: int
    dt_ctrl: float

    @property
    def t_infer(self) -> float:
        return self.ttfa

    @property
    def t_exec(self) -> float:
        return self.execution_horizon * self.dt_ctrl

    @property
    def reaction_bounds(self) -> tuple[float, float]:
        return analysis.reaction_bounds(self.mode, self.t_infer, self.t_exec)

    @property
    def expected_reaction(self) -> float:
        return analysis.expected_reaction_time(self.mode, self.t_infer, self.t_exec)


def _ceil(x: float) -> int:
    return int(math.ceil(x - 1e-9))


def plan_mode(mode: str, profile: LatencyProfile, schedule, dt_ctrl: float = 1 / 30, delay: int | None = None,
              execution_horizon: int | None = None) -> ModePlan:
    """d and s by the paper's rules: s = s_min(t_infer); for FASTER the smallest s whose
    early-stopped inference (``[d, d + s)`` final) fits in s control periods."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; choose one of {list(MODES)}")
    ttfa = profile.ttfa_streaming if mode == "faster" else profile.chunk_latency(mode)
    d = 0 if mode == "sync" else (_ceil(ttfa / dt_ctrl) if delay is None else delay)
    if execution_horizon is not None:
        s = execution_horizon
    elif mode == "faster":
        h = schedule.horizon
        s = analysis.early_stop_s_min(lambda s: profile.t_vlm + schedule.steps_to_finalize(d, s) * profile.t_ae,
                                      dt_ctrl=dt_ctrl, s_max=max(1, h - d))
    else:
        s = analysis.s_min(ttfa, dt_ctrl)
    return ModePlan(mode, ttfa, d, analysis.delay(ttfa, dt_ctrl) if mode != "sync" else 0, s, dt_ctrl)


def _smoothness(actions: np.ndarray, switches: list[int], dt: float) -> dict[str, float]:
    """Mean squared jerk of the commanded joint targets (rad/s^3) and the mean jump (rad, max
    over joints) at the ticks where a new chunk's first action ran, against the step before."""
    a = actions[:, :7].astype(np.float64)
    jerk = np.diff(a, n=3, axis=0) / dt ** 3 if len(a) > 3 else np.zeros((0, 7))
    jumps = [float(np.abs(a[k] - a[k - 1]).max()) for k in switches if 0 < k < len(a)]
    return {"jerk_rms": float(np.sqrt((jerk ** 2).mean())) if jerk.size else 0.0,
            "switch_jump": float(np.mean(jumps)) if jumps else 0.0}


def run_closed_loop_episode(env, seed: int, plan: ModePlan, policy, profile: LatencyProfile,
                            dt_ctrl: float = 1 / 30) -> dict[str, Any]:
    """One episode of ``plan.mode`` on the virtual clock; returns score, reaction time, stalls."""
    cfg = ClientConfig(plan.mode, plan.delay, plan.execution_horizon, action_dim=policy.config.action_dim,
                       dt_ctrl=dt_ctrl,
                       prefix_length=policy.config.horizon - plan.execution_horizon if plan.mode == "rtc" else None)
    client = RobotClient(cfg, VirtualClockBackend(policy, profile, plan.mode, seed=seed))
    obs = env.reset(seed)
    k = 0
    while not env.info.done:
        hold = env.hold_action()
        r = client.tick(k, obs, hold=hold)
        env.step(hold if r.action is None else r.action, obs_time=r.obs_time)
        obs = env.observe()
        k += 1
    event = env.info.event_time
    reaction = None
    if event is not None:
        for e in env.executed:
            if e.obs_time is not None and e.obs_time > event:
                reaction = e.time - event
                break
    actions = np.stack([e.action for e in env.executed]) if env.executed else np.zeros((0, 8))
    return {"seed": seed, "score": env.info.score, "failure": env.info.failure, "reaction": reaction,
            "stall_fraction": client.stall_fraction, "ticks": client.stats.ticks,
            "requests": client.stats.requests, "dropped_late": client.stats.dropped_late,
            **_smoothness(actions, client.stats.chunk_switches, dt_ctrl)}


def evaluate_mode(task: str, plan: ModePlan, policy, profile: LatencyProfile, episodes: int, seed: int = 1000,
                  progress: bool = True) -> dict[str, Any]:
    """``episodes`` seeded episodes of one mode; the JSON-ready summary of Section 4.1."""
    from tqdm import tqdm

    from .sim import make
    from .sim.rollout import bootstrap_ci

    env = make(task, image_size=policy.config.image_size)
    rows = [run_closed_loop_episode(env, seed + k, plan, policy, profile)
            for k in tqdm(range(episodes), desc=f"{task} {plan.mode}", disable=not progress)]
    env.close()
    scores = [r["score"] for r in rows]
    reactions = [r["reaction"] * 1e3 for r in rows if r["reaction"] is not None]
    lo, hi = plan.reaction_bounds
    return {
        "ttfa_ms": plan.ttfa * 1e3, "d": plan.delay, "d_paper": plan.delay_paper, "s": plan.execution_horizon,
        "reaction_ms": reactions,
        "reaction_mean_ms": float(np.mean(reactions)) if reactions else None,
        "reaction_range_ms": [float(np.min(reactions)), float(np.max(reactions))] if reactions else None,
        "expected_reaction_ms": plan.expected_reaction * 1e3, "reaction_bounds_ms": [lo * 1e3, hi * 1e3],
        "stall_fraction": float(np.mean([r["stall_fraction"] for r in rows])),
        "jerk_rms": float(np.mean([r["jerk_rms"] for r in rows])),
        "switch_jump": float(np.mean([r["switch_jump"] for r in rows])),
        "score_mean": float(np.mean(scores)), "score_ci": list(bootstrap_ci(scores)), "scores": scores,
        "episodes": rows,
    }
