"""The wire frames (faster.serving.protocol): the bytes each frame puts on the wire, round trips,
and a clear error for every malformed frame, on both sides. No model runs here."""

import contextlib
import threading
import time

import numpy as np
import pytest

from faster.errors import ProtocolError, ServerError
from faster.serving.protocol import (
    PROTOCOL,
    CancelFrame,
    ErrorCode,
    ErrorFrame,
    FinalFrame,
    FrameError,
    MetadataFrame,
    PartialFrame,
    ReplyTiming,
    RequestFrame,
    decode_client_frame,
    decode_server_frame,
    packb,
    parse_request,
)

H, A = 8, 3
TIMING = ReplyTiming(ttfa_ms=1.5, total_ms=9.0, queue_ms=0.25, steps=4, early_stopped=True)


def _metadata() -> MetadataFrame:
    return MetadataFrame(
        protocol=PROTOCOL,
        model="m",
        action_dim=A,
        horizon=H,
        steps=10,
        schedule="has",
        schedules=("has", "constant", "rtc"),
        alpha=0.6,
        control_rate=30.0,
        max_delay=5,
        observation_spec={"state": {"shape": [4], "dtype": "float32", "required": True}},
        control_fields=("stream", "delay"),
        latency_profile=None,
        max_message_bytes=4096,
        policies={
            "m": dict(
                action_dim=A,
                horizon=H,
                steps=10,
                schedule="has",
                schedules=["has", "constant"],
                max_delay=5,
                observation_spec={},
            )
        },
    )


def _obs():
    return {
        "images": np.zeros((1, 16, 16, 3), np.uint8),
        "state": np.arange(4, dtype=np.float32),
        "prompt": "pick",
        "time": 0.5,
    }


def _partial() -> PartialFrame:
    return PartialFrame(7, np.array([2, 3]), np.arange(6, dtype=np.float32).reshape(2, 3), np.array([5.0, 5.5]))


def _chunk() -> FinalFrame:
    return FinalFrame("r1", 2, TIMING, infer_ms=9.0, actions=np.ones((2, A), np.float32), finalized_at=12.5)


# --------------------------------------------------------------------------- the exact wire format
def test_each_frame_puts_on_the_wire_the_bytes_the_hand_built_maps_did():
    """The maps the server, the clients and the load test built by hand before the frames
    existed, key for key and in the same order: the encoding must not move a byte."""
    timing = {"ttfa_ms": 1.5, "total_ms": 9.0, "queue_ms": 0.25, "steps": 4, "early_stopped": True}
    p = _partial()
    prefix = np.full((2, A), 0.1, np.float32)
    obs = _obs()
    expected = {
        "partial": (
            p.encode(),
            {
                "type": "partial",
                "request_id": 7,
                "indices": np.array([2, 3], np.int64),
                "actions": np.arange(6, dtype=np.float32).reshape(2, 3),
                "finalized_at": np.array([5.0, 5.5]),
            },
        ),
        "final (streaming)": (
            FinalFrame(7, 2, TIMING, infer_ms=9.0).encode(),
            {"type": "final", "request_id": 7, "timing": timing, "server_timing": {"infer_ms": 9.0}, "valid": 2},
        ),
        "final (chunk)": (
            _chunk().encode(),
            {
                "type": "final",
                "request_id": "r1",
                "timing": timing,
                "server_timing": {"infer_ms": 9.0},
                "actions": np.ones((2, A), np.float32),
                "valid": 2,
                "finalized_at": 12.5,
            },
        ),
        "error": (
            ErrorFrame(ErrorCode.BAD_DELAY, "no", 3).encode(),
            {"type": "error", "error": {"code": "bad_delay", "message": "no"}, "request_id": 3},
        ),
        "cancel": (CancelFrame(4).encode(), {"cancel": 4}),
        "request": (
            RequestFrame.of(
                {**obs, "time": np.float64(0.5)},
                9,
                stream=True,
                schedule="has",
                delay=2,
                prefix=prefix.astype(np.float64),
                horizon=4,
                seed=11,
                policy="pick",
            ).encode(),
            {
                **obs,
                "request_id": 9,
                "stream": True,
                "schedule": "has",
                "delay": 2,
                "action_prefix": prefix,
                "horizon": 4,
                "seed": 11,
                "policy": "pick",
            },
        ),
        "request (no prefix, delay 0: the server's default, left out)": (
            RequestFrame.of(obs, 9, delay=0).encode(),
            {**obs, "request_id": 9, "stream": False},
        ),
        # no silent fix: a delay without its prefix travels, for the server (or the client) to refuse
        "request (no prefix, delay 3)": (
            RequestFrame.of(obs, 9, delay=3).encode(),
            {**obs, "request_id": 9, "stream": False, "delay": 3},
        ),
        "metadata": (
            _metadata().encode(),
            {
                "protocol": PROTOCOL,
                "model": "m",
                "action_dim": A,
                "horizon": H,
                "steps": 10,
                "schedule": "has",
                "schedules": ["has", "constant", "rtc"],
                "alpha": 0.6,
                "control_rate": 30.0,
                "max_delay": 5,
                "observation_spec": _metadata().observation_spec,
                "control_fields": ["stream", "delay"],
                "latency_profile": None,
                "max_message_bytes": 4096,
                "policies": {
                    "m": {
                        "action_dim": A,
                        "horizon": H,
                        "steps": 10,
                        "schedule": "has",
                        "schedules": ["has", "constant"],
                        "max_delay": 5,
                        "observation_spec": {},
                    }
                },
            },
        ),
    }
    for name, (encoded, by_hand) in expected.items():
        assert encoded == packb(by_hand), name


