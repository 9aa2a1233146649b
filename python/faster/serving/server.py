"""The policy server: `faster serve` (paper Section 3.3, Appendix C.2; docs/design.md section 6).

    faster serve --port 8000                         # the shipped reaction policy
    faster serve --checkpoint pick --token s3cret --profile xvla-4060

A websocket server (asyncio) speaking :mod:`faster.serving.protocol`: openpi's chunk mode, so an
unchanged ``openpi_client.websocket_client_policy.WebsocketClientPolicy`` works, and the
streaming mode, in which each action goes out the moment its Euler step makes it final.

- Continuous batching (:mod:`faster.runtime.batching`): up to ``max_batch`` requests are in flight
  at once, one per connection; those that came in during a round share one backbone pass at the
  next step boundary, and every running one shares one expert pass per Euler step (per policy),
  each with its own schedule, prefix, Euler step and early stop. The rounds run on the event loop,
  between its I/O, so a round's frames are on their sockets the moment it ends. ``max_batch=1``
  is sequential serving (one request at a time).
- Waiting requests are admitted round-robin across connections (each connection's own in
  order, one at a time), so a client that sends many cannot starve the others: another
  connection's request joins at the next step boundary. Each connection may have at most
  ``max_queued`` unfinished (its running one included), and the server at most
  ``max_pending`` waiting in all (admission
  control: a request beyond either gets a ``queue_full`` error frame and nothing of it runs).
- Several policies: ``PolicyServer({"name": policy, ...})`` (``faster serve --policy
  NAME=CHECKPOINT ...``); a request picks one with ``policy``, the metadata frame lists them.
- A connection that goes away cancels its running generation at the next Euler step (and its
  waiting ones at once), which frees the model for the next client.
- A bad frame gets an error frame (:class:`~faster.serving.protocol.ErrorCode`); nothing of it runs,
  and the connection and the server keep serving.
- ``token``: clients must send ``Authorization: Bearer <token>`` (or openpi's ``Api-Key``)
  or ``?token=`` in the URL; otherwise the handshake is refused with 401. ``GET /healthz``
  answers 200 without it.
- ``max_message_bytes``: a larger frame is refused with ``too_large`` (up to twice the limit
  the frame is read and answered; beyond, websockets closes the connection with code 1009,
  since reading it would be unbounded).
- ``profile``: pad each backbone pass and expert step to a GPU's durations
  (:mod:`faster.runtime.latency`), so that this machine's small model keeps a real VLA's timing in
  wall-clock time: each request's step j runs no earlier than t_VLM + (j - 1) t_AE after its
  start and its frames go out at :func:`faster.runtime.inference.padded_time` (a GPU on which a
  small batch costs what one request does).
- ``GET /healthz`` says the process is alive; ``GET /readyz`` that it is ready for traffic (every
  policy loaded and, with ``warmup``, sampled once; not draining): 503 otherwise, with the reason.
- SIGTERM (``faster serve``) or :meth:`PolicyServer.drain`: a graceful drain. The server takes
  no new connection (503) and no new request (``queue_full``), closes each connection with 1001
  (going away) the moment it has nothing in flight, so that its client reconnects to another
  replica at once, lets the requests in flight run for up to ``drain_timeout`` seconds, and
  cancels the rest.
- ``GET /metrics``: the Prometheus text exposition of :mod:`faster.serving.metrics` (requests,
  time to first action, queue depth, per-action delivery, errors by code); it asks for the
  token when the server has one.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import functools
import heapq
import hmac
import http
import itertools
import json
import logging
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import parse_qs, urlsplit

import numpy as np

from .._extras import requires

with requires("serve", __name__):
    from websockets.asyncio.server import serve
    from websockets.exceptions import ConnectionClosed
    from websockets.protocol import State

    _OPEN = State.OPEN

from ..errors import CancelledError, FasterError, InvalidArgumentError
from ..runtime.batching import BatchEngine
from ..runtime.inference import Carry, padded_time
from ..runtime.timing import timing_sample
from .metrics import CONTENT_TYPE, COUNTERS, JsonFormatter, ServerMetrics
from .protocol import (
    CancelFrame,
    ErrorCode,
    ErrorFrame,
    FinalFrame,
    FrameError,
    InferenceRequest,
    ProtocolError,
    ReplyTiming,
    code_for,
    decode_client_frame,
    encode_partial,
    metadata,
    parse_request,
)

__all__ = ["ServerConfig", "ServerStats", "PolicyServer"]

log = logging.getLogger("faster.serving.server")


@dataclass(frozen=True)
class ServerConfig:
    """Where and how the server listens. ``port`` 0 picks a free port (:attr:`PolicyServer.port`);
    ``ping_interval`` / ``ping_timeout`` in seconds (None: no keep-alive pings). ``max_batch``:
    requests in flight at once, sharing their passes (continuous batching; 1: one at a time);
    ``yield_after_write``: seconds the model gives its CPU up after writing frames, before its
    next round, so that a receiver on this machine (loopback) woken on this CPU runs first
    (0: never; across machines it only costs). ``warmup``: each policy samples its example
    observation once before ``GET /readyz`` says ready (`faster serve` does; off, it is ready once
    listening). ``drain_timeout``: seconds a draining
    server (SIGTERM, :meth:`PolicyServer.drain`) lets its requests run before it cancels them."""

    host: str = "127.0.0.1"
    port: int = 8000
    token: str | None = None
    max_message_bytes: int = 4 << 20
    ping_interval: float | None = 20.0
    ping_timeout: float | None = 20.0
    profile: str | None = None
    control_rate: float = 30.0
    max_queued: int = 4
    max_pending: int = 64
    max_batch: int = 16
    yield_after_write: float = 1e-4
    seed: int = 0
    warmup: bool = False
    drain_timeout: float = 5.0

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise InvalidArgumentError(f"port must lie in [0, 65535], got {self.port}")
        if self.max_message_bytes < 1024:
            raise InvalidArgumentError(f"max_message_bytes must be >= 1024, got {self.max_message_bytes}")
        if self.max_queued < 1:
            raise InvalidArgumentError(f"max_queued must be >= 1, got {self.max_queued}")
        if self.max_batch < 1:
            raise InvalidArgumentError(f"max_batch must be >= 1 (1: one request at a time), got {self.max_batch}")
        if self.max_pending < self.max_queued:
            raise InvalidArgumentError(f"max_pending must be >= max_queued ({self.max_queued}), got {self.max_pending}")
        for name in ("ping_interval", "ping_timeout"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise InvalidArgumentError(f"{name} must be > 0 or None, got {v}")
        if self.token is not None and not self.token:
            raise InvalidArgumentError("token must be a non-empty string or None")
        if not self.drain_timeout >= 0:
            raise InvalidArgumentError(f"drain_timeout must be >= 0 s, got {self.drain_timeout}")


@dataclass
class ServerStats:
    """Counters, updated on the server's event loop (through :meth:`add`, whose lock lets other
    threads read a consistent count); each count also goes to ``metrics`` (the server's
    Prometheus counters)."""

    connections: int = 0
    requests: int = 0  # accepted for inference
    completed: int = 0
    cancelled: int = 0  # their client went away (or cancelled them) first
    actions_sent: int = 0
    errors: collections.Counter = field(default_factory=collections.Counter)  # error frames by code
    metrics: ServerMetrics | None = field(default=None, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            if name in COUNTERS:
                setattr(self, name, getattr(self, name) + n)
            else:
                self.errors[name] += n
        if self.metrics is not None:
            self.metrics.count(name, n)

    def as_dict(self) -> dict[str, Any]:
        return {
            "connections": self.connections,
            "requests": self.requests,
            "completed": self.completed,
            "cancelled": self.cancelled,
            "actions_sent": self.actions_sent,
            "errors": dict(self.errors),
        }


MAX_OUTGOING = 1024  # frames waiting to go out on one connection; a client that does not read is dropped


@dataclass(eq=False)
class _Connection:
    id: int
    out: asyncio.Queue
    ws: Any = None
    delivery: Any = None  # the server's per-action delivery histogram
    queued: int = 0
    closed: bool = False
    sending: bool = False  # the sender is writing a frame (it may wait for the socket to drain)
    last_when: float = 0.0  # the loop time of its last frame scheduled for later (latency padding)
    timers: int = 0  # its frames waiting on a timer (a frame due now goes after them)
    jobs: set = field(default_factory=set)
    carries: dict = field(default_factory=dict)  # per policy, what its carrying schedule (pi-R^2) continues

    def push(self, frame: bytes | None, finalized: float | None = None, actions: int = 0) -> None:
        """Sends a frame (event loop only): written to the socket at once when nothing of this
        connection waits to go out, else queued for its sender (``None``: the sender ends).
        ``finalized``: the ``time.perf_counter()`` at which its ``actions`` final actions were
        made (their delivery is measured from it)."""
        if frame is not None and self.closed:  # nobody reads it any more
            return
        if frame is not None and not self.sending and self.out.empty() and self._write(frame):
            self.delivered(finalized, actions)
            return
        if frame is not None and self.out.qsize() >= MAX_OUTGOING:
            if not self.closed:  # it does not read what it asks for: drop it
                self.closed = True
                asyncio.ensure_future(self.ws.close(1008, "too many unread frames"))
            return
        self.out.put_nowait(None if frame is None else (frame, finalized, actions))

    def _write(self, frame: bytes) -> bool:
        """The frame onto the socket now, as ``ws.send`` does without its coroutine: the
        websocket protocol frames it and the transport writes it (its own buffer if the socket
        is full). False (nothing written) when the connection is not open or is being
        drained: the sender then sends it, in order."""
        ws = self.ws
        protocol = getattr(ws, "protocol", None)
        if protocol is None or getattr(ws, "paused", True) or protocol.state is not _OPEN:
            return False
        try:
            protocol.send_binary(frame)
        except Exception:  # noqa: BLE001 - not sendable now: the sender's send will say why
            return False
        with contextlib.suppress(Exception):  # a transport that fails closes the connection: its reader sees it
            ws.send_data()
        return True

    def delivered(self, finalized: float | None, actions: int) -> None:
        if finalized is not None and self.delivery is not None:
            dt = time.perf_counter() - finalized
            for _ in range(actions):
                self.delivery.observe(dt)


@dataclass(eq=False)
class _Job:
    conn: _Connection
    request: InferenceRequest
    received: float
    cancel: threading.Event = field(default_factory=threading.Event)
    start: float = 0.0  # when it joined the batch
    ttfa: float | None = None
    first_step: int | None = None  # the Euler step that made its first action final
    sent: int = 0
    last_due: float = 0.0  # when its last frame may go out


class _FairQueue:
    """The waiting requests (event loop only). Round-robin over connections, FIFO within one:
    the next job is the oldest of the connection served least recently (one never served comes
    first), and a connection has at most one job in flight (its requests run one at a time, in
    order; other connections' share the batch). ``pending``: the jobs waiting, over every
    connection; ``wake`` is set when one may be taken."""

    def __init__(self) -> None:
        self._queues: dict[_Connection, collections.deque] = {}
        self._served: dict[_Connection, int] = {}
        self._busy: dict[_Connection, float] = {}  # in flight, or its last frame due at that perf_counter
        self._turn = itertools.count()
        self.pending = 0
        self.wake = asyncio.Event()

    def put(self, job: _Job) -> None:
        self._queues.setdefault(job.conn, collections.deque()).append(job)
        self.pending += 1
        self.wake.set()

    def drop(self, conn: _Connection) -> list[_Job]:
        self._served.pop(conn, None)
        jobs = list(self._queues.pop(conn, ()))
        self.pending -= len(jobs)
        return jobs

    def release(self, conn: _Connection, at: float | None = None) -> None:
        """``conn``'s job has left the batch; its next may start (at ``at``, its last frame's
        padded time)."""
        if at is None or at <= time.perf_counter():
            self._busy.pop(conn, None)
            self.wake.set()
        else:
            self._busy[conn] = at

    def next_release(self) -> float | None:
        """The earliest padded time at which a held connection's next job may start."""
        return min((u for u in self._busy.values() if u != _IN_FLIGHT), default=None)

    def _ready(self) -> list[_Connection]:
        """The connections with a job waiting and nothing in flight (the held ones whose time
        has come are let go)."""
        now = time.perf_counter()
        for conn, until in list(self._busy.items()):
            if until <= now:
                del self._busy[conn]
        return [c for c, jobs in self._queues.items() if jobs and c not in self._busy]

    def can_take(self) -> bool:
        """Whether :meth:`take` would return a job now."""
        return bool(self._ready())

    def take(self, n: int) -> list[_Job]:
        """Up to ``n`` jobs of distinct connections with nothing in flight."""
        ready = self._ready()
        out = []
        for conn in sorted(ready, key=lambda c: self._served.get(c, -1))[: max(n, 0)]:
            self._served[conn] = next(self._turn)
            out.append(self._queues[conn].popleft())
            self._busy[conn] = _IN_FLIGHT
        self.pending -= len(out)
        return out


