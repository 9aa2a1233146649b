"""The websocket server and its clients: real websockets on loopback (issue 6)."""

import threading
import time
import urllib.error
import urllib.request

import msgpack
import numpy as np
import pytest

from faster.errors import InvalidArgumentError, ServerError
from faster.policy import load_policy
from faster.runtime.latency import LatencyProfile
from faster.serving.protocol import FinalFrame, ReplyTiming, packb, unpackb
from faster.serving.server import PolicyServer, ServerConfig
from faster.serving.ws_client import PolicyClient, wire_request


@pytest.fixture(scope="module")
def server(tiny):
    with PolicyServer(tiny, ServerConfig(port=0, max_message_bytes=64 << 10)) as srv:
        yield srv


def _obs(policy, seed=0):
    return dict(policy.example_observation(seed), time=0.0)


def _prefix(policy, d):
    return np.full((d, policy.config.action_dim), 0.1, np.float32)


# ---------------------------------------------------------------------------- handshake
def test_metadata_frame_and_healthz(server, tiny):
    with PolicyClient(server.uri) as c:
        m = c.metadata
    cfg = tiny.config
    assert (m["action_dim"], m["horizon"], m["steps"], m["control_rate"]) == (
        cfg.action_dim,
        cfg.horizon,
        cfg.num_steps,
        30.0,
    )
    assert m["schedule"] == tiny.default_schedule
    spec = m["observation_spec"]
    assert spec["images"] == {
        "shape": [cfg.num_cameras, cfg.image_size, cfg.image_size, 3],
        "dtype": "uint8",
        "required": True,
    }
    assert spec["state"]["shape"] == [cfg.state_dim] and spec["state"]["dtype"] == "float32"
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5) as r:
        assert r.status == 200


def test_token_auth_is_checked(tiny):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    with PolicyServer(tiny, ServerConfig(port=0, token="s3cret")) as srv:
        for token in (None, "wrong"):
            with pytest.raises(ServerError) as err:
                PolicyClient(srv.uri, token=token)
            assert "401" in str(err.value)
        with PolicyClient(srv.uri, token="s3cret") as c:  # Authorization: Bearer
            assert c.infer(_obs(tiny))["valid"] == tiny.config.horizon
        with PolicyClient(srv.uri + "/?token=s3cret") as c:
            assert c.metadata["horizon"] == tiny.config.horizon
        reply = WebsocketClientPolicy(srv.uri, api_key="s3cret").infer(_obs(tiny))
        assert reply["actions"].shape[0] == tiny.config.horizon
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/healthz", timeout=5) as r:  # no token needed
            assert r.status == 200
        assert srv.stats.errors["unauthorized"] == 2


# ------------------------------------------------------------------------------ chunk mode
def test_an_unchanged_openpi_client_gets_a_chunk(server, tiny):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    client = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    assert client.get_server_metadata()["horizon"] == tiny.config.horizon
    obs = {k: v for k, v in _obs(tiny).items() if k != "time"}
    reply = client.infer(obs)
    assert reply["actions"].shape == (tiny.config.horizon, tiny.config.action_dim)
    assert reply["actions"].dtype == np.float32 and np.isfinite(reply["actions"]).all()
    assert reply["server_timing"]["infer_ms"] > 0


def test_chunk_mode_returns_the_policys_chunk_and_only_final_actions(server, tiny):
    obs = _obs(tiny)
    with PolicyClient(server.uri) as c:
        reply = c.infer(obs, schedule="constant", seed=7)
        np.testing.assert_array_equal(reply["actions"], tiny.infer(obs, schedule="constant", seed=7))
        # with an early stop the unfinished tail is cut off, never sent
        d, s = 2, 3
        stopped = c.infer(obs, schedule="has", delay=d, prefix=_prefix(tiny, d), horizon=s, seed=7)
    assert stopped["timing"]["early_stopped"]
    assert d + s <= stopped["valid"] < tiny.config.horizon
    assert stopped["actions"].shape == (stopped["valid"], tiny.config.action_dim)
    assert np.isfinite(stopped["actions"]).all()
    np.testing.assert_array_equal(stopped["actions"][:d], _prefix(tiny, d))


