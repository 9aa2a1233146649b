"""The delay / action-prefix / execution-horizon checks, written once.

The policy (:meth:`faster.policy.Policy.stream`), the sampler
(:meth:`faster.policy.StreamingSampler.stream`) and the server
(:func:`faster.serving.protocol.parse_request`) all call these, so they refuse the same bad input
with the same error class; the server wraps each refusal in a
:class:`~faster.errors.ProtocolError` carrying its wire code. numpy only (no torch): the protocol
imports it on the client side too. The Rust core checks again (``SamplingRun``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from .errors import InvalidArgumentError, NonFiniteError, ShapeError

__all__ = [
    "is_int",
    "check_delay",
    "check_execution_horizon",
    "check_prefix_shape",
    "check_prefix_rows",
    "check_prefix_given",
    "check_prefix_finite",
    "check_prefix",
]


def is_int(value: Any) -> bool:
    """An int or numpy integer, not a bool."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def check_delay(delay: Any, horizon: int, what: str = "delay") -> int:
    """``delay`` d as an int in [0, H - 1] (a chunk of H actions keeps at least one free);
    else :class:`~faster.errors.InvalidArgumentError`."""
    if not is_int(delay) or not 0 <= delay < horizon:
        raise InvalidArgumentError(f"{what} must be an int in [0, {horizon - 1}] (horizon {horizon}), got {delay!r}")
    return int(delay)


def check_execution_horizon(s: Any, delay: int, horizon: int) -> int | None:
    """The execution horizon s as an int in [1, H - d] (None stays None: run to the end);
    else :class:`~faster.errors.InvalidArgumentError`."""
    if s is None:
        return None
    if not is_int(s) or not 1 <= s <= horizon - delay:
        raise InvalidArgumentError(
            f"horizon (execution horizon s) must be an int in [1, {horizon - delay}] for delay {delay}, got {s!r}"
        )
    return int(s)


def _want(delay: int | str, action_dim: int, batch: int | None) -> str:
    return " or ".join([f"[{delay}, {action_dim}]"] + ([f"[{batch}, {delay}, {action_dim}]"] if batch else []))


def check_prefix_shape(
    shape: Any, action_dim: int, *, batch: int | None = None, delay: int | str = "d", name: str = "prefix"
) -> None:
    """A prefix is [L, D] (or [B, L, D] when ``batch`` B is given); its length L is checked by
    :func:`check_prefix_rows`. Else :class:`~faster.errors.ShapeError`."""
    shape = tuple(int(n) for n in shape)
    ok = (len(shape) == 2 and shape[1] == action_dim) or (
        batch is not None and len(shape) == 3 and shape[0] == batch and shape[2] == action_dim
    )
    if not ok:
        raise ShapeError(f"{name}: expected shape {_want(delay, action_dim, batch)}, got {list(shape)}")


def check_prefix_rows(rows: int, delay: int, *, at_least: bool = False, name: str = "prefix") -> None:
    """A prefix has exactly d rows (``at_least``: >= d, as RTC's previous-chunk overlap);
    else :class:`~faster.errors.ShapeError`."""
    if (rows < delay) if at_least else (rows != delay):
        rule = "be at least" if at_least else "equal"
        raise ShapeError(f"{name}: its length {rows} must {rule} the delay {delay}")


def check_prefix_given(given: bool, delay: int, action_dim: int | str = "D", name: str = "prefix") -> None:
    """A delay d > 0 needs its prefix; else :class:`~faster.errors.InvalidArgumentError`."""
    if not given and delay > 0:
        raise InvalidArgumentError(
            f"delay={delay} needs {name}: the {delay} actions executed during inference ([{delay}, {action_dim}])"
        )


def check_prefix_finite(finite: bool, name: str = "prefix") -> None:
    """Else :class:`~faster.errors.NonFiniteError`."""
    if not finite:
        raise NonFiniteError(f"{name} holds NaN or inf")


def _np_all_finite(prefix: Any) -> bool:
    return bool(np.isfinite(prefix).all())


def check_prefix(
    prefix: Any,
    delay: int,
    action_dim: int,
    *,
    batch: int | None = None,
    at_least: bool = False,
    all_finite: Callable[[Any], bool] = _np_all_finite,
    name: str = "prefix",
) -> None:
    """All of the prefix checks, in order: given when d > 0, shape [d, D] (or [B, d, D]), d rows
    (``at_least``: >= d), finite (``all_finite(prefix)``; numpy's by default, pass torch's for
    tensors). ``prefix`` None is fine when d == 0."""
    check_prefix_given(prefix is not None, delay, action_dim, name)
    if prefix is None:
        return
    shape = tuple(prefix.shape)
    check_prefix_shape(shape, action_dim, batch=batch, delay=delay, name=name)
    check_prefix_rows(shape[-2], delay, at_least=at_least, name=name)
    check_prefix_finite(all_finite(prefix), name)
