"""Per-action delivery latency over loopback websockets, and a load test (issue 6).

    .venv/bin/python benches/bench_server.py [--requests 200] [--clients 8] [--duration 30]   (or: make bench)

A policy server (``faster serve``, the shipped reaction policy, one torch thread, no latency
padding) runs in a child process. Two measurements, each per action: the server's
``finalized_at`` (the moment its Euler step made it final) to its arrival in the client's
Rust action buffer (the robot client's receiver thread, :class:`faster.serving.ws_client.WebsocketBackend`),
both on this machine's clock:

1. one robot: a FASTER robot client (d = 2, s = 4) at 30 Hz, the real control loop without the
   arm, ``--requests`` requests; p50 / p99 against the control period;
2. load: ``--clients`` clients streaming back to back for ``--duration`` s
   (:func:`faster.serving.loadtest.load_test`): requests served, actions delivered, p50 / p99, and
   whether anything was lost or misordered.

3. the floor: a bare websocket frame from one process to another in the one robot's pattern, its
   sender idle, then computing 1 ms before each frame (an Euler step): :func:`floor`, the physical
   limit of this machine's loopback and scheduler.

Beside each, the server's own share of that latency (issue 17): its ``/metrics``
``faster_delivery_seconds`` histogram, from the moment an action was finalized in the model thread
to the moment its frame was handed to the socket on the event loop (``server_share``: the count,
the mean and the fraction of actions under each bucket bound).

Prints a table and writes benches/results/server.json and server.png. ``make bench``
(``benches/report.py``) runs the same measurement (:func:`measure`) as its section 4 and keeps it in
``report.json``'s ``"delivery"``, the layout of ``server.json``: docs/serving.md's delivery tables are
rendered from there, so they come from one run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from faster.runtime.affinity import pin_process, pinned, split_cpus  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
DT = 1 / 30
ROBOT_DELAY, ROBOT_HORIZON = 2, 4  # the one robot's d and s


def one_robot(uri: str, policy, requests: int, d: int = ROBOT_DELAY, s: int = ROBOT_HORIZON) -> dict:
    from faster.runtime.client import ClientConfig, RobotClient
    from faster.runtime.wall_clock import pace
    from faster.serving.ws_client import WebsocketBackend

    backend = WebsocketBackend(uri, "faster")
    client = RobotClient(ClientConfig("faster", d, s, policy.config.action_dim, dt_ctrl=DT), backend)
    hold = np.zeros(policy.config.action_dim, np.float32)
    obs = dict(policy.example_observation(0))
    try:
        backend.start()
        k = 0
        while client.stats.requests < requests + 1:
            pace(backend, k, DT)
            client.tick(k, {**obs, "time": k * DT}, hold=hold)
            k += 1
    finally:
        backend.close()
    lat = np.asarray(backend.delivery_latency) * 1e3
    warm = lat[s * 3 :]  # the first requests' actions: warm-up
    return {
        "requests": client.stats.requests,
        "actions": int(lat.size),
        "ticks": client.stats.ticks,
        "stall_fraction": client.stall_fraction,
        "latency_ms": warm.tolist(),
        "p50_ms": float(np.percentile(warm, 50)),
        "p99_ms": float(np.percentile(warm, 99)),
        "max_ms": float(warm.max()),
    }


def _floor_sender(port, busy_ms: float, frames: int, gap_s: float, requests: int) -> None:
    """The floor's server (a child process): per "request", ``frames`` frames, each after
    ``busy_ms`` of computation (an Euler step), then ``gap_s`` idle; each frame its send time."""
    import asyncio
    import time

    from websockets.asyncio.server import serve

    async def handler(ws) -> None:
        await ws.recv()
        for _ in range(requests):
            for _ in range(frames):
                t = time.perf_counter()
                while time.perf_counter() - t < busy_ms / 1e3:
                    pass
                await ws.send(str(time.time()).encode())
                await asyncio.sleep(0)
            await asyncio.sleep(gap_s)
        await ws.close()

    async def main() -> None:
        async with serve(handler, "127.0.0.1", 0, compression=None) as server:
            port.value = server.sockets[0].getsockname()[1]
            await server.wait_closed()

    asyncio.run(main())


def floor(
    busy_ms: float, requests: int = 100, frames: int = 5, gap_s: float = 4 * DT, placement: dict | None = None
) -> dict:
    """The physical limit of this machine's loopback: a bare websocket frame from one process to
    another (no msgpack, no policy, a blocking receiver), sent in the one robot's pattern
    (``frames`` frames a request, a request every ``gap_s``) by a sender that computes
    ``busy_ms`` before each (0: idle between frames). ``placement`` (:func:`placements`): the
    sender on its ``server_cpus`` (the caller puts this process, the receiver, on the others;
    None: where the OS puts it). Returns p50 / p99 of send to receipt, ms."""
    import multiprocessing as mp
    import time

    from websockets.sync.client import connect

    port = mp.get_context("spawn").Value("i", 0)
    proc = mp.get_context("spawn").Process(target=_floor_sender, args=(port, busy_ms, frames, gap_s, requests))
    proc.start()
    try:
        if placement is not None:
            pin_process(placement["server_cpus"], proc.pid)
        deadline = time.monotonic() + 60
        while port.value == 0 and time.monotonic() < deadline:
            if not proc.is_alive():
                raise RuntimeError(f"the floor's sender exited (code {proc.exitcode}) before it listened")
            time.sleep(0.01)
        lat = []
        with connect(f"ws://127.0.0.1:{port.value}", compression=None) as ws:
            ws.send(b"go")
            for message in ws:
                lat.append(time.time() - float(message))
    finally:
        proc.join(10)
        if proc.is_alive():
            proc.kill()
    warm = np.asarray(lat[frames * 3 :]) * 1e3
    return {
        "busy_ms": busy_ms,
        "pinned": placement is not None,
        "frames": int(warm.size),
        "p50_ms": float(np.percentile(warm, 50)),
        "p99_ms": float(np.percentile(warm, 99)),
    }


def scrape_delivery(uri: str) -> dict:
    """The server's ``faster_delivery_seconds`` histogram (:func:`faster.serving.metrics.scrape`):
    ``{"count", "sum", "buckets": {bound_s: cumulative count}}``."""
    from faster.serving.metrics import scrape

    m = scrape(uri)
    name = "faster_delivery_seconds"
    buckets = {float(dict(labels)["le"]): v for (n, labels), v in m.items() if n == f"{name}_bucket"}
    return {"count": m[(f"{name}_count", ())], "sum": m[(f"{name}_sum", ())], "buckets": buckets}


def server_share(after: dict, before: dict | None = None) -> dict:
    """The server's share of the delivery latency between two :func:`scrape_delivery` readings:
    ``{"actions", "mean_ms", "under_ms": {bound_ms: fraction of actions}}`` (finite bounds)."""
    before = before or {"count": 0.0, "sum": 0.0, "buckets": {}}
    n = after["count"] - before["count"]
    if n <= 0:
        return {"actions": 0, "mean_ms": None, "under_ms": {}}
    under = {
        f"{b * 1e3:g}": (c - before["buckets"].get(b, 0.0)) / n
        for b, c in sorted(after["buckets"].items())
        if np.isfinite(b)
    }
    return {"actions": int(n), "mean_ms": (after["sum"] - before["sum"]) / n * 1e3, "under_ms": under}


def _sender(floor_run: dict) -> str:
    busy = floor_run["busy_ms"]
    return "idle" if busy == 0 else f"computing {busy:g} ms before each"


def _cpu_list(cpus) -> str:
    """CPUs as ``faster serve --cpus`` takes them: ``"0,1"``."""
    return ",".join(map(str, cpus))


def _where(runs: dict) -> str:
    """How a placement's rows are labelled: nothing where the OS placed the processes."""
    if "server_cpus" not in runs:
        return ""
    return f"; pinned: server on CPU {_cpu_list(runs['server_cpus'])}, client on {_cpu_list(runs['client_cpus'])}"


