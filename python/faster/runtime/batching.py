"""Continuous batching: many requests share one backbone pass and one expert pass per Euler step.

FASTER's flow time is per token (Section 3.3), so requests with different delays, prefixes,
schedules and execution horizons, each at its own Euler step, can share one batched expert
forward: row b is its request's live buffer at its own local timesteps tau^{j_b}, reading its
own backbone cache. :class:`BatchEngine` runs them in rounds; each :meth:`BatchEngine.step`
is one step boundary:

1. **join**: the requests added since the last round are checked and their samplers set up
   (:meth:`faster.policy.policy.Policy.open`), then one batched backbone pass per policy encodes
   them all (:meth:`~faster.policy.policy.Policy.encode_batch`); a request never waits for a batch
   to finish, only for the round in progress;
2. **step**: per policy, one batched expert pass computes the velocity of every batched row
   (:meth:`~faster.policy.policy.Policy.velocity_batch`), and each row's own stream applies it
   (its Euler update in the core, its prefix rows held, its newly final actions streamed, its
   early stop); rows whose sampler is not a plain velocity call per step (inference-time RTC
   with its VJP or its stop-gradient guidance, pi-R^2's staircase) run their own step, and BID
   samples its chunks whole when it joins;
3. **leave**: a finished, failed or cancelled row leaves at once.

Every mode keeps its meaning: a row's actions are those of
:func:`faster.runtime.inference.generate` for the same request and seed (to float tolerance:
a batched matrix product may round differently), and a whole chunk is still delivered once,
at the end, with only its final rows. The engine is single-threaded and does no padding: the
caller (the server, in its model thread) owns it, times deliveries (a
:class:`~faster.runtime.latency.LatencyProfile`: :func:`~faster.runtime.inference.padded_time`)
and decides how many rows may run at once (:attr:`BatchEngine.free`).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from ..errors import CancelledError, InvalidArgumentError
from ..schedule import sampling_schedule
from .inference import Carry, Produced, carried_stream, chunk_produced, done_produced, event_produced

__all__ = ["BatchEngine", "Outcome"]


@dataclass
class Outcome:
    """What one round did for one request (``key``): the deliveries it produced this round, in
    order; ``done`` once it has left (finished, failed or cancelled); ``error`` why it failed
    (a :class:`~faster.errors.CancelledError` when cancelled); ``joined``: the
    ``time.perf_counter()`` of the round it joined in; ``batch``: the rows of the expert pass it
    was a row of (1 when it ran its own step, 0 when no step ran); ``finalized``: the
    ``time.perf_counter()`` at which this round's deliveries were final (its Euler step and its
    bookkeeping done; 0.0 when it produced none); ``model_fault``: the error came from the
    model (its backbone pass, an expert step, or what the step returned), not from the request's
    own checks at its join: a server bug to report as such, not the client's."""

    key: Any
    produced: list[Produced] = field(default_factory=list)
    done: bool = False
    error: BaseException | None = None
    joined: float = 0.0
    batch: int = 0
    finalized: float = 0.0
    model_fault: bool = False


@dataclass(eq=False)
class _Row:
    key: Any
    policy: Any
    request_id: int
    observation: Mapping[str, Any]
    args: dict[str, Any]
    streamed: bool
    cancel: threading.Event | None
    carry: Carry | None
    step_at: int
    joined: float = 0.0
    stream: Any = None
    cache: Any = None  # the row's backbone cache when its steps are batched
    last: int = 0  # the Euler step of its last streamed action
    carried: bool = False
    pace: Any = None
    steps: int = 0  # the steps the engine has run for it

    def next_at(self) -> float:
        """The ``perf_counter`` before which its next step may not run (0: any time)."""
        return 0.0 if self.pace is None else self.pace(self.steps + 1)


