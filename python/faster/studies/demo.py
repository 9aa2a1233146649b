"""`faster demo`: the shipped policies served over websockets drive the MuJoCo arm in real time.

For each mode (sync, naive async, FASTER by default) the demo starts a policy server
(``faster serve``, a separate process) on that mode's shipped reaction policy, and runs the
reaction task (the ball launched at a random time) for a few episodes in wall-clock time: the
robot client ticks at 30 Hz, its receiver thread writes the streamed actions into the Rust
action buffer as they arrive, and the arm holds (a counted stall) whenever it has no final
action. Our CPU model is far faster than a VLA on a consumer GPU, so the server pads its
backbone pass and each expert step to a latency profile's durations (X-VLA on an RTX 4060 by
default: 129 ms to the first streamed action, 400 ms for a whole chunk).

It prints a table (d, s, TTFA, reaction time, stalls, score per mode; plus the per-action
delivery latency over loopback), and writes ``demo.json``, ``demo.png`` (reaction times
against the paper's model, scores), ``demo_side_by_side.gif`` and ``faster_episode.gif`` to
``--out``. The side-by-side video shows every mode's first episode (the same seed), one pane
per mode on simulated time (15 fps), labelled with the clock, the ball's launch and the moment
the arm responds (the first executed action computed from an observation after the launch);
``faster_episode.gif`` is its FASTER pane alone. The episodes are recorded as physics states
(:class:`faster.studies.video.StateRecorder`) and rendered after them, at 320 px, so the video costs
the wall-clock control loop nothing and shows the very episodes of the table.
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from .._extras import requires
from .._machine import machine
from ..errors import InvalidArgumentError, ServerError
from .video import Pane, StateRecorder, compose_side_by_side, save_gif

__all__ = ["ServerProcess", "run_demo", "main"]

DEMO_MODES = ("sync", "async", "faster")


class ServerProcess:
    """``faster serve`` in a child process on a free loopback port (its own interpreter, so the
    model does not share a GIL with the control loop)."""

    def __init__(
        self,
        checkpoint: str | None,
        profile: str | None = None,
        token: str | None = None,
        port: int = 0,
        extra: list[str] | None = None,
        startup_timeout: float = 120.0,
        env: dict[str, str] | None = None,
        cpus: str | None = None,
    ):
        cmd = [
            sys.executable,
            "-m",
            "faster",
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--threads",
            "1",
        ]
        if checkpoint is not None:  # else: extra names them (--policy NAME=CHECKPOINT ...)
            cmd += ["--checkpoint", checkpoint]
        if profile:
            cmd += ["--profile", profile]
        if token:
            cmd += ["--token", token]
        if cpus is not None:  # the server's CPUs (faster serve --cpus)
            cmd += ["--cpus", cpus]
        cmd += extra or []
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
        line = ""
        deadline = time.monotonic() + startup_timeout
        while not line.startswith("{") and self.proc.poll() is None:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self.proc.stdout], [], [], left)[0]:
                break  # no line in time: a hung child
            line = self.proc.stdout.readline()
        if not line.startswith("{"):
            self.kill()
            raise ServerError("unreachable", f"`{' '.join(cmd)}` did not start (exit code {self.proc.returncode})")
        self.info = json.loads(line)
        self.port = int(self.info["port"])
        self.uri = f"ws://127.0.0.1:{self.port}"
        while (why := self.not_ready()) is not None:  # listening; ready once it has warmed up
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.kill()
                raise ServerError("unreachable", f"`{' '.join(cmd)}` did not get ready: {why}")
            time.sleep(0.05)

    def not_ready(self) -> str | None:
        """None once ``GET /readyz`` answers 200; else why not (its 503 text, or the error)."""
        from ..serving.balancer import replica_ready

        return replica_ready(f"127.0.0.1:{self.port}", timeout=5)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.kill()

    def __enter__(self) -> ServerProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


VIDEO_SIZE = 320  # px per pane
VIDEO_EVERY = 2  # a frame every other control tick: 15 fps of simulated time


def response_delay(row: dict[str, Any]) -> float | None:
    """The time (s) from the launch to the arm's response in an episode row: its behavioural
    reaction (``reaction_behaviour``) where it has one, else ``reaction`` (the first executed
    action computed from an observation after the launch)."""
    behaviour = row.get("reaction_behaviour")
    return behaviour if behaviour is not None else row.get("reaction")


def write_videos(panes: dict[str, Pane], out: Path, dt_ctrl: float = 1 / 30) -> dict[str, Any]:
    """Writes ``demo_side_by_side.gif`` (every pane, in ``panes``' order) and, with a FASTER
    pane, ``faster_episode.gif`` (that pane alone) to ``out``; returns their paths and layout."""
    timing = {"t0": dt_ctrl, "frame_dt": VIDEO_EVERY * dt_ctrl}  # frame k: after tick VIDEO_EVERY * k
    fps = 1 / timing["frame_dt"]
    images = compose_side_by_side(list(panes.values()), **timing)
    side = save_gif(images, out / "demo_side_by_side.gif", fps=fps)
    single = None
    if "faster" in panes:
        single = str(save_gif(compose_side_by_side([panes["faster"]], **timing), out / "faster_episode.gif", fps=fps))
    return {
        "path": str(side),
        "faster_episode": single,
        "fps": fps,
        "frames": len(images),
        "size": list(images[0].size),
        "bytes": side.stat().st_size,
        "panes": {
            mode: {
                "frames": len(p.frames),
                "launch_s": p.launch_time,
                "response_s": p.response_time,
                "reaction_ms": None if p.reaction is None else 1e3 * p.reaction,
            }
            for mode, p in panes.items()
        },
    }


def run_demo(
    modes=DEMO_MODES,
    episodes: int = 3,
    profile_name: str = "xvla-4060",
    seed: int = 1000,
    out: str | Path = "out/demo",
    video: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """Runs the demo (see the module); returns the result in
    :func:`faster.studies.evaluation.evaluate`'s layout, plus per-mode delivery latency and
    connection counts, and (``video``) the side-by-side video's layout under ``side_by_side`` (None
    without) and ``video``, the path of ``faster_episode.gif`` (None without a FASTER pane)."""
    with requires("policy", __name__):
        import torch
        from tqdm import tqdm

    from ..policy.policy import load_policy
    from ..runtime.delay import DelayEstimatorConfig
    from ..runtime.latency import profile as named_profile
    from ..runtime.modes import REGISTRY
    from ..runtime.plan import plan_mode
    from ..sim import make
    from .evaluation import run_closed_loop_episode, summarize

    torch.set_num_threads(1)
    bad = [m for m in modes if m not in REGISTRY]
    if bad or not modes:
        raise InvalidArgumentError(f"modes must be a non-empty subset of {list(REGISTRY)}, got {list(modes)}")
    if episodes < 1:
        raise InvalidArgumentError(f"episodes must be >= 1, got {episodes}")
    prof = named_profile(profile_name)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(seed, seed + episodes))
    result: dict[str, Any] = {
        "config": {
            "task": "reaction",
            "modes": list(modes),
            "profile": profile_name,
            "episodes": episodes,
            "seed": seed,
            "clock": "websocket",
        },
        "profile": {"name": prof.name, "t_vlm": prof.t_vlm, "t_ae": prof.t_ae, "t_full": prof.t_full},
        "dt_ctrl": 1 / 30,
        "modes": {},
    }
    panes: dict[str, Pane] = {}
    for mode in modes:
        spec = REGISTRY[mode]
        checkpoint = f"reaction/{spec.policy}"
        policy = load_policy(checkpoint)  # the client needs its shapes and schedule only
        plan = plan_mode(mode, prof, policy.schedule("has"))
        # estimated online (client_config drops it for a mode that waits: its d is 0)
        adapt = DelayEstimatorConfig(max_delay=policy.config.horizon - plan.execution_horizon)
        env = make("reaction", image_size=policy.config.image_size)
        recorder = StateRecorder(env) if video else None
        rows = []
        launch = None
        try:
            with ServerProcess(checkpoint, profile=profile_name) as server:
                for j, s in enumerate(
                    tqdm(seeds, desc=f"demo {mode} (d={plan.delay}, s={plan.execution_horizon})", disable=not progress)
                ):
                    # the first episode (the same seed in every mode) is recorded for the video
                    rows.append(
                        run_closed_loop_episode(
                            recorder if recorder and j == 0 else env,
                            s,
                            plan,
                            policy,
                            prof,
                            server=server.uri,
                            adapt_delay=adapt,
                        )
                    )
                    if recorder and j == 0:
                        launch = env.info.event_time
            if recorder:  # rendered once the server is gone, out of any control loop
                panes[mode] = Pane(
                    spec.label,
                    recorder.render_frames(VIDEO_SIZE, every=VIDEO_EVERY),
                    launch_time=launch,
                    reaction=response_delay(rows[0]),
                )
        finally:
            env.close()
        summary = summarize(plan, rows)
        lat50 = [r["delivery_latency_p50"] for r in rows if r.get("delivery_latency_p50") is not None]
        lat99 = [r["delivery_latency_p99"] for r in rows if r.get("delivery_latency_p99") is not None]
        summary.update(
            {
                "checkpoint": checkpoint,
                "delivery_latency_p50_ms": float(np.median(lat50)) * 1e3 if lat50 else None,
                "delivery_latency_p99_ms": float(np.max(lat99)) * 1e3 if lat99 else None,
                "delay_final": [r["delay_final"] for r in rows],
                "failed_requests": int(sum(r["failed_requests"] for r in rows)),
                "ignored_replies": int(sum(r["ignored"] for r in rows)),
            }
        )
        result["modes"][mode] = summary
    side = write_videos(panes, out) if panes else None
    result["side_by_side"] = None if side is None else {"seed": seeds[0], **side}
    result["video"] = None if side is None else side["faster_episode"]
    return result


def format_network(result: dict[str, Any]) -> str:
    lines = [
        f"{'mode':<7} {'delivery p50 ms':>16} {'p99 ms':>8} {'period ms':>10} {'d (estimated)':>14} "
        f"{'failed':>7} {'late replies':>13}"
    ]
    for mode, r in result["modes"].items():
        p50 = "-" if r["delivery_latency_p50_ms"] is None else f"{r['delivery_latency_p50_ms']:.2f}"
        p99 = "-" if r["delivery_latency_p99_ms"] is None else f"{r['delivery_latency_p99_ms']:.2f}"
        lines.append(
            f"{mode:<7} {p50:>16} {p99:>8} {1e3 * result['dt_ctrl']:>10.1f} "
            f"{','.join(map(str, r['delay_final'])):>14} {r['failed_requests']:>7} {r['ignored_replies']:>13}"
        )
    return "\n".join(lines)


def main(
    modes=DEMO_MODES,
    episodes: int = 3,
    profile: str = "xvla-4060",
    seed: int = 1000,
    out: str = "out/demo",
    video: bool = True,
    progress: bool = True,
) -> int:
    """`faster demo`: runs :func:`run_demo`, prints its tables, writes demo.json and demo.png
    (and, with ``video``, demo_side_by_side.gif and faster_episode.gif)."""
    from ..runtime.latency import profile as named_profile
    from .evaluation import format_table, plot

    prof = named_profile(profile)
    print(
        f"FASTER demo: the shipped reaction policies behind `faster serve` on loopback, the MuJoCo arm at 30 Hz in "
        f"wall-clock time.\nThe server emulates the latency profile {profile} (backbone {prof.t_vlm * 1e3:.1f} ms, "
        f"expert step {prof.t_ae * 1e3:.1f} ms, whole chunk {prof.t_full * 1e3:.1f} ms): our CPU model is faster "
        f"than a VLA on that GPU, so each pass is padded to those durations.\n",
        flush=True,
    )
    t0 = time.perf_counter()
    result = run_demo(modes, episodes, profile, seed, out, video, progress)
    result["machine"] = machine()
    print(format_table(result))
    print("\nOver the websocket (per action: finalized on the server -> in the client's buffer):")
    print(format_network(result))
    out_dir = Path(out)
    (out_dir / "demo.json").write_text(json.dumps(result, indent=2, default=float))
    png = plot(result, out_dir / "demo.png")
    side = result["side_by_side"]
    videos = (
        []
        if side is None
        else [
            f"{side['path']} ({len(side['panes'])} panes, seed {side['seed']}, "
            f"{side['size'][0]}x{side['size'][1]}, {side['frames']} frames)"
        ]
    )
    videos += [result["video"]] if result["video"] else []
    print(f"\nwrote {', '.join([str(out_dir / 'demo.json'), str(png), *videos])} in {time.perf_counter() - t0:.0f} s")
    return 0
