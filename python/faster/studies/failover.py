"""Failover in closed loop: robots in wall-clock time through nginx to policy-server replicas,
one replica killed (SIGKILL) mid-episode, then another drained (SIGTERM), each restarted on its
port as a redeploy would.

Each robot is a thread running MuJoCo episodes of ``task`` back to back at the control rate, a
:class:`~faster.runtime.client.RobotClient` over a :class:`~faster.serving.ws_client.WebsocketBackend`
(one connection per episode) to the :class:`~faster.serving.balancer.Balancer`'s address. The
replicas are ``faster serve`` processes (:class:`~faster.studies.demo.ServerProcess`) emulating
``profile``. What is measured, per robot:

- ``held``: ticks the arm held for want of an action, after each episode's start-up (the stalls),
  ``held_at_s`` their times, and ``held_in_fault``: per fault that took the robot's connection,
  those from the fault to the robot's first action from a request it sent after that;
- ``hit``: per fault, whether it took the robot's connection; ``first_action_after_fault_ms``: for
  those, the time from the fault to the first action the robot executed from a request sent after
  the fault took its connection (the reconnection, a new replica's inference and its delivery;
  None: none before the run ended); ``connection_lost_after_ms``: from the fault to the moment the
  client saw its connection go, ``reconnected_after_ms``: from then to the next connection up (a
  robot between episodes reconnects with its next episode);
- ``late`` and ``out_of_order``: executed actions checked against what arrived, independently of
  the client's own bookkeeping: each executed action must be, bit for bit, the action of its
  request's index ``k - step`` that arrived before the tick took it (else it is late, or stale),
  and the requests that executed actions came from never go back (else out of order). Both must
  be 0;
- ``episodes``: episodes run to their end; ``overruns``: ticks the loop started a period late.

``render=False`` (the default) runs the arm's physics without its camera (the policy sees a black
image): rendering on a CPU costs about 20 ms a frame, more than 8 robots at 30 Hz leave on a
2-core machine, and what is measured here is the serving path, not the task's score.
"""

from __future__ import annotations

import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import InvalidArgumentError

__all__ = ["Fault", "failover_run"]


@dataclass
class Fault:
    """One fault: ``kind`` ``kill`` (SIGKILL) or ``drain`` (SIGTERM), of replica ``replica``
    (None: the one with the most open connections then, from its ``/metrics``), ``at`` seconds
    after the robots started (a drain waits until every other replica is ready again). Filled in
    by the run: ``replica`` (None: the one chosen), ``time`` (when it happened, s after the start), ``back`` (when
    the replica, restarted on its port, was ready again) and ``exited`` (a drained replica: when
    its process ended)."""

    kind: str
    replica: int | None
    at: float
    time: float | None = None
    back: float | None = None
    exited: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("kill", "drain"):
            raise InvalidArgumentError(f"a fault is 'kill' or 'drain', got {self.kind!r}")


@dataclass
class _Robot:
    ticks: list[tuple[float, int, int | None, np.ndarray | None, int]] = field(default_factory=list)
    requests: dict[tuple[int, int], tuple[float, int]] = field(default_factory=dict)  # (episode, id) -> sent, step
    arrivals: dict[tuple[int, int, int], tuple[float, np.ndarray]] = field(default_factory=dict)
    downs: list[float] = field(default_factory=list)
    ups: list[float] = field(default_factory=list)  # every connection up, the first of each episode included
    episodes: int = 0
    startup_ticks: set[tuple[int, int]] = field(default_factory=set)  # (episode, k) before the first action
    overruns: int = 0
    errors: list[str] = field(default_factory=list)


def _robot(k: int, uri: str, task: str, plan, policy, seed: int, t_end: float, render: bool, out: _Robot):
    from ..runtime.client import RobotClient, drive
    from ..runtime.plan import client_config
    from ..runtime.wall_clock import pace
    from ..serving.ws_client import WebsocketBackend
    from ..sim import make

    env = make(task, image_size=policy.config.image_size, render=render)
    cfg = client_config(plan, policy)
    episode = 0
    try:
        while time.perf_counter() < t_end:
            backend = WebsocketBackend(uri, plan.mode, seed=seed + 1000 * k + episode, log_deliveries=True)
            client = RobotClient(cfg, backend)
            started = [False]

            def record(step: int, r, episode=episode, started=started, client=client) -> None:
                now = time.perf_counter()
                if r.triggered is not None:
                    out.requests[(episode, r.triggered.id)] = (now, r.triggered.step)
                if r.action is not None:
                    started[0] = True
                elif not started[0]:
                    out.startup_ticks.add((episode, step))
                out.ticks.append((now, episode, r.request_id, r.action, step))

            try:
                driven = drive(
                    env,
                    client,
                    seed + 1000 * k + episode,
                    start=backend.start,
                    pace=lambda step, backend=backend: pace(backend, step, cfg.dt_ctrl),
                    record=record,
                )
            finally:
                backend.close()
            out.overruns += driven.overruns
            out.episodes += env.info.done
            out.downs += [t for t, what in backend.transitions if what == "down"]
            out.ups += [t for t, what in backend.transitions if what == "up"]
            for t, d in backend.deliveries or []:
                for i, a in zip(np.asarray(d.indices).tolist(), np.asarray(d.actions)):
                    out.arrivals.setdefault((episode, d.request_id, int(i)), (t, np.array(a, np.float32)))
            episode += 1
    except Exception as exc:  # noqa: BLE001 - reported, the run goes on
        out.errors.append(f"{type(exc).__name__}: {exc}")
    finally:
        env.close()


