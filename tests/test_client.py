"""The robot client's control loop against backends whose timing is known exactly."""

from __future__ import annotations

import numpy as np
import pytest

from faster.errors import InvalidArgumentError
from faster.runtime.client import ClientConfig, RobotClient
from faster.runtime.messages import Delivery

DT = 1.0 / 30.0


class ScriptedBackend:
    """Chunk index i of request r is the action [100 * r.step + i, r.id]; each index becomes
    available ``latency + i * per_index`` after the request (``per_index`` None: all at once)."""

    def __init__(self, latency: float, horizon: int = 12, per_index: float | None = None, dim: int = 2):
        self.latency, self.horizon, self.per_index, self.dim = latency, horizon, per_index, dim
        self.pending: list[tuple[float, Delivery]] = []
        self.busy_until = -1.0
        self.requests = []

    def submit(self, request):
        self.requests.append(request)
        chunk = np.array([[100 * request.step + i, request.id] for i in range(self.horizon)], np.float32)
        t0 = request.step * DT
        if self.per_index is None:
            self.pending.append((t0 + self.latency, Delivery(request.id, np.arange(self.horizon), chunk, True)))
            self.busy_until = t0 + self.latency
        else:
            idx = list(range(request.delay, self.horizon))
            for n, i in enumerate(idx):
                t = t0 + self.latency + n * self.per_index
                self.pending.append((t, Delivery(request.id, np.array([i]), chunk[i:i + 1], n == len(idx) - 1)))
            self.busy_until = t0 + self.latency + (len(idx) - 1) * self.per_index

    def poll(self, now):
        ready = [d for t, d in self.pending if t <= now + 1e-12]
        self.pending = [(t, d) for t, d in self.pending if t > now + 1e-12]
        return ready

    def busy(self, now):
        return now < self.busy_until - 1e-12


def run(client, ticks):
    out = []
    for k in range(ticks):
        r = client.tick(k, {"time": k * DT}, hold=np.full(2, -1.0, np.float32))
        out.append(None if r.action is None else int(r.action[0]))
    return out


def test_async_switches_to_the_new_chunk_at_index_d():
    # latency 2.5 periods: index i of a request at tick k is fresh only from i = 3 = ceil(2.5)
    client = RobotClient(ClientConfig("async", delay=3, execution_horizon=3, action_dim=2), ScriptedBackend(2.5 * DT))
    got = run(client, 12)
    # requests at ticks 0, 3, 6, 9; tick t >= 3 runs index 3 .. 5 of the request 3 ticks earlier
    assert got[:3] == [None, None, None]
    assert got[3:] == [3, 4, 5, 303, 304, 305, 603, 604, 605]
    assert [r.step for r in client.backend.requests] == [0, 3, 6, 9]
    # the 3 start-up ticks stall in every mode; after them async never stalls
    assert client.stats.stalls == 3 and client.stats.startup_stalls == 3 and client.stall_fraction == 0.0
    assert client.stats.chunk_switches == [3, 6, 9]


def test_sync_waits_for_its_chunk_then_runs_s_actions_from_index_0():
    client = RobotClient(ClientConfig("sync", delay=0, execution_horizon=3, action_dim=2), ScriptedBackend(2.5 * DT))
    got = run(client, 14)
    # tick 0 asks, the chunk lands at t = 2.5 periods, runs at ticks 3, 4, 5; tick 6 asks again ...
    assert got == [None, None, None, 0, 1, 2, None, None, None, 600, 601, 602, None, None]
    assert [r.step for r in client.backend.requests] == [0, 6, 12]
    # after the 3 start-up ticks, sync stalls 5 of 11: its waits are the price of sync
    assert client.stats.startup_stalls == 3 and client.stall_fraction == pytest.approx(5 / 11)


def test_zero_latency_sync_acts_on_the_same_tick():
    client = RobotClient(ClientConfig("sync", delay=0, execution_horizon=4, action_dim=2), ScriptedBackend(0.0))
    assert run(client, 8) == [0, 1, 2, 3, 400, 401, 402, 403]


def test_prefix_is_what_the_buffer_holds_for_the_delay_window():
    client = RobotClient(ClientConfig("ttrtc", delay=3, execution_horizon=3, action_dim=2), ScriptedBackend(2.5 * DT))
    run(client, 7)
    first, second, third = client.backend.requests
    np.testing.assert_array_equal(first.prefix, np.full((3, 2), -1.0))  # nothing planned yet: hold
    # at tick 3 the plan for ticks 3, 4, 5 is request 0's indices 3, 4, 5
    np.testing.assert_array_equal(second.prefix[:, 0], [3, 4, 5])
    np.testing.assert_array_equal(third.prefix[:, 0], [303, 304, 305])
    assert RobotClient(ClientConfig("async", 3, 3, 2), ScriptedBackend(0.0))._trigger(0, {}, None).prefix is None


def test_streamed_actions_that_arrive_late_are_dropped_never_run():
    # one action per 1.5 periods after a 0.5-period TTFA: index d + n arrives at 0.5 + 1.5 n periods,
    # later than its step d + n from n = 2 on: those are dropped and the robot stalls instead
    backend = ScriptedBackend(0.5 * DT, horizon=8, per_index=1.5 * DT)
    client = RobotClient(ClientConfig("faster", delay=1, execution_horizon=6, action_dim=2), backend)
    got = run(client, 8)
    assert got[1] == 1 and got[2] == 2  # index 1 at 0.5, index 2 at 2.0 periods: in time
    assert client.stats.dropped_late > 0
    for tick, a in enumerate(got):  # every executed action ran exactly at its own step
        if a is not None:
            assert tick == a // 100 + a % 100


def test_bad_configs_and_ticks():
    with pytest.raises(InvalidArgumentError, match="unknown mode"):
        ClientConfig("fast", 1, 1, 2)
    with pytest.raises(InvalidArgumentError, match="delay is 0"):
        ClientConfig("sync", 2, 3, 2)
    with pytest.raises(InvalidArgumentError):
        ClientConfig("async", 1, 0, 2)
    client = RobotClient(ClientConfig("async", 0, 1, 2), ScriptedBackend(0.0))
    client.tick(3, {"time": 0.1})
    with pytest.raises(InvalidArgumentError, match="must increase"):
        client.tick(3, {"time": 0.1})
