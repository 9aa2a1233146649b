"""Episodes in the simulator: expert demonstrations, synchronous policy rollouts, videos.

- :func:`collect`: the scripted expert's episodes, written in the trainer's episode format
  (:mod:`faster.data`) with the seeds in ``dataset.json``; optionally DART-style
  (:class:`Perturbation`: the expert's action is the label, a perturbed one is executed).
- :func:`rollout`: a policy (or the expert) run synchronously with no latency: at every chunk
  boundary the policy sees the current observation, and the next ``execution_horizon`` actions
  of its chunk are executed, one per 30 Hz control period. Scores with a bootstrap CI.
- :func:`write_video`: an episode rendered to a GIF so a person can see what the robot does.
"""

from __future__ import annotations

import json
from pathlib import Path
from dataclasses import asdict, dataclass
from typing import Any, Callable

import numpy as np

from ..data import Episode, write_dataset
from . import CONTROL_HZ, make

__all__ = ["run_episode", "synchronous_actor", "collect", "rollout", "bootstrap_ci", "paired_bootstrap_ci", "write_video", "Perturbation"]


@dataclass(frozen=True)
class Perturbation:
    """Noise injected while collecting demonstrations (DART, Laskey et al. 2017).

    The recorded label is always the expert's own action; the executed one differs, so the data
    show the expert correcting from states it would not visit by itself, the states a policy's
    small errors lead to:

    - ``noise``: std (rad) of Gaussian noise added to the executed arm joint targets each step;
    - ``event_lag``: after the task's event (the reaction task's launch), the previous command
      keeps running for U{0..event_lag} more steps, so the data hold "the ball flies and the
      arm has not moved yet" with the expert's answer as the label.

    Random draws come from the episode's seed: collection stays deterministic.
    """

    noise: float = 0.0
    event_lag: int = 0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.noise) and self.noise >= 0):
            raise ValueError(f"Perturbation.noise must be finite and >= 0, got {self.noise}")
        if self.event_lag < 0:
            raise ValueError(f"Perturbation.event_lag must be >= 0, got {self.event_lag}")

    @property
    def active(self) -> bool:
        return self.noise > 0 or self.event_lag > 0

    def executor(self, env, seed: int) -> Callable[[np.ndarray], np.ndarray]:
        """``execute(label) -> executed action`` for one episode."""
        rng = np.random.default_rng([seed, 0xDA27])
        lag = int(rng.integers(0, self.event_lag + 1)) if self.event_lag else 0
        state = {"last": None, "lag_left": None}

        def execute(label: np.ndarray) -> np.ndarray:
            out = label.copy()
            if lag and env.info.event_time is not None:
                if state["lag_left"] is None:
                    state["lag_left"] = lag
                if state["lag_left"] > 0 and state["last"] is not None:
                    state["lag_left"] -= 1
                    out = state["last"].copy()
            if self.noise:
                out[:7] += rng.normal(0.0, self.noise, 7).astype(out.dtype)
            state["last"] = out if state["lag_left"] else label
            return out

        return execute