def _placed(result: dict) -> list[dict]:
    """The runs of a result per placement: where the OS put the processes, then pinned (if run)."""
    return [result] + ([result["pinned"]] if "pinned" in result else [])


def table(result: dict) -> str:
    """The markdown table of :func:`main`'s result (``server.json``): per placement (where the OS
    puts the processes, then pinned) and run, requests, actions, p50 / p99 and p99 against the
    control period, and what the load test lost or misordered."""
    period = result["control_period_ms"]
    lines = [
        "| run | requests | actions | p50 | p99 | p99 / control period | lost or misordered |",
        "|---|---|---|---|---|---|---|",
    ]
    for runs in _placed(result):
        robot, load, where = runs["robot"], runs["load"], _where(runs)
        lines += [
            (
                f"| 1 robot client at 30 Hz (d = {ROBOT_DELAY}, s = {ROBOT_HORIZON}){where} | {robot['requests']} | "
                f"{robot['actions']} | {robot['p50_ms']:.2f} ms | {robot['p99_ms']:.2f} ms | "
                f"{robot['p99_ms'] / period:.3f} | - |"
            ),
            (
                f"| {load['clients']} clients streaming back to back, {load['duration_s']:.0f} s{where} | "
                f"{load['requests']} | {load['actions']} | {load['latency_p50_ms']:.2f} ms | "
                f"{load['latency_p99_ms']:.2f} ms | "
                f"{load['latency_p99_ms'] / period:.3f} | {load['misordered'] + load['errors']} |"
            ),
        ]
        lines += [
            (
                f"| floor: a bare websocket frame between two processes, the sender {_sender(f)}{where} | - | "
                f"{f['frames']} | {f['p50_ms']:.2f} ms | {f['p99_ms']:.2f} ms | {f['p99_ms'] / period:.3f} | - |"
            )
            for f in runs.get("floor", ())
        ]
    return "\n".join(lines)


