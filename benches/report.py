"""One benchmark report: every speed figure of docs/benchmarks.md, each measured side by side in one run
and given as a ratio (issue 7).

    make bench          # cargo bench (criterion) first, then this report
    .venv/bin/python benches/report.py [--quick]

Sections (``benches/results/report.md`` and ``report.png``; the JSON beside them):

1. the sampler's bookkeeping per Euler step, Rust through the bindings vs the numpy reference
   (``bench_bookkeeping.py``);
2. the bookkeeping's share of a real sampling step: the Rust per-step cost at the shipped
   policy's shape (its H and D: 30 and 8) against one expert step of each preset (t_AE, measured in
   the same run);
3. TTFA, HAS vs constant, per preset, against the ideal ratio (``bench_ttfa.py``); each row also
   keeps the preset's architecture and backbone / expert parameter counts, so that this section's
   t_VLM and t_AE give docs/policy.md's presets table too (``docs/build_readme.py``);
4. per-action websocket delivery, p50 / p99 against the control period, one robot client and
   8 clients under load (``bench_server.measure``, ``server.json``'s layout: docs/serving.md's
   "Delivery latency and load" table is this section);
5. action-buffer throughput across two threads: Python (``bench_bookkeeping.py``) and the
   criterion median of ``cargo bench`` (read from ``target/criterion`` when it exists);
6. training steps per second, default preset, batch 32, one torch thread, the real trainer.

Timing on a shared 2-core VM jitters by 10-30% between runs: each figure is a median after
warm-up, and ratios are taken between numbers measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from faster import _machine  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benches" / "results"


def bookkeeping() -> dict:
    import bench_bookkeeping as bb

    rows = [
        {"H": h, "D": d, "numpy_step_us": n * 1e6, "rust_step_us": r * 1e6, "speedup": n / r}
        for h, d, n, r, _, _ in bb.bookkeeping_rows()
    ]
    return {"rows": rows}


def bookkeeping_share(quick: bool) -> dict:
    import bench_bookkeeping as bb
    import faster
    from faster.policy import load_policy
    from faster.policy.config import preset_names
    from faster.policy.timing import measure_model_timing

    shipped = load_policy("reaction")
    h, d = shipped.config.horizon, shipped.config.action_dim
    sched = shipped.schedule("has")
    rng = np.random.default_rng(0)
    x = rng.standard_normal((h, d)).astype(np.float32)
    v = (0.01 * rng.standard_normal((h, d))).astype(np.float32)
    prefix = x[:2].copy()

    def one_sample():
        run = faster.SamplingRun(sched, delay=2)
        while not run.done:
            run.tau()
            run.step(x, v, prefix)

    per_step = bb.median_time(one_sample, 200) / shipped.config.num_steps
    rows = []
    for name in preset_names():
        t_ae = measure_model_timing(load_policy(preset=name, horizon=h), repeats=10 if quick else 30).t_ae
        rows.append(
            {
                "preset": name,
                "t_ae_ms": t_ae * 1e3,
                "bookkeeping_us": per_step * 1e6,
                "share": per_step / (t_ae + per_step),
            }
        )
    return {"H": h, "D": d, "rows": rows}


def ttfa(quick: bool) -> dict:
    import bench_ttfa as bt
    from faster.policy import load_policy
    from faster.policy.config import preset_names

    rounds, repeats = (2, 10) if quick else (5, 20)
    rows = []
    for name in preset_names():
        row = bt.bench_preset(name, repeats, 10, rounds)
        policy = load_policy(preset=name)  # the model bench_preset timed (its weights do not matter)
        counts = policy.model.num_parameters()
        row.update(
            architecture=policy.config.architecture, backbone_params=counts["backbone"], expert_params=counts["expert"]
        )
        rows.append(row)
    return {"rounds": rounds, "repeats": repeats, "rows": rows}


def delivery(quick: bool) -> dict:
    import bench_server as bs

    return bs.measure(60 if quick else 200, clients=8, duration=10.0 if quick else 30.0)


def delivery_result(r: dict) -> dict:
    """``r["delivery"]``: ``server.json``'s layout (``bench_server.table``'s input)."""
    return r["delivery"]


def buffer(quick: bool) -> dict:
    import bench_bookkeeping as bb

    bb.buffer_rate(20_000)
    py = statistics.median(bb.buffer_rate(50_000 if quick else 100_000) for _ in range(3 if quick else 5))
    crit = {}
    for dim in (7, 32):
        est = ROOT / "target" / "criterion" / "buffer" / "put_take_two_threads" / str(dim) / "new" / "estimates.json"
        if est.is_file():  # one iteration moves 200,000 actions (benches/core.rs)
            ns = json.loads(est.read_text())["median"]["point_estimate"]
            crit[dim] = 200_000 / (ns * 1e-9)
    return {"python_two_threads": py, "rust_two_threads": crit}


def criterion() -> dict:
    """The criterion medians of `cargo bench` (target/criterion), per operation and shape, in us."""
    out: dict[str, dict[str, float]] = {}
    for shape in ("H50_D32", "H16_D7"):
        root = ROOT / "target" / "criterion" / shape
        if not root.is_dir():
            continue
        for est in sorted(root.glob("*/new/estimates.json")):
            op = est.parent.parent.name
            out.setdefault(op, {})[shape] = json.loads(est.read_text())["median"]["point_estimate"] / 1e3
    return out


def training(quick: bool) -> dict:
    from faster.policy.config import TrainConfig
    from faster.training.train import _Trainer

    out = {}
    for preset in ("tiny", "default"):
        cfg = TrainConfig(
            data="synthetic",
            out=str(ROOT / "runs" / "bench-train"),
            preset=preset,
            batch_size=32,
            steps=10_000,
            num_threads=1,
            progress=False,
            synthetic_episodes=16,
            model={"horizon": 24},
            max_delay=10,
            stale_prefix=12,
            prefix_noise=0.3,
        )
        tr = _Trainer(cfg)
        for _ in range(5):
            tr.train_step()
        n = 10 if quick else 30
        t0 = time.perf_counter()
        for _ in range(n):
            tr.train_step()
        out[preset] = n / (time.perf_counter() - t0)
    return out


def markdown(r: dict) -> str:
    """``report.md``: the title, the run's line and :func:`sections`."""
    return f"# Benchmark report\n\n{run_line(r)}\n\n{sections(r)}"


