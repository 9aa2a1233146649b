"""Task ``reaction`` (the paper's table tennis): intercept a launched ball and return it.

A ball waits on a launcher 2.4 m in front of the robot. At a random time (0.6-1.6 s after the
episode starts) it is launched from a random height and side toward a random point of the
interception plane x = 0.55 m, arriving after 0.6-1.0 s. The robot must bring its paddle there
and swing through it. The ball is visible in the camera, and the state vector carries what a
ball tracker reports (``state[15:21]``): the ball's position and its predicted crossing of the
interception plane, ``[x, y, z, hit_y, hit_z, t_cross]`` (:func:`predict_crossing`, ballistic
from the tracked position and velocity; zeros while the ball waits or once it has passed).
Giving the crossing instead of the raw velocity is what lets the default policy learn the task
on a CPU budget: with the raw velocity it must learn the ballistic extrapolation itself and
stays near the mean pose (0.40 after 3000 steps, where the crossing version learns like pick).

Score per episode (as the paper's): 0 a miss (the paddle never touches the ball), 0.5 a weak
return (touched, but the ball lands short of the line x = 1.0 m or goes backwards), 1 a good
return (lands beyond the line). The launch time is recorded as the episode's event time
(``info.event_time``, the physics step at which the ball starts to move): the reaction time is
the time from it to the first executed action whose observation was captured strictly after it.

``suppress_event`` (a constructor flag, or the attribute, set before :meth:`reset`): the ball is
never launched. It stays on its launcher, visible and at rest, as before a launch; the episode draws
the same launch (``info.details`` still holds its target and flight) and ends at ``max_time``;
``info.event_time`` stays None. This is the counterfactual episode of the behavioural reaction time
(:func:`faster.studies.evaluation.behavioural_reaction`): the same seed with nothing to react to. Up
to the launch the two episodes are the same, step for step.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .._extras import requires

with requires("sim", __name__):
    import mujoco  # noqa: F401 - unused here: without the sim extra, importing this module names it

from .arm import ArmEnv

__all__ = ["ReactionEnv", "predict_crossing", "event_step"]

PLANE_X = 0.55
LINE_X = 1.0
GRAVITY = 9.81
LAUNCH = {
    "time": (0.6, 1.6),
    "y": (-0.25, 0.25),
    "z": (0.45, 0.65),
    "target_y": (-0.2, 0.2),
    "target_z": (0.4, 0.65),
    "flight": (0.6, 1.0),
}


def predict_crossing(pos, vel) -> tuple[float, float, float] | None:
    """Where and when a ball at ``pos`` with velocity ``vel`` crosses the plane x = PLANE_X:
    ``(hit_y, hit_z, t_cross)``, or None unless it flies toward the robot (vx < -0.5 m/s) and
    is not more than 5 cm past the plane (then ``t_cross`` is slightly negative)."""
    x, y, z = (float(v) for v in pos)
    vx, vy, vz = (float(v) for v in vel)
    if vx > -0.5 or x < PLANE_X - 0.05:
        return None
    t = (PLANE_X - x) / vx
    return y + vy * t, z + vz * t - 0.5 * GRAVITY * t**2, t


def event_step(state: np.ndarray) -> int | None:
    """The first step of a recorded episode whose observation shows the ball in flight toward the
    robot (the tracker's predicted crossing, ``state[:, 18:21]``, nonzero), or None if it never
    flew. Before it :meth:`ReactionEnv.expert_action` holds the ready pose; from it on the expert's
    plan depends on the launch, so a plan made from an observation before this step holds the
    ready pose throughout (the perception-lagged prefix of
    :func:`faster.training.train.perception_lagged_actions`)."""
    flying = np.abs(np.asarray(state)[:, 18:21]).sum(axis=1) > 0
    return int(np.argmax(flying)) if flying.any() else None


def _tracked(values) -> np.ndarray:
    """The tracker's precision: float32, as the state vector stores it."""
    return np.asarray(values, dtype=np.float32).astype(np.float64)


class ReactionEnv(ArmEnv):
    task = "reaction"
    prompt = "return the ball"
    max_time = 4.2
    pre_dx = 0.12  # the expert waits this far behind the interception plane (m),
    swing_lead = 0.14  # then, this long before the ball arrives (s), commands a swing
    swing_dx = 0.14  # to this far past the plane (m); the position servos make it a fast stroke
    suppress_event = False  # True: the ball is never launched (the counterfactual episode; see the module)

    def __init__(self, *args: Any, suppress_event: bool = False, **kwargs: Any):
        self.suppress_event = bool(suppress_event)
        super().__init__(*args, **kwargs)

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
        self.info.details.update(target=target.tolist(), flight=flight, event_suppressed=bool(self.suppress_event))
        self._hold_ball()
        # the expert's memory
        self._plan: dict[str, Any] | None = None

    def _hold_ball(self) -> None:
        d = self.data
        d.qpos[self.ball_qpos : self.ball_qpos + 3] = self.start
        d.qpos[self.ball_qpos + 3 : self.ball_qpos + 7] = [1, 0, 0, 0]
        d.qvel[self.ball_dof : self.ball_dof + 6] = 0

    def ball(self) -> tuple[np.ndarray, np.ndarray]:
        """The tracked ball: position and velocity at the state vector's (float32) precision."""
        d = self.data
        return _tracked(d.qpos[self.ball_qpos : self.ball_qpos + 3]), _tracked(
            d.qvel[self.ball_dof : self.ball_dof + 3]
        )

    def task_state(self) -> np.ndarray:
        pos, vel = self.ball()
        crossing = predict_crossing(pos, vel)
        return np.concatenate([pos, crossing if crossing is not None else (0.0, 0.0, 0.0)])

    def before_substep(self) -> None:
        if not self.launched:
            if not self.suppress_event and self.time + 1e-12 >= self.launch_time:
                self.launched = True
                self.data.qvel[self.ball_dof : self.ball_dof + 3] = self.launch_velocity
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
        ball = d.qpos[self.ball_qpos : self.ball_qpos + 3]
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
        """Scripted: hold the ready pose; once the ball flies, predict where it crosses the
        plane, move the paddle behind that point, and swing through it just before. It reads the
        tracked ball of the moment ``observation`` was taken (call it before stepping)."""
        hold = np.concatenate([self.ready_q, [0.0]]).astype(np.float32)
        crossing = predict_crossing(*self.ball())
        if crossing is None:  # not (yet) flying toward us, or past the plane
            return hold if self._plan is None else self._plan["action"]
        hit_y, hit_z, t_cross = crossing
        hit = np.array([PLANE_X, hit_y, float(np.clip(hit_z, 0.25, 0.8))])
        if self._plan is None or np.linalg.norm(self._plan["hit"] - hit) > 0.02:  # (re)plan
            q_pre = self.solve_ik("paddle", hit - [self.pre_dx, 0, 0], z_axis=[1, 0, 0], q_init=self.ready_q)
            tilt = float(np.clip(0.3 + 1.0 * (0.55 - hit[2]), 0.2, 0.55))  # open the face more for low balls
            normal = [np.cos(tilt), 0.0, np.sin(tilt)]
            q_swing = self.solve_ik("paddle", hit + [self.swing_dx, 0, 0.01], z_axis=normal, q_init=q_pre)
            self._plan = {
                "hit": hit,
                "pre": np.concatenate([q_pre, [0.0]]).astype(np.float32),
                "swing": np.concatenate([q_swing, [0.0]]).astype(np.float32),
            }
        self._plan["action"] = self._plan["swing"] if t_cross < self.swing_lead else self._plan["pre"]
        return self._plan["action"]
