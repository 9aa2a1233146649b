"""The deadline mode in the study's six cells, paired with FASTER and the best baseline.

    .venv/bin/python benches/eval_latency.py --modes deadline --out benches/results/deadline \\
        --horizons benches/results/deadline/horizons.json --episodes 100 --jobs 2
    .venv/bin/python benches/deadline_study.py

The first command runs ``deadline`` (the shipped FASTER policy, FASTER's d and s: the study's
tuned s where FASTER has one, ``horizons.json``) on the study's seeds (100 from 1000) in each cell,
on the virtual clock. This script pairs each of its episodes with the same seed's episode of FASTER
and of the best baseline in the study's own cell file (``benches/results/eval_latency/``; the best
baseline: the highest mean score among the paper's baselines, sync, async, RTC and
Training-time RTC). It prints, per cell, the scores, the paired differences with their 95%
bootstrap CIs, the behavioural reaction times and the issue's targets, and writes
``benches/results/deadline/summary.json`` (``as_is``).

With the fine-tuned pair of ``make deadline-study`` (``trained/``: the deadline-trained policy in
the deadline mode; ``control/``: the policy fine-tuned the same way without the deadline patterns,
in FASTER's mode) it does the same for them (``trained``): the deadline-trained policy paired with
the control, the study's best baseline beside.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "benches" / "results" / "eval_latency"
OURS = ROOT / "benches" / "results" / "deadline"
CELLS = ("reaction-pi05-4090", "reaction-pi05-4060", "reaction-xvla-4090", "reaction-xvla-4060")
CELLS = (*CELLS, "pick-pi05-4090", "pick-pi05-4060")
BASELINES = ("sync", "async", "rtc", "ttrtc")


def _by_seed(mode: dict) -> dict[int, dict]:
    return {int(e["seed"]): e for e in mode["episodes"]}


def _mean_ms(values) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.mean(v)) * 1e3 if v else None


def _mode(folder: Path, name: str, mode: str) -> dict:
    return json.loads((folder / "eval_latency" / f"{name}.json").read_text())["modes"][mode]


def cell(name: str, ours_dir: Path = OURS, faster_dir: Path | None = None) -> dict:
    """One cell's comparison (see the module): the deadline mode of ``ours_dir`` against FASTER
    (the study's, or ``faster_dir``'s) and the study's best baseline."""
    from faster.sim.rollout import paired_bootstrap_ci

    study = json.loads((STUDY / f"{name}.json").read_text())["modes"]
    ours = _mode(ours_dir, name, "deadline")
    fast = study["faster"] if faster_dir is None else _mode(faster_dir, name, "faster")
    best = max((m for m in BASELINES if m in study), key=lambda m: study[m]["score_mean"])
    dl = _by_seed(ours)
    out = {"cell": name, "best_baseline": best, "d": ours["d"], "s": ours["s"], "modes": {}, "paired": {}}
    for key, mode in (("deadline", ours), ("faster", fast), (best, study[best]), ("async", study["async"])):
        rows = _by_seed(mode)
        seeds = sorted(set(rows) & set(dl))
        out["modes"][key] = {
            "score": mode["score_mean"],
            "ci": mode["score_ci"],
            "d": mode["d"],
            "s": mode["s"],
            "stall_fraction": mode["stall_fraction"],
            "reaction_behaviour_ms": _mean_ms(rows[k].get("reaction_behaviour") for k in seeds),
            "responded": mode.get("responded_fraction"),
        }
        if key != "deadline":
            diff = paired_bootstrap_ci([dl[k]["score"] for k in seeds], [rows[k]["score"] for k in seeds])
            out["paired"][key] = {"mean": diff[0], "ci": [diff[1], diff[2]], "episodes": len(seeds)}
    return out


def targets(c: dict) -> list[tuple[str, bool | None]]:
    """The issue's targets for a cell: (what, holds)."""
    m, p = c["modes"], c["paired"]
    if c["cell"] == "pick-pi05-4060":
        best = c["best_baseline"]
        return [
            (f"within 0.03 of the best baseline ({best})", m["deadline"]["score"] >= m[best]["score"] - 0.03),
            ("above FASTER, paired CI above 0", p["faster"]["ci"][0] > 0),
        ]
    if c["cell"].startswith("reaction"):
        rd, rf = m["deadline"]["reaction_behaviour_ms"], m["faster"]["reaction_behaviour_ms"]
        return [
            ("score >= FASTER - 0.02", m["deadline"]["score"] >= m["faster"]["score"] - 0.02),
            ("behavioural reaction <= FASTER + 10 ms", None if rd is None or rf is None else rd <= rf + 10),
        ]
    return []


