"""The MuJoCo arm: a Franka Panda at a fixed 30 Hz control rate, two tasks and their experts.

    env = faster.sim.make("reaction")        # or "pick"
    obs = env.reset(seed=3)                  # {"images", "state", "prompt", "time"}
    info = env.step(env.expert_action(obs), obs_time=obs["time"])

Headless rendering uses ``MUJOCO_GL=egl`` unless the variable is already set (``osmesa`` also
works); it must be set before mujoco is first imported.
"""

from __future__ import annotations

from .arm import ACTION_DIM, CONTROL_HZ, STATE_DIM, SUBSTEPS, ArmEnv, EpisodeInfo, ExecutedAction

__all__ = [
    "make",
    "event_step",
    "TASKS",
    "ArmEnv",
    "EpisodeInfo",
    "ExecutedAction",
    "ACTION_DIM",
    "STATE_DIM",
    "CONTROL_HZ",
    "SUBSTEPS",
]

TASKS = ("reaction", "pick")


def make(task: str, image_size: int = 64, cameras: tuple[str, ...] = ("main",), render: bool = True) -> ArmEnv:
    """A task environment (``reaction`` or ``pick``)."""
    from ..errors import InvalidArgumentError

    if task == "reaction":
        from .reaction import ReactionEnv

        return ReactionEnv(image_size=image_size, cameras=cameras, render=render)
    if task == "pick":
        from .pick import PickEnv

        return PickEnv(image_size=image_size, cameras=cameras, render=render)
    raise InvalidArgumentError(f"unknown task {task!r}; choose one of {list(TASKS)}")


def event_step(prompt: str, state):
    """The step of a recorded episode (its prompt, its states [T, STATE_DIM]) from which the
    scripted expert's plan depends on the task's event, or None where there is none: reaction,
    the first observation of the launched ball (:func:`faster.sim.reaction.event_step`); pick and
    any other prompt, None (the cube waits still until grasped and the expert is a timed script,
    so its plan from an older observation is the plan it made)."""
    from .reaction import ReactionEnv, event_step as reaction_event

    return reaction_event(state) if prompt == ReactionEnv.prompt else None
