"""Renders the README's results tables from their results files (benches/results/*.json).

    python docs/build_readme.py        # rewrites the generated tables of README.md in place

The convention: a generated table sits between two HTML comments on lines of their own,

    <!-- table: benches/results/eval_sync.json -->
    | task | agent | ... |
    <!-- /table -->

The key after ``table:`` names the results file(s) the table is rendered from (a ``*`` for
several files, ``#part`` where one file gives several tables) and is a key of :data:`TABLES`.
:func:`build` renders every region from the files on disk and leaves the rest of the README as it
is; a region with an unknown key, or a key of :data:`TABLES` with no region, is an error.
``tests/test_docs.py`` fails when README.md differs from what this renders.

A number quoted in prose is rendered the same way, inline: ``<!-- value: KEY -->0.18<!-- /value -->``,
where KEY is a key of :data:`VALUES`, optionally with ``:ARG`` (``train_minutes:6000``: the minutes of
6000 training steps at the measured rate).

The other tables stay hand-written, outside any region: the inputs and the reference (the
results index, the layout, the shipped variants); none holds a measurement. A renderer of
:data:`PENDING` (none now) is written before its results files are committed: its region may be
missing while a file is, and must be there once they all are.

Where a bench script formats the table itself, the README uses that function
(``benches/report.py``: ``sections``, ``benches/ablation.py``: ``markdown_table``,
``benches/bench_server.py``: ``table``); the other tables have the README's own layout here.
One run gives several tables where they show the same measurement: ``make bench``'s
``report.json`` is the Benchmarks section, the presets table (its section 3's t_VLM and t_AE) and
the delivery table (its section 4, ``bench_server.measure``).
"""

from __future__ import annotations

import importlib.util
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
RESULTS = ROOT / "benches" / "results"
REGION = re.compile(r"^<!-- table: (\S+) -->\n(.*?)^<!-- /table -->$", re.MULTILINE | re.DOTALL)
VALUE = re.compile(r"<!-- value: ([^\s:]+)(?::(\S+))? -->(.*?)<!-- /value -->")

PROFILE_LABELS = {
    "pi05-4090": "pi0.5/4090",
    "pi05-4060": "pi0.5/4060",
    "xvla-4090": "X-VLA/4090",
    "xvla-4060": "X-VLA/4060",
}
TASKS = ("reaction", "pick")
AGENTS = ("expert", "faster", "rtc-train", "plain")
# an agent's label in the synchronous table: the first time it appears, then the short one
AGENT_LABELS = {
    "expert": ("scripted expert", "scripted expert"),
    "faster": ("`faster` (p = 0.5, prefixes)", "`faster`"),
    "rtc-train": ("`rtc-train` (p = 0, prefixes)", "`rtc-train`"),
    "plain": ("`plain` (p = 0, no prefix)", "`plain`"),
}
SAMPLING = {"has": "HAS", "constant": "constant", None: ""}
# the study's cells (task, profile), in the README's order
# issue 14's study of the shipped policies (benches/eval_latency.py's CELLS, in its order)
STUDY_CELLS = (
    *(("reaction", p) for p in ("pi05-4090", "pi05-4060", "xvla-4090", "xvla-4060")),
    *(("pick", p) for p in ("pi05-4090", "pi05-4060")),
)
FINETUNE_CELLS = (("reaction", "xvla-4060"), ("reaction", "pi05-4060"))
RUN_CELLS = tuple((t, p) for t in TASKS for p in ("pi05-4090", "pi05-4060", "xvla-4090", "xvla-4060"))
REMEDY_LABELS = {
    "stale-noise": "fine-tuned from the base, stale + noisy prefixes (r0)",
    "dagger": "+ one round of aggregation and 1000 more steps (runs/ft)",
    "scratch": "the same recipe from scratch, same 2000 steps",
    "exact": "exact demonstration prefixes (the paper's recipe)",
    "dropout": "r0 + prefix dropout 0.3",
    "perception": "perception-lagged expert prefixes, no noise",
    "perception-noise": "r0 with perception-lagged expert prefixes in place of the lagged demonstration",
}
PILOT_POLICIES = ("reaction_faster", "reaction_plain", "pick_plain")
PILOT_DEVIATION = ("reaction_faster", "pick_plain")
PILOT_INDICES = (0, 2, 5, 8, 12, 16, 20, 23)
PILOT_STEPS = (1, 5)
# the presets table: each preset's label and the README's wording of its architecture
PRESET_LABELS = {
    "tiny": "`tiny` (tests, CI)",
    "default": "`default`",
    "vlm-heavy": "`vlm-heavy` (pi0.5-like)",
    "ae-heavy": "`ae-heavy` (X-VLA-like)",
}
ARCHITECTURES = {
    "tiny": "cached",
    "default": "cached",
    "vlm-heavy": "cached, expert on every 5th layer",
    "ae-heavy": "joint: no cache, full attention each step",
}
OPENLOOP_INDICES = (0, 1, 2, 3, 5, 8, 12, 16, 20, 24, 29)


def _load(path: str):
    return json.loads((RESULTS / path).read_text())


def _bench(name: str):
    """A script of benches/ as a module (they are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(f"benches_{name}", ROOT / "benches" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _row(*cells) -> str:
    """A markdown table row; an empty cell is ``| |``."""
    return "|" + "|".join(f" {c} " if str(c) else " " for c in cells) + "|"


def _head(*cells) -> list[str]:
    return [_row(*cells), "|---" * len(cells) + "|"]


def _score(x: float) -> str:
    """A score: two decimals, three where two would round it (0.985)."""
    return f"{x:.2f}" if abs(x - round(x, 2)) < 1e-9 else f"{x:.3f}"


def _ci(lo: float, hi: float, spec: str = ".2f") -> str:
    return f"[{lo:{spec}}, {hi:{spec}}]"


def _stalls(x: float) -> str:
    return "0" if x == 0 else f"{x:.2f}"


def _diff(v: list[float], bold: bool) -> str:
    """FASTER minus a baseline, ``[mean, lo, hi]``: bold when asked and the CI is above 0."""
    text = f"{v[0]:+.2f} [{v[1]:+.2f}, {v[2]:+.2f}]"
    return f"**{text}**" if bold and v[1] > 0 else text


def _behaviour(ms: dict, modes=("faster", "async", "ttrtc")) -> str:
    """Behavioural reaction times, ``a / b / c``, FASTER's bold when it is the earliest."""
    parts = [f"{ms[m]:.0f}" for m in modes]
    if all(ms[modes[0]] < ms[m] for m in modes[1:]):
        parts[0] = f"**{parts[0]}**"
    return " / ".join(parts)