def test_an_openpi_client_reads_a_chunk_reply_and_its_observation_is_a_request():
    from openpi_client import msgpack_numpy

    reply = msgpack_numpy.unpackb(_chunk().encode())
    assert reply["actions"].shape == (2, A) and reply["server_timing"]["infer_ms"] == 9.0
    meta = msgpack_numpy.unpackb(_metadata().encode())
    assert meta["horizon"] == H
    frame = decode_client_frame(msgpack_numpy.packb(_obs()))  # no request_id, no control fields
    assert isinstance(frame, RequestFrame) and frame.request_id is None and frame.stream is False
    assert frame.schedule is frame.delay is frame.action_prefix is frame.horizon is None
    np.testing.assert_array_equal(frame.observation["state"], _obs()["state"])


# ----------------------------------------------------------------------------------- round trips
def _same(a, b) -> None:
    assert type(a) is type(b)
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert isinstance(x, np.ndarray) and isinstance(y, np.ndarray), name
            assert x.dtype == y.dtype, name
            np.testing.assert_array_equal(x, y)
        elif isinstance(x, dict):
            assert x.keys() == y.keys(), name
            for k in x:
                if isinstance(x[k], np.ndarray):
                    np.testing.assert_array_equal(x[k], y[k])
                else:
                    assert x[k] == y[k], (name, k)
        else:
            assert x == y, name


@pytest.mark.parametrize(
    "frame",
    [
        _metadata(),
        _partial(),
        FinalFrame(None, 0, ReplyTiming(None, 1.0, 0.0, 1, False), infer_ms=1.0),
        _chunk(),
        ErrorFrame(ErrorCode.QUEUE_FULL, "wait", "abc"),
        ErrorFrame("x", "y"),
    ],
    ids=lambda f: type(f).__name__,
)
def test_every_server_frame_round_trips(frame):
    back = decode_server_frame(frame.encode())
    _same(frame, back)
    assert back.encode() == frame.encode()


def test_client_frames_round_trip():
    prefix = np.full((2, A), 0.5, np.float32)
    req = RequestFrame.of(_obs(), "id-1", stream=True, schedule="rtc", delay=2, prefix=prefix, horizon=3, seed=0)
    back = decode_client_frame(req.encode(), max_message_bytes=1 << 20)
    _same(req, back)
    assert back.action_prefix.dtype == np.float32 and back.delay == 2
    assert decode_client_frame(CancelFrame("id-1").encode()) == CancelFrame("id-1")


def test_frames_give_what_the_receiver_needs():
    assert _chunk().chunk and _chunk().indices.tolist() == [0, 1]
    streaming = FinalFrame(1, 5, TIMING, infer_ms=1.0)
    assert not streaming.chunk and streaming.indices.size == 0 and streaming.actions is None
    p = PartialFrame(1, [4], [[1.0, 2.0, 3.0]], 9.0)  # the server's types become the wire's
    assert p.indices.dtype == np.int64 and p.actions.dtype == np.float32 and p.finalized_at.tolist() == [9.0]
    assert ErrorFrame(ErrorCode.BAD_SHAPE, "m").code == "bad_shape"


