"""Task ``reaction`` (the paper's table tennis): intercept a launched ball and return it.

A ball waits on a launcher 2.4 m in front of the robot. At a random time (0.6-1.6 s after the
episode starts) it is launched from a random height and side toward a random point of the
interception plane x = 0.55 m, arriving after 0.6-1.0 s. The robot must bring its paddle there
and swing through it. The ball's position and velocity are in the state vector (``state[15:21]``)
and it is visible in the camera.

Score per episode (as the paper's): 0 a miss (the paddle never touches the ball), 0.5 a weak
return (touched, but the ball lands short of the line x = 1.0 m or goes backwards), 1 a good
return (lands beyond the line). The launch time is recorded as the episode's event time
(``info.event_time``, the physics step at which the ball starts to move): the reaction time is
the time from it to the first executed action whose observation was captured strictly after it.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from .arm import ArmEnv

__all__ = ["ReactionEnv"]

PLANE_X = 0.55
LINE_X = 1.0
GRAVITY = 9.81
LAUNCH = {"time": (0.6, 1.6), "y": (-0.25, 0.25), "z": (0.45, 0.65), "target_y": (-0.2, 0.2),
          "target_z": (0.4, 0.65), "flight": (0.6, 1.0)}


class ReactionEnv(ArmEnv):
    task = "reaction"
    prompt = "return the ball"
    max_time = 4.2
    pre_dx = 0.12  # the expert waits this far behind the interception plane (m),
    swing_lead = 0.14  # then, this long before the ball arrives (s), commands a swing
    swing_dx = 0.14  # to this far past the plane (m); the position servos make it a fast stroke

    def home_configuration(self) -> np.ndarray:
        q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 0.5, -0.8])
        return self.solve_ik("paddle", [0.42, 0.0, 0.5], z_axis=[1, 0, 0], q_init=q0, iters=300, q_ref=q0)

    def reset_task(self) -> None:
        r = self.rng
        m = self.model
        self.ball_qpos = m.jnt_qposadr[m.joint("ball").id]
        self.ball_dof = m.jnt_dofadr[m.joint("ball").id]
        self.ball_geom = m.geom("ball").id
        self.paddle_geom = m.geom("paddle_face").id
        self.launch_time = float(r.uniform(*LAUNCH["time"]))
        self.start = np.array([2.4, r.uniform(*LAUNCH["y"]), r.uniform(*LAUNCH["z"])])
        target = np.array([PLANE_X, r.uniform(*LAUNCH["target_y"]), r.uniform(*LAUNCH["target_z"])])
        flight = float(r.uniform(*LAUNCH["flight"]))
        self.launch_velocity = (target - self.start) / flight + np.array([0, 0, 0.5 * GRAVITY * flight])
        self.launched = False
        self.hit_time: float | None = None
        self.landing_x: float | None = None
        self.info.event_time = None  # set at the physics step that launches the ball
        self.info.details.update(target=target.tolist(), flight=flight)
        self._hold_ball()
        # the expert's memory
        self._plan: dict[str, Any] | None = None

    def _hold_ball(self) -> None:
        d = self.data
        d.qpos[self.ball_qpos:self.ball_qpos + 3] = self.start
        d.qpos[self.ball_qpos + 3:self.ball_qpos + 7] = [1, 0, 0, 0]
        d.qvel[self.ball_dof:self.ball_dof + 6] = 0

    def task_state(self) -> np.ndarray:
        d = self.data
        return np.concatenate([d.qpos[self.ball_qpos:self.ball_qpos + 3], d.qvel[self.ball_dof:self.ball_dof + 3]])

    def before_substep(self) -> None:
        if not self.launched:
            if self.time + 1e-12 >= self.launch_time:
                self.launched = True
                self.data.qvel[self.ball_dof:self.ball_dof + 3] = self.launch_velocity
                self.info.event_time = self.time  # when the ball really starts to move
            else:
                self._hold_ball()

    def after_substep(self) -> None:
        d = self.data
        if not self.launched or self.landing_x is not None:
            return
        if self.hit_time is None:
            for k in range(d.ncon):
                c = d.contact[k]
                if {int(c.geom1), int(c.geom2)} == {self.ball_geom, self.paddle_geom}:
                    self.hit_time = self.time
                    break
        ball = d.qpos[self.ball_qpos:self.ball_qpos + 3]
        if ball[2] < 0.03:  # on the floor
            self.landing_x = float(ball[0])

    def update_score(self) -> None:
        info = self.info
        ball_x = float(self.data.qpos[self.ball_qpos])
        if self.hit_time is None:
            info.score = 0.0
            if self.launched and (self.landing_x is not None or ball_x < -0.3):
                info.done = True
        else:
            far = self.landing_x if self.landing_x is not None else ball_x
            info.score = 1.0 if far >= LINE_X else 0.5
            if self.landing_x is not None:
                info.done = True
        info.details.update(hit_time=self.hit_time, landing_x=self.landing_x)

    # ------------------------------------------------------------------------------ expert
    def expert_action(self, observation: dict[str, Any]) -> np.ndarray:
        """Scripted: hold the ready pose; once the ball flies (from the state), predict where it
        crosses the plane, move the paddle behind that point, and swing through it just before."""
        s = observation["state"]
        pos, vel = s[15:18].astype(float), s[18:21].astype(float)
        t = float(observation["time"])
        hold = np.concatenate([self.ready_q, [0.0]]).astype(np.float32)
        if vel[0] > -0.5 or pos[0] < PLANE_X - 0.05:  # not (yet) flying toward us, or past the plane
            return hold if self._plan is None else self._plan["action"]
        t_cross = (PLANE_X - pos[0]) / vel[0]
        hit = np.array([PLANE_X, pos[1] + vel[1] * t_cross, pos[2] + vel[2] * t_cross - 0.5 * GRAVITY * t_cross ** 2])
        hit[2] = float(np.clip(hit[2], 0.25, 0.8))
        if self._plan is None or np.linalg.norm(self._plan["hit"] - hit) > 0.02:  # (re)plan
            q_pre = self.solve_ik("paddle", hit - [self.pre_dx, 0, 0], z_axis=[1, 0, 0], q_init=self.ready_q)
            tilt = float(np.clip(0.3 + 1.0 * (0.55 - hit[2]), 0.2, 0.55))  # open the face more for low balls
            normal = [np.cos(tilt), 0.0, np.sin(tilt)]
            q_swing = self.solve_ik("paddle", hit + [self.swing_dx, 0, 0.01], z_axis=normal, q_init=q_pre)
            self._plan = {"hit": hit, "pre": np.concatenate([q_pre, [0.0]]).astype(np.float32),
                          "swing": np.concatenate([q_swing, [0.0]]).astype(np.float32)}
        self._plan["action"] = self._plan["swing"] if t_cross < self.swing_lead else self._plan["pre"]
        return self._plan["action"]
