"""Checkpoints: a directory with ``config.json`` and ``model.safetensors``.

``config.json``::

    {"format": "faster-policy", "version": 1,
     "policy": {...PolicyConfig fields...},
     "meta": {...free-form: training command, data, seeds, metrics...}}

``model.safetensors`` holds every parameter and buffer of :class:`~faster.policy.model.PolicyNet`,
including the normalization statistics (``state_mean``, ``state_std``, ``action_mean``,
``action_std``). Loading rebuilds the network from the config and checks that the tensors'
names, shapes and dtypes match it exactly, naming each one that does not. No pickle anywhere.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .._extras import requires

with requires("policy", __name__):
    import torch
    from safetensors import SafetensorError
    from safetensors.torch import load_file, save_file

from ..errors import CheckpointError, FasterError
from .config import PolicyConfig
from .model import PolicyNet

__all__ = ["save_checkpoint", "load_checkpoint", "read_config", "FORMAT", "VERSION"]

FORMAT = "faster-policy"
VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"


_STATS = ("state_mean", "state_std", "action_mean", "action_std")
_HALF = (torch.float16, torch.bfloat16)


def save_checkpoint(
    path: str | Path,
    model: PolicyNet,
    meta: dict[str, Any] | None = None,
    state_dict: dict[str, torch.Tensor] | None = None,
    dtype: torch.dtype = torch.float32,
) -> Path:
    """Writes ``model`` (or ``state_dict``, e.g. EMA weights) and its config to directory ``path``.

    ``dtype=torch.float16`` (or bfloat16) stores the weights at half size; the normalization
    statistics stay float32 and loading casts everything back to float32.
    """
    out = Path(path)
    if meta is not None and not isinstance(meta, dict):
        raise CheckpointError(f"checkpoint meta must be a dict, got {type(meta).__name__}")
    try:
        doc_text = json.dumps(
            {"format": FORMAT, "version": VERSION, "policy": model.cfg.to_dict(), "meta": meta or {}},
            indent=2,
            sort_keys=True,
        )
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint meta is not JSON-serializable: {exc}") from None
    out.mkdir(parents=True, exist_ok=True)
    tensors = {}
    for k, v in (state_dict or model.state_dict()).items():
        v = v.detach().cpu()
        if dtype != torch.float32 and v.is_floating_point() and k not in _STATS:
            v = v.to(dtype)
        tensors[k] = v.contiguous()
    tmp = out / (WEIGHTS_FILE + ".tmp")
    save_file(tensors, str(tmp), metadata={"format": FORMAT, "version": str(VERSION)})
    tmp.replace(out / WEIGHTS_FILE)
    tmpc = out / (CONFIG_FILE + ".tmp")
    tmpc.write_text(doc_text)
    tmpc.replace(out / CONFIG_FILE)
    return out


def read_config(path: str | Path) -> tuple[PolicyConfig, dict[str, Any]]:
    """The (PolicyConfig, meta) of checkpoint directory ``path``."""
    p = Path(path)
    cfg_path = p / CONFIG_FILE
    if not p.is_dir():
        raise CheckpointError(f"checkpoint {p} is not a directory (expected {CONFIG_FILE} and {WEIGHTS_FILE} in it)")
    if not cfg_path.is_file():
        raise CheckpointError(f"checkpoint {p} has no {CONFIG_FILE}")
    try:
        doc = json.loads(cfg_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{cfg_path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else doc
        raise CheckpointError(f"{cfg_path}: 'format' must be {FORMAT!r}, got {got!r}")
    if doc.get("version") != VERSION:
        raise CheckpointError(f"{cfg_path}: unsupported version {doc.get('version')!r} (this faster reads {VERSION})")
    if not isinstance(doc.get("policy"), dict):
        raise CheckpointError(f"{cfg_path}: missing the 'policy' config object")
    try:
        cfg = PolicyConfig.from_dict(doc["policy"])
    except (FasterError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{cfg_path}: bad 'policy' config: {exc}") from None
    meta = doc.get("meta") or {}
    if not isinstance(meta, dict):
        raise CheckpointError(f"{cfg_path}: 'meta' must be an object, got {type(meta).__name__}")
    return cfg, dict(meta)


def check_state_dict(model: PolicyNet, tensors: dict[str, torch.Tensor], source: str) -> None:
    """Raises CheckpointError naming every missing, unexpected or mis-shaped tensor."""
    expected = model.state_dict()
    problems = []
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing:
        problems.append(f"missing tensors {missing[:8]}{' ...' if len(missing) > 8 else ''}")
    if unexpected:
        problems.append(f"unexpected tensors {unexpected[:8]}{' ...' if len(unexpected) > 8 else ''}")
    for name in sorted(set(expected) & set(tensors)):
        want, got = expected[name], tensors[name]
        if tuple(got.shape) != tuple(want.shape):
            problems.append(f"{name!r} has shape {list(got.shape)}, the config expects {list(want.shape)}")
        elif got.dtype != want.dtype and not (
            got.dtype in _HALF and want.dtype == torch.float32 and name not in _STATS
        ):
            problems.append(f"{name!r} has dtype {got.dtype}, expected {want.dtype}")
        elif got.is_floating_point() and not bool(torch.isfinite(got).all()):
            problems.append(f"{name!r} holds NaN or inf")
        elif name.endswith("_std") and not bool((got > 0).all()):
            problems.append(f"{name!r} (a normalization scale) must be > 0 everywhere")
    if problems:
        raise CheckpointError(f"{source} does not match its config: " + "; ".join(problems))


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[PolicyNet, dict[str, Any]]:
    """Rebuilds the network of checkpoint ``path`` (validated) in eval mode on ``device``."""
    cfg, meta = read_config(path)
    weights = Path(path) / WEIGHTS_FILE
    if not weights.is_file():
        raise CheckpointError(f"checkpoint {path} has no {WEIGHTS_FILE}")
    try:
        tensors = load_file(str(weights))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{weights}: not a readable safetensors file ({exc})") from None
    try:
        model = PolicyNet(cfg)
    except (RuntimeError, ValueError, OverflowError, MemoryError) as exc:
        raise CheckpointError(f"{path}: cannot build the network of its config: {exc}") from None
    check_state_dict(model, tensors, str(weights))
    model.load_state_dict({k: (v.float() if v.dtype in _HALF else v) for k, v in tensors.items()})
    return model.to(device).eval(), meta