# ------------------------------------------------------------------------------ malformed frames
def _server_cases():
    p = _partial().to_map()
    c = _chunk().to_map()
    meta = _metadata().to_map()
    return {
        "bad_frame": b"\xc1 not msgpack",
        "bad_frame:trailing": _partial().encode() + b"\x00",
        "text_frame": "text",
        "bad_type:not_a_map": packb([1, 2]),
        "bad_type:unknown_type": packb({**p, "type": "progress"}),
        "bad_type:no_type": packb({"request_id": 1}),
        "unknown_field": packb({**p, "extra": 1}),
        "missing_field": packb({k: v for k, v in p.items() if k != "finalized_at"}),
        "bad_shape:lengths": packb({**p, "indices": np.array([2, 3, 4])}),
        "bad_dtype:actions": packb({**p, "actions": np.zeros((2, A), np.int32)}),
        "bad_type:actions": packb({**p, "actions": [[0.0] * A] * 2}),
        "bad_shape:actions": packb({**p, "actions": np.zeros(2, np.float32)}),
        "non_finite": packb({**p, "actions": np.full((2, A), np.nan, np.float32)}),
        "bad_argument:index": packb({**p, "indices": np.array([-1, 0])}),
        "bad_type:request_id": packb({**p, "request_id": [1]}),
        "bad_array": packb(
            {
                **{k: v for k, v in p.items() if k != "actions"},
                "actions": {b"__ndarray__": True, b"data": b"\x00" * 3, b"dtype": "<f4", b"shape": [2, 3]},
            }
        ),
        "missing_field:finalized_at": packb({k: v for k, v in c.items() if k != "finalized_at"}),
        "bad_shape:valid": packb({**c, "valid": 3}),
        "bad_type:valid": packb({**c, "valid": "2"}),
        "unknown_field:timing": packb({**c, "timing": {**TIMING.to_map(), "gpu_ms": 1.0}}),
        "bad_type:timing": packb({**c, "timing": {**TIMING.to_map(), "early_stopped": 1}}),
        "missing_field:server_timing": packb({**c, "server_timing": {}}),
        "bad_type:error": packb({"type": "error", "error": "boom", "request_id": None}),
        "bad_type:error_code": packb({"type": "error", "error": {"code": 1, "message": "m"}, "request_id": None}),
        "bad_argument:protocol": packb({**meta, "protocol": "faster/1"}),  # before the policies
        "unknown_field:metadata": packb({**meta, "gpu": "h100"}),
        "bad_type:metadata": packb({**meta, "horizon": "8"}),
        "bad_type:policies": packb({**meta, "policies": {"a": {"horizon": 8}}}),
        "missing_field:policies": packb({k: v for k, v in meta.items() if k != "policies"}),
    }


@pytest.mark.parametrize("name", list(_server_cases()))
def test_every_malformed_server_frame_is_refused_with_its_code(name):
    with pytest.raises(ProtocolError) as err:
        decode_server_frame(_server_cases()[name])
    assert err.value.code == name.split(":")[0], err.value.message
    assert err.value.message  # a message that says what is wrong


DEADLINE_TIMING = {"dt_ctrl": 1 / 30, "t_vlm": 0.1, "t_ae": 0.02, "margin": 0.002}


def _client_cases():
    good = RequestFrame.of(_obs(), 5).to_map()
    return {
        "text_frame": ("text", None),
        "too_large": (packb({**good, "prompt": "x" * 5000}), None),
        "bad_frame": (b"\xc1", None),
        "bad_type": (packb([good]), None),
        "unknown_field": (packb({**good, "gripper_force": 1.0}), 5),
        "missing_field": (packb({k: v for k, v in good.items() if k != "images"}), 5),
        "bad_type:stream": (packb({**good, "stream": 1}), 5),
        "bad_type:request_id": (packb({**good, "request_id": 1.5}), None),
        "bad_argument:schedule": (packb({**good, "schedule": "linear"}), 5),
        "bad_delay": (packb({**good, "delay": -1}), 5),
        "bad_argument:horizon": (packb({**good, "horizon": 0}), 5),
        "bad_type:delay": (packb({**good, "delay": "2"}), 5),
        "bad_dtype:prefix": (packb({**good, "delay": 1, "action_prefix": np.zeros((1, A), np.int64)}), 5),
        "bad_shape:prefix": (packb({**good, "delay": 1, "action_prefix": np.zeros(A, np.float32)}), 5),
        "non_finite:prefix": (packb({**good, "delay": 1, "action_prefix": np.full((1, A), np.inf, np.float32)}), 5),
        "bad_type:time": (packb({**good, "time": "now"}), 5),
        "bad_argument:timing": (packb({**good, "timing": {"dt_ctrl": 0.033, "t_vlm": 0.1}}), 5),
        "bad_argument:timing_list": (packb({**good, "timing": [0.033, 0.1, 0.01, 0.0]}), 5),
        "bad_type:timing": (packb({**good, "timing": {**DEADLINE_TIMING, "t_ae": "fast"}}), 5),
        "non_finite:timing": (packb({**good, "timing": {**DEADLINE_TIMING, "t_vlm": float("nan")}}), 5),
        "bad_argument:timing_negative": (packb({**good, "timing": {**DEADLINE_TIMING, "margin": -0.001}}), 5),
        "bad_argument:timing_period": (packb({**good, "timing": {**DEADLINE_TIMING, "dt_ctrl": 0.0}}), 5),
        "bad_type:cancel": (packb({"cancel": [5]}), None),
    }


