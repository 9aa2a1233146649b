"""Builds docs/api.md, the API reference, from the docstrings (`make docs`).

Every public name (a module's ``__all__``) with its signature and docstring; classes with their
public methods. ``tests/test_docs.py`` fails when the committed file is stale.
"""

from __future__ import annotations

import importlib
import inspect
import sys
from pathlib import Path

# By layer, in the package's import order (README, "Layout"; tests/test_layout.py); the
# simulator, a layer of its own between serving and training, has no page here.
LAYERS = [
    (
        "core",
        [
            ("faster", "the package: schedules, the Rust-backed sampling run and action buffer, errors"),
            ("faster.schedule", "HAS and the constant schedule"),
            ("faster.errors", "the exception hierarchy"),
        ],
    ),
    (
        "policy",
        [
            ("faster.policy.sampler", "StreamingSampler (Alg. 2)"),
            ("faster.policy.rtc", "inference-time RTC"),
            ("faster.policy.policy", "load_policy, Policy, the shipped checkpoints (also as `faster.policy`)"),
            ("faster.policy.flow", "FlowPolicy: any flow model as a policy, from an encode and a velocity function"),
            ("faster.policy.config", "PolicyConfig, presets, TrainConfig"),
            ("faster.policy.model", "the torch VLA"),
            ("faster.policy.observation", "the observation format"),
            ("faster.policy.timing", "t_VLM, t_AE"),
        ],
    ),
    (
        "runtime",
        [
            ("faster.runtime.messages", "what a robot client and its inference backend exchange"),
            ("faster.runtime.modes", "the registry of execution modes"),
            ("faster.runtime.client", "the robot client"),
            ("faster.runtime.delay", "the online delay estimate"),
            ("faster.runtime.inference", "how each mode runs the policy"),
            ("faster.runtime.batching", "continuous batching"),
            ("faster.runtime.affinity", "CPU pinning"),
            ("faster.runtime.latency", "latency profiles"),
            ("faster.runtime.virtual_clock", "inference on a virtual clock"),
            ("faster.runtime.wall_clock", "inference in real time"),
            ("faster.runtime.analysis", "the paper's reaction model"),
            ("faster.runtime.plan", "d and s of a mode"),
        ],
    ),
    (
        "serving",
        [
            ("faster.serving.protocol", "the wire format"),
            ("faster.serving.server", "the policy server (`faster serve`)"),
            ("faster.serving.metrics", "the server's Prometheus metrics (`GET /metrics`)"),
            ("faster.serving.ws_client", "websocket clients"),
            ("faster.serving.loadtest", "the server load test"),
            ("faster.serving.balancer", "nginx in front of replicas (`faster balance`)"),
        ],
    ),
    (
        "training",
        [
            ("faster.training.train", "mixed-schedule training (Alg. 1)"),
            ("faster.training.state", "the training state: checkpoints, exact resume, every rank's RNG streams"),
            ("faster.training.data", "episodes and chunks"),
            ("faster.training.dagger", "on-policy aggregation with the expert as labeler (`faster dagger`)"),
        ],
    ),
    (
        "integrations",
        [
            ("faster.integrations.lerobot.policy", "a LeRobot pi05 / SmolVLA policy as a faster.Policy (`wrap`)"),
            ("faster.integrations.lerobot.experts", "the backbone and expert calls per LeRobot architecture"),
            ("faster.integrations.lerobot.training", "Alg. 1's loss on a LeRobot policy"),
            ("faster.integrations.lerobot.trainer", "`faster train --init lerobot:DIR`"),
            ("faster.integrations.lerobot.loading", '`faster.load_policy("lerobot:DIR")`'),
            ("faster.integrations.lerobot.dataset", "LeRobotDataset v3 both ways"),
            ("faster.integrations.lerobot.tiny", "tiny offline pi05 and SmolVLA"),
        ],
    ),
    (
        "studies",
        [
            ("faster.studies.evaluation", "closed-loop evaluation (`faster eval`)"),
            ("faster.studies.demo", "`faster demo`"),
            ("faster.studies.failover", "failover through nginx in closed loop (`benches/bench_replicas.py`)"),
            ("faster.studies.video", "the demo's side-by-side episode video"),
            ("faster.studies.pilot", "the pilot study (`faster study`)"),
            ("faster.studies.openloop", "open-loop error"),
        ],
    ),
]
MODULES = [entry for _, entries in LAYERS for entry in entries]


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
        if isinstance(member, property) or (callable(member) and getattr(member, "__doc__", None)):
            out.append((name, member))
    return out


def build() -> str:
    lines = [
        "# API reference",
        "",
        "Built from the docstrings by `make docs` (`docs/build_api.py`); the docstrings cite the paper's",
        "equations (eq. N, Alg. N, Section N) so that the code can be held against them.",
        "",
    ]
    for layer, entries in LAYERS:
        lines += [f"- {layer}"] + [f"  - [`{m}`](#{m.replace('.', '')}): {what}" for m, what in entries]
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
                        lines += [
                            f"- **`{meth}{sig}`**: {first}"
                            + ("\n\n  " + rest.strip().replace("\n", "\n  ") if rest.strip() else "")
                        ]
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
