"""`faster demo`: servers in child processes drive the MuJoCo arm in real time (issue 6)."""

import json

import faster.cli


def test_the_demo_runs_the_arm_over_websockets_and_writes_its_outputs(tmp_path, capsys):
    from PIL import Image

    out = tmp_path / "demo"
    assert faster.cli.main(["demo", "--modes", "async,faster", "--episodes", "1", "--out", str(out),
                            "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "xvla-4060" in printed and "websocket clock" in printed
    result = json.loads((out / "demo.json").read_text())
    a, f = result["modes"]["async"], result["modes"]["faster"]
    assert (a["d"], a["s"]) == (12, 12) and (f["d"], f["s"]) == (5, 10)  # planned from the X-VLA/4060 profile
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