# ------------------------------------------------------------------------------ streaming
def test_streaming_sends_each_final_action_with_its_index(server, tiny):
    obs = _obs(tiny)
    d, s = 2, 4
    local = tiny.stream(obs, delay=d, prefix=_prefix(tiny, d), horizon=s, schedule="has", seed=3)
    expected = {e.index: e.action for e in local}
    with PolicyClient(server.uri) as c:
        t0 = time.time()
        got = list(c.stream(obs, schedule="has", delay=d, prefix=_prefix(tiny, d), horizon=s, seed=3))
        final = c.last_final
    indices = [i for i, _, _ in got]
    assert indices == sorted(expected) and indices[0] == d and set(range(d, d + s)) <= set(indices)
    for i, a, t in got:
        np.testing.assert_array_equal(a, expected[i])
        assert t >= t0
    assert [t for _, _, t in got] == sorted(t for _, _, t in got)  # finalized in order of the stream
    assert isinstance(final, FinalFrame) and not final.chunk and final.valid == len(got)
    assert final.timing.early_stopped and final.timing.steps == local.report.nfe
    assert final.timing.ttfa_ms <= final.timing.total_ms


# ------------------------------------------------------------------------------ bad input
def _ndarray_map(data: bytes, dtype: str, shape):
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": list(shape)}


def _bad_frames(policy):
    obs = _obs(policy)
    good = wire_request(obs, 99)
    cfg = policy.config

    def with_(**fields):
        return packb({**good, **fields})

    def raw(msg):
        return msgpack.packb(msg, use_bin_type=True)

    state = np.zeros(cfg.state_dim, np.float32)
    return {
        "bad_frame": b"\xc1\x00 not msgpack",
        "text_frame": "a text frame",
        "bad_type": packb([1, 2, 3]),
        "bad_array": raw(
            {
                **{k: v for k, v in good.items() if k != "state"},
                "images": _ndarray_map(obs["images"].tobytes(), "|u1", obs["images"].shape),
                "state": _ndarray_map(b"\x00" * 8, "|O", [1]),
            }
        ),
        "bad_array:shape": raw(
            {k: v for k, v in good.items() if k not in ("images", "state")}
            | {
                "images": _ndarray_map(obs["images"].tobytes()[:-3], "|u1", obs["images"].shape),
                "state": _ndarray_map(state.tobytes(), "<f4", state.shape),
            }
        ),
        "missing_field": packb({k: v for k, v in good.items() if k != "state"}),
        "unknown_field": with_(gripper_force=1.0),
        "bad_shape": with_(images=np.zeros((1, cfg.image_size + 1, cfg.image_size, 3), np.uint8)),
        "non_finite": with_(state=np.full(cfg.state_dim, np.nan, np.float32)),
        "bad_delay": with_(delay=3, action_prefix=_prefix(policy, 2)),
        "too_large": with_(prompt="x" * (80 << 10)),
        "bad_argument:schedule": with_(schedule=np.arange(3)),
        "bad_type:stream": with_(stream=1),
        "bad_delay:prefix": with_(delay=None, action_prefix=_prefix(policy, cfg.horizon)),
        "bad_dtype:prompt": with_(prompt=np.zeros(3, np.float32)),
        # the scalars may be 0-d arrays (the spec's shape []), but only finite numbers and one string
        "bad_type:time": with_(time=np.array(np.nan)),
        "bad_type:time_shape": with_(time=np.array([0.5])),
        "bad_type:time_dtype": with_(time=np.array("0.5")),
        "bad_shape:prompt": with_(prompt=np.array(["pick", "place"])),
        "bad_dtype:prompt_0d": with_(prompt=np.array(1.0)),
        "bad_argument:prompt_utf8": with_(prompt=np.array(b"\xff\xfe")),
    }


