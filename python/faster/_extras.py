"""The optional dependencies: which ``pip install 'faster-vla[EXTRA]'`` brings which import.

The core (schedules, the Rust sampling run, the action buffer) needs only numpy. A module that
needs more imports it inside :func:`requires`, so that a missing package is reported as a
:class:`~faster.errors.MissingExtraError` naming the extra that installs it::

    with requires("serve", __name__):
        import msgpack
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager

from .errors import MissingExtraError

__all__ = ["EXTRAS", "requires"]

# The top-level import names each extra of pyproject.toml's [project.optional-dependencies] brings.
EXTRAS: dict[str, tuple[str, ...]] = {
    "policy": ("torch", "safetensors", "tqdm"),
    "serve": ("websockets", "msgpack", "prometheus_client"),
    "sim": ("mujoco", "PIL", "tqdm"),
    "plot": ("matplotlib",),
    "lerobot": ("lerobot", "torch", "safetensors", "tqdm"),
}


@contextmanager
def requires(extra: str, feature: str) -> Iterator[None]:
    """The imports in this block come with ``extra``: one of its packages that is missing
    raises :class:`~faster.errors.MissingExtraError` ("``feature`` needs the 'extra' extra:
    pip install ..."). Any other import error (a module of no extra, a broken install inside a
    package that is there) goes through unchanged."""
    if extra not in EXTRAS:
        raise ValueError(f"unknown extra {extra!r}; pyproject.toml defines {sorted(EXTRAS)}")
    try:
        yield
    except ModuleNotFoundError as exc:
        name = exc.name or ""
        top = name.partition(".")[0]
        if top not in EXTRAS[extra] or (name != top and sys.modules.get(top) is not None):
            raise  # not the extra's package, or a part missing from a package that is installed
        raise MissingExtraError(feature, extra, top) from exc
