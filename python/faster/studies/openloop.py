"""Open-loop error analysis (the paper's Appendix error analysis): how far a policy's sampled
chunk is from the demonstrated one, per action index, under HAS and under the constant schedule.

    faster openloop --checkpoint DIR --data HELD_OUT_DATASET [--chunks 200] [--plot out.png]

For ``chunks`` random (episode, step) pairs of the held-out demonstrations, both schedules
sample from the same observation with the same noise; the table is the mean absolute error per
action index (robot units, averaged over the action dimensions), with its standard error.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..training.data import ChunkLoader, EpisodeDataset

__all__ = ["held_out_samples", "open_loop_errors", "format_table", "plot_errors"]


def held_out_samples(policy, dataset: EpisodeDataset, count: int, seed: int = 0):
    """``count`` random (observation, demonstrated chunk, noise) triples of ``dataset``, the
    same ones for the same seed: one uniformly drawn step of one episode each."""
    cfg = policy.config
    loader = ChunkLoader(dataset, cfg.horizon, cfg.max_prompt_tokens, seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(count):
        flat = int(rng.integers(0, len(loader)))
        e = int(np.searchsorted(loader._starts, flat, side="right") - 1)
        t = flat - int(loader._starts[e])
        ep = dataset.episodes[e]
        item = loader.chunk(e, t)
        obs = {"images": ep.images[t], "state": ep.state[t], "prompt": ep.prompt}
        noise = rng.standard_normal((cfg.horizon, cfg.action_dim)).astype(np.float32)
        yield obs, item, noise


def open_loop_errors(
    policy, dataset: EpisodeDataset, chunks: int = 200, seed: int = 0, schedules=("has", "constant")
) -> dict[str, Any]:
    """Mean absolute error per action index between the sampled chunk and the demonstrated
    one, under each schedule, for ``chunks`` held-out samples (:func:`held_out_samples`), with
    standard errors."""
    errors = {s: [] for s in schedules}
    cfg = policy.config
    for obs, item, noise in held_out_samples(policy, dataset, chunks, seed):
        for s in schedules:
            chunk = policy.infer(obs, schedule=s, noise=noise)
            errors[s].append(np.abs(chunk - item["actions"]).mean(-1))
    out = {"chunks": chunks, "horizon": cfg.horizon}
    for s in schedules:
        err = np.stack(errors[s])
        chunk = err.mean(1)  # per chunk: the indices of one chunk are not independent samples
        out[s] = {
            "mae": err.mean(0).tolist(),
            "sem": (err.std(0) / np.sqrt(len(err))).tolist(),
            "mean": float(err.mean()),
            "mean_sem": float(chunk.std(ddof=1) / np.sqrt(len(chunk))) if len(chunk) > 1 else 0.0,
            "mean_0_3": float(err[:, :4].mean()),
            "mean_0_3_sem": float(err[:, :4].mean(1).std(ddof=1) / np.sqrt(len(chunk))) if len(chunk) > 1 else 0.0,
        }
    return out


def format_table(result: dict[str, Any]) -> str:
    """The printed table of :func:`open_loop_errors` (a row per schedule, a column per index)."""
    lines = [f"{'index':>5} {'HAS MAE':>10} {'const MAE':>10} {'HAS/const':>9}"]
    for i in range(result["horizon"]):
        h, c = result["has"]["mae"][i], result["constant"]["mae"][i]
        lines.append(f"{i:>5} {h:>10.4f} {c:>10.4f} {h / c:>9.2f}")
    lines.append(
        f"{'mean':>5} {result['has']['mean']:>10.4f} {result['constant']['mean']:>10.4f} "
        f"{result['has']['mean'] / result['constant']['mean']:>9.2f}"
    )
    return "\n".join(lines)


def plot_errors(result: dict[str, Any], path: str | Path, title: str = "") -> Path:
    """A PNG of the error per action index with +-2 SEM bands, one line per schedule."""
    from .._plotting import pyplot, save_figure

    plt = pyplot(f"{__name__}.plot_errors")

    fig, ax = plt.subplots(figsize=(6, 3.4))
    idx = np.arange(result["horizon"])
    for s, label in (("has", "HAS (FASTER)"), ("constant", "constant schedule")):
        mae, sem = np.array(result[s]["mae"]), np.array(result[s]["sem"])
        ax.plot(idx, mae, marker="o", ms=3, label=label)
        ax.fill_between(idx, mae - sem, mae + sem, alpha=0.2)
    ax.set_xlabel("action index in the chunk")
    ax.set_ylabel("mean absolute error (rad)")
    ax.set_title(title or f"open-loop error, {result['chunks']} held-out chunks")
    ax.legend()
    return save_figure(fig, path)