def test_every_bad_frame_gets_an_error_frame_and_the_server_keeps_serving(server, tiny):
    frames = _bad_frames(tiny)
    obs = _obs(tiny)
    with PolicyClient(server.uri) as c, PolicyClient(server.uri) as other:
        for name, frame in frames.items():
            before = server.stats.requests
            reply = c.send_raw(frame)
            assert set(reply["error"]) == {"code", "message"}, name
            assert reply["error"]["code"] == name.split(":")[0], (name, reply)
            assert server.stats.requests == before  # nothing of it runs
            # the same connection and another one keep being served
            assert c.infer(obs)["valid"] == tiny.config.horizon
            assert other.infer(obs)["valid"] == tiny.config.horizon


def test_the_client_refuses_what_the_server_would_refuse_before_sending(server, tiny):
    """No silent fixes: a delay without its prefix, a negative or non-integer delay, a prefix of the
    wrong length or width, a schedule the policy does not run, an execution horizon out of range
    raise the server's own error (code and message) in PolicyClient, and nothing is sent; the same
    control fields sent raw get that error from the server."""
    from faster.errors import ProtocolError

    cfg, obs = tiny.config, _obs(tiny)
    cases = {
        "delay without its prefix": dict(delay=3),
        "a negative delay": dict(delay=-1),
        "a negative delay with a prefix": dict(delay=-1, prefix=_prefix(tiny, 2)),
        "a non-integer delay": dict(delay=2.5, prefix=_prefix(tiny, 2)),
        "a prefix shorter than the delay": dict(delay=3, prefix=_prefix(tiny, 2)),
        "a prefix of the wrong width": dict(delay=2, prefix=np.zeros((2, cfg.action_dim + 1), np.float32)),
        "a delay past H": dict(delay=cfg.horizon, prefix=_prefix(tiny, cfg.horizon)),
        "a schedule the policy does not run": dict(schedule="no-such-schedule"),
        "an execution horizon of 0": dict(horizon=0),
        "a non-integer execution horizon": dict(horizon=2.5),
        "a non-integer seed": dict(seed=0.5),
        "an execution horizon past H - d": dict(delay=2, prefix=_prefix(tiny, 2), horizon=cfg.horizon - 1),
    }
    with PolicyClient(server.uri) as c:
        sent = []
        send = c._ws.send
        c._ws.send = lambda data: (sent.append(data), send(data))[1]
        for name, control in cases.items():
            with pytest.raises(ProtocolError) as refused:
                c.infer(obs, **control)
            with pytest.raises(ProtocolError):
                next(c.stream(obs, **control))
            assert sent == [], name  # refused before sending
            reply = c.send_raw(packb(wire_request(obs, 99, **control)))["error"]
            sent.clear()
            assert (refused.value.code, refused.value.message) == (reply["code"], reply["message"]), name
        assert c.infer(obs)["valid"] == cfg.horizon  # the connection is fine
        assert c.infer(obs, delay=2, prefix=_prefix(tiny, 2))["valid"] == cfg.horizon  # and a good delay runs


def test_time_and_prompt_may_be_0d_arrays_as_the_observation_spec_says(server, tiny):
    from faster.errors import ProtocolError
    from faster.serving.protocol import parse_request

    obs = _obs(tiny)
    assert server.metadata.observation_spec["time"]["shape"] == []
    variants = [
        {"time": np.array(0.25), "prompt": np.array(obs["prompt"])},  # as built from the spec
        {"time": np.array(3, np.int64), "prompt": np.array(obs["prompt"].encode())},  # a bytes array
        {"time": np.float32(0.25), "prompt": np.str_(obs["prompt"])},
    ]  # numpy scalars
    with PolicyClient(server.uri) as c:
        expected = c.infer(obs, seed=5)["actions"]
        for k, fields in enumerate(variants):
            frame = packb({**wire_request(obs, 100 + k, seed=5), **fields})
            msg = unpackb(frame)
            assert isinstance(msg["time"], (np.ndarray, np.float32)) and not isinstance(msg["time"], float)
            assert parse_request(msg, tiny).request_id == 100 + k
            reply = c.send_raw(frame)  # as a client that builds its observation from the spec sends it
            assert reply["request_id"] == 100 + k and "error" not in reply, reply
            np.testing.assert_array_equal(reply["actions"], expected)  # the same prompt, the same chunk
    for t in (np.array(np.inf), np.array([[1.0]]), np.array(True), True, "1.0"):
        with pytest.raises(ProtocolError, match="time must be a finite number") as err:
            parse_request(unpackb(packb(wire_request({**obs, "time": t}, 1))), tiny)
        assert err.value.code == "bad_type"