def bootstrap_ci(scores, level: float = 0.95, resamples: int = 2000, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap confidence interval of the mean score."""
    x = np.asarray(scores, dtype=float)
    if x.size == 0:
        return (float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(resamples, x.size))].mean(1)
    lo, hi = np.quantile(means, [(1 - level) / 2, 1 - (1 - level) / 2])
    return float(lo), float(hi)


def paired_bootstrap_ci(a, b, level: float = 0.95, resamples: int = 10000, seed: int = 0) -> tuple[float, float, float]:
    """The mean of ``a - b`` over paired episodes (the same seeds under two modes) and its
    percentile bootstrap CI, resampling the pairs: ``(mean, lo, hi)``."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.shape != y.shape:
        raise ValueError(f"paired samples must have the same length, got {x.shape} and {y.shape}")
    diff = x - y
    if diff.size == 0:
        return (float("nan"),) * 3
    lo, hi = bootstrap_ci(diff, level=level, resamples=resamples, seed=seed)
    return float(diff.mean()), lo, hi


def synchronous_actor(policy, execution_horizon: int, schedule: str | None = None) -> Callable[[dict[str, Any]], np.ndarray]:
    """Synchronous inference with no latency: a new chunk from the current observation whenever
    the last one's first ``execution_horizon`` actions are used up (noise seeded by the step).
    ``schedule`` None: the one the policy was trained for (``policy.default_schedule``)."""
    schedule = schedule or policy.default_schedule
    queue: list[np.ndarray] = []
    calls = [0]

    def act(obs: dict[str, Any]) -> np.ndarray:
        if not queue:
            chunk = policy.infer({k: obs[k] for k in ("images", "state", "prompt")}, schedule=schedule, seed=calls[0])
            calls[0] += 1
            queue.extend(chunk[:execution_horizon])
        return queue.pop(0)

    return act


def run_episode(env, seed: int, act: Callable[[dict[str, Any]], np.ndarray], record: bool = False,
                frame: Callable[[], np.ndarray] | None = None,
                perturbation: Perturbation | None = None) -> dict[str, Any]:
    """One episode; ``act(observation) -> action [8]`` is called every control period.

    Recorded labels are what ran, clipped to the joint limits; with a ``perturbation`` they are
    the (clipped) actions ``act`` asked for while perturbed ones run.
    """
    obs = env.reset(seed)
    execute = perturbation.executor(env, seed) if perturbation is not None and perturbation.active else None
    images, states, actions, stamps, frames = [], [], [], [], []
    while not env.info.done:
        action = np.asarray(act(obs), dtype=np.float32)
        if frame is not None:
            frames.append(frame())
        executed = len(env.executed)
        env.step(action if execute is None else execute(action), obs_time=obs["time"])
        if record and len(env.executed) > executed:
            images.append(obs["images"])
            states.append(obs["state"])
            label = env.executed[-1].action if execute is None else env.clip_action(action)
            actions.append(label)
            stamps.append(obs["time"])
        obs = env.observe()
    out = {"seed": seed, "score": env.info.score, "failure": env.info.failure, "event_time": env.info.event_time,
           "steps": len(env.executed), "details": env.info.details}
    if record:
        out["episode"] = Episode(images=np.stack(images), state=np.stack(states), actions=np.stack(actions),
                                 timestamps=np.array(stamps), prompt=env.prompt, seed=seed)
    if frame is not None:
        out["frames"] = frames
    return out


def _collect_seeds(args) -> list[tuple[int, float, Any]]:
    task, seeds, image_size, perturbation = args
    env = make(task, image_size=image_size)
    out = []
    for s in seeds:
        r = run_episode(env, s, env.expert_action, record=True, perturbation=perturbation)
        out.append((s, r["score"], r["episode"]))
    env.close()
    return out


def collect(task: str, episodes: int, out: str | Path, seed: int = 0, image_size: int = 64, progress: bool = True,
            min_score: float = 1.0, workers: int = 1, perturbation: Perturbation | None = None) -> dict[str, Any]:
    """The expert's episodes on seeds seed, seed+1, ...; keeps the first ``episodes`` of them
    (in seed order) that score >= min_score. ``workers`` > 1 runs seeds in parallel processes
    (the result is the same). ``perturbation``: DART-style noise (see :class:`Perturbation`)."""
    from tqdm import tqdm

    kept: list[tuple[int, Any]] = []
    scores: list[float] = []
    next_seed = seed
    bar = tqdm(total=episodes, desc=f"collect {task}", disable=not progress)
    while len(kept) < episodes and next_seed - seed < 3 * episodes + 10:
        batch = list(range(next_seed, next_seed + max(workers, int(1.1 * (episodes - len(kept))) + 1)))
        next_seed = batch[-1] + 1
        if workers > 1:
            import multiprocessing as mp

            chunks = [(task, batch[k::workers], image_size, perturbation) for k in range(workers)]
            with mp.get_context("spawn").Pool(workers) as pool:
                results = sorted((r for part in pool.map(_collect_seeds, chunks) for r in part), key=lambda r: r[0])
        else:
            results = _collect_seeds((task, batch, image_size, perturbation))
        for s, score, ep in results:
            scores.append(score)
            if score >= min_score and len(kept) < episodes:
                kept.append((s, ep))
                bar.update(1)
    bar.close()
    seeds = [s for s, _ in kept]
    p = perturbation or Perturbation()
    meta = {"task": task, "expert": "scripted", "seeds": seeds, "expert_scores_all": scores, "image_size": image_size,
            "perturbation": asdict(p),
            "command": f"faster collect --task {task} --episodes {episodes} --seed {seed} --out {out}"
                       + (f" --noise {p.noise} --event-lag {p.event_lag}" if p.active else "")}
    write_dataset(out, [ep for _, ep in kept], fps=CONTROL_HZ, meta=meta)
    return {"out": str(out), "episodes": len(kept), "tried": len(scores), "expert_mean": float(np.mean(scores))}


def rollout(task: str, episodes: int, seed: int = 0, policy=None, execution_horizon: int = 4,
            schedule: str | None = None, progress: bool = True, image_size: int = 64) -> dict[str, Any]:
    """Scores of the expert (policy None) or of a policy run synchronously with no latency
    (``schedule`` None: the policy's own, HAS for mixed-trained, constant for p = 0)."""
    from tqdm import tqdm

    env = make(task, image_size=image_size if policy is None else policy.config.image_size)
    results = []
    for k in tqdm(range(episodes), desc=f"rollout {task}", disable=not progress):
        act = env.expert_action if policy is None else synchronous_actor(policy, execution_horizon, schedule)
        r = run_episode(env, seed + k, act)
        results.append({key: r[key] for key in ("seed", "score", "failure", "event_time", "steps")})
    env.close()
    scores = [r["score"] for r in results]
    return {"task": task, "agent": "expert" if policy is None else "policy", "episodes": episodes, "seed": seed,
            "execution_horizon": None if policy is None else execution_horizon,
            "schedule": None if policy is None else (schedule or policy.default_schedule),
            "score_mean": float(np.mean(scores)), "score_ci": list(bootstrap_ci(scores)), "scores": scores,
            "episodes_detail": results}


def write_video(task: str, seed: int, path: str | Path, size: int = 240, camera: str = "main", policy=None,
                execution_horizon: int = 4, fps: float = 15.0) -> Path:
    """Renders one episode (the expert's, or a policy's) to an animated GIF (every other frame)."""
    from PIL import Image

    env = make(task, image_size=64 if policy is None else policy.config.image_size)
    frame = lambda: env.render(camera, size)  # noqa: E731
    act = env.expert_action if policy is None else synchronous_actor(policy, execution_horizon)
    result = run_episode(env, seed, act, frame=frame)
    frames = [Image.fromarray(f) for f in result["frames"][::2]]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    env.close()
    return path


def write_json(result: dict[str, Any], path: str | Path) -> None:
    Path(path).write_text(json.dumps(result, indent=2, default=float))