def _cell_label(task: str, profile: str) -> str:
    return f"{task}, {PROFILE_LABELS[profile]}"


def _summary(path: str) -> dict:
    """An ``eval_latency.json`` summary (benches/eval_latency.py), keyed by (task, profile)."""
    return {(c["task"], c["profile"]): c for c in _load(path)}


def eval_sync() -> str:
    """The shipped policies, synchronous, no latency (``benches/eval_sync.py``)."""
    rows = sorted(_load("eval_sync.json")["rows"], key=lambda r: (TASKS.index(r["task"]), AGENTS.index(r["agent"])))
    seen, lines = set(), _head("task", "agent", "sampling", "score", "95% CI")
    for r in rows:
        label = AGENT_LABELS[r["agent"]][r["agent"] in seen]
        seen.add(r["agent"])
        lines.append(
            _row(r["task"], label, SAMPLING[r["schedule"]], f"{r['score_mean']:.3f}", _ci(*r["score_ci"], ".3f"))
        )
    return "\n".join(lines)


def study() -> str:
    """The closed-loop study, per cell and mode (``benches/eval_latency.py``'s cell files)."""
    lines = _head("cell", "mode", "d", "s", "TTFA ms", "reaction ms (model)", "stalls", "score")
    for task, profile in STUDY_CELLS:
        cell = _load(f"eval_latency/{task}-{profile}.json")
        for j, (mode, r) in enumerate(cell["modes"].items()):
            react = (
                ""
                if r["reaction_mean_ms"] is None
                else f"{r['reaction_mean_ms']:.1f} ({r['expected_reaction_ms']:.1f})"
            )
            score = f"{_score(r['score_mean'])} {_ci(*r['score_ci'])}"
            if mode == "faster":
                mode, score = f"**{mode}**", f"**{score}**"
            lines.append(
                _row(
                    _cell_label(task, profile) if j == 0 else "",
                    mode,
                    r["d"],
                    r["s"],
                    f"{r['ttfa_ms']:.1f}",
                    react,
                    _stalls(r["stall_fraction"]),
                    score,
                )
            )
    return "\n".join(lines)


def factors() -> str:
    """Async over FASTER, ours and the paper's (the summary ``eval_latency.json``)."""
    cells = _summary("eval_latency.json")
    lines = _head("cell", "TTFA factor (paper)", "E[t_react] factor: measured / our model (paper)")
    for task, profile in STUDY_CELLS:
        f = cells[task, profile].get("factors")
        if f:
            ours, paper = f["ours"], f["paper"]
            lines.append(
                _row(
                    PROFILE_LABELS[profile],
                    f"{ours['ttfa']:.2f} ({paper['ttfa']:.2f})",
                    f"{ours['reaction']:.2f} / {ours['reaction_model']:.2f} ({paper['reaction']:.2f})",
                )
            )
    return "\n".join(lines)


def finetune() -> str:
    """runs/ft in closed loop: FASTER minus each baseline (``finetune/eval_latency.json``)."""
    cells = _summary("recipe/ft/eval_latency.json")
    lines = _head(
        "cell",
        "FASTER",
        "minus async",
        "minus ttrtc",
        "minus rtc",
        "minus sync",
        "behavioural reaction ms: faster / async / ttrtc",
    )
    for task, profile in FINETUNE_CELLS:
        c = cells[task, profile]
        # bold: issue 14's targets (beating async and ttrtc with the CI above 0)
        diffs = [_diff(c["faster_minus"][m], bold=m in ("async", "ttrtc")) for m in ("async", "ttrtc", "rtc", "sync")]
        lines.append(
            _row(
                _cell_label(task, profile),
                f"{c['scores']['faster'][0]:.3f}",
                *diffs,
                _behaviour(c["reaction_behaviour_ms"]),
            )
        )
    return "\n".join(lines)


def presets() -> str:
    """The model presets as ``make bench`` measured them (``report.json``, section 3's rows: t_VLM and
    t_AE, batch 1, one torch thread, the medians of its rounds)."""
    rows = _load("report.json")["ttfa"]["rows"]
    counts = {x["preset"]: {"backbone": x["backbone_params"], "expert": x["expert_params"]} for x in rows}
    lines = _head("preset", "architecture", "backbone params", "expert params", "t_VLM", "t_AE", "t_VLM / t_AE")
    for x in rows:
        name, ratio = x["preset"], x["t_vlm"] / x["t_ae"]
        lines.append(
            _row(
                PRESET_LABELS.get(name, f"`{name}`"),
                ARCHITECTURES.get(name, x.get("architecture", "")),
                f"{counts[name]['backbone']:,}",
                f"{counts[name]['expert']:,}",
                f"{x['t_vlm'] * 1e3:.2f} ms",
                f"{x['t_ae'] * 1e3:.2f} ms",
                f"{ratio:.2f}" if ratio < 1 else f"{ratio:.1f}",
            )
        )
    return "\n".join(lines)


def openloop_table(results: dict[str, dict]) -> str:
    """The open-loop error table from ``faster openloop --json`` results, task -> result
    (:func:`faster.studies.openloop.open_loop_errors`): per task the MAE per action index under HAS
    and the constant schedule, and their ratio; the last column is the mean over all indices."""
    lines = _head("action index", *OPENLOOP_INDICES, "mean")
    for task, r in results.items():
        has, const = r["has"], r["constant"]
        lines.append(_row(f"{task}: HAS", *[f"{has['mae'][i]:.4f}" for i in OPENLOOP_INDICES], f"{has['mean']:.4f}"))
        lines.append(
            _row(f"{task}: constant", *[f"{const['mae'][i]:.4f}" for i in OPENLOOP_INDICES], f"{const['mean']:.4f}")
        )
        ratios = [f"{has['mae'][i] / const['mae'][i]:.2f}" for i in OPENLOOP_INDICES]
        lines.append(_row(f"{task}: HAS / constant", *ratios, f"{has['mean'] / const['mean']:.2f}"))
    return "\n".join(lines)


def openloop() -> str:
    """The open-loop error on the held-out demonstrations, reaction then pick (``faster openloop
    --checkpoint TASK --data data/TASK-heldout --chunks 200 --json benches/results/openloop_TASK.json``)."""
    return openloop_table({task: _load(f"openloop_{task}.json") for task in TASKS})


