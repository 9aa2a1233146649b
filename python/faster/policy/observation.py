"""Observations: the documented input of a policy, its validation, and its tensors.

One observation is a dict::

    {
        "images": uint8 [C, S, S, 3]   # C = num_cameras RGB images, HWC ([S, S, 3] when C = 1)
        "state":  float [state_dim]    # proprio state (and whatever task state the robot exposes)
        "prompt": str                  # optional instruction, UTF-8 (default "")
        "time":   float                # optional capture time, seconds (metadata; not a model input)
    }

The two scalars may also come as numpy scalars or 0-d arrays (the shape ``[]`` of the server's
``observation_spec``): a 0-d numeric array for ``time``, a 0-d str, bytes or object array (or
UTF-8 ``bytes``) for ``prompt``.

Validation names the field that is wrong: a missing key, an unknown key, a wrong shape or dtype,
a NaN or infinite state, a prompt that is not a string. Prompts are tokenized as UTF-8 bytes
(id = byte + 1, 0 pads) and cut at ``max_prompt_tokens`` bytes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from .. import _core
from ..errors import DTypeError, InvalidArgumentError, NonFiniteError, ShapeError
from .config import PolicyConfig

__all__ = [
    "OBSERVATION_KEYS",
    "validate_observation",
    "tokenize_prompt",
    "prompt_text",
    "observation_time",
    "example_observation",
    "observation_spec",
]

OBSERVATION_KEYS = ("images", "state", "prompt", "time")
_REQUIRED = ("images", "state")
_KEYSET = frozenset(OBSERVATION_KEYS)
_TOKEN_CACHE: dict[tuple[str, int], np.ndarray] = {}  # prompts repeat from call to call


def prompt_text(prompt: Any) -> str:
    """The prompt as a str: a str, UTF-8 ``bytes``, or a 0-d str, bytes or object array holding
    one (the shape ``[]`` the observation spec gives it, as datasets and array-building clients
    send it). Anything else raises :class:`~faster.errors.DTypeError`, an array of another
    shape :class:`~faster.errors.ShapeError`, bytes that are not UTF-8
    :class:`~faster.errors.InvalidArgumentError`."""
    if isinstance(prompt, str):
        return str(prompt)  # np.str_ too
    value = prompt
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "USO":
            raise DTypeError(f"observation['prompt'] must be a str, got an array of dtype {value.dtype}")
        if value.ndim != 0:
            raise ShapeError(
                f"observation['prompt'] must be one string (shape []), got an array of shape {list(value.shape)}"
            )
        value = value.item()
    if isinstance(value, str):
        return value
    if isinstance(value, bytes):
        try:
            return value.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise InvalidArgumentError(f"observation['prompt'] is bytes that are not UTF-8: {exc}") from None
    what = type(value).__name__ if value is prompt else f"a 0-d object array holding {type(value).__name__}"
    raise DTypeError(f"observation['prompt'] must be a str, got {what}")


def tokenize_prompt(prompt: str, max_tokens: int) -> np.ndarray:
    """int64 [max_tokens]: UTF-8 bytes + 1, zero-padded, cut at ``max_tokens`` bytes. ``prompt``
    is anything :func:`prompt_text` reads."""
    prompt = prompt_text(prompt)
    ids = np.zeros(max_tokens, dtype=np.int64)
    raw = np.frombuffer(prompt.encode("utf-8")[:max_tokens], dtype=np.uint8)
    ids[: raw.size] = raw.astype(np.int64) + 1
    return ids


def _array(value: Any, field: str) -> np.ndarray:
    if type(value) is np.ndarray and value.dtype.kind in "uif":  # the common case, fast
        return value
    if hasattr(value, "detach") and hasattr(value, "cpu"):  # a torch tensor
        value = value.detach().cpu()
        try:
            value = value.numpy()
        except TypeError:  # bfloat16 and friends have no numpy dtype
            value = value.float().numpy()
    if isinstance(value, np.ma.MaskedArray):
        raise DTypeError(f"observation[{field!r}] is a masked array; fill or drop the masked values first")
    if not isinstance(value, np.ndarray):
        try:
            value = np.asarray(value)
        except Exception as exc:
            raise DTypeError(f"observation[{field!r}] cannot be read as an array: {exc}") from None
    if value.dtype == object or value.dtype.kind in "OVSUc":
        raise DTypeError(f"observation[{field!r}] must be numeric, got dtype {value.dtype}")
    return value


def observation_time(value: Any) -> float:
    """``observation["time"]`` as a float: a finite int or float, a numpy scalar, or a 0-d
    numeric array. A bool, a string or another type raises :class:`~faster.errors.DTypeError`,
    an array of another shape :class:`~faster.errors.ShapeError`, NaN or inf
    :class:`~faster.errors.NonFiniteError`; each message starts "time must be a finite number"."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise DTypeError(f"time must be a finite number, got an array of dtype {value.dtype}")
        if value.ndim != 0:
            raise ShapeError(f"time must be a finite number (shape []), got an array of shape {list(value.shape)}")
        number = value.item()
    elif isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_)):
        number = value
    else:
        raise DTypeError(f"time must be a finite number, got {value!r}")
    try:
        t = float(number)
    except OverflowError:  # an int beyond float64
        t = math.inf
    if not math.isfinite(t):
        raise NonFiniteError(f"time must be a finite number, got {t}")
    return t


