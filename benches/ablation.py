"""Ablations of the Horizon-Aware Schedule on the manipulation task (paper Tables 5-6, issue 7).

    .venv/bin/python benches/ablation.py [--steps 3000] [--jobs 2] [--episodes 50]      (needs `make data`)

Trains one pick policy per row with the shipped pick recipe (the Makefile's ``TRAIN`` and
``PREFIX_pick``) but ``--steps`` steps (3000 by default: half the shipped policies'; the CPU
time of this machine), into ``runs/ablation/<row>`` (not committed), then evaluates each:

- the score, synchronous, no latency, s = 4, sampled with HAS at the row's alpha (as the paper
  samples every ablated model), 50 seeds from 1000, with a 95% bootstrap CI;
- the open-loop error on ``data/pick-heldout`` (200 chunks, the same noise for every row):
  mean absolute error over the chunk, and at indices 0-3 (what a robot executes first).

Rows: alpha in {0.4, 0.7, 1.0} at p = 0.5 (Table 5); p in {0, 0.5, 1.0} at alpha = 0.7 (Table 6;
p = 0.5 is the same run as alpha = 0.7); Diffusion Forcing's independent per-token schedule
(``--independent``: each token's flow time drawn on its own; sampled with HAS); and the
baseline, the p = 0 run sampled with the constant schedule it was trained on. Writes
benches/results/ablation.json, ablation.md and ablation.png; ``--eval-only`` re-evaluates
existing runs.

``--init CKPT`` reruns the rows as fine-tuning, as the paper's Tables 5-6 do (issue 14): each row
starts from CKPT (the constant-schedule base, ``runs/base``) and trains ``--steps`` steps with the
shipped pick policies' fine-tuning recipe (the Makefile's ``NORM_pick``, ``prefix`` for pick and
``LIVE``: H = 30, the task's own normalization, lr 1e-3 with 200 warm-up steps, stale and noisy
prefixes, run delays 0,2,8, the finalized tokens out of the loss; no aggregation round), into
``runs/ablation-ft/<row>``; the results are written as benches/results/ablation_finetune.{json,md,png}.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benches" / "results"
RUNS = ROOT / "runs" / "ablation"
# the shipped pick recipe (Makefile: TRAIN, PREFIX_pick), with --steps and the ablated options
TRAIN = (
    "--preset default --batch-size 32 --lr 1e-3 --warmup-steps 200 --horizon 24 --save-dtype float16 "
    "--seed 0 --num-threads 1 --no-progress --max-delay 10"
)
ROWS = {  # name: (training options, sampling schedule, alpha)
    "alpha0.4": ("--alpha 0.4 --mix-p 0.5", "has", 0.4),
    "alpha0.7": ("--alpha 0.7 --mix-p 0.5", "has", 0.7),
    "alpha1.0": ("--alpha 1.0 --mix-p 0.5", "has", 1.0),
    "p0": ("--alpha 0.7 --mix-p 0", "has", 0.7),
    "p1": ("--alpha 0.7 --mix-p 1", "has", 0.7),
    "independent": ("--alpha 0.7 --independent", "has", 0.7),
}
# the shipped fine-tuning recipe (Makefile: FT_COMMON, NORM_pick, prefix for pick, LIVE), with --init
# and the ablated options
FT_TRAIN = (
    "--preset default --batch-size 32 --horizon 30 --save-dtype float16 --seed 0 --num-threads 1 --no-progress "
    "--init-normalization data --lr 1e-3 --warmup-steps 200 --max-delay 10 --delay-dist exp --run-delays 0,2,8 "
    "--stale-prefix 10 --prefix-noise 0.3 --no-final-token-loss"
)
EVALS = [  # (row label, run, schedule)
    ("alpha = 0.4 (p = 0.5)", "alpha0.4", "has"),
    ("alpha = 0.7 (p = 0.5)", "alpha0.7", "has"),
    ("alpha = 1.0 (p = 0.5)", "alpha1.0", "has"),
    ("baseline: p = 0, constant schedule", "p0", "constant"),
    ("p = 0 (alpha = 0.7)", "p0", "has"),
    ("p = 0.5 (alpha = 0.7)", "alpha0.7", "has"),
    ("p = 1.0, w/o mixing (alpha = 0.7)", "p1", "has"),
    ("independent (Diffusion Forcing; alpha = 0.7)", "independent", "has"),
]


def row_command(name: str, steps: int, init: str | None, runs: Path) -> list[str]:
    """The `faster train` arguments of one row (from scratch, or fine-tuned from ``init``)."""
    recipe = TRAIN if init is None else f"--init {init} {FT_TRAIN}"
    return [
        "train",
        "--data",
        str(ROOT / "data" / "pick"),
        "--out",
        str(runs / name),
        "--steps",
        str(steps),
        *shlex.split(recipe),
        *shlex.split(ROWS[name][0]),
    ]


def train_row(job: tuple[str, int, str | None, Path]) -> str:
    """Trains one row; a run whose recorded command is this one resumes (or is done), any other
    run in the way is trained again from scratch."""
    import shutil

    name, steps, init, runs = job
    out = runs / name
    cmd = [str(ROOT / ".venv" / "bin" / "faster"), *row_command(name, steps, init, runs)]
    marker = out / "ablation-command.txt"
    if out.exists() and (not marker.is_file() or marker.read_text() != " ".join(cmd)):
        shutil.rmtree(out)  # another recipe or step count: not this row
    config = out / "config.json"
    if config.is_file() and json.loads(config.read_text()).get("meta", {}).get("step") == steps:
        return f"{name}: already trained"
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text(" ".join(cmd))
    log = runs / f"{name}.log"
    with open(log, "a") as f:
        resume = ["--resume"] if (out / "train_state.json").is_file() else []
        if subprocess.run(cmd + resume, stdout=f, stderr=subprocess.STDOUT).returncode != 0 and resume:
            shutil.rmtree(out)  # a checkpoint that cannot resume (killed mid-save): from scratch
            out.mkdir(parents=True)
            marker.write_text(" ".join(cmd))
            subprocess.run(cmd, check=True, stdout=f, stderr=subprocess.STDOUT)
    if json.loads((out / "config.json").read_text()).get("meta", {}).get("step") != steps:
        raise RuntimeError(f"{name}: training did not finish; see {log}")
    return f"{name}: trained ({' '.join(cmd[1:])})"


def eval_row(job: tuple[str, str, str, int, Path]) -> dict:
    import torch

    from faster.policy import load_policy
    from faster.sim.rollout import rollout
    from faster.studies.openloop import open_loop_errors
    from faster.training.data import EpisodeDataset

    label, run, schedule, episodes, runs = job
    torch.set_num_threads(1)
    policy = load_policy(runs / run)
    r = rollout("pick", episodes, seed=1000, policy=policy, execution_horizon=4, schedule=schedule, progress=False)
    ol = open_loop_errors(
        policy, EpisodeDataset.load(ROOT / "data" / "pick-heldout"), chunks=200, seed=0, schedules=(schedule,)
    )[schedule]
    return {
        "row": label,
        "run": run,
        "schedule": schedule,
        "alpha": policy.config.alpha,
        "score_mean": r["score_mean"],
        "score_ci": r["score_ci"],
        "scores": r["scores"],
        "openloop_mae": ol["mean"],
        "openloop_mae_sem": ol["mean_sem"],  # SEM over chunks
        "openloop_mae_0_3": ol["mean_0_3"],
        "openloop_mae_0_3_sem": ol["mean_0_3_sem"],
        "openloop_mae_per_index": ol["mae"],
    }


def table(rows: list[dict], steps: int, episodes: int, init: str | None = None) -> str:
    """``ablation.md``: a line on the protocol, then :func:`markdown_table`."""
    how = "training steps per row" if init is None else f"fine-tuning steps per row from {init}"
    return (
        f"Pick, {steps} {how}, synchronous (s = 4), {episodes} seeds from 1000; open loop on "
        f"data/pick-heldout, 200 chunks\n\n{markdown_table(rows)}"
    )


def markdown_table(rows: list[dict]) -> str:
    """One line per row of ``ablation.json``: score with its CI, the open-loop MAE and that of
    indices 0-3, each +-2 SEM over the chunks (docs/ablations.md: ``docs/build_readme.py``)."""
    lines = [
        "| row | sampling | score | 95% CI | open-loop MAE (+-2 SEM over chunks) | MAE, indices 0-3 (+-2 SEM) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lo, hi = r["score_ci"]
        lines.append(
            f"| {r['row']} | {r['schedule']} | {r['score_mean']:.3f} | [{lo:.2f}, {hi:.2f}] | "
            f"{r['openloop_mae']:.4f} +- {2 * r['openloop_mae_sem']:.4f} | "
            f"{r['openloop_mae_0_3']:.4f} +- {2 * r['openloop_mae_0_3_sem']:.4f} |"
        )
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (ax_s, ax_e) = plt.subplots(1, 2, figsize=(12, 4))
    labels = [r["row"].split(" (")[0] for r in rows]
    means = np.array([r["score_mean"] for r in rows])
    err = np.array([[m - r["score_ci"][0], r["score_ci"][1] - m] for m, r in zip(means, rows)]).T
    ax_s.barh(labels, means, xerr=err, capsize=3, color="#4c72b0")
    ax_s.set_xlim(0, 1.05)
    ax_s.set_xlabel("pick score (95% bootstrap CI)")
    ax_s.invert_yaxis()
    for r in rows:
        ax_e.plot(r["openloop_mae_per_index"], label=r["row"].split(" (")[0])
    ax_e.set_xlabel("action index")
    ax_e.set_ylabel("open-loop MAE (rad)")
    ax_e.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--eval-only", action="store_true")
    p.add_argument("--init", default=None, help="fine-tune every row from this checkpoint (e.g. runs/base)")
    args = p.parse_args(argv)
    runs = RUNS if args.init is None else ROOT / "runs" / "ablation-ft"
    stem = "ablation" if args.init is None else "ablation_finetune"
    if not (ROOT / "data" / "pick" / "dataset.json").is_file():
        print("needs the demonstrations: run `make data` first", file=sys.stderr)
        return 2
    from tqdm import tqdm

    with ProcessPoolExecutor(args.jobs) as pool:
        if not args.eval_only:
            jobs = [(n, args.steps, args.init, runs) for n in ROWS]
            for msg in tqdm(pool.map(train_row, jobs), total=len(ROWS), desc="train"):
                tqdm.write(msg)
        rows = list(
            tqdm(
                pool.map(eval_row, [(label, run, s, args.episodes, runs) for label, run, s in EVALS]),
                total=len(EVALS),
                desc="evaluate",
            )
        )
    md = table(rows, args.steps, args.episodes, args.init)
    print(md)
    RESULTS.mkdir(parents=True, exist_ok=True)
    cmds = {
        n: "faster " + " ".join(row_command(n, args.steps, args.init, runs)).replace(str(ROOT) + "/", "") for n in ROWS
    }
    (RESULTS / f"{stem}.json").write_text(
        json.dumps(
            {"steps": args.steps, "episodes": args.episodes, "init": args.init, "commands": cmds, "rows": rows},
            indent=2,
        )
    )
    (RESULTS / f"{stem}.md").write_text(md + "\n")
    plot(rows, RESULTS / f"{stem}.png")
    print(f"wrote {RESULTS / (stem + '.json')}, {stem}.md and {stem}.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