def prefix_remedies() -> str:
    """What each step buys, on tuning seeds (``benches/prefix_remedies.py``)."""
    report = _load("prefix_remedies_reaction.json")
    cells = _bench("prefix_remedies").cells(report)
    labels = [PROFILE_LABELS[c] for c in cells]
    lines = _head(
        "recipe",
        *[f"{x} score [95% CI]" for x in labels],
        f"behavioural ms ({' / '.join(x.split('/')[0] for x in labels)})",
        "minus r0, paired [95% CI] per cell",
        "sync, d = 0",
    )
    from faster.sim.rollout import paired_bootstrap_ci

    r0 = report["remedies"]["stale-noise"]
    for name, row in report["remedies"].items():
        scores = [f"{row[c]['score']:.3f} {_ci(*row[c]['ci'])}" for c in cells]
        behav = " / ".join(f"{row[c]['reaction_behaviour_ms']:.0f}" for c in cells)
        diffs = [paired_bootstrap_ci(row[c]["scores"], r0[c]["scores"]) for c in cells]
        paired = "-" if row is r0 else " / ".join(_diff(list(d), True) for d in diffs)
        lines.append(_row(REMEDY_LABELS[name], *scores, behav, paired, f"{row['sync']:.3f}"))
    return "\n".join(lines)


def run_sync(run: str) -> Callable[[], str]:
    """A ``make policies-*`` run synchronously (``RUN/eval_sync.json``, and ``RUN/eval_sync_pick.json``
    where pick was evaluated apart), one row per task in :data:`TASKS`' order, against issue 14's
    bar of 90% of the expert."""

    def render() -> str:
        lines = _head("task", "seeds", *AGENTS, "90% of the expert")
        results = [
            _load(path)
            for path in (f"{run}/eval_sync.json", f"{run}/eval_sync_pick.json")
            if (RESULTS / path).is_file()
        ]
        for task in TASKS:
            for result in results:
                by_agent = {r["agent"]: r for r in result["rows"] if r["task"] == task}
                if not by_agent:
                    continue
                cells = [
                    f"{by_agent[a]['score_mean']:.3f} {_ci(*by_agent[a]['score_ci'])}" if a in by_agent else "-"
                    for a in AGENTS
                ]
                bar = f"{0.9 * by_agent['expert']['score_mean']:.3f}" if "expert" in by_agent else "-"
                lines.append(_row(task, result["episodes"], *cells, bar))
        return "\n".join(lines)

    return render


RUN_MODES = ("sync", "async", "rtc", "ttrtc", "faster")
RUN_DIFFS = ("async", "ttrtc", "rtc")


def run_latency(run: str) -> Callable[[], str]:
    """A ``make policies-*`` run in closed loop (``RUN/eval_latency.json``; the seeds from each
    cell's file), the cells run, in :data:`RUN_CELLS`' order."""

    def render() -> str:
        cells = _summary(f"{run}/eval_latency.json")
        lines = _head(
            "cell",
            "seeds",
            "sync",
            "async",
            "rtc",
            "ttrtc",
            "FASTER",
            "minus async",
            "minus ttrtc",
            "minus rtc",
            "behavioural ms: faster / async / ttrtc (responded)",
        )
        for task, profile in [c for c in RUN_CELLS if c in cells]:
            c = cells[task, profile]
            seeds = _load(f"{run}/eval_latency/{task}-{profile}.json")["config"]["episodes"]
            # a mode that cannot run under the cell's profile (d + s > H) has no score
            scores = [f"{c['scores'][m][0]:.3f}" if m in c["scores"] else "cannot run" for m in RUN_MODES]
            diffs = [_diff(c["faster_minus"][m], bold=True) if m in c["faster_minus"] else "-" for m in RUN_DIFFS]
            if c["reaction_behaviour_ms"].get("faster") is None:  # pick: no event, no reaction time
                behaviour = "-"
            else:
                resp = " / ".join(f"{c['responded_fraction'][m]:.2f}" for m in ("faster", "async", "ttrtc"))
                behaviour = f"{_behaviour(c['reaction_behaviour_ms'])} ({resp})"
            lines.append(_row(_cell_label(task, profile), seeds, *scores, *diffs, behaviour))
        return "\n".join(lines)

    return render


PEER_LABELS = {
    "rtc": "RTC (VJP)",
    "rtc-sg": "RTC (stop-gradient)",
    "pir2": "pi-R^2",
    "bid": "BID",
    "vlash": "VLASH",
    "remac": "REMAC",
}


def peers() -> str:
    """Issue 16's benchmark: every method per study cell, with its compute per executed action,
    smoothness, stalls, reaction times and FASTER's paired difference (``benches/results/pareto.json``
    and ``eval_latency.json``, from ``benches/eval_latency.py``)."""
    rows = _load("pareto.json")
    paired = _summary("eval_latency.json")
    lines = _head(
        "cell",
        "method",
        "d / s",
        "score",
        "FASTER minus it",
        "expert / backbone per action",
        "jerk",
        "jump",
        "stalls",
        "reaction ms: timing (bounds) / behavioural",
        "frontier",
    )
    last = None
    for r in rows:
        label = _cell_label(*r["cell"].split(":")) if r["cell"] != last else ""
        last = r["cell"]
        mode = PEER_LABELS.get(r["mode"], r["mode"])
        if "infeasible" in r:
            lines.append(_row(label, mode, "", "cannot run: d + s > H", "", "", "", "", "", "", ""))
            continue
        diff = paired[tuple(r["cell"].split(":"))]["faster_minus"].get(r["mode"])
        react = "-"
        if r["reaction_ms"] is not None:
            lo, hi = r["reaction_bounds_ms"]
            behave = "-" if r["reaction_behaviour_ms"] is None else f"{r['reaction_behaviour_ms']:.0f}"
            react = f"{r['reaction_ms']:.0f} ({lo:.0f}-{hi:.0f}) / {behave}"
        lines.append(
            _row(
                label,
                f"**{mode}**" if r["mode"] == "faster" else mode,
                f"{r['d']} / {r['s']}",
                f"{_score(r['score'])} {_ci(*r['ci'])}",
                "" if diff is None else _diff(diff, bold=True),
                f"{r['expert_per_action']:.2f} / {r['backbone_per_action']:.2f}",
                f"{r['jerk']:.0f}",
                f"{r['jump']:.3f}",
                _stalls(r["stall"]),
                react,
                "yes" if r["frontier"] else "",
            )
        )
    return "\n".join(lines)