def test_the_protocol_round_trips_numpy_and_refuses_object_arrays():
    from faster.errors import DTypeError

    x = {"a": np.arange(6, dtype=np.int16).reshape(2, 3), "b": np.float64(2.5), "c": [np.zeros(0, np.float32)]}
    y = unpackb(packb(x))
    np.testing.assert_array_equal(y["a"], x["a"])
    assert y["a"].dtype == np.int16 and y["a"].flags.writeable and y["b"] == 2.5 and y["c"][0].shape == (0,)
    with pytest.raises(DTypeError):
        packb({"a": np.array([object()])})
    with pytest.raises(DTypeError):
        packb({"a": np.zeros(2, np.complex64)})


# ------------------------------------------------------------------------ queueing, faults
# These tests keep a request in flight with PolicyServer.hold (the model stalls until release),
# not with a padded latency that a slow machine could outlast: each waits for the event it needs.
def _jobs(srv):
    """The jobs (waiting or running) of the server's one connection, by request id."""
    (conn,) = srv._connections
    return sorted(conn.jobs, key=lambda job: job.request.request_id)


def test_a_client_that_leaves_mid_stream_cancels_its_generation(tiny, wait_until):
    with PolicyServer(tiny, ServerConfig(port=0)) as srv:
        obs = _obs(tiny)
        srv.hold(rounds=1)  # one Euler step: HAS's first action is final, the rest are not
        leaver = PolicyClient(srv.uri)
        events = leaver.stream(obs, schedule="has")
        first = next(events)
        assert first[0] == 0  # the first action is out; the rest are still being denoised
        assert srv.held.wait(10)
        (job,) = _jobs(srv)
        leaver.close()
        wait_until(job.cancel.is_set, 10, "the server to see the client leave")
        srv.release()
        with PolicyClient(srv.uri) as c:
            assert c.infer(obs, schedule="constant")["valid"] == tiny.config.horizon
        wait_until(lambda: srv.stats.cancelled >= 1, 10, "the server to cancel the left stream")
        assert srv.stats.cancelled == 1 and srv.stats.completed == 1  # only the second request ran to the end


def test_a_stale_reply_is_never_taken_for_the_next_one(tiny):
    with PolicyServer(tiny, ServerConfig(port=0)) as srv, PolicyClient(srv.uri) as c:
        obs = _obs(tiny)
        srv.hold()
        with pytest.raises(TimeoutError):
            c.infer(obs, timeout=0.05, schedule="constant", seed=1)  # its reply comes later ...
        srv.release()
        reply = c.infer(obs, schedule="constant", seed=2)  # ... and is not this one's
        assert reply["request_id"] == 1
        np.testing.assert_array_equal(reply["actions"], tiny.infer(obs, schedule="constant", seed=2))


def test_a_cancel_frame_stops_a_request(tiny, wait_until):
    with PolicyServer(tiny, ServerConfig(port=0)) as srv, PolicyClient(srv.uri) as c:
        obs = _obs(tiny)
        srv.hold(rounds=1)  # 0 has made one Euler step when the cancellations come
        for rid in (0, 1):  # 1 waits behind 0
            c._ws.send(packb(wire_request(obs, rid, schedule="constant")))
        wait_until(lambda: srv.stats.requests >= 2, 10, "the server to take both requests")
        assert srv.held.wait(10)
        jobs = _jobs(srv)
        c._ws.send(packb({"cancel": 1}))
        c._ws.send(packb({"cancel": 0}))
        wait_until(lambda: all(job.cancel.is_set() for job in jobs), 10, "the server to read both cancellations")
        srv.release()
        assert c.infer(obs, schedule="constant")["request_id"] == 0  # PolicyClient's own ids start at 0 ...
        # ... and no frame of the two cancelled requests came before its reply
        assert srv.stats.cancelled == 2 and srv.stats.completed == 1


