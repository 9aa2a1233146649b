"""The `faster` console command."""

import subprocess
import sys

import faster.cli


def test_demo_prints_the_schedule_and_stream(capsys):
    assert faster.cli.main(["schedule-demo", "--horizon", "12", "--delay", "1", "--execution-horizon", "3"]) == 0
    out = capsys.readouterr().out
    grid = [line for line in out.splitlines() if line.strip().startswith("1  1.00  |")]
    # HAS: the first valid action (index 1, after one prefix action) is final after step 1.
    assert grid[0].split("|")[1].split()[:3] == ["P", "#", "."]
    # Constant: nothing is final after step 1.
    assert "#" not in grid[1]
    summary = out.strip().splitlines()[-2:]
    assert summary[0].split()[:2] == ["HAS", "1"]
    assert summary[1].split()[:2] == ["constant", "10"]


def test_bad_arguments_exit_with_a_message():
    proc = subprocess.run([sys.executable, "-m", "faster", "schedule", "--delay", "20"], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "delay" in proc.stderr and "Traceback" not in proc.stderr


def test_train_and_presets_commands(tmp_path, capsys):
    import pytest

    pytest.importorskip("torch")
    out = tmp_path / "ck"
    args = [
        "train",
        "--data",
        "synthetic",
        "--out",
        str(out),
        "--preset",
        "tiny",
        "--steps",
        "4",
        "--batch-size",
        "4",
        "--synthetic-episodes",
        "4",
        "--val-every",
        "2",
        "--val-batches",
        "1",
        "--no-progress",
    ]
    assert faster.cli.main(args) == 0
    assert "trained 4 steps" in capsys.readouterr().out
    assert (out / "config.json").is_file() and (out / "model.safetensors").is_file()
    assert faster.cli.main(["presets", "tiny", "ae-heavy", "--repeats", "3"]) == 0
    rows = {line.split()[0]: line.split() for line in capsys.readouterr().out.splitlines()[2:]}
    assert rows["tiny"][1] == "cached" and rows["ae-heavy"][1] == "joint"
    assert all(float(v) > 0 for v in rows["tiny"][4:8])
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "faster",
            "train",
            "--data",
            str(tmp_path / "none"),
            "--out",
            str(tmp_path / "x"),
            "--preset",
            "tiny",
            "--steps",
            "1",
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "not a dataset" in proc.stderr and "Traceback" not in proc.stderr