def placements() -> dict[str, dict | None]:
    """Where the server and its clients run: ``"shared"`` (None: where the OS puts them) and, on
    a machine with two CPUs or more, ``"pinned"``: the server on the last CPU this process may
    use (``faster serve --cpus``), the clients on the others (:mod:`faster.runtime.affinity`)."""
    out: dict[str, dict | None] = {"shared": None}
    split = split_cpus()
    if split is not None:
        out["pinned"] = {"server_cpus": split[0], "client_cpus": split[1]}
    return out


def _measure_at(placement: dict | None, policy, requests: int, clients: int, duration: float) -> dict:
    from faster.serving.loadtest import load_test
    from faster.studies.demo import ServerProcess

    server_cpus = None if placement is None else _cpu_list(placement["server_cpus"])
    with ServerProcess("reaction", cpus=server_cpus) as server, _clients_at(placement):
        robot = one_robot(server.uri, policy, requests)
        first = scrape_delivery(server.uri)
        robot["server_share"] = server_share(first)
        load = load_test(server.uri, policy, clients=clients, duration=duration)
        load["server_share"] = server_share(scrape_delivery(server.uri), first)
    with _clients_at(placement):
        floors = [floor(busy, requests, placement=placement) for busy in (0.0, 1.0)]  # idle; computing 1 ms a step
    return {"robot": robot, "load": load, "floor": floors}


def _clients_at(placement: dict | None):
    """This process (the clients, the floor's receiver) on the placement's client CPUs."""
    return contextlib.nullcontext() if placement is None else pinned(placement["client_cpus"])


def measure(requests: int = 200, clients: int = 8, duration: float = 30.0) -> dict:
    """Both measurements and the floor, with the processes where the OS puts them and then
    pinned (:func:`placements`), each against its own server process (the shipped reaction
    policy): ``server.json``'s layout, ``{"control_period_ms", "robot": one_robot(...), "load":
    load_test(...), "floor": [floor(...), ...], "pinned": {"server_cpus", "client_cpus", "robot",
    "load", "floor"}}`` (no ``"pinned"`` on one CPU)."""
    from faster.policy import load_policy

    policy = load_policy("reaction")
    out: dict = {"control_period_ms": DT * 1e3}
    for name, placement in placements().items():
        run = _measure_at(placement, policy, requests, clients, duration)
        if placement is None:
            out.update(run)
        else:
            out[name] = {**placement, **run}
    return out


def histogram(ax, result: dict) -> None:
    """The one robot's per-action latencies on ``ax`` (log counts), with the control period, p50 and p99."""
    period = result["control_period_ms"]
    lat = np.asarray(result["robot"]["latency_ms"])
    ax.hist(lat, bins=np.linspace(0, max(period * 1.05, lat.max()), 80), color="#4c72b0")
    ax.axvline(period, color="#d1495b", lw=2, label=f"control period {period:.1f} ms")
    for q, style in ((50, "--"), (99, ":")):
        ax.axvline(np.percentile(lat, q), color="k", ls=style, label=f"p{q} {np.percentile(lat, q):.2f} ms")
    ax.set_xlabel("per-action delivery latency over loopback (ms)")
    ax.set_ylabel("actions")
    ax.set_yscale("log")
    ax.legend(fontsize=8)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--requests", type=int, default=200)
    p.add_argument("--clients", type=int, default=8)
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--out", default=str(RESULTS / "server.json"))
    args = p.parse_args(argv)

    result = measure(args.requests, args.clients, args.duration)
    print(
        f"per-action delivery latency over loopback (finalized on the server -> in the client's buffer), "
        f"control period {result['control_period_ms']:.1f} ms"
    )
    print(table(result))
    lost = 0
    for runs in _placed(result):
        for run in ("robot", "load"):
            share = runs[run]["server_share"]
            if share["actions"]:
                under = ", ".join(f"{v:.0%} under {k} ms" for k, v in share["under_ms"].items() if float(k) <= 2.5)
                print(
                    f"{run}{_where(runs)}: the server's share (finalized -> handed to the socket): "
                    f"mean {share['mean_ms']:.2f} ms; {under}"
                )
        lost += runs["load"]["misordered"] + runs["load"]["errors"]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.2))
    histogram(ax, result)
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=120)
    print(f"wrote {out} and {out.with_suffix('.png')}")
    return 0 if lost == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
