"""A feature whose optional dependency is missing says which extra installs it (issue 15).

A missing package is simulated with ``sys.modules[name] = None`` (for it and every submodule
already imported), which makes ``import name`` raise ModuleNotFoundError as an absent package
does; the faster module under test is dropped from ``sys.modules`` so that it runs its imports
again.
"""

import importlib
import sys
from pathlib import Path

import pytest

import faster
import faster.cli
from faster._extras import EXTRAS, requires
from faster.errors import FasterError, MissingExtraError

ROOT = Path(__file__).resolve().parent.parent


def _uninstall(monkeypatch, package: str) -> None:
    for name in [m for m in sys.modules if m == package or m.startswith(package + ".")] + [package]:
        monkeypatch.setitem(sys.modules, name, None)


def _fresh(monkeypatch, *modules: str) -> None:
    """Forget ``modules`` (faster's), so that the next import executes them again."""
    for name in modules:
        monkeypatch.delitem(sys.modules, name, raising=False)
        parent, _, attr = name.rpartition(".")
        if parent in sys.modules:
            monkeypatch.delattr(sys.modules[parent], attr, raising=False)


def _check(err: MissingExtraError, feature: str, extra: str, package: str) -> None:
    assert isinstance(err, FasterError) and isinstance(err, ImportError)
    assert (err.feature, err.extra, err.name) == (feature, extra, package)
    assert str(err) == (
        f"{feature} needs the '{extra}' extra: pip install 'faster-vla[{extra}]' (no module named '{package}')"
    )


@pytest.mark.parametrize(
    "package, module, extra",
    [
        ("msgpack", "faster.serving.protocol", "serve"),
        ("websockets", "faster.serving.server", "serve"),
        ("websockets", "faster.serving.ws_client", "serve"),
        ("torch", "faster.policy.model", "policy"),
        ("safetensors", "faster.policy.checkpoint", "policy"),
        ("mujoco", "faster.sim.arm", "sim"),
    ],
)
def test_importing_a_module_without_its_extra_names_the_extra(monkeypatch, package, module, extra):
    pytest.importorskip(package)  # the module imports cleanly where it is installed
    importlib.import_module(module)
    _uninstall(monkeypatch, package)
    _fresh(monkeypatch, module)
    with pytest.raises(MissingExtraError) as err:
        importlib.import_module(module)
    _check(err.value, module, extra, package)


def test_plotting_without_matplotlib_names_the_plot_extra(monkeypatch):
    from faster._plotting import pyplot

    _uninstall(monkeypatch, "matplotlib")
    with pytest.raises(MissingExtraError) as err:
        pyplot("faster.studies.pilot.plot")
    _check(err.value, "faster.studies.pilot.plot", "plot", "matplotlib")


def test_the_command_line_names_the_command_and_the_extra_in_one_line(monkeypatch, capsys):
    _uninstall(monkeypatch, "msgpack")
    _fresh(monkeypatch, "faster.serving.server", "faster.serving.protocol")
    assert faster.cli.main(["serve", "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert err == (
        "faster: error: faster serve needs the 'serve' extra: "
        "pip install 'faster-vla[serve]' (no module named 'msgpack')\n"
    )


def test_other_import_errors_go_through_unchanged(monkeypatch):
    with pytest.raises(ModuleNotFoundError) as err, requires("plot", "x"):  # a module of no extra
        import faster_no_such_module  # noqa: F401
    assert not isinstance(err.value, MissingExtraError)
    pytest.importorskip("tqdm")
    # a part missing from a package that is installed
    with pytest.raises(ModuleNotFoundError) as err, requires("policy", "x"):
        import tqdm.no_such_submodule  # noqa: F401
    assert not isinstance(err.value, MissingExtraError) and err.value.name == "tqdm.no_such_submodule"
    with pytest.raises(ValueError, match="unknown extra"), requires("gpu", "x"):
        pass


def test_the_extras_table_matches_pyproject():
    tomllib = pytest.importorskip("tomllib")
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert set(EXTRAS) == set(extras) - {"test"}
    for name, imports in EXTRAS.items():
        assert len(imports) == len(extras[name]), name  # one import name per requirement
    assert faster.MissingExtraError is MissingExtraError
