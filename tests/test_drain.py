"""Readiness apart from liveness, and the graceful drain (SIGTERM, ``PolicyServer.drain``): real
websockets on loopback. A draining server stops accepting, lets what is in flight finish within
``drain_timeout`` (else cancels it), and closes every connection with 1001 (going away)."""

import signal
import threading
import urllib.error
import urllib.request

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from faster.serving.protocol import packb, unpackb
from faster.serving.server import PolicyServer, ServerConfig
from faster.serving.ws_client import wire_request


def _get(port: int, path: str) -> tuple[int, str]:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode()


def _obs(policy):
    return dict(policy.example_observation(0), time=0.0)


def _frames_until_final(ws) -> list[dict]:
    frames = []
    while True:
        frame = unpackb(ws.recv(timeout=10))
        frames.append(frame)
        if frame.get("type") in ("final", "error"):
            return frames


def test_readyz_waits_for_the_warm_up_while_healthz_answers_at_once(tiny, wait_until, monkeypatch):
    gate = threading.Event()
    warm_up = PolicyServer._warm_up

    def held(self):  # a model whose first pass is slow: the warm-up waits for the test
        gate.wait(10)
        warm_up(self)

    monkeypatch.setattr(PolicyServer, "_warm_up", held)
    with PolicyServer(tiny, ServerConfig(port=0, warmup=True)) as srv:
        assert _get(srv.port, "/healthz") == (200, "OK\n")
        assert _get(srv.port, "/readyz") == (503, "warming up\n")
        with pytest.raises(InvalidStatus) as refused:  # not ready: no websocket either (a balancer moves on)
            connect(srv.uri, open_timeout=5)
        assert refused.value.response.status_code == 503
        assert b"not ready: warming up" in refused.value.response.body
        assert _get(srv.port, "/metrics")[0] == 200  # metrics are read while it warms up
        gate.set()
        wait_until(lambda: _get(srv.port, "/readyz")[0] == 200, 10, "the warmed server to be ready")
        assert _get(srv.port, "/readyz") == (200, "ready\n")
        with connect(srv.uri, open_timeout=5) as ws:  # ready: the handshake goes through
            assert unpackb(ws.recv(timeout=5))["horizon"] == tiny.config.horizon  # the metadata frame


def test_a_failed_warm_up_is_not_ready_and_names_the_model(tiny_policy, wait_until):
    broken = tiny_policy(fresh=True)

    def fails(*args, **kwargs):
        raise RuntimeError("CUDA out of memory")

    broken.infer = fails
    with PolicyServer({"arm": broken}, ServerConfig(port=0, warmup=True)) as srv:
        wait_until(lambda: srv.warmup_error is not None, 10, "the warm-up to fail")
        status, text = _get(srv.port, "/readyz")
        assert status == 503 and "the model 'arm' failed its warm-up" in text and "CUDA out of memory" in text
        assert _get(srv.port, "/healthz")[0] == 200  # alive, not ready


def test_without_warm_up_the_server_is_ready_once_it_listens(tiny, wait_until):
    with PolicyServer(tiny, ServerConfig(port=0)) as srv:
        wait_until(lambda: _get(srv.port, "/readyz")[0] == 200, 10, "the server to be ready")


