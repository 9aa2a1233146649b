"""The deadline mode on the wall clock: late actions and stalls against FASTER, and the jitter the
margin has to cover.

    .venv/bin/python benches/deadline_wall.py [--ticks 900] [--repeats 2] [--profile xvla-4060]

A ``faster serve`` of the shipped reaction policy padded to ``--profile`` (a child process), and a
robot client in this process at 30 Hz over a websocket, ``--ticks`` ticks per run, FASTER and
deadline in turn, ``--repeats`` times. The deadline client measures its timing online
(:class:`faster.runtime.timing.TimingEstimator`, the default 2 ms margin). Per run it reports stalls
after the start-up, actions dropped late (in after their tick: never executed), and the jitter: how
far each request's ``t_vlm + k t_ae`` (k = 6, the most steps an index gets here) lay beyond what
the estimate planned it with (the largest of the 16 requests before it, the estimator's default),
and beyond the window's 90th percentiles. Prints a table and writes benches/results/deadline/wall.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "deadline" / "wall.json"


def run(mode: str, profile: str, ticks: int) -> dict:
    import faster
    from faster.runtime.client import RobotClient
    from faster.runtime.latency import profile as named
    from faster.runtime.plan import client_config, plan_mode
    from faster.runtime.timing import TimingEstimatorConfig
    from faster.runtime.wall_clock import pace
    from faster.serving.ws_client import WebsocketBackend
    from faster.studies.demo import ServerProcess

    policy = faster.load_policy("reaction/faster")
    plan = plan_mode(mode, named(profile), policy.schedule("has"))
    cfg = client_config(plan, policy, adapt_timing=TimingEstimatorConfig())
    obs = dict(policy.example_observation(0))
    with ServerProcess("reaction/faster", profile=profile) as server:
        backend = WebsocketBackend(server.uri, mode, request_timeout=5)
        client = RobotClient(cfg, backend)
        try:
            backend.start()
            for k in range(ticks):
                pace(backend, k, cfg.dt_ctrl)
                client.tick(k, dict(obs, time=k * cfg.dt_ctrl))
        finally:
            backend.close()
    served = [r for r in backend.reports if r.get("t_vlm") is not None][2:]  # after the warm-up
    vlm = np.array([r["t_vlm"] for r in served]) * 1e3
    ae = np.array([r["t_ae"] for r in served]) * 1e3
    beyond = (vlm + 6 * ae) - (np.percentile(vlm, 90) + 6 * np.percentile(ae, 90))
    w = 16  # the estimator's window: each request against the plan from the ones before it
    over_plan = [vlm[i] + 6 * ae[i] - (vlm[i - w : i].max() + 6 * ae[i - w : i].max()) for i in range(w, len(vlm))]
    return {
        "mode": mode,
        "delay": plan.delay,
        "execution_horizon": plan.execution_horizon,
        "requests": len(backend.reports),
        "stalls": client.stats.stalls - client.stats.startup_stalls,
        "dropped_late": client.stats.dropped_late,
        "t_vlm_ms": {q: float(np.percentile(vlm, q)) for q in (50, 90, 99, 100)},
        "t_ae_ms": {q: float(np.percentile(ae, q)) for q in (50, 90, 99, 100)},
        "beyond_p90_ms_max": float(beyond.max()),
        "beyond_plan_ms_max": float(max(over_plan)) if over_plan else None,
    }


def table(result: dict) -> str:
    """The runs' table (docs/deadline.md renders it)."""
    lines = [
        "| run | mode | d, s | requests | stalls | dropped late | t_vlm p50 / p90 / max | t_ae p90 "
        "| beyond the window's p90, max | beyond the plan, max |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(result["runs"]):
        v = r["t_vlm_ms"]
        lines.append(
            f"| {i // 2 + 1} | {r['mode']} | {r['delay']}, {r['execution_horizon']} | {r['requests']} | {r['stalls']} "
            f"| {r['dropped_late']} | {v['50']:.1f} / {v['90']:.1f} / {v['100']:.1f} ms | {r['t_ae_ms']['90']:.1f} ms "
            f"| {r['beyond_p90_ms_max']:.2f} ms | {r['beyond_plan_ms_max']:+.2f} ms |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=900)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--profile", default="xvla-4060")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    from faster._machine import machine

    runs = [run(mode, args.profile, args.ticks) for _ in range(args.repeats) for mode in ("faster", "deadline")]
    for r in runs:  # JSON keys are strings
        r["t_vlm_ms"] = {str(k): v for k, v in r["t_vlm_ms"].items()}
        r["t_ae_ms"] = {str(k): v for k, v in r["t_ae_ms"].items()}
    result = {"machine": machine(), "profile": args.profile, "ticks": args.ticks, "runs": runs}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
