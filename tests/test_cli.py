"""The `faster` console command."""

import subprocess
import sys

import faster.cli


def test_demo_prints_the_schedule_and_stream(capsys):
    assert faster.cli.main(["demo", "--horizon", "12", "--delay", "1", "--execution-horizon", "3"]) == 0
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
