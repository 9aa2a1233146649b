"""What a measurement ran on, for its results file: the CPU model, the cores, the date (the docs
render a timing's machine from there, never from the machine that builds them)."""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; else :func:`platform.processor`; else "unknown")."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine(**extra) -> dict:
    """``{"cpu", "cores", "date", **extra}``: the machine of a measurement made now."""
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "date": time.strftime("%Y-%m-%d"), **extra}


def describe(m: dict) -> str:
    """``AMD EPYC, 2 cores, 2026-12-23``: a results file's machine in words."""
    return f"{m['cpu']}, {m['cores']} cores, {m['date']}"
