"""Per-action delivery of this checkout against an earlier revision, side by side (issue 17).

    .venv/bin/python benches/ab_delivery.py --base REV [--repeats 4] [--requests 100] [--duration 8]

This VM's speed drifts by 2x within an hour, so a delivery table from one day cannot be held
against another day's. This runs both trees in the same minutes instead: ``REV`` is checked out in
a temporary git worktree (its Python code; the native module is this checkout's, so ``REV`` must
not differ in ``rust/``), and each repeat measures one tree, then the other, the order alternating
from one repeat to the next. A measurement is :mod:`bench_server`'s, in both of its placements
(where the OS puts the processes, then the server on the last CPU and the clients on the others),
each tree with its own server and its own ``bench_server``: the one robot (``--requests`` requests
at 30 Hz, d = 2, s = 4) and the 8-client load test (``--duration`` s), p50 / p99 per action,
finalized on the server to in the client.

Each tree's server stamps the moment an action was final its own way, so a tree that stamps
later (as before stop 27, when the frame was built) reads faster than it was.

Prints both trees' medians over the repeats and the median of the paired ratios (this checkout
over ``REV``), and writes benches/results/ab_delivery.json. ``REV`` needs
``bench_server.placements`` (1e5a3d0 or later).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benches" / "results"
KEYS = ("robot_p50_ms", "robot_p99_ms", "load_p50_ms", "load_p99_ms")
PINNED = tuple(f"pinned_{k}" for k in KEYS)


def child(tree: str, requests: int, duration: float) -> dict:
    """One measurement of ``tree`` (run with ``PYTHONPATH=tree/python``)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sys.path.insert(0, str(Path(tree) / "benches"))
    import faster
    from bench_server import _cpu_list, one_robot, placements
    from faster.policy import load_policy
    from faster.runtime.affinity import pinned
    from faster.serving.loadtest import load_test
    from faster.studies.demo import ServerProcess

    if not Path(faster.__file__).resolve().is_relative_to(Path(tree).resolve()):
        raise RuntimeError(f"imported faster from {faster.__file__}, not from {tree}")
    policy = load_policy("reaction")
    out = {}
    for placement in placements().values():  # where the OS puts them, then pinned apart
        cpus = None if placement is None else _cpu_list(placement["server_cpus"])
        here = contextlib.nullcontext() if placement is None else pinned(placement["client_cpus"])
        with ServerProcess("reaction", cpus=cpus) as server, here:
            robot = one_robot(server.uri, policy, requests)
            load = load_test(server.uri, policy, clients=8, duration=duration)
        prefix = "" if placement is None else "pinned_"
        out[prefix + "robot_p50_ms"], out[prefix + "robot_p99_ms"] = robot["p50_ms"], robot["p99_ms"]
        out[prefix + "load_p50_ms"], out[prefix + "load_p99_ms"] = load["latency_p50_ms"], load["latency_p99_ms"]
    return out


def measure(tree: Path, requests: int, duration: float) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree / "python")}
    cmd = [sys.executable, __file__, "--child", str(tree), "--requests", str(requests), "--duration", str(duration)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"the measurement of {tree} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _worktree(rev: str, into: Path) -> Path:
    tree = into / "base"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(tree), rev], check=True)
    for lib in (ROOT / "python" / "faster").glob("_core*"):  # the native module: this checkout's
        if lib.suffix in (".so", ".pyd"):
            shutil.copy2(lib, tree / "python" / "faster" / lib.name)
    return tree


def summary(runs: list[dict]) -> dict:
    """Each tree's median over the repeats, and the median of the paired ratios (head / base)."""
    import numpy as np

    keys = [k for k in (*KEYS, *PINNED) if k in runs[0]["base"]]
    return {
        "base": {k: float(np.median([r["base"][k] for r in runs])) for k in keys},
        "head": {k: float(np.median([r["head"][k] for r in runs])) for k in keys},
        "ratio": {k: float(np.median([r["head"][k] / r["base"][k] for r in runs])) for k in keys},
    }


def table(result: dict) -> str:
    s = result["summary"]
    base = result.get("base_label") or result["base_rev"]
    head = result.get("head_label") or f"{result['head_rev']} (this checkout)"
    rows = [
        "| placement | tree | 1 robot p50 | 1 robot p99 | 8 clients p50 | 8 clients p99 |",
        "|---|---|---|---|---|---|",
    ]
    for placement, keys in (("shared", KEYS), ("pinned", PINNED)):
        if keys[0] not in s["base"]:
            continue
        for label, name in ((base, "base"), (head, "head")):
            rows.append(f"| {placement} | {label} | " + " | ".join(f"{s[name][k]:.2f} ms" for k in keys) + " |")
        rows.append(
            f"| {placement} | ratio, paired median | " + " | ".join(f"{s['ratio'][k]:.2f}x" for k in keys) + " |"
        )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--base", help="the earlier revision (git rev)")
    p.add_argument("--base-label", help="what the docs call the earlier tree (what it lacks), in words")
    p.add_argument("--head-label", help="what the docs call this checkout, in words")
    p.add_argument("--repeats", type=int, default=4)
    p.add_argument("--requests", type=int, default=100)
    p.add_argument("--duration", type=float, default=8.0)
    p.add_argument("--out", default=str(RESULTS / "ab_delivery.json"))
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child, args.requests, args.duration)))
        return 0
    if not args.base:
        p.error("--base REV is required")
    from tqdm import tqdm

    def rev(r: str) -> str:
        return subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", r], capture_output=True, text=True, check=True
        ).stdout.strip()

    head = rev("HEAD") + ("+" if subprocess.run(["git", "-C", str(ROOT), "diff", "--quiet", "HEAD"]).returncode else "")
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        base = _worktree(args.base, Path(tmp))
        try:
            for k in tqdm(range(args.repeats), desc="side by side"):
                order = [("base", base), ("head", ROOT)] if k % 2 == 0 else [("head", ROOT), ("base", base)]
                runs.append({name: measure(tree, args.requests, args.duration) for name, tree in order})
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], check=False)
    result = {"base_rev": rev(args.base), "head_rev": head, "runs": runs, "summary": summary(runs)}
    from faster._machine import machine

    result.update(base_label=args.base_label, head_label=args.head_label, machine=machine())
    result.update(repeats=args.repeats, requests=args.requests, duration_s=args.duration)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(table(result))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
