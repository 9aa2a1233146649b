"""The exception hierarchy of `faster`, rooted at :class:`FasterError`.

The Rust core reports every failure through one error enum; the binding maps each variant to one
of these classes (``rust/faster-py/src/lib.rs``, ``to_pyerr``). Argument errors are also
``ValueError``s (and dtype/type errors ``TypeError``s), so code that catches the builtin classes
keeps working.
"""

from __future__ import annotations

__all__ = [
    "FasterError",
    "InvalidArgumentError",
    "ShapeError",
    "DTypeError",
    "NonFiniteError",
    "BufferFullError",
    "StateError",
    "ConcurrencyError",
    "CheckpointError",
    "ProtocolError",
    "ServerError",
    "CancelledError",
    "MissingExtraError",
]


class FasterError(Exception):
    """Base class of every error raised by `faster`."""


class InvalidArgumentError(FasterError, ValueError):
    """An argument is out of range or inconsistent (H < 1, delay >= H, rho outside [0, 1], ...)."""


class ShapeError(InvalidArgumentError):
    """An array has the wrong shape or length."""


class DTypeError(InvalidArgumentError, TypeError):
    """An array has the wrong dtype, is not C-contiguous or writable, or is not an array."""


class NonFiniteError(InvalidArgumentError):
    """A value that must be finite is NaN or infinite (e.g. a diverged velocity)."""


class BufferFullError(FasterError):
    """The action buffer has no room until its consumer takes (the put is not stored)."""


class StateError(FasterError, RuntimeError):
    """An operation is not allowed in the object's current state (e.g. a finished run)."""


class ConcurrencyError(FasterError, RuntimeError):
    """A single-producer / single-consumer object was used from a second thread."""


class CheckpointError(FasterError):
    """A checkpoint is missing, unreadable, or does not match its config (names what is wrong)."""


class ProtocolError(InvalidArgumentError):
    """A frame or request that breaks the wire protocol (:mod:`faster.serving.protocol`); ``code``
    is the error frame's code (``bad_frame``, ``bad_shape``, ...)."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = str(getattr(code, "value", code))
        self.message = message


class ServerError(FasterError, RuntimeError):
    """The policy server answered with an error frame, or could not be reached; ``code`` is
    the frame's code (``unreachable`` when there was no server)."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class CancelledError(FasterError):
    """A generation was cancelled (its client went away) before it finished."""


class MissingExtraError(FasterError, ImportError):
    """A feature needs an optional dependency that is not installed; ``extra`` names the
    ``pip install 'faster-vla[EXTRA]'`` that brings it, ``name`` the module that is missing (see
    ``[project.optional-dependencies]`` in pyproject.toml)."""

    def __init__(self, feature: str, extra: str, name: str):
        super().__init__(
            f"{feature} needs the {extra!r} extra: pip install 'faster-vla[{extra}]' (no module named {name!r})",
            name=name,
        )
        self.feature = feature
        self.extra = extra
