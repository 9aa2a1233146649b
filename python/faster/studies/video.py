"""Videos of closed-loop episodes: one labelled pane per mode, side by side, on simulated time.

:class:`StateRecorder` wraps an environment and keeps the physics state after every control
period (a copy of a few hundred floats, so a wall-clock episode keeps its timing);
:meth:`StateRecorder.render_frames` renders them afterwards, one frame every other tick (15 fps
of simulated time at the 30 Hz control rate). :func:`compose_side_by_side` lays the panes out
(pure: frames and labels in, PIL images out): frame k of every pane shows the same simulated
time, an episode that ended earlier holds its last frame ("ended"), and each pane is labelled
with its mode, the simulated clock, "ball launched" from the launch on and "responds +N ms"
from the moment the arm responds on, with a coloured border flash there. :func:`save_gif`
writes the images with one shared palette.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._extras import requires
from ..errors import InvalidArgumentError

__all__ = ["StateRecorder", "Pane", "PaneFrame", "pane_frame", "compose_side_by_side", "save_gif"]

BORDER = 5  # px around each pane's image; it flashes when the arm responds
HEADER = 70  # px of label lines above each pane's image
BACKGROUND = (24, 24, 28)
TEXT = (235, 235, 235)
DIM = (150, 150, 150)
LAUNCH = (255, 110, 80)
RESPONSE = (80, 220, 120)
FLASH = (255, 212, 0)
_EPS = 1e-6


class StateRecorder:
    """An environment that records its physics state after every executed control period.

    It passes everything through to ``env`` (``run_closed_loop_episode(StateRecorder(env),
    ...)``); :meth:`reset` starts a new recording. Copying the state costs microseconds, where
    rendering a frame costs tens of milliseconds on a CPU: the frames are rendered after the
    episode, so recording does not slow a wall-clock control loop."""

    def __init__(self, env: Any):
        import mujoco

        self.env = env
        self.states: list[np.ndarray] = []
        self.times: list[float] = []  # simulated time of each recorded state
        self._spec = mujoco.mjtState.mjSTATE_INTEGRATION

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def reset(self, seed: int) -> dict[str, Any]:
        self.states, self.times = [], []
        return self.env.reset(seed)

    def step(self, action: Any, obs_time: float | None = None):
        import mujoco

        ran = not self.env.info.done  # after the end nothing runs (and nothing is recorded)
        info = self.env.step(action, obs_time=obs_time)
        if ran:
            env = self.env
            state = np.empty(mujoco.mj_stateSize(env.model, self._spec))
            mujoco.mj_getState(env.model, env.data, state, self._spec)
            self.states.append(state)
            self.times.append(env.time)
        return info

    def render_frames(self, size: int, camera: str = "main", every: int = 2) -> list[np.ndarray]:
        """RGB frames uint8 [size, size, 3] of every ``every``-th recorded state from the first
        (the ticks ``run_closed_loop_episode(frames=...)`` renders); the environment's state is
        restored afterwards."""
        import mujoco

        env = self.env
        current = np.empty(mujoco.mj_stateSize(env.model, self._spec))
        mujoco.mj_getState(env.model, env.data, current, self._spec)
        frames = []
        try:
            for state in self.states[::every]:
                mujoco.mj_setState(env.model, env.data, state, self._spec)
                mujoco.mj_forward(env.model, env.data)
                frames.append(env.render(camera, size))
        finally:
            mujoco.mj_setState(env.model, env.data, current, self._spec)
            mujoco.mj_forward(env.model, env.data)
        return frames


@dataclass(frozen=True)
class Pane:
    """One mode's episode: ``frames`` (uint8 [S, S, 3]; frame k at simulated time ``t0 + k *
    frame_dt`` of :func:`compose_side_by_side`), the ball's ``launch_time`` (simulated s, None:
    no launch) and ``reaction``, the time from the launch to the arm's response (s, None: no
    response)."""

    label: str
    frames: Sequence[np.ndarray]
    launch_time: float | None = None
    reaction: float | None = None

    @property
    def response_time(self) -> float | None:
        """The simulated time of the response (launch + reaction)."""
        if self.launch_time is None or self.reaction is None:
            return None
        return self.launch_time + self.reaction


@dataclass(frozen=True)
class PaneFrame:
    """What a pane shows at composite frame k: simulated time ``t``, the index of the episode
    frame shown (``source``: the last one once the episode has ``ended``), whether the ball
    was ``launched`` and the arm ``responded`` by then, and whether the border ``flash``-es."""

    t: float
    source: int
    ended: bool
    launched: bool
    responded: bool
    flash: bool


def _first_frame_at(time: float, t0: float, frame_dt: float) -> int:
    """The first composite frame whose simulated time is at or after ``time``."""
    return max(0, math.ceil((time - t0) / frame_dt - _EPS))


def pane_frame(pane: Pane, k: int, t0: float = 1 / 30, frame_dt: float = 1 / 15, flash_frames: int = 3) -> PaneFrame:
    """What ``pane`` shows at composite frame ``k`` (see :class:`PaneFrame`): the border flashes
    for ``flash_frames`` frames from the first frame at or after the response."""
    if not pane.frames:
        raise InvalidArgumentError(f"pane {pane.label!r} has no frames")
    t = t0 + k * frame_dt
    last = len(pane.frames) - 1
    launched = pane.launch_time is not None and k >= _first_frame_at(pane.launch_time, t0, frame_dt)
    respond = pane.response_time
    r = None if respond is None else _first_frame_at(respond, t0, frame_dt)
    return PaneFrame(
        t=t,
        source=min(k, last),
        ended=k > last,
        launched=launched,
        responded=r is not None and k >= r,
        flash=r is not None and r <= k < r + flash_frames,
    )


def _font(size: int):
    with requires("sim", __name__):
        from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


def compose_side_by_side(
    panes: Sequence[Pane], t0: float = 1 / 30, frame_dt: float = 1 / 15, flash_frames: int = 3, font_size: int = 16
) -> list:
    """The side-by-side video as PIL RGB images, one per composite frame: pane i (left to
    right) shows ``panes[i]`` at the frame's simulated time ``t0 + k * frame_dt``, under
    ``HEADER`` px of labels (the mode; the clock; "ball launched"; "ended" once it holds its
    last frame; "responds +N ms"), inside a ``BORDER`` px border that flashes on the
    response. The video lasts as long as the longest episode, and on until every response
    has flashed (one that comes after its episode ended flashes on the held last frame, marked
    "after the end") and one frame more."""
    with requires("sim", __name__):
        from PIL import Image, ImageDraw

    if not panes:
        raise InvalidArgumentError("no panes to compose")
    shapes = {np.asarray(p.frames[0]).shape if p.frames else None for p in panes}
    if None in shapes:
        raise InvalidArgumentError(f"panes without frames: {[p.label for p in panes if not p.frames]}")
    if len(shapes) != 1:
        raise InvalidArgumentError(f"the panes' frames differ in shape: {sorted(shapes)}")
    ((h, w, _),) = shapes
    n = max(len(p.frames) for p in panes)
    for p in panes:  # a late response flashes on the held last frame, and the video ends after it
        if p.response_time is not None:
            n = max(n, _first_frame_at(p.response_time, t0, frame_dt) + flash_frames + 1)
    font = _font(font_size)
    small = _font(max(8, font_size - 2))
    pane_w, pane_h = w + 2 * BORDER, HEADER + h + 2 * BORDER
    line = (HEADER - 4) // 3
    images = []
    for k in range(n):
        img = Image.new("RGB", (pane_w * len(panes), pane_h), BACKGROUND)
        draw = ImageDraw.Draw(img)
        for i, p in enumerate(panes):
            f = pane_frame(p, k, t0, frame_dt, flash_frames)
            x = i * pane_w
            if f.flash:
                draw.rectangle([x, HEADER, x + pane_w - 1, pane_h - 1], fill=FLASH)
            img.paste(
                Image.fromarray(np.ascontiguousarray(p.frames[f.source], dtype=np.uint8)), (x + BORDER, HEADER + BORDER)
            )
            draw.text((x + BORDER, 3), p.label, fill=TEXT, font=font)
            draw.text((x + pane_w - BORDER, 3), f"t = {f.t:.2f} s", fill=TEXT, font=font, anchor="ra")
            if f.launched:
                draw.text((x + BORDER, 3 + line), f"ball launched ({p.launch_time:.2f} s)", fill=LAUNCH, font=small)
            if f.ended:
                draw.text((x + pane_w - BORDER, 3 + line), "ended", fill=DIM, font=small, anchor="ra")
            if f.responded:
                late = " (after the end)" if _first_frame_at(p.response_time, t0, frame_dt) >= len(p.frames) else ""
                draw.text(
                    (x + BORDER, 3 + 2 * line), f"responds +{1e3 * p.reaction:.0f} ms{late}", fill=RESPONSE, font=font
                )
        images.append(img)
    return images


def save_gif(images: Sequence, path: str | Path, fps: float = 15.0, hold_last: float = 1.5) -> Path:
    """Writes PIL images as a looping GIF at ``fps``, the last one shown ``hold_last`` s: one
    palette for all the frames (taken from a few of them and the label colours), no dithering,
    so that only what changes between frames is stored."""
    with requires("sim", __name__):
        from PIL import Image

    if not images:
        raise InvalidArgumentError("no frames to write")
    images = [im.convert("RGB") for im in images]
    w, h = images[0].size
    picks = sorted({0, len(images) // 3, 2 * len(images) // 3, len(images) - 1})
    sample = Image.new("RGB", (w, h * len(picks) + 8))
    for j, idx in enumerate(picks):
        sample.paste(images[idx], (0, j * h))
    for j, colour in enumerate((BACKGROUND, TEXT, DIM, LAUNCH, RESPONSE, FLASH)):  # always in the palette
        sample.paste(colour, (j * 8, h * len(picks), j * 8 + 8, h * len(picks) + 8))
    palette = sample.quantize(colors=255, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    frames = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in images]
    # GIF delays are in centiseconds: round the frames' start times, so the video keeps to the clock
    starts = [10 * round(100 * k / fps) for k in range(len(frames))]
    durations = [b - a for a, b in zip(starts, starts[1:])] + [max(10 * round(100 / fps), 10 * round(100 * hold_last))]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=durations, loop=0, optimize=False)
    return path
