"""Continuous batching against sequential serving, side by side in one run (issue 17).

    .venv/bin/python benches/bench_batching.py [--duration 20] [--max-batch 16]

Two ``faster serve`` processes in turn, each serving the shipped reaction policy (one torch thread,
no latency padding): ``--max-batch 1``, one request at a time (round-robin over connections: the
server before continuous batching), then ``--max-batch 16``, continuous batching. Against each,
from one asyncio client process (:func:`faster.serving.loadtest.fleet_test`), each time to first
action measured at the client (request sent to its first partial frame in), FASTER requests with
d = 2, s = 4:

1. one robot alone, a request every 4 control ticks at 30 Hz;
2. 16 robots, each the same, their phases spread over the 4 ticks (120 requests/s in all);
3. 8 clients back to back (the next request the moment the last one's final frame is in).

The targets: at 16 robots every robot's p90 at most 1.5x one robot alone, and no stalls (an action
in after the tick that executes it, or a request still open at its robot's next one); back to back
p90 at most 2.5x one robot alone and at least 3x the requests/s of sequential serving. "Alone" is
the same server's run 1.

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


def measure(duration: float = 20.0, max_batch: int = 16, checkpoint: str = "reaction") -> dict:
    """Both servers, the three runs each: ``{"sequential": {run: fleet_test(...)}, "batched": ...}``
    plus the ratios the targets read (:func:`verdict`)."""
    from faster.policy import load_policy
    from faster.serving.loadtest import fleet_test
    from faster.studies.demo import ServerProcess

    policy = load_policy(checkpoint)
    out: dict = {"duration_s": duration, "checkpoint": checkpoint, "max_batch": max_batch}
    for server, batch in (("sequential", 1), ("batched", max_batch)):
        with ServerProcess(checkpoint, extra=["--max-batch", str(batch)]) as proc:
            fleet_test(proc.uri, policy, 4, 2.0, every=None, warmup=0.0)  # warm-up: not kept
            out[server] = {
                name: fleet_test(proc.uri, policy, robots, duration, every=every) for name, robots, every in RUNS
            }
    out["verdict"] = verdict(out)
    return out


def verdict(result: dict) -> dict:
    """The targets' ratios: worst robot's p90 at 16 robots and the back-to-back p90 over the same
    server's p90 alone; back-to-back requests/s over sequential serving's; stalls."""
    b, s = result["batched"], result["sequential"]
    alone = b["alone"]["ttfa_p90_ms"]
    fleet = b["fleet"]
    return {
        "fleet_p90_over_alone": fleet["ttfa_p90_worst_ms"] / alone,
        "fleet_stalls": fleet["late_actions"] + fleet["overruns"],
        "back_to_back_p90_over_alone": b["back_to_back"]["ttfa_p90_ms"] / alone,
        "throughput_over_sequential": b["back_to_back"]["requests_per_s"] / s["back_to_back"]["requests_per_s"],
        "sequential_fleet_p90_over_alone": s["fleet"]["ttfa_p90_worst_ms"] / s["alone"]["ttfa_p90_ms"],
        "sequential_fleet_stalls": s["fleet"]["late_actions"] + s["fleet"]["overruns"],
        "lost": sum(r["errors"] + r["misordered"] for server in (b, s) for r in server.values()),
    }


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
        for server in ("sequential", "batched"):
            r = result[server][name]
            rows.append(
                f"| {labels[name]} | {server} | {r['requests_per_s']:.1f} | {r['ttfa_p50_ms']:.1f} ms | "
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
            "8 back to back: >= 3x the requests/s of sequential serving",
            v["throughput_over_sequential"],
            v["throughput_over_sequential"] >= 3.0,
        ),
    ]
    return "\n".join(f"- {what}: {value:.2f} -> {'holds' if ok else 'MISSED'}" for what, value, ok in lines)


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.4), gridspec_kw={"width_ratios": [3, 1.2]})
    width = 0.4
    for k, (server, color) in enumerate((("sequential", "#8c8c8c"), ("batched", "#4c72b0"))):
        p90 = [r["ttfa_p90_ms"] for r in result[server]["fleet"]["per_robot"]]
        ax.bar(np.arange(len(p90)) + (k - 0.5) * width, p90, width, color=color, label=f"{server} server")
    alone = result["batched"]["alone"]["ttfa_p90_ms"]
    ax.axhline(1.5 * alone, color="#d1495b", lw=1.5, label=f"1.5x one robot alone ({1.5 * alone:.1f} ms)")
    ax.set_yscale("log")
    ax.set_xlabel("robot (16 at 30 Hz, a request every 4 ticks)")
    ax.set_ylabel("p90 time to first action (ms)")
    ax.legend(fontsize=8)
    rps = [result[s]["back_to_back"]["requests_per_s"] for s in ("sequential", "batched")]
    bx.bar([0, 1], rps, color=["#8c8c8c", "#4c72b0"])
    bx.axhline(3 * rps[0], color="#d1495b", lw=1.5, label="3x sequential")
    bx.set_xticks([0, 1], ["sequential", "batched"])
    bx.set_ylabel("requests/s, 8 clients back to back")
    bx.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=20.0, help="seconds per run")
    p.add_argument("--max-batch", type=int, default=16)
    p.add_argument("--out", default=str(RESULTS / "batching.json"))
    args = p.parse_args(argv)
    result = measure(args.duration, args.max_batch)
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
