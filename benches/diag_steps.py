"""FASTER's mode with N Euler steps at inference instead of the checkpoint's own (issue 14's
tuning-seed diagnostic: is it HAS's few-step near actions that cost FASTER on pick?).

    .venv/bin/python benches/diag_steps.py --task pick --checkpoint runs/norm-agg/pick/faster \\
        --profile pi05-4060 --steps 20 --episodes 40 --seed 5000 \\
        --json benches/results/recipe/norm-agg/diag/tuning_pick_faster_n20.json

The policy samples with ``HorizonAwareSchedule(H, N, alpha, (N - 1) / N)`` (and the constant
schedule of N steps), the checkpoint's alpha kept. The virtual clock charges every step (an action
produced at step j arrives ``t_vlm + j * t_ae`` after the launch), so more steps cost their time,
and d and s are planned from the new schedule. The JSON is ``faster eval --json``'s; the mode's
checkpoint is named ``CHECKPOINT@N<steps>``. Run it on tuning seeds only.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from faster.policy import load_policy
from faster.runtime.latency import PROFILES
from faster.schedule import ConstantSchedule, HorizonAwareSchedule
from faster.studies import evaluation
from faster.studies.evaluation import EvalConfig, evaluate, format_table


def with_steps(checkpoint: str, steps: int):
    """The policy of ``checkpoint`` sampling with ``steps`` Euler steps."""
    policy = load_policy(checkpoint)
    cfg = policy.config
    policy._schedules = {
        "has": HorizonAwareSchedule(cfg.horizon, steps, cfg.alpha, (steps - 1) / steps),
        "constant": ConstantSchedule(cfg.horizon, steps),
    }
    return policy


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=("reaction", "pick"))
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--profile", required=True, choices=sorted(PROFILES))
    p.add_argument("--steps", type=int, required=True, help="Euler steps N at inference")
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--seed", type=int, default=5000, help="tuning seeds: keep apart from the reported ones")
    p.add_argument("--json", required=True)
    args = p.parse_args(argv)
    torch.set_num_threads(1)  # as evaluate's workers: two of these share the 2 cores
    name = f"{args.checkpoint}@N{args.steps}"
    evaluation._LOADED[name] = with_steps(args.checkpoint, args.steps)  # one process: the cache serves it
    cfg = EvalConfig(
        task=args.task,
        modes=("faster",),
        profile=args.profile,
        episodes=args.episodes,
        seed=args.seed,
        policies={"faster": name},
        jobs=1,
        behaviour=False,
    )
    result = evaluate(cfg)
    print(format_table(result))
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=1))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
