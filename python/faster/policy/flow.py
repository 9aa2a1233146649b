"""Any flow-matching policy under FASTER: a :class:`~faster.Policy` from two functions.

    import faster
    policy = faster.FlowPolicy(
        encode=lambda obs: net.backbone(obs["image"], obs["state"]),   # once per request (t_VLM)
        velocity=lambda cache, x, tau: net.expert(cache, x, tau),      # once per Euler step (t_AE)
        horizon=16, action_dim=7,
        observation_spec={"image": {"shape": [3, 64, 64], "dtype": "float32", "required": True},
                          "state": {"shape": [9], "dtype": "float32", "required": True}},
    )
    for event in policy.stream(observation, delay=2, prefix=committed, horizon=5):
        robot.queue(event.index, event.action)

This is the policy protocol the sampler, the batch engine, the server (``faster serve
--policy-factory module:function``) and the closed-loop harness take; this project's own VLA
(:class:`~faster.policy.policy.Policy`) and LeRobot's pi05 and SmolVLA
(:mod:`faster.integrations.lerobot`) are two of its implementations. The two functions:

- ``encode(batch) -> cache``: ``batch`` is a dict of tensors with a batch dimension B (each
  observation key of the spec, stacked; strings as lists), ``cache`` anything the velocity
  reads: a tensor, or tuples, lists and dicts of tensors with the batch first (``split`` and
  ``join`` take and give rows of it; pass your own for another structure);
- ``velocity(cache, x, tau) -> v``: ``x`` [B, H, D] the actions at per-token flow times ``tau``
  [B, H] (tau = 1 noise, 0 clean; Section 3.3), ``v`` the velocity of the same shape
  (``x_tau = tau * eps + (1 - tau) * a``, target ``eps - a``). Never write to ``x``.

Actions, prefixes and noise are in the model's units (``D = action_dim``, or ``model_action_dim``
when the model pads). ``max_delay`` / ``mix_p``: what its training used (Alg. 1); a policy never
trained on HAS times (``mix_p`` 0 or unknown) samples with the constant schedule by default.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._extras import requires
from ..errors import DTypeError, InvalidArgumentError, NonFiniteError, ShapeError
from ..schedule import SCHEDULES
from .policy import Policy

with requires("policy", __name__):
    import torch

__all__ = ["FlowPolicy", "FlowSpec", "split_rows", "join_rows", "batch_of"]

_DTYPES = {"float32", "float64", "float16", "int64", "int32", "uint8", "bool", "str"}


@dataclass(frozen=True)
class FlowSpec:
    """What the sampler, the server and the harness read of a policy's network (the role of
    :class:`~faster.policy.config.PolicyConfig` for this project's own VLA)."""

    architecture: str
    horizon: int
    action_dim: int
    model_action_dim: int
    num_steps: int
    alpha: float
    u0: float | None
    relative_action_dims: int = 0
    #: The cameras' square size in pixels, where the policy takes images of one (what a
    #: simulator renders for it); None: no such camera.
    image_size: int | None = None


def split_rows(cache: Any, n: int) -> list[Any]:
    """The ``n`` rows (batch 1 each) of a cache of tensors, tuples, lists and dicts, batch first."""
    if isinstance(cache, torch.Tensor):
        return [cache[i : i + 1] for i in range(n)]
    if isinstance(cache, Mapping):
        parts = {k: split_rows(v, n) for k, v in cache.items()}
        return [{k: parts[k][i] for k in cache} for i in range(n)]
    if isinstance(cache, (tuple, list)):
        parts = [split_rows(v, n) for v in cache]
        return [type(cache)(p[i] for p in parts) for i in range(n)]
    return [cache] * n  # a value shared by every row


def batch_of(cache: Any) -> int | None:
    """The rows of a cache: its first tensor's leading size (or its ``batch``), None if it has none."""
    if isinstance(cache, torch.Tensor):
        return int(cache.shape[0])
    size = getattr(cache, "batch", None)
    if isinstance(size, int):
        return size
    values = cache.values() if isinstance(cache, Mapping) else cache if isinstance(cache, (tuple, list)) else ()
    for value in values:
        size = batch_of(value)
        if size is not None:
            return size
    return None


def join_rows(rows: list[Any]) -> Any:
    """One batch of rows :func:`split_rows` gave (or :meth:`FlowPolicy.encode_batch` made)."""
    first = rows[0]
    if len(rows) == 1:
        return first
    if isinstance(first, torch.Tensor):
        return torch.cat(rows)
    if isinstance(first, Mapping):
        return {k: join_rows([r[k] for r in rows]) for k in first}
    if isinstance(first, (tuple, list)):
        return type(first)(join_rows([r[i] for r in rows]) for i in range(len(first)))
    return first