_IN_FLIGHT = float("inf")
_TIMER_SLACK = 0.0015  # s: a padded frame's timer fires this early, then sleeps to its time
_YIELDS = 3  # loop iterations between rounds: a frame read during a round reaches its handler


class PolicyServer:
    """Serves a policy, or several by name. :meth:`run` blocks (the CLI); :meth:`start` /
    :meth:`stop` run it in a background thread (tests, benchmarks, the demo). ``metadata``: the
    :class:`~faster.serving.protocol.MetadataFrame` it sends on connect."""

    def __init__(self, policy, config: ServerConfig = ServerConfig(), name: str | None = None, pad=None):
        """``policy``: a :class:`~faster.policy.policy.Policy` (called ``name``), or a mapping of
        names to policies: a request picks one with ``policy``, the first serves the requests that
        name none. Each policy's requests share their own batched passes. ``pad``: a
        :class:`~faster.runtime.latency.LatencyProfile` to emulate (default: the config's named
        ``profile``, if any)."""
        from ..runtime.latency import profile as named_profile

        if isinstance(policy, Mapping):
            if not policy or not all(isinstance(k, str) and k for k in policy):
                raise InvalidArgumentError("policies: a non-empty mapping of names (strings) to policies")
            self.policies = dict(policy)
            name = name or next(iter(self.policies))
            if name not in self.policies:
                raise InvalidArgumentError(f"name {name!r} is not among the policies {list(self.policies)}")
            self.policies = {name: self.policies[name], **self.policies}  # the default first
        else:
            name = name or "faster-policy"
            self.policies = {name: policy}
        self.name = name
        self.policy = self.policies[name]
        # each policy's observation keys (a request's fields are its policy's)
        self._specs = {n: p.observation_spec() for n, p in self.policies.items()}
        self.config = config
        if pad is None and config.profile not in (None, "none"):
            pad = named_profile(config.profile)
        self._pad = pad
        self.metadata = metadata(
            self.policy, self.name, config.control_rate, config.profile, config.max_message_bytes, self.policies
        )
        self._metadata_frame = self.metadata.encode()
        self.metrics = ServerMetrics()
        self.stats = ServerStats(metrics=self.metrics)
        self._queue = _FairQueue()
        self.metrics.queue_depth.set_function(lambda: self._queue.pending)
        self.port: int | None = None
        self._seeds = itertools.count()
        self._conn_ids = itertools.count()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._failure: BaseException | None = None
        self._connections: set[_Connection] = set()
        self.warm = threading.Event()  # every policy has sampled once: GET /readyz says ready
        self.warmup_error: str | None = None
        self.draining = False
        self._drain_task: asyncio.Task | None = None
        self._hold_rounds: int | None = None  # fault injection (hold / release): rounds left before a hold
        self.held = threading.Event()  # the model loop waits at a hold

    # ------------------------------------------------------------------------------ running
    def run(self, on_listening=None) -> None:
        """Serves until interrupted (Ctrl-C), :meth:`stop`, or drained (SIGTERM: :meth:`drain`);
        ``on_listening(port)`` once bound."""
        with contextlib.suppress(KeyboardInterrupt):
            asyncio.run(self._main(on_listening, signals=True))

    def drain(self, timeout: float | None = None) -> None:
        """Stops the server gracefully (what SIGTERM does to :meth:`run`): it stops accepting
        connections and requests at once (``GET /readyz`` answers 503, a new request gets
        ``queue_full``), closes each connection with code 1001 (going away) the moment it has
        nothing in flight, so that its client reconnects elsewhere at once, lets the requests in
        flight run for up to ``config.drain_timeout`` seconds, and cancels those still running
        (each gets its final frame) before closing the rest.
        Returns when the server has stopped (``timeout``: at most that long)."""
        if self._loop is None or self._stop is None:
            return
        with contextlib.suppress(RuntimeError):  # the loop has ended
            self._loop.call_soon_threadsafe(self._begin_drain)
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def start(self, timeout: float = 30.0) -> PolicyServer:
        """Serves in a background thread; returns once the port is bound."""
        if self._thread is not None:
            raise InvalidArgumentError("the server is already running")
        self._ready.clear()
        self._thread = threading.Thread(target=self._thread_main, name="faster-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout) or self._failure is not None:
            raise RuntimeError(f"the server did not start: {self._failure!r}")
        return self

    def stop(self, timeout: float = 10.0) -> None:
        if self._loop is not None and self._stop is not None:
            with contextlib.suppress(RuntimeError):  # the loop has ended
                self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def hold(self, rounds: int = 0) -> None:
        """Fault injection, a GPU that stalls: the model runs at most ``rounds`` more rounds (Euler
        steps of the batch), then waits until :meth:`release`; :attr:`held` is set while it waits.
        Meanwhile the server still reads requests and cancellations, refuses what its bounds
        refuse and notices a client that leaves; a cancelled request stops at the round after the
        release. Tests use it to keep a request in flight for as long as they need, instead of
        padding its latency beyond what a slow machine might take."""
        self._hold_rounds = rounds
        self._wake()

    def release(self) -> None:
        """Ends :meth:`hold`: the model runs on."""
        self._hold_rounds = None
        self._wake()

    def _wake(self) -> None:
        if self._loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop has ended
                self._loop.call_soon_threadsafe(self._queue.wake.set)

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def uri(self) -> str:
        """``ws://host:port`` once listening."""
        return f"ws://{self.config.host}:{self.port}"

    def _thread_main(self) -> None:
        try:
            asyncio.run(self._main(None))
        except BaseException as exc:  # reported by start()
            self._failure = exc
            self._ready.set()

    async def _main(self, on_listening, signals: bool = False) -> None:
        cfg = self.config
        self._loop = asyncio.get_running_loop()
        if signals and threading.current_thread() is threading.main_thread():
            import signal

            self._loop.add_signal_handler(signal.SIGTERM, self._begin_drain)
        self._stop = asyncio.Event()
        if not cfg.warmup:  # ready once listening
            self.warm.set()
        self._queue = _FairQueue()  # its wake event belongs to this loop
        self._scheduled: list[float] = []  # the due times of the padded frames not yet out (a heap)
        self._written = False  # a frame went out since the last round
        model = asyncio.create_task(self._model_loop())
        model.add_done_callback(self._model_ended)
        async with serve(
            self._handler,
            cfg.host,
            cfg.port,
            process_request=self._process_request,
            max_size=2 * cfg.max_message_bytes,
            ping_interval=cfg.ping_interval,
            ping_timeout=cfg.ping_timeout,
            compression=None,
            max_queue=64,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            if on_listening is not None:
                on_listening(self.port)
            await self._stop.wait()
        model.cancel()

    # ------------------------------------------------------------------------- drain
    def _begin_drain(self) -> None:
        """On the loop: starts :meth:`_drain` once."""
        if self._drain_task is None and self._stop is not None and not self._stop.is_set():
            self._drain_task = asyncio.ensure_future(self._drain())

    @staticmethod
    def _busy(conn: _Connection) -> bool:
        return conn.queued > 0 or conn.timers > 0 or not conn.out.empty()

    def _in_flight(self) -> bool:
        return any(self._busy(c) for c in self._connections)

    async def _drain(self) -> None:
        """Each connection is closed (1001) the moment it has nothing in flight, so an idle robot
        moves to another replica at once and a busy one as soon as its request is done."""
        self.draining = True
        log.info("draining", extra={"fields": {"event": "draining", "connections": len(self._connections)}})
        closing: dict[_Connection, asyncio.Future] = {}

        def close_idle(everyone: bool = False) -> None:
            for c in list(self._connections):
                if c not in closing and (everyone or not self._busy(c)):
                    closing[c] = asyncio.ensure_future(c.ws.close(1001, "the server is draining: reconnect"))

        deadline = time.perf_counter() + self.config.drain_timeout
        while True:
            close_idle()
            if not self._in_flight() or time.perf_counter() >= deadline:
                break
            await asyncio.sleep(0.005)
        for conn in list(self._connections):  # what is still running stops at its next step
            self._cancel_all(conn)
        self._queue.wake.set()
        while self._in_flight() and time.perf_counter() < deadline + 1.0:  # their final frames out
            close_idle()
            await asyncio.sleep(0.005)
        close_idle(everyone=True)
        await asyncio.gather(*closing.values(), return_exceptions=True)
        self._stop.set()

    # ------------------------------------------------------------------------- handshake
    def _process_request(self, connection, request):
        path = urlsplit(request.path).path
        if path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        not_ready = self.not_ready()
        if path == "/readyz":  # ready: every policy loaded and warmed, and not draining
            if not_ready is not None:
                return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, not_ready + "\n")
            return connection.respond(http.HTTPStatus.OK, "ready\n")
        if not_ready is not None and path != "/metrics":  # a replica not ready takes no connection
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, f"the server is not ready: {not_ready}\n")
        token = self.config.token
        if token is None:
            return self._metrics_response(connection) if path == "/metrics" else None
        offered = parse_qs(urlsplit(request.path).query).get("token", [""])[0]
        auth = request.headers.get("Authorization", "")
        for scheme in ("Bearer ", "Api-Key "):
            if auth.startswith(scheme):
                offered = auth[len(scheme) :].strip()
        if offered and hmac.compare_digest(offered.encode(), token.encode()):
            return self._metrics_response(connection) if path == "/metrics" else None
        self.stats.add("unauthorized")
        return connection.respond(http.HTTPStatus.UNAUTHORIZED, "a valid token is required\n")

    def not_ready(self) -> str | None:
        """Why ``GET /readyz`` answers 503 (draining, a failed warm-up naming the model, warming
        up), or None when the server is ready. A server that is not ready also refuses websocket
        handshakes with 503, so a balancer (``proxy_next_upstream http_503``) tries another replica."""
        if self.draining:
            return "draining"
        if self.warmup_error is not None:
            return self.warmup_error
        if not self.warm.is_set():
            return "warming up"
        return None

    def _metrics_response(self, connection):
        response = connection.respond(http.HTTPStatus.OK, self.metrics.render().decode())
        del response.headers["Content-Type"]
        response.headers["Content-Type"] = CONTENT_TYPE
        return response

    # ------------------------------------------------------------------------ connections
    async def _handler(self, ws) -> None:
        conn = _Connection(next(self._conn_ids), asyncio.Queue(), ws, self.metrics.delivery)
        self._connections.add(conn)
        self.stats.add("connections")
        self.metrics.open_connections.inc()
        log.info("connected", extra={"fields": {"event": "connected", "connection": conn.id}})
        sender = asyncio.create_task(self._sender(ws, conn))
        conn.push(self._metadata_frame)
        try:
            async for message in ws:
                self._on_message(conn, message)
        except ConnectionClosed:
            pass
        finally:
            conn.closed = True
            self._cancel_all(conn)
            self._queue.wake.set()
            conn.out.put_nowait(None)
            await sender
            self._connections.discard(conn)
            self.metrics.open_connections.dec()
            log.info("disconnected", extra={"fields": {"event": "disconnected", "connection": conn.id}})

    async def _sender(self, ws, conn: _Connection) -> None:
        """Sends what :meth:`_Connection.push` could not write at once, in order."""
        while (item := await conn.out.get()) is not None:
            frame, finalized, actions = item
            conn.sending = True
            try:
                await ws.send(frame)
            except ConnectionClosed:
                return
            finally:
                conn.sending = False
            conn.delivered(finalized, actions)

    def _cancel_all(self, conn: _Connection) -> None:
        """Drops the connection's waiting requests (counted cancelled) and cancels its running one
        (it stops at its next Euler step)."""
        for job in self._queue.drop(conn):
            job.cancel.set()
            self.stats.add("cancelled")
        for job in list(conn.jobs):
            job.cancel.set()

    def _refuse(self, conn: _Connection, code: ErrorCode, message: str, request_id: Any = None) -> None:
        self.stats.add(ErrorCode(code).value)
        _log_error(conn.id, request_id, code, message)
        conn.push(ErrorFrame(code, message, request_id).encode())

    def _on_message(self, conn: _Connection, message: Any) -> None:
        try:
            self._handle(conn, message)
        except Exception as exc:  # noqa: BLE001 - a hole in the checks: still an error frame, never a crash
            log.exception("unexpected failure on a request")
            self._refuse(
                conn, ErrorCode.INTERNAL, f"the server could not handle the frame: {type(exc).__name__}: {exc}"
            )

    def _spec_for(self, name: str | None) -> dict[str, Any] | None:
        """The observation spec of the policy a request names (None: a name not served)."""
        return self._specs.get(self.name if name is None else name)

    def _cancel(self, conn: _Connection, request_id: Any) -> None:
        """``{"cancel": request_id}``: drops that request of this connection (waiting or running)."""
        for job in list(conn.jobs):
            if job.request.request_id == request_id and not job.cancel.is_set():
                job.cancel.set()
        self._queue.wake.set()  # the model loop lets it go at once

    def _handle(self, conn: _Connection, message: Any) -> None:
        cfg = self.config
        try:
            frame = decode_client_frame(message, cfg.max_message_bytes, self._spec_for)
        except FrameError as exc:
            return self._refuse(conn, exc.code, exc.message, exc.request_id)
        if isinstance(frame, CancelFrame):
            return self._cancel(conn, frame.request_id)
        request_id = frame.request_id
        policy = self.policies.get(self.name if frame.policy is None else frame.policy)
        if policy is None:
            message = f"unknown policy {frame.policy!r}; this server serves {list(self.policies)}"
            return self._refuse(conn, ErrorCode.BAD_ARGUMENT, message, request_id)
        try:
            request = parse_request(frame, policy)
        except ProtocolError as exc:
            return self._refuse(conn, exc.code, exc.message, request_id)
        full = None  # admission control: the connection's bound, then the server's
        if self.draining:
            full = "the server is draining: reconnect to another replica"
        elif conn.queued >= cfg.max_queued:
            full = f"{conn.queued} requests of this connection are unfinished (at most {cfg.max_queued})"
        elif self._queue.pending >= cfg.max_pending:
            full = f"{self._queue.pending} requests are waiting on this server (at most {cfg.max_pending})"
        if full is not None:
            return self._refuse(conn, ErrorCode.QUEUE_FULL, full, request_id)
        conn.queued += 1
        self.stats.add("requests")
        job = _Job(conn, request, time.perf_counter())
        conn.jobs.add(job)
        self._queue.put(job)

    # ----------------------------------------------------------------------------- model
    def _warm_up(self) -> None:
        """Each policy samples its example observation once (in a worker thread: the loop keeps
        answering /healthz and handshakes; requests wait for the model loop meanwhile)."""
        for name, policy in self.policies.items():
            try:
                policy.infer(policy.example_observation(), schedule=policy.default_schedule, seed=0)
            except Exception as exc:  # noqa: BLE001 - reported by /readyz; requests get `internal`
                self.warmup_error = f"the model {name!r} failed its warm-up: {type(exc).__name__}: {exc}"
                log.error(self.warmup_error)
                return

    def _model_ended(self, task: asyncio.Task) -> None:
        """A model loop that ended other than by the server's stop is a bug: logged, and the
        server stops rather than accept requests it would never answer."""
        if task.cancelled():
            return
        exc = task.exception()
        log.error("the model loop failed; the server stops", exc_info=exc)
        self._failure = exc
        if self._stop is not None:
            self._stop.set()

    async def _model_loop(self) -> None:
        """The model, on the event loop: at each step boundary it admits waiting jobs into the
        batch and runs one round of :class:`~faster.runtime.batching.BatchEngine`, then lets the
        loop send the round's frames and read new requests before the next round. One thread
        does both, so a frame leaves the moment its round ends, with no hand-off between threads
        and no wait for the GIL; a request that arrives during a round joins at the next."""
        if self.config.warmup:  # each policy samples once (allocations, kernels) before it is ready
            await asyncio.to_thread(self._warm_up)
            if self.warmup_error is None:
                self.warm.set()
        engine = BatchEngine(self.config.max_batch)
        queue, pad = self._queue, self._pad
        lookahead = 0.0 if pad is None else pad.t_ae  # rows within a step of their pace share it
        round_time = 0.0  # the last round's
        while True:
            for job in queue.take(engine.free):
                if job.cancel.is_set():  # cancelled while it waited
                    self.stats.add("cancelled")
                    queue.release(job.conn)
                    self._push(job, None, time.perf_counter(), 0, True)
                    continue
                req = job.request
                job.start = time.perf_counter()
                seed = req.seed if req.seed is not None else self.config.seed * 1_000_003 + next(self._seeds)
                engine.add(
                    job,
                    self.policies[self.name if req.policy is None else req.policy],
                    req.observation,
                    req.request_id,
                    schedule=req.schedule,
                    streamed=req.stream,
                    delay=req.delay,
                    prefix=req.prefix,
                    horizon=req.horizon,
                    seed=seed,
                    cancel=job.cancel,
                    carry=None if req.step is None else job.conn.carries.setdefault(req.policy or self.name, Carry()),
                    step=req.step or 0,
                    pace=None if pad is None else functools.partial(_paced, pad, job.start),
                    timing=req.timing,
                )
            ready, now = engine.ready_at(), time.perf_counter()
            if ready is None or ready > now:  # nothing to run now: wait for a job, a release or a pace
                waits = [t - now for t in (ready, queue.next_release()) if t is not None]
                queue.wake.clear()
                if engine.free and queue.can_take():
                    continue
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(queue.wake.wait(), max(min(waits), 0.0) if waits else None)
                continue
            if self._scheduled and self._scheduled[0] - now < 2 * round_time:
                # a padded frame falls due before this round would end: it goes out first
                await asyncio.sleep(max(self._scheduled[0] - now, 0.0))
                continue
            if self._written and self.config.yield_after_write > 0:
                # The CPU to the receivers of what was just written: a waking receiver is often put
                # on this busy CPU (same machine, loopback), where it would wait out the next round.
                self._written = False
                time.sleep(self.config.yield_after_write)
            if self._hold_rounds is not None:
                if self._hold_rounds <= 0:  # held (fault injection): wait for a release or a new job
                    self.held.set()
                    queue.wake.clear()
                    await queue.wake.wait()
                    self.held.clear()  # set again at once if the hold still stands
                    continue
                self._hold_rounds -= 1
            t_round = time.perf_counter()
            # each row's new actions go out the moment its step is done, before the next row's
            outcomes = engine.step(lookahead, made=self._made)
            for outcome in outcomes:  # then the final frames, and the bookkeeping of those that left
                self._deliver(self._final_frames(outcome))
            stepped = sum(1 for o in outcomes if o.batch)
            if stepped:
                self.metrics.batch_size.observe(stepped)
            round_time = time.perf_counter() - t_round
            for _ in range(_YIELDS):  # the senders write; the readers take in what came during the round
                await asyncio.sleep(0)

    def _due(self, job: _Job, now: float, step: int | None) -> float:
        """When a delivery of ``job`` made final after Euler step ``step`` (None: its whole
        chunk) may go out: now, or at its padded time under the latency profile."""
        if self._pad is None:
            return now
        return max(now, job.start + padded_time(self._pad, job.request.schedule, step))

    def _made(self, outcome) -> None:
        """:meth:`BatchEngine.step`'s ``made``: a row's new actions onto its socket."""
        self._deliver(self._partial_frames(outcome))

    def _partial_frames(self, outcome) -> list:
        """Streaming: the frame of the actions one request's round made final, as a list of
        ``(job, frame, due, actions, finished)`` (:meth:`_deliver`): ``due`` the ``perf_counter``
        at which the frame may go out (the moment its step made them final, or later by the
        latency profile), ``actions`` how many final actions it carries. One step, one time."""
        job: _Job = outcome.key
        req = job.request
        made = [p for p in outcome.produced if len(p.delivery.indices)] if req.stream else ()
        if not made:
            return []
        now = time.perf_counter()
        due = self._due(job, outcome.finalized, made[-1].step)  # set: it produced
        job.last_due = due
        if job.ttfa is None:
            job.ttfa = due - job.start
            job.first_step = made[0].step
        if len(made) == 1:
            indices, actions = made[0].delivery.indices, made[0].delivery.actions
        else:
            indices = np.concatenate([p.delivery.indices for p in made])
            actions = np.concatenate([p.delivery.actions for p in made])
        n = len(indices)
        frame = encode_partial(req.request_id, indices, actions, np.full(n, time.time() + (due - now)))
        job.sent += n
        self.stats.add("actions_sent", n)
        return [(job, frame, due, n, False)]

    def _final_frames(self, outcome) -> list:
        """The final or error frame of a request that left in this round (and its bookkeeping),
        as :meth:`_partial_frames` gives them."""
        job: _Job = outcome.key
        req, conn = job.request, job.conn
        items: list = []
        now = time.perf_counter()
        for produced in outcome.produced:
            d = produced.delivery
            if not d.done:
                continue
            n = len(d.indices)
            due = max(self._due(job, outcome.finalized, produced.step if req.stream else None), job.last_due)
            wall = time.time() + (due - now)
            job.last_due = due
            if n and job.ttfa is None:
                job.ttfa = due - job.start
            report = produced.report
            total = due - job.start
            sample = None  # (backbone, expert): where none came after the first action, the pace's step
            if job.ttfa is not None and job.first_step is not None:
                pace_step = None if self._pad is None else self._pad.t_ae
                sample = timing_sample(job.ttfa, total, produced.nfe, job.first_step, t_ae=pace_step)
            backbone, expert = (None, None) if sample is None else sample
            timing = ReplyTiming(
                ttfa_ms=None if job.ttfa is None else job.ttfa * 1e3,
                total_ms=total * 1e3,
                queue_ms=(job.start - job.received) * 1e3,
                steps=produced.nfe,
                early_stopped=bool(report is not None and report.early_stopped),
                backbone_ms=None if backbone is None else backbone * 1e3,
                expert_ms=None if expert is None else expert * 1e3,
            )
            if req.stream:
                final = FinalFrame(req.request_id, job.sent, timing, infer_ms=total * 1e3)
            else:
                final = FinalFrame(
                    req.request_id, n, timing, infer_ms=total * 1e3, actions=d.actions, finalized_at=wall
                )
                self.stats.add("actions_sent", n)
            self.metrics.queue_time.observe(job.start - job.received)
            if job.ttfa is not None:
                self.metrics.ttfa.observe(job.ttfa)
            self.metrics.request_time.observe(total)
            self.stats.add("completed")  # before the reply: a client that has it sees it counted
            if log.isEnabledFor(logging.INFO):
                fields = {"event": "served", "connection": conn.id, "request_id": req.request_id}
                fields.update(stream=req.stream, delay=req.delay, horizon=req.horizon, actions=job.sent or n)
                fields.update({k: getattr(timing, k) for k in ("ttfa_ms", "total_ms", "queue_ms", "steps")})
                fields.update(batch=outcome.batch, policy=req.policy or self.name)
                log.info("served", extra={"fields": fields})
            items.append((job, final.encode(), due, 0 if req.stream else n, True))
        exc = outcome.error
        if exc is not None:
            due = max(time.perf_counter(), job.last_due)
            if isinstance(exc, CancelledError):
                self.stats.add("cancelled")
                items.append((job, None, due, 0, True))
            else:
                if isinstance(exc, FasterError) and not outcome.model_fault:  # the request's own checks at its join
                    code, message = code_for(exc), str(exc)
                else:  # the model failed (a bug of the server's, not the client's): reported, the server keeps serving
                    model = req.policy or self.name
                    log.error("the model %r failed", model, exc_info=exc)
                    code, message = ErrorCode.INTERNAL, f"the model {model!r} failed: {type(exc).__name__}: {exc}"
                self.stats.add(code.value)
                _log_error(conn.id, req.request_id, code, message)
                items.append((job, ErrorFrame(code, message, req.request_id).encode(), due, 0, True))
        if outcome.done:
            self._queue.release(conn, job.last_due if self._pad is not None else None)
        return items

    def _deliver(self, items: list) -> None:
        """Queues each frame on its connection now, or at its padded time; one connection's
        frames keep their order."""
        loop = self._loop
        t_loop, t_perf = loop.time(), time.perf_counter()
        for job, frame, due, actions, finished in items:
            conn = job.conn
            when = t_loop + (due - t_perf)
            if when <= t_loop and conn.timers == 0:  # nothing of this connection waits on a timer
                self._push(job, frame, due, actions, finished)
            else:  # the loop's timers fire up to a millisecond late (epoll's resolution): wake early
                conn.last_when = max(when, conn.last_when + 1e-6)  # after its frames already waiting
                conn.timers += 1
                due = t_perf + (conn.last_when - t_loop)
                heapq.heappush(self._scheduled, due)
                loop.call_at(conn.last_when - _TIMER_SLACK, self._push_at, job, frame, due, actions, finished)

    def _push_at(self, job: _Job, frame: bytes | None, due: float, actions: int, finished: bool) -> None:
        """:meth:`_push` at ``due`` (``perf_counter``), from a timer set up to ``_TIMER_SLACK`` early
        (the timers fire in the order of their times, so this one's is the earliest scheduled)."""
        heapq.heappop(self._scheduled)
        job.conn.timers -= 1
        left = due - time.perf_counter()
        if left > 0:
            time.sleep(left)
        self._push(job, frame, due, actions, finished)

    def _push(self, job: _Job, frame: bytes | None, finalized: float, actions: int, finished: bool) -> None:
        if frame is not None:
            job.conn.push(frame, finalized if actions else None, actions)
            self._written = True
        if finished:
            job.conn.queued -= 1
            job.conn.jobs.discard(job)


