"""Clients of a policy server (:mod:`faster.serving.server`, wire format
:mod:`faster.serving.protocol`).

- :class:`PolicyClient`: a blocking client, one request at a time, like openpi's
  ``WebsocketClientPolicy``: :meth:`~PolicyClient.infer` returns a chunk reply,
  :meth:`~PolicyClient.stream` yields each action as it arrives.
- :class:`WebsocketBackend`: the robot's side. An inference backend for
  :class:`~faster.runtime.client.RobotClient` whose receiver (an asyncio thread) writes each
  streamed action into the client's :class:`~faster.ActionBuffer` the moment it arrives, keyed by
  its absolute control step, while the control thread keeps its period. It reconnects with
  exponential backoff after a lost connection or a late server, gives up a request whose connection
  was lost or that saw no frame for ``request_timeout`` (the client then holds and asks again), and
  ties every reply to its request id, so a late reply is never executed as a fresh chunk.

    server = faster.PolicyServer(faster.load_policy("reaction"), faster.ServerConfig(port=0)).start()
    with faster.PolicyClient(server.uri) as client:
        chunk = client.infer(observation)["actions"]                 # [H, A]
        for index, action, finalized_at in client.stream(observation, delay=2, prefix=p, horizon=5):
            ...
"""

from __future__ import annotations

import asyncio
import itertools
import threading
import time
from collections import deque
from typing import Any, Callable, Iterator, Mapping

import numpy as np

from .._extras import requires

with requires("serve", __name__):
    from websockets.asyncio.client import connect as connect_async
    from websockets.sync.client import connect as connect_sync

from ..errors import InvalidArgumentError, ProtocolError, ServerError
from ..runtime.inference import mode_arguments
from ..runtime.messages import Delivery, Request
from ..runtime.wall_clock import EpisodeClock
from .protocol import packb, unpackb

__all__ = ["PolicyClient", "WebsocketBackend", "wire_request"]


def _headers(token: str | None) -> dict[str, str] | None:
    return None if token is None else {"Authorization": f"Bearer {token}"}


def wire_request(observation: Mapping[str, Any], request_id: Any, *, stream: bool = False, schedule: str | None = None,
                 delay: int = 0, prefix: Any = None, horizon: int | None = None, seed: int | None = None) -> dict:
    """The request map: the observation's keys plus the control fields that are set."""
    msg = {k: observation[k] for k in ("images", "state", "prompt", "time") if k in observation}
    if isinstance(msg.get("time"), (np.floating, np.integer)):
        msg["time"] = float(msg["time"])
    msg["request_id"] = request_id
    msg["stream"] = bool(stream)
    if schedule is not None:
        msg["schedule"] = schedule
    if prefix is not None:
        msg["delay"] = int(delay)
        msg["action_prefix"] = np.asarray(prefix, np.float32)
    if horizon is not None:
        msg["horizon"] = int(horizon)
    if seed is not None:
        msg["seed"] = int(seed)
    return msg


def _raise_if_error(frame: Any, request_id: Any = None) -> dict:
    """The frame, or :class:`ServerError` if it is an error frame for ``request_id`` (or for no
    request in particular)."""
    if not isinstance(frame, dict):
        raise ServerError("bad_reply", f"the server sent a {type(frame).__name__}, not a map")
    if "error" in frame and frame.get("request_id") in (None, request_id):
        err = frame["error"] if isinstance(frame["error"], dict) else {"code": "error", "message": str(frame["error"])}
        raise ServerError(str(err.get("code")), str(err.get("message")))
    return frame


