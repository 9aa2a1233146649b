"""The deadline mode end to end: the policy streams each index after the steps its deadline
schedule gives it, the server takes the timing on the wire, and on the virtual clock every action
of [d, d + s) reaches the robot by its tick, with FASTER's d and s."""

import numpy as np
import pytest

import faster
from faster.errors import InvalidArgumentError
from faster.runtime.latency import LatencyProfile

TIMING = {"dt_ctrl": 1 / 30, "t_vlm": 0.05, "t_ae": 0.004, "margin": 0.002}


def _obs(policy):
    return dict(policy.example_observation(0), time=0.0)


def test_the_policy_streams_each_index_after_its_deadline_steps(tiny):
    h, d, s = tiny.config.horizon, 2, 4
    prefix = np.zeros((d, tiny.config.action_dim), np.float32)
    sched = tiny.schedule("deadline", TIMING, s)
    assert sched.kind == "deadline" and sched.timing == {**TIMING, "execution_horizon": s}
    assert tiny.schedule("deadline") is tiny.schedule("has")  # without a timing: the HAS it plans from
    events = list(tiny.stream(_obs(tiny), d, prefix, s, "deadline", seed=1, timing=TIMING))
    steps = sched.finalize_steps(d)
    assert [e.index for e in events] == sorted(e.index for e in events)
    assert {e.index: e.step for e in events} == {
        i: int(steps[i]) for i in range(d, h) if steps[i] <= max(steps[d : d + s])
    }
    has = list(tiny.stream(_obs(tiny), d, prefix, s, "has", seed=1))
    assert events[0].step > has[0].step  # index d gets more than HAS's one step where its tick allows
    with pytest.raises(InvalidArgumentError, match="only with it"):
        tiny.stream(_obs(tiny), d, prefix, s, "deadline", seed=1)
    with pytest.raises(InvalidArgumentError, match="only with it"):
        tiny.stream(_obs(tiny), d, prefix, s, "has", seed=1, timing=TIMING)
    with pytest.raises(InvalidArgumentError, match="exactly"):
        tiny.stream(_obs(tiny), d, prefix, s, "deadline", seed=1, timing={"t_vlm": 0.1})


def test_the_server_runs_a_deadline_request_from_its_timing(tiny):
    d, s = 2, 4
    prefix = np.zeros((d, tiny.config.action_dim), np.float32)
    steps = tiny.schedule("deadline", TIMING, s).steps_to_finalize(d, s)
    with faster.PolicyServer(tiny, faster.ServerConfig(port=0)) as srv, faster.PolicyClient(srv.uri) as client:
        assert "deadline" in client.metadata["schedules"] and "timing" in client.metadata["control_fields"]
        got = [
            i
            for i, _, _ in client.stream(
                _obs(tiny), schedule="deadline", delay=d, prefix=prefix, horizon=s, timing=TIMING, seed=3
            )
        ]
        assert got[:s] == list(range(d, d + s)) and client.last_final.timing.steps == steps
        with pytest.raises(faster.ProtocolError, match="needs a timing") as err:  # the client checks it first
            list(client.stream(_obs(tiny), schedule="deadline", delay=d, prefix=prefix, horizon=s))
        assert err.value.code == "bad_argument"


def test_on_the_virtual_clock_deadline_keeps_fasters_plan_and_every_action_is_on_time(tiny):
    from faster.runtime.client import RobotClient
    from faster.runtime.plan import client_config, plan_mode
    from faster.runtime.virtual_clock import VirtualClockBackend

    prof = LatencyProfile("slowish", t_vlm=0.06, t_ae=0.006, t_full=0.12)
    plan = plan_mode("deadline", prof, tiny.schedule("deadline"))
    fplan = plan_mode("faster", prof, tiny.schedule("has"))
    assert (plan.delay, plan.execution_horizon) == (fplan.delay, fplan.execution_horizon)
    cfg = client_config(plan, tiny)
    backend = VirtualClockBackend(tiny, prof, "deadline", seed=0)
    client = RobotClient(cfg, backend)
    ran = [client.tick(k, dict(_obs(tiny), time=k * cfg.dt_ctrl)).action is not None for k in range(40)]
    assert client.stats.stalls == client.stats.startup_stalls == plan.delay  # on time after the first request
    assert all(ran[plan.delay :]) and client.stats.dropped_late == 0
    sched = tiny.schedule("deadline", cfg.request_timing(), plan.execution_horizon)
    k = sched.steps_to_finalize(plan.delay, plan.execution_horizon)
    assert k > tiny.schedule("has").steps_to_finalize(plan.delay, plan.execution_horizon)  # it used the slack
    for r in backend.reports[1:]:  # each request ends before the next one is due
        assert r["finish"] == pytest.approx(prof.t_vlm + k * prof.t_ae)
        assert r["finish"] <= plan.execution_horizon * cfg.dt_ctrl