def test_requests_of_several_clients_are_served_round_robin(tiny, wait_until):
    with PolicyServer(tiny, ServerConfig(port=0, max_queued=4)) as srv:
        obs = _obs(tiny)
        srv.hold(rounds=1)  # a's first request has begun when b's comes
        a, b = PolicyClient(srv.uri), PolicyClient(srv.uri)
        for rid in range(3):  # a pipelines three requests
            a._ws.send(packb(wire_request(obs, rid, schedule="constant")))
        wait_until(lambda: srv.stats.requests >= 3, 10, "the server to take a's three requests")
        assert srv.held.wait(10)
        b._ws.send(packb(wire_request(obs, 0, schedule="constant")))
        wait_until(lambda: srv.stats.requests >= 4, 10, "the server to take b's request")
        srv.release()
        done_a = [unpackb(a._ws.recv(timeout=30))["finalized_at"] for _ in range(3)]
        done_b = unpackb(b._ws.recv(timeout=30))["finalized_at"]
        a.close(), b.close()
    # b's request joins a's first one step later: done after it, before a's second (a connection's
    # requests run one at a time), so it does not wait for all of a's
    assert done_a[0] < done_b < done_a[1] < done_a[2]


def test_a_late_server_is_waited_for(tiny):
    import socket

    from faster.serving.ws_client import WebsocketBackend

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    backend = WebsocketBackend(f"ws://127.0.0.1:{port}", "faster", connect_timeout=None, backoff=(0.02, 0.1))
    try:
        assert backend.busy(0.0) and not backend.connected
        with pytest.raises(ServerError):
            backend.wait_connected(0.2)
        with PolicyServer(tiny, ServerConfig(port=port)):
            backend.wait_connected(10)
            assert not backend.busy(0.0) and backend.metadata["horizon"] == tiny.config.horizon
    finally:
        backend.close()


def _run_robot(policy, uri_of, ticks, mode="faster", d=2, s=4, events=None, dt=1 / 30, until=None, capacity=4096):
    """A real-time robot loop over a WebsocketBackend; ``events``: {tick: callable} run before
    that tick (kill / restart the server); ``until(backend)``: after ``ticks``, run on until it
    holds (at most 30 s more). Returns the client, the backend and the executed (tick, action)."""
    from faster.runtime.client import ClientConfig, RobotClient
    from faster.runtime.wall_clock import pace
    from faster.serving.ws_client import WebsocketBackend

    backend = WebsocketBackend(uri_of(), mode, request_timeout=1.0, backoff=(0.02, 0.2))
    client = RobotClient(ClientConfig(mode, d, s, policy.config.action_dim, dt_ctrl=dt), backend, capacity=capacity)
    executed = []
    hold = np.zeros(policy.config.action_dim, np.float32)
    try:
        backend.start()
        k = 0
        while k < ticks or (until is not None and not until(backend) and k < ticks + int(30 / dt)):
            if events and k in events:
                events[k]()
            pace(backend, k, dt)
            r = client.tick(k, dict(policy.example_observation(k % 3), time=k * dt), hold=hold)
            if r.action is not None:
                executed.append((k, r.action))
            k += 1
    finally:
        backend.close()
    return client, backend, executed


