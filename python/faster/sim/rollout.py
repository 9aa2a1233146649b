"""Episodes in the simulator: expert demonstrations, synchronous policy rollouts, videos.

- :func:`collect`: the scripted expert's episodes, written in the trainer's episode format
  (:mod:`faster.training.data`) with the seeds in ``dataset.json``, each as soon as it is done (an
  interrupted collection resumes); optionally DART-style (:class:`Perturbation`: the expert's
  action is the label, a perturbed one is executed). :func:`heldout_dataset`: the held-out
  demonstrations, collected when missing.
- :func:`rollout`: a policy (or the expert) run synchronously with no latency: at every chunk
  boundary the policy sees the current observation, and the next ``execution_horizon`` actions
  of its chunk are executed, one per 30 Hz control period. Scores with a bootstrap CI.
- :func:`write_video`: an episode rendered to a GIF so a person can see what the robot does.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._extras import requires
from ..errors import InvalidArgumentError, ShapeError
from ..training.data import INDEX_FILE, PROGRESS_FILE, Episode, _dims, _write_text, write_episode, write_index
from . import CONTROL_HZ, make

__all__ = [
    "run_episode",
    "synchronous_actor",
    "collect",
    "heldout_dataset",
    "HELDOUT_SEED",
    "HELDOUT_EPISODES",
    "rollout",
    "bootstrap_ci",
    "paired_bootstrap_ci",
    "write_video",
    "Perturbation",
]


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


def synchronous_actor(
    policy, execution_horizon: int, schedule: str | None = None
) -> Callable[[dict[str, Any]], np.ndarray]:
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


def run_episode(
    env,
    seed: int,
    act: Callable[[dict[str, Any]], np.ndarray],
    record: bool = False,
    frame: Callable[[], np.ndarray] | None = None,
    perturbation: Perturbation | None = None,
) -> dict[str, Any]:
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
    out = {
        "seed": seed,
        "score": env.info.score,
        "failure": env.info.failure,
        "event_time": env.info.event_time,
        "steps": len(env.executed),
        "details": env.info.details,
    }
    if record:
        out["episode"] = Episode(
            images=np.stack(images),
            state=np.stack(states),
            actions=np.stack(actions),
            timestamps=np.array(stamps),
            prompt=env.prompt,
            seed=seed,
        )
    if frame is not None:
        out["frames"] = frames
    return out


_WORKER: dict[str, Any] = {}  # a collection worker process's environment


def _start_worker(task: str, image_size: int) -> None:
    _WORKER["env"] = make(task, image_size=image_size)


def _expert_episode(env, seed: int, perturbation: Perturbation) -> tuple[int, float, Episode]:
    r = run_episode(env, seed, env.expert_action, record=True, perturbation=perturbation)
    return seed, float(r["score"]), r["episode"]


def _worker_episode(args: tuple[int, Perturbation]) -> tuple[int, float, Episode]:
    return _expert_episode(_WORKER["env"], *args)


@contextmanager
def _expert_episodes(
    task: str, image_size: int, perturbation: Perturbation, seeds: range, workers: int
) -> Iterator[Iterator[tuple[int, float, Episode]]]:
    """``(seed, score, episode)`` for each seed, in seed order, as each is done: in this process,
    or from ``workers`` processes one seed at a time (those still running are stopped on exit)."""
    if workers <= 1:
        env = make(task, image_size=image_size)
        try:
            yield (_expert_episode(env, s, perturbation) for s in seeds)
        finally:
            env.close()
        return
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(workers, initializer=_start_worker, initargs=(task, image_size)) as pool:
        yield pool.imap(_worker_episode, ((s, perturbation) for s in seeds), chunksize=1)


def _describe(request: dict[str, Any]) -> str:
    p = request.get("perturbation") or {}
    return (
        f"task {request.get('task')}, seed {request.get('seed')}, image size {request.get('image_size')}, "
        f"min score {request.get('min_score')}, noise {p.get('noise')}, event lag {p.get('event_lag')}"
    )


def _collected(out: Path, request: dict[str, Any]) -> tuple[list[float], list[dict[str, Any]], list[int] | None]:
    """What ``out`` already holds of the collection ``request``: (the score of every seed tried,
    the entries of the episodes kept, their dims). Refuses a directory that holds anything else."""
    progress, index = out / PROGRESS_FILE, out / INDEX_FILE
    if progress.is_file():  # interrupted (perhaps while extending a finished dataset): it has the most
        doc = json.loads(progress.read_text())
        if doc.get("request") != request:
            raise InvalidArgumentError(
                f"{out} holds an unfinished collection of another command "
                f"({_describe(doc.get('request') or {})}), not this one ({_describe(request)}): "
                "rerun that command to finish it, or choose another --out"
            )
        scores, entries, dims = doc["scores"], doc["episodes"], doc["dims"]
    elif index.is_file():
        doc = json.loads(index.read_text())
        meta = doc.get("meta") or {}
        if meta.get("collect") != request:
            made = (
                _describe(meta["collect"])
                if isinstance(meta.get("collect"), dict)
                else f"made by `{meta['command']}`"
                if "command" in meta
                else "not made by `faster collect`"
            )
            raise InvalidArgumentError(
                f"{out} already holds a dataset ({made}) that this collection "
                f"({_describe(request)}) cannot resume or extend: "
                "delete it or choose another --out"
            )
        scores, entries = meta["expert_scores_all"], doc["episodes"]
        dims = [doc["num_cameras"], doc["image_size"], doc["state_dim"], doc["action_dim"]]
    elif out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InvalidArgumentError(f"{out} exists and is not a dataset `faster collect` made: choose another --out")
    else:
        return [], [], None
    missing = [e["file"] for e in entries if not (out / e["file"]).is_file()]
    if missing:
        raise InvalidArgumentError(
            f"{out} lacks episode files its index lists ({missing[:3]}): delete it and collect again"
        )
    return [float(x) for x in scores], list(entries), dims


def collect(
    task: str,
    episodes: int,
    out: str | Path,
    seed: int = 0,
    image_size: int = 64,
    progress: bool = True,
    min_score: float = 1.0,
    workers: int = 1,
    perturbation: Perturbation | None = None,
) -> dict[str, Any]:
    """The expert's episodes on seeds seed, seed+1, ...; keeps the first ``episodes`` of them
    (in seed order) that score >= min_score, trying at most ``3 * episodes + 10`` seeds.
    ``workers`` > 1 runs seeds in parallel processes, one seed at a time each (the result is the
    same). ``perturbation``: DART-style noise (see :class:`Perturbation`).

    Each kept episode is written to ``out`` as soon as it is done, and ``collect.json`` records
    what is done, so an interrupted collection resumes where it stopped when it is run again
    (and a finished one is extended when asked for more episodes): the dataset is the same as an
    uninterrupted run's. ``dataset.json`` is written when the last episode is. A directory that
    holds another collection (other task, seed, image size, min score or perturbation) or
    anything else is refused. Returns ``{"out", "episodes", "tried", "expert_mean", "resumed"}``
    (``resumed``: the episodes ``out`` already held)."""
    with requires("sim", __name__):
        from tqdm import tqdm

    p = perturbation or Perturbation()
    request = {
        "task": task,
        "seed": int(seed),
        "image_size": int(image_size),
        "min_score": float(min_score),
        "perturbation": asdict(p),
    }
    if episodes < 1:
        raise InvalidArgumentError(f"episodes must be >= 1, got {episodes}")
    out = Path(out)
    scores, entries, dims = _collected(out, request)
    if len(entries) > episodes:
        raise InvalidArgumentError(
            f"{out} already holds {len(entries)} episodes of this collection, more than the "
            f"{episodes} asked for: ask for at least {len(entries)}, or choose another --out"
        )
    resumed, tried = len(entries), len(scores)
    seeds = range(seed + len(scores), seed + 3 * episodes + 10)
    if len(entries) < episodes and len(seeds):
        out.mkdir(parents=True, exist_ok=True)
        for stale in out.glob("*.tmp"):  # a write that an interruption cut short
            stale.unlink()
        with (
            tqdm(total=episodes, initial=len(entries), desc=f"collect {task}", disable=not progress) as bar,
            _expert_episodes(task, image_size, p, seeds, workers) as results,
        ):
            for s, score, ep in results:
                scores.append(score)
                if score >= min_score:
                    this = list(_dims(ep))
                    if dims is not None and this != dims:
                        raise ShapeError(f"seed {s}: (cameras, size, state_dim, action_dim) {this}, {out} has {dims}")
                    dims = this
                    entries.append(write_episode(out, len(entries), ep))
                    bar.update(1)
                _write_text(
                    out / PROGRESS_FILE,
                    json.dumps({"request": request, "scores": scores, "episodes": entries, "dims": dims}),
                )
                if len(entries) == episodes:
                    break
    if not entries:
        raise InvalidArgumentError(
            f"the expert scored >= {min_score} on none of seeds {seed}..{seed + len(scores) - 1}"
        )
    if len(scores) > tried or (out / PROGRESS_FILE).is_file():  # else it was finished before: nothing to write
        meta = {
            "task": task,
            "expert": "scripted",
            "seeds": [e["seed"] for e in entries],
            "expert_scores_all": scores,
            "image_size": image_size,
            "perturbation": asdict(p),
            "collect": request,
            "command": f"faster collect --task {task} --episodes {episodes} --seed {seed} --out {out}"
            + (f" --noise {p.noise} --event-lag {p.event_lag}" if p.active else ""),
        }
        write_index(out, entries, dims, fps=CONTROL_HZ, meta=meta)
        (out / PROGRESS_FILE).unlink(missing_ok=True)
    return {
        "out": str(out),
        "episodes": len(entries),
        "tried": len(scores),
        "expert_mean": float(np.mean(scores)),
        "resumed": resumed,
    }


HELDOUT_SEED = 50_000  # the held-out demonstrations (`make data`): far from training and evaluation seeds
HELDOUT_EPISODES = 20


def heldout_dataset(
    task: str,
    out: str | Path | None = None,
    episodes: int | None = None,
    workers: int | None = None,
    progress: bool = True,
) -> Path:
    """The directory of ``task``'s held-out demonstrations (``data/TASK-heldout`` by default);
    when it holds no dataset yet they are collected into it first, as ``make data`` does:
    ``episodes`` (default :data:`HELDOUT_EPISODES`) expert episodes from seed
    :data:`HELDOUT_SEED`, on ``workers`` processes (default: 2, or 1 on a one-core machine).
    An interrupted collection is resumed; a dataset already there is used as it is."""
    import os

    out = Path(out if out is not None else f"data/{task}-heldout")
    if not (out / INDEX_FILE).is_file():
        n = HELDOUT_EPISODES if episodes is None else episodes
        print(
            f"no held-out demonstrations at {out}: collecting {n} expert episodes of {task} from seed {HELDOUT_SEED}",
            flush=True,
        )
        collect(
            task,
            n,
            out,
            seed=HELDOUT_SEED,
            progress=progress,
            workers=min(2, os.cpu_count() or 1) if workers is None else workers,
        )
    return out


def rollout(
    task: str,
    episodes: int,
    seed: int = 0,
    policy=None,
    execution_horizon: int = 4,
    schedule: str | None = None,
    progress: bool = True,
    image_size: int = 64,
) -> dict[str, Any]:
    """Scores of the expert (policy None) or of a policy run synchronously with no latency
    (``schedule`` None: the policy's own, HAS for mixed-trained, constant for p = 0)."""
    with requires("sim", __name__):
        from tqdm import tqdm

    env = make(task, image_size=image_size if policy is None else policy.config.image_size)
    results = []
    for k in tqdm(range(episodes), desc=f"rollout {task}", disable=not progress):
        act = env.expert_action if policy is None else synchronous_actor(policy, execution_horizon, schedule)
        r = run_episode(env, seed + k, act)
        results.append({key: r[key] for key in ("seed", "score", "failure", "event_time", "steps")})
    env.close()
    scores = [r["score"] for r in results]
    return {
        "task": task,
        "agent": "expert" if policy is None else "policy",
        "episodes": episodes,
        "seed": seed,
        "execution_horizon": None if policy is None else execution_horizon,
        "schedule": None if policy is None else (schedule or policy.default_schedule),
        "score_mean": float(np.mean(scores)),
        "score_ci": list(bootstrap_ci(scores)),
        "scores": scores,
        "episodes_detail": results,
    }


def write_video(
    task: str,
    seed: int,
    path: str | Path,
    size: int = 240,
    camera: str = "main",
    policy=None,
    execution_horizon: int = 4,
    fps: float = 15.0,
) -> Path:
    """Renders one episode (the expert's, or a policy's) to an animated GIF (every other frame)."""
    with requires("sim", __name__):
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
