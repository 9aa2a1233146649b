"""`faster demo`: servers in child processes drive the MuJoCo arm in real time (issue 6), and
the side-by-side video of sync | async | FASTER on the same seed."""

import json

import numpy as np
import pytest

import faster.cli
from faster.errors import InvalidArgumentError
from faster.studies.demo import response_delay
from faster.studies.video import (
    BACKGROUND,
    BORDER,
    FLASH,
    HEADER,
    Pane,
    StateRecorder,
    compose_side_by_side,
    pane_frame,
    save_gif,
)

T0, DT = 1 / 30, 1 / 15  # the demo's timing: frame k after tick 2k


@pytest.mark.slow
def test_the_demo_runs_the_arm_over_websockets_and_writes_its_outputs(tmp_path, capsys):
    from PIL import Image

    out = tmp_path / "demo"
    assert (
        faster.cli.main(["demo", "--modes", "sync,async,faster", "--episodes", "1", "--out", str(out), "--no-progress"])
        == 0
    )
    printed = capsys.readouterr().out
    assert "xvla-4060" in printed and "websocket clock" in printed
    result = json.loads((out / "demo.json").read_text())
    a, f = result["modes"]["async"], result["modes"]["faster"]
    # planned from the X-VLA/4060 profile and the shipped policy's schedule
    from faster.policy import load_policy
    from faster.runtime.latency import profile
    from faster.runtime.plan import plan_mode

    plan = plan_mode("faster", profile("xvla-4060"), load_policy("reaction/faster").schedule("has"))
    assert (a["d"], a["s"]) == (12, 12) and (f["d"], f["s"]) == (plan.delay, plan.execution_horizon)
    # the padded server keeps the profile's timing: FASTER's first action comes after one expert step
    assert 129 <= f["ttfa_measured_ms"] < a["ttfa_measured_ms"] and a["ttfa_measured_ms"] >= 399
    for r in (a, f):
        assert r["failed_requests"] == 0 and r["ignored_replies"] == 0
        assert r["delivery_latency_p50_ms"] is not None and len(r["reaction_ms"]) == 1
        row = next(line for line in printed.splitlines() if line.startswith(("async ", "faster ")))
        assert len(row.split()) >= 10
    assert (out / "demo.png").stat().st_size > 0
    gif = Image.open(out / "faster_episode.gif")
    assert gif.n_frames > 20

    # the side-by-side video: three panes of the same seed's episode, the very episodes of the table
    side = result["side_by_side"]
    assert side["seed"] == 1000 and list(side["panes"]) == ["sync", "async", "faster"]
    for mode, pane in side["panes"].items():
        episode = result["modes"][mode]["episodes"][0]
        assert episode["seed"] == 1000 and 10 < pane["frames"] <= (episode["ticks"] + 1) // 2  # every other tick
        assert pane["launch_s"] is not None and pane["reaction_ms"] == pytest.approx(1e3 * response_delay(episode))
    video = Image.open(out / "demo_side_by_side.gif")
    assert video.size[0] >= 3 * 320 and video.size[1] >= 320 and video.n_frames > 10
    assert video.n_frames == side["frames"] >= max(p["frames"] for p in side["panes"].values())
    video.seek(0)
    first = np.asarray(video.convert("RGB"), dtype=np.int16)
    video.seek(video.n_frames - 1)
    last = np.asarray(video.convert("RGB"), dtype=np.int16)
    assert np.abs(first - last).mean() > 1  # the arms moved and the labels came on
    assert str(out / "demo_side_by_side.gif") in printed


def _frames(n, size=200, base=0):
    """n solid frames, frame j of value base + 10 j (distinct from the background and each other)."""
    return [np.full((size, size, 3), base + 10 * j, np.uint8) for j in range(n)]


def _image(img, pane, size=200):
    x = pane * (size + 2 * BORDER) + BORDER
    return np.asarray(img)[HEADER + BORDER : HEADER + BORDER + size, x : x + size]


def _has_text(img, pane, top, bottom, size=200):
    x = pane * (size + 2 * BORDER)
    strip = np.asarray(img)[top:bottom, x : x + size + 2 * BORDER]
    return bool((strip != np.array(BACKGROUND, np.uint8)).any())


def test_a_shorter_episode_holds_its_last_frame_on_the_shared_clock():
    long, short = Pane("a", _frames(6, base=40)), Pane("b", _frames(4, base=120))
    images = compose_side_by_side([long, short], T0, DT)
    assert len(images) == 6 and images[0].size == (2 * (200 + 2 * BORDER), HEADER + 200 + 2 * BORDER)
    for k, img in enumerate(images):
        assert (_image(img, 0) == long.frames[k]).all()
        assert (_image(img, 1) == short.frames[min(k, 3)]).all()
    assert [pane_frame(short, k, T0, DT).ended for k in range(6)] == [False] * 4 + [True] * 2
    assert pane_frame(short, 5, T0, DT).t == pytest.approx(T0 + 5 * DT)
    # "ended" is drawn at the right of the second label line of the held pane only
    line = (HEADER - 4) // 3
    assert not _has_text(images[3], 1, 3 + line, 3 + 2 * line) and _has_text(images[4], 1, 3 + line, 3 + 2 * line)
    assert not _has_text(images[5], 0, 3 + line, 3 + 2 * line)


