"""Builds docs/api.md, the API reference, from the docstrings (`make docs`).

Every public name (a module's ``__all__``) with its signature and docstring; classes with their
public methods. ``tests/test_docs.py`` fails when the committed file is stale.
"""

from __future__ import annotations

import importlib
import inspect
import sys
from pathlib import Path

MODULES = [
    ("faster", "the package: schedules, the Rust-backed sampling run and action buffer, errors"),
    ("faster.schedule", "HAS and the constant schedule"),
    ("faster.sampler", "StreamingSampler (Alg. 2)"),
    ("faster.rtc", "inference-time RTC"),
    ("faster.policy", "load_policy, Policy"),
    ("faster.config", "PolicyConfig, presets, TrainConfig"),
    ("faster.model", "the torch VLA"),
    ("faster.observation", "the observation format"),
    ("faster.train", "mixed-schedule training (Alg. 1)"),
    ("faster.data", "episodes and chunks"),
    ("faster.dagger", "on-policy aggregation with the expert as labeler (`faster dagger`)"),
    ("faster.timing", "t_VLM, t_AE"),
    ("faster.analysis", "the paper's reaction model"),
    ("faster.latency", "latency profiles"),
    ("faster.client", "the robot client"),
    ("faster.delay", "the online delay estimate"),
    ("faster.inference", "how each mode runs the policy"),
    ("faster.virtual_clock", "inference on a virtual clock"),
    ("faster.wall_clock", "inference in real time"),
    ("faster.evaluation", "closed-loop evaluation (`faster eval`)"),
    ("faster.protocol", "the wire format"),
    ("faster.server", "the policy server (`faster serve`)"),
    ("faster.ws_client", "websocket clients"),
    ("faster.loadtest", "the server load test"),
    ("faster.demo", "`faster demo`"),
    ("faster.video", "the demo's side-by-side episode video"),
    ("faster.pilot", "the pilot study (`faster study`)"),
    ("faster.openloop", "open-loop error"),
    ("faster.errors", "the exception hierarchy"),
]


def _signature(obj) -> str:
    try:
        return str(inspect.signature(obj))
    except (TypeError, ValueError):
        text = getattr(obj, "__text_signature__", None)
        return text.replace("$self, ", "").replace("$self", "") if text else "(...)"


def _doc(obj) -> str:
    doc = inspect.getdoc(obj)
    return doc.strip() if doc else "(no docstring)"


def _public_methods(cls) -> list[tuple[str, object]]:
    """Public methods and properties, inherited ones from faster's own bases included."""
    members: dict[str, object] = {}
    for base in reversed(cls.__mro__):
        if base is cls or (getattr(base, "__module__", "") or "").startswith("faster"):
            members.update(base.__dict__)
    out = []
    for name, member in members.items():
        if name.startswith("_") and name != "__init__":
            continue
        if isinstance(member, (staticmethod, classmethod)):
            member = member.__func__
        if isinstance(member, property):
            out.append((name, member))
        elif callable(member) and getattr(member, "__doc__", None):
            out.append((name, member))
    return out


def build() -> str:
    lines = ["# API reference", "",
             "Built from the docstrings by `make docs` (`docs/build_api.py`); the docstrings cite the paper's",
             "equations (eq. N, Alg. N, Section N) so that the code can be held against them.", ""]
    lines += [f"- [`{m}`](#{m.replace('.', '')}): {what}" for m, what in MODULES]
    for mod_name, _ in MODULES:
        mod = importlib.import_module(mod_name)
        lines += ["", f"## {mod_name}", "", _doc(mod), ""]
        names = list(getattr(mod, "__all__", []))
        for name in names:
            obj = getattr(mod, name)
            if inspect.ismodule(obj):
                continue
            owner = getattr(obj, "__module__", None) if (inspect.isclass(obj) or callable(obj)) else None
            if mod_name == "faster" and owner and owner.startswith("faster.") and not owner.startswith("faster._core"):
                lines.append(f"- `faster.{name}`: see [`{owner}`](#{owner.replace('.', '')})")
                continue
            if inspect.isclass(obj):
                lines += [f"### class `{name}{_signature(obj)}`", "", _doc(obj), ""]
                for meth, member in _public_methods(obj):
                    if isinstance(member, property):
                        lines += [f"- **`{meth}`** (property): {_doc(member).splitlines()[0]}"]
                    else:
                        sig = _signature(member).replace("(self, ", "(").replace("(self)", "()")
                        first, _, rest = _doc(member).partition("\n")
                        lines += [f"- **`{meth}{sig}`**: {first}" + (f"\n\n  " + rest.strip().replace("\n", "\n  ")
                                                                     if rest.strip() else "")]
                lines.append("")
            elif callable(obj) and not getattr(obj, "__origin__", None):
                lines += [f"### `{name}{_signature(obj)}`", "", _doc(obj), ""]
            else:
                lines += [f"- `{name}` = `{obj!r}`" if len(repr(obj)) < 120 else f"- `{name}`", ""]
    return "\n".join(lines).rstrip() + "\n"


def main() -> int:
    out = Path(__file__).resolve().parent / "api.md"
    out.write_text(build())
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
