"""The other real-time methods of the benchmark, each held to its paper on a small exact case:
pi-R^2's staircase (a fixed point of one step and d executed actions; exact on a straight flow),
BID's choice (the argmin of its stated criterion), their costs in the latency model and the
compute count, and the training options they need (the staircase rows, an early stop that keeps
the learning-rate schedule)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from faster import _core
from faster.errors import InvalidArgumentError, ShapeError
from faster.policy.bid import bid_choice, chunk_distances, coherence
from faster.policy.config import TrainConfig
from faster.policy.staircase import StaircaseSampler
from faster.runtime.inference import Carry
from faster.runtime.latency import PROFILES, LatencyProfile
from faster.runtime.plan import compute_per_action, plan_mode
from faster.schedule import ConstantSchedule, HorizonAwareSchedule
from faster.training.train import draw_training_times, staircase_tokens


def staircase(h: int, d: int) -> np.ndarray:
    """pi-R^2's eq.: clamp((i - d) / (H - 2d), 0, 1), written out here."""
    return np.clip((np.arange(h) - d) / (h - 2 * d), 0.0, 1.0)


@pytest.mark.parametrize("h, d", [(30, 2), (30, 8), (12, 5), (5, 2)])
def test_the_staircase_maps_to_itself_after_one_step_and_d_executed_actions(h, d):
    run = _core.SamplingRun.staircase(h, d)
    before, after = run.timestep_table()
    np.testing.assert_allclose(before, staircase(h, d), atol=1e-7)
    np.testing.assert_allclose(after[d:], staircase(h, d)[:-d], atol=1e-7)  # the schedule shifted by d
    # the robot runs d actions, d fresh-noise rows come in: the staircase again
    np.testing.assert_array_equal(np.concatenate([after[d:], np.ones(d, np.float32)]), before)
    assert (after[d : 2 * d] == 0).all() and run.execution_horizon is None and run.num_steps == 1
    assert list(run.finalize_steps()) == [0] * d + [1] * d + [2] * (h - 2 * d)
    with pytest.raises(InvalidArgumentError, match="2d"):
        _core.SamplingRun.staircase(2 * d, d)
    np.testing.assert_allclose(_core.staircase_timesteps(h, np.array([0, d])), [staircase(h, 0), staircase(h, d)])


