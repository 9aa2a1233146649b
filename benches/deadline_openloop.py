"""Open-loop error per action index at each cell's d, with the executed prefix: HAS against the
deadline schedule against the constant schedule.

    .venv/bin/python benches/deadline_openloop.py [--chunks 200] [--checkpoints DIR]

For each of the study's six cells (its task, profile, FASTER's d and s): ``--chunks`` held-out
demonstration chunks (``data/TASK-heldout``: 20 expert episodes from seed 50000, collected first if
missing, as ``faster openloop``'s), each sampled from its observation with the demonstrated first
d actions as the prefix (what the robot executes during the inference) and the same noise under the
three schedules, each stopping early at s. The error is the mean absolute difference from the
demonstrated action per index of ``[d, d + s)`` (robot units, averaged over the action dimensions).
The policy is the shipped ``TASK/faster`` (``--checkpoints DIR``: ``DIR/TASK/faster`` instead).
Prints a table and writes ``benches/results/deadline/openloop.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benches" / "results" / "deadline"
CELLS = (
    ("reaction", "pi05-4090", None),
    ("reaction", "pi05-4060", None),
    ("reaction", "xvla-4090", None),
    ("reaction", "xvla-4060", None),
    ("pick", "pi05-4090", 7),  # the study's tuned s (benches/results/horizon/choice.json)
    ("pick", "pi05-4060", 14),
)
SCHEDULES = ("has", "deadline", "constant")


def held_out(task: str) -> Path:
    path = ROOT / "data" / f"{task}-heldout"
    if not (path / "dataset.json").exists():
        cmd = [sys.executable, "-m", "faster", "collect", "--task", task, "--episodes", "20", "--seed", "50000"]
        subprocess.run([*cmd, "--out", str(path), "--workers", "2"], check=True)
    return path


def cell_errors(policy, dataset, profile: str, s: int | None, chunks: int, seed: int = 0) -> dict:
    """One cell's per-index errors (see the module)."""
    import torch

    from faster.runtime.latency import profile as named
    from faster.runtime.plan import plan_mode
    from faster.studies.openloop import held_out_samples

    torch.set_num_threads(1)
    plan = plan_mode("deadline", named(profile), policy.schedule("has"), execution_horizon=s)
    d, s = plan.delay, plan.execution_horizon
    timing = {**plan.timing, "dt_ctrl": plan.dt_ctrl}
    errors: dict[str, list] = {k: [] for k in SCHEDULES}
    for obs, item, noise in held_out_samples(policy, dataset, chunks, seed):
        demo = np.asarray(item["actions"], np.float32)
        for k in SCHEDULES:
            extra = {"timing": timing} if k == "deadline" else {}
            stream = policy.stream(obs, d, demo[:d], s, k, noise=noise, **extra)
            stream.run()
            chunk = stream.chunk()
            errors[k].append(np.abs(chunk[d : d + s] - demo[d : d + s]).mean(-1))
    out = {"profile": profile, "delay": d, "execution_horizon": s, "chunks": chunks, "timing": timing}
    for k in SCHEDULES:
        err = np.stack(errors[k])  # [chunks, s]
        per_chunk = err.mean(1)
        out[k] = {
            "mae": err.mean(0).tolist(),
            "sem": (err.std(0, ddof=1) / np.sqrt(len(err))).tolist(),
            "mean": float(per_chunk.mean()),
            "mean_sem": float(per_chunk.std(ddof=1) / np.sqrt(len(per_chunk))),
        }
        if k != "constant":  # paired over the same chunks and noise
            diff = per_chunk - np.stack(errors["constant"]).mean(1)
            out[k]["minus_constant"] = float(diff.mean())
            out[k]["minus_constant_sem"] = float(diff.std(ddof=1) / np.sqrt(len(diff)))
    steps = policy.schedule("deadline", timing, s).finalize_steps(d)[d : d + s]
    out["steps"] = {"has": policy.schedule("has").finalize_steps(d)[d : d + s].tolist(), "deadline": steps.tolist()}
    return out


def table(result: dict) -> str:
    lines = [
        "| cell | d, s | steps of index d: HAS / deadline | error at index d: HAS / deadline / constant "
        "| mean over [d, d + s): HAS / deadline / constant | minus constant (paired): HAS / deadline |",
        "|---|---|---|---|---|---|",
    ]
    for name, c in result["cells"].items():
        at = " / ".join(f"{c[k]['mae'][0]:.4f}" for k in SCHEDULES)
        mean = " / ".join(f"{c[k]['mean']:.4f}" for k in SCHEDULES)
        minus = " / ".join(
            f"{c[k]['minus_constant']:+.4f} +- {2 * c[k]['minus_constant_sem']:.4f}" for k in SCHEDULES[:2]
        )
        steps = f"{c['steps']['has'][0]} / {c['steps']['deadline'][0]}"
        lines.append(f"| {name} | {c['delay']}, {c['execution_horizon']} | {steps} | {at} | {mean} | {minus} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--chunks", type=int, default=200)
    ap.add_argument("--checkpoints", default=None, help="DIR/TASK/faster instead of the shipped TASK/faster")
    ap.add_argument("--out", type=Path, default=OUT / "openloop.json")
    args = ap.parse_args(argv)
    from tqdm import tqdm

    from faster import load_policy
    from faster.training.data import EpisodeDataset

    result = {"chunks": args.chunks, "checkpoints": args.checkpoints or "shipped", "cells": {}}
    for task, profile, s in tqdm(CELLS, desc="cells"):
        policy = load_policy(f"{args.checkpoints}/{task}/faster" if args.checkpoints else f"{task}/faster")
        data = EpisodeDataset.load(held_out(task))
        result["cells"][f"{task}-{profile}"] = cell_errors(policy, data, profile, s, args.chunks)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