def _paced(pad, start: float, step: int) -> float:
    """When a request that began at ``start`` may run its Euler step ``step`` under the latency
    profile ``pad``: once the profile's previous step would be done (the backbone, then t_AE each)."""
    return start + pad.t_vlm + (step - 1) * pad.t_ae


def _log_error(connection: int, request_id: Any, code: ErrorCode, message: str) -> None:
    fields = {"event": "error", "connection": connection, "request_id": request_id, "code": ErrorCode(code).value}
    log.info("error frame: %s", message, extra={"fields": fields})


def _named_checkpoint(spec: str, bare: str | None = None, option: str = "--policy") -> tuple[str, str]:
    """``NAME=CHECKPOINT`` (``faster serve --policy``), or a bare checkpoint named ``bare`` (None:
    by itself)."""
    name, sep, checkpoint = spec.partition("=")
    if not sep:
        return spec if bare is None else bare, spec
    if not name or not checkpoint:
        raise InvalidArgumentError(f"{option} takes NAME=CHECKPOINT, got {spec!r}")
    return name, checkpoint


def checked_device(name: str) -> str:
    """``--device``: ``auto`` (CUDA when there is one), or a torch device this machine has; else
    an :class:`~faster.errors.InvalidArgumentError` that says what there is."""
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError) as exc:
        raise InvalidArgumentError(f"--device {name!r} is not a torch device ({exc}); try auto, cpu or cuda") from None
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise InvalidArgumentError(f"--device {name}: this machine has no CUDA device; use --device cpu (or auto)")
        if device.index is not None and device.index >= count:
            raise InvalidArgumentError(f"--device {name}: this machine has {count} CUDA device(s), cuda:0..{count - 1}")
    elif device.type != "cpu":
        raise InvalidArgumentError(f"--device {name}: the server runs on cpu or cuda")
    return name


