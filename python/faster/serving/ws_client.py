"""Clients of a policy server (:mod:`faster.serving.server`, wire format
:mod:`faster.serving.protocol`).

- :class:`PolicyClient`: a blocking client, one request at a time, like openpi's
  ``WebsocketClientPolicy``: :meth:`~PolicyClient.infer` returns a chunk reply,
  :meth:`~PolicyClient.stream` yields each action as it arrives.
- :class:`WebsocketBackend`: the robot's side. An inference backend for
  :class:`~faster.runtime.client.RobotClient` whose receiver (an asyncio thread) writes each
  streamed action into the client's :class:`~faster.ActionBuffer` the moment it arrives, keyed by
  its absolute control step, while the control thread keeps its period. After a connection that
  was up goes away (a drained replica's 1001, a killed one's reset) it reconnects at once, so that a
  load balancer hands it to another replica; then, while connecting fails (a late server), with
  exponential backoff. It gives up a request whose connection was lost or that saw no frame for
  ``request_timeout`` (the client then holds and asks again), and ties every reply to its request
  id, so a late reply is never executed as a fresh chunk.

Both read every frame through :func:`~faster.serving.protocol.decode_server_frame` and build
their requests as :class:`~faster.serving.protocol.RequestFrame`: a malformed reply is a
:class:`~faster.errors.ServerError` ``bad_reply`` for ``PolicyClient`` and a counted error (never
a delivery) for ``WebsocketBackend``.

    server = faster.PolicyServer(faster.load_policy("reaction"), faster.ServerConfig(port=0)).start()
    with faster.PolicyClient(server.uri) as client:
        chunk = client.infer(observation)["actions"]                 # [H, A]
        for index, action, finalized_at in client.stream(observation, delay=2, prefix=p, horizon=5):
            ...
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import itertools
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np

from .._extras import requires

with requires("serve", __name__):
    from websockets.asyncio.client import connect as connect_async
    from websockets.sync.client import connect as connect_sync

from ..errors import InvalidArgumentError, ProtocolError, ServerError
from ..runtime.inference import mode_arguments
from ..runtime.messages import Delivery, Request
from ..runtime.wall_clock import EpisodeClock
from .protocol import (
    CancelFrame,
    ErrorFrame,
    FinalFrame,
    MetadataFrame,
    PartialFrame,
    RequestFrame,
    ServerFrame,
    check_control,
    decode_server_frame,
    unpackb,
)

__all__ = ["PolicyClient", "WebsocketBackend", "wire_request"]


def _headers(token: str | None) -> dict[str, str] | None:
    return None if token is None else {"Authorization": f"Bearer {token}"}


def wire_request(
    observation: Mapping[str, Any],
    request_id: Any,
    *,
    stream: bool = False,
    schedule: str | None = None,
    delay: int = 0,
    prefix: Any = None,
    horizon: int | None = None,
    seed: int | None = None,
    policy: str | None = None,
    step: int | None = None,
    timing: Mapping[str, float] | None = None,
) -> dict:
    """The request map: the observation's keys plus the control fields that are set
    (:meth:`RequestFrame.of <faster.serving.protocol.RequestFrame.of>`, as a map)."""
    return RequestFrame.of(
        observation,
        request_id,
        stream=stream,
        schedule=schedule,
        delay=delay,
        prefix=prefix,
        horizon=horizon,
        seed=seed,
        policy=policy,
        step=step,
        timing=timing,
    ).to_map()


def _decode(message: Any) -> ServerFrame:
    """A server frame, or :class:`ServerError` ``bad_reply`` naming what is wrong with it."""
    try:
        return decode_server_frame(message)
    except ProtocolError as exc:
        raise ServerError("bad_reply", f"{exc.code}: {exc.message}") from None


def _metadata(frame: ServerFrame) -> MetadataFrame:
    """The connect frame: the metadata, or :class:`ServerError` for an error frame (or any other)."""
    if isinstance(frame, ErrorFrame):
        raise ServerError(frame.code, frame.message)
    if not isinstance(frame, MetadataFrame):
        raise ServerError("bad_reply", f"the server's first frame is a {type(frame).__name__}, not its metadata")
    return frame


class PolicyClient:
    """A blocking connection to a policy server. ``metadata``: the server's metadata frame as a
    map (as openpi's ``get_server_metadata()``); ``metadata_frame``: the same, a
    :class:`~faster.serving.protocol.MetadataFrame`."""

    def __init__(self, uri: str, token: str | None = None, open_timeout: float = 10.0, max_size: int | None = 64 << 20):
        try:
            self._ws = connect_sync(
                uri, additional_headers=_headers(token), open_timeout=open_timeout, max_size=max_size, compression=None
            ).__enter__()
        except (OSError, TimeoutError) as exc:
            raise ServerError("unreachable", f"cannot connect to {uri}: {exc}") from None
        except Exception as exc:  # websockets.InvalidStatus (401), InvalidHandshake
            raise ServerError("handshake", f"{uri} refused the connection: {exc}") from None
        self.metadata_frame = _metadata(_decode(self._ws.recv(timeout=open_timeout)))
        self.metadata = self.metadata_frame.to_map()  # as openpi's get_server_metadata()
        self.last_final: FinalFrame | None = None
        self._ids = itertools.count()

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send_raw(self, data: bytes | str) -> Any:
        """Sends one frame as it is and returns the reply as decoded msgpack, unchecked (for
        tests of bad input and of the wire format)."""
        self._ws.send(data)
        return unpackb(self._ws.recv(timeout=30))

    def _reply(self, rid: int, timeout: float) -> PartialFrame | FinalFrame:
        """The next frame for request ``rid``; frames of earlier requests (a reply that came
        after its timeout) are dropped. An error frame for ``rid`` (or for no request in
        particular) raises :class:`ServerError`."""
        deadline = time.monotonic() + timeout
        while True:
            frame = _decode(self._ws.recv(timeout=max(0.0, deadline - time.monotonic())))
            if isinstance(frame, ErrorFrame):
                if frame.request_id in (None, rid):
                    raise ServerError(frame.code, frame.message)
            elif isinstance(frame, MetadataFrame):
                raise ServerError("bad_reply", "the server sent a second metadata frame")
            elif frame.request_id == rid:
                return frame

    def _request(self, observation: Mapping[str, Any], stream: bool, control: Mapping[str, Any]) -> tuple[int, bytes]:
        """The request's id and frame, checked first as the server checks it: its fields and
        types (:meth:`RequestFrame.from_map <faster.serving.protocol.RequestFrame.from_map>` with
        the policy's observation spec) and its control fields
        (:func:`~faster.serving.protocol.check_control`, against the metadata of the policy it
        names). A delay without its prefix, a delay that is negative, no int or past H, a prefix
        of the wrong length or width, a schedule the policy does not run, an execution horizon out
        of range raise :class:`~faster.errors.ProtocolError` with the server's code and message,
        and nothing is sent. (A policy the metadata does not list goes to the server, which
        answers for it.)"""
        rid = next(self._ids)
        frame = RequestFrame.of(observation, rid, stream=stream, **control)
        meta = self.metadata_frame
        served = meta.policies.get(meta.model if frame.policy is None else frame.policy)
        if served is None and frame.policy is None:
            served = {"action_dim": meta.action_dim, "horizon": meta.horizon, "schedule": meta.schedule}
            served["schedules"] = meta.schedules
        if served is not None:
            spec = served.get("observation_spec") or meta.observation_spec or None
            check_control(
                RequestFrame.from_map(frame.to_map(), spec),
                action_dim=int(served["action_dim"]),
                horizon=int(served["horizon"]),
                schedules=tuple(served["schedules"]),
                default_schedule=str(served["schedule"]),
            )
        return rid, frame.encode()

    def infer(self, observation: Mapping[str, Any], timeout: float = 60.0, **control: Any) -> dict:
        """Chunk mode: the reply map, as openpi's client returns it (``actions`` [n, A] final
        actions, ``valid``, ``timing``; :meth:`FinalFrame.to_map
        <faster.serving.protocol.FinalFrame.to_map>`); the frame itself is kept in :attr:`last_final`.
        Control fields the server would refuse are refused here, before sending (:meth:`_request`)."""
        rid, data = self._request(observation, False, control)
        self._ws.send(data)
        frame = self._reply(rid, timeout)
        while not isinstance(frame, FinalFrame):  # a partial frame: a faster server sends none in chunk mode
            frame = self._reply(rid, timeout)
        self.last_final = frame
        return frame.to_map()

    def stream(
        self, observation: Mapping[str, Any], timeout: float = 60.0, **control: Any
    ) -> Iterator[tuple[int, np.ndarray, float]]:
        """Streaming mode: yields ``(index, action, finalized_at)`` as each final action
        arrives; the final frame (:class:`~faster.serving.protocol.FinalFrame`) is kept in
        :attr:`last_final`. Control fields the server would refuse are refused here, before
        sending (:meth:`_request`)."""
        rid, data = self._request(observation, True, control)
        self.last_final = None
        self._ws.send(data)
        while True:
            frame = self._reply(rid, timeout)
            if isinstance(frame, FinalFrame):
                self.last_final = frame
                return
            for i, a, t in zip(frame.indices, frame.actions, frame.finalized_at):
                yield int(i), a, float(t)


class WebsocketBackend(EpisodeClock):
    """A :class:`~faster.runtime.client.RobotClient` backend over a websocket (see the module).

    Times: :meth:`start` sets t = 0 (the capture time of tick 0), :meth:`now` is seconds since, as
    :class:`~faster.runtime.wall_clock.WallClockBackend`; drive the loop with
    :func:`faster.runtime.wall_clock.pace`. ``reports``: per request, the TTFA and finish measured
    on the client (seconds after submit); ``delivery_latency``: per action, its arrival here minus
    the server's ``finalized_at`` (seconds; both clocks are this machine's on loopback);
    ``transitions``: ``(clock time, "up" | "down")`` each time the connection came up or went away.
    ``log_deliveries``: keep every delivery with its arrival time (``clock``) in ``deliveries``, to
    check afterwards what ran against what arrived.
    """

    def __init__(
        self,
        uri: str,
        mode: str,
        seed: int = 0,
        token: str | None = None,
        request_timeout: float = 2.0,
        backoff: tuple[float, float] = (0.05, 1.0),
        connect_timeout: float | None = 30.0,
        clock: Callable[[], float] = time.perf_counter,
        log_deliveries: bool = False,
    ):
        from ..runtime.modes import get_mode

        get_mode(mode)  # an unknown name: InvalidArgumentError listing the registry
        if not request_timeout > 0 or not 0 < backoff[0] <= backoff[1]:
            raise InvalidArgumentError(
                f"need request_timeout > 0 and 0 < backoff[0] <= backoff[1]; got {request_timeout}, {backoff}"
            )
        self.uri, self.mode, self.seed, self.token = uri, mode, seed, token
        self.request_timeout, self.backoff = request_timeout, backoff
        self.clock = clock
        self._t0: float | None = None
        self._sink: Callable[[Delivery], None] | None = None
        self._ready: deque[Delivery] = deque()  # without a sink: for poll()
        self._pending: dict[int, dict[str, float | None]] = {}  # request id -> submitted, last frame, ttfa
        self.metadata_frame: MetadataFrame | None = None
        self.reports: list[dict[str, Any]] = []
        self.delivery_latency: list[float] = []
        self.counts = {
            "connects": 0,
            "disconnects": 0,
            "timeouts": 0,
            "errors": 0,
            "ignored": 0,
            "failed_sends": 0,
            "sink_errors": 0,
        }
        self.last_error: str | None = None
        self.transitions: list[tuple[float, str]] = []
        self.deliveries: list[tuple[float, Delivery]] | None = [] if log_deliveries else None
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
            raise ServerError(
                "unreachable", f"no policy server at {self.uri} after {timeout:.1f} s (last error: {self.last_error})"
            )

    @property
    def connected(self) -> bool:
        """Whether a connection is up now."""
        return self._connected.is_set()

    @property
    def horizon(self) -> int | None:
        """The served policy's H (from the metadata frame), once connected."""
        return None if self.metadata_frame is None else self.metadata_frame.horizon

    @property
    def metadata(self) -> dict | None:
        """The served policy's metadata frame as a map (as :attr:`PolicyClient.metadata`), once connected."""
        return None if self.metadata_frame is None else self.metadata_frame.to_map()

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
        except Exception:  # noqa: BLE001 - closing anyway; a connection attempt still waiting is stopped
            self._main.cancel()
            concurrent.futures.wait([self._main], timeout=2)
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
        frame = RequestFrame.of(
            request.observation,
            request.id,
            stream=args["streamed"],
            schedule=args["schedule"],
            delay=args["delay"],
            prefix=args["prefix"],
            horizon=args["horizon"],
            seed=self.seed * 1_000_003 + request.id,
            step=request.step,
            timing=args["timing"],
        ).encode()  # packed here, on the control thread
        now = self.clock()
        # how long after its observation's capture the request goes (the tick's own work, a late tick)
        lag = 0.0 if self._t0 is None else max(0.0, now - (self._t0 + request.time))
        self._loop.call_soon_threadsafe(self._send, request.id, frame, now, lag)

    def poll(self, now: float) -> list[Delivery]:
        out = []
        while self._ready:
            out.append(self._ready.popleft())
        return out

    # ------------------------------------------------------------------ receiver thread
    def _deliver(self, delivery: Delivery) -> None:
        if self.deliveries is not None:
            self.deliveries.append((self.clock(), delivery))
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

    def _send(self, request_id: int, frame: bytes, submitted: float, lag: float = 0.0) -> None:
        self._pending[request_id] = {"submitted": submitted, "last": submitted, "ttfa": None, "lag": lag}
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
            frame = decode_server_frame(message)
        except ProtocolError as exc:
            self.counts["errors"] += 1
            self.last_error = f"bad frame: {exc.code}: {exc.message}"
            return
        if isinstance(frame, MetadataFrame):
            self.counts["errors"] += 1
            self.last_error = "bad frame: a second metadata frame"
            return
        rid = frame.request_id
        info = self._pending.get(rid) if isinstance(rid, int) and not isinstance(rid, bool) else None
        if isinstance(frame, ErrorFrame):
            self.counts["errors"] += 1
            self.last_error = f"{frame.code}: {frame.message}"
            if info is not None:
                self._fail(rid, self.last_error)
            return
        if info is None:  # a reply to a request given up (or never made): never executed
            self.counts["ignored"] += 1
            return
        info["last"] = arrived
        indices = frame.indices
        if len(indices) and info["ttfa"] is None:
            info["ttfa"] = arrived - info["submitted"]
        if isinstance(frame, FinalFrame):
            self._pending.pop(rid, None)
            report = {
                "request": rid,
                "ttfa": info["ttfa"],
                "finish": arrived - info["submitted"],
                "server": frame.timing.to_map(),
            }
            t = frame.timing
            if t.backbone_ms is not None and t.expert_ms is not None and t.ttfa_ms is not None and info["ttfa"]:
                # the timing a deadline schedule plans with, from the observation's capture: the
                # request's lag behind it, the wire, the server's queue and backbone pass
                wire = max(0.0, info["ttfa"] - t.ttfa_ms / 1e3)
                report["t_vlm"] = info["lag"] + (t.queue_ms + t.backbone_ms) / 1e3 + wire
                report["t_ae"] = t.expert_ms / 1e3
            self.reports.append(report)
            actions = frame.actions if frame.chunk else np.zeros((0, 0), np.float32)
            self._deliver(Delivery(rid, indices, actions, done=True))
        else:
            self._deliver(Delivery(rid, indices, frame.actions))
        if frame.finalized_at is not None and len(indices):  # finalized on the server -> in the buffer
            in_buffer = time.time()
            self.delivery_latency.extend(
                (in_buffer - np.broadcast_to(np.asarray(frame.finalized_at, np.float64), len(indices))).tolist()
            )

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
        with contextlib.suppress(Exception):  # the connection is going anyway
            await self._ws.send(CancelFrame(request_id).encode())

    async def _run(self) -> None:
        watchdog = asyncio.create_task(self._watchdog())
        wait = self.backoff[0]
        at_once = float("-inf")  # the last reconnection made without a wait
        while not self._closing:
            try:
                async with connect_async(
                    self.uri,
                    additional_headers=_headers(self.token),
                    open_timeout=5,
                    compression=None,
                    max_size=64 << 20,
                    ping_interval=5,
                    ping_timeout=5,
                ) as ws:
                    self.metadata_frame = _metadata(_decode(await ws.recv()))
                    self._ws = ws
                    self.counts["connects"] += 1
                    self.transitions.append((self.clock(), "up"))
                    self._connected.set()
                    wait = self.backoff[0]
                    async for message in ws:
                        self._on_frame(message)
            except Exception as exc:  # noqa: BLE001 - refused, reset, closed, 401: retry with backoff
                self.last_error = f"{type(exc).__name__}: {exc}"
            finally:
                lost = self._connected.is_set() and not self._closing  # lost, not closed by us
                if lost:
                    self.counts["disconnects"] += 1
                    self.transitions.append((self.clock(), "down"))
                self._ws = None
                self._connected.clear()
                for rid in list(self._pending):
                    self._fail(rid, "disconnected")
            if self._closing:
                break
            if lost and self.clock() - at_once > 1.0:  # it was up: another replica may take us now
                at_once = self.clock()  # (a balancer's next pick); once a second at most, then backoff
                continue
            await asyncio.sleep(wait)
            wait = min(2 * wait, self.backoff[1])
        watchdog.cancel()
        await asyncio.gather(watchdog, return_exceptions=True)