def _check(robot: _Robot) -> tuple[int, int]:
    """(late, out of order) among the executed actions (see the module)."""
    late = disorder = 0
    last: dict[int, int] = {}
    for t, episode, rid, action, step in robot.ticks:
        if action is None:
            continue
        sent = robot.requests.get((episode, rid)) if rid is not None else None
        arrived = None if sent is None else robot.arrivals.get((episode, rid, step - sent[1]))
        if arrived is None or arrived[0] > t or not np.array_equal(arrived[1], action):
            late += 1  # it did not arrive before its tick (or is not the action that did)
        if rid is not None and rid < last.get(episode, -1):
            disorder += 1
        if rid is not None:
            last[episode] = max(last.get(episode, -1), rid)
    return late, disorder


def _after_fault(robot: _Robot, t_fault: float, until: float) -> dict[str, Any] | None:
    """The robot's cost of a fault at ``t_fault`` (absolute), or None if the fault did not take
    its connection (no "down" from it until ``until``: the end of its window, or the next fault)."""
    down = next((t for t in sorted(robot.downs) if t_fault - 0.05 <= t <= until), None)
    if down is None:
        return None
    first = next(
        (
            t
            for t, ep, rid, action, _ in robot.ticks
            if action is not None and t > t_fault and robot.requests.get((ep, rid), (-1.0, 0))[0] > down
        ),
        None,
    )
    held = sum(
        1
        for t, ep, _, action, step in robot.ticks
        if action is None and t_fault <= t <= (first or float("inf")) and (ep, step) not in robot.startup_ticks
    )
    up = next((t for t in sorted(robot.ups) if t > down), None)
    return {
        "first_action_ms": None if first is None else (first - t_fault) * 1e3,
        "held": held,
        "lost_ms": (down - t_fault) * 1e3,
        "reconnect_ms": None if up is None else (up - down) * 1e3,
    }


def _open_connections(port: int) -> float:
    """A replica's ``faster_connections_open`` gauge (0 if it cannot be read)."""
    import urllib.request

    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=1) as r:
            text = r.read().decode()
    except OSError:
        return 0.0
    return next(
        (float(line.split()[-1]) for line in text.splitlines() if line.startswith("faster_connections_open ")), 0.0
    )