def tuning_diagnostics(pattern: str) -> Callable[[], str]:
    """``faster eval --json`` runs on tuning seeds (``pattern``, a glob under benches/results), one
    row per file and mode: the checkpoint, the mode (its sampling), d, s and the score."""

    def render() -> str:
        from faster.runtime.modes import get_mode

        lines = _head("file", "checkpoint", "mode (sampling)", "profile", "d", "s", "seeds", "score")
        for path in sorted(RESULTS.glob(pattern)):
            r = json.loads(path.read_text())
            cfg = r["config"]
            for mode, m in r["modes"].items():
                sampling = SAMPLING.get(get_mode(mode).schedule, "")
                lines.append(
                    _row(
                        f"`{path.name}`",
                        f"`{m['checkpoint']}`",
                        f"{mode} ({sampling})",
                        PROFILE_LABELS.get(cfg["profile"], cfg["profile"]),
                        m["d"],
                        m["s"],
                        f"{cfg['seed']}..{cfg['seed'] + cfg['episodes'] - 1}",
                        f"{m['score_mean']:.3f} {_ci(*m['score_ci'])}",
                    )
                )
        return "\n".join(lines)

    return render


# issue 14's stage 8, on tuning seeds: (task, cell, the finalized tokens in the loss, out of it)
LIVE_PAIRS = (
    ("reaction", "none", "recipe/norm/tuning_reaction_faster_has.json", "recipe/live/tuning/sync_reaction_live.json"),
    *(
        ("reaction", p, f"recipe/live/tuning/reaction_{p}_norm.json", f"recipe/live/tuning/reaction_{p}_live.json")
        for p in ("pi05-4090", "pi05-4060", "xvla-4090", "xvla-4060")
    ),
    ("pick", "none", "recipe/norm-agg/diag/sync_pick_faster_has.json", "recipe/live/tuning/sync_pick_live.json"),
    (
        "pick",
        "pi05-4090",
        "recipe/live/tuning/pick_pi05-4090_norm-agg.json",
        "recipe/live/tuning/pick_pi05-4090_live-agg.json",
    ),
    (
        "pick",
        "pi05-4060",
        "recipe/norm-agg/diag/tuning_pick_faster_policy.json",
        "recipe/live/tuning/pick_pi05-4060_live.json",
    ),
)


def _faster_run(path: str) -> tuple[list[float], int]:
    """The policy's scores and first seed in a ``faster eval --json`` (its faster mode, else its
    one mode) or ``faster rollout --json`` file."""
    r = _load(path)
    if "modes" in r:
        modes = r["modes"]
        mode = modes["faster"] if "faster" in modes else next(iter(modes.values()))  # FASTER's, else its one mode
        return mode["scores"], r["config"]["seed"]
    return r["scores"], r["seed"]


LAG_PROFILES = ("pi05-4090", "pi05-4060", "xvla-4090", "xvla-4060")
# (variant, cell, its shipped stage's file, the stage-9 file), under benches/results
LAG_PAIRS = (
    ("faster", "none", "recipe/live/tuning/sync_reaction_live.json", "recipe/lag/tuning/sync_reaction_faster_lag.json"),
    *(
        ("faster", p, f"recipe/live/tuning/reaction_{p}_live.json", f"recipe/lag/tuning/reaction_{p}_faster_lag.json")
        for p in LAG_PROFILES
    ),
    (
        "rtc-train",
        "none",
        "recipe/lag/tuning/sync_reaction_rtc-train_norm.json",
        "recipe/lag/tuning/sync_reaction_rtc-train_lag.json",
    ),
    *(
        (
            "rtc-train",
            p,
            f"recipe/lag/tuning/reaction_{p}_ttrtc_norm.json",
            f"recipe/lag/tuning/reaction_{p}_ttrtc_lag.json",
        )
        for p in LAG_PROFILES
    ),
)


def _paired_tuning(pairs, columns: tuple[str, str, str, str], label: Callable[[str], str] = str) -> str:
    """One row per ``(key, cell, old file, new file)`` of ``pairs``: ``label(key)``, the cell, the
    seeds, both means and new minus old with a paired 95% CI (the two files must have run the same
    seeds). ``columns``: the headers of the key, the old, the new and the difference."""
    from faster.sim.rollout import paired_bootstrap_ci

    lines = _head(columns[0], "cell", "seeds", *columns[1:])
    for key, profile, old, new in pairs:
        (a, seed_a), (b, seed_b) = _faster_run(old), _faster_run(new)
        if (seed_a, len(a)) != (seed_b, len(b)):
            raise ValueError(f"{old} and {new} ran different seeds")
        cell = "synchronous (s = 4)" if profile == "none" else PROFILE_LABELS[profile]
        means = (f"{sum(a) / len(a):.3f}", f"{sum(b) / len(b):.3f}")
        diff = _diff(list(paired_bootstrap_ci(b, a)), bold=True)
        lines.append(_row(label(key), cell, f"{seed_a}..{seed_a + len(a) - 1}", *means, diff))
    return "\n".join(lines)


def lag_tuning() -> str:
    """Stage 9 on tuning seeds: each reaction prefix variant with the lagged demonstration
    (its shipped stage) against perception-lagged expert prefixes (runs/lag), in its own mode,
    the same seeds, paired."""
    modes = {"faster": "faster (FASTER)", "rtc-train": "rtc-train (Training-time RTC)"}
    columns = ("variant (mode)", "lagged demonstration", "perception-lagged", "minus, paired 95% CI")
    return _paired_tuning(LAG_PAIRS, columns, modes.__getitem__)


def horizon_tuning() -> str:
    """The execution horizon per mode on tuning seeds (``benches/tune_horizon.py``)."""
    return _bench("tune_horizon").table(_load("horizon/summary.json")).strip()


def live_tuning() -> str:
    """Stage 8 on tuning seeds: the FASTER policy trained with the finalized tokens in the loss
    (runs/norm, runs/norm-agg) and out of it (runs/live, runs/live-agg), the same seeds, paired."""
    return _paired_tuning(LIVE_PAIRS, ("task", "in the loss", "out of the loss", "out minus in, paired 95% CI"))