class FlowPolicy(Policy):
    """A flow policy from ``encode`` and ``velocity`` functions (see the module).

    ``observation_spec``: each observation key with its ``shape`` (without the batch dimension;
    -1 for any length), ``dtype`` (numpy's name, or ``"str"``) and ``required``: requests are
    checked against it and the server's metadata frame gives it to clients (``time``, the
    optional capture time, is always allowed). ``schedules``: the sampling schedules it runs
    (:data:`faster.schedule.SCHEDULES`; the server refuses others by name). ``module``: the
    torch module behind the functions, moved to ``device`` and put in eval mode. ``image_size``:
    the square camera size it takes (the closed-loop harness renders the simulator's cameras at
    it). ``split`` /
    ``join``: a cache's rows and one batch of rows (default :func:`split_rows` /
    :func:`join_rows`: tensors, tuples, lists and dicts of them, batch first).
    """

    observation_keys = None  # every key of the spec goes to encode

    def __init__(
        self,
        encode: Callable[[dict[str, Any]], Any],
        velocity: Callable[[Any, Any, Any], Any],
        *,
        horizon: int,
        action_dim: int,
        observation_spec: Mapping[str, Mapping[str, Any]],
        num_steps: int = 10,
        alpha: float = 0.6,
        u0: float | None = None,
        model_action_dim: int | None = None,
        max_delay: int | None = None,
        mix_p: float | None = None,
        schedules: tuple[str, ...] = SCHEDULES,
        name: str = "flow-policy",
        image_size: int | None = None,
        module: Any = None,
        device: str | torch.device = "cpu",
        split: Callable[[Any, int], list[Any]] | None = None,
        join: Callable[[list[Any]], Any] | None = None,
        rtc_beta: float = 5.0,
        meta: dict[str, Any] | None = None,
    ):
        if not callable(encode) or not callable(velocity):
            raise InvalidArgumentError("encode and velocity must be callables: encode(batch), velocity(cache, x, tau)")
        unknown = [s for s in schedules if s not in SCHEDULES]
        if unknown or not schedules:
            raise InvalidArgumentError(f"schedules must be a non-empty subset of {list(SCHEDULES)}, got {schedules}")
        self._spec_in = _checked_spec(observation_spec)
        self._encode_fn, self._velocity_fn = encode, velocity
        self._split, self._join = split or split_rows, join or join_rows
        self.device = torch.device(device)
        self.model = module.to(self.device).eval() if module is not None else None
        self.schedules = tuple(schedules)
        dm = int(model_action_dim or action_dim)
        if int(horizon) < 2 or int(action_dim) < 1 or dm < int(action_dim):
            raise InvalidArgumentError(
                f"horizon >= 2, action_dim >= 1, model_action_dim >= action_dim; got {horizon}, {action_dim}, {dm}"
            )
        self._flow = FlowSpec(
            name, int(horizon), int(action_dim), dm, int(num_steps), float(alpha), u0, image_size=image_size
        )
        info = dict(meta or {})
        # mix_p unknown: a model never trained on HAS times, sampled with the constant schedule
        info.setdefault("train_config", {"max_delay": max_delay, "mix_p": 0.0 if mix_p is None else mix_p})
        self._init_sampling(int(horizon), int(num_steps), float(alpha), u0, info, rtc_beta)

    @property
    def config(self) -> FlowSpec:
        return self._flow

    @property
    def model_action_dim(self) -> int:
        return self._flow.model_action_dim

    def observation_spec(self) -> dict[str, dict[str, Any]]:
        spec = {k: dict(v) for k, v in self._spec_in.items()}
        spec.setdefault("time", {"shape": [], "dtype": "float64", "required": False})
        return spec

    # ------------------------------------------------------------------ the model's side (hooks)
    def check_observation(self, observation: Mapping[str, Any]) -> dict[str, Any]:
        """The observation checked against the spec, as tensors with a batch dimension of 1 on
        the policy's device (strings as one-item lists); a clear error naming the key: a
        missing required key, an unknown one, a wrong shape or dtype, NaN or inf."""
        if not isinstance(observation, Mapping):
            raise DTypeError(
                f"an observation is a dict with keys {list(self._spec_in)}, got {type(observation).__name__}"
            )
        missing = [k for k, v in self._spec_in.items() if v.get("required") and k not in observation]
        if missing:
            raise InvalidArgumentError(f"observation is missing {missing} (the policy's spec: {list(self._spec_in)})")
        unknown = sorted(str(k) for k in observation if k not in self._spec_in and k != "time")
        if unknown:
            raise InvalidArgumentError(
                f"observation has unknown fields {unknown} (the policy's spec: {list(self._spec_in)})"
            )
        out: dict[str, Any] = {}
        for key, spec in self._spec_in.items():
            if key in observation:
                out[key] = self._checked_value(key, observation[key], spec)
        return out

    def _checked_value(self, key: str, value: Any, spec: Mapping[str, Any]) -> Any:
        if spec["dtype"] == "str":
            if not isinstance(value, str):
                raise DTypeError(f"observation[{key!r}] must be a str, got {type(value).__name__}")
            return [value]
        if isinstance(value, torch.Tensor):
            value = value.detach().cpu().numpy()
        a = np.asarray(value)
        if a.dtype.kind in "OUSV" or a.dtype.kind == "c":
            raise DTypeError(f"observation[{key!r}] must be a {spec['dtype']} array, got dtype {a.dtype}")
        want = [int(n) for n in spec["shape"]]
        if a.ndim != len(want) or any(w not in (-1, n) for w, n in zip(want, a.shape)):
            raise ShapeError(f"observation[{key!r}]: expected shape {want}, got {list(a.shape)}")
        kind = np.dtype(spec["dtype"]).kind
        if kind == "b" and a.dtype.kind != "b" or kind in "iu" and a.dtype.kind not in "iub":
            raise DTypeError(f"observation[{key!r}] must be {spec['dtype']}, got dtype {a.dtype}")
        a = np.ascontiguousarray(a, dtype=spec["dtype"])
        if kind == "f" and not np.isfinite(a).all():
            raise NonFiniteError(f"observation[{key!r}] holds NaN or inf")
        return torch.from_numpy(a).unsqueeze(0).to(self.device)

    def _model_rows(self, rows: torch.Tensor, arrays: dict[str, Any]) -> torch.Tensor:
        pad = self._flow.model_action_dim - rows.shape[-1]
        return torch.nn.functional.pad(rows, (0, pad)).to(self.device) if pad else rows.to(self.device)

    def _action_map(self, arrays: dict[str, Any]):
        dim = self._flow.action_dim

        def actions(a: np.ndarray) -> np.ndarray:  # a: a view of the sampler's buffer
            return np.array(a[..., :dim], dtype=np.float32)

        return actions

    def _encode(self, arrays: dict[str, Any], grad_ready: bool) -> Any:
        if grad_ready:  # plain tensors (not inference tensors): RTC differentiates through the expert
            with torch.inference_mode(False), torch.no_grad():
                return self._encode_fn(arrays)
        with torch.inference_mode():
            return self._encode_fn(arrays)

    def encode_batch(self, arrays: list[dict[str, Any]]) -> list[Any]:
        batch = {k: _stack([a[k] for a in arrays]) for k in arrays[0]}
        with torch.inference_mode():
            cache = self._encode_fn(batch)
        return self._split(cache, len(arrays))

    def velocity_fn(self, cache: Any, grad_ready: bool = False):
        fn, join = self._velocity_fn, self._join
        rows = batch_of(cache)
        repeated: dict[int, Any] = {}  # K samples of one observation (BID): its cache K times, made once

        def velocity(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
            single = x.ndim == 2
            xb, tb = (x.unsqueeze(0), tau.unsqueeze(0)) if single else (x, tau)
            c = cache
            if rows == 1 and xb.shape[0] > 1:
                c = repeated.get(xb.shape[0])
                if c is None:
                    c = repeated[xb.shape[0]] = join([cache] * xb.shape[0])
            with nullcontext() if grad_ready else torch.inference_mode():
                v = fn(c, xb, tb)
            return v[0] if single and isinstance(v, torch.Tensor) and v.ndim == 3 else v

        return velocity

    def velocity_batch(self, caches: list[Any], x: Any, tau: Any) -> torch.Tensor:
        if not isinstance(x, torch.Tensor):
            x, tau = torch.stack(list(x)), torch.stack(list(tau))
        with torch.inference_mode():
            return self._velocity_fn(self._join(caches), x, tau)

    def example_observation(self, seed: int = 0) -> dict[str, Any]:
        """An observation of the spec's shapes (random floats, zero integers, -1 lengths as 4)."""
        rng = np.random.default_rng(seed)
        out: dict[str, Any] = {}
        for key, spec in self._spec_in.items():
            if spec["dtype"] == "str":
                out[key] = ""
                continue
            shape = [4 if int(n) == -1 else int(n) for n in spec["shape"]]
            kind = np.dtype(spec["dtype"]).kind
            a = rng.standard_normal(shape) if kind == "f" else np.zeros(shape)
            out[key] = a.astype(spec["dtype"]) if kind != "b" else np.ones(shape, bool)
        return out


def _stack(values: list[Any]) -> Any:
    """One batch of the rows' values of a key: tensors concatenated, lists joined, others listed."""
    if isinstance(values[0], torch.Tensor):
        return torch.cat(values)
    if isinstance(values[0], list):
        return [v for value in values for v in value]
    return list(values)


def _checked_spec(spec: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    if not isinstance(spec, Mapping) or not spec:
        raise InvalidArgumentError("observation_spec: a non-empty map of keys to {shape, dtype, required}")
    out = {}
    for key, entry in spec.items():
        if not isinstance(key, str) or not isinstance(entry, Mapping):
            raise InvalidArgumentError(f"observation_spec[{key!r}] must map a string to {{shape, dtype, required}}")
        dtype = entry.get("dtype")
        if dtype not in _DTYPES:
            raise InvalidArgumentError(
                f"observation_spec[{key!r}]: dtype must be one of {sorted(_DTYPES)}, got {dtype!r}"
            )
        shape = list(entry.get("shape", []))
        if not all(isinstance(n, int) and (n > 0 or n == -1) for n in shape) or (dtype == "str" and shape):
            raise InvalidArgumentError(f"observation_spec[{key!r}]: shape must list sizes > 0 or -1, got {shape}")
        out[key] = {"shape": shape, "dtype": dtype, "required": bool(entry.get("required", True))}
    return out