def _straight_flow(target: torch.Tensor):
    """The exact velocity of a straight flow to ``target``: x_tau = tau eps + (1 - tau) a gives
    v = eps - a = (x - a) / tau, so an Euler step of any size stays on the path."""

    def velocity(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        t = tau.unsqueeze(-1)
        return torch.where(t > 0, (x - target) / t.clamp_min(1e-12), torch.zeros_like(x))

    return velocity


def test_a_staircase_call_finishes_the_next_d_exactly_and_carries_the_rest_on_the_path():
    h, dim, d = 12, 3, 3
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(h + d, dim, generator=gen)  # the clean plan, in absolute steps
    eps = torch.randn(h + d, dim, generator=gen)
    sampler = StaircaseSampler(_straight_flow(a[:h]), ConstantSchedule(h, 10))
    sigma = torch.from_numpy(staircase(h, d)).float().unsqueeze(-1)
    # a steady call: rows [d, H - d) on the path at the staircase, the last d fresh noise
    x_rows = (sigma * eps[:h] + (1 - sigma) * a[:h])[d : h - d]
    stream = sampler.stream(eps[:h], d, a[:d], ("staircase", x_rows))
    events = list(stream)
    assert [(e.index, e.step) for e in events] == [(i, 1) for i in range(d, 2 * d)]
    np.testing.assert_allclose(np.stack([e.action for e in events]), a[d : 2 * d].numpy(), atol=1e-5)
    chunk = stream.chunk()
    assert np.isnan(chunk[2 * d :]).all() and np.isfinite(chunk[: 2 * d]).all()  # never a non-final row
    kind, carried = StaircaseSampler.carry(stream)
    assert kind == "staircase" and carried.shape == (h - 2 * d, dim)
    after = torch.from_numpy(staircase(h, d)[d : h - d]).float().unsqueeze(-1)  # sigma_{i - d} at i >= 2d
    np.testing.assert_allclose(carried, after * eps[2 * d : h] + (1 - after) * a[2 * d : h], atol=1e-5)
    # the warm call: a whole chunk; the next call re-noises it onto the staircase
    warm = sampler.stream(eps[:h], d, a[:d])
    events = list(warm)
    assert [e.index for e in events] == list(range(d, h)) and {e.step for e in events} == {10}
    assert StaircaseSampler.carry(warm)[0] == "clean"
    with pytest.raises(ShapeError):
        sampler.stream(eps[:h], d, a[:d], ("staircase", x_rows[1:]))
    with pytest.raises(InvalidArgumentError, match="kind"):
        sampler.stream(eps[:h], d, a[:d], ("other", x_rows))


def test_the_carry_serves_only_the_call_it_was_made_for():
    carry = Carry()
    assert carry.rows_for(5, 2) is None
    rows = np.arange(12, dtype=np.float32).reshape(6, 2)
    carry.keep(10, 2, ("staircase", rows))
    kind, kept = carry.rows_for(12, 2)
    assert kind == "staircase"
    np.testing.assert_array_equal(kept, rows)  # the rows as kept, for the call d steps later
    assert carry.rows_for(13, 2) is None and carry.rows_for(12, 3) is None  # late, or another d: warm start
    carry.keep(10, 2, ("clean", rows))  # a warm call's chunk: slid to wherever the next call starts
    kind, slid = carry.rows_for(13, 2)
    assert kind == "clean" and np.array_equal(slid[:3], rows[3:]) and np.isnan(slid[3:]).all()
    carry.forget()
    assert carry.rows_for(12, 2) is None


def _bid_by_hand(strong, weak, prior, rho=0.5, modes=3):
    """BID's criterion written out loop by loop: filter by backward coherence, then L_B + the
    mean distance to the k nearest kept strong samples - to the k nearest kept weak ones."""

    def dist(u, v):
        return float(np.mean([np.linalg.norm(u[i] - v[i]) for i in range(len(u))]))

    def lb(a):
        w = np.array([rho**i for i in range(len(prior))])
        w = w / w.sum()
        return sum(w[i] * np.linalg.norm(a[i] - prior[i]) for i in range(len(prior)))

    keep_s = sorted(range(len(strong)), key=lambda j: lb(strong[j]))[: len(strong) // modes]
    keep_w = sorted(range(len(weak)), key=lambda j: lb(weak[j]))[: len(weak) // modes]
    k = len(keep_s) // 2
    best, best_score = None, np.inf
    for j in keep_s:
        pos = sorted(dist(strong[j], strong[o]) for o in keep_s if o != j)[:k]
        neg = sorted(dist(strong[j], weak[o]) for o in keep_w)[:k]
        score = lb(strong[j]) + np.mean(pos) - np.mean(neg)
        if score < best_score:
            best, best_score = j, score
    return best, best_score


@pytest.mark.parametrize("seed", range(5))
def test_bid_chooses_the_minimum_of_its_stated_criterion(seed):
    rng = np.random.default_rng(seed)
    strong, weak = rng.normal(size=(15, 6, 2)), rng.normal(size=(15, 6, 2)) + 0.5
    prior = rng.normal(size=(4, 2))
    index, crit = bid_choice(strong, weak, prior)
    want, score = _bid_by_hand(strong, weak, prior)
    assert index == want and crit["score"][index] == pytest.approx(score)
    assert np.nanmin(crit["score"]) == crit["score"][index] and np.isnan(crit["score"]).sum() == 10  # 5 kept
    np.testing.assert_allclose(coherence(strong, prior), [_coh(a, prior) for a in strong])
    # no prior (the first request): nothing filtered, no coherence term, k = K // 2
    first, crit = bid_choice(strong, weak, None)
    assert not np.isnan(crit["score"]).any() and first == int(np.argmin(crit["score"]))
    same = chunk_distances(strong, strong)
    np.fill_diagonal(same, np.inf)
    np.testing.assert_allclose(crit["positive"], np.sort(same, axis=1)[:, :7].mean(axis=1))


def _coh(a, prior):
    w = 0.5 ** np.arange(len(prior))
    return float((np.linalg.norm(a[: len(prior)] - prior, axis=-1) * w / w.sum()).sum())


def test_bid_prefers_the_coherent_sample_and_refuses_bad_shapes():
    rng = np.random.default_rng(0)
    strong = rng.normal(size=(6, 5, 2))
    prior = strong[4, :3] + 1e-3
    strong[[1, 2]] = strong[4] + 0.05 * rng.normal(size=(2, 5, 2))  # a cluster around the coherent one
    index, _ = bid_choice(strong, strong + 5.0, prior, modes=2)
    assert index in (1, 2, 4)
    with pytest.raises(ShapeError):
        bid_choice(strong[0], strong, prior)
    with pytest.raises(ShapeError):
        bid_choice(strong, strong, np.zeros((9, 2)))


def test_each_method_pays_its_cost_in_the_latency_model_and_the_compute_count():
    p = LatencyProfile("x", t_vlm=0.05, t_ae=0.01, t_full=0.15, rtc_factor=3.0, sample_cost=0.1)
    expert = p.t_full - p.t_vlm
    assert p.chunk_latency("constant") == pytest.approx(0.15) == p.chunk_latency("rtc-sg")
    assert p.chunk_latency("rtc") == pytest.approx(0.05 + 3 * expert)  # the VJP per expert step
    assert p.chunk_latency("bid") == pytest.approx(2 * (0.05 + expert * (1 + 14 * 0.1)))  # 2 models, 15 samples
    assert PROFILES["pi05-4090"].chunk_latency("bid") == pytest.approx(2 * PROFILES["pi05-4090"].t_full)
    sched = HorizonAwareSchedule(30, 10)
    prof = PROFILES["pi05-4090"]
    counts = {m: compute_per_action(plan_mode(m, prof, sched), sched) for m in ("async", "rtc", "bid", "pir2")}
    s = {m: plan_mode(m, prof, sched).execution_horizon for m in counts}
    assert counts["async"] == {"backbone": 1 / s["async"], "expert": 10 / s["async"], "steps_per_call": 10}
    assert counts["rtc"]["expert"] == pytest.approx(30 / s["rtc"])
    assert counts["bid"] == {"backbone": 2 / s["bid"], "expert": 300 / s["bid"], "steps_per_call": 10}
    assert counts["pir2"] == {"backbone": 1 / s["pir2"], "expert": 1 / s["pir2"], "steps_per_call": 1}
    faster_plan = plan_mode("faster", prof, sched)
    assert compute_per_action(faster_plan, sched)["steps_per_call"] == sched.steps_to_finalize(
        faster_plan.delay, faster_plan.execution_horizon
    )


def test_the_staircase_training_rows():
    cfg = TrainConfig(data="", out="", mix_p=0, staircase_p=0.75, staircase_jitter=0.05, max_delay=6)
    draws = draw_training_times(np.random.default_rng(0), 400, cfg, 16)
    stair = draws["stair"]
    assert 0.65 < stair.mean() < 0.85 and (draws["delay"][~stair] == 0).all()
    tau = staircase_tokens(draws, 16)
    for row, d, st, rho in zip(tau, draws["delay"], stair, draws["rho"]):
        want = staircase(16, d) if st else np.full(16, rho)
        assert np.abs(row - want).max() <= (0.05 + 1e-6 if st else 1e-6)
        assert ((row >= 0) & (row <= 1)).all()
    draws["delay"][-3:], draws["stair"][-3:] = 4, True  # on-policy rows: the staircase at their recorded d
    assert np.abs(staircase_tokens(draws, 16)[-1] - staircase(16, 4)).max() <= 0.05 + 1e-6
    with pytest.raises(InvalidArgumentError, match="mix_p"):
        TrainConfig(data="", out="", mix_p=0.5, staircase_p=0.8)
    with pytest.raises(InvalidArgumentError, match="stop_at"):
        TrainConfig(data="", out="", steps=10, stop_at=11)


def test_a_policy_runs_pi_r2_call_after_call_and_bid_with_its_weak_policy(tiny):
    import copy

    from faster.runtime.inference import generate

    cfg = tiny.config
    obs = tiny.example_observation()
    d = 2
    carry = Carry()
    prefix = np.zeros((d, cfg.action_dim), np.float32)
    steps = []
    for k, step in enumerate((0, 2, 4)):  # the warm call, then calls exactly d steps apart
        produced = list(generate(tiny, obs, k, schedule="pir2", delay=d, prefix=prefix, seed=k, carry=carry, step=step))
        got = [p for p in produced if len(p.delivery.indices)]
        idx = [int(p.delivery.indices[0]) for p in got]
        steps.append({p.step for p in got})
        assert produced[-1].delivery.done and np.isfinite(np.concatenate([p.delivery.actions for p in got])).all()
        assert idx == (list(range(d, cfg.horizon)) if k == 0 else list(range(d, 2 * d)))
        prefix = np.concatenate([p.delivery.actions for p in got])[:d]  # what the robot runs next
    assert steps == [{cfg.num_steps}, {1}, {1}]  # a whole chunk, then one Euler step per call
    kind, _ = carry.rows_for(6, d)
    assert kind == "staircase" and carry.rows_for(7, d) is None
    # BID: one chosen chunk, every row final; without its weak policy it says what is missing
    prior = np.zeros((cfg.horizon - 3, cfg.action_dim), np.float32)
    with pytest.raises(InvalidArgumentError, match="weak policy"):
        tiny.stream(obs, delay=d, prefix=prior, horizon=3, schedule="bid", seed=0)
    strong = copy.copy(tiny)
    strong.weak_policy = tiny
    stream = strong.stream(obs, delay=d, prefix=prior, horizon=3, schedule="bid", seed=0)
    stream.run()
    chunk = stream.chunk()
    assert chunk.shape == (cfg.horizon, cfg.action_dim) and np.isfinite(chunk).all()
    assert not stream.report.early_stopped and stream.report.nfe == 2 * cfg.num_steps


def test_pi_r2_in_closed_loop_on_the_virtual_clock_never_stalls_after_its_start(tiny):
    from faster.runtime.client import RobotClient
    from faster.runtime.plan import client_config
    from faster.runtime.virtual_clock import VirtualClockBackend

    prof = LatencyProfile("hand", t_vlm=0.04, t_ae=0.01, t_full=0.14)
    plan = plan_mode("pir2", prof, tiny.schedule("has"))
    assert (plan.delay, plan.execution_horizon) == (2, 2)
    backend = VirtualClockBackend(tiny, prof, "pir2")
    client = RobotClient(client_config(plan, tiny), backend)
    obs = tiny.example_observation()
    ran = [client.tick(k, {**obs, "time": k / 30}).action is not None for k in range(40)]
    first = ran.index(True)
    assert all(ran[first:]), ran  # the warm call's chunk bridges to the first steady call
    assert [r["finish"] for r in backend.reports[:2]] == pytest.approx([0.04 + 0.1, 0.04 + 0.01])
    # only the warm call's first indices come after their step (it takes N steps), never dropped later
    assert client.stats.dropped_late == int(np.ceil(0.14 * 30)) - plan.delay == first - plan.delay
