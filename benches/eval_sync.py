"""Synchronous, no-latency scores of the shipped policies next to the scripted expert (issue 4).

    .venv/bin/python benches/eval_sync.py [--episodes 50] [--seed 1000] [--tasks reaction pick]

Each agent runs the same seeds; a policy sees the current observation at every chunk boundary
and executes the next ``--execution-horizon`` actions (HAS sampling, no delay). Prints the mean
score with a 95% bootstrap CI per task and agent, and writes benches/results/eval_sync.json.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from faster.policy import load_policy, shipped_checkpoints  # noqa: E402
from faster.sim.rollout import rollout  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--tasks", nargs="*", default=["reaction", "pick"])
    parser.add_argument("--execution-horizon", type=int, default=4)
    parser.add_argument("--out", type=Path, default=RESULTS / "eval_sync.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for task in args.tasks:
        agents = [("expert", None)] + [(name.split("/")[1], name) for name in shipped_checkpoints()
                                       if name.startswith(task + "/")]
        for agent, name in agents:
            policy = None if name is None else load_policy(name)
            r = rollout(task, args.episodes, seed=args.seed, policy=policy, execution_horizon=args.execution_horizon,
                        progress=False)
            rows.append({"task": task, "agent": agent, **{k: r[k] for k in ("score_mean", "score_ci", "scores")}})
            lo, hi = r["score_ci"]
            print(f"{task:<9} {agent:<10} score {r['score_mean']:.3f}  95% CI [{lo:.3f}, {hi:.3f}]", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"episodes": args.episodes, "seed": args.seed,
                                    "execution_horizon": args.execution_horizon, "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
