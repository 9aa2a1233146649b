"""The virtual clock releases a real (tiny) policy's actions exactly when the profile says."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from faster.runtime.latency import PROFILES, LatencyProfile  # noqa: E402
from faster.runtime.messages import Request  # noqa: E402
from faster.runtime.modes import get_mode  # noqa: E402
from faster.runtime.virtual_clock import VirtualClockBackend  # noqa: E402


def request(policy, step=6, delay=2, horizon=3, prefix=True):
    obs = dict(policy.example_observation(), time=step / 30)
    p = np.zeros((delay, policy.config.action_dim), np.float32) if prefix and delay else None
    return Request(id=0, step=step, time=step / 30, observation=obs, delay=delay, prefix=p, horizon=horizon)


def test_streamed_actions_arrive_at_t_vlm_plus_step_times_t_ae(tiny):
    policy = tiny
    profile = LatencyProfile("hand", t_vlm=0.050, t_ae=0.010, t_full=0.2, network=0.002)
    backend = VirtualClockBackend(policy, profile, "faster")
    req = request(policy)
    backend.submit(req)
    finalize = policy.schedule("has").finalize_steps(2)
    t0 = req.time
    got = {}
    for now in np.arange(t0, t0 + 0.2, 0.001):
        for d in backend.poll(now):
            for i in d.indices:
                got[int(i)] = now
    assert sorted(got) == [2, 3, 4]  # early stop: exactly [d, d + s)
    for i, t in got.items():  # each index shows up on the first millisecond at or after its time
        due = t0 + 0.050 + finalize[i] * 0.010 + 0.002
        assert due - 1e-9 <= t < due + 0.001 + 1e-9
    assert backend.busy(t0 + 0.050 + finalize[4] * 0.010 - 1e-4)
    assert not backend.busy(t0 + 0.050 + finalize[4] * 0.010 + 1e-4)


@pytest.mark.parametrize("mode", ["sync", "async", "ttrtc", "rtc"])
def test_whole_chunk_modes_arrive_together_after_t_full(tiny, mode):
    policy = tiny
    profile = PROFILES["xvla-4060"]
    backend = VirtualClockBackend(policy, profile, mode)
    req = request(policy, delay=0 if mode in ("sync", "async") else 2, prefix=mode in ("ttrtc", "rtc"))
    backend.submit(req)
    due = req.time + profile.chunk_latency(get_mode(mode).schedule)
    assert backend.poll(due - 1e-6) == []
    (d,) = backend.poll(due + 1e-9)
    assert d.done and len(d.indices) == policy.config.horizon and np.isfinite(d.actions).all()
    if mode == "ttrtc":  # the prefix rows come back as sent
        np.testing.assert_allclose(d.actions[:2], 0.0, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["sync", "async", "rtc", "ttrtc", "faster"])
def test_a_short_seeded_closed_loop_evaluation_of_every_mode(mode, tiny_sim):
    from faster.runtime.plan import plan_mode
    from faster.studies.evaluation import evaluate_mode

    pol = tiny_sim
    profile = PROFILES["xvla-4090"]
    plan = plan_mode(mode, profile, pol.schedule("has"))
    out = evaluate_mode("reaction", plan, pol, profile, episodes=2, seed=3, progress=False)
    assert out["d"] == plan.delay and out["s"] == plan.execution_horizon
    assert len(out["scores"]) == 2 and 0 <= out["stall_fraction"] < 1
    lo, hi = out["reaction_bounds_ms"]
    for r in out["reaction_ms"]:  # inside the model's bounds, up to the control period's quantization
        assert lo - 1e-6 <= r <= hi + 1000 / 30 + 1e-6
    again = evaluate_mode("reaction", plan, pol, profile, episodes=2, seed=3, progress=False)
    assert again["scores"] == out["scores"] and again["reaction_ms"] == out["reaction_ms"]  # seeded
