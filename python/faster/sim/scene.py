"""The project's MuJoCo scenes: the Franka arm of gymnasium-robotics plus each task's objects.

Both tasks: the Panda on the floor at the origin facing +x, gravity compensation on its links,
position actuators (the package's gains), physics step 1/600 s (20 substeps per 30 Hz control
period), implicit-fast integration, and fixed 64x64 (configurable) RGB cameras.

- ``reaction``: the fingers are replaced by a round paddle (radius 9 cm) on the flange, the arm
  joints' damping is lowered (20 instead of 100) so the arm can move within a ball's flight, and a
  table-tennis ball (2 cm radius, 2.7 g, contact priority 1, solref (0.008, 0.15): restitution
  about 0.6) waits on a launcher 2.4 m in front of the robot.
- ``pick``: the gripper as shipped, a 4 cm cube on the floor and an open bin beside it.
"""

from __future__ import annotations

import numpy as np

from .assets import franka_assets_dir

__all__ = ["build_model", "ARM_JOINTS", "LINKS", "look_at"]

ARM_JOINTS = tuple(f"robot:panda0_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("robot:panda0_finger_joint1", "robot:panda0_finger_joint2")
LINKS = tuple(f"panda0_link{i}" for i in range(0, 8))
TIMESTEP = 1.0 / 600.0

BIN_CENTER = (0.45, -0.32)
BIN_INNER = 0.16  # inner side, m
BIN_WALL = (0.01, 0.05)  # half thickness, half height


def look_at(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    """MJCF ``xyaxes`` for a camera at ``pos`` looking at ``target``."""
    pos, target, up = (np.asarray(v, dtype=float) for v in (pos, target, up))
    forward = target - pos
    forward /= np.linalg.norm(forward)
    x = np.cross(forward, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, forward)
    return " ".join(f"{v:.6f}" for v in (*x, *y))


def _xml(task: str) -> str:
    fa = franka_assets_dir()
    if task == "reaction":
        cameras = (
            f'<camera name="main" pos="-0.9 -0.9 1.2" xyaxes="{look_at((-0.9, -0.9, 1.2), (1.0, 0.0, 0.45))}" '
            'fovy="60"/>'
        )
        cameras += (
            f'<camera name="side" pos="1.0 -2.0 0.8" xyaxes="{look_at((1.0, -2.0, 0.8), (1.0, 0.0, 0.5))}" fovy="60"/>'
        )
    else:
        cameras = (
            f'<camera name="main" pos="1.25 0.0 1.0" xyaxes="{look_at((1.25, 0.0, 1.0), (0.45, -0.1, 0.0))}" '
            'fovy="55"/>'
        )
        cameras += (
            f'<camera name="side" pos="0.45 -1.1 0.7" '
            f'xyaxes="{look_at((0.45, -1.1, 0.7), (0.45, -0.1, 0.05))}" fovy="55"/>'
        )
    return f"""
<mujoco model="faster_{task}">
  <include file="{fa}/assets.xml"/>
  <compiler angle="radian" meshdir="{fa}/meshes" autolimits="true"/>
  <option timestep="{TIMESTEP!r}" integrator="implicitfast"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.6 0.6 0.6" specular="0 0 0"/>
  </visual>
  <include file="{fa}/actuator.xml"/>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".25 .27 .30" rgb2=".20 .22 .25" width="64" height="64"/>
    <material name="floor" texture="grid" texrepeat="8 8" reflectance="0"/>
  </asset>
  <worldbody>
    <light pos="0.5 0 3" dir="0 0 -1" castshadow="false" diffuse="0.5 0.5 0.5"/>
    <geom name="floor" type="plane" size="4 4 0.1" material="floor"/>
    {cameras}
    <body name="robot_base" pos="0 0 0">
      <include file="{fa}/chain.xml"/>
    </body>
  </worldbody>
</mujoco>"""


def build_model(task: str):
    """Compiles the task's scene; returns ``mujoco.MjModel``."""
    import mujoco

    if task not in ("reaction", "pick"):
        raise ValueError(f"unknown task {task!r}")
    spec = mujoco.MjSpec.from_string(_xml(task))
    for name in LINKS[1:]:
        spec.body(name).gravcomp = 1.0
    link7 = spec.body("panda0_link7")
    if task == "reaction":
        for name in ("panda0_leftfinger", "panda0_rightfinger"):
            spec.delete(spec.body(name))
        for name in ("r_gripper_finger_joint", "l_gripper_finger_joint"):
            actuator = spec.actuator(name)  # (deleting the finger bodies may already drop these)
            if actuator is not None:
                spec.delete(actuator)
        for name in ARM_JOINTS:
            spec.joint(name).damping = [20.0, 0.0, 0.0]
        # Held like a bat: the handle continues the flange (link7 z), the face's normal is link7 x.
        face = [0.7071068, 0, 0.7071068, 0]  # the cylinder's axis (its normal) along the body's x
        paddle = link7.add_body(name="paddle", pos=[0, 0, 0.20], gravcomp=1.0)
        paddle.add_geom(
            name="paddle_handle",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[0.015, 0.05, 0],
            pos=[0, 0, -0.1],
            rgba=[0.3, 0.2, 0.1, 1],
            mass=0.05,
            contype=0,
            conaffinity=0,
        )
        paddle.add_geom(
            name="paddle_face",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[0.09, 0.006, 0],
            quat=face,
            rgba=[0.85, 0.1, 0.1, 1],
            mass=0.08,
            priority=1,
            solref=[0.008, 0.15],
            friction=[0.3, 0.005, 0.0001],
        )
        paddle.add_site(name="paddle", pos=[0.006, 0, 0], quat=face, size=[0.01, 0, 0])
        ball = spec.worldbody.add_body(name="ball", pos=[2.4, 0, 0.5])
        ball.add_freejoint(name="ball")
        ball.add_geom(
            name="ball",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[0.02, 0, 0],
            mass=0.0027,
            rgba=[1.0, 0.65, 0.0, 1],
            priority=1,
            solref=[0.008, 0.15],
            friction=[0.3, 0.005, 0.0001],
        )
        launcher = spec.worldbody.add_body(name="launcher", pos=[2.45, 0, 0.25])
        launcher.add_geom(
            name="launcher",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.05, 0.12, 0.25],
            rgba=[0.2, 0.4, 0.8, 1],
            contype=0,
            conaffinity=0,
        )
    else:
        cube = spec.worldbody.add_body(name="cube", pos=[0.5, 0.1, 0.02])
        cube.add_freejoint(name="cube")
        cube.add_geom(
            name="cube",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.02, 0.02, 0.02],
            mass=0.05,
            rgba=[0.1, 0.7, 0.2, 1],
            friction=[1.5, 0.01, 0.0001],
            condim=4,
        )
        bx, by = BIN_CENTER
        half = BIN_INNER / 2 + BIN_WALL[0]
        tw, th = BIN_WALL
        walls = [
            ((bx + half, by), (tw, half + tw)),
            ((bx - half, by), (tw, half + tw)),
            ((bx, by + half), (half + tw, tw)),
            ((bx, by - half), (half + tw, tw)),
        ]
        bin_body = spec.worldbody.add_body(name="bin", pos=[0, 0, 0])
        for k, ((x, y), (sx, sy)) in enumerate(walls):
            bin_body.add_geom(
                name=f"bin_wall{k}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[sx, sy, th],
                pos=[x, y, th],
                rgba=[0.55, 0.4, 0.25, 1],
            )
    return spec.compile()
