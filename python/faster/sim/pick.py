"""Task ``pick``: pick up a 4 cm cube (random position and yaw) and place it in the bin.

Scored per sub-step, as the paper scores Pick Beverage: grasp 0 (never touched), 0.5 (touched or
pushed, not lifted), 1 (lifted 4 cm off the floor); place 0 (elsewhere), 0.5 (within 12 cm of the
bin's centre, e.g. on its rim), 1 (resting inside the bin). The episode score is their mean. The
cube's position and the sin/cos of 4 x its yaw are in the state vector (``state[15:20]``).
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from .arm import GRIPPER_OPEN, ArmEnv
from .scene import BIN_CENTER, BIN_INNER

__all__ = ["PickEnv"]

CUBE_HALF = 0.02
SPAWN = {"x": (0.42, 0.6), "y": (-0.02, 0.22), "yaw": (-np.pi / 4, np.pi / 4)}
DOWN = [0.0, 0.0, -1.0]

# The expert's phases: (name, seconds, target height of the grasp point, gripper opening).
PHASES = (("above", 1.0, 0.14, GRIPPER_OPEN), ("descend", 0.8, CUBE_HALF, GRIPPER_OPEN), ("close", 0.5, CUBE_HALF, 0.0),
          ("lift", 0.7, 0.18, 0.0), ("carry", 1.1, 0.18, 0.0), ("lower", 0.5, 0.11, 0.0), ("release", 0.5, 0.11, GRIPPER_OPEN),
          ("retreat", 0.6, 0.25, GRIPPER_OPEN))


class PickEnv(ArmEnv):
    task = "pick"
    prompt = "put the cube in the bin"
    max_time = 7.0

    def home_configuration(self) -> np.ndarray:
        q0 = np.array([0.0, -0.2, 0.0, -2.2, 0.0, 2.0, 0.0])
        return self.solve_ik("end_effector", [0.45, 0.05, 0.25], z_axis=DOWN, x_axis=[0, 1, 0], q_init=q0,
                             iters=300, q_ref=q0)

    def reset_task(self) -> None:
        r, m, d = self.rng, self.model, self.data
        self.cube_qpos = m.jnt_qposadr[m.joint("cube").id]
        self.cube_dof = m.jnt_dofadr[m.joint("cube").id]
        self.cube_geom = m.geom("cube").id
        self.finger_bodies = {m.body("panda0_leftfinger").id, m.body("panda0_rightfinger").id}
        x, y, yaw = (r.uniform(*SPAWN[k]) for k in ("x", "y", "yaw"))
        d.qpos[self.cube_qpos:self.cube_qpos + 3] = [x, y, CUBE_HALF]
        d.qpos[self.cube_qpos + 3:self.cube_qpos + 7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        self.spawn = np.array([x, y, CUBE_HALF])
        self.touched = False
        self.lifted = False
        self._expert_t0: float | None = None
        self._expert_q = self.ready_q.copy()
        self.info.details.update(spawn=[x, y, yaw])

    def cube_yaw(self) -> float:
        w, _, _, z = self.data.qpos[self.cube_qpos + 3:self.cube_qpos + 7]
        return float(2 * np.arctan2(z, w))

    def task_state(self) -> np.ndarray:
        p = self.data.qpos[self.cube_qpos:self.cube_qpos + 3]
        yaw = self.cube_yaw()
        return np.concatenate([p, [np.sin(4 * yaw), np.cos(4 * yaw), 0.0]])

    def after_substep(self) -> None:
        d = self.data
        if not self.touched and self._held():
            self.touched = True
        if d.qpos[self.cube_qpos + 2] > CUBE_HALF + 0.04:
            self.lifted = True

    def _held(self) -> bool:
        d, m = self.data, self.model
        for k in range(d.ncon):
            c = d.contact[k]
            geoms = (int(c.geom1), int(c.geom2))
            if self.cube_geom in geoms:
                other = geoms[1] if geoms[0] == self.cube_geom else geoms[0]
                if int(m.geom_bodyid[other]) in self.finger_bodies:
                    return True
        return False

    def update_score(self) -> None:
        p = self.data.qpos[self.cube_qpos:self.cube_qpos + 3]
        moved = np.linalg.norm(p[:2] - self.spawn[:2]) > 0.01
        grasp = 1.0 if self.lifted else (0.5 if (self.touched or moved) else 0.0)
        dx, dy = p[0] - BIN_CENTER[0], p[1] - BIN_CENTER[1]
        speed = float(np.linalg.norm(self.data.qvel[self.cube_dof:self.cube_dof + 3]))
        inside = (abs(dx) < BIN_INNER / 2 and abs(dy) < BIN_INNER / 2 and p[2] < 0.05
                  and not self._held() and speed < 0.05)  # resting there, let go
        near = np.hypot(dx, dy) < 0.12
        place = 1.0 if inside else (0.5 if near else 0.0)
        self.info.score = 0.5 * (grasp + place)
        self.info.details.update(grasp=grasp, place=place)

    # ------------------------------------------------------------------------------ expert
    def expert_action(self, observation: dict[str, Any]) -> np.ndarray:
        """Scripted: a timed sequence of inverse-kinematics waypoints (above the cube, down,
        close, lift, carry over the bin, lower, open, retreat), re-aimed at the cube's observed
        position and yaw until it is grasped."""
        s = observation["state"]
        t = float(observation["time"])
        if self._expert_t0 is None:
            self._expert_t0 = t
        elapsed = t - self._expert_t0
        start = 0.0
        for k, (name, duration, height, grip) in enumerate(PHASES):
            if elapsed < start + duration or k == len(PHASES) - 1:
                break
            start += duration
        frac = float(np.clip((elapsed - start) / duration, 0.0, 1.0))
        cube = s[15:18].astype(float)
        yaw = float(np.arctan2(s[18], s[19]) / 4)  # the grasp yaw, modulo 90 degrees
        if name in ("above", "descend", "close"):
            self._grasp_xy, self._grasp_yaw = cube[:2].copy(), yaw
        xy = self._grasp_xy if name not in ("carry", "lower", "release", "retreat") else None
        if name == "carry":
            xy = self._grasp_xy + frac * (np.array(BIN_CENTER) - self._grasp_xy)
        elif xy is None:
            xy = np.array(BIN_CENTER)
        prev_h = PHASES[k - 1][2] if k > 0 else 0.25
        h = prev_h + frac * (height - prev_h) if name in ("above", "descend", "lift", "lower", "retreat") else height
        yaw_g = self._grasp_yaw
        x_axis = [-np.sin(yaw_g), np.cos(yaw_g), 0.0]  # fingers close across the cube's faces
        q = self.solve_ik("end_effector", [xy[0], xy[1], h], z_axis=DOWN, x_axis=x_axis, q_init=self._expert_q,
                          iters=40)
        self._expert_q = q
        return np.concatenate([q, [grip]]).astype(np.float32)