def policy_from_factory(spec: str):
    """``--policy-factory MODULE:FUNCTION``: the policy ``FUNCTION()`` returns, checked to be a
    :class:`~faster.policy.policy.Policy` (:class:`~faster.policy.flow.FlowPolicy` wraps any
    flow model); a bad spec, a module or function that is not there, or another return value is
    an :class:`~faster.errors.InvalidArgumentError` naming it."""
    import importlib

    from ..policy.policy import Policy

    module_name, _, function = spec.partition(":")
    if not module_name or not function:
        raise InvalidArgumentError(f"--policy-factory takes MODULE:FUNCTION, got {spec!r}")
    if "" not in sys.path:
        sys.path.insert(0, "")  # the working directory, as `python -m` has it
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise InvalidArgumentError(f"--policy-factory {spec}: cannot import {module_name!r}: {exc}") from None
    make = getattr(module, function, None)
    if not callable(make):
        raise InvalidArgumentError(f"--policy-factory {spec}: {module_name} has no function {function!r}")
    policy = make()
    if not isinstance(policy, Policy):
        raise InvalidArgumentError(
            f"--policy-factory {spec} returned a {type(policy).__name__}, not a faster.Policy "
            "(faster.FlowPolicy wraps a model)"
        )
    return policy


def run_cli(args) -> int:
    """``faster serve``: loads the policy, prints one JSON line once listening, serves."""
    cpus = None
    if args.cpus is not None:  # before torch starts its threads: they inherit the mask
        from ..runtime.affinity import parse_cpus, pin_process

        cpus = parse_cpus(args.cpus)
        pin_process(cpus)
    with requires("policy", "faster serve"):
        import torch

    from ..policy.policy import load_policy, resolve_checkpoint

    torch.set_num_threads(args.threads)
    device = checked_device(args.device)
    named = [_named_checkpoint(spec) for spec in args.policy or ()]
    factory = getattr(args, "policy_factory", None)
    if sum(x is not None and x != [] for x in (args.checkpoint, factory, named)) > 1:
        raise InvalidArgumentError(
            "pass one of --checkpoint (one policy), --policy NAME=CHECKPOINT (several) or --policy-factory"
        )
    if factory is not None:
        named = [(factory.rpartition(":")[2] or factory, None)]
        policies = {named[0][0]: policy_from_factory(factory)}
    else:
        if not named:
            named = [(str(args.checkpoint or "reaction/faster"), args.checkpoint)]
        if len({n for n, _ in named}) != len(named):
            raise InvalidArgumentError(f"each --policy needs its own name, got {[n for n, _ in named]}")
        policies = {n: load_policy(c, device=device) for n, c in named}
    name = named[0][0]
    for spec in args.weak_checkpoint or ():  # BID's weak policies: NAME=CHECKPOINT, or the default's
        weak_name, weak = _named_checkpoint(spec, bare=name, option="--weak-checkpoint")
        if weak_name not in policies:
            raise InvalidArgumentError(f"--weak-checkpoint names {weak_name!r}; this server serves {list(policies)}")
        policies[weak_name].weak_policy = load_policy(weak, device=device)
    config = ServerConfig(
        host=args.host,
        port=args.port,
        token=args.token,
        max_message_bytes=args.max_message_bytes,
        ping_interval=args.ping_interval or None,
        ping_timeout=args.ping_interval or None,
        profile=args.profile,
        max_queued=args.max_queued,
        max_pending=args.max_pending,
        max_batch=args.max_batch,
        seed=args.seed,
        warmup=getattr(args, "warmup", True),
        drain_timeout=getattr(args, "drain_timeout", 5.0),
    )
    server = PolicyServer(policies, config, name=name)
    if args.log_json:  # one JSON object per line: every request served, error frame, connection
        handler = logging.StreamHandler()
        handler.setFormatter(JsonFormatter())
        logging.basicConfig(level=logging.INFO, handlers=[handler])
    else:
        logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")

    def listening(port: int) -> None:
        print(
            json.dumps(
                {
                    "listening": f"ws://{args.host}:{port}",
                    "port": port,
                    "model": name,
                    "checkpoint": factory or str(resolve_checkpoint(named[0][1] or "reaction/faster")),
                    "policies": {n: factory or str(resolve_checkpoint(c or "reaction/faster")) for n, c in named},
                    "device": device,
                    "profile": args.profile,
                    "auth": args.token is not None,
                    "cpus": None if cpus is None else sorted(cpus),
                }
            ),
            flush=True,
        )

    server.run(on_listening=listening)
    print(json.dumps({"stopped": True, **server.stats.as_dict()}), file=sys.stderr, flush=True)
    return 0