def final_tokens() -> str:
    """Eq. supp5 on held-out demonstrations split by token kind (``benches/final_tokens.py``)."""
    lines = _head("checkpoint", "finalized tokens", "HAS, every token i >= d", "HAS, tokens with tau > 0", "constant")
    for r in _load("recipe/live/final_tokens.json")["rows"]:
        kept = "in the loss" if r["final_token_loss"] else "out of the loss"
        lines.append(
            _row(f"`{r['checkpoint']}`", kept, f"{r['has_all']:.4f}", f"{r['has_live']:.4f}", f"{r['constant']:.4f}")
        )
    return "\n".join(lines)


def eval_wall() -> str:
    """``faster eval --clock wall`` (``eval_wall.json``): per mode, the TTFA the plan assumed (the
    policy's cost measured alone) against what the requests took in the loop, and the score."""
    r = _load("eval_wall.json")
    lines = _head("mode", "d", "s", "TTFA measured alone", "TTFA in the loop", "score", "seeds")
    for mode, m in r["modes"].items():
        lines.append(
            _row(
                mode,
                m["d"],
                m["s"],
                f"{m['ttfa_ms']:.1f} ms",
                f"{m['ttfa_measured_ms']:.1f} ms",
                f"{m['score_mean']:.2f} {_ci(*m['score_ci'])}",
                len(m["scores"]),
            )
        )
    return "\n".join(lines)


def demo() -> str:
    """One run of `make demo` (``demo/demo.json``)."""
    result = _load("demo/demo.json")
    lines = _head(
        "mode",
        "d",
        "s",
        "TTFA (measured)",
        "reaction ms (model)",
        "stalls",
        f"score ({result['config']['episodes']} episodes)",
        "delivery p50 / p99",
    )
    for mode, r in result["modes"].items():
        lines.append(
            _row(
                f"**{mode}**" if mode == "faster" else mode,
                r["d"],
                r["s"],
                f"{r['ttfa_measured_ms']:.1f} ms",
                f"{r['reaction_mean_ms']:.0f} ({r['expected_reaction_ms']:.0f})",
                _stalls(r["stall_fraction"]),
                f"{r['score_mean']:.2f}",
                f"{r['delivery_latency_p50_ms']:.2f} / {r['delivery_latency_p99_ms']:.2f} ms",
            )
        )
    return "\n".join(lines)


def delivery() -> str:
    """Delivery latency and load: ``make bench``'s section 4 (``report.json``, measured by
    ``bench_server.measure``), in ``benches/bench_server.py``'s own table."""
    return _bench("bench_server").table(_bench("report").delivery_result(_load("report.json")))


def ab_delivery() -> str:
    """Delivery of a checkout against an earlier revision, side by side
    (``benches/ab_delivery.py``'s own table)."""
    return _bench("ab_delivery").table(_load("ab_delivery.json"))


def batching() -> str:
    """Continuous batching against sequential serving (``benches/bench_batching.py``'s own table
    and its targets)."""
    bench = _bench("bench_batching")
    result = _load("batching.json")
    return bench.table(result) + "\n\n" + bench.targets(result)


def nginx_example() -> str:
    """The nginx configuration ``faster balance --print-config`` writes for two replicas."""
    from faster.serving.balancer import nginx_config

    text = nginx_config(["10.0.0.11:8000", "10.0.0.12:8000"], 8000, host="0.0.0.0")
    return "```nginx\n" + text + "```"


def replicas_capacity() -> str:
    """Robots per replica at the paper's profiles (``benches/bench_replicas.py`` run 1)."""
    return _bench("bench_replicas").render_capacity(_load("replicas.json"))


def replicas_failover() -> str:
    """What a fault costs each robot (``benches/bench_replicas.py`` run 2)."""
    return _bench("bench_replicas").render_failover(_load("replicas.json"))


def replicas_repeats() -> str:
    """Every failover run's totals (``benches/bench_replicas.py --repeats``)."""
    return _bench("bench_replicas").render_repeats(_load("replicas.json"))


def deadline_cells(key: str) -> Callable[[], str]:
    """The deadline mode in the study's cells (``benches/deadline_study.py``), ``key``: ``as_is``
    (the shipped FASTER policy) or ``trained`` (the fine-tuned pair)."""

    def render() -> str:
        return _bench("deadline_study").table(_load("deadline/summary.json")[key])

    return render


def deadline_openloop() -> str:
    """Open-loop error per index at each cell's d, HAS / deadline / constant (``benches/deadline_openloop.py``)."""
    return _bench("deadline_openloop").table(_load("deadline/openloop.json"))


def _pilot(policy: str) -> dict:
    return _load(f"pilot/pilot_{policy}_constant.json")


def pilot_straightness() -> str:
    """Straightness per action index, per policy (``faster study``)."""
    lines = _head("policy", *PILOT_INDICES, "late - early (+-2 SEM)", "late / early", "Spearman(S, i)")
    for policy in PILOT_POLICIES:
        r = _pilot(policy)
        s, se, le, sm = r["straightness"]["mean"], r["straightness"]["sem"], r["late_minus_early"], r["summary"]
        lines.append(
            _row(
                r["checkpoint"],
                *[f"{s[i]:.3f} +- {2 * se[i]:.3f}" for i in PILOT_INDICES],
                f"{le['mean']:.3f} +- {2 * le['sem']:.3f}",
                f"{sm['straightness_ratio_late_over_early']:.1f}x",
                f"{sm['straightness_spearman_with_index']:+.2f}",
            )
        )
    return "\n".join(lines)


def pilot_deviation() -> str:
    """The clean estimate's deviation after steps 1 and 5 (``faster study``)."""
    lines = _head("policy", "step", *PILOT_INDICES)
    for policy in PILOT_DEVIATION:
        r = _pilot(policy)
        for j, step in enumerate(PILOT_STEPS):
            dev = r["deviation"]["mean"][step - 1]
            lines.append(_row(r["checkpoint"] if j == 0 else "", step, *[f"{dev[i]:.3f}" for i in PILOT_INDICES]))
    return "\n".join(lines)


def ablation(stem: str = "ablation") -> Callable[[], str]:
    """Tables 5-6 on pick (``benches/ablation.py``'s own table): from scratch (``ablation.json``)
    or as fine-tuning from the base (``--init``: ``ablation_finetune.json``)."""
    return lambda: _bench("ablation").markdown_table(_load(f"{stem}.json")["rows"])