class BatchEngine:
    """Rounds of batched inference over many requests and policies (see the module).

    ``max_batch``: how many requests may be in flight at once (:attr:`free` says how many more
    may be added now); 1 is sequential serving, one request at a time.
    """

    def __init__(self, max_batch: int = 16):
        if int(max_batch) < 1:
            raise InvalidArgumentError(f"max_batch must be >= 1, got {max_batch}")
        self.max_batch = int(max_batch)
        self._rows: list[_Row] = []
        self._joining: list[_Row] = []
        self._made: Callable[[Outcome], None] | None = None  # this round's (step's ``made``)

    def __len__(self) -> int:
        """Requests in flight: running, and added but not yet joined."""
        return len(self._rows) + len(self._joining)

    def ready_at(self) -> float | None:
        """When the next round has a step to run (``time.perf_counter()``; now or earlier: at
        once), None when nothing is in flight."""
        if self._joining:
            return 0.0
        if not self._rows:
            return None
        return min(row.next_at() for row in self._rows)

    @property
    def free(self) -> int:
        """How many more requests may be added before the batch is full."""
        return self.max_batch - len(self)

    def add(
        self,
        key: Any,
        policy,
        observation: Mapping[str, Any],
        request_id: int,
        *,
        schedule: str = "has",
        streamed: bool = True,
        delay: int = 0,
        prefix: Any = None,
        horizon: int | None = None,
        seed: int | None = None,
        cancel: threading.Event | None = None,
        carry: Carry | None = None,
        step: int = 0,
        pace: Any = None,
        timing: Any = None,
    ) -> None:
        """Queues a request (the arguments of :func:`~faster.runtime.inference.generate`); it
        joins at the next round, where its errors (a bad prefix, ...) come out as its
        :class:`Outcome`. ``key`` names it in the outcomes. ``pace(j)``: the
        ``time.perf_counter()`` before which its step j may not run (a latency profile's pace:
        the rounds before leave it out)."""
        if self.free <= 0:
            raise InvalidArgumentError(f"the batch is full ({self.max_batch} requests in flight)")
        args = dict(schedule=schedule, delay=delay, prefix=prefix, horizon=horizon, seed=seed, timing=timing)
        row = _Row(key, policy, request_id, observation, args, streamed, cancel, carry, step, pace=pace)
        self._joining.append(row)

    def step(self, lookahead: float = 0.0, made: Callable[[Outcome], None] | None = None) -> list[Outcome]:
        """One round: the joiners' batched backbone pass, one batched expert step, the solo
        rows' steps; an :class:`Outcome` for every request in flight (possibly with nothing
        produced: a row that made no action final this step, or one its ``pace`` holds back).
        ``lookahead``: a row paced to step within that many seconds steps in this round
        already (so that rows a little out of phase share their passes). ``made``: called with
        each row's outcome the moment its step's bookkeeping is done, before the next row's
        (a server sends its new actions from there: a row does not wait for the rows after it)."""
        self._made = made
        now = time.perf_counter()
        outcomes: dict[int, Outcome] = {}
        joining, self._joining = self._joining, []
        batched_joiners: dict[int, tuple[Any, list[tuple[_Row, Any]]]] = {}
        for row in joining:
            row.joined = now
            out = outcomes[id(row)] = Outcome(row.key, joined=now)
            try:
                opened = self._open(row)
            except BaseException as exc:  # noqa: BLE001 - this request's error, the others go on
                out.done, out.error = True, exc
                continue
            self._rows.append(row)
            if opened is not None:
                batched_joiners.setdefault(id(row.policy), (row.policy, []))[1].append((row, opened))
        for policy, group in batched_joiners.values():
            self._encode(policy, group, outcomes)

        for row in self._rows:
            out = outcomes.setdefault(id(row), Outcome(row.key, joined=row.joined))
            if not out.done and row.cancel is not None and row.cancel.is_set():
                out.done, out.error = True, CancelledError("the generation was cancelled")
        groups: dict[int, tuple[Any, list[_Row]]] = {}
        for row in self._rows:
            out = outcomes[id(row)]
            if out.done or row.next_at() > now + lookahead:
                continue
            row.steps += 1
            if row.cache is None:  # its sampler runs its own steps (or it has run whole)
                out.batch = 1
                self._advance(row, None, out)
            else:
                groups.setdefault(id(row.policy), (row.policy, []))[1].append(row)
        for policy, rows in groups.values():
            self._batched_step(policy, rows, outcomes)
        self._rows = [row for row in self._rows if not outcomes[id(row)].done]
        return list(outcomes.values())

    # ------------------------------------------------------------------------------ internals
    def _open(self, row: _Row):
        """Sets the row's stream up; the :class:`~faster.policy.policy.OpenStream` when its
        steps join the batch (it waits for the batched backbone pass), else None."""
        if sampling_schedule(row.args["schedule"]).sampler == "stream":  # plain velocity calls: batched
            opened = row.policy.open(row.observation, cancel=row.cancel, start_time=row.joined, **row.args)
            row.stream = opened.stream
            return opened
        row.stream, row.carried = carried_stream(
            row.policy, row.observation, cancel=row.cancel, carry=row.carry, step=row.step_at, **row.args
        )
        return None

    def _encode(self, policy, group: list[tuple[_Row, Any]], outcomes: dict[int, Outcome]) -> None:
        t = time.perf_counter()
        try:
            caches = policy.encode_batch([opened.arrays for _, opened in group])
            dt = time.perf_counter() - t
            for (row, opened), cache in zip(group, caches, strict=True):
                opened.attach(cache)
                row.cache = cache
                row.stream.report.encode_time = dt
        except BaseException as exc:  # noqa: BLE001 - the joiners of this pass fail, the rest go on
            for row, _ in group:
                out = outcomes[id(row)]
                out.done, out.error, out.model_fault = True, exc, True

    def _batched_step(self, policy, rows: list[_Row], outcomes: dict[int, Outcome]) -> None:
        try:
            inputs = [row.stream.velocity_input() for row in rows]
            v = policy.velocity_batch([row.cache for row in rows], [x for x, _ in inputs], [t for _, t in inputs])
        except BaseException as exc:  # noqa: BLE001 - the pass failed: its rows fail, the rest go on
            for row in rows:
                out = outcomes[id(row)]
                out.done, out.error, out.model_fault = True, exc, True
            return
        for i, row in enumerate(rows):
            out = outcomes[id(row)]
            out.batch = len(rows)
            self._advance(row, v[i], out)

    def _advance(self, row: _Row, velocity, out: Outcome) -> None:
        """One Euler step of the row (or none: a stream that ran whole at its join), then its
        deliveries, as :func:`~faster.runtime.inference.generate` makes them."""
        stream = row.stream
        report = stream.report
        try:
            events = stream.step(velocity) if hasattr(stream, "step") and not stream.done else []
            if row.streamed:
                for event in events:
                    row.last = event.step
                    out.produced.append(event_produced(row.request_id, event, report))
            if getattr(stream, "done", True):
                if row.carried:
                    row.carry.keep(row.step_at, row.args["delay"], stream.carry())
                if row.streamed:
                    out.produced.append(done_produced(row.request_id, row.policy.config.action_dim, row.last, report))
                else:
                    out.produced.append(chunk_produced(row.request_id, stream))
                out.done = True
        except BaseException as exc:  # noqa: BLE001 - this row's error (cancelled, diverged, ...)
            out.done, out.error = True, exc
            out.model_fault = not isinstance(exc, CancelledError)
        if out.produced:
            out.finalized = time.perf_counter()
            if self._made is not None:
                self._made(out)
