"""CPU pinning (faster.runtime.affinity; faster serve --cpus)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from faster.errors import InvalidArgumentError
from faster.runtime.affinity import available_cpus, parse_cpus, pin_process, pinned, split_cpus

linux = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="CPU affinity is Linux's")


def test_a_cpu_list_is_read_as_taskset_writes_it():
    assert parse_cpus("1") == {1}
    assert parse_cpus("0,2-4") == {0, 2, 3, 4}
    assert parse_cpus(" 3 , 1 ") == {1, 3}
    for bad in ("", "x", "1,", "-1", "3-1", "1-x"):
        with pytest.raises(InvalidArgumentError, match="CPU"):
            parse_cpus(bad)


@linux
def test_pinning_moves_every_thread_and_the_block_gives_the_mask_back():
    import threading

    cpus = sorted(available_cpus())
    before = os.sched_getaffinity(0)
    started = threading.Event()
    stop = threading.Event()
    seen: dict[str, set[int]] = {}

    def worker() -> None:
        started.set()
        stop.wait(10)
        seen["worker"] = os.sched_getaffinity(0)

    t = threading.Thread(target=worker)
    t.start()
    started.wait(10)
    try:
        with pinned({cpus[-1]}) as on:  # the thread started before the pin moves too
            assert on == {cpus[-1]} and os.sched_getaffinity(0) == {cpus[-1]}
            stop.set()
            t.join(10)
    finally:
        stop.set()
    assert seen["worker"] == {cpus[-1]}
    assert os.sched_getaffinity(0) == before


@linux
def test_another_process_is_pinned_by_its_pid():
    cpus = sorted(available_cpus())
    child = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE)
    try:
        before = pin_process({cpus[0]}, child.pid)
        assert os.sched_getaffinity(child.pid) == {cpus[0]} and before == set(cpus)
    finally:
        child.communicate(b"", timeout=10)


@linux
def test_a_cpu_the_machine_lacks_or_none_is_a_clear_error_and_changes_nothing():
    before = os.sched_getaffinity(0)
    with pytest.raises(InvalidArgumentError, match="this machine has CPUs"):
        pin_process({os.cpu_count() + 3})
    with pytest.raises(InvalidArgumentError, match="at least one"):
        pin_process(set())
    assert os.sched_getaffinity(0) == before


@linux
def test_faster_serve_cpus_pins_the_server_and_says_so():
    from faster.studies.demo import ServerProcess

    cpu = sorted(available_cpus())[-1]
    with ServerProcess("reaction", cpus=str(cpu), extra=["--max-batch", "2"]) as srv:
        assert srv.info["cpus"] == [cpu]
        threads = os.listdir(f"/proc/{srv.proc.pid}/task")
        assert len(threads) > 1  # the interpreter's and torch's: all of them pinned
        assert all(os.sched_getaffinity(int(t)) == {cpu} for t in threads)
    bad = subprocess.run(
        [sys.executable, "-m", "faster", "serve", "--port", "0", "--cpus", "0-x"], capture_output=True, text=True
    )
    assert bad.returncode != 0 and "a CPU list is like" in bad.stderr


def test_a_benchmark_splits_the_cpus_between_its_server_and_its_clients():
    cpus = available_cpus()
    split = split_cpus()
    if len(cpus) < 2:
        assert split is None
        return
    server, clients = split
    assert server == [max(cpus)] and set(clients) == cpus - {max(cpus)}
