"""The wheel a stranger installs: ``maturin build`` makes one wheel of the distribution
``faster-vla`` for the stable ABI (tagged ``cp310-abi3``, pyo3's ``abi3-py310``), and it works in
a clean venv, apart from this checkout and its editable install, on the oldest Python that
requires-python admits (3.10, where one is found) and on the one running the tests.

The wheel is built once per session into a temporary folder, with the repo's cargo target dir
(``maturin build`` never touches ``python/faster/_core*.so``, which ``maturin develop`` wrote).
The install is offline (``--no-index --no-deps``): the Rust core runs without numpy, so its
check needs nothing else. ``import faster`` needs numpy, the one dependency: taken from a local
wheelhouse (``$FASTER_WHEELHOUSE``, ``/opt/wheels``) or else PyPI; with neither, that test skips.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
DIST = "faster_vla"  # pyproject.toml [project] name "faster-vla", normalized as wheel filenames spell it
ABI = "cp310-abi3"
NUMPY = "numpy>=1.24"  # pyproject.toml [project] dependencies
_RUN = {"capture_output": True, "text": True}
WHEELHOUSES = [p for p in (os.environ.get("FASTER_WHEELHOUSE"), "/opt/wheels") if p and Path(p).is_dir()]


def _maturin() -> str | None:
    here = Path(sys.executable).parent / "maturin"  # the venv's pinned one (requirements-dev.txt) first
    return str(here) if here.exists() else shutil.which("maturin")


def _clean_env(**extra: str) -> dict[str, str]:
    """The environment of a stranger's shell: no PYTHONPATH, no user site, no active venv."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env.update(PYTHONNOUSERSITE="1", PIP_DISABLE_PIP_VERSION_CHECK="1", **extra)
    return env


def _python_310() -> str | None:
    """A CPython 3.10 (the abi3 floor): python3.10 on PATH, else one of pyenv's installed 3.10s."""
    root = os.environ.get("PYENV_ROOT") or str(Path.home() / ".pyenv")
    for exe in [shutil.which("python3.10"), *sorted(glob.glob(f"{root}/versions/3.10*/bin/python3"))]:
        if not exe:
            continue
        try:
            out = subprocess.run([exe, "-c", "import sys; print(sys.version_info[:2] == (3, 10))"], **_RUN, timeout=30)
        except (OSError, subprocess.SubprocessError):
            continue
        if out.returncode == 0 and out.stdout.strip() == "True":
            return exe
    return None


# On a 3.10 the two are one case (the running Python).
_PYTHONS = {
    "py310": _python_310,
    f"py{sys.version_info.major}{sys.version_info.minor}": lambda: sys.executable,
}


def _run(cmd: list[str], timeout: float, **kw) -> subprocess.CompletedProcess:
    out = subprocess.run(cmd, **_RUN, timeout=timeout, **kw)
    assert out.returncode == 0, f"{' '.join(map(str, cmd))} failed ({out.returncode}):\n{out.stdout}\n{out.stderr}"
    return out