def validate_observation(obs: Mapping[str, Any], cfg: PolicyConfig) -> dict[str, np.ndarray]:
    """Checks one observation against ``cfg`` and returns its arrays.

    Returns ``{"images": uint8 [C, S, S, 3], "state": float32 [state_dim], "tokens": int64 [L]}``.
    """
    if not isinstance(obs, dict) and not isinstance(obs, Mapping):
        raise DTypeError(f"an observation must be a dict with keys {list(OBSERVATION_KEYS)}, got {type(obs).__name__}")
    if "images" not in obs or "state" not in obs:
        missing = [k for k in _REQUIRED if k not in obs]
        raise InvalidArgumentError(f"observation is missing {missing} (expected keys {list(OBSERVATION_KEYS)})")
    if len(obs) > 2 and not obs.keys() <= _KEYSET:
        unknown = sorted(str(k) for k in obs if k not in _KEYSET)
        raise InvalidArgumentError(f"observation has unknown fields {unknown} (expected keys {list(OBSERVATION_KEYS)})")

    c, s = cfg.num_cameras, cfg.image_size
    images = _array(obs["images"], "images")
    if images.dtype != np.uint8:
        raise DTypeError(f"observation['images'] must be uint8 RGB, got dtype {images.dtype}")
    if images.ndim == 3 and c == 1:
        images = images[None]
    if images.shape != (c, s, s, 3):
        raise ShapeError(
            f"observation['images']: expected shape [{c}, {s}, {s}, 3] (cameras, height, width, RGB), "
            f"got {list(images.shape)}"
        )

    state = _array(obs["state"], "state")
    if state.dtype.kind not in "fiu":  # bool ("b") is not a state
        raise DTypeError(f"observation['state'] must be numeric (float or int), got dtype {state.dtype}")
    if state.shape != (cfg.state_dim,):
        raise ShapeError(f"observation['state']: expected shape [{cfg.state_dim}], got {list(state.shape)}")
    state = np.ascontiguousarray(state, dtype=np.float32)
    try:
        _core.check_finite(state, "observation['state']")
    except NonFiniteError:
        bad = np.flatnonzero(~np.isfinite(state)).tolist()
        raise NonFiniteError(f"observation['state'] holds NaN or inf at {bad}") from None

    prompt = prompt_text(obs.get("prompt", ""))
    cacheable = len(prompt) <= 4 * cfg.max_prompt_tokens  # a huge prompt is not kept
    key = (prompt, cfg.max_prompt_tokens)
    tokens = _TOKEN_CACHE.get(key) if cacheable else None
    if tokens is None:
        tokens = tokenize_prompt(prompt, cfg.max_prompt_tokens)
        if cacheable:
            if len(_TOKEN_CACHE) >= 256:
                _TOKEN_CACHE.clear()
            _TOKEN_CACHE[key] = tokens
    if not images.flags.c_contiguous:
        images = np.ascontiguousarray(images)
    return {"images": images, "state": state, "tokens": tokens}


def example_observation(cfg: PolicyConfig, seed: int = 0, prompt: str = "reach the target") -> dict[str, Any]:
    """A valid observation of the right shapes (random image, zero state), for smoke tests."""
    rng = np.random.default_rng(seed)
    return {
        "images": rng.integers(0, 256, size=(cfg.num_cameras, cfg.image_size, cfg.image_size, 3), dtype=np.uint8),
        "state": np.zeros(cfg.state_dim, dtype=np.float32),
        "prompt": prompt,
    }


def observation_spec(config: PolicyConfig) -> dict[str, dict[str, Any]]:
    """Each observation key with its ``shape`` and ``dtype`` (``"str"`` for the prompt and
    ``"float64"`` for the optional capture time, which are scalars: a plain value, a numpy
    scalar or a 0-d array of shape ``[]``), and whether it is ``required``: what the server's
    metadata frame gives a client (:meth:`faster.Policy.observation_spec`)."""
    c, s = config.num_cameras, config.image_size
    return {
        "images": {"shape": [c, s, s, 3], "dtype": "uint8", "required": True},
        "state": {"shape": [config.state_dim], "dtype": "float32", "required": True},
        "prompt": {"shape": [], "dtype": "str", "required": False},
        "time": {"shape": [], "dtype": "float64", "required": False},
    }