def run_line(r: dict) -> str:
    """The run's line: full or quick, its date, torch, the threads and the CPUs of the machine it ran on."""
    cpu = f"{r['machine']['cpu']}, " if "machine" in r else ""
    return (
        f"`make bench` ({'quick' if r['quick'] else 'full'} run, {r['date']}, torch {r['torch']}, one torch "
        f"thread, {cpu}{r['cpus']} CPUs). Medians after warm-up; ratios between numbers of this run."
    )


def sections(r: dict, level: int = 2) -> str:
    """Sections 0-6 of the report, each a heading of ``level`` and its table, from the result of
    :func:`main` or the ``report.json`` it wrote (docs/benchmarks.md: ``docs/build_readme.py``)."""
    h = "#" * level
    L = []
    if r["criterion"]:
        L += [
            f"{h} 0. The Rust core, criterion medians (`cargo bench -p faster-core`)\n",
            "| operation | H=50, D=32 | H=16, D=7 |",
            "|---|---|---|",
        ]
        for op, v in r["criterion"].items():
            L.append(f"| `{op}` | {v.get('H50_D32', float('nan')):.2f} us | {v.get('H16_D7', float('nan')):.2f} us |")
        L.append("")
    L += [
        f"{h} 1. Bookkeeping per Euler step: Rust (bindings) vs the numpy reference\n",
        "| H | D | numpy / step | Rust / step | ratio |",
        "|---|---|---|---|---|",
    ]
    L += [
        f"| {x['H']} | {x['D']} | {x['numpy_step_us']:.1f} us | {x['rust_step_us']:.2f} us | {x['speedup']:.1f}x |"
        for x in r["bookkeeping"]["rows"]
    ]
    s = r["share"]
    L += [
        f"\n{h} 2. The bookkeeping's share of a sampling step (H = {s['H']}, D = {s['D']}, the shipped shape; "
        "t_AE of each preset at that H)\n",
        "| preset | expert step t_AE | bookkeeping / step | share of the step |",
        "|---|---|---|---|",
    ]
    L += [
        f"| {x['preset']} | {x['t_ae_ms']:.2f} ms | {x['bookkeeping_us']:.2f} us | {x['share']:.2%} |"
        for x in s["rows"]
    ]
    t = r["ttfa"]
    L += [
        f"\n{h} 3. TTFA, HAS vs constant, per preset ({t['rounds']} rounds x {t['repeats']} samples)\n",
        "| preset | t_VLM | t_AE | TTFA HAS | TTFA constant | measured ratio | ideal ratio "
        "| measured / ideal (median of rounds) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    L += [
        f"| {x['preset']} | {x['t_vlm'] * 1e3:.2f} ms | {x['t_ae'] * 1e3:.2f} ms | {x['ttfa_has'] * 1e3:.2f} ms | "
        f"{x['ttfa_constant'] * 1e3:.2f} ms | {x['measured']:.2f}x | {x['ideal']:.2f}x | {x['efficiency']:.1%} |"
        for x in t["rows"]
    ]
    import bench_server as bs

    L += [
        f"\n{h} 4. Per-action websocket delivery over loopback (finalized on the server -> in the client)\n",
        bs.table(delivery_result(r)),
    ]
    b = r["buffer"]
    rust = {int(k): v for k, v in b["rust_two_threads"].items()}  # JSON keys are strings
    L += [
        f"\n{h} 5. Action buffer, put + take across two threads\n",
        "| side | D = 7 | D = 32 |",
        "|---|---|---|",
        f"| Python threads (bindings) | {b['python_two_threads'] / 1e6:.2f} M actions/s | |",
    ]
    if rust:
        L.append(
            f"| Rust threads (criterion median) | {rust.get(7, float('nan')) / 1e6:.1f} M/s | "
            f"{rust.get(32, float('nan')) / 1e6:.1f} M/s |"
        )
    L.append(
        f"\nPython / Rust (D = 7): {b['python_two_threads'] / rust[7]:.3f}"
        if 7 in rust
        else "\n(no criterion results: run `cargo bench` first)"
    )
    tr = r["training"]
    L += [
        f"\n{h} 6. Training (the real trainer, batch 32, H = 24, prefixes on, one torch thread)\n",
        "| preset | steps / s | s / step |",
        "|---|---|---|",
    ]
    L += [f"| {k} | {v:.2f} | {1 / v:.3f} |" for k, v in tr.items()]
    L.append(f"\ntiny / default: {tr['tiny'] / tr['default']:.1f}x")
    return "\n".join(L) + "\n"


