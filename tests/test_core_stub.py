"""python/faster/_core.pyi against the compiled faster._core: the same public names, the same kind
of each (class, function, constant; method or property), and the same parameters and defaults."""

from __future__ import annotations

import ast
import builtins
import inspect
from pathlib import Path

from faster import _core

STUB = Path(__file__).resolve().parent.parent / "python" / "faster" / "_core.pyi"
# Class attributes every class has, or that a stub leaves to `object` (repr, ...).
_IMPLICIT = {"__doc__", "__module__", "__repr__", "__dict__", "__weakref__"}


def _params(args: ast.arguments, drop_first: bool = False) -> list[tuple[str, object]]:
    """(name, default or inspect.Parameter.empty) of a stub function; a method's self/cls dropped."""
    positional = args.posonlyargs + args.args
    defaults = [inspect.Parameter.empty] * (len(positional) - len(args.defaults))
    defaults += [ast.literal_eval(d) for d in args.defaults]
    params = list(zip([a.arg for a in positional], defaults))[1 if drop_first else 0 :]
    params += [
        (a.arg, inspect.Parameter.empty if d is None else ast.literal_eval(d))
        for a, d in zip(args.kwonlyargs, args.kw_defaults)
    ]
    return params


def _runtime_params(obj, drop_first: bool) -> list[tuple[str, object]]:
    params = list(inspect.signature(obj).parameters.values())
    if drop_first:
        params = params[1:]
    return [(p.name, p.default) for p in params]


def _is_property(fn: ast.FunctionDef) -> bool:
    return any(isinstance(d, ast.Name) and d.id == "property" for d in fn.decorator_list)


def mismatches(stub_source: str, module) -> list[str]:
    """Every way the stub and the module disagree, as readable lines (empty when they match)."""
    problems = []
    tree = ast.parse(stub_source)
    stub: dict[str, ast.AST] = {}
    for node in tree.body:
        if isinstance(node, (ast.ClassDef, ast.FunctionDef)):
            stub[node.name] = node
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            stub[node.target.id] = node
        # A plain assignment (`ArrayLike = Any`) is a stub-only type alias.
    runtime = {n for n in dir(module) if not n.startswith("_")} | {"__version__"}
    problems += [f"{n}: in the module, not in the stub" for n in sorted(runtime - stub.keys())]
    problems += [f"{n}: in the stub, not in the module" for n in sorted(stub.keys() - runtime)]

    for name in sorted(runtime & stub.keys()):
        node, obj = stub[name], getattr(module, name)
        if isinstance(node, ast.AnnAssign):
            kind = getattr(builtins, ast.unparse(node.annotation), None)
            if not (isinstance(kind, type) and isinstance(obj, kind)):
                problems.append(f"{name}: stub says {ast.unparse(node.annotation)}, module has {type(obj).__name__}")
        elif isinstance(node, ast.FunctionDef):
            if isinstance(obj, type) or not callable(obj):
                problems.append(f"{name}: a function in the stub, {type(obj).__name__} in the module")
            elif _params(node.args) != _runtime_params(obj, drop_first=False):
                problems.append(f"{name}: stub {_params(node.args)} != module {_runtime_params(obj, False)}")
        else:
            if not isinstance(obj, type):
                problems.append(f"{name}: a class in the stub, {type(obj).__name__} in the module")
                continue
            problems += _class_mismatches(name, node, obj)
    return problems


def _class_mismatches(name: str, node: ast.ClassDef, cls: type) -> list[str]:
    problems = []
    members = {f.name: f for f in node.body if isinstance(f, ast.FunctionDef)}
    runtime = {k: v for k, v in vars(cls).items() if k not in _IMPLICIT}
    problems += [f"{name}.{m}: in the module, not in the stub" for m in sorted(runtime.keys() - members.keys())]
    problems += [f"{name}.{m}: in the stub, not in the module" for m in sorted(members.keys() - runtime.keys())]
    for m in sorted(runtime.keys() & members.keys()):
        fn, obj = members[m], runtime[m]
        is_getter = inspect.isgetsetdescriptor(obj) or isinstance(obj, property)
        if _is_property(fn) != is_getter:
            problems.append(
                f"{name}.{m}: {'a property' if _is_property(fn) else 'a method'} in the stub, "
                f"{type(obj).__name__} in the module"
            )
            continue
        if is_getter:
            continue
        # pyo3 gives the constructor's signature to the class; methods carry `self` first.
        got = _runtime_params(cls, drop_first=False) if m == "__new__" else _runtime_params(obj, drop_first=True)
        if _params(fn.args, drop_first=True) != got:
            problems.append(f"{name}.{m}: stub {_params(fn.args, drop_first=True)} != module {got}")
    return problems


def test_the_stub_matches_the_compiled_module():
    assert mismatches(STUB.read_text(), _core) == []


def test_the_comparison_catches_a_stale_stub():
    """The checker itself: each kind of drift from the real stub is reported."""
    good = STUB.read_text()
    assert "    def peek(self, step: int)" in good and "capacity: int = 1024" in good
    drifts = {
        "a missing method": good.replace("    def peek(self, step: int) -> npt.NDArray[np.float32] | None: ...\n", ""),
        "a stale default": good.replace("capacity: int = 1024", "capacity: int = 512"),
        "a renamed parameter": good.replace(
            "def steps_to_finalize(self, delay: int, horizon: int)", "def steps_to_finalize(self, delay: int, s: int)"
        ),
        "a method as a property": good.replace(
            "    def pending(self) -> int: ...", "    @property\n    def pending(self) -> int: ..."
        ),
        "an extra function": good + "\ndef gone() -> None: ...\n",
        "a missing constant": good.replace("HIT_TOLERANCE: float\n", ""),
        "a wrong constant type": good.replace("HIT_TOLERANCE: float", "HIT_TOLERANCE: int"),
    }
    for what, text in drifts.items():
        assert text != good, what
        assert mismatches(text, _core), f"{what} went unnoticed"