@pytest.mark.slow
def test_the_robot_holds_reconnects_and_resumes_when_the_server_is_killed_and_restarted():
    from faster.studies.demo import ServerProcess

    policy = load_policy("reaction")  # the client side needs its shapes only
    box = {"server": ServerProcess("reaction")}
    port = box["server"].port
    restarted = threading.Event()

    def kill():  # SIGKILL: no close frame, the socket just goes away
        box["server"].kill()

    def restart():
        def run():
            box["server"] = ServerProcess("reaction", port=port)
            restarted.set()

        threading.Thread(target=run, daemon=True).start()

    try:
        reconnected_at = []

        def back(backend):  # run 60 ticks past the reconnection
            if backend.counts["connects"] == 2 and not reconnected_at:
                reconnected_at.append(backend.now())
            return bool(reconnected_at) and backend.now() > reconnected_at[0] + 2.0

        client, backend, executed = _run_robot(
            policy, lambda: f"ws://127.0.0.1:{port}", 120, d=5, s=10, events={40: kill, 60: restart}, until=back
        )
    finally:
        box["server"].stop()
    assert restarted.is_set()
    ticks = [k for k, _ in executed]
    assert backend.counts["connects"] == 2 and backend.counts["disconnects"] == 1
    resumed = [k for k in ticks if k * (1 / 30) > reconnected_at[0]]
    assert any(k < 40 for k in ticks) and len(resumed) > 30  # it ran, and resumed after the restart
    held = [k for k in range(55, 80) if k not in ticks]
    assert len(held) == 25  # no server, no plan: the arm holds ...
    assert client.stats.stalls - client.stats.startup_stalls >= 25  # ... and every held tick is counted
    assert all(np.isfinite(a).all() for _, a in executed)  # only final actions ever ran


@pytest.mark.slow
def test_a_server_slower_than_the_control_period_stalls_the_robot_safely(tiny):
    h = tiny.config.horizon
    d, s = 2, 4
    slow = LatencyProfile("slower", t_vlm=0.05, t_ae=0.01, t_full=0.16)  # 4.8 periods, planned for 2
    with PolicyServer(tiny, ServerConfig(port=0), pad=slow) as srv:
        client, backend, executed = _run_robot(tiny, lambda: srv.uri, 90, mode="async", d=d, s=s)
    st = client.stats
    assert d + s <= h
    # a chunk arrives 5 periods after its observation: indices 2-4 come too late and are dropped,
    # 5 to H - 1 run; the next chunk comes 5 periods later again, so the arm holds in between
    assert st.dropped_late > 0 and st.stalls - st.startup_stalls >= 10 and client.stall_fraction > 0.2
    assert len(executed) > 20 and backend.counts["timeouts"] == 0
    assert all(np.isfinite(a).all() for _, a in executed)


def test_a_request_that_times_out_is_cancelled_and_a_late_reply_never_runs(tiny, wait_until):
    from faster.runtime.client import ClientConfig, RobotClient
    from faster.serving.ws_client import WebsocketBackend

    h, dim = tiny.config.horizon, tiny.config.action_dim
    with PolicyServer(tiny, ServerConfig(port=0)) as srv:
        backend = WebsocketBackend(srv.uri, "async", request_timeout=0.2)
        client = RobotClient(ClientConfig("async", 1, 4, dim), backend)
        try:
            backend.start()
            wait_until(lambda: backend.connected, 10, "the connection")
            srv.hold()  # the model stalls: request 0 outlasts its timeout however fast the machine
            client.tick(0, _obs(tiny), hold=None)  # triggers request 0
            wait_until(lambda: srv.stats.requests >= 1, 10, "the server to take the request")
            wait_until(lambda: backend.counts["timeouts"] >= 1, 10, "the request to time out")
            (job,) = _jobs(srv)
            wait_until(job.cancel.is_set, 10, "the server to read the cancellation")
            srv.release()
            wait_until(lambda: srv.stats.cancelled >= 1, 10, "the server to cancel the timed-out request")
            assert backend.counts["timeouts"] == 1 and client.stats.failed_requests == 1
            assert srv.stats.cancelled == 1 and srv.stats.completed == 0  # the server stopped it too
            # fault injection: the reply to request 0 comes anyway, late
            late = FinalFrame(
                0,
                h,
                ReplyTiming(1.0, 2.0, 0.0, 10, False),
                infer_ms=2.0,
                actions=np.ones((h, dim), np.float32),
                finalized_at=time.time(),
            ).encode()
            backend._loop.call_soon_threadsafe(backend._on_frame, late)
            wait_until(lambda: backend.counts["ignored"] >= 1, 10, "the backend to drop the late reply")
        finally:
            backend.close()
    assert backend.counts["ignored"] == 1  # dropped: never executed as a fresh chunk
    assert client.buffer.pending() == 0 and all(client.buffer.peek(t) is None for t in range(1, 30))


