"""Synchronous, no-latency scores of the shipped policies next to the scripted expert (issue 4).

    .venv/bin/python benches/eval_sync.py [--episodes 50] [--seed 1000] [--tasks reaction pick] [--jobs 2]

Each agent runs the same seeds; a policy sees the current observation at every chunk boundary
and executes the next ``--execution-horizon`` actions (no delay), sampled with the schedule it
was trained for (HAS after mixed training, constant for the p = 0 baselines). Prints the mean
score with a 95% bootstrap CI per task and agent, and writes benches/results/eval_sync.json and a
bar chart, benches/results/eval_sync.png.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from faster.policy import load_policy, shipped_checkpoints  # noqa: E402
from faster.sim.rollout import rollout  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def evaluate(job: tuple[str, str, str | None, int, int, int]) -> dict:
    """One (task, agent) row; runs in its own process with one torch thread."""
    task, agent, name, episodes, seed, horizon = job
    torch.set_num_threads(1)
    policy = None if name is None else load_policy(name)
    r = rollout(task, episodes, seed=seed, policy=policy, execution_horizon=horizon, progress=False)
    return {"task": task, "agent": agent, **{k: r[k] for k in ("schedule", "score_mean", "score_ci", "scores")}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--tasks", nargs="*", default=["reaction", "pick"])
    parser.add_argument("--execution-horizon", type=int, default=4)
    parser.add_argument("--jobs", type=int, default=2, help="parallel processes, one (task, agent) each")
    parser.add_argument("--agents", nargs="*", default=None, help="only these (expert, faster, rtc-train, plain)")
    parser.add_argument(
        "--update",
        action="store_true",
        help="keep the other rows already in --out (same episodes and seed), replace these",
    )
    parser.add_argument("--out", type=Path, default=RESULTS / "eval_sync.json")
    parser.add_argument(
        "--checkpoints",
        default=None,
        help="a directory of TASK/VARIANT checkpoints (e.g. runs/ft) instead of the shipped ones",
    )
    args = parser.parse_args()
    jobs = []
    for task in args.tasks:
        names = (
            [f"{task}/{v}" for v in ("faster", "rtc-train", "plain")]
            if args.checkpoints
            else [n for n in shipped_checkpoints() if n.startswith(task + "/")]
        )
        agents = [("expert", None)] + [
            (n.split("/")[1], f"{args.checkpoints}/{n}" if args.checkpoints else n) for n in names
        ]
        jobs += [
            (task, agent, name, args.episodes, args.seed, args.execution_horizon)
            for agent, name in agents
            if args.agents is None or agent in args.agents
        ]
    with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
        rows = []
        for row in pool.imap(evaluate, jobs):  # in job order
            rows.append(row)
            lo, hi = row["score_ci"]
            print(
                f"{row['task']:<9} {row['agent']:<10} score {row['score_mean']:.3f}  95% CI [{lo:.3f}, {hi:.3f}]",
                flush=True,
            )
    if args.update and args.out.is_file():
        old = json.loads(args.out.read_text())
        if (old["episodes"], old["seed"], old["execution_horizon"]) != (
            args.episodes,
            args.seed,
            args.execution_horizon,
        ):
            raise SystemExit(f"{args.out} holds another protocol; --update needs the same episodes, seed and s")
        mine = {(r["task"], r["agent"]) for r in rows}
        rows = [r for r in old["rows"] if (r["task"], r["agent"]) not in mine] + rows
        order = {a: i for i, a in enumerate(["expert", "faster", "rtc-train", "plain"])}
        rows.sort(key=lambda r: (r["task"], order.get(r["agent"], 9)))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {"episodes": args.episodes, "seed": args.seed, "execution_horizon": args.execution_horizon, "rows": rows},
            indent=2,
        )
    )
    print(f"wrote {args.out}")
    print(f"wrote {plot(rows, args.out.with_suffix('.png'), args.episodes)}")


def plot(rows: list[dict], path: Path, episodes: int) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in rows))
    fig, axes = plt.subplots(1, len(tasks), figsize=(3.2 * len(tasks), 3.2), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        mine = [r for r in rows if r["task"] == task]
        means = [r["score_mean"] for r in mine]
        err = [[m - r["score_ci"][0] for m, r in zip(means, mine)], [r["score_ci"][1] - m for m, r in zip(means, mine)]]
        ax.bar([r["agent"] for r in mine], means, yerr=err, capsize=4, color="#4c72b0")
        ax.set_ylim(0, 1.05)
        ax.set_title(f"{task}: {episodes} seeds, no latency")
        ax.set_ylabel("score (95% bootstrap CI)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


if __name__ == "__main__":
    main()
