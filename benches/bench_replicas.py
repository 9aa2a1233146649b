"""Replicas behind nginx: what one replica takes, and what a fault costs a robot.

    .venv/bin/python benches/bench_replicas.py [--robots 8] [--duration 20] [--profile xvla-4060]

1. **Robots per replica at the paper's profiles.** One ``faster serve`` (the shipped reaction
   policy, one torch thread, padded to each latency profile of the paper), robots from one
   asyncio process (:func:`faster.serving.loadtest.fleet_test`), each sending FASTER requests with
   its profile's d and s (a request every s ticks at 30 Hz, the robots' phases spread). For 1, 2, 4,
   8 and 16 robots: the late actions (in after the tick that runs them) and the overruns (a
   request still open at its robot's next one). A replica "takes" the most robots with neither.
2. **Failover in closed loop** (:func:`faster.studies.failover.failover_run`): ``--robots`` MuJoCo
   arms at 30 Hz through nginx (:class:`faster.serving.balancer.Balancer`) to 2 replicas padded to
   ``--profile``; the busiest replica is killed (SIGKILL) at 30% of the run and restarted on its
   port, then the busiest drained (SIGTERM) at 60% and restarted. The same run without faults
   (the same robots and seeds) is the baseline: on this machine the robots, the replicas and
   their restarts share its CPUs, so stalls that the load causes show there too.

Prints the tables and writes benches/results/replicas.json and replicas.png (each robot's held
ticks over time, with and without the faults, the faults marked). The short form of run 2 is
``tests/test_failover.py`` (in ``make test``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

RESULTS = Path(__file__).resolve().parent / "results"
PROFILES = ("pi05-4090", "pi05-4060", "xvla-4090", "xvla-4060")
FLEETS = (1, 2, 4, 8, 16)


def capacity(duration: float, progress: bool = True) -> dict:
    """Run 1: per profile, per fleet size, :func:`~faster.serving.loadtest.fleet_test`'s report
    (less its per-robot rows), and ``robots_per_replica``: the largest fleet with no late action
    and no overrun."""
    from tqdm import tqdm

    from faster import load_policy
    from faster.runtime.latency import profile as named_profile
    from faster.runtime.plan import plan_mode
    from faster.serving.loadtest import fleet_test
    from faster.studies.demo import ServerProcess

    policy = load_policy("reaction")
    out = {}
    for name in tqdm(PROFILES, desc="robots per replica", disable=not progress):
        plan = plan_mode("faster", named_profile(name), policy.schedule("has"))
        d, s = plan.delay, plan.execution_horizon
        rows = {}
        with ServerProcess("reaction", profile=name) as server:
            fleet_test(server.uri, policy, 2, 2.0, every=s, delay=d, execution_horizon=s, warmup=0.0)  # warm-up
            for n in FLEETS:
                rep = fleet_test(server.uri, policy, n, duration, every=s, delay=d, execution_horizon=s)
                rep.pop("per_robot")
                rows[str(n)] = rep
                if rep["late_actions"] or rep["overruns"] or rep["errors"]:
                    break  # saturated: a larger fleet only does worse
        clean = [int(n) for n, r in rows.items() if not (r["late_actions"] or r["overruns"] or r["errors"])]
        out[name] = {"delay": d, "execution_horizon": s, "fleets": rows, "robots_per_replica": max(clean, default=0)}
    return out


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = result["failover"][0]
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), sharey=True)
    for ax, key, title in ((axes[0], "baseline", "no fault"), (axes[1], "faults", "kill, then drain")):
        run = runs[key]
        for row in run["per_robot"]:
            ax.scatter(row["held_at_s"], [row["robot"]] * len(row["held_at_s"]), s=6, marker="|", color="C3")
        for f in run["faults"]:
            if f["time"] is None:
                continue
            ax.axvline(f["time"], color="k", lw=1, ls="--" if f["kind"] == "drain" else "-")
            ax.text(f["time"], -0.9, f" {f['kind']} of replica {f['replica']}", fontsize=8)
            if f["back"] is not None:
                ax.axvline(f["back"], color="C2", lw=1, ls=":")
                ax.text(f["back"], run["robots"] - 0.8, " back", fontsize=8, color="C2")
        ax.set_title(f"{title}: each robot's held ticks", fontsize=9)
        ax.set_xlim(0, run["duration_s"])
        ax.set_ylim(-1.2, run["robots"] - 0.5)
        ax.set_yticks(range(run["robots"]))
        ax.set_xlabel("s since the robots started")
    axes[0].set_ylabel("robot")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, default=8)
    ap.add_argument("--duration", type=float, default=20.0, help="seconds of the failover run")
    ap.add_argument("--profile", default="xvla-4060", help="the latency profile of the failover run's replicas")
    ap.add_argument("--fleet-duration", type=float, default=5.0, help="seconds of each fleet size in run 1")
    ap.add_argument("--repeats", type=int, default=3, help="failover runs (each with its baseline)")
    ap.add_argument("--skip-capacity", action="store_true", help="run 2 only (keeps run 1 of an earlier file)")
    ap.add_argument("--out", type=Path, default=RESULTS / "replicas.json")
    args = ap.parse_args(argv)

    from faster._machine import machine
    from faster.studies.failover import failover_run

    old = json.loads(args.out.read_text()) if args.out.exists() else {}
    result = {"machine": machine(), "command": "benches/bench_replicas.py " + " ".join(argv or sys.argv[1:])}
    result["capacity"] = old.get("capacity") if args.skip_capacity else capacity(args.fleet_duration)
    result["failover"] = [
        {
            key: failover_run(robots=args.robots, duration=args.duration, faults=faults, profile=args.profile)
            for key, faults in (("baseline", []), ("faults", None))
        }
        for _ in range(args.repeats)
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    plot(result, args.out.with_suffix(".png"))
    print(render_capacity(result))
    print(render_failover(result))
    print(render_repeats(result))
    return 0


def render_capacity(result: dict) -> str:
    """Run 1's table (docs/deployment.md renders it)."""
    cap = result.get("capacity") or {}
    lines = [
        "| profile | FASTER d, s | robots per replica | at that fleet: TTFA p90, worst robot | next fleet up |",
        "|---|---|---|---|---|",
    ]
    for name, c in cap.items():
        n = c["robots_per_replica"]
        at = c["fleets"].get(str(n))
        over = [r for k, r in c["fleets"].items() if int(k) > n]
        nxt = (
            f"{over[0]['robots']}: {over[0]['late_actions']} late, {over[0]['overruns']} overruns"
            if over
            else "not run"
        )
        p90 = f"{at['ttfa_p90_ms']:.0f} ms, {at['ttfa_p90_worst_ms']:.0f} ms" if at else "-"
        lines.append(f"| {name} | {c['delay']}, {c['execution_horizon']} | {n} | {p90} | {nxt} |")
    return "\n".join(lines)