def plot(r: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(12, 7.5))
    ax = axes[0, 0]
    rows = r["ttfa"]["rows"]
    xs = np.arange(len(rows))
    ax.bar(xs - 0.2, [x["measured"] for x in rows], 0.4, label="measured")
    ax.bar(xs + 0.2, [x["ideal"] for x in rows], 0.4, label="ideal (t_VLM + N t_AE) / (t_VLM + t_AE)")
    ax.set_xticks(xs, [x["preset"] for x in rows])
    ax.set_ylabel("TTFA constant / TTFA HAS")
    ax.set_title("TTFA ratio per preset")
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    bk = r["bookkeeping"]["rows"]
    ax.bar([f"H{x['H']} D{x['D']}" for x in bk], [x["speedup"] for x in bk], color="#55a868")
    ax.set_ylabel("numpy / Rust, per Euler step")
    ax.set_title("bookkeeping: Rust vs numpy reference")
    import bench_server as bs

    ax = axes[1, 0]
    bs.histogram(ax, delivery_result(r))
    ax.set_title("websocket delivery, one robot client")
    ax = axes[1, 1]
    sh = r["share"]["rows"]
    ax.bar([x["preset"] for x in sh], [100 * x["share"] for x in sh], color="#8172b2")
    ax.set_ylabel("bookkeeping, % of an Euler step")
    ax.set_title("bookkeeping share of a sampling step")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer repeats and a 10 s load test (about 2 minutes)")
    p.add_argument("--out", default=str(RESULTS / "report.md"))
    args = p.parse_args(argv)
    import torch  # here, so that docs/build_readme.py reads the report without it

    torch.set_num_threads(1)
    from tqdm import tqdm

    steps = [
        ("criterion", criterion),
        ("bookkeeping", lambda: bookkeeping()),
        ("share", lambda: bookkeeping_share(args.quick)),
        ("ttfa", lambda: ttfa(args.quick)),
        ("delivery", lambda: delivery(args.quick)),
        ("buffer", lambda: buffer(args.quick)),
        ("training", lambda: training(args.quick)),
    ]
    result = {
        "quick": args.quick,
        "date": time.strftime("%Y-%m-%d"),
        "torch": torch.__version__,
        "cpus": os.cpu_count(),
        "machine": _machine.machine(),
    }
    for name, fn in tqdm(steps, desc="bench report"):
        result[name] = fn()
    md = markdown(result)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(md)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2, default=float))
    plot(result, out.with_suffix(".png"))
    print(md)
    print(f"wrote {out}, {out.with_suffix('.json')} and {out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
