"""The robot client's control loop against backends whose timing is known exactly (conftest's
scripted_backend, driven by run_ticks)."""

from __future__ import annotations

import numpy as np
import pytest

from faster.errors import InvalidArgumentError
from faster.runtime.client import ClientConfig, RobotClient

DT = 1.0 / 30.0


def test_async_switches_to_the_new_chunk_at_index_d(scripted_backend, run_ticks):
    # latency 2.5 periods: index i of a request at tick k is fresh only from i = 3 = ceil(2.5)
    client = RobotClient(ClientConfig("async", delay=3, execution_horizon=3, action_dim=2), scripted_backend(2.5 * DT))
    got = run_ticks(client, 12)
    # requests at ticks 0, 3, 6, 9; tick t >= 3 runs index 3 .. 5 of the request 3 ticks earlier
    assert got[:3] == [None, None, None]
    assert got[3:] == [3, 4, 5, 303, 304, 305, 603, 604, 605]
    assert [r.step for r in client.backend.requests] == [0, 3, 6, 9]
    # the 3 start-up ticks stall in every mode; after them async never stalls
    assert client.stats.stalls == 3 and client.stats.startup_stalls == 3 and client.stall_fraction == 0.0
    assert client.stats.chunk_switches == [3, 6, 9]


def test_sync_waits_for_its_chunk_then_runs_s_actions_from_index_0(scripted_backend, run_ticks):
    client = RobotClient(ClientConfig("sync", delay=0, execution_horizon=3, action_dim=2), scripted_backend(2.5 * DT))
    got = run_ticks(client, 14)
    # tick 0 asks, the chunk lands at t = 2.5 periods, runs at ticks 3, 4, 5; tick 6 asks again ...
    assert got == [None, None, None, 0, 1, 2, None, None, None, 600, 601, 602, None, None]
    assert [r.step for r in client.backend.requests] == [0, 6, 12]
    # after the 3 start-up ticks, sync stalls 5 of 11: its waits are the price of sync
    assert client.stats.startup_stalls == 3 and client.stall_fraction == pytest.approx(5 / 11)


def test_zero_latency_sync_acts_on_the_same_tick(scripted_backend, run_ticks):
    client = RobotClient(ClientConfig("sync", delay=0, execution_horizon=4, action_dim=2), scripted_backend(0.0))
    assert run_ticks(client, 8) == [0, 1, 2, 3, 400, 401, 402, 403]


def test_prefix_is_what_the_buffer_holds_for_the_delay_window(scripted_backend, run_ticks):
    client = RobotClient(ClientConfig("ttrtc", delay=3, execution_horizon=3, action_dim=2), scripted_backend(2.5 * DT))
    run_ticks(client, 7)
    first, second, third = client.backend.requests
    np.testing.assert_array_equal(first.prefix, np.full((3, 2), -1.0))  # nothing planned yet: hold
    # at tick 3 the plan for ticks 3, 4, 5 is request 0's indices 3, 4, 5
    np.testing.assert_array_equal(second.prefix[:, 0], [3, 4, 5])
    np.testing.assert_array_equal(third.prefix[:, 0], [303, 304, 305])
    assert RobotClient(ClientConfig("async", 3, 3, 2), scripted_backend(0.0))._trigger(0, {}, None).prefix is None


def test_streamed_actions_that_arrive_late_are_dropped_never_run(scripted_backend, run_ticks):
    # one action per 1.5 periods after a 0.5-period TTFA: index d + n arrives at 0.5 + 1.5 n periods,
    # later than its step d + n from n = 2 on: those are dropped and the robot stalls instead
    backend = scripted_backend(0.5 * DT, horizon=8, per_index=1.5 * DT)
    client = RobotClient(ClientConfig("faster", delay=1, execution_horizon=6, action_dim=2), backend)
    got = run_ticks(client, 8)
    assert got[1] == 1 and got[2] == 2  # index 1 at 0.5, index 2 at 2.0 periods: in time
    assert client.stats.dropped_late > 0
    for tick, a in enumerate(got):  # every executed action ran exactly at its own step
        if a is not None:
            assert tick == a // 100 + a % 100


def test_bad_configs_and_ticks(scripted_backend):
    with pytest.raises(InvalidArgumentError, match="unknown mode"):
        ClientConfig("fast", 1, 1, 2)
    with pytest.raises(InvalidArgumentError, match="delay is 0"):
        ClientConfig("sync", 2, 3, 2)
    with pytest.raises(InvalidArgumentError):
        ClientConfig("async", 1, 0, 2)
    client = RobotClient(ClientConfig("async", 0, 1, 2), scripted_backend(0.0))
    client.tick(3, {"time": 0.1})
    with pytest.raises(InvalidArgumentError, match="must increase"):
        client.tick(3, {"time": 0.1})
