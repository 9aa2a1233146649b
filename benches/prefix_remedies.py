"""What fights prefix copying (issue 14): the FASTER variant of a task fine-tuned from the same
base with the same budget under each remedy, evaluated in closed loop on TUNING seeds (5000 on;
the study reports seeds 1000 on).

    .venv/bin/python benches/prefix_remedies.py [--task reaction] [--episodes 30] [--jobs 2]

Remedies (each a `faster train --init runs/base` run, the Makefile's FT budget and prefix recipe
unless it says otherwise):

- ``exact``: the demonstration's own prefix (the paper's and Training-time RTC's recipe);
- ``stale-noise``: the prefix lagged by U{0..d_max} steps plus noise (`runs/r0/TASK/faster`);
- ``dropout``: ``stale-noise`` plus prefix dropout 0.3 (ChauffeurNet's past-motion dropout);
- ``perception``: perception-lagged expert prefixes, the plan the expert would have made from the
  observation K ~ U{0..d_max} steps older (``--perception-lag``, in place of the lagged
  demonstration; no noise): on reaction the pre-launch hold while that observation predates the
  launch; on pick (no event) it is ``exact``;
- ``perception-noise``: ``perception`` plus the prefix noise of ``stale-noise``;
- ``dagger``: ``stale-noise`` plus one round of on-policy aggregation (`runs/ft/TASK/faster`:
  r0 trained on for the Makefile's DAGGER_FT steps with half of each batch on-policy);
- ``scratch``: ``stale-noise`` trained from scratch (no base; lr 1e-3 and 200 warm-up steps, as
  the earlier from-scratch recipe), the same steps: what the base buys.

Needs `make stage STAGE=ft` (the base, r0 and the aggregated runs); the runs it adds
stay in runs/remedies (uncommitted; ``scratch`` too).
Writes benches/results/prefix_remedies_TASK.{json,png} and
prints the table: per remedy and cell the score with its 95% CI, the behavioural reaction time
and the fraction of episodes whose arm responded, and the synchronous (d = 0) score.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benches" / "results"
FASTER = [sys.executable, "-m", "faster"]
CELLS = {"reaction": ["pi05-4060", "xvla-4060"], "pick": ["pi05-4060"]}


def make_variables(task: str) -> dict[str, str]:
    """The fine-tuning command every remedy starts from: the one that trained runs/r0/TASK/faster
    (the ``stale-noise`` row), so rows added later keep the recipe of the rows already in the
    table even where the Makefile's r0 rule changed since; without that run, the r0 rule as make
    expands it."""
    recorded = checkpoint(task, "stale-noise")
    if (recorded / "config.json").is_file() and trained_by(recorded):
        return {"command": trained_by(recorded)}
    dry = subprocess.run(
        ["make", "-n", "-B", f"runs/r0/{task}/faster"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout
    (line,) = [x for x in dry.splitlines() if " train --init " in x and f"runs/r0/{task}/faster" in x]
    return {"command": line.strip()}


def remedy_commands(task: str) -> dict[str, list[str] | None]:
    """The `faster train` arguments of each remedy this script trains, ``--out`` its
    :func:`checkpoint` (relative to the repository, where they run); None for the runs `make
    stage STAGE=ft` trains (``stale-noise``: runs/r0, ``dagger``: runs/ft)."""
    base = make_variables(task)["command"].split()[1:]  # drop the faster executable
    out = {}
    exact = [a for a in base]
    for flag in ("--stale-prefix", "--prefix-noise"):
        i = exact.index(flag)
        del exact[i : i + 2]
    out["exact"] = exact
    out["stale-noise"] = None  # runs/r0/TASK/faster
    out["dropout"] = base + ["--prefix-dropout", "0.3"]
    out["dagger"] = None  # runs/ft/TASK/faster
    lag = base[base.index("--stale-prefix") + 1]
    out["perception"] = exact + ["--perception-lag", lag]
    noisy = [a for a in base]
    noisy[noisy.index("--stale-prefix")] = "--perception-lag"
    out["perception-noise"] = noisy
    scratch = [a for a in base]
    i = scratch.index("--init")
    del scratch[i : i + 2]
    scratch[scratch.index("--lr") + 1] = "1e-3"
    scratch[scratch.index("--warmup-steps") + 1] = "200"
    out["scratch"] = scratch
    for name, args in out.items():
        if args is not None:  # the r0 rule's --out -> where this remedy's run goes
            args[args.index("--out") + 1] = str(checkpoint(task, name).relative_to(ROOT))
    return out


def checkpoint(task: str, remedy: str) -> Path:
    if remedy == "stale-noise":
        return ROOT / "runs" / "r0" / task / "faster"
    if remedy == "dagger":
        return ROOT / "runs" / "ft" / task / "faster"
    return ROOT / "runs" / "remedies" / task / remedy


def train(task: str, remedy: str, args: list[str]) -> Path:
    """Trains the remedy's checkpoint with ``args`` (:func:`remedy_commands`) unless it is there."""
    out = checkpoint(task, remedy)
    if not (out / "config.json").is_file():
        subprocess.run(FASTER + args, cwd=ROOT, check=True)
    return out


def trained_by(path: Path) -> str | None:
    """The command that trained the checkpoint at ``path``, as `faster train` recorded it (its
    ``meta.command``), paths relative to the repository; None when it recorded none."""
    command = json.loads((path / "config.json").read_text()).get("meta", {}).get("command")
    if not command:
        return None
    program, _, rest = command.partition(" ")
    if program.endswith("__main__.py"):  # sys.argv of `python -m faster` (this script's FASTER)
        program = "faster"
    return f"{program} {rest}".replace(str(ROOT) + "/", "")