def _fmt_ms(ms) -> str:
    return "-" if ms is None else f"{ms:.0f} ms"


def render_failover(result: dict) -> str:
    """Run 2's table, per robot, with the baseline beside (docs/deployment.md renders it): held
    ticks in all, and in the seconds a replica was down (from a fault to the replica's return; the
    baseline over the same seconds of its run); per fault that took the robot's connection, the
    held ticks and the time from the fault to its first action from a new request."""
    base, run = result["failover"][0]["baseline"], result["failover"][0]["faults"]
    faults = [f for f in run["faults"] if f["time"] is not None]
    windows = [(f["time"], f["back"] if f["back"] is not None else run["duration_s"]) for f in faults]

    def down(row) -> int:
        return sum(any(a <= t <= b for a, b in windows) for t in row["held_at_s"])

    head = [
        "robot",
        "held ticks: no fault / faults",
        "of them while a replica was down",
        *(f"{f['kind']} of replica {f['replica']} at {f['time']:.1f} s: held, first new action" for f in faults),
        "late / out of order",
        "episodes: no fault / faults",
    ]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for b, r in zip(base["per_robot"], run["per_robot"]):
        per_fault = [
            "not on it" if not hit else f"{held}, {_fmt_ms(ms)}"
            for hit, held, ms in zip(r["hit"], r["held_in_fault"], r["first_action_after_fault_ms"])
        ]
        lines.append(
            f"| {r['robot']} | {b['held']} / {r['held']} | {down(b)} / {down(r)} | {' | '.join(per_fault)} "
            f"| {r['late']} / {r['out_of_order']} | {b['episodes']} / {r['episodes']} |"
        )
    t, tb = run["totals"], base["totals"]
    per_fault = []
    for j in range(len(faults)):
        after = [r["first_action_after_fault_ms"][j] for r in run["per_robot"] if r["hit"][j]]
        known = [ms for ms in after if ms is not None]
        worst = _fmt_ms(max(known)) if known else "-"
        per_fault.append(f"{t['robots_hit'][j]} robots: {t['held_in_fault'][j]}, max {worst}")
    down_base, down_run = sum(map(down, base["per_robot"])), sum(map(down, run["per_robot"]))
    lines.append(
        f"| all | {tb['held']} / {t['held']} | {down_base} / {down_run} "
        f"| {' | '.join(per_fault)} | {t['late']} / {t['out_of_order']} | {tb['episodes']} / {t['episodes']} |"
    )
    return "\n".join(lines)


def render_repeats(result: dict) -> str:
    """Every failover run's totals, each beside its baseline (docs/deployment.md renders it)."""
    lines = [
        "| run | held ticks: no fault / faults | robots the kill / the drain took | their held ticks: kill / drain "
        "| first new action, max: kill / drain | reconnected, max | late / out of order |",
        "|---|---|---|---|---|---|---|",
    ]
    for i, pair in enumerate(result["failover"]):
        base, run = pair["baseline"], pair["faults"]
        t, rows = run["totals"], run["per_robot"]
        per = [[r["first_action_after_fault_ms"][j] for r in rows if r["hit"][j]] for j in range(len(t["robots_hit"]))]
        first = " / ".join(_fmt_ms(max(v)) if v and None not in v else "-" for v in per)
        reconnect = max((ms for r in rows for ms in r["reconnected_after_ms"] if ms is not None), default=None)
        lines.append(
            f"| {i + 1} | {base['totals']['held']} / {t['held']} | {' / '.join(map(str, t['robots_hit']))} "
            f"| {' / '.join(map(str, t['held_in_fault']))} | {first} | {_fmt_ms(reconnect)} "
            f"| {t['late']} / {t['out_of_order']} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
