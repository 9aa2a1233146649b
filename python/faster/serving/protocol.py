"""The wire format between a policy server and its robot clients (docs/design.md section 6).

openpi's websocket protocol, which any ``openpi-client`` speaks, extended for streaming:

- every frame is a binary msgpack map; numpy arrays travel as openpi's map
  ``{b"__ndarray__": True, b"data": raw C-order bytes, b"dtype": dtype.str, b"shape": [...]}``
  (numpy scalars as ``{b"__npgeneric__": True, b"data", b"dtype"}``). Object, void and complex
  dtypes are refused, on both sides; nothing is ever pickled.
- on connect the server sends one metadata frame (:func:`metadata`);
- a request is an observation map (``images``, ``state``, ``prompt``, ``time``) plus optional
  control fields: ``stream`` (bool), ``delay`` d, ``action_prefix`` [d, A] (prefix
  conditioning), ``horizon`` s (early stop once ``[d, d + s)`` are final), ``schedule``
  (``"has"``, ``"constant"``, ``"rtc"``), ``request_id`` (echoed back), ``seed``;
- chunk mode (the default; openpi's): one reply ``{"actions": [n, A], "valid": n, ...}``
  holding only final actions (all H of them, or ``[0, d + s)`` after an early stop);
- streaming mode: zero or more ``{"type": "partial", "request_id", "indices", "actions",
  "finalized_at"}`` frames (the absolute chunk indices carried, the server's Unix time at which
  each was final), then one ``{"type": "final", "request_id", "valid", "timing"}``. An action
  that is not final is never sent.
- a bad request gets ``{"type": "error", "error": {"code", "message"}, "request_id"}``
  (:class:`ErrorCode`); the connection and the server stay up;
- ``{"cancel": request_id}`` drops that request (waiting, or at its next Euler step); a
  cancelled request gets no more frames.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from .._extras import requires

with requires("serve", __name__):
    import msgpack

from ..errors import DTypeError, InvalidArgumentError, NonFiniteError, ProtocolError, ShapeError

__all__ = ["PROTOCOL", "ErrorCode", "ProtocolError", "packb", "unpackb", "metadata", "observation_spec",
           "InferenceRequest", "parse_request", "error_frame", "code_for", "CONTROL_FIELDS", "SCHEDULES"]

PROTOCOL = "faster/1"
SCHEDULES = ("has", "constant", "rtc")
CONTROL_FIELDS = ("stream", "delay", "action_prefix", "horizon", "schedule", "request_id", "seed")
_REFUSED_KINDS = "OVc"  # object, void (structured/raw) and complex: as openpi


class ErrorCode(str, enum.Enum):
    """The ``code`` of an error frame."""

    BAD_FRAME = "bad_frame"          # not msgpack, or trailing bytes
    TEXT_FRAME = "text_frame"        # a text frame (the protocol is binary)
    TOO_LARGE = "too_large"          # over the server's max message size
    BAD_TYPE = "bad_type"            # not a map, or a field of the wrong type
    BAD_ARRAY = "bad_array"          # an ndarray map that is malformed, refused or inconsistent
    MISSING_FIELD = "missing_field"
    UNKNOWN_FIELD = "unknown_field"
    BAD_SHAPE = "bad_shape"
    BAD_DTYPE = "bad_dtype"
    NON_FINITE = "non_finite"
    BAD_DELAY = "bad_delay"          # delay and action_prefix disagree, or d outside [0, H)
    BAD_ARGUMENT = "bad_argument"
    QUEUE_FULL = "queue_full"        # too many requests of this client waiting
    INTERNAL = "internal"            # the server failed (the message says how); not the client's fault


def code_for(exc: Exception) -> ErrorCode:
    """The error code for a :class:`~faster.errors.FasterError` raised by a check."""
    if isinstance(exc, ShapeError):
        return ErrorCode.BAD_SHAPE
    if isinstance(exc, DTypeError):
        return ErrorCode.BAD_DTYPE
    if isinstance(exc, NonFiniteError):
        return ErrorCode.NON_FINITE
    return ErrorCode.BAD_ARGUMENT


# ------------------------------------------------------------------------------ msgpack + numpy
def _pack_default(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REFUSED_KINDS:
        raise DTypeError(f"arrays of dtype {obj.dtype} are not sent (object, void and complex are refused)")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise DTypeError(f"cannot send an object of type {type(obj).__name__}")


def _get(obj: Mapping, key: str) -> Any:
    return obj[key.encode()] if key.encode() in obj else obj.get(key)


def _dtype(value: Any) -> np.dtype:
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    if not isinstance(value, str):
        raise ProtocolError(ErrorCode.BAD_ARRAY, f"an ndarray's dtype must be a string, got {type(value).__name__}")
    try:
        dtype = np.dtype(value)
    except (TypeError, ValueError):
        raise ProtocolError(ErrorCode.BAD_ARRAY, f"unknown dtype {value!r}") from None
    if dtype.kind in _REFUSED_KINDS or dtype.hasobject:
        raise ProtocolError(ErrorCode.BAD_ARRAY, f"dtype {value!r} is refused (object, void and complex are not accepted)")
    return dtype


def _unpack_hook(obj: dict) -> Any:
    is_array = b"__ndarray__" in obj or "__ndarray__" in obj
    if not is_array and b"__npgeneric__" not in obj and "__npgeneric__" not in obj:
        return obj
    if is_array:
        keys = {k.decode() if isinstance(k, bytes) else k for k in obj}
        if keys != {"__ndarray__", "data", "dtype", "shape"}:
            raise ProtocolError(ErrorCode.BAD_ARRAY, f"an ndarray map has keys __ndarray__, data, dtype, shape; got {sorted(keys)}")
        data, shape, dtype = _get(obj, "data"), _get(obj, "shape"), _dtype(_get(obj, "dtype"))
        if not isinstance(data, bytes):
            raise ProtocolError(ErrorCode.BAD_ARRAY, f"an ndarray's data must be bytes, got {type(data).__name__}")
        if (not isinstance(shape, (list, tuple)) or len(shape) > 32
                or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)):
            raise ProtocolError(ErrorCode.BAD_ARRAY, f"an ndarray's shape must be a list of ints >= 0, got {shape!r}")
        count = math.prod(shape)
        if count * dtype.itemsize != len(data):
            raise ProtocolError(ErrorCode.BAD_ARRAY, f"an ndarray of shape {list(shape)} and dtype {dtype.str} needs "
                                                     f"{count * dtype.itemsize} bytes, got {len(data)}")
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()  # writable, owns its memory
    dtype, data = _dtype(_get(obj, "dtype")), _get(obj, "data")
    try:
        return dtype.type(data)
    except (TypeError, ValueError, OverflowError):
        raise ProtocolError(ErrorCode.BAD_ARRAY, f"a numpy scalar of dtype {dtype.str} cannot hold {data!r}") from None


def packb(obj: Any) -> bytes:
    """msgpack with openpi's numpy encoding."""
    return msgpack.packb(obj, default=_pack_default, use_bin_type=True)


