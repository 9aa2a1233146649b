"""What a mode runs with: the delay d and the execution horizon s by the paper's rules
(Appendix B; Section 3.4 for FASTER's early stop), from a latency profile and a schedule.

    plan = plan_mode("faster", profile("xvla-4060"), policy.schedule("has"))
    ClientConfig("faster", plan.delay, plan.execution_horizon, action_dim=7)
    client_config(plan, policy)                 # the same, with the mode's prefix length

The rules read the mode's registry entry (:mod:`faster.runtime.modes`): its TTFA
(:meth:`~faster.runtime.modes.ExecutionMode.first_action_latency`), whether it waits (d = 0), is
streamed (d grows until every streamed action is on time) and stops early (s fits the
early-stopped inference). :class:`ModePlan` also carries the analytic reaction model's
prediction for the plan (:mod:`faster.runtime.analysis`, Table 1), which the closed-loop
evaluation holds its measurements against.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

from ..errors import InvalidArgumentError
from ..schedule import sampling_schedule
from . import analysis
from .client import ClientConfig
from .delay import DelayEstimatorConfig
from .latency import LatencyProfile
from .modes import ExecutionMode, get_mode
from .timing import DEADLINE_MARGIN, TimingEstimatorConfig

__all__ = [
    "ModePlan",
    "plan_mode",
    "plan_timing",
    "streamed_on_time",
    "client_config",
    "compute_per_action",
    "DEADLINE_MARGIN",
]


@dataclass(frozen=True)
class ModePlan:
    """What a mode runs with: ``ttfa`` (s), the client's ``delay`` (leading actions that cannot
    arrive in time, ``ceil(ttfa / dt)``), ``delay_paper`` (``floor(ttfa / dt)``, the paper's
    count from the next tick), ``execution_horizon`` s; the analytic model's ``t_infer`` is
    the TTFA and ``t_exec = s * dt_ctrl``. ``timing``: a timed mode's (``deadline``) t_vlm, t_ae
    and margin, from the profile it was planned for (the margin: the profile's network delay plus
    ``plan_mode``'s ``margin``)."""

    mode: str
    ttfa: float
    delay: int
    delay_paper: int
    execution_horizon: int
    dt_ctrl: float
    timing: dict[str, float] | None = None

    @property
    def spec(self) -> ExecutionMode:
        """The mode's registry entry (:class:`~faster.runtime.modes.ExecutionMode`)."""
        return get_mode(self.mode)

    @property
    def t_infer(self) -> float:
        """The analytic model's t_infer: the TTFA (Table 1)."""
        return self.ttfa

    @property
    def t_exec(self) -> float:
        """The analytic model's t_exec = s * dt_ctrl (Table 1)."""
        return self.execution_horizon * self.dt_ctrl

    @property
    def t_first(self) -> float:
        """When, after its observation, a request's first action runs on this client: at tick
        d (a mode that waits, sync: the tick its chunk arrives, ``ceil(ttfa / dt)``). The paper's
        model counts the TTFA itself; the two differ by the rounding up to a tick (and by any d
        the streaming deadline added)."""
        ticks = analysis.ticks_to_cover(self.ttfa, self.dt_ctrl) if self.spec.waits else self.delay
        return ticks * self.dt_ctrl

    @property
    def reaction_bounds(self) -> tuple[float, float]:
        """The paper's uniform bounds of t_react (Table 1), with t_infer = TTFA."""
        return analysis.reaction_bounds(self.mode, self.t_infer, self.t_exec)

    @property
    def expected_reaction(self) -> float:
        """The paper's E[t_react] (Table 1) with t_infer = the TTFA."""
        return analysis.expected_reaction_time(self.mode, self.t_infer, self.t_exec)

    @property
    def reaction_bounds_client(self) -> tuple[float, float]:
        """The model's bounds with t_infer = :attr:`t_first`."""
        return analysis.reaction_bounds(self.mode, self.t_first, self.t_exec)

    @property
    def expected_reaction_client(self) -> float:
        """The same model with t_infer = :attr:`t_first`, the tick the fresh action runs."""
        return analysis.expected_reaction_time(self.mode, self.t_first, self.t_exec)


def plan_timing(profile: LatencyProfile, margin: float = DEADLINE_MARGIN) -> dict[str, float]:
    """The timing a deadline plan takes from a latency profile (:data:`~faster.runtime.timing.PLAN_KEYS`):
    its ``t_vlm`` and ``t_ae``, and ``margin`` on top of its network delay."""
    return {"t_vlm": profile.t_vlm, "t_ae": profile.t_ae, "margin": profile.network + margin}


def plan_mode(
    mode: str,
    profile: LatencyProfile,
    schedule,
    dt_ctrl: float = 1 / 30,
    delay: int | None = None,
    execution_horizon: int | None = None,
    margin: float = DEADLINE_MARGIN,
) -> ModePlan:
    """d and s by the paper's rules: d = the first index that can arrive in time
    (``ceil(TTFA / dt)``; 0 for a mode that waits, whatever ``delay`` says), s = s_min(t_infer).

    For a mode that stops early (FASTER), s is the smallest whose early-stopped inference
    (``[d, d + s)`` final) fits in s control periods (Section 3.4); for a streamed one, d also has
    to let every streamed action of ``[d, d + s)`` reach the robot by its own tick: index i is
    final after its Euler step j(i) and arrives at ``t_vlm + j(i) t_ae + network``, which must be
    at most ``i * dt``. HAS finalizes the indices after the prefix one or two per step; when t_ae
    is close to dt (X-VLA on a 4060) one of them can come a tick late, which with the paper's d
    would stall the robot every chunk. So d grows from ``ceil(TTFA / dt)`` until none is late.
    For a stride mode (pi-R^2) s = d whatever ``execution_horizon`` says: its d actions are all
    final after the call's one step, at the TTFA, so ``d = ceil(TTFA / dt)`` has them on time.
    ``mode``: a name of :data:`faster.runtime.modes.REGISTRY` (an unknown one is refused).
    A timed mode (``deadline``) is planned as FASTER, on ``schedule`` (its HAS floor), and its
    plan carries the profile's timing with ``margin`` added to the network delay.
    """
    spec = get_mode(mode)
    ttfa = spec.first_action_latency(profile)
    d = 0 if spec.waits else (analysis.ticks_to_cover(ttfa, dt_ctrl) if delay is None else delay)
    h = schedule.horizon

    def horizon_for(d: int) -> int:
        if spec.stride:  # pi-R^2: each call finishes exactly the d the robot runs during the next
            return d
        if execution_horizon is not None:
            return execution_horizon
        if not spec.early_stop:
            return analysis.s_min(ttfa, dt_ctrl)
        # the client sends the next request once the last action is in: network included
        return analysis.early_stop_s_min(
            lambda s: profile.t_vlm + schedule.steps_to_finalize(d, s) * profile.t_ae + profile.network,
            dt_ctrl=dt_ctrl,
            s_max=max(1, h - d),
        )

    if d >= h:
        raise InvalidArgumentError(
            f"{mode}: delay {d} leaves nothing of a chunk of {h} to execute (latency {ttfa:.3f} s)"
        )
    s = horizon_for(d)
    if spec.streamed and not spec.waits and delay is None and not spec.stride:
        for cand in range(d, h):
            try:
                s_c = horizon_for(cand)
            except ValueError:
                break
            if all(streamed_on_time(profile, schedule, cand, s_c, dt_ctrl)):
                d, s = cand, s_c
                break
        else:
            warnings.warn(
                f"{mode}: no delay lets every streamed action of [d, d + s) reach its tick under "
                f"{profile.name}; the robot will stall on the late ones",
                stacklevel=2,
            )
    if not spec.waits and d + s > h:
        raise InvalidArgumentError(
            f"{mode}: d + s = {d} + {s} exceeds the horizon {h}: the chunk runs out before the next"
        )
    if spec.waits and s > h:
        raise InvalidArgumentError(f"{mode}: s = {s} exceeds the horizon {h}")
    timing = plan_timing(profile, margin) if spec.timed else None
    return ModePlan(mode, ttfa, d, 0 if spec.waits else analysis.delay(ttfa, dt_ctrl), s, dt_ctrl, timing)


def streamed_on_time(
    profile: LatencyProfile, schedule, delay: int, execution_horizon: int, dt_ctrl: float = 1 / 30
) -> list[bool]:
    """For each index i of ``[d, d + s)`` of a streamed chunk: whether it arrives by tick i."""
    steps = schedule.finalize_steps(delay)
    arrive = profile.stream_times(steps)
    return [bool(arrive[i] <= i * dt_ctrl + 1e-9) for i in range(delay, min(delay + execution_horizon, len(steps)))]


def client_config(
    plan: ModePlan,
    policy,
    dt_ctrl: float | None = None,
    adapt_delay: DelayEstimatorConfig | None = None,
    adapt_timing: TimingEstimatorConfig | None = None,
) -> ClientConfig:
    """The :class:`~faster.runtime.client.ClientConfig` that runs ``plan`` with ``policy`` (for
    its horizon H and action size): the plan's d and s, the mode's prefix length (RTC: the
    overlap, ``H - s``), the control period (default the plan's) and ``adapt_delay`` (dropped
    for a mode that waits: its d is 0) and ``adapt_timing`` (kept for a timed mode only: the plan's
    timing is then the start of the online estimate)."""
    spec = plan.spec
    return ClientConfig(
        plan.mode,
        plan.delay,
        plan.execution_horizon,
        action_dim=policy.config.action_dim,
        dt_ctrl=plan.dt_ctrl if dt_ctrl is None else dt_ctrl,
        prefix_length=spec.prefix_length(policy.config.horizon, plan.execution_horizon),
        adapt_delay=None if spec.waits else adapt_delay,
        timing=plan.timing,
        adapt_timing=adapt_timing if spec.timed else None,
    )


def compute_per_action(plan: ModePlan, schedule) -> dict[str, float]:
    """What a mode spends per executed action, counted, not timed: ``backbone`` passes and
    ``expert`` steps (in plain forward passes of one chunk: K samples count K, a VJP step 3,
    :attr:`~faster.schedule.SamplingSchedule.expert_factor`), per call over the s actions it
    runs. Steps per call: N, the early-stopped count (FASTER, on ``schedule``, the policy's
    HAS), or 1 (pi-R^2; its once-per-episode warm start left out)."""
    spec = plan.spec
    samp = sampling_schedule(spec.schedule)
    if spec.stride:
        steps = 1
    elif spec.early_stop:
        steps = schedule.steps_to_finalize(plan.delay, plan.execution_horizon)
    else:
        steps = schedule.steps
    s = plan.execution_horizon
    return {"backbone": samp.models / s, "expert": steps * samp.expert_factor / s, "steps_per_call": steps}
