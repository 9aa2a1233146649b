"""TTFA of FASTER on LeRobot's own pi05 (wrapped): HAS vs the constant schedule, on this machine.

    .venv/bin/python benches/bench_lerobot_ttfa.py [--shapes 64/64x2@64 512/256x18@224 1024/512x18@224]

Each shape ``VLM_WIDTH/EXPERT_WIDTH x DEPTH @ IMAGE`` is lerobot's ``PI05Policy`` built offline
at that size (faster.integrations.lerobot.tiny.tiny_pi05: PaliGemma and Gemma expert of 8 heads,
MLPs 8x and 4x their width as pi05's; a one-layer vision tower, 16-pixel patches, so an image of
224 gives 196 tokens; 48 language tokens; a 50-action chunk, N = 10) and wrapped
(faster.integrations.lerobot.wrap). The real pi05 is 2048/1024 x 18 @ 224 with a 400M SigLIP.
Random weights: the cost does not depend on them. With one torch thread, after warm-up, in
alternating blocks, it measures t_VLM (the prefix pass), t_AE (one expert call) and the TTFA of
``stream()`` under HAS and the constant schedule (benches/bench_ttfa.py's measurement), against
the analytic ratio (t_VLM + N t_AE) / (t_VLM + t_AE). Writes benches/results/ttfa_pi05.{json,png}.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

from bench_ttfa import bench_policy, plot  # noqa: E402
from faster import _machine  # noqa: E402
from faster.integrations.lerobot import tiny, wrap  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
SHAPE = re.compile(r"^(\d+)/(\d+)x(\d+)@(\d+)$")


def parse_shape(text: str) -> tuple[int, int, int, int]:
    m = SHAPE.match(text)
    if not m:
        raise argparse.ArgumentTypeError(
            f"a shape is VLM_WIDTH/EXPERT_WIDTH xDEPTH @IMAGE, e.g. 512/256x18@224; got {text!r}"
        )
    return tuple(int(g) for g in m.groups())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shapes", nargs="*", type=parse_shape, default=[parse_shape(s) for s in
                        ("64/64x2@64", "512/256x18@224", "1024/512x18@224")])  # fmt: skip
    parser.add_argument("--repeats", type=int, default=10, help="samples per kind per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--out", type=Path, default=RESULTS / "ttfa_pi05.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for width, expert, depth, image in args.shapes:
        label = f"{width}/{expert}x{depth}@{image}"
        t0 = time.perf_counter()
        policy = wrap(tiny.tiny_pi05(width=width, expert_width=expert, depth=depth, image_size=image, chunk_size=50,
                                     action_dim=7, tokenizer_max_length=48))  # fmt: skip
        built = time.perf_counter() - t0
        row = {"shape": label, **bench_policy(policy, args.repeats, args.warmup, args.rounds)}
        row["build_seconds"] = built
        rows.append(row)
        print(
            f"{label:<18} {row['params'] / 1e6:>7.0f}M  t_VLM {row['t_vlm'] * 1e3:8.1f} ms  "
            f"t_AE {row['t_ae'] * 1e3:7.1f} ms  "
            f"TTFA HAS {row['ttfa_has'] * 1e3:8.1f} ms  constant {row['ttfa_constant'] * 1e3:8.1f} ms  "
            f"measured {row['measured']:.2f}x  ideal {row['ideal']:.2f}x  efficiency {row['efficiency'] * 100:.0f}%",
            flush=True,
        )
        del policy
    machine = _machine.machine(torch=torch.__version__, threads=1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"machine": machine, "rows": rows}, indent=1) + "\n")
    print(f"wrote {args.out}")
    version = torch.__version__.split("+")[0]
    title = f"LeRobot pi05 under FASTER: time to first action, CPU, 1 thread (torch {version})"
    plot(rows, args.out.with_suffix(".png"), label="shape", title=title, log=True)


if __name__ == "__main__":
    main()