def unpackb(data: bytes | bytearray | memoryview) -> Any:
    """The inverse of :func:`packb`; anything that is not a well-formed frame raises
    :class:`ProtocolError` (``bad_frame`` or ``bad_array``)."""
    try:
        return msgpack.unpackb(data, object_hook=_unpack_hook, raw=False, strict_map_key=False)
    except ProtocolError:
        raise
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as exc:
        raise ProtocolError(ErrorCode.BAD_FRAME, f"not a msgpack frame: {exc}") from None


def error_frame(code: ErrorCode, message: str, request_id: Any = None) -> bytes:
    """A packed error frame ``{"type": "error", "error": {"code", "message"}, "request_id"}``."""
    return packb({"type": "error", "error": {"code": ErrorCode(code).value, "message": message},
                  "request_id": request_id})


# --------------------------------------------------------------------------------- metadata
def observation_spec(config) -> dict[str, dict[str, Any]]:
    """Each observation key with its ``shape`` and ``dtype`` (``"str"`` for the prompt and
    ``"float64"`` for the optional capture time, which are scalars: a plain value, a numpy
    scalar or a 0-d array of shape ``[]``)."""
    c, s = config.num_cameras, config.image_size
    return {
        "images": {"shape": [c, s, s, 3], "dtype": "uint8", "required": True},
        "state": {"shape": [config.state_dim], "dtype": "float32", "required": True},
        "prompt": {"shape": [], "dtype": "str", "required": False},
        "time": {"shape": [], "dtype": "float64", "required": False},
    }


def metadata(policy, name: str, control_rate: float, profile: str | None, max_message_bytes: int) -> dict[str, Any]:
    """The frame the server sends on connect."""
    cfg = policy.config
    return {
        "protocol": PROTOCOL, "model": name, "action_dim": cfg.action_dim, "horizon": cfg.horizon,
        "steps": cfg.num_steps, "schedule": policy.default_schedule, "schedules": list(SCHEDULES),
        "alpha": cfg.alpha, "control_rate": control_rate, "max_delay": policy.max_trained_delay,
        "observation_spec": observation_spec(cfg), "control_fields": list(CONTROL_FIELDS),
        "latency_profile": profile, "max_message_bytes": max_message_bytes,
    }


# --------------------------------------------------------------------------------- requests
@dataclass(frozen=True)
class InferenceRequest:
    """A checked request: the observation, and how to run it."""

    observation: dict[str, Any]
    stream: bool
    schedule: str
    delay: int
    prefix: np.ndarray | None
    horizon: int | None
    request_id: Any
    seed: int | None


def _int(msg: Mapping, key: str, low: int, high: int | None = None) -> int | None:
    v = msg.get(key)
    if v is None:
        return None
    if isinstance(v, np.integer):
        v = int(v)
    if isinstance(v, bool) or not isinstance(v, int):
        raise ProtocolError(ErrorCode.BAD_TYPE, f"{key} must be an int, got {type(v).__name__}")
    if v < low or (high is not None and v > high):
        code = ErrorCode.BAD_DELAY if key == "delay" else ErrorCode.BAD_ARGUMENT
        raise ProtocolError(code, f"{key} must lie in [{low}, {high}], got {v}")
    return v