def test_the_timing_estimator_takes_a_high_percentile_after_its_warm_up():
    from faster.runtime.timing import NO_SLACK, TimingEstimator, TimingEstimatorConfig, timing_sample

    # a request sent at 0: its first action final after step 2 at 0.07 s, its last (step 6) at 0.11 s
    assert timing_sample(0.07, 0.11, 6, 2) == pytest.approx((0.05, 0.01))
    assert timing_sample(0.07, 0.07, 2, 2) is None  # no step after the first action: nothing to time
    assert timing_sample(0.07, 0.07, 2, 2, t_ae=0.01) == pytest.approx((0.05, 0.01))  # ... but a known step
    initial = {"t_vlm": 0.2, "t_ae": 0.02, "margin": 0.004}
    assert TimingEstimator(initial, TimingEstimatorConfig(cautious=False)).timing == initial
    est = TimingEstimator(initial, TimingEstimatorConfig(window=4, warmup=1, percentile=90))
    assert est.timing == {**initial, "t_vlm": NO_SLACK}  # no slack until a sample: HAS exactly
    est.add(9.0, 9.0)  # the warm-up: left out
    assert est.samples == 0
    for v in (0.05, 0.06, 0.07, 0.08, 0.09):  # the window keeps the last 4
        est.add(v, v / 10)
    got = est.timing
    assert got["t_vlm"] == pytest.approx(np.percentile([0.06, 0.07, 0.08, 0.09], 90))
    assert got["t_ae"] == pytest.approx(np.percentile([0.006, 0.007, 0.008, 0.009], 90)) and got["margin"] == 0.002
    with pytest.raises(InvalidArgumentError):
        TimingEstimatorConfig(percentile=0)
    no_slack = faster.DeadlineSchedule(
        30, 10, dt_ctrl=1 / 30, t_vlm=NO_SLACK, t_ae=0.02, margin=0.0, execution_horizon=9
    )
    np.testing.assert_array_equal(no_slack.timestep_table(5), faster.HorizonAwareSchedule(30, 10).timestep_table(5))


@pytest.mark.slow
def test_on_the_wall_clock_the_client_measures_the_timing_it_plans_with(tiny):
    """A server padded to a profile: the robot's online estimate is the percentile of what the
    server reported (its step, its queue and backbone pass, the wire on top), never under the
    profile's pace, and replaces the initial guess."""
    from faster.runtime.client import RobotClient
    from faster.runtime.plan import client_config, plan_mode
    from faster.runtime.timing import TimingEstimatorConfig
    from faster.runtime.wall_clock import pace
    from faster.serving.ws_client import WebsocketBackend

    prof = LatencyProfile("slowish", t_vlm=0.06, t_ae=0.008, t_full=0.14)
    plan = plan_mode("deadline", prof, tiny.schedule("deadline"))
    start = {"t_vlm": 0.2, "t_ae": 0.05, "margin": 0.002}  # a wrong guess: the estimate replaces it
    cfg = client_config(plan, tiny, adapt_timing=TimingEstimatorConfig(warmup=1))
    cfg = type(cfg)(**{**cfg.__dict__, "timing": start})
    with faster.PolicyServer(tiny, faster.ServerConfig(port=0), pad=prof) as srv:
        backend = WebsocketBackend(srv.uri, "deadline", request_timeout=5.0)
        client = RobotClient(cfg, backend)
        try:
            backend.start()
            k = 0
            while client.timing_estimator.samples < 4 and k < 300:
                pace(backend, k, cfg.dt_ctrl)
                client.tick(k, dict(_obs(tiny), time=k * cfg.dt_ctrl))
                k += 1
        finally:
            backend.close()
    est = client.timing_estimator.timing
    served = [r for r in backend.reports if "server" in r]  # (not the one in flight at the close)
    kept = [r for r in served if r.get("t_ae") is not None][1:][-16:]  # after the warm-up, the window
    q = cfg.adapt_timing.percentile
    assert est["t_ae"] == pytest.approx(np.percentile([r["server"]["expert_ms"] / 1e3 for r in kept], q))
    assert est["t_vlm"] == pytest.approx(np.percentile([r["t_vlm"] for r in kept], q))
    for r in kept:  # the padded pace is a floor of what the client measures; the wire adds to t_vlm
        t = r["server"]
        assert t["expert_ms"] >= prof.t_ae * 1e3 * 0.99 and r["t_vlm"] >= (t["queue_ms"] + t["backbone_ms"]) / 1e3
        assert t["backbone_ms"] >= prof.t_vlm * 1e3 * 0.99
    assert est != start and est["margin"] == 0.002
    assert len(served) >= 5 and all("expert_ms" in r["server"] and "backbone_ms" in r["server"] for r in served)