@pytest.mark.parametrize("name", list(_client_cases()))
def test_every_malformed_client_frame_is_refused_with_its_code_and_request_id(name):
    data, request_id = _client_cases()[name]
    with pytest.raises(FrameError) as err:
        decode_client_frame(data, max_message_bytes=4096)
    assert err.value.code == name.split(":")[0], err.value.message
    assert err.value.request_id == request_id  # echoed in the error frame when the frame named one


def test_what_needs_the_policy_is_checked_against_it():
    from faster.policy.observation import validate_observation

    class Policy:  # what parse_request reads of a policy
        class config:
            horizon, action_dim, state_dim, num_cameras, image_size, max_prompt_tokens = H, A, 4, 1, 16, 16

        default_schedule = "has"
        schedules = ("has", "constant", "deadline")

        @classmethod
        def check_observation(cls, observation):
            return validate_observation(observation, cls.config)

    def refused(**fields):
        with pytest.raises(ProtocolError) as err:
            parse_request(decode_client_frame(packb({**RequestFrame.of(_obs(), 1).to_map(), **fields})), Policy)
        refused.message = err.value.message
        return err.value.code

    assert refused(delay=1, action_prefix=np.zeros((1, A + 1), np.float32)) == "bad_shape"
    assert refused(delay=H, action_prefix=np.zeros((H, A), np.float32)) == "bad_delay"
    assert refused(delay=2, action_prefix=np.zeros((1, A), np.float32)) == "bad_delay"
    assert refused(delay=2) == "bad_delay"  # a delay needs its prefix
    assert refused(delay=2, action_prefix=np.zeros((2, A), np.float32), horizon=H - 1) == "bad_argument"
    assert refused(schedule="rtc") == "bad_argument"  # a schedule the policy does not run, by name
    assert "'rtc'" in refused.message and "['has', 'constant', 'deadline']" in refused.message
    assert refused(schedule="deadline", horizon=4) == "bad_argument"  # a deadline needs its timing ...
    assert "needs a timing" in refused.message
    assert refused(schedule="deadline", timing=DEADLINE_TIMING) == "bad_argument"  # ... and its s
    assert refused(schedule="has", timing=DEADLINE_TIMING) == "bad_argument"  # a timing goes with 'deadline' only
    assert "deadline' only" in refused.message
    req = parse_request(RequestFrame.of(_obs(), 1, schedule="deadline", horizon=4, timing=DEADLINE_TIMING), Policy)
    assert (req.schedule, req.horizon, req.timing) == ("deadline", 4, DEADLINE_TIMING)
    req = parse_request(RequestFrame.of(_obs(), 1, delay=2, prefix=np.zeros((2, A)), horizon=H - 2), Policy)
    assert (req.schedule, req.delay, req.horizon, req.prefix.shape) == ("has", 2, H - 2, (2, A))