@pytest.mark.slow
def test_a_delivery_the_buffer_refuses_gives_the_request_up_without_wedging_the_client(server, tiny):
    # a buffer of 4 steps cannot hold a chunk that reaches 7 steps ahead: put raises
    client, backend, executed = _run_robot(tiny, lambda: server.uri, 60, mode="async", d=1, s=4, capacity=4)
    assert backend.counts["sink_errors"] > 0 and client.stats.failed_requests > 0
    assert client.stats.requests > 5  # it kept asking (with backoff) instead of waiting forever
    assert all(np.isfinite(a).all() for _, a in executed)


# ------------------------------------------------------------------------------ load test
@pytest.mark.slow
def test_eight_clients_stream_concurrently_and_nothing_is_lost_or_misordered(tiny):
    from faster.serving.loadtest import load_test

    with PolicyServer(tiny, ServerConfig(port=0, max_queued=2)) as srv:
        report = load_test(srv.uri, tiny, clients=8, duration=3.0)
        sent = srv.stats.actions_sent
    assert report["clients"] == 8 and report["errors"] == 0 and report["misordered"] == 0
    assert report["requests"] >= 8 and all(n > 0 for n in report["requests_per_client"])
    assert report["actions"] == sent  # every action the server sent arrived, once


# ------------------------------------------------------------------------------- metrics
def _scrape(port: int, token: str | None = None) -> dict:
    """``GET /metrics``, parsed with Prometheus' own text parser: {sample name + labels: value}."""
    from faster.serving.metrics import scrape

    return scrape(f"http://127.0.0.1:{port}", token)


def test_metrics_count_requests_latencies_and_errors_by_code(tiny, wait_until):
    with PolicyServer(tiny, ServerConfig(port=0)) as srv:
        obs = _obs(tiny)
        with PolicyClient(srv.uri) as c:
            c.infer(obs, schedule="constant")
            events = list(c.stream(obs, schedule="has"))
            reply = c.send_raw(packb({"observation": {}, "unknown_field": 1}))
        streamed = len(events)  # one (index, action, finalized_at) per action
        assert streamed > 0
        wait_until(lambda: _scrape(srv.port)[("faster_connections_open", ())] == 0, 10, "the connection to close")
        m = _scrape(srv.port)
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/metrics", timeout=5) as r:
            assert r.status == 200 and r.headers["Content-Type"].startswith("text/plain")
    code = reply["error"]["code"]
    assert m[("faster_requests_total", ())] == 2 and m[("faster_completed_total", ())] == 2
    assert m[("faster_errors_total", (("code", code),))] == 1
    assert m[("faster_actions_sent_total", ())] == tiny.config.horizon + streamed
    assert m[("faster_connections_total", ())] == 1 and m[("faster_connections_open", ())] == 0
    assert m[("faster_queue_depth", ())] == 0
    for name in ("faster_ttfa_seconds", "faster_request_seconds", "faster_queue_seconds"):
        assert m[(f"{name}_count", ())] == 2, name
    # one expert pass per Euler step (no early stop: N each), each of one row (one client, in turn)
    assert m[("faster_batch_size_count", ())] == m[("faster_batch_size_sum", ())] == 2 * tiny.config.num_steps
    # TTFA of each request is at most its total time; the streamed one's is below it
    assert 0 < m[("faster_ttfa_seconds_sum", ())] < m[("faster_request_seconds_sum", ())]
    # one delivery per streamed action, and the chunk's actions in its one final frame
    assert m[("faster_delivery_seconds_count", ())] == tiny.config.horizon + streamed
    assert m[("faster_delivery_seconds_bucket", (("le", "+Inf"),))] == tiny.config.horizon + streamed