def report() -> str:
    """The benchmark report's sections 0-6 (``benches/report.py``'s own, one heading level down)."""
    return _bench("report").sections(_load("report.json"), level=3)


# marker key -> renderer, in the README's order
METHOD_LABELS = {
    "sync": "sync",
    "async": "naive async",
    "ttrtc": "Training-time RTC",
    "faster": "FASTER",
    **PEER_LABELS,
}


def _methods_by_cell() -> dict[str, list[dict]]:
    """The methods benchmark's rows (``pareto.json``) that ran, by cell (``TASK:PROFILE``)."""
    cells: dict[str, list[dict]] = {}
    for r in _load("pareto.json"):
        if "infeasible" not in r:
            cells.setdefault(r["cell"], []).append(r)
    return cells


def headline() -> str:
    """The README's results: per study cell FASTER against the best other method there (its
    score, the paired difference over the same seeds, the behavioural reaction times), from
    ``pareto.json`` and the ``eval_latency.json`` summary; the study page has every method."""
    paired = _summary("eval_latency.json")
    lines = _head("cell", "FASTER", "best other method", "FASTER minus it (paired 95% CI)",
                  "arm responds to the launch: FASTER / it", "seconds to finish: FASTER minus it")  # fmt: skip
    for cell, rows in _methods_by_cell().items():
        task, profile = cell.split(":")
        faster = next(r for r in rows if r["mode"] == "faster")
        best = max((r for r in rows if r["mode"] != "faster"), key=lambda r: r["score"])
        react = "-"
        if faster["reaction_behaviour_ms"] is not None:
            react = f"{faster['reaction_behaviour_ms']:.0f} ms / {best['reaction_behaviour_ms']:.0f} ms"
        finish = paired[(task, profile)].get("faster_minus_finish_s", {}).get(best["mode"])
        lines.append(
            _row(
                _cell_label(task, profile),
                f"{_score(faster['score'])} {_ci(*faster['ci'])}",
                f"{METHOD_LABELS[best['mode']]} {_score(best['score'])}",
                _diff(paired[(task, profile)]["faster_minus"][best["mode"]], bold=True),
                react,
                "-" if finish is None else _diff(finish, bold=False),
            )
        )
    return "\n".join(lines)


def headline_methods() -> str:
    """The methods benchmark in one line per method (``pareto.json``): the cells it runs in, its
    mean score over them and FASTER's over the same cells, how often no other method scores as well
    with at most its expert compute (the frontier), and its expert forward passes per executed
    action (range)."""
    by_mode: dict[str, list[dict]] = {}
    faster: dict[str, float] = {}
    for cell, rows in _methods_by_cell().items():
        for r in rows:
            by_mode.setdefault(r["mode"], []).append(r)
            if r["mode"] == "faster":
                faster[cell] = r["score"]
    lines = _head("method", "cells it runs in", "its mean score there", "FASTER's there", "on the frontier",
                  "expert passes per action")  # fmt: skip
    for mode, rows in by_mode.items():
        cost = [r["expert_per_action"] for r in rows]
        label = METHOD_LABELS[mode]
        lines.append(
            _row(
                f"**{label}**" if mode == "faster" else label,
                len(rows),
                f"{sum(r['score'] for r in rows) / len(rows):.2f}",
                "" if mode == "faster" else f"{sum(faster[r['cell']] for r in rows) / len(rows):.2f}",
                f"{sum(r['frontier'] for r in rows)} of {len(rows)}",
                f"{min(cost):.2f}-{max(cost):.2f}",
            )
        )
    return "\n".join(lines)


def headline_serving() -> str:
    """Serving in one line (``batching.json``, benches/bench_batching.py): 16 robots on one server,
    batched against one request at a time."""
    b = _load("batching.json")
    fleet, seq, alone = b["batched"]["fleet"], b["sequential"]["fleet"], b["batched"]["alone"]
    return (
        f"One server, {fleet['robots']} robots at {fleet['control_rate']:.0f} Hz: the worst robot's time to first "
        f"action (p90) is {fleet['ttfa_p90_worst_ms']:.1f} ms batched against {alone['ttfa_p90_ms']:.1f} ms for one "
        f"robot alone, with {fleet['late_actions']} late actions; served one request at a time, "
        f"{seq['ttfa_p90_worst_ms']:.0f} ms and {seq['late_actions']} late actions.\n"
    )


# The README's own regions.
TABLES: dict[str, Callable[[], str]] = {
    "benches/results/pareto.json#headline": headline,
    "benches/results/pareto.json#methods": headline_methods,
    "benches/results/batching.json#headline": headline_serving,
}


def _train_s_per_step() -> float:
    """Benchmarks section 6: the default preset's seconds per training step (``report.json``)."""
    return 1.0 / _load("report.json")["training"]["default"]


# inline value key -> renderer of its optional argument (module docstring)
VALUES: dict[str, Callable[[str | None], str]] = {
    "train_s_per_step": lambda _: f"{_train_s_per_step():.2f}",
    "train_minutes": lambda steps: f"{int(steps) * _train_s_per_step() / 60:.0f}",
    "bench_run": lambda _: _bench("report").run_line(_load("report.json")),
    "sync_tuning": lambda name: _sync_tuning(name),
    "ttfa_ratio": lambda preset: _ttfa_ratio(preset),
    "machine": lambda path: _describe_machine(path),
    "ttfa_pi05_range": lambda _: _ttfa_pi05_range(),
}


def _describe_machine(path: str) -> str:
    """The machine a results file's timings were measured on (its ``machine``), in words."""
    from faster._machine import describe

    return describe(_load(path)["machine"])


def _ttfa_ratio(preset: str) -> str:
    """A preset's measured TTFA ratio, HAS over constant (``report.json``, section 3)."""
    row = next(r for r in _load("report.json")["ttfa"]["rows"] if r["preset"] == preset)
    return f"{row['measured']:.1f}x"


def _ttfa_pi05_range() -> str:
    """The measured TTFA ratios of the wrapped pi05 at its two large shapes (``ttfa_pi05.json``)."""
    ratios = [r["measured"] for r in _load("ttfa_pi05.json")["rows"] if r["params"] > 1e8]
    return f"{min(ratios):.1f}-{max(ratios):.1f}x"