def test_the_launch_and_response_labels_and_the_flash_come_on_at_their_frames():
    # launch 0.2 s: the first frame at or after it is k = 3 (0.233 s); the response 0.25 s later
    # (0.45 s) is first shown at k = 7 (0.5 s); frame 6 is at 0.433 s
    pane = Pane("FASTER", _frames(12), launch_time=0.2, reaction=0.25)
    other = Pane("sync", _frames(12))
    images = compose_side_by_side([other, pane], T0, DT, flash_frames=3)
    assert len(images) == 12
    states = [pane_frame(pane, k, T0, DT, flash_frames=3) for k in range(12)]
    assert [s.launched for s in states] == [False] * 3 + [True] * 9
    assert [s.responded for s in states] == [False] * 7 + [True] * 5
    assert [s.flash for s in states] == [False] * 7 + [True] * 3 + [False] * 2
    line = (HEADER - 4) // 3
    for k, img in enumerate(images):
        px = np.asarray(img)
        x = 200 + 2 * BORDER  # the second pane's left border
        assert tuple(px[HEADER + 10, x]) == (FLASH if 7 <= k < 10 else BACKGROUND), k
        assert tuple(px[HEADER + 10, 0]) == BACKGROUND  # the pane without a response never flashes
        assert _has_text(img, 1, 3 + line, 3 + 2 * line) == (k >= 3), k  # "ball launched"
        assert _has_text(img, 1, 3 + 2 * line, HEADER) == (k >= 7), k  # "responds +250 ms"
        assert not _has_text(img, 0, 3 + line, HEADER)
        assert (_image(img, 1) == pane.frames[k]).all()  # labels stay off the image


def test_a_response_on_a_frame_time_and_one_after_the_end():
    exact = Pane("a", _frames(10), launch_time=0.1, reaction=T0 + 5 * DT - 0.1)  # exactly frame 5's time
    assert [pane_frame(exact, k, T0, DT).responded for k in (4, 5)] == [False, True]
    late = Pane("b", _frames(4), launch_time=0.1, reaction=0.6)  # 0.7 s: frame 10, after the 4 frames
    images = compose_side_by_side([exact, late], T0, DT, flash_frames=2)
    assert len(images) == 10 + 2 + 1  # on until the late response has flashed, and one frame more
    assert pane_frame(late, 10, T0, DT, 2).flash and not pane_frame(late, 12, T0, DT, 2).flash
    assert (_image(images[11], 1) == late.frames[3]).all()
    assert [pane_frame(late, k, T0, DT).responded for k in (9, 10)] == [False, True]
    with pytest.raises(InvalidArgumentError):
        compose_side_by_side([exact, Pane("c", _frames(3, size=16))])
    with pytest.raises(InvalidArgumentError):
        compose_side_by_side([Pane("d", [])])


def test_the_gif_keeps_the_frames_and_the_simulated_clock(tmp_path):
    from PIL import Image

    blocks = [np.random.default_rng(j).integers(0, 255, (8, 8, 3), np.uint8) for j in range(16)]
    pane = Pane("FASTER", [b.repeat(8, 0).repeat(8, 1) for b in blocks], launch_time=0.2, reaction=0.3)
    images = compose_side_by_side([pane], T0, DT)
    path = save_gif(images, tmp_path / "v.gif", fps=15, hold_last=1.5)
    gif = Image.open(path)
    assert gif.n_frames == len(images) and gif.size == images[0].size
    durations = []
    for k in range(gif.n_frames):
        gif.seek(k)
        durations.append(gif.info["duration"])
    assert abs(sum(durations[:-1]) - 1000 * (len(images) - 1) / 15) <= 10 and durations[-1] == 1500
    gif.seek(0)
    first = np.asarray(gif.convert("RGB"), dtype=np.int16)
    assert np.abs(first - np.asarray(images[0], dtype=np.int16)).mean() < 8  # one shared palette, no dithering


def test_the_recorder_renders_the_ticks_the_episode_ran_after_it():
    from faster.sim import make

    env = make("reaction", image_size=16)
    try:
        rec = StateRecorder(env)
        rec.reset(3)
        expected = []
        for k in range(5):
            rec.step(rec.hold_action(), obs_time=rec.time)
            if k % 2 == 0:
                expected.append(env.render("main", 48))
        qpos = env.data.qpos.copy()
        frames = rec.render_frames(48, every=2)
        assert len(rec.states) == 5 and rec.times == pytest.approx([(k + 1) / 30 for k in range(5)])
        assert len(frames) == 3 and all((f == e).all() for f, e in zip(frames, expected))
        assert (env.data.qpos == qpos).all() and len(rec.executed) == 5  # the episode is left as it was
        rec.reset(4)
        assert rec.states == [] and rec.executed == []
    finally:
        env.close()


def test_the_response_is_the_behavioural_reaction_where_the_row_has_one():
    assert response_delay({"reaction": 0.3}) == 0.3
    assert response_delay({"reaction": 0.3, "reaction_behaviour": None}) == 0.3
    assert response_delay({"reaction": 0.3, "reaction_behaviour": 0.42}) == 0.42
    assert response_delay({"reaction": None}) is None
