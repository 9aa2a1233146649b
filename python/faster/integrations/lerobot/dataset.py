"""LeRobotDataset v3 both ways: the sim's demonstrations out, any local v3 dataset in.

- :func:`export_dataset` writes a ``faster collect`` dataset (``faster.training.data``) as a
  LeRobotDataset v3 (``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` /
  ``finalize``): each camera as ``observation.images.camK`` (video, or PNG frames with
  ``use_videos=False``), ``observation.state``, ``action`` and the episode's prompt as its task
  (the language instruction). ``faster export-lerobot --data DIR --out ROOT`` runs it.
- :func:`read_dataset` opens a local v3 dataset for training a LeRobot policy: each item holds
  the chunk ``action`` [H, action_dim] from its frame on, with ``action_is_pad`` past the
  episode's end (LeRobot's own ``delta_timestamps``).
- :func:`to_episodes` reads a v3 dataset back into this project's episodes (for its own VLA's
  trainer: ``faster train --data lerobot:ROOT``): the cameras in key order, uint8 HWC.

Everything is local: ``root`` is a directory, the ``repo_id`` a name only (``local/NAME``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..._extras import requires
from ...errors import InvalidArgumentError
from ...training.data import Episode, EpisodeDataset, load_datasets

with requires("lerobot", __name__):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

__all__ = ["export_dataset", "read_dataset", "to_episodes", "camera_key", "STATE", "ACTION"]

STATE = "observation.state"
ACTION = "action"
#: The task of an episode without a prompt (a LeRobot episode needs one).
DEFAULT_TASK = "do the task"


def camera_key(i: int) -> str:
    """The feature name of camera ``i``: ``observation.images.cam{i}``."""
    return f"observation.images.cam{i}"


def _repo_id(root: Path, repo_id: str | None) -> str:
    return repo_id or f"local/{root.name}"


def export_dataset(
    source: EpisodeDataset | str | Path,
    root: str | Path,
    *,
    repo_id: str | None = None,
    use_videos: bool = True,
    robot_type: str = "franka_panda_sim",
    progress: bool = True,
) -> Path:
    """Writes the episodes of ``source`` (a dataset, or its directory: several joined by commas
    as ``faster train --data`` takes them) as a LeRobotDataset v3 into ``root`` (which must not
    exist yet); returns ``root``."""
    from tqdm.auto import tqdm

    data = source if isinstance(source, EpisodeDataset) else load_datasets(str(source))
    root = Path(root)
    if root.exists():
        raise InvalidArgumentError(f"{root} exists: export into a new directory")
    s = data.image_size
    features: dict[str, Any] = {
        camera_key(i): {
            "dtype": "video" if use_videos else "image",
            "shape": (s, s, 3),
            "names": ["height", "width", "channels"],
        }
        for i in range(data.num_cameras)
    }
    features[STATE] = {"dtype": "float32", "shape": (data.state_dim,), "names": None}
    features[ACTION] = {"dtype": "float32", "shape": (data.action_dim,), "names": None}
    fps = int(round(data.fps))
    out = LeRobotDataset.create(
        _repo_id(root, repo_id), fps=fps, features=features, root=root, robot_type=robot_type, use_videos=use_videos
    )
    for ep in tqdm(data.episodes, desc="export", unit="episode", disable=not progress):
        task = ep.prompt or DEFAULT_TASK
        for t in range(ep.length):
            frame = {camera_key(i): ep.images[t, i] for i in range(data.num_cameras)}
            frame.update({STATE: ep.state[t], ACTION: ep.actions[t], "task": task})
            out.add_frame(frame)
        out.save_episode()
    out.finalize()
    return root


def read_dataset(
    root: str | Path, horizon: int, *, lookback: int = 0, repo_id: str | None = None, **kwargs: Any
) -> LeRobotDataset:
    """The local v3 dataset at ``root``, each item with the ``action`` chunk of ``horizon``
    steps from its frame on (``action_is_pad`` past the episode's end), after the ``lookback``
    actions before it (the stale prefix's source; the first action repeated before the start)."""
    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise InvalidArgumentError(f"{root} is not a LeRobotDataset (no meta/info.json)")
    meta = LeRobotDataset(_repo_id(root, repo_id), root=root, episodes=[0]).meta
    dt = 1.0 / meta.fps
    return LeRobotDataset(
        _repo_id(root, repo_id),
        root=root,
        delta_timestamps={ACTION: [i * dt for i in range(-lookback, horizon)]},
        **kwargs,
    )


def to_episodes(root: str | Path, *, repo_id: str | None = None) -> EpisodeDataset:
    """A local v3 dataset as this project's episodes (images uint8 [T, C, S, S, 3], the cameras
    in key order; its task as the prompt). Every camera must be square and of one size."""
    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise InvalidArgumentError(f"{root} is not a LeRobotDataset (no meta/info.json)")
    ds = LeRobotDataset(_repo_id(root, repo_id), root=root)
    cams = sorted(k for k, f in ds.meta.features.items() if f["dtype"] in ("video", "image"))
    if not cams:
        raise InvalidArgumentError(f"{root} has no camera feature")
    shapes = {tuple(ds.meta.features[k]["shape"]) for k in cams}
    if len(shapes) != 1 or next(iter(shapes))[0] != next(iter(shapes))[1]:
        raise InvalidArgumentError(f"{root}: the cameras must be square and of one size, got {sorted(shapes)}")
    by_episode: dict[int, list[dict[str, Any]]] = {}
    for i in range(len(ds)):
        item = ds[i]
        by_episode.setdefault(int(item["episode_index"]), []).append(item)
    episodes = []
    for index in sorted(by_episode):
        frames = sorted(by_episode[index], key=lambda it: int(it["frame_index"]))
        images = np.stack([np.stack([_uint8_hwc(f[k].numpy()) for k in cams]) for f in frames])  # [T, C, S, S, 3]
        episodes.append(
            Episode(
                images=images,
                state=np.stack([f[STATE].numpy() for f in frames]).astype(np.float32),
                actions=np.stack([f[ACTION].numpy() for f in frames]).astype(np.float32),
                timestamps=np.array([float(f["timestamp"]) for f in frames], np.float64),
                prompt=str(frames[0]["task"]),
            )
        )
    return EpisodeDataset(episodes, fps=float(ds.fps), meta={"lerobot_root": str(root)})


def _uint8_hwc(chw: np.ndarray) -> np.ndarray:
    """A LeRobot frame (float CHW in [0, 1]) as uint8 HWC."""
    return np.clip(np.rint(chw.transpose(1, 2, 0) * 255.0), 0, 255).astype(np.uint8)
