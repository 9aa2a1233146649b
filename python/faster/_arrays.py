"""Input normalization shared by the Python wrappers (the Rust binding checks again)."""

from __future__ import annotations

from typing import Any

import numpy as np

from .errors import DTypeError, ShapeError

_KINDS = {
    "float": ("fiu", np.float64),
    "int": ("iu", np.int64),
    "bool": ("b", np.bool_),
}


def to_numpy(obj: Any, name: str) -> np.ndarray:
    """A numpy view of ``obj``: numpy arrays as they are, CPU torch tensors without a copy."""
    if isinstance(obj, np.ndarray):
        return obj
    device = getattr(obj, "device", None)
    if device is not None and getattr(device, "type", "cpu") != "cpu":
        raise DTypeError(f"{name} is on device {device}; move it to the CPU first")
    if hasattr(obj, "detach") and hasattr(obj, "numpy"):
        return obj.detach().numpy()
    try:
        arr = np.asarray(obj)
    except Exception as exc:  # ragged lists, unconvertible objects
        raise DTypeError(f"{name} cannot be read as an array: {exc}") from None
    if arr.dtype == object:
        raise DTypeError(f"{name} must be numeric, got an object array")
    return arr


def batch_vector(obj: Any, name: str, kind: str, size: int | None = None) -> np.ndarray:
    """A C-contiguous 1-D array of ``kind`` ("float", "int", "bool"); scalars broadcast to ``size``."""
    allowed, dtype = _KINDS[kind]
    arr = to_numpy(obj, name)
    if arr.dtype.kind not in allowed:
        raise DTypeError(f"{name} must be {kind}, got dtype {arr.dtype}")
    if arr.ndim == 0 and size is not None:
        arr = np.full(size, arr.item(), dtype=dtype)
    if arr.ndim != 1 or (size is not None and arr.shape[0] != size):
        want = f"[{size}]" if size is not None else "[B]"
        raise ShapeError(f"{name}: expected shape {want}, got {list(arr.shape)}")
    if kind == "int" and arr.dtype.kind == "u" and arr.size and arr.max() > np.iinfo(np.int64).max:
        raise ShapeError(f"{name} holds values too large for int64")
    return np.ascontiguousarray(arr, dtype=dtype)
