"""Time to first action (TTFA): HAS vs the constant schedule for each preset, on this machine.

    .venv/bin/python benches/bench_ttfa.py [--repeats 40] [--presets tiny default ...]   (or: make bench)

For each preset (untrained weights: cost does not depend on them) it measures, with one torch
thread, after warm-up, in alternating blocks so drift hits all alike:

- t_VLM (one backbone pass) and t_AE (one expert step), batch 1 (faster.policy.timing), in every round;
- TTFA of ``policy.stream(obs)`` under HAS and under the constant schedule (report.ttfa: from
  the start of the backbone pass to the first final action in hand).

Ideal ratio = (t_VLM + N t_AE) / (t_VLM + t_AE) (Section 3.3); measured = median TTFA(constant) /
median TTFA(HAS); efficiency = measured / ideal per round, median over rounds (target >= 90%:
the sampler adds almost nothing to the model's own cost). Prints a table and writes
benches/results/ttfa.png.
"""

from __future__ import annotations

import argparse
import os
import statistics
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from faster.policy import load_policy  # noqa: E402
from faster.policy.config import preset_names  # noqa: E402
from faster.policy.timing import ideal_ttfa_ratio, measure_model_timing  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
# HAS and constant runs alternate in blocks: drift hits both alike, and each run finds the caches
# as a run of its own kind left them (right after ten expert steps the backbone's weights are
# out of cache, a model-cost effect that t_VLM, measured back to back, does not include).
BLOCK = 5


def ttfa(policy, obs, schedule: str, noise) -> float:
    stream = policy.stream(obs, schedule=schedule, noise=noise)
    next(stream)
    return stream.report.ttfa


def bench_preset(name: str, repeats: int, warmup: int, rounds: int) -> dict:
    policy = load_policy(preset=name)
    return {"preset": name, **bench_policy(policy, repeats, warmup, rounds)}


def bench_policy(policy, repeats: int, warmup: int, rounds: int) -> dict:
    """TTFA under HAS and the constant schedule and the model's t_VLM, t_AE, in rounds (see the
    module), for any faster policy (this project's presets, a wrapped LeRobot policy)."""
    cfg = policy.config
    obs = policy.example_observation()
    noise = torch.randn(cfg.horizon, policy.model_action_dim, generator=torch.Generator().manual_seed(0))
    for _ in range(warmup):
        ttfa(policy, obs, "has", noise)
        ttfa(policy, obs, "constant", noise)
    per_round = []
    has_all, const_all, vlm_all, ae_all = [], [], [], []
    for _ in range(rounds):  # each round measures everything, so a noisy spell hits one round whole
        timing = measure_model_timing(policy, repeats=repeats, warmup=2)
        has, const = [], []
        for _ in range(max(1, repeats // BLOCK)):
            has += [ttfa(policy, obs, "has", noise) for _ in range(BLOCK)]
            const += [ttfa(policy, obs, "constant", noise) for _ in range(BLOCK)]
        t_has, t_const = statistics.median(has), statistics.median(const)
        ideal = ideal_ttfa_ratio(timing.t_vlm, timing.t_ae, cfg.num_steps)
        per_round.append((t_const / t_has) / ideal)
        has_all.append(t_has), const_all.append(t_const), vlm_all.append(timing.t_vlm), ae_all.append(timing.t_ae)
    med = statistics.median
    t_vlm, t_ae, t_has, t_const = med(vlm_all), med(ae_all), med(has_all), med(const_all)
    return {
        "t_vlm": t_vlm,
        "t_ae": t_ae,
        "ttfa_has": t_has,
        "ttfa_constant": t_const,
        "ideal": ideal_ttfa_ratio(t_vlm, t_ae, cfg.num_steps),
        "measured": t_const / t_has,
        "efficiency": med(per_round),
        "efficiency_range": (min(per_round), max(per_round)),
        "params": sum(p.numel() for p in policy.model.parameters()),
    }


def plot(rows: list[dict], path: Path, label: str = "preset", title: str | None = None, log: bool = False) -> None:
    """Bars of TTFA, constant schedule beside HAS, per row (labelled by ``row[label]``), with the
    measured and ideal ratios; ``log``: a log scale (for rows of very different sizes)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("(matplotlib not installed: no plot)")
        return
    fig, ax = plt.subplots(figsize=(7.5 if log else 7, 3.8 if log else 3.6))
    xs = range(len(rows))
    w = 0.38
    ax.bar([x - w / 2 for x in xs], [r["ttfa_constant"] * 1e3 for r in rows], w, label="constant schedule")
    ax.bar([x + w / 2 for x in xs], [r["ttfa_has"] * 1e3 for r in rows], w, label="HAS (FASTER)")
    for x, r in zip(xs, rows):
        ax.text(
            x,
            r["ttfa_constant"] * 1e3,
            f"{r['measured']:.2f}x\n(ideal {r['ideal']:.2f}x)",
            ha="center",
            va="bottom",
            fontsize=8,
        )
    ax.set_xticks(list(xs), [r[label] for r in rows])
    if log:
        ax.set_yscale("log")
    ax.set_ylabel("TTFA, ms (median" + (", log scale)" if log else ")"))
    version = torch.__version__.split("+")[0]
    ax.set_title(title or f"Time to first action, CPU, 1 torch thread (torch {version})", fontsize=9 if title else None)
    ax.legend()
    ax.margins(y=0.3 if log else 0.25)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", nargs="*", default=preset_names())
    parser.add_argument("--repeats", type=int, default=20, help="samples per kind per round")
    parser.add_argument("--rounds", type=int, default=5, help="rounds; efficiency is the median over rounds")
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--plot", type=Path, default=RESULTS / "ttfa.png")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = [bench_preset(n, args.repeats, args.warmup, args.rounds) for n in args.presets]
    print(
        f"TTFA, HAS vs constant (N = 10), torch {torch.__version__}, 1 thread, batch 1, "
        f"{args.rounds} rounds x {args.repeats} samples; efficiency = median over rounds (min-max)"
    )
    print(
        f"{'preset':<10} {'params':>10} {'t_VLM ms':>9} {'t_AE ms':>8} {'TTFA HAS':>9} {'TTFA const':>10} "
        f"{'measured':>9} {'ideal':>6} {'efficiency':>10} {'(min-max)':>13}"
    )
    for r in rows:
        print(
            f"{r['preset']:<10} {r['params']:>10,} {r['t_vlm'] * 1e3:>9.2f} {r['t_ae'] * 1e3:>8.2f} "
            f"{r['ttfa_has'] * 1e3:>9.2f} {r['ttfa_constant'] * 1e3:>10.2f} {r['measured']:>8.2f}x "
            f"{r['ideal']:>5.2f}x {r['efficiency'] * 100:>9.1f}% "
            f"({r['efficiency_range'][0] * 100:.0f}-{r['efficiency_range'][1] * 100:.0f}%)"
        )
    worst = min(r["efficiency"] for r in rows)
    print(
        f"target: efficiency >= 90% for every preset -> {'met' if worst >= 0.9 else 'NOT met'} "
        f"(worst {worst * 100:.1f}%)"
    )
    plot(rows, args.plot)


if __name__ == "__main__":
    main()
