"""CPU affinity: the policy server and the robot's control loop on CPUs of their own.

On one machine (a lab PC with its GPU, or this repository's CPU benchmarks) the server computes
Euler steps back to back while the robot's receiver thread waits for their frames. When a frame
is written, Linux often wakes the receiver on the CPU that wrote it, the one still busy with the
next step, and the receiver waits there for the writer's time slice: a few milliseconds at p99,
several times the cost of the frame itself (docs/serving.md, "Where the time goes"). Pinning the two
processes to disjoint CPUs removes that wait. ``faster serve --cpus`` pins the server;
:func:`pin_process` (or ``taskset``) pins the robot's process.

Linux only (``os.sched_setaffinity``); elsewhere :func:`pin_process` raises a clear error.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable, Iterator

from ..errors import InvalidArgumentError

__all__ = ["available_cpus", "parse_cpus", "pin_process", "pinned", "split_cpus"]


def parse_cpus(spec: str) -> frozenset[int]:
    """The CPUs of a list in ``taskset -c`` form: ``"1"``, ``"0,2"``, ``"2-3"``, ``"0,2-3"``."""
    cpus: set[int] = set()
    for part in str(spec).split(","):
        part = part.strip()
        lo, dash, hi = part.partition("-")
        try:
            first, last = int(lo), int(hi if dash else lo)
        except ValueError:
            raise InvalidArgumentError(f"a CPU list is like 1 or 0,2 or 2-3, got {spec!r}") from None
        if first < 0 or last < first:
            raise InvalidArgumentError(f"a CPU range runs from a CPU >= 0 up, got {part!r} in {spec!r}")
        cpus.update(range(first, last + 1))
    return frozenset(cpus)


def available_cpus() -> frozenset[int]:
    """The CPUs this process may run on (all of them where affinity is not supported)."""
    if hasattr(os, "sched_getaffinity"):
        return frozenset(os.sched_getaffinity(0))
    return frozenset(range(os.cpu_count() or 1))


def split_cpus() -> tuple[list[int], list[int]] | None:
    """A server's CPUs and its clients' on this machine, for a benchmark that runs both: the last
    CPU this process may use for the server, the others for the clients (None: fewer than two)."""
    cpus = sorted(available_cpus())
    return (cpus[-1:], cpus[:-1]) if len(cpus) >= 2 else None


def _threads(pid: int) -> list[int]:
    """The thread ids of process ``pid`` (Linux: ``/proc/PID/task``; else the process alone)."""
    try:
        return [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return [pid]


def pin_process(cpus: Iterable[int], pid: int | None = None) -> frozenset[int]:
    """Restricts every thread of process ``pid`` (None: this one) to ``cpus``; threads it starts
    later inherit the mask. Returns the mask its first thread had before.

    Raises :class:`~faster.errors.InvalidArgumentError` for an empty set, a CPU this machine
    does not have or its container does not allow, or a platform without ``os.sched_setaffinity``.
    """
    cpus = frozenset(int(c) for c in cpus)
    if not hasattr(os, "sched_setaffinity"):
        raise InvalidArgumentError("CPU pinning needs os.sched_setaffinity (Linux); use the OS's own tools here")
    if not cpus:
        raise InvalidArgumentError("pin to at least one CPU")
    count = os.cpu_count() or 1
    if max(cpus) >= count or min(cpus) < 0:
        raise InvalidArgumentError(f"CPUs {sorted(cpus)}: this machine has CPUs 0-{count - 1}")
    pid = os.getpid() if pid is None else int(pid)
    threads = _threads(pid)
    before = frozenset(os.sched_getaffinity(threads[0]))
    for tid in threads:
        try:
            os.sched_setaffinity(tid, cpus)
        except ProcessLookupError:  # a thread that ended meanwhile
            continue
        except OSError as exc:  # EINVAL: none of them in this process's cpuset (a container's limit)
            raise InvalidArgumentError(f"cannot pin to CPUs {sorted(cpus)}: {exc.strerror}") from None
    return before


@contextlib.contextmanager
def pinned(cpus: Iterable[int]) -> Iterator[frozenset[int]]:
    """This process on ``cpus`` for the block (:func:`pin_process`), then back on its mask before."""
    before = pin_process(cpus)
    try:
        yield frozenset(cpus)
    finally:
        pin_process(before)