def cells(report: dict) -> list[str]:
    """The latency cells of a report's rows (the profiles evaluated), in their order."""
    return [k for k, v in next(iter(report["remedies"].values())).items() if isinstance(v, dict)]


def evaluate(task: str, remedy: str, profile: str, episodes: int, seed: int, jobs: int) -> dict:
    from faster.studies.evaluation import EvalConfig, evaluate as run

    result = run(
        EvalConfig(
            task=task,
            modes=("faster",),
            profile=profile,
            episodes=episodes,
            seed=seed,
            jobs=jobs,
            policies={"faster": str(checkpoint(task, remedy))},
        )
    )
    r = result["modes"]["faster"]
    return {
        "score": r["score_mean"],
        "ci": r["score_ci"],
        "scores": r["scores"],
        "reaction_behaviour_ms": r.get("reaction_behaviour_mean_ms"),
        "responded_fraction": r.get("responded_fraction"),
        "d": r["d"],
        "s": r["s"],
    }


def sync_score(task: str, remedy: str, episodes: int, seed: int) -> float:
    out = subprocess.run(
        FASTER
        + [
            "rollout",
            "--task",
            task,
            "--checkpoint",
            str(checkpoint(task, remedy)),
            "--episodes",
            str(episodes),
            "--seed",
            str(seed),
            "--no-progress",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    m = re.search(r"score\s+([0-9.]+)", out)
    return float(m.group(1)) if m else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="reaction", choices=sorted(CELLS))
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=5000, help="tuning seeds (never the reported 1000 on)")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--remedies", default="exact,stale-noise,dropout,perception,perception-noise,dagger,scratch")
    args = parser.parse_args()
    cmds = remedy_commands(args.task)
    remedies = args.remedies.split(",")
    for name in remedies:
        if cmds[name] is not None:
            train(args.task, name, cmds[name])
        if not (checkpoint(args.task, name) / "config.json").is_file():
            raise SystemExit(f"{checkpoint(args.task, name)} is missing: run `make stage STAGE=ft` first")
    path = RESULTS / f"prefix_remedies_{args.task}.json"
    report = json.loads(path.read_text()) if path.is_file() else {"task": args.task, "remedies": {}}
    report.update(episodes=args.episodes, seed=args.seed)
    for name in remedies:
        row = report["remedies"].setdefault(name, {})
        # what trained the evaluated weights: the checkpoint's own record (a run that was already
        # there may come from another command than this script's), else the command run here
        ckpt = checkpoint(args.task, name)
        row["checkpoint"] = str(ckpt.relative_to(ROOT))
        row["command"] = trained_by(ckpt) or (f"faster {' '.join(cmds[name])}" if cmds[name] else None)
        for prof in CELLS[args.task]:
            row[prof] = evaluate(args.task, name, prof, args.episodes, args.seed, args.jobs)
            print(f"{name} {prof}: {row[prof]['score']:.3f}", flush=True)
        row["sync"] = sync_score(args.task, name, args.episodes, args.seed)
        path.write_text(json.dumps(report, indent=1))
    print(table(report))
    print(f"wrote {path} and {figure(report, path.with_suffix('.png'))}")


def table(report: dict) -> str:
    profiles = cells(report)
    head = " | ".join(f"{c} score [95% CI] | behav. ms (responded)" for c in profiles)
    lines = [f"| remedy | {head} | sync (d = 0) |", "|---" * (2 + 2 * len(profiles)) + "|"]
    for name, row in report["remedies"].items():
        parts = []
        for c in profiles:
            r = row[c]
            b = "-" if r["reaction_behaviour_ms"] is None else f"{r['reaction_behaviour_ms']:.0f}"
            resp = "-" if r["responded_fraction"] is None else f"{r['responded_fraction']:.2f}"
            parts.append(f"{r['score']:.3f} [{r['ci'][0]:.2f}, {r['ci'][1]:.2f}] | {b} ({resp})")
        lines.append(f"| {name} | {' | '.join(parts)} | {row['sync']:.3f} |")
    return "\n".join(lines)


def figure(report: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from faster._plotting import save_figure

    names = list(report["remedies"])
    profiles = cells(report)
    fig, ax = plt.subplots(figsize=(7, 3.4))
    width = 0.8 / (len(profiles) + 1)
    x = np.arange(len(names))
    for j, c in enumerate(profiles + ["sync"]):
        vals = [report["remedies"][n][c]["score"] if c != "sync" else report["remedies"][n]["sync"] for n in names]
        err = None
        if c != "sync":
            err = [
                [v - report["remedies"][n][c]["ci"][0] for v, n in zip(vals, names)],
                [report["remedies"][n][c]["ci"][1] - v for v, n in zip(vals, names)],
            ]
        ax.bar(x + j * width, vals, width, yerr=err, capsize=3, label=c if c != "sync" else "sync, d = 0")
    ax.set_xticks(x + width * len(profiles) / 2, names)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("score (95% CI)")
    ax.legend(fontsize=8)
    ax.set_title(f"{report['task']}: FASTER fine-tuned under each remedy, tuning seeds {report['seed']}+")
    return save_figure(fig, path)


if __name__ == "__main__":
    main()