def _fmt_ci(d: dict) -> str:
    return f"{d['mean']:+.3f} [{d['ci'][0]:+.2f}, {d['ci'][1]:+.2f}]"


def table(summary: list[dict]) -> str:
    """The comparison's table (docs/deadline.md renders it)."""
    lines = [
        "| cell | d, s | deadline | FASTER | best baseline | deadline - FASTER (paired) "
        "| deadline - best (paired) | deadline - async (paired) | behavioural reaction: deadline / FASTER | targets |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in summary:
        m, p, best = c["modes"], c["paired"], c["best_baseline"]
        rd, rf = m["deadline"]["reaction_behaviour_ms"], m["faster"]["reaction_behaviour_ms"]
        react = "-" if rd is None else f"{rd:.0f} / {rf:.0f} ms"
        held = "; ".join(f"{what}: {'holds' if ok else 'MISSED' if ok is not None else '-'}" for what, ok in targets(c))
        lines.append(
            f"| {c['cell']} | {c['d']}, {c['s']} | {m['deadline']['score']:.3f} | {m['faster']['score']:.3f} "
            f"| {best} {m[best]['score']:.3f} | {_fmt_ci(p['faster'])} | {_fmt_ci(p[best])} | {_fmt_ci(p['async'])} "
            f"| {react} | {held or '-'} |"
        )
    return "\n".join(lines)


CROSSED = "pick-pi05-4060"  # the cell the pick target names
# (policy, mode) -> the folder of its cell file: the shipped policy (the study's cell, and
# deadline/), the fine-tuned control and the deadline-trained one, each in both modes
RUNS = {
    ("shipped", "faster"): STUDY.parent,
    ("shipped", "deadline"): OURS,
    ("control", "faster"): OURS / "control",
    ("control", "deadline"): OURS / "control-deadline",
    ("deadline-trained", "faster"): OURS / "trained-faster",
    ("deadline-trained", "deadline"): OURS / "trained",
}


def crossed() -> dict | None:
    """Pick under pi0.5/4060: each policy in FASTER's mode and in the deadline mode, and the
    deadline mode's paired gain on each (None until every run is there)."""
    from faster.sim.rollout import paired_bootstrap_ci

    files = {k: f / "eval_latency" / f"{CROSSED}.json" for k, f in RUNS.items()}
    if not all(f.exists() for f in files.values()):
        return None
    rows = {k: _by_seed(json.loads(f.read_text())["modes"][k[1]]) for k, f in files.items()}
    out = {}
    for policy in ("shipped", "control", "deadline-trained"):
        a, b = rows[(policy, "deadline")], rows[(policy, "faster")]
        seeds = sorted(set(a) & set(b))
        gain = paired_bootstrap_ci([a[k]["score"] for k in seeds], [b[k]["score"] for k in seeds])
        out[policy] = {
            "faster": float(np.mean([b[k]["score"] for k in seeds])),
            "deadline": float(np.mean([a[k]["score"] for k in seeds])),
            "gain": {"mean": gain[0], "ci": [gain[1], gain[2]]},
            "episodes": len(seeds),
        }
    return out


def crossed_table(c: dict) -> str:
    """:func:`crossed`'s table (docs/deadline.md renders it)."""
    lines = ["| policy | FASTER's mode | deadline mode | deadline - FASTER (paired) |", "|---|---|---|---|"]
    for policy, r in c.items():
        lines.append(f"| {policy} | {r['faster']:.3f} | {r['deadline']:.3f} | {_fmt_ci(r['gain'])} |")
    return "\n".join(lines)


def summarize() -> dict:
    """Both comparisons (see the module), for the cells whose files are there."""

    def have(folder: Path, name: str) -> bool:
        return (folder / "eval_latency" / f"{name}.json").exists()

    trained, control = OURS / "trained", OURS / "control"
    return {
        "as_is": [cell(name) for name in CELLS if have(OURS, name)],
        "trained": [cell(n, trained, control) for n in CELLS if have(trained, n) and have(control, n)],
        "crossed": crossed(),
    }


def main() -> int:
    summary = summarize()
    (OURS / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print("The shipped FASTER policy, in the deadline mode and in FASTER's:")
    print(table(summary["as_is"]))
    if summary["trained"]:
        print("\nFine-tuned with the deadline patterns (deadline mode) against fine-tuned without (FASTER's mode):")
        print(table(summary["trained"]))
    if summary["crossed"]:
        print(f"\n{CROSSED}, each policy in both modes:")
        print(crossed_table(summary["crossed"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