# ---------------------------------------------------------------------- the clients read frames
def _one_frame_server(frame: bytes):
    """A websocket server that sends ``frame`` on connect (instead of a metadata frame)."""
    from websockets.sync.server import serve

    def handler(ws):
        ws.send(frame)
        with contextlib.suppress(Exception):  # the client went away
            ws.recv(timeout=5)

    server = serve(handler, "127.0.0.1", 0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


@pytest.mark.parametrize(
    "frame,code,text",
    [
        (packb({**_metadata().to_map(), "gpu": "h100"}), "bad_reply", "unknown_field"),
        (_partial().encode(), "bad_reply", "not its metadata"),
        (ErrorFrame(ErrorCode.INTERNAL, "the model is gone").encode(), "internal", "the model is gone"),
    ],
)
def test_the_policy_client_refuses_a_bad_first_frame_clearly(frame, code, text):
    from faster.serving.ws_client import PolicyClient

    server = _one_frame_server(frame)
    try:
        with pytest.raises(ServerError) as err:
            PolicyClient(f"ws://127.0.0.1:{server.socket.getsockname()[1]}")
        assert err.value.code == code and text in str(err.value)
    finally:
        server.shutdown()


def test_the_robots_receiver_counts_a_malformed_frame_and_delivers_nothing_of_it():
    from faster.serving.ws_client import WebsocketBackend

    server = _one_frame_server(_metadata().encode())
    backend = WebsocketBackend(f"ws://127.0.0.1:{server.socket.getsockname()[1]}", "faster", request_timeout=30)
    got = []
    backend.attach(got.append)
    done = threading.Event()

    def on_loop(fn):
        done.clear()

        def run():
            fn()
            done.set()

        backend._loop.call_soon_threadsafe(run)
        assert done.wait(5)

    try:
        assert backend.horizon == H and backend.metadata["model"] == "m"
        on_loop(lambda: backend._pending.__setitem__(7, {"submitted": 0.0, "last": time.perf_counter(), "ttfa": None}))
        on_loop(lambda: backend._on_frame(packb({**_partial().to_map(), "extra": 1})))
        assert backend.counts["errors"] == 1 and "unknown_field" in backend.last_error and not got
        on_loop(lambda: backend._on_frame(_partial().encode()))
        on_loop(lambda: backend._on_frame(FinalFrame(7, 2, TIMING, infer_ms=9.0).encode()))
        assert [d.indices.tolist() for d in got] == [[2, 3], []] and got[-1].done and not got[-1].failed
        np.testing.assert_array_equal(got[0].actions, _partial().actions)
        assert backend.reports[-1]["server"] == TIMING.to_map() and len(backend.delivery_latency) == 2
    finally:
        backend.close()
        server.shutdown()


# ------------------------------------------------------------ the partial frame's fast paths
def _plain_cases():
    """Partial frames as a server sends them (the fast paths' own: string ids and empty frames
    too), then valid ones a peer may send in other dtypes."""
    rng = np.random.default_rng(0)
    ours = [
        (7, np.array([2, 3]), rng.standard_normal((2, A)).astype(np.float32), np.array([5.0, 5.5])),
        ("r-1", np.array([4]), np.ones((1, 32), np.float32), np.array([1e9])),
        (None, np.zeros(0, np.int64), np.zeros((0, A), np.float32), np.zeros(0)),
    ]
    theirs = [
        packb({**_partial().to_map(), "indices": np.array([2, 3], np.int32)}),
        packb({**_partial().to_map(), "actions": np.ones((2, A), np.float64)}),
        packb({**_partial().to_map(), "finalized_at": np.array([5.0, 5.5], np.float32)}),
    ]
    return ours, theirs


def test_the_servers_partial_frame_bytes_are_the_frames_own():
    from faster.serving.protocol import encode_partial

    ours, _ = _plain_cases()
    for rid, i, a, t in ours:
        assert encode_partial(rid, i, a, t) == packb(PartialFrame(rid, i, a, t).to_map())
    a = np.arange(12, dtype=np.float64).reshape(3, 4)[:, ::2]  # another dtype, not contiguous: as the frame
    assert encode_partial(1, [0, 1, 2], a, 3.0 * np.ones(3)) == packb(PartialFrame(1, [0, 1, 2], a, 3.0).to_map())


def test_the_fast_read_of_a_partial_frame_is_the_checked_read_or_none():
    """decode_server_frame reads the server's partial frames in a few numpy calls
    (``_plain_partial``) and everything else with every check (``_checked_server_frame``): the
    fast read takes the server's frames, gives what the checked read gives, and steps aside for
    every other frame, malformed or not, so an error is the same either way."""
    from faster.serving.protocol import _checked_server_frame, _plain_partial, encode_partial

    ours, theirs = _plain_cases()
    for args in ours:
        data = encode_partial(*args)
        fast = _plain_partial(data)
        assert fast is not None  # the server's frames take the fast path
        _same(fast, _checked_server_frame(data))
        assert all(x.flags.writeable and x.flags.owndata for x in (fast.indices, fast.actions, fast.finalized_at))
    for data in theirs:
        assert _plain_partial(data) is None
        assert isinstance(decode_server_frame(data), PartialFrame)
    for name, data in _server_cases().items():
        if not isinstance(data, str):
            assert _plain_partial(data) is None, name
    rng = np.random.default_rng(1)  # corrupted bytes: never a frame the checked read refuses or reads otherwise
    good = encode_partial(*ours[0])
    taken = 0
    for _ in range(3000):
        data = bytearray(good)
        for k in rng.integers(0, len(data), rng.integers(1, 4)):
            data[k] = int(rng.integers(0, 256))
        fast = _plain_partial(bytes(data))
        try:
            checked = _checked_server_frame(bytes(data))
        except ProtocolError:
            assert fast is None
            continue
        if fast is not None:
            taken += 1
            _same(fast, checked)
    assert taken > 0  # some corruptions (in the action bytes, say) stay valid frames