def failover_run(
    checkpoint: str = "reaction",
    task: str = "reaction",
    replicas: int = 2,
    robots: int = 8,
    duration: float = 20.0,
    faults: list[Fault] | None = None,
    profile: str | None = "xvla-4060",
    mode: str = "faster",
    seed: int = 1000,
    render: bool = False,
    drain_timeout: float = 5.0,
    progress: bool = True,
) -> dict[str, Any]:
    """Runs the failover study (see the module) and returns its report: the run's settings, the
    faults as they happened, per robot ``held``, ``held_in_fault``, ``first_action_after_fault_ms``,
    ``late``, ``out_of_order``, ``episodes``, ``overruns``, ``errors``, and the totals. Default
    faults: the busiest replica killed at 30% of ``duration``, then the busiest drained at 60%."""
    from tqdm import tqdm

    from ..policy import load_policy
    from ..runtime.latency import profile as named_profile
    from ..runtime.plan import plan_mode
    from ..serving.balancer import Balancer
    from .demo import ServerProcess

    if replicas < 2:
        raise InvalidArgumentError(f"failover needs at least 2 replicas, got {replicas}")
    faults = (
        faults if faults is not None else [Fault("kill", None, 0.3 * duration), Fault("drain", None, 0.6 * duration)]
    )
    if any(f.replica is not None and not 0 <= f.replica < replicas for f in faults):
        raise InvalidArgumentError(f"a fault names replicas 0..{replicas - 1}")
    prof = named_profile(profile or "none")
    policy = load_policy(checkpoint)  # the robots need its shapes and schedule only
    plan = plan_mode(mode, prof, policy.schedule("has"))
    extra = ["--drain-timeout", str(drain_timeout)]
    procs: list[ServerProcess | None] = [None] * replicas

    def start(i: int, port: int = 0) -> None:
        procs[i] = ServerProcess(checkpoint, profile=profile, port=port, extra=extra)

    threads = [threading.Thread(target=start, args=(i,)) for i in range(replicas)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if any(p is None for p in procs):
        for p in procs:
            if p is not None:
                p.kill()
        raise InvalidArgumentError("a replica did not start")
    ports = [p.port for p in procs]
    states = [_Robot() for _ in range(robots)]
    restarts: list[threading.Thread] = []
    try:
        with Balancer([f"127.0.0.1:{p}" for p in ports], check_interval=0.1) as lb:
            t0 = time.perf_counter()
            t_end = t0 + duration
            workers = [
                threading.Thread(
                    target=_robot,
                    args=(k, lb.uri, task, plan, policy, seed, t_end, render, states[k]),
                    daemon=True,
                )
                for k in range(robots)
            ]
            for w in workers:
                w.start()
            for f in tqdm(sorted(faults, key=lambda f: f.at), desc="failover faults", disable=not progress):
                time.sleep(max(0.0, t0 + f.at - time.perf_counter()))
                if f.kind == "drain":  # the others must be able to take its robots
                    for r in restarts:
                        r.join(120)
                    lb.wait_ready(range(replicas), timeout=120)
                if f.replica is None:
                    f.replica = max(range(replicas), key=lambda i: _open_connections(ports[i]))
                f.time = time.perf_counter() - t0
                proc = procs[f.replica]
                if f.kind == "kill":
                    proc.kill()  # SIGKILL: no close frame, the sockets just go
                else:
                    proc.proc.send_signal(signal.SIGTERM)

                def restart(f: Fault = f, proc=proc) -> None:
                    proc.proc.wait()
                    if f.kind == "drain":
                        f.exited = time.perf_counter() - t0
                    start(f.replica, ports[f.replica])
                    lb.wait_ready([f.replica], timeout=120)
                    f.back = time.perf_counter() - t0

                restarts.append(threading.Thread(target=restart, daemon=True))
                restarts[-1].start()
            for w in tqdm(workers, desc="robots finishing their episodes", disable=not progress):
                w.join(duration + 120)
            for r in restarts:
                r.join(120)
            reloads = lb.reloads
    finally:
        for p in procs:
            if p is not None:
                p.stop()
    happened = sorted((f.time, f) for f in faults if f.time is not None)
    ends = {}  # a kill takes its connections at once; a drain once their requests are done
    for j, (t, f) in enumerate(happened):
        end = t + (1.0 if f.kind == "kill" else drain_timeout + 1.0)
        ends[id(f)] = t0 + min(end, happened[j + 1][0] if j + 1 < len(happened) else end)
    rows = []
    for k, st in enumerate(states):
        late, disorder = _check(st)
        hits = [_after_fault(st, t0 + f.time, ends[id(f)]) if f.time is not None else None for f in faults]
        startup = len(st.startup_ticks)
        rows.append(
            {
                "robot": k,
                "ticks": len(st.ticks),
                "held": sum(a is None for _, _, _, a, _ in st.ticks) - startup,
                "held_at_s": [
                    round(t - t0, 3)
                    for t, ep, _, a, step in st.ticks
                    if a is None and (ep, step) not in st.startup_ticks
                ],
                "held_in_fault": [None if h is None else h["held"] for h in hits],
                "hit": [h is not None for h in hits],  # the fault took this robot's connection
                "first_action_after_fault_ms": [None if h is None else h["first_action_ms"] for h in hits],
                "connection_lost_after_ms": [None if h is None else h["lost_ms"] for h in hits],
                "reconnected_after_ms": [None if h is None else h["reconnect_ms"] for h in hits],
                "late": late,
                "out_of_order": disorder,
                "episodes": st.episodes,
                "overruns": st.overruns,
                "errors": st.errors,
            }
        )
    after = [ms for r in rows for ms in r["first_action_after_fault_ms"] if ms is not None]
    return {
        "checkpoint": checkpoint,
        "task": task,
        "mode": mode,
        "profile": prof.name,
        "delay": plan.delay,
        "execution_horizon": plan.execution_horizon,
        "replicas": replicas,
        "robots": robots,
        "duration_s": duration,
        "drain_timeout_s": drain_timeout,
        "render": render,
        "faults": [
            {"kind": f.kind, "replica": f.replica, "at": f.at, "time": f.time, "back": f.back, "exited": f.exited}
            for f in faults
        ],
        "balancer_reloads": reloads,
        "per_robot": rows,
        "totals": {
            "held": sum(r["held"] for r in rows),
            "held_in_fault": [sum(r["held_in_fault"][j] or 0 for r in rows) for j in range(len(faults))],
            "late": sum(r["late"] for r in rows),
            "out_of_order": sum(r["out_of_order"] for r in rows),
            "episodes": sum(r["episodes"] for r in rows),
            "overruns": sum(r["overruns"] for r in rows),
            "errors": sum(len(r["errors"]) for r in rows),
            "robots_hit": [sum(r["hit"][j] for r in rows) for j in range(len(faults))],
            "never_recovered": sum(
                h and ms is None for r in rows for h, ms in zip(r["hit"], r["first_action_after_fault_ms"])
            ),
            "first_action_after_fault_ms_max": max(after) if after else None,
            "first_action_after_fault_ms_median": float(np.median(after)) if after else None,
        },
    }