def _sync_tuning(name: str) -> str:
    """A policy's synchronous score on tuning seeds (``benches/results/peers/NAME_sync_tuning.json``,
    ``faster eval --modes sync --profile none --seed 5000``): ``0.775 [0.60, 0.95]``."""
    r = _load(f"peers/{name}_sync_tuning.json")["modes"]["sync"]
    return f"{r['score_mean']:.3f} {_ci(*r['score_ci'])}"


# renderers whose results files are not committed yet (the README's table stays hand-written until
# they are; then put it between markers and move the key to TABLES)
PENDING: dict[str, Callable[[], str]] = {}


def regions(text: str) -> dict[str, str]:
    """The generated regions of ``text``: marker key -> the text between the markers."""
    return {m.group(1): m.group(2) for m in REGION.finditer(text)}


def _renders(key: str) -> bool:
    """Whether a :data:`PENDING` table's results files are all there (it renders)."""
    try:
        PENDING[key]()
    except FileNotFoundError:
        return False
    return True


def values(text: str) -> list[tuple[str, str]]:
    """The inline values of ``text``: (key with its argument, the value shown), in order."""
    return [(m.group(1) + (f":{m.group(2)}" if m.group(2) else ""), m.group(3)) for m in VALUE.finditer(text)]


def _render_value(m: re.Match) -> str:
    key, arg = m.group(1), m.group(2)
    if key not in VALUES:
        raise ValueError(f"README value marker: unknown key {key!r} (known: {sorted(VALUES)})")
    tail = f":{arg}" if arg else ""
    return f"<!-- value: {key}{tail} -->{VALUES[key](arg)}<!-- /value -->"


def ttfa_pi05() -> str:
    """``benches/bench_lerobot_ttfa.py``: TTFA of the wrapped LeRobot pi05 per shape, HAS vs the
    constant schedule, against the analytic ratio; the machine line from the results file."""
    doc = _load("ttfa_pi05.json")
    m = doc["machine"]
    lines = _head("shape (VLM/expert x depth @ image)", "parameters", "t_VLM", "t_AE", "TTFA, HAS",
                  "TTFA, constant", "measured ratio", "analytic ratio", "efficiency")  # fmt: skip
    for r in doc["rows"]:
        lines.append(
            _row(
                r["shape"],
                f"{r['params'] / 1e6:.0f}M",
                f"{r['t_vlm'] * 1e3:.1f} ms",
                f"{r['t_ae'] * 1e3:.1f} ms",
                f"{r['ttfa_has'] * 1e3:.1f} ms",
                f"{r['ttfa_constant'] * 1e3:.1f} ms",
                f"{r['measured']:.2f}x",
                f"{r['ideal']:.2f}x",
                f"{r['efficiency'] * 100:.0f}%",
            )
        )
    torch_version = m["torch"].split("+")[0]
    lines.append("")
    lines.append(
        f"Measured on {m['cpu']} ({m['cores']} cores), torch {torch_version}, {m['threads']} thread, {m['date']}."
    )
    return "\n".join(lines) + "\n"


LEROBOT_VARIANTS = {"sync": "plain", "async": "plain", "ttrtc": "rtc-train", "faster": "faster"}


def _responds(r: dict) -> str:
    """A mode's behavioural reaction: the mean ms from the launch until the arm leaves its
    no-launch course, over the episodes it did (their share in brackets when not all); "-" on pick."""
    if r.get("reaction_behaviour_mean_ms") is None:
        return "-"
    share = r["responded_fraction"]
    return f"{r['reaction_behaviour_mean_ms']:.0f} ms" + ("" if share == 1 else f" ({share:.2f})")


def lerobot_cell(task: str, profile: str) -> Callable[[], str]:
    """The LeRobot study's cell (``make lerobot-study``: benches/results/lerobot/TASK_PROFILE.json)
    beside this project's own VLA in the same cell (benches/results/eval_latency): per mode its
    d, s, stalls, score with its 95% CI and FASTER minus the mode, paired over the same seeds."""
    from faster.sim.rollout import paired_bootstrap_ci

    def faster_minus(modes: dict, mode: str) -> str:
        """FASTER's score minus ``mode``'s, paired over the same seeds (bold: the CI above 0)."""
        if mode == "faster":
            return ""
        return _diff(list(paired_bootstrap_ci(modes["faster"]["scores"], modes[mode]["scores"])), True)

    def render() -> str:
        ours = _load(f"lerobot/{task}_{profile}.json")
        own_path = RESULTS / f"eval_latency/{task}-{profile}.json"  # the own VLA's study has pick under pi05 only
        own = json.loads(own_path.read_text())["modes"] if own_path.exists() else {}
        lines = _head("mode", "SmolVLA variant", "d", "s", "stalls", "arm responds", "score",
                      "FASTER minus mode (paired)", "own VLA: d, s", "own VLA: arm responds", "own VLA: score",
                      "own VLA: FASTER minus mode")  # fmt: skip
        m = ours["modes"]
        for mode, r in m.items():
            mine = own.get(mode)
            lines.append(
                _row(
                    mode,
                    LEROBOT_VARIANTS.get(mode, ""),
                    r["d"],
                    r["s"],
                    _stalls(r["stall_fraction"]),
                    _responds(r),
                    f"{_score(r['score_mean'])} {_ci(*r['score_ci'])}",
                    faster_minus(m, mode),
                    "" if mine is None else f"{mine['d']}, {mine['s']}",
                    "" if mine is None else _responds(mine),
                    "" if mine is None else f"{_score(mine['score_mean'])} {_ci(*mine['score_ci'])}",
                    "" if mine is None else faster_minus(own, mode),
                )
            )
        n = len(m["faster"]["scores"])
        lines.append("")
        both = "both models" if own else "every mode; the own VLA's study has no cell of this task and profile"
        lines.append(f"{n} episodes per mode from seed {ours['config']['seed']}, the same seeds in {both}.")
        return "\n".join(lines) + "\n"

    return render


def lerobot_diag() -> str:
    """The LeRobot study's diagnostics on tuning seeds (``benches/results/lerobot/diag/*.json``,
    each a ``faster eval --json``): per run and mode the policy, the profile, d, s and the score."""
    lines = _head("policy", "mode", "profile", "d", "s", "score", "seeds")
    for path in sorted((RESULTS / "lerobot" / "diag").glob("*.json")):
        doc = json.loads(path.read_text())
        cfg = doc["config"]
        for mode, r in doc["modes"].items():
            label = PROFILE_LABELS.get(cfg["profile"], cfg["profile"])
            seeds = f"{cfg['episodes']} from {cfg['seed']}"
            policy = r["checkpoint"].removeprefix("lerobot:runs/lerobot/")
            score = f"{_score(r['score_mean'])} {_ci(*r['score_ci'])}"
            lines.append(_row(policy, mode, label, r["d"], r["s"], score, seeds))
    return "\n".join(lines)