def test_drain_finishes_the_request_in_flight_then_closes_with_going_away(tiny, wait_until):
    srv = PolicyServer(tiny, ServerConfig(port=0, drain_timeout=10.0)).start()
    srv.hold(rounds=1)  # the request stays in flight (its first action out) until released
    try:
        with connect(srv.uri, max_size=None) as ws, connect(srv.uri, max_size=None) as other:
            ws.recv(timeout=10), other.recv(timeout=10)  # the metadata frames
            ws.send(packb(wire_request(_obs(tiny), 1, stream=True, schedule="has", seed=3)))
            first = unpackb(ws.recv(timeout=10))
            assert first["type"] == "partial"  # the request is in flight
            drainer = threading.Thread(target=srv.drain, daemon=True)
            drainer.start()
            wait_until(lambda: srv.draining, 5, "the server to start draining")
            assert _get(srv.port, "/readyz") == (503, "draining\n")  # the balancer sends no more
            assert _get(srv.port, "/healthz")[0] == 200  # still alive
            with pytest.raises(InvalidStatus) as refused_handshake:  # a new connection is refused
                connect(srv.uri, open_timeout=5)
            assert refused_handshake.value.response.status_code == 503
            with pytest.raises(ConnectionClosed) as closed:  # the idle connection goes at once, no frame
                other.recv(timeout=10)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
            ws.send(packb(wire_request(_obs(tiny), 7, schedule="constant")))  # a new request: refused
            srv.release()  # and the one in flight runs on
            rest = []
            while not rest or rest[-1]["type"] != "final":
                rest.append(unpackb(ws.recv(timeout=10)))
            (refused,) = [f for f in rest if f["type"] == "error"]
            assert refused["request_id"] == 7 and refused["error"]["code"] == "queue_full"
            assert "draining" in refused["error"]["message"]
            final = rest[-1]
            assert final["request_id"] == 1 and final["valid"] == tiny.config.horizon  # it ran to the end
            partial = [first, *(f for f in rest if f["type"] == "partial")]
            streamed = sorted(int(i) for f in partial for i in np.atleast_1d(f["indices"]))
            assert streamed == list(range(tiny.config.horizon))  # every action of the chunk, each once
            with pytest.raises(ConnectionClosed) as closed:  # then the busy one goes too
                ws.recv(timeout=10)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
            drainer.join(10)
            assert not drainer.is_alive()
        with pytest.raises(OSError):  # nothing listens any more
            connect(srv.uri, open_timeout=2)
    finally:
        srv.stop()


def test_a_drain_past_its_timeout_cancels_what_still_runs(tiny, wait_until):
    srv = PolicyServer(tiny, ServerConfig(port=0, drain_timeout=0.0)).start()
    srv.hold(rounds=1)  # the request has made one Euler step when the drain comes
    try:
        with connect(srv.uri, max_size=None) as ws:
            ws.recv(timeout=10)
            ws.send(packb(wire_request(_obs(tiny), 1, stream=True, schedule="constant", seed=3)))
            wait_until(lambda: srv.stats.requests >= 1, 5, "the request to be admitted")
            assert srv.held.wait(10)
            (conn,) = srv._connections
            (job,) = conn.jobs
            drainer = threading.Thread(target=srv.drain, kwargs={"timeout": 10}, daemon=True)
            drainer.start()
            wait_until(job.cancel.is_set, 10, "the drain to cancel the request past its timeout")
            srv.release()
            drainer.join(10)
            assert not drainer.is_alive()
            frames = []
            with pytest.raises(ConnectionClosed) as closed:
                while True:
                    frames.append(unpackb(ws.recv(timeout=10)))
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
            assert srv.stats.cancelled == 1 and srv.stats.completed == 0
            # the constant schedule finalizes nothing before its last step: no action of it went out
            assert not any(f.get("type") == "partial" for f in frames)
    finally:
        srv.stop()


@pytest.mark.slow
def test_sigterm_drains_faster_serve_and_it_exits_cleanly(wait_until):
    from faster.studies.demo import ServerProcess

    server = ServerProcess("reaction", profile="xvla-4060", extra=["--drain-timeout", "10"])
    try:
        wait_until(lambda: _get(server.port, "/readyz")[0] == 200, 60, "faster serve to warm up")
        with connect(server.uri, max_size=None) as ws:
            meta = unpackb(ws.recv(timeout=10))
            obs = {
                "images": np.zeros(meta["observation_spec"]["images"]["shape"], np.uint8),
                "state": np.zeros(meta["observation_spec"]["state"]["shape"], np.float32),
                "prompt": "return the ball",
                "time": 0.0,
            }
            prefix = np.zeros((2, meta["action_dim"]), np.float32)  # d = 2 travels with its 2 actions
            ws.send(packb(wire_request(obs, 1, stream=True, schedule="has", delay=2, prefix=prefix, horizon=4)))
            assert unpackb(ws.recv(timeout=30))["type"] == "partial"
            server.proc.send_signal(signal.SIGTERM)
            final = _frames_until_final(ws)[-1]
            assert final["type"] == "final"  # what was in flight finished
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
        assert server.proc.wait(15) == 0
    finally:
        server.kill()
