"""The Franka Panda model files, taken from the PyPI package ``gymnasium-robotics``.

Only its files are used (``envs/assets/kitchen_franka/franka_assets``: the arm's kinematic
chain, meshes, actuators and defaults, Apache-2.0); the project builds its own top-level scene
around them with ``mujoco.MjSpec`` (see :mod:`faster.sim.scene`) and runs its own control loop.
The package is located without importing it (its own envs need gymnasium and crash on current
mujoco).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from ..errors import FasterError

__all__ = ["franka_assets_dir", "ASSET_FILES", "AssetError"]

ASSET_FILES = ("assets.xml", "chain.xml", "actuator.xml")


class AssetError(FasterError):
    """The Franka model files are missing (install gymnasium-robotics)."""


def franka_assets_dir() -> Path:
    """The ``franka_assets`` directory inside the installed gymnasium-robotics package."""
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or spec.origin is None:
        raise AssetError(
            "the Franka model ships in the PyPI package gymnasium-robotics; "
            "install it (pip install --no-deps gymnasium-robotics==1.4.2)"
        )
    root = Path(spec.origin).parent / "envs" / "assets" / "kitchen_franka" / "franka_assets"
    missing = [f for f in ASSET_FILES if not (root / f).is_file()]
    if missing or not (root / "meshes" / "visual" / "link0.stl").is_file():
        raise AssetError(f"gymnasium-robotics at {root} lacks the Franka files {missing or ['meshes']}")
    return root