@pytest.fixture(scope="session")
def wheel(tmp_path_factory) -> Path:
    maturin = _maturin()
    if maturin is None:
        pytest.skip("maturin is not installed (requirements-dev.txt pins it)")
    out = tmp_path_factory.mktemp("wheel")
    # --locked: the versions of Cargo.lock, as `make test-rust` builds with.
    cmd = [maturin, "build", "--release", "--locked", "--out", str(out), "--interpreter", sys.executable]
    _run(cmd, timeout=600, cwd=ROOT, env=_clean_env(CARGO_TARGET_DIR=str(ROOT / "target")))
    wheels = list(out.glob("*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


@pytest.fixture(scope="session", params=list(_PYTHONS))
def venv(request, wheel, tmp_path_factory) -> Path:
    """A clean venv (no system site-packages) of one Python with the wheel installed, offline."""
    base = _PYTHONS[request.param]()
    if base is None:
        pytest.skip(f"no CPython {request.param} found (python3.10 on PATH or pyenv's versions/3.10*)")
    env = tmp_path_factory.mktemp(f"venv-{request.param}")
    _run([base, "-m", "venv", str(env)], timeout=120, env=_clean_env())
    python = env / "bin" / "python"
    _run([str(python), "-m", "pip", "install", "--quiet", "--no-index", "--no-deps", str(wheel)], 120, env=_clean_env())
    return env


def test_the_wheel_is_faster_vla_for_the_stable_abi(wheel):
    name, version, python_tag, abi_tag, platform = wheel.name.removesuffix(".whl").split("-")
    assert name == DIST, wheel.name
    assert f"{python_tag}-{abi_tag}" == ABI, wheel.name
    names = zipfile.ZipFile(wheel).namelist()
    assert "faster/_core.abi3.so" in names, [n for n in names if "_core" in n]
    # A stale version-specific build in python/faster (from an older `maturin develop`) must not ride along.
    assert not [n for n in names if n.startswith("faster/_core.cpython-")]
    metadata = zipfile.ZipFile(wheel).read(f"{DIST}-{version}.dist-info/METADATA").decode()
    assert "Name: faster-vla\n" in metadata and "Requires-Python: >=3.10\n" in metadata
    assert f"Requires-Dist: {NUMPY}\n" in metadata


# Loads the installed extension alone (not the package, whose __init__ imports numpy) and runs the
# core: a HAS schedule for H = 8, N = 4, and its sampling run's newly final indices per step.
_CORE_ONLY = """
import importlib.util, json, sys, sysconfig, pathlib
path = pathlib.Path(sysconfig.get_paths()["platlib"]) / "faster" / "_core.abi3.so"
spec = importlib.util.spec_from_file_location("faster._core", path)
core = importlib.util.module_from_spec(spec)
spec.loader.exec_module(core)
run = core.SamplingRun(core.Schedule("has", 8, 4))
steps = []
while not run.done:
    steps.append(run.advance())
print(json.dumps({"version": core.__version__, "file": core.__file__, "steps": steps, "numpy": "numpy" in sys.modules}))
"""


def test_the_rust_core_runs_in_a_clean_venv_without_numpy(venv):
    out = _run([str(venv / "bin" / "python"), "-c", _CORE_ONLY], timeout=60, cwd=venv, env=_clean_env())
    got = json.loads(out.stdout)
    assert got["file"].startswith(str(venv)), got["file"]
    assert got["version"] == _version()
    assert got["steps"] == [[0], [1], [2, 3], [4, 5, 6, 7]]  # faster.reference's finalize steps for H = 8, N = 4
    assert not got["numpy"]


# The package as a user imports it: the Rust core against faster.reference (the same math in plain
# numpy), a numpy array through euler_step, a core error raised as faster's own exception.
_PACKAGE = """
import json, numpy as np, faster
s = faster.HorizonAwareSchedule(8, 4)
x = np.zeros((8, 2), np.float32)
faster.euler_step(x, np.ones((8, 2), np.float32), np.full(8, -0.25, np.float32))
try:
    faster.HorizonAwareSchedule(0, 4)
    error = None
except faster.InvalidArgumentError as exc:
    error = type(exc).__name__
print(json.dumps({
    "version": faster.__version__,
    "file": faster.__file__,
    "hit_times_match": bool(np.allclose(s.hit_times(), faster.reference.hit_times(8, 4))),
    "euler": x.tolist(),
    "error": error,
}))
"""


def test_import_faster_and_the_console_script_work_in_a_clean_venv(venv):
    python = venv / "bin" / "python"
    _install_numpy(python)
    out = _run([str(python), "-c", _PACKAGE], timeout=60, cwd=venv, env=_clean_env())
    got = json.loads(out.stdout)
    assert got["file"].startswith(str(venv)), got["file"]  # the wheel's copy, not this checkout's
    assert got["version"] == _version()
    assert got["hit_times_match"]
    assert got["euler"] == [[-0.25, -0.25]] * 8
    assert got["error"] == "InvalidArgumentError"
    out = _run([str(venv / "bin" / "faster"), "schedule", "--horizon", "8", "--steps", "4"], 60, env=_clean_env())
    assert out.stdout.startswith("HorizonAwareSchedule(horizon=8, steps=4, alpha=0.6, u0=0.75)\n"), out.stdout


def _version() -> str:
    """The workspace's version (Cargo.toml), which the extension reports as faster.__version__."""
    import tomllib  # 3.11+: the dev venv's Python is 3.12+ (the Makefile's PYTHON)

    return tomllib.loads((ROOT / "Cargo.toml").read_text())["workspace"]["package"]["version"]


def _install_numpy(python: Path) -> None:
    """numpy into the venv: from a local wheelhouse when one has it, else from PyPI; skip if neither."""
    pip = [str(python), "-m", "pip", "install", "--quiet", "--only-binary=:all:"]
    links = [a for d in WHEELHOUSES for a in ("--find-links", d)]
    if (
        links
        and subprocess.run([*pip, "--no-index", *links, NUMPY], **_RUN, timeout=120, env=_clean_env()).returncode == 0
    ):
        return
    out = subprocess.run([*pip, "--retries", "0", "--timeout", "20", NUMPY], **_RUN, timeout=180, env=_clean_env())
    if out.returncode != 0:
        why = (out.stderr.strip().splitlines() or [f"exit {out.returncode}"])[-1]
        pytest.skip(f"no numpy wheel (local wheelhouses: {WHEELHOUSES or 'none'}) and PyPI is unreachable: {why}")