# The pages of docs/ with generated regions, each with its own table keys (rendered as the README's).
PAGES: dict[str, dict[str, Callable[[], str]]] = {
    "docs/policy.md": {
        "benches/results/report.json#presets": presets,
    },
    "docs/policies.md": {
        "benches/results/eval_sync.json": eval_sync,
        "benches/results/openloop_*.json": openloop,
        "benches/results/recipe/ft/eval_sync.json": run_sync("recipe/ft"),
        "benches/results/recipe/ft/eval_latency.json": finetune,
        "benches/results/prefix_remedies_reaction.json": prefix_remedies,
        "benches/results/curves/s6000/pick/learning_curves.json": lambda: _bench("learning_curves").table(
            _load("curves/s6000/pick/learning_curves.json")
        ),
        "benches/results/recipe/long/eval_sync*.json": run_sync("recipe/long"),
        "benches/results/recipe/long/eval_latency.json": run_latency("recipe/long"),
        "benches/results/recipe/norm/eval_sync*.json": run_sync("recipe/norm"),
        "benches/results/recipe/norm/eval_latency.json": run_latency("recipe/norm"),
        "benches/results/recipe/norm-agg/eval_sync*.json": run_sync("recipe/norm-agg"),
        "benches/results/recipe/norm-agg/eval_latency.json": run_latency("recipe/norm-agg"),
        "benches/results/recipe/norm-agg/diag/tuning_*.json": tuning_diagnostics("recipe/norm-agg/diag/tuning_*.json"),
        "benches/results/recipe/live/final_tokens.json": final_tokens,
        "benches/results/recipe/live/tuning/*.json": live_tuning,
        "benches/results/recipe/live/diag/tuning_*.json": tuning_diagnostics("recipe/live/diag/tuning_*.json"),
        "benches/results/recipe/lag/tuning/*.json": lag_tuning,
    },
    "docs/study.md": {
        "benches/results/eval_latency/*.json": study,
        "benches/results/eval_latency.json#paired": run_latency("."),
        "benches/results/eval_latency.json": factors,
        "benches/results/horizon/summary.json": horizon_tuning,
        "benches/results/eval_wall.json": eval_wall,
        "benches/results/pareto.json": peers,
    },
    "docs/serving.md": {
        "benches/results/demo/demo.json": demo,
        "benches/results/batching.json": batching,
        "benches/results/report.json#delivery": delivery,
        "benches/results/ab_delivery.json": ab_delivery,
    },
    "docs/deployment.md": {
        "nginx.conf": nginx_example,
        "benches/results/replicas.json#capacity": replicas_capacity,
        "benches/results/replicas.json#failover": replicas_failover,
        "benches/results/replicas.json#repeats": replicas_repeats,
    },
    "docs/deadline.md": {
        "benches/results/deadline/summary.json#as_is": deadline_cells("as_is"),
        "benches/results/deadline/summary.json#trained": deadline_cells("trained"),
        "benches/results/deadline/summary.json#crossed": lambda: _bench("deadline_study").crossed_table(
            _load("deadline/summary.json")["crossed"]
        ),
        "benches/results/deadline/openloop.json": deadline_openloop,
        "benches/results/deadline/wall.json": lambda: _bench("deadline_wall").table(_load("deadline/wall.json")),
    },
    "docs/pilot.md": {
        "benches/results/pilot/pilot_*.json#straightness": pilot_straightness,
        "benches/results/pilot/pilot_*.json#deviation": pilot_deviation,
    },
    "docs/ablations.md": {
        "benches/results/ablation.json": ablation(),
        "benches/results/ablation_finetune.json": ablation("ablation_finetune"),
    },
    "docs/benchmarks.md": {
        "benches/results/report.json": report,
    },
    "docs/testing.md": {
        "benches/results/mutation/faster-core.json": lambda: _bench("mutation").report_text(
            _load("mutation/faster-core.json")
        ),
        "benches/results/mutation/python.json": lambda: _bench("mutation").report_text(_load("mutation/python.json")),
    },
    "docs/lerobot.md": {
        "benches/results/ttfa_pi05.json": ttfa_pi05,
        **{
            f"benches/results/lerobot/{task}_{profile}.json": lerobot_cell(task, profile)
            for task in TASKS[::-1]
            for profile in ("pi05-4060", "xvla-4060")
        },
        "benches/results/lerobot/diag/*.json": lerobot_diag,
        "benches/results/lerobot/engine_latency.json": lambda: _bench("lerobot_engine").table(
            _load("lerobot/engine_latency.json")
        ),
        "benches/results/lerobot/so101.json": lambda: _bench("lerobot_so101").table(_load("lerobot/so101.json")),
    },
    # pages with no table: their inline values are rendered, and a stray marker is refused
    **{f"docs/{name}.md": {} for name in ("guide", "core", "training", "sim", "design", "results")},
}


def build(text: str | None = None, page: str | None = None) -> str:
    """``text`` (README.md by default, or the ``page`` of :data:`PAGES`) with every generated
    region and inline value rendered anew."""
    if text is None:
        text = README.read_text() if page is None else (ROOT / page).read_text()
    found = regions(text)
    renderers = {**TABLES, **PENDING} if page is None else PAGES[page]
    unknown = sorted(set(found) - set(renderers))
    missing = sorted(set(TABLES if page is None else renderers) - set(found))
    ready = [key for key in PENDING if key not in found and _renders(key)]
    if unknown or missing or ready:
        hint = f"; the results of {ready} are there now: put their tables between markers" if ready else ""
        raise ValueError(f"README table markers: unknown {unknown}, missing {missing}" + hint)

    def render(m: re.Match) -> str:
        table = renderers[m.group(1)]().rstrip("\n")
        return f"<!-- table: {m.group(1)} -->\n{table}\n<!-- /table -->"

    return VALUE.sub(_render_value, REGION.sub(render, text))


def main() -> int:
    README.write_text(build())
    print(f"wrote {README}")
    for page in PAGES:
        (ROOT / page).write_text(build(page=page))
        print(f"wrote {ROOT / page}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