class PolicyClient:
    """A blocking connection to a policy server. ``metadata``: the server's metadata frame."""

    def __init__(self, uri: str, token: str | None = None, open_timeout: float = 10.0,
                 max_size: int | None = 64 << 20):
        try:
            self._ws = connect_sync(uri, additional_headers=_headers(token), open_timeout=open_timeout,
                                    max_size=max_size, compression=None).__enter__()
        except (OSError, TimeoutError) as exc:
            raise ServerError("unreachable", f"cannot connect to {uri}: {exc}") from None
        except Exception as exc:  # websockets.InvalidStatus (401), InvalidHandshake
            raise ServerError("handshake", f"{uri} refused the connection: {exc}") from None
        self.metadata = _raise_if_error(unpackb(self._ws.recv(timeout=open_timeout)))
        self._ids = itertools.count()

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send_raw(self, data: bytes | str) -> Any:
        """Sends one frame as it is and returns the decoded reply (for tests of bad input)."""
        self._ws.send(data)
        return unpackb(self._ws.recv(timeout=30))

    def _reply(self, rid: int, timeout: float) -> dict:
        """The next frame for request ``rid``; frames of earlier requests (a reply that came
        after its timeout) are dropped."""
        deadline = time.monotonic() + timeout
        while True:
            frame = _raise_if_error(unpackb(self._ws.recv(timeout=max(0.0, deadline - time.monotonic()))), rid)
            if frame.get("request_id") == rid and "error" not in frame:
                return frame

    def infer(self, observation: Mapping[str, Any], timeout: float = 60.0, **control: Any) -> dict:
        """Chunk mode: the reply map (``actions`` [n, A] final actions, ``valid``, ``timing``)."""
        rid = next(self._ids)
        self._ws.send(packb(wire_request(observation, rid, stream=False, **control)))
        return self._reply(rid, timeout)

    def stream(self, observation: Mapping[str, Any], timeout: float = 60.0,
               **control: Any) -> Iterator[tuple[int, np.ndarray, float]]:
        """Streaming mode: yields ``(index, action, finalized_at)`` as each final action
        arrives; the final frame is kept in :attr:`last_final`."""
        rid = next(self._ids)
        self.last_final: dict | None = None
        self._ws.send(packb(wire_request(observation, rid, stream=True, **control)))
        while True:
            frame = self._reply(rid, timeout)
            if frame.get("type") == "final":
                self.last_final = frame
                return
            for i, a, t in zip(frame["indices"], frame["actions"], frame["finalized_at"]):
                yield int(i), a, float(t)


