"""The wire format between a policy server and its robot clients (docs/design.md section 6).

openpi's websocket protocol, which any ``openpi-client`` speaks, extended for streaming:

- every frame is a binary msgpack map; numpy arrays travel as openpi's map
  ``{b"__ndarray__": True, b"data": raw C-order bytes, b"dtype": dtype.str, b"shape": [...]}``
  (numpy scalars as ``{b"__npgeneric__": True, b"data", b"dtype"}``). Object, void and complex
  dtypes are refused, on both sides; nothing is ever pickled.
- on connect the server sends one metadata frame (:class:`MetadataFrame`);
- a request (:class:`RequestFrame`) is an observation map (``images``, ``state``, ``prompt``,
  ``time``) plus optional control fields: ``stream`` (bool), ``delay`` d, ``action_prefix``
  [d, A] (prefix conditioning), ``horizon`` s (early stop once ``[d, d + s)`` are final),
  ``schedule`` (``"has"``, ``"constant"``, ``"rtc"``, ``"rtc-sg"``), ``request_id`` (echoed back), ``seed``;
- chunk mode (the default; openpi's): one reply ``{"type": "final", "actions": [n, A], "valid": n,
  ...}`` (:class:`FinalFrame`) holding only final actions (all H of them, or ``[0, d + s)``
  after an early stop);
- streaming mode: zero or more ``{"type": "partial", "request_id", "indices", "actions",
  "finalized_at"}`` frames (:class:`PartialFrame`: the absolute chunk indices carried, the
  server's Unix time at which each was final), then one ``{"type": "final", "request_id",
  "valid", "timing"}``. An action that is not final is never sent.
- a bad request gets ``{"type": "error", "error": {"code", "message"}, "request_id"}``
  (:class:`ErrorFrame`, :class:`ErrorCode`); the connection and the server stay up;
- ``{"cancel": request_id}`` (:class:`CancelFrame`) drops that request (waiting, or at its next
  Euler step); a cancelled request gets no more frames.

Each frame is a frozen dataclass with ``to_map()`` / ``encode()`` (the bytes on the wire) and a
checking ``from_map()``; :func:`decode_client_frame` and :func:`decode_server_frame` turn bytes
into frames, so a frame is built and read in this module only. A malformed frame, a missing or
unknown field raises :class:`ProtocolError` (:class:`FrameError` on the server) with its code.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from .._extras import requires

with requires("serve", __name__):
    import msgpack

from .._checks import (
    check_delay,
    check_execution_horizon,
    check_prefix_finite,
    check_prefix_given,
    check_prefix_rows,
    check_prefix_shape,
)
from ..errors import DTypeError, InvalidArgumentError, NonFiniteError, ProtocolError, ShapeError
from ..policy.observation import observation_spec as observation_spec  # re-exported: the metadata's spec
from ..schedule import SCHEDULES, sampling_schedule

__all__ = [
    "PROTOCOL",
    "ErrorCode",
    "ProtocolError",
    "FrameError",
    "packb",
    "unpackb",
    "observation_spec",
    "metadata",
    "MetadataFrame",
    "PartialFrame",
    "encode_partial",
    "FinalFrame",
    "ReplyTiming",
    "ErrorFrame",
    "RequestFrame",
    "CancelFrame",
    "ServerFrame",
    "ClientFrame",
    "decode_server_frame",
    "decode_client_frame",
    "InferenceRequest",
    "parse_request",
    "code_for",
    "CONTROL_FIELDS",
    "POLICY_FIELDS",
    "SCHEDULES",
    "check_control",
]

# 2: the metadata lists the served policies; a request may name one. 3: each policy lists its
# schedules, and a request's observation keys are its policy's (observation_spec).
PROTOCOL = "faster/3"
CONTROL_FIELDS = (
    "stream",
    "delay",
    "action_prefix",
    "horizon",
    "schedule",
    "request_id",
    "seed",
    "policy",
    "step",
    "timing",
)
_REFUSED_KINDS = "OVc"  # object, void (structured/raw) and complex: as openpi


class ErrorCode(str, enum.Enum):
    """The ``code`` of an error frame."""

    BAD_FRAME = "bad_frame"  # not msgpack, or trailing bytes
    TEXT_FRAME = "text_frame"  # a text frame (the protocol is binary)
    TOO_LARGE = "too_large"  # over the server's max message size
    BAD_TYPE = "bad_type"  # not a map, or a field of the wrong type
    BAD_ARRAY = "bad_array"  # an ndarray map that is malformed, refused or inconsistent
    MISSING_FIELD = "missing_field"
    UNKNOWN_FIELD = "unknown_field"
    BAD_SHAPE = "bad_shape"
    BAD_DTYPE = "bad_dtype"
    NON_FINITE = "non_finite"
    BAD_DELAY = "bad_delay"  # delay and action_prefix disagree, or d outside [0, H)
    BAD_ARGUMENT = "bad_argument"
    QUEUE_FULL = "queue_full"  # too many requests of this client waiting
    INTERNAL = "internal"  # the server failed (the message says how); not the client's fault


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
        return _ndarray_map(obj)
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise DTypeError(f"cannot send an object of type {type(obj).__name__}")


def _ndarray_map(a: np.ndarray) -> dict:
    """openpi's map of an array (``tobytes`` is C order whatever the array's layout)."""
    return {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": list(a.shape)}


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
        raise ProtocolError(
            ErrorCode.BAD_ARRAY, f"dtype {value!r} is refused (object, void and complex are not accepted)"
        )
    return dtype


def _unpack_hook(obj: dict) -> Any:
    is_array = b"__ndarray__" in obj or "__ndarray__" in obj
    if not is_array and b"__npgeneric__" not in obj and "__npgeneric__" not in obj:
        return obj
    if is_array:
        keys = {k.decode() if isinstance(k, bytes) else k for k in obj}
        if keys != {"__ndarray__", "data", "dtype", "shape"}:
            raise ProtocolError(
                ErrorCode.BAD_ARRAY, f"an ndarray map has keys __ndarray__, data, dtype, shape; got {sorted(keys)}"
            )
        data, shape, dtype = _get(obj, "data"), _get(obj, "shape"), _dtype(_get(obj, "dtype"))
        if not isinstance(data, bytes):
            raise ProtocolError(ErrorCode.BAD_ARRAY, f"an ndarray's data must be bytes, got {type(data).__name__}")
        if (
            not isinstance(shape, (list, tuple))
            or len(shape) > 32
            or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)
        ):
            raise ProtocolError(ErrorCode.BAD_ARRAY, f"an ndarray's shape must be a list of ints >= 0, got {shape!r}")
        count = math.prod(shape)
        if count * dtype.itemsize != len(data):
            raise ProtocolError(
                ErrorCode.BAD_ARRAY,
                f"an ndarray of shape {list(shape)} and dtype {dtype.str} needs "
                f"{count * dtype.itemsize} bytes, got {len(data)}",
            )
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


# --------------------------------------------------------------------------------- metadata
# ------------------------------------------------------------------------------ field checks
def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _valid_request_id(v: Any) -> bool:
    return v is None or (isinstance(v, int) and not isinstance(v, bool)) or (isinstance(v, str) and len(v) <= 128)


def _check_request_id(v: Any) -> Any:
    if not _valid_request_id(v):
        raise ProtocolError(ErrorCode.BAD_TYPE, "request_id must be an int or a string of at most 128 characters")
    return v


def _check_map(msg: Any, kind: str, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> None:
    """``msg`` is a map with string keys, every key in ``required`` and no key outside
    ``required + optional``."""
    if not isinstance(msg, dict):
        raise ProtocolError(ErrorCode.BAD_TYPE, f"a {kind} frame is a msgpack map, got {type(msg).__name__}")
    bad_keys = [k for k in msg if not isinstance(k, str)]
    if bad_keys:
        raise ProtocolError(ErrorCode.BAD_TYPE, f"{kind} frame keys must be strings, got {bad_keys[:3]!r}")
    unknown = sorted(k for k in msg if k not in required and k not in optional)
    if unknown:
        raise ProtocolError(
            ErrorCode.UNKNOWN_FIELD, f"unknown fields {unknown} in a {kind} frame; it has {list(required + optional)}"
        )
    missing = [k for k in required if k not in msg]
    if missing:
        raise ProtocolError(ErrorCode.MISSING_FIELD, f"the {kind} frame is missing {missing}")


def _want(kind: str, key: str, value: Any, ok: bool, what: str) -> Any:
    if not ok:
        raise ProtocolError(ErrorCode.BAD_TYPE, f"{kind} frame: {key} must be {what}, got {type(value).__name__}")
    return value


def _array(kind: str, key: str, value: Any, kinds: str, ndim: int) -> np.ndarray:
    """An ndarray field of dtype kind in ``kinds`` and ``ndim`` dimensions."""
    if not isinstance(value, np.ndarray):
        raise ProtocolError(ErrorCode.BAD_TYPE, f"{kind} frame: {key} must be an ndarray, got {type(value).__name__}")
    if value.dtype.kind not in kinds:
        raise ProtocolError(ErrorCode.BAD_DTYPE, f"{kind} frame: {key} has dtype {value.dtype}")
    if value.ndim != ndim:
        raise ProtocolError(
            ErrorCode.BAD_SHAPE, f"{kind} frame: {key} must have {ndim} dimension(s), got shape {list(value.shape)}"
        )
    return value


def _int(value: Any, key: str, low: int | None = None, high: int | None = None) -> int | None:
    """``value`` as an int in ``[low, high]`` (None stays None; ``low`` None: any int)."""
    if value is None:
        return None
    if isinstance(value, np.integer):
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError(ErrorCode.BAD_TYPE, f"{key} must be an int, got {type(value).__name__}")
    if low is not None and (value < low or (high is not None and value > high)):
        code = ErrorCode.BAD_DELAY if key == "delay" else ErrorCode.BAD_ARGUMENT
        bounds = f"lie in [{low}, {high}]" if high is not None else f"be >= {low}"
        raise ProtocolError(code, f"{key} must {bounds}, got {value}")
    return value


def _refuse(code: ErrorCode, check: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """``check(*args, **kwargs)`` (a :mod:`faster._checks` check), its refusal as a
    :class:`ProtocolError` with ``code``."""
    try:
        return check(*args, **kwargs)
    except InvalidArgumentError as exc:
        raise ProtocolError(code, str(exc)) from None


# ------------------------------------------------------------------------- server -> client
POLICY_FIELDS = ("action_dim", "horizon", "steps", "schedule", "schedules", "max_delay", "observation_spec")
"""What the metadata frame says of each served policy (``policies``)."""


@dataclass(frozen=True)
class MetadataFrame:
    """The frame the server sends on connect (openpi's ``get_server_metadata()``): the served
    model, its H (``horizon``), N (``steps``), default and accepted schedules, the HAS
    ``alpha`` (eq. 5), the control rate, the largest trained delay d (``max_delay``), the
    observation spec, the request's control fields, the emulated latency profile and the
    largest frame it reads. ``policies``: every policy the server serves, by the name a request
    gives in ``policy`` (:data:`POLICY_FIELDS` of each); the fields above are those of the
    first, the default (``model`` is its name)."""

    protocol: str
    model: str
    action_dim: int
    horizon: int
    steps: int
    schedule: str
    schedules: tuple[str, ...]
    alpha: float
    control_rate: float
    max_delay: int | None
    observation_spec: dict[str, dict[str, Any]]
    control_fields: tuple[str, ...]
    latency_profile: str | None
    max_message_bytes: int
    policies: dict[str, dict[str, Any]] = field(default_factory=dict)

    def to_map(self) -> dict[str, Any]:
        """The frame as the map on the wire (and as openpi's client returns it)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["schedules"], out["control_fields"] = list(self.schedules), list(self.control_fields)
        out["policies"] = {k: dict(v) for k, v in self.policies.items()}
        return out

    def encode(self) -> bytes:
        return packb(self.to_map())

    @classmethod
    def from_map(cls, msg: Any) -> MetadataFrame:
        names = tuple(f.name for f in fields(cls))
        if isinstance(msg, dict) and "protocol" in msg and msg["protocol"] != PROTOCOL:
            raise ProtocolError(
                ErrorCode.BAD_ARGUMENT, f"the server speaks {msg['protocol']!r}; this client speaks {PROTOCOL!r}"
            )
        _check_map(msg, "metadata", names)
        k = "metadata"
        for key in ("model", "schedule"):
            _want(k, key, msg[key], isinstance(msg[key], str), "a string")
        for key in ("action_dim", "horizon", "steps", "max_message_bytes"):
            _want(k, key, msg[key], _is_int(msg[key]) and msg[key] > 0, "an int > 0")
        for key in ("alpha", "control_rate"):
            _want(k, key, msg[key], _is_number(msg[key]), "a number")
        for key in ("schedules", "control_fields"):
            _want(
                k,
                key,
                msg[key],
                isinstance(msg[key], (list, tuple)) and all(isinstance(v, str) for v in msg[key]),
                "a list of strings",
            )
        _want(k, "max_delay", msg["max_delay"], msg["max_delay"] is None or _is_int(msg["max_delay"]), "an int or nil")
        _want(
            k,
            "latency_profile",
            msg["latency_profile"],
            msg["latency_profile"] is None or isinstance(msg["latency_profile"], str),
            "a string or nil",
        )
        _want(k, "observation_spec", msg["observation_spec"], isinstance(msg["observation_spec"], dict), "a map")
        policies = msg["policies"]
        _want(
            k,
            "policies",
            policies,
            isinstance(policies, dict)
            and all(
                isinstance(n, str) and isinstance(v, dict) and set(v) == set(POLICY_FIELDS) for n, v in policies.items()
            ),
            f"a map of policy names to maps of {list(POLICY_FIELDS)}",
        )
        return cls(**{**msg, "schedules": tuple(msg["schedules"]), "control_fields": tuple(msg["control_fields"])})


@dataclass(frozen=True, eq=False)
class PartialFrame:
    """Streaming mode: actions the moment their Euler step made them final (Alg. 2).
    ``indices`` int64 [n]: their absolute chunk indices (i >= d); ``actions`` float32 [n, A];
    ``finalized_at`` float64 [n]: the server's Unix time at which each was final."""

    request_id: Any
    indices: np.ndarray
    actions: np.ndarray
    finalized_at: np.ndarray

    KIND = "partial"

    def __post_init__(self) -> None:
        object.__setattr__(self, "indices", np.asarray(self.indices, np.int64).reshape(-1))
        object.__setattr__(self, "actions", np.asarray(self.actions, np.float32))
        object.__setattr__(
            self, "finalized_at", np.broadcast_to(np.asarray(self.finalized_at, np.float64), len(self.indices)).copy()
        )

    def to_map(self) -> dict[str, Any]:
        return {
            "type": self.KIND,
            "request_id": self.request_id,
            "indices": self.indices,
            "actions": self.actions,
            "finalized_at": self.finalized_at,
        }

    def encode(self) -> bytes:
        return encode_partial(self.request_id, self.indices, self.actions, self.finalized_at)

    @classmethod
    def from_map(cls, msg: Any) -> PartialFrame:
        k = cls.KIND
        _check_map(msg, k, ("type", "request_id", "indices", "actions", "finalized_at"))
        _check_request_id(msg["request_id"])
        indices = _array(k, "indices", msg["indices"], "iu", 1)
        actions = _array(k, "actions", msg["actions"], "f", 2)
        finalized = _array(k, "finalized_at", msg["finalized_at"], "f", 1)
        if not len(actions) == len(finalized) == len(indices):
            raise ProtocolError(
                ErrorCode.BAD_SHAPE,
                f"partial frame: {len(indices)} indices, {len(actions)} actions "
                f"and {len(finalized)} times; they must match",
            )
        if (indices < 0).any():
            raise ProtocolError(ErrorCode.BAD_ARGUMENT, "partial frame: a chunk index is negative")
        if not np.isfinite(actions).all():
            raise ProtocolError(
                ErrorCode.NON_FINITE, "partial frame: an action holds NaN or inf (only final actions are sent)"
            )
        return cls(msg["request_id"], indices, actions, finalized)


def encode_partial(request_id: Any, indices: np.ndarray, actions: np.ndarray, finalized_at: np.ndarray) -> bytes:
    """The bytes of ``PartialFrame(request_id, indices, actions, finalized_at).encode()`` without
    building the frame: the server's path, once per Euler step of every streaming request.
    ``indices`` int64 [n], ``actions`` float32 [n, A], ``finalized_at`` float64 [n], as the
    server makes them (other dtypes are converted as the frame would)."""
    return msgpack.packb(
        {
            "type": PartialFrame.KIND,
            "request_id": request_id,
            "indices": _ndarray_map(np.asarray(indices, np.int64).reshape(-1)),
            "actions": _ndarray_map(np.asarray(actions, np.float32)),
            "finalized_at": _ndarray_map(np.asarray(finalized_at, np.float64)),
        },
        use_bin_type=True,
    )


_PARTIAL_KEYS = frozenset(("type", "request_id", "indices", "actions", "finalized_at"))
_ARRAY_KEYS = frozenset((b"__ndarray__", b"data", b"dtype", b"shape"))
_ITEMSIZE = {"<i8": 8, "<f4": 4, "<f8": 8}  # the partial frame's dtypes


def _plain_array(m: Any, dtype: str, ndim: int) -> np.ndarray | None:
    """An array map exactly as :func:`_ndarray_map` writes one, of ``dtype`` and ``ndim``
    dimensions, as a writable array; None for anything else (the checked path decides)."""
    if type(m) is not dict or m.keys() != _ARRAY_KEYS or m[b"__ndarray__"] is not True or m[b"dtype"] != dtype:
        return None
    data, shape = m[b"data"], m[b"shape"]
    if type(data) is not bytes or type(shape) is not list or len(shape) != ndim:
        return None
    if not all(type(n) is int and n >= 0 for n in shape) or math.prod(shape) * _ITEMSIZE[dtype] != len(data):
        return None
    return np.frombuffer(data, dtype).reshape(shape).copy()


def _plain_partial(data: bytes | bytearray | memoryview) -> PartialFrame | None:
    """The partial frame a server of this module sends (:func:`encode_partial`), read with
    the same checks as :meth:`PartialFrame.from_map` in a few numpy calls: the client's path,
    once per frame. None for any frame that is not exactly such a valid partial frame: the
    checked path then reads it, or says what is wrong with it (so an error is the same either
    way; ``tests/test_protocol.py`` holds the two paths against each other)."""
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception:  # noqa: BLE001 - not msgpack: the checked path names the error
        return None
    if type(msg) is not dict or msg.keys() != _PARTIAL_KEYS or msg["type"] != PartialFrame.KIND:
        return None
    rid = msg["request_id"]
    if not _valid_request_id(rid):
        return None
    indices = _plain_array(msg["indices"], "<i8", 1)
    actions = _plain_array(msg["actions"], "<f4", 2)
    finalized = _plain_array(msg["finalized_at"], "<f8", 1)
    if indices is None or actions is None or finalized is None:
        return None
    n = len(indices)
    if len(actions) != n or len(finalized) != n or (n and (indices.min() < 0 or not np.isfinite(actions).all())):
        return None
    frame = object.__new__(PartialFrame)  # its fields are what __post_init__ would make of them
    for name, value in (("request_id", rid), ("indices", indices), ("actions", actions), ("finalized_at", finalized)):
        object.__setattr__(frame, name, value)
    return frame


@dataclass(frozen=True)
class ReplyTiming:
    """A final frame's ``timing``, measured on the server: ``ttfa_ms`` (time to first action,
    None if none was final), ``total_ms``, ``queue_ms`` (waiting for the model), ``steps``
    (Euler steps run, the NFE) and ``early_stopped`` (Section 3.3). A streamed request's also
    has, where its steps tell them apart, ``backbone_ms`` (from joining the batch to its first
    Euler step) and ``expert_ms`` (one Euler step): what a deadline schedule's client plans with
    (:class:`faster.runtime.timing.TimingEstimator`); absent from the map when None."""

    ttfa_ms: float | None
    total_ms: float
    queue_ms: float
    steps: int
    early_stopped: bool
    backbone_ms: float | None = None
    expert_ms: float | None = None

    OPTIONAL = ("backbone_ms", "expert_ms")

    def to_map(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        for key in self.OPTIONAL:
            if out[key] is None:
                del out[key]
        return out

    @classmethod
    def from_map(cls, msg: Any) -> ReplyTiming:
        k = "final frame's timing"
        required = tuple(f.name for f in fields(cls) if f.name not in cls.OPTIONAL)
        _check_map(msg, "timing", required, cls.OPTIONAL)
        for key in cls.OPTIONAL:
            if key in msg:
                _want(k, key, msg[key], _is_number(msg[key]) and msg[key] >= 0, "a number >= 0")
        _want(k, "ttfa_ms", msg["ttfa_ms"], msg["ttfa_ms"] is None or _is_number(msg["ttfa_ms"]), "a number or nil")
        for key in ("total_ms", "queue_ms"):
            _want(k, key, msg[key], _is_number(msg[key]), "a number")
        _want(k, "steps", msg["steps"], _is_int(msg["steps"]) and msg["steps"] >= 0, "an int >= 0")
        _want(k, "early_stopped", msg["early_stopped"], isinstance(msg["early_stopped"], bool), "a bool")
        return cls(**msg)


@dataclass(frozen=True, eq=False)
class FinalFrame:
    """The last frame of a request. Streaming mode: ``valid`` is the number of actions its
    partial frames carried. Chunk mode (openpi's reply): ``actions`` float32 [valid, A], only
    final actions (all H, or ``[0, d + s)`` after an early stop; the prefix rows hold the
    prefix), and the server's Unix time ``finalized_at``. ``infer_ms`` travels as openpi's
    ``server_timing``."""

    request_id: Any
    valid: int
    timing: ReplyTiming
    infer_ms: float
    actions: np.ndarray | None = None
    finalized_at: float | None = None

    KIND = "final"

    def __post_init__(self) -> None:
        if self.actions is not None:
            object.__setattr__(self, "actions", np.asarray(self.actions, np.float32))

    @property
    def chunk(self) -> bool:
        """Whether this is a chunk-mode reply (it carries the actions)."""
        return self.actions is not None

    @property
    def indices(self) -> np.ndarray:
        """The chunk indices of :attr:`actions`: ``0 .. valid - 1`` in chunk mode, none when streaming."""
        return np.arange(self.valid, dtype=np.int64) if self.chunk else np.zeros(0, np.int64)

    def to_map(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "type": self.KIND,
            "request_id": self.request_id,
            "timing": self.timing.to_map(),
            "server_timing": {"infer_ms": self.infer_ms},
        }
        if self.chunk:
            out.update(actions=self.actions, valid=self.valid, finalized_at=self.finalized_at)
        else:
            out["valid"] = self.valid
        return out

    def encode(self) -> bytes:
        return packb(self.to_map())

    @classmethod
    def from_map(cls, msg: Any) -> FinalFrame:
        k = cls.KIND
        _check_map(msg, k, ("type", "request_id", "timing", "server_timing", "valid"), ("actions", "finalized_at"))
        _check_request_id(msg["request_id"])
        valid = _want(k, "valid", msg["valid"], _is_int(msg["valid"]) and msg["valid"] >= 0, "an int >= 0")
        timing = ReplyTiming.from_map(msg["timing"])
        server = msg["server_timing"]
        _check_map(server, "server_timing", ("infer_ms",))
        _want(k, "server_timing.infer_ms", server["infer_ms"], _is_number(server["infer_ms"]), "a number")
        if ("actions" in msg) != ("finalized_at" in msg):
            raise ProtocolError(ErrorCode.MISSING_FIELD, "a chunk-mode final frame has both actions and finalized_at")
        actions, finalized = msg.get("actions"), msg.get("finalized_at")
        if actions is not None:
            actions = _array(k, "actions", actions, "f", 2)
            if len(actions) != valid:
                raise ProtocolError(ErrorCode.BAD_SHAPE, f"final frame: {len(actions)} actions, valid says {valid}")
            if not np.isfinite(actions).all():
                raise ProtocolError(
                    ErrorCode.NON_FINITE, "final frame: an action holds NaN or inf (only final actions are sent)"
                )
            _want(k, "finalized_at", finalized, _is_number(finalized), "a number")
        return cls(msg["request_id"], int(valid), timing, server["infer_ms"], actions, finalized)


@dataclass(frozen=True)
class ErrorFrame:
    """A refused request (or frame): ``code`` (an :class:`ErrorCode` value) and ``message``;
    ``request_id`` is the request's, or None when the frame named none."""

    code: str
    message: str
    request_id: Any = None

    KIND = "error"

    def __post_init__(self) -> None:
        object.__setattr__(self, "code", str(getattr(self.code, "value", self.code)))

    def to_map(self) -> dict[str, Any]:
        return {"type": self.KIND, "error": {"code": self.code, "message": self.message}, "request_id": self.request_id}

    def encode(self) -> bytes:
        return packb(self.to_map())

    @classmethod
    def from_map(cls, msg: Any) -> ErrorFrame:
        _check_map(msg, cls.KIND, ("type", "error", "request_id"))
        _check_request_id(msg["request_id"])
        err = msg["error"]
        _check_map(err, "error's error", ("code", "message"))
        for key in ("code", "message"):
            _want(cls.KIND, f"error.{key}", err[key], isinstance(err[key], str), "a string")
        return cls(err["code"], err["message"], msg["request_id"])


ServerFrame = MetadataFrame | PartialFrame | FinalFrame | ErrorFrame
_SERVER_FRAMES = {c.KIND: c for c in (PartialFrame, FinalFrame, ErrorFrame)}


def decode_server_frame(data: bytes | bytearray | memoryview | str) -> ServerFrame:
    """A frame from the server, checked: the metadata frame (no ``type``), a partial, final or
    error frame. Anything else raises :class:`ProtocolError` naming what is wrong."""
    if isinstance(data, str):
        raise ProtocolError(ErrorCode.TEXT_FRAME, "the server sent a text frame: the protocol is binary msgpack")
    plain = _plain_partial(data)
    if plain is not None:
        return plain
    return _checked_server_frame(data)


def _checked_server_frame(data: bytes | bytearray | memoryview) -> ServerFrame:
    """:func:`decode_server_frame` with every check spelled out (its path for all but plain partial frames)."""
    msg = unpackb(data)
    if not isinstance(msg, dict):
        raise ProtocolError(ErrorCode.BAD_TYPE, f"a frame is a msgpack map, got {type(msg).__name__}")
    kind = msg.get("type")
    if kind is None and "protocol" in msg:
        return MetadataFrame.from_map(msg)
    if not isinstance(kind, str) or kind not in _SERVER_FRAMES:
        raise ProtocolError(
            ErrorCode.BAD_TYPE,
            f"unknown frame type {kind!r}; a server sends the metadata frame and {list(_SERVER_FRAMES)} frames",
        )
    return _SERVER_FRAMES[kind].from_map(msg)


# ------------------------------------------------------------------------- client -> server
@dataclass(frozen=True)
class CancelFrame:
    """``{"cancel": request_id}``: drops that request, waiting or at its next Euler step."""

    request_id: Any

    def to_map(self) -> dict[str, Any]:
        return {"cancel": self.request_id}

    def encode(self) -> bytes:
        return packb(self.to_map())

    @classmethod
    def from_map(cls, msg: Any) -> CancelFrame:
        _check_map(msg, "cancel", ("cancel",))
        return cls(_check_request_id(msg["cancel"]))


@dataclass(frozen=True, eq=False)
class RequestFrame:
    """A request as it travels: the observation (``images``, ``state``, optional ``prompt``
    and ``time``) and the control fields that are set (None: not sent, the server's default).
    ``delay`` d and ``action_prefix`` [d, A]: prefix conditioning (Appendix C); ``horizon``:
    the execution horizon s of the early stop (Section 3.3); ``policy``: which of the server's
    policies; ``step``: the robot's control step, by which a carrying schedule (pi-R^2) continues
    the connection's previous call; ``timing``: what schedule ``deadline`` plans with, a map of
    :data:`faster.schedule.TIMING_KEYS` to seconds. :func:`parse_request` checks one against the
    served policy."""

    observation: dict[str, Any]
    request_id: Any = None
    stream: bool = False
    schedule: str | None = None
    delay: int | None = None
    action_prefix: np.ndarray | None = None
    horizon: int | None = None
    seed: int | None = None
    policy: str | None = None
    step: int | None = None
    timing: dict[str, float] | None = None

    @classmethod
    def of(
        cls,
        observation: Mapping[str, Any],
        request_id: Any,
        *,
        stream: bool = False,
        schedule: str | None = None,
        delay: int = 0,
        prefix: Any = None,
        horizon: int | None = None,
        seed: int | None = None,
        policy: str | None = None,
        step: int | None = None,
        timing: Mapping[str, float] | None = None,
    ) -> RequestFrame:
        """A request for ``observation`` (every key of it: the served policy's spec says which it
        takes; a torch tensor goes as its numpy array): ``delay``, ``horizon``, ``seed`` and
        ``step`` as given (numpy ints as ints; a delay of 0 without a prefix is left out, as the
        server's default), never rounded or dropped, so that the server, or the client's check
        before it, refuses one that is no int or a delay without its prefix rather than running
        something else; numpy scalars for ``time`` go as floats, the prefix as float32."""
        obs = {k: _plain(v) for k, v in observation.items()}
        if isinstance(obs.get("time"), (np.floating, np.integer)):
            obs["time"] = float(obs["time"])
        delay, horizon, seed, step = (int(v) if isinstance(v, np.integer) else v for v in (delay, horizon, seed, step))
        if prefix is None and type(delay) is int and delay == 0:
            delay = None
        return cls(
            obs,
            request_id,
            bool(stream),
            schedule,
            delay,
            None if prefix is None else np.asarray(prefix, np.float32),
            horizon,
            seed,
            policy,
            step,
            None if timing is None else {k: float(v) for k, v in timing.items()},
        )

    def to_map(self) -> dict[str, Any]:
        out = dict(self.observation)
        out["request_id"] = self.request_id
        out["stream"] = self.stream
        for key in ("schedule", "delay", "action_prefix", "horizon", "seed", "policy", "step", "timing"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        return out

    def encode(self) -> bytes:
        return packb(self.to_map())

    @classmethod
    def from_map(cls, msg: Any, spec: Mapping[str, Any] | None = None) -> RequestFrame:
        """Checks what needs no policy (types, fields, ranges that do not depend on H); every
        refusal is a :class:`ProtocolError`. ``spec``: the observation spec of the policy the
        request names (its keys and which are required; None: this project's own VLA's)."""
        from ..policy.observation import OBSERVATION_KEYS, observation_time

        keys = tuple(OBSERVATION_KEYS if spec is None else spec)
        required = ("images", "state") if spec is None else tuple(k for k, v in spec.items() if v.get("required"))

        if not isinstance(msg, dict):
            raise ProtocolError(ErrorCode.BAD_TYPE, f"a request is a msgpack map, got {type(msg).__name__}")
        bad_keys = [k for k in msg if not isinstance(k, str)]
        if bad_keys:
            raise ProtocolError(ErrorCode.BAD_TYPE, f"request keys must be strings, got {bad_keys[:3]!r}")
        request_id = _check_request_id(msg.get("request_id"))
        unknown = sorted(k for k in msg if k not in keys and k not in CONTROL_FIELDS)
        if unknown:
            raise ProtocolError(
                ErrorCode.UNKNOWN_FIELD,
                f"unknown fields {unknown}; a request has the observation "
                f"keys {list(keys)} and the control fields "
                f"{list(CONTROL_FIELDS)}",
            )
        missing = [k for k in required if k not in msg]
        if missing:
            raise ProtocolError(ErrorCode.MISSING_FIELD, f"the request is missing {missing}")
        stream = msg.get("stream", False)
        if not isinstance(stream, bool):
            raise ProtocolError(ErrorCode.BAD_TYPE, f"stream must be a bool, got {type(stream).__name__}")
        schedule = msg.get("schedule")
        if schedule is not None and (not isinstance(schedule, str) or schedule not in SCHEDULES):
            raise ProtocolError(ErrorCode.BAD_ARGUMENT, f"schedule must be one of {list(SCHEDULES)}, got {schedule!r}")
        if msg.get("time") is not None:
            try:
                observation_time(msg["time"])  # a number, a numpy scalar or a 0-d array (the spec's shape [])
            except InvalidArgumentError as exc:
                raise ProtocolError(ErrorCode.BAD_TYPE, str(exc)) from None
        seed = _int(msg.get("seed"), "seed", 0, 2**63 - 1)
        prefix = msg.get("action_prefix")
        if prefix is not None:
            if not isinstance(prefix, np.ndarray):
                raise ProtocolError(
                    ErrorCode.BAD_TYPE, f"action_prefix must be an ndarray [d, action_dim], got {type(prefix).__name__}"
                )
            if prefix.dtype.kind != "f":
                raise ProtocolError(ErrorCode.BAD_DTYPE, f"action_prefix must be float, got dtype {prefix.dtype}")
            if prefix.ndim != 2:
                raise ProtocolError(
                    ErrorCode.BAD_SHAPE, f"action_prefix: expected shape [d, action_dim], got {list(prefix.shape)}"
                )
            _refuse(ErrorCode.NON_FINITE, check_prefix_finite, bool(np.isfinite(prefix).all()), "action_prefix")
        delay = _int(msg.get("delay"), "delay", 0)
        horizon = _int(msg.get("horizon"), "horizon", 1)
        policy = msg.get("policy")
        if policy is not None and not isinstance(policy, str):
            raise ProtocolError(ErrorCode.BAD_TYPE, f"policy must be a string (a name), got {type(policy).__name__}")
        step = _int(msg.get("step"), "step", 0)
        timing = _timing(msg.get("timing"))
        observation = {k: msg[k] for k in keys if k in msg}
        return cls(observation, request_id, stream, schedule, delay, prefix, horizon, seed, policy, step, timing)


def _timing(value: Any) -> dict[str, float] | None:
    """A request's ``timing``: None, or a map of exactly :data:`~faster.schedule.TIMING_KEYS` to
    finite numbers >= 0 (``dt_ctrl`` > 0)."""
    from ..schedule import TIMING_KEYS

    if value is None:
        return None
    if not isinstance(value, dict) or set(value) != set(TIMING_KEYS):
        got = sorted(value) if isinstance(value, dict) else type(value).__name__
        raise ProtocolError(ErrorCode.BAD_ARGUMENT, f"timing must be a map of exactly {list(TIMING_KEYS)}, got {got}")
    out = {}
    for k in TIMING_KEYS:
        v = value[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ProtocolError(ErrorCode.BAD_TYPE, f"timing[{k!r}] must be a number (seconds), got {type(v).__name__}")
        if not np.isfinite(v):
            raise ProtocolError(ErrorCode.NON_FINITE, f"timing[{k!r}] must be finite, got {v}")
        if v < 0 or (k == "dt_ctrl" and v == 0):
            raise ProtocolError(
                ErrorCode.BAD_ARGUMENT, f"timing[{k!r}] must be {'> 0' if k == 'dt_ctrl' else '>= 0'}, got {v}"
            )
        out[k] = float(v)
    return out


def _plain(value: Any) -> Any:
    """A value as the wire takes it: a torch tensor (or anything with ``.numpy()``) as numpy."""
    if not isinstance(value, np.ndarray) and hasattr(value, "detach") and hasattr(value, "numpy"):
        return value.detach().cpu().numpy()
    return value


ClientFrame = RequestFrame | CancelFrame


class FrameError(ProtocolError):
    """A client frame the server refuses: a :class:`ProtocolError` with the ``request_id`` the
    frame carried (None when it named none or could not be read), echoed in the error frame."""

    def __init__(self, code: str, message: str, request_id: Any = None):
        super().__init__(code, message)
        self.request_id = request_id


def decode_client_frame(
    data: bytes | bytearray | memoryview | str,
    max_message_bytes: int | None = None,
    spec_for: Callable[[str | None], Mapping[str, Any] | None] | None = None,
) -> ClientFrame:
    """A frame from a client, checked as far as it can be without the policy: a
    :class:`CancelFrame` or a :class:`RequestFrame`. A text frame, one over
    ``max_message_bytes``, bad msgpack, a malformed array or field, an unknown or missing field
    raise :class:`FrameError`. ``spec_for(name)``: the observation spec of the policy a request
    names (None: its ``policy`` field is absent), or None for this project's own VLA's."""
    if isinstance(data, str):
        raise FrameError(ErrorCode.TEXT_FRAME, "text frames are not part of the protocol: send binary msgpack")
    if max_message_bytes is not None and len(data) > max_message_bytes:
        raise FrameError(ErrorCode.TOO_LARGE, f"a frame of {len(data)} bytes exceeds the limit of {max_message_bytes}")
    try:
        msg = unpackb(data)
    except ProtocolError as exc:
        raise FrameError(exc.code, exc.message) from None
    request_id = None
    if isinstance(msg, dict):
        if set(msg) == {"cancel"}:
            try:
                return CancelFrame.from_map(msg)
            except ProtocolError as exc:
                raise FrameError(exc.code, exc.message) from None
        if _valid_request_id(msg.get("request_id")):
            request_id = msg.get("request_id")
    spec = None
    if spec_for is not None and isinstance(msg, dict):
        name = msg.get("policy")
        spec = spec_for(name) if name is None or isinstance(name, str) else None
    try:
        return RequestFrame.from_map(msg, spec)
    except ProtocolError as exc:
        raise FrameError(exc.code, exc.message, request_id) from None


# --------------------------------------------------------------------------------- requests
@dataclass(frozen=True)
class InferenceRequest:
    """A request checked against the served policy: the observation, and how to run it (the
    schedule resolved to the policy's default, d and the prefix made consistent)."""

    observation: dict[str, Any]
    stream: bool
    schedule: str
    delay: int
    prefix: np.ndarray | None
    horizon: int | None
    request_id: Any
    seed: int | None
    policy: str | None = None  # the name the request gave (None: the server's default)
    step: int | None = None  # the robot's control step (a carrying schedule, pi-R^2, continues from it)
    timing: dict[str, float] | None = None  # schedule "deadline": what it plans with


def check_control(
    frame: RequestFrame, *, action_dim: int, horizon: int, schedules: Sequence[str], default_schedule: str
) -> tuple[str, np.ndarray | None, int, int | None]:
    """The control fields of a request (its schedule, ``delay``, ``action_prefix``, ``horizon`` s,
    ``timing``) against a policy's action dimension, H (``horizon``) and schedules, as the server
    checks them: ``(schedule, prefix, delay, s)``. Every refusal is a :class:`ProtocolError` with
    the code the server answers; :class:`~faster.serving.ws_client.PolicyClient` runs the same
    checks before it sends, against the metadata of the policy the request names."""
    schedule = default_schedule if frame.schedule is None else frame.schedule
    if schedule not in schedules:
        raise ProtocolError(
            ErrorCode.BAD_ARGUMENT,
            f"this policy does not run schedule {schedule!r}; it runs {list(schedules)}",
        )
    guided = sampling_schedule(schedule).overlap_prefix  # the prefix may hold more than d rows
    prefix = frame.action_prefix
    if prefix is not None:
        _refuse(ErrorCode.BAD_SHAPE, check_prefix_shape, prefix.shape, action_dim, name="action_prefix")
        if not guided:
            _refuse(ErrorCode.BAD_DELAY, check_delay, len(prefix), horizon, "the delay (action_prefix rows)")
    delay = _int(frame.delay, "delay")
    if delay is None:
        delay = 0 if prefix is None or guided else len(prefix)
    delay = _refuse(ErrorCode.BAD_DELAY, check_delay, delay, horizon)
    _refuse(ErrorCode.BAD_DELAY, check_prefix_given, prefix is not None, delay, action_dim, "action_prefix")
    if prefix is not None:
        _refuse(ErrorCode.BAD_DELAY, check_prefix_rows, len(prefix), delay, at_least=guided, name="action_prefix")
    s = _refuse(ErrorCode.BAD_ARGUMENT, check_execution_horizon, _int(frame.horizon, "horizon"), delay, horizon)
    timed = sampling_schedule(schedule).timesteps == "deadline"
    if timed and (frame.timing is None or s is None):
        raise ProtocolError(
            ErrorCode.BAD_ARGUMENT, "schedule 'deadline' needs a timing (dt_ctrl, t_vlm, t_ae, margin) and a horizon s"
        )
    if not timed and frame.timing is not None:
        raise ProtocolError(ErrorCode.BAD_ARGUMENT, f"a timing goes with schedule 'deadline' only, not {schedule!r}")
    return schedule, prefix, delay, s


def parse_request(msg: RequestFrame | Any, policy) -> InferenceRequest:
    """Checks a request (a :class:`RequestFrame`, or a decoded map, checked by
    :meth:`RequestFrame.from_map` first) against the policy's H and action dimension; every
    refusal is a :class:`ProtocolError`."""
    frame = msg if isinstance(msg, RequestFrame) else RequestFrame.from_map(msg, policy.observation_spec())
    cfg = policy.config
    schedule, prefix, delay, horizon = check_control(
        frame,
        action_dim=cfg.action_dim,
        horizon=cfg.horizon,
        schedules=policy.schedules,
        default_schedule=policy.default_schedule,
    )
    guided = sampling_schedule(schedule).overlap_prefix
    try:
        policy.check_observation(frame.observation)
    except InvalidArgumentError as exc:
        raise ProtocolError(code_for(exc), str(exc)) from None
    return InferenceRequest(
        dict(frame.observation),
        frame.stream,
        schedule,
        delay,
        None if prefix is None or (delay == 0 and not guided) else prefix.astype(np.float32),
        horizon,
        frame.request_id,
        frame.seed,
        frame.policy,
        frame.step,
        frame.timing,
    )


def metadata(
    policy,
    name: str,
    control_rate: float,
    profile: str | None,
    max_message_bytes: int,
    policies: Mapping[str, Any] | None = None,
) -> MetadataFrame:
    """The metadata frame of a server of ``policy`` (called ``name``), or of ``policies`` (name
    to policy; the first is ``policy``, the default)."""
    cfg = policy.config
    served = dict(policies) if policies else {name: policy}
    return MetadataFrame(
        protocol=PROTOCOL,
        model=name,
        action_dim=cfg.action_dim,
        horizon=cfg.horizon,
        steps=cfg.num_steps,
        schedule=policy.default_schedule,
        schedules=tuple(policy.schedules),
        alpha=cfg.alpha,
        control_rate=control_rate,
        max_delay=policy.max_trained_delay,
        observation_spec=policy.observation_spec(),
        control_fields=CONTROL_FIELDS,
        latency_profile=profile,
        max_message_bytes=max_message_bytes,
        policies={
            n: {
                "action_dim": p.config.action_dim,
                "horizon": p.config.horizon,
                "steps": p.config.num_steps,
                "schedule": p.default_schedule,
                "max_delay": p.max_trained_delay,
                "observation_spec": p.observation_spec(),
                "schedules": list(p.schedules),
            }
            for n, p in served.items()
        },
    )
