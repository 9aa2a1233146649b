"""Continuous batching against sequential serving, side by side in one run (issue 17).

    .venv/bin/python benches/bench_batching.py [--duration 10] [--repeats 3] [--max-batch 16] [--pin]

Three ``faster serve`` processes in turn, each serving the shipped reaction policy (one torch thread,
no latency padding): the server as it was before continuous batching (``--before``, a git
revision: one request at a time in a worker thread), this server with ``--max-batch 1`` (one
request at a time, on the event loop: sequential serving), and with ``--max-batch 16``
(continuous batching). Against each,
from one asyncio client process (:func:`faster.serving.loadtest.fleet_test`), each time to first
action measured at the client (request sent to its first partial frame in), FASTER requests with
d = 2, s = 4:

1. one robot alone, a request every 4 control ticks at 30 Hz;
2. 16 robots, each the same, their phases spread over the 4 ticks (120 requests/s in all);
3. 8 clients back to back (the next request the moment the last one's final frame is in).

The targets: at 16 robots every robot's p90 at most 1.5x one robot alone, and no stalls (an action
in after the tick that executes it, or a request still open at its robot's next one); back to back
p90 at most 2.5x one robot alone and at least 3x the requests/s of sequential serving. "Alone" is
the same server's run 1. Each server's three runs are repeated (``--repeats``, the servers in turn
each time) and the table gives the medians over the repeats (a shared machine's speed drifts by tens of
percent over minutes). With ``--pin`` (on two CPUs or more) each server is pinned to the last
CPU and the robots' process to the others, as robots on machines of their own would leave the
server its CPU; every server gets the same placement.

Prints the table and writes benches/results/batching.json and batching.png (per robot, its p90 at
16 robots on both servers, against 1.5x alone; and the back-to-back throughput).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

RESULTS = Path(__file__).resolve().parent / "results"
RUNS = (("alone", 1, 4), ("fleet", 16, 4), ("back_to_back", 8, None))  # (name, robots, every k ticks)
SERVERS = ("before", "sequential", "batched")
BEFORE = "d13472a"  # the last commit before continuous batching
# what the docs call that server (the revision stays in the results file, "before_rev")
BEFORE_LABEL = "before batching"


def snapshot(rev: str) -> Path:
    """The package as it was at ``rev`` (``git archive``), with this build's native core: its
    ``python/`` directory, for ``PYTHONPATH``."""
    import shutil
    import subprocess
    import tempfile

    import faster

    root = Path(__file__).resolve().parents[1]
    out = Path(tempfile.mkdtemp(prefix=f"faster-{rev}-"))
    archive = subprocess.run(["git", "archive", rev, "python"], cwd=root, check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(out)], input=archive, check=True)
    for lib in Path(faster.__file__).parent.glob("_core*"):
        if lib.suffix in (".so", ".pyd"):
            shutil.copy2(lib, out / "python" / "faster" / lib.name)
    return out / "python"


def compute_limit(policy, batches=(1, 8), delay: int = 2, horizon: int = 4, repeats: int = 40) -> dict:
    """The model's own bound on requests/s, in this process (one torch thread): per batch size B,
    B requests in lockstep, one batched backbone pass and then the ``steps`` batched expert passes
    of one FASTER request (HAS, d = ``delay``, early stop at s = ``horizon``); the fastest of
    ``repeats`` (a bound: a shared machine's timing jitters by tens of percent), and B over its time.
    Nothing of the server is in it: no wire, no frames, no Euler bookkeeping."""
    import time

    import numpy as np
    import torch

    torch.set_num_threads(1)
    cfg = policy.config
    obs = dict(policy.example_observation(0), time=0.0)
    prefix = np.zeros((delay, cfg.action_dim), np.float32)
    stream = policy.stream(obs, delay=delay, prefix=prefix, horizon=horizon, schedule="has", seed=0)
    stream.run()
    steps = stream.report.nfe
    out = {"steps_per_request": steps, "batches": {}}
    for b in batches:
        opened = [policy.open(obs, delay, prefix, horizon, "has", seed=k) for k in range(b)]
        x = torch.stack([o.stream.velocity_input()[0] for o in opened])
        tau = torch.stack([o.stream.velocity_input()[1] for o in opened])
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            caches = policy.encode_batch([o.arrays for o in opened])
            for _ in range(steps):
                policy.velocity_batch(caches, x, tau)
            best = min(best, time.perf_counter() - t0)
        out["batches"][str(b)] = {"request_ms": best * 1e3, "requests_per_s": b / best}
    return out


def _before(result: dict) -> str:
    """The earlier server's name in tables and plots: its label, else its revision."""
    return result.get("before_label") or f"before ({result['before_rev']})"


def measure(
    duration: float = 10.0,
    max_batch: int = 16,
    checkpoint: str = "reaction",
    before: str | None = BEFORE,
    repeats: int = 3,
    pin: bool = False,
) -> dict:
    """The servers, the three runs each, ``repeats`` times (the servers in turn each time, so a
    slow spell of the machine falls on all of them): ``{"sequential": {run: summary}, "batched": ...,
    "before": ...}`` (:func:`merge`; every repeat's :func:`~faster.serving.loadtest.fleet_test`
    in ``"repeats"``) plus the ratios the targets read (:func:`verdict`). ``before``: a git
    revision whose server (one request at a time in a worker thread: the server before
    continuous batching) runs too, from a snapshot of its package (None: not). ``pin``: each
    server on a CPU of its own and this process (the robots, the model's bound) on the others
    (:func:`~faster.runtime.affinity.split_cpus`; the robots stand for other machines, so they
    do not take the server's CPU), where the machine has two; ``"placement"`` says where."""
    import contextlib

    from faster._machine import machine
    from faster.policy import load_policy
    from faster.runtime.affinity import pin_process, pinned, split_cpus
    from faster.serving.loadtest import fleet_test
    from faster.studies.demo import ServerProcess

    policy = load_policy(checkpoint)
    out: dict = {
        "duration_s": duration,
        "repeats_n": repeats,
        "checkpoint": checkpoint,
        "max_batch": max_batch,
        "before_rev": before,
        "before_label": BEFORE_LABEL,
        "machine": machine(),
    }
    servers = [("sequential", ["--max-batch", "1"], None), ("batched", ["--max-batch", str(max_batch)], None)]
    if before is not None:
        servers.insert(0, ("before", [], {"PYTHONPATH": str(snapshot(before))}))
    split = split_cpus() if pin else None
    out["placement"] = None if split is None else {"server_cpus": split[0], "client_cpus": split[1]}
    runs: dict[str, list] = {server: [] for server, _, _ in servers}
    with contextlib.nullcontext() if split is None else pinned(split[1]):
        for _ in range(repeats):
            for server, extra, env in servers:
                with ServerProcess(checkpoint, extra=extra, env=env) as proc:
                    if split is not None:  # by its pid: the old server has no --cpus
                        pin_process(split[0], proc.proc.pid)
                    fleet_test(proc.uri, policy, 4, 2.0, every=None, warmup=0.0)  # warm-up: not kept
                    rep = {name: fleet_test(proc.uri, policy, n, duration, every=every) for name, n, every in RUNS}
                    runs[server].append(rep)
        out["compute_limit"] = compute_limit(policy)
    for server, reps in runs.items():
        out[server] = {name: merge([rep[name] for rep in reps]) for name, _, _ in RUNS}
    out["repeats"] = runs
    out["verdict"] = verdict(out)
    return out


def merge(reps: list[dict]) -> dict:
    """Repeats of one run as one: the median of each rate and percentile, the sum of each count,
    and the per-robot rows of the repeat whose worst p90 is the median."""
    import numpy as np

    out = dict(reps[0])
    for key in ("requests_per_s", "ttfa_p50_ms", "ttfa_p90_ms", "ttfa_p99_ms", "ttfa_p90_worst_ms"):
        out[key] = float(np.median([r[key] for r in reps]))
    for key in ("requests", "late_actions", "overruns", "errors", "misordered"):
        out[key] = int(sum(r[key] for r in reps))
    ranked = sorted(reps, key=lambda r: r["ttfa_p90_worst_ms"])
    out["per_robot"] = ranked[len(ranked) // 2]["per_robot"]
    return out


def verdict(result: dict) -> dict:
    """The targets' ratios: worst robot's p90 at 16 robots and the back-to-back p90 over the same
    server's p90 alone; back-to-back requests/s over sequential serving's; stalls."""
    b, s = result["batched"], result["sequential"]
    alone = b["alone"]["ttfa_p90_ms"]
    fleet = b["fleet"]
    out = {
        "fleet_p90_over_alone": fleet["ttfa_p90_worst_ms"] / alone,
        "fleet_stalls": fleet["late_actions"] + fleet["overruns"],
        "back_to_back_p90_over_alone": b["back_to_back"]["ttfa_p90_ms"] / alone,
        "throughput_over_sequential": b["back_to_back"]["requests_per_s"] / s["back_to_back"]["requests_per_s"],
        "sequential_fleet_p90_over_alone": s["fleet"]["ttfa_p90_worst_ms"] / s["alone"]["ttfa_p90_ms"],
        "sequential_fleet_stalls": s["fleet"]["late_actions"] + s["fleet"]["overruns"],
        "lost": sum(
            r["errors"] + r["misordered"] for server in SERVERS if server in result for r in result[server].values()
        ),
    }
    limit = result.get("compute_limit", {}).get("batches", {})
    if "1" in limit and "8" in limit:  # what batching can give at most, on this machine's model
        out["compute_limit_ratio"] = limit["8"]["requests_per_s"] / limit["1"]["requests_per_s"]
        out["batched_of_limit"] = b["back_to_back"]["requests_per_s"] / limit["8"]["requests_per_s"]
    if "before" in result:
        out["throughput_over_before"] = (
            b["back_to_back"]["requests_per_s"] / result["before"]["back_to_back"]["requests_per_s"]
        )
    return out


def table(result: dict) -> str:
    """The markdown table of :func:`measure`'s result (``batching.json``)."""
    rows = [
        "| run | server | requests/s | TTFA p50 | p90 | worst robot's p90 | late actions / overruns |",
        "|---|---|---|---|---|---|---|",
    ]
    labels = {
        "alone": "1 robot alone, 30 Hz, every 4 ticks",
        "fleet": "16 robots, 30 Hz, every 4 ticks",
        "back_to_back": "8 clients back to back",
    }
    for name, _, _ in RUNS:
        for server in (k for k in SERVERS if k in result):
            r = result[server][name]
            label = _before(result) if server == "before" else server
            rows.append(
                f"| {labels[name]} | {label} | {r['requests_per_s']:.1f} | {r['ttfa_p50_ms']:.1f} ms | "
                f"{r['ttfa_p90_ms']:.1f} ms | {r['ttfa_p90_worst_ms']:.1f} ms | {r['late_actions']} / {r['overruns']} |"
            )
    return "\n".join(rows)


def targets(result: dict) -> str:
    """The targets, each with its measured ratio and whether it holds."""
    v = result["verdict"]
    lines = [
        ("16 robots: worst robot's p90 <= 1.5x alone", v["fleet_p90_over_alone"], v["fleet_p90_over_alone"] <= 1.5),
        ("16 robots: no stalls", v["fleet_stalls"], v["fleet_stalls"] == 0),
        (
            "8 back to back: p90 <= 2.5x alone",
            v["back_to_back_p90_over_alone"],
            v["back_to_back_p90_over_alone"] <= 2.5,
        ),
        (
            "8 back to back: >= 3x the requests/s of sequential serving (this server, --max-batch 1)",
            v["throughput_over_sequential"],
            v["throughput_over_sequential"] >= 3.0,
        ),
    ]
    if "throughput_over_before" in v:
        lines.append(
            (
                "8 back to back: >= 3x the requests/s of the server before batching (one request at a time in a "
                "worker thread)",
                v["throughput_over_before"],
                v["throughput_over_before"] >= 3.0,
            )
        )
    text = "\n".join(f"- {what}: {value:.2f} -> {'holds' if ok else 'MISSED'}" for what, value, ok in lines)
    limit = result.get("compute_limit")
    if limit and "compute_limit_ratio" in v:
        b1, b8 = limit["batches"]["1"], limit["batches"]["8"]
        text += (
            f"\n- the model's own bound ({limit['steps_per_request']} expert steps a request, no server): "
            f"{b1['requests_per_s']:.0f} requests/s one at a time ({b1['request_ms']:.2f} ms a request), "
            f"{b8['requests_per_s']:.0f} at batch 8 ({b8['request_ms']:.2f} ms for 8): batching can give at most "
            f"{v['compute_limit_ratio']:.2f}x on the machine; the batched server runs at "
            f"{v['batched_of_limit']:.0%} of its bound"
        )
    return text


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.4), gridspec_kw={"width_ratios": [3, 1.2]})
    shown = [
        (k, c) for k, c in (("before", "#c9c9c9"), ("sequential", "#8c8c8c"), ("batched", "#4c72b0")) if k in result
    ]
    width = 0.8 / len(shown)
    for k, (server, color) in enumerate(shown):
        p90 = [r["ttfa_p90_ms"] for r in result[server]["fleet"]["per_robot"]]
        label = _before(result) if server == "before" else f"{server} server"
        ax.bar(np.arange(len(p90)) + (k - (len(shown) - 1) / 2) * width, p90, width, color=color, label=label)
    alone = result["batched"]["alone"]["ttfa_p90_ms"]
    ax.axhline(1.5 * alone, color="#d1495b", lw=1.5, label=f"1.5x one robot alone ({1.5 * alone:.1f} ms)")
    ax.set_yscale("log")
    ax.set_xlabel("robot (16 at 30 Hz, a request every 4 ticks)")
    ax.set_ylabel("p90 time to first action (ms)")
    ax.legend(fontsize=8)
    rps = [result[k]["back_to_back"]["requests_per_s"] for k, _ in shown]
    bx.bar(range(len(shown)), rps, color=[c for _, c in shown])
    bx.axhline(
        3 * result["sequential"]["back_to_back"]["requests_per_s"], color="#d1495b", lw=1.5, label="3x sequential"
    )
    bx.set_xticks(range(len(shown)), [k for k, _ in shown])
    bx.set_ylabel("requests/s, 8 clients back to back")
    bx.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=10.0, help="seconds per run")
    p.add_argument("--repeats", type=int, default=3, help="each server's three runs, this many times in turn")
    p.add_argument("--max-batch", type=int, default=16)
    p.add_argument("--before", default=BEFORE, help="also the server of this git revision ('none': not)")
    p.add_argument(
        "--pin", action="store_true", help="each server on the last CPU, the robots on the others (all servers alike)"
    )
    p.add_argument("--out", default=str(RESULTS / "batching.json"))
    args = p.parse_args(argv)
    before = None if args.before == "none" else args.before
    result = measure(args.duration, args.max_batch, before=before, repeats=args.repeats, pin=args.pin)
    placement = result["placement"]
    if placement is not None:
        print(f"each server pinned to CPUs {placement['server_cpus']}, the robots to {placement['client_cpus']}")
    print(table(result))
    print(targets(result))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    plot(result, out.with_suffix(".png"))
    print(f"wrote {out} and {out.with_suffix('.png')}")
    return 0 if result["verdict"]["lost"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