def test_metrics_ask_for_the_token_when_the_server_has_one(tiny):
    with PolicyServer(tiny, ServerConfig(port=0, token="s3cret")) as srv:
        with pytest.raises(urllib.error.HTTPError) as err:
            _scrape(srv.port)
        assert err.value.code == 401
        m = _scrape(srv.port, token="s3cret")
        assert m[("faster_errors_total", (("code", "unauthorized"),))] == 1


def test_the_json_log_has_one_event_per_request_error_and_connection(tiny, caplog, wait_until):
    import json
    import logging

    from faster.serving.metrics import JsonFormatter

    with caplog.at_level(logging.INFO, logger="faster.serving.server"), PolicyServer(tiny, ServerConfig(port=0)) as srv:
        with PolicyClient(srv.uri) as c:
            c.infer(_obs(tiny), schedule="constant")  # PolicyClient's first request_id: 0
            refused = c.send_raw(packb({"observation": {}, "request_id": "b"}))["error"]["code"]
        wait_until(lambda: any(r.getMessage() == "disconnected" for r in caplog.records), 10, "the close")
    lines = [JsonFormatter().format(r) for r in caplog.records if r.name == "faster.serving.server"]
    events = [json.loads(line) for line in lines]  # every line is one JSON object
    assert [e["event"] for e in events] == ["connected", "served", "error", "disconnected"]
    served, error = events[1], events[2]
    assert served["request_id"] == 0 and served["actions"] == tiny.config.horizon and not served["stream"]
    assert 0 < served["ttfa_ms"] <= served["total_ms"] and served["steps"] == tiny.config.num_steps
    assert (error["request_id"], error["code"]) == ("b", refused)
    assert {e["connection"] for e in events} == {served["connection"]}


def test_admission_control_refuses_beyond_the_servers_bound_and_serves_the_rest(tiny, wait_until):
    obs = _obs(tiny)
    cfg = ServerConfig(port=0, max_queued=2, max_pending=3, max_batch=1)  # one in flight: the rest wait
    with PolicyServer(tiny, cfg) as srv:
        srv.hold(rounds=1)  # a's first request stays in flight until the refusal is in
        a, b, c = PolicyClient(srv.uri), PolicyClient(srv.uri), PolicyClient(srv.uri)

        def send(client, rid):
            client._ws.send(packb(wire_request(obs, rid, schedule="constant")))

        def started_all(n):  # n accepted, and none of them waiting for the model
            return lambda: srv.stats.requests == n and _scrape(srv.port)[("faster_queue_depth", ())] == 0

        send(a, 0)
        wait_until(started_all(1), 10, "a's first request to start")
        send(a, 1), send(b, 0), send(b, 1)  # three waiting (a's two its own bound): the server's bound
        wait_until(lambda: srv.stats.requests == 4, 10, "the three to be accepted")
        send(c, 0)  # a connection with nothing waiting, refused by the server's bound
        refused = unpackb(c._ws.recv(timeout=30))
        assert refused["error"]["code"] == "queue_full" and refused["request_id"] == 0
        assert "on this server" in refused["error"]["message"]
        srv.release()
        replies = [unpackb(x._ws.recv(timeout=30)) for x in (a, a, b, b)]
        assert all("actions" in r for r in replies)  # the admitted ones are all served
        assert c.infer(obs, schedule="constant")["valid"] == tiny.config.horizon  # and c once there is room
        assert srv.stats.errors["queue_full"] == 1 and srv.stats.completed == 5
        for client in (a, b, c):
            client.close()
    with pytest.raises(InvalidArgumentError, match="max_pending"):
        ServerConfig(max_queued=8, max_pending=4)