class WebsocketBackend(EpisodeClock):
    """A :class:`~faster.runtime.client.RobotClient` backend over a websocket (see the module).

    Times: :meth:`start` sets t = 0 (the capture time of tick 0), :meth:`now` is seconds since, as
    :class:`~faster.runtime.wall_clock.WallClockBackend`; drive the loop with
    :func:`faster.runtime.wall_clock.pace`. ``reports``: per request, the TTFA and finish measured
    on the client (seconds after submit); ``delivery_latency``: per action, its arrival here minus
    the server's ``finalized_at`` (seconds; both clocks are this machine's on loopback).
    """

    def __init__(self, uri: str, mode: str, seed: int = 0, token: str | None = None, request_timeout: float = 2.0,
                 backoff: tuple[float, float] = (0.05, 1.0), connect_timeout: float | None = 30.0,
                 clock: Callable[[], float] = time.perf_counter):
        from ..runtime.inference import MODE_REQUESTS

        if mode not in MODE_REQUESTS:
            raise InvalidArgumentError(f"unknown mode {mode!r}; choose one of {list(MODE_REQUESTS)}")
        if not request_timeout > 0 or not 0 < backoff[0] <= backoff[1]:
            raise InvalidArgumentError(f"need request_timeout > 0 and 0 < backoff[0] <= backoff[1]; got "
                                       f"{request_timeout}, {backoff}")
        self.uri, self.mode, self.seed, self.token = uri, mode, seed, token
        self.request_timeout, self.backoff = request_timeout, backoff
        self.clock = clock
        self._t0: float | None = None
        self._sink: Callable[[Delivery], None] | None = None
        self._ready: deque[Delivery] = deque()  # without a sink: for poll()
        self._pending: dict[int, dict[str, float | None]] = {}  # request id -> submitted, last frame, ttfa
        self.metadata: dict | None = None
        self.reports: list[dict[str, Any]] = []
        self.delivery_latency: list[float] = []
        self.counts = {"connects": 0, "disconnects": 0, "timeouts": 0, "errors": 0, "ignored": 0, "failed_sends": 0,
                       "sink_errors": 0}
        self.last_error: str | None = None
        self._connected = threading.Event()
        self._closing = False
        self._ws = None
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="faster-receiver", daemon=True)
        self._thread.start()
        self._main = asyncio.run_coroutine_threadsafe(self._run(), self._loop)
        if connect_timeout is not None:
            self.wait_connected(connect_timeout)

    # ------------------------------------------------------------------------ lifecycle
    def wait_connected(self, timeout: float) -> None:
        if not self._connected.wait(timeout):
            raise ServerError("unreachable", f"no policy server at {self.uri} after {timeout:.1f} s "
                                             f"(last error: {self.last_error})")

    @property
    def connected(self) -> bool:
        """Whether a connection is up now."""
        return self._connected.is_set()

    @property
    def horizon(self) -> int | None:
        """The served policy's H (from the metadata frame), once connected."""
        return None if self.metadata is None else int(self.metadata["horizon"])

    def attach(self, sink: Callable[[Delivery], None]) -> None:
        """Deliveries go to ``sink`` (called from the receiver thread) instead of :meth:`poll`.
        One client per backend: request ids are the client's, so a second client could be
        handed a late reply to the first one's request of the same id."""
        if self._sink is not None and self._sink != sink:
            raise InvalidArgumentError("this WebsocketBackend already serves a client; make one per client")
        self._sink = sink

    def close(self) -> None:
        self._closing = True

        async def shut() -> None:
            if self._ws is not None:
                await self._ws.close()

        try:
            asyncio.run_coroutine_threadsafe(shut(), self._loop).result(5)
            self._main.result(5)
        except Exception:  # noqa: BLE001 - closing anyway
            pass
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5)

    def __enter__(self) -> WebsocketBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------- backend protocol
    def busy(self, now: float) -> bool:
        """While disconnected the client must not trigger: it holds."""
        return not self._connected.is_set()

    def submit(self, request: Request) -> None:
        args = mode_arguments(self.mode, request)
        msg = wire_request(request.observation, request.id, stream=args["streamed"], schedule=args["schedule"],
                           delay=args["delay"], prefix=args["prefix"], horizon=args["horizon"],
                           seed=self.seed * 1_000_003 + request.id)
        frame = packb(msg)  # packed here, on the control thread: the receiver only sends it
        self._loop.call_soon_threadsafe(self._send, request.id, frame, self.clock())

    def poll(self, now: float) -> list[Delivery]:
        out = []
        while self._ready:
            out.append(self._ready.popleft())
        return out

    # ------------------------------------------------------------------ receiver thread
    def _deliver(self, delivery: Delivery) -> None:
        if self._sink is None:
            self._ready.append(delivery)
            return
        try:
            self._sink(delivery)
        except Exception as exc:  # noqa: BLE001 - e.g. the buffer refused it: give the request up
            self.counts["sink_errors"] += 1
            self.last_error = f"delivery of request {delivery.request_id} failed: {type(exc).__name__}: {exc}"
            self._pending.pop(delivery.request_id, None)

    def _fail(self, request_id: int, why: str) -> None:
        info = self._pending.pop(request_id, None)
        if info is None:
            return
        self.reports.append({"request": request_id, "ttfa": info["ttfa"], "finish": None, "failed": why})
        self._deliver(Delivery(request_id, np.zeros(0, np.int64), np.zeros((0, 0), np.float32), done=True, failed=True))

    def _send(self, request_id: int, frame: bytes, submitted: float) -> None:
        self._pending[request_id] = {"submitted": submitted, "last": submitted, "ttfa": None}
        if self._ws is None:
            self.counts["failed_sends"] += 1
            return self._fail(request_id, "disconnected")
        task = self._loop.create_task(self._ws.send(frame))

        def sent(t: asyncio.Task) -> None:
            if t.cancelled() or t.exception() is not None:
                self.counts["failed_sends"] += 1
                self._fail(request_id, "send failed")

        task.add_done_callback(sent)

    def _on_frame(self, message: Any) -> None:
        arrived = self.clock()
        try:
            frame = unpackb(message) if isinstance(message, (bytes, bytearray)) else None
        except ProtocolError as exc:
            frame = None
            self.last_error = str(exc)
        if not isinstance(frame, dict):
            self.counts["errors"] += 1
            return
        rid = frame.get("request_id")
        info = self._pending.get(rid) if isinstance(rid, int) and not isinstance(rid, bool) else None
        if "error" in frame:
            self.counts["errors"] += 1
            err = frame["error"] if isinstance(frame["error"], dict) else {}
            self.last_error = f"{err.get('code')}: {err.get('message')}"
            if info is not None:
                self._fail(rid, self.last_error)
            return
        if info is None:  # a reply to a request given up (or never made): never executed
            self.counts["ignored"] += 1
            return
        info["last"] = arrived
        kind = frame.get("type")
        actions = frame.get("actions")
        indices = np.zeros(0, np.int64)
        if kind == "partial" or actions is not None:
            indices = np.asarray(frame["indices"] if kind == "partial" else np.arange(int(frame.get("valid", 0))), np.int64)
            actions = np.asarray(actions, np.float32).reshape(len(indices), -1)
            if len(indices) and info["ttfa"] is None:
                info["ttfa"] = arrived - info["submitted"]
        if kind == "final":
            self._pending.pop(rid, None)
            self.reports.append({"request": rid, "ttfa": info["ttfa"], "finish": arrived - info["submitted"],
                                 "server": frame.get("timing")})
            if actions is None:
                indices, actions = np.zeros(0, np.int64), np.zeros((0, 0), np.float32)
            self._deliver(Delivery(rid, indices, actions, done=True))
        elif kind == "partial":
            self._deliver(Delivery(rid, indices, actions))
        finalized = frame.get("finalized_at")
        if finalized is not None and len(indices):  # finalized on the server -> in the buffer
            in_buffer = time.time()
            self.delivery_latency.extend((in_buffer - np.broadcast_to(np.asarray(finalized, np.float64),
                                                                      len(indices))).tolist())

    async def _watchdog(self) -> None:
        while True:
            await asyncio.sleep(0.02)
            now = self.clock()
            for rid in [r for r, i in self._pending.items() if now - i["last"] > self.request_timeout]:
                self.counts["timeouts"] += 1
                self._fail(rid, "timeout")
                if self._ws is not None:  # the server stops it too, and frees the model
                    self._loop.create_task(self._cancel(rid))

    async def _cancel(self, request_id: int) -> None:
        try:
            await self._ws.send(packb({"cancel": request_id}))
        except Exception:  # noqa: BLE001 - the connection is going anyway
            pass

    async def _run(self) -> None:
        watchdog = asyncio.create_task(self._watchdog())
        wait = self.backoff[0]
        while not self._closing:
            try:
                async with connect_async(self.uri, additional_headers=_headers(self.token), open_timeout=5,
                                         compression=None, max_size=64 << 20, ping_interval=5, ping_timeout=5) as ws:
                    self.metadata = _raise_if_error(unpackb(await ws.recv()))
                    self._ws = ws
                    self.counts["connects"] += 1
                    self._connected.set()
                    wait = self.backoff[0]
                    async for message in ws:
                        self._on_frame(message)
            except Exception as exc:  # noqa: BLE001 - refused, reset, closed, 401: retry with backoff
                self.last_error = f"{type(exc).__name__}: {exc}"
            finally:
                if self._connected.is_set() and not self._closing:  # lost, not closed by us
                    self.counts["disconnects"] += 1
                self._ws = None
                self._connected.clear()
                for rid in list(self._pending):
                    self._fail(rid, "disconnected")
            if self._closing:
                break
            await asyncio.sleep(wait)
            wait = min(2 * wait, self.backoff[1])
        watchdog.cancel()
        await asyncio.gather(watchdog, return_exceptions=True)