def parse_request(msg: Any, policy) -> InferenceRequest:
    """Checks a decoded request against the policy; every refusal is a :class:`ProtocolError`."""
    from ..policy.observation import OBSERVATION_KEYS, observation_time, validate_observation

    if not isinstance(msg, dict):
        raise ProtocolError(ErrorCode.BAD_TYPE, f"a request is a msgpack map, got {type(msg).__name__}")
    bad_keys = [k for k in msg if not isinstance(k, str)]
    if bad_keys:
        raise ProtocolError(ErrorCode.BAD_TYPE, f"request keys must be strings, got {bad_keys[:3]!r}")
    request_id = msg.get("request_id")
    if request_id is not None and (isinstance(request_id, bool) or not isinstance(request_id, (int, str))
                                   or (isinstance(request_id, str) and len(request_id) > 128)):
        raise ProtocolError(ErrorCode.BAD_TYPE, "request_id must be an int or a string of at most 128 characters")
    unknown = sorted(k for k in msg if k not in OBSERVATION_KEYS and k not in CONTROL_FIELDS)
    if unknown:
        raise ProtocolError(ErrorCode.UNKNOWN_FIELD, f"unknown fields {unknown}; a request has the observation keys "
                                                     f"{list(OBSERVATION_KEYS)} and the control fields {list(CONTROL_FIELDS)}")
    missing = [k for k in ("images", "state") if k not in msg]
    if missing:
        raise ProtocolError(ErrorCode.MISSING_FIELD, f"the request is missing {missing}")
    cfg = policy.config
    stream = msg.get("stream", False)
    if not isinstance(stream, bool):
        raise ProtocolError(ErrorCode.BAD_TYPE, f"stream must be a bool, got {type(stream).__name__}")
    schedule = msg.get("schedule", policy.default_schedule)
    if not isinstance(schedule, str) or schedule not in SCHEDULES:
        raise ProtocolError(ErrorCode.BAD_ARGUMENT, f"schedule must be one of {list(SCHEDULES)}, got {schedule!r}")
    if msg.get("time") is not None:
        try:
            observation_time(msg["time"])  # a number, a numpy scalar or a 0-d array (the spec's shape [])
        except InvalidArgumentError as exc:
            raise ProtocolError(ErrorCode.BAD_TYPE, str(exc)) from None
    seed = _int(msg, "seed", 0, 2 ** 63 - 1)
    prefix = msg.get("action_prefix")
    if prefix is not None:
        if not isinstance(prefix, np.ndarray):
            raise ProtocolError(ErrorCode.BAD_TYPE, f"action_prefix must be an ndarray [d, {cfg.action_dim}], "
                                                    f"got {type(prefix).__name__}")
        if prefix.dtype.kind != "f":
            raise ProtocolError(ErrorCode.BAD_DTYPE, f"action_prefix must be float, got dtype {prefix.dtype}")
        if prefix.ndim != 2 or prefix.shape[1] != cfg.action_dim:
            raise ProtocolError(ErrorCode.BAD_SHAPE, f"action_prefix: expected shape [d, {cfg.action_dim}], "
                                                     f"got {list(prefix.shape)}")
        if not np.isfinite(prefix).all():
            raise ProtocolError(ErrorCode.NON_FINITE, "action_prefix holds NaN or inf")
        if schedule != "rtc" and len(prefix) >= cfg.horizon:
            raise ProtocolError(ErrorCode.BAD_DELAY, f"action_prefix has {len(prefix)} rows: the delay must be below "
                                                     f"the horizon {cfg.horizon}")
    delay = _int(msg, "delay", 0, cfg.horizon - 1)
    if delay is None:
        delay = 0 if prefix is None or schedule == "rtc" else len(prefix)
    if delay > 0 and prefix is None:
        raise ProtocolError(ErrorCode.BAD_DELAY, f"delay {delay} needs action_prefix: the {delay} actions executed "
                                                 "during inference")
    if prefix is not None:
        if schedule == "rtc" and len(prefix) < delay:
            raise ProtocolError(ErrorCode.BAD_DELAY, f"rtc guides toward the previous chunk's overlap: action_prefix "
                                                     f"needs at least delay = {delay} rows, got {len(prefix)}")
        if schedule != "rtc" and len(prefix) != delay:
            raise ProtocolError(ErrorCode.BAD_DELAY, f"action_prefix has {len(prefix)} rows but delay is {delay}: "
                                                     "they must match")
    horizon = _int(msg, "horizon", 1, cfg.horizon - delay)
    observation = {k: msg[k] for k in OBSERVATION_KEYS if k in msg}
    try:
        validate_observation(observation, cfg)
    except InvalidArgumentError as exc:
        raise ProtocolError(code_for(exc), str(exc)) from None
    return InferenceRequest(observation, stream, schedule, delay,
                            None if prefix is None or (delay == 0 and schedule != "rtc") else prefix.astype(np.float32),
                            horizon, request_id, seed)
