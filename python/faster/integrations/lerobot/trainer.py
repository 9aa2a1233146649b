"""``faster train --init lerobot:DIR --data ...``: Alg. 1 fine-tuning of a LeRobot policy.

The run is LeRobot's own recipe with FASTER's loss in place of the policy's: the checkpoint's
policy (``from_pretrained``), its pre-processor made from the fine-tuning data's statistics
(``make_pre_post_processors``: normalization, tokenizer), a ``DataLoader`` over a local
LeRobotDataset v3 with the action chunk of each frame, AdamW with linear warm-up and a cosine
decay (``faster train``'s ``--lr``, ``--warmup-steps``, ``--min-lr-ratio``, ``--weight-decay``,
``--grad-clip``), and :func:`~faster.integrations.lerobot.training.faster_loss` with
``--mix-p``, ``--max-delay``, ``--rho-dist``, ``--final-token-loss``, ``--alpha`` and the
prefix remedies ``--delay-dist``, ``--run-delays``, ``--stale-prefix``, ``--prefix-noise``. ``--data``
is a v3 dataset (``lerobot:ROOT``, or a directory holding ``meta/info.json``) or this project's
demonstrations (``faster collect``; exported into ``OUT/dataset`` first).

The result, in ``--out``: the LeRobot checkpoint (``config.json``, ``model.safetensors``), its
pre- and post-processors, ``faster.json`` (the FASTER settings, which ``faster.load_policy
("lerobot:OUT")`` reads) and ``history.json`` (the loss every ``--log-every`` steps). Options of
this project's own trainer that it does not take (on-policy aggregates, prefix dropout and
perception lag, the staircase and independent schedules, resuming) are refused by name.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..._extras import requires
from ...errors import InvalidArgumentError
from ...policy.config import TrainConfig
from ...training.train import _lr_factor  # the same warm-up and cosine decay as faster train
from .loading import PREFIX
from .training import FasterLossConfig, faster_loss, save

with requires("lerobot", __name__):
    import torch

__all__ = ["train_lerobot", "UNSUPPORTED"]

#: TrainConfig fields the LeRobot trainer does not take (a value other than the default is refused).
UNSUPPORTED = (
    "aggregate",
    "prefix_dropout",
    "perception_lag",
    "independent",
    "staircase_p",
    "stop_at",
    "resume",
    "model",
)


def _refuse_unsupported(cfg: TrainConfig) -> None:
    defaults = {f.name: (f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default)
                for f in dataclasses.fields(TrainConfig)}  # fmt: skip
    set_ = [name for name in UNSUPPORTED if getattr(cfg, name) != defaults[name]]
    if set_:
        flags = ", ".join("--" + n.replace("_", "-") for n in set_)
        raise InvalidArgumentError(f"training a LeRobot policy does not take {flags}")


def _v3_root(data: str, out: Path, progress: bool) -> Path:
    """The v3 dataset to train on: ``data`` itself, or this project's demonstrations exported."""
    if data.startswith(PREFIX):
        return Path(data[len(PREFIX) :])
    if (Path(data) / "meta" / "info.json").is_file():
        return Path(data)
    from .dataset import export_dataset

    root = out / "dataset"
    if not (root / "meta" / "info.json").is_file():
        export_dataset(data, root, progress=progress)
    return root


def train_lerobot(cfg: TrainConfig, meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """Runs the fine-tuning (see the module); returns {"history", "final", "out", "steps", "seconds"}."""
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from tqdm.auto import tqdm

    from .dataset import read_dataset
    from .loading import checkpoint_type

    _refuse_unsupported(cfg)
    init = Path(cfg.init[len(PREFIX) :] if cfg.init.startswith(PREFIX) else cfg.init)
    kind = checkpoint_type(init)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    auto = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(auto if cfg.device == "auto" else cfg.device)
    policy = get_policy_class(kind).from_pretrained(str(init)).float().to(device)
    root = _v3_root(cfg.data, out, cfg.progress)
    ds = read_dataset(root, horizon=int(policy.config.chunk_size), lookback=cfg.stale_prefix)
    pre, post = make_pre_post_processors(policy.config, dataset_stats=ds.meta.stats)
    loss_cfg = FasterLossConfig(
        mix_p=cfg.mix_p,
        max_delay=cfg.max_delay,
        rho_dist=cfg.rho_dist,
        final_token_loss=cfg.final_token_loss,
        alpha=cfg.alpha,
        delay_dist=cfg.delay_dist,
        run_delays=tuple(cfg.run_delays),
        run_delay_weight=cfg.run_delay_weight,
        prefix_noise=cfg.prefix_noise,
        stale_prefix=cfg.stale_prefix,
    )
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    loader = torch.utils.data.DataLoader(
        ds, batch_size=cfg.batch_size, shuffle=True, drop_last=len(ds) >= cfg.batch_size,
        generator=torch.Generator().manual_seed(cfg.seed), num_workers=0,
    )  # fmt: skip
    rng = np.random.default_rng(cfg.seed)
    history: list[dict[str, float]] = []
    recent: list[float] = []
    policy.train()
    started = time.perf_counter()
    batches = iter(loader)
    bar = tqdm(total=cfg.steps, desc="train", disable=not cfg.progress, dynamic_ncols=True)
    for step in range(1, cfg.steps + 1):
        try:
            raw = next(batches)
        except StopIteration:
            batches = iter(loader)
            raw = next(batches)
        for group in opt.param_groups:
            group["lr"] = cfg.lr * _lr_factor(step - 1, cfg)
        loss, _ = faster_loss(policy, pre(raw), loss_cfg, rng=rng)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        recent.append(float(loss.detach()))
        bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            history.append({"step": step, "train": float(np.mean(recent))})
            bar.set_postfix(loss=f"{history[-1]['train']:.4f}")
            recent = []
    bar.close()
    seconds = time.perf_counter() - started
    policy.eval()
    record = {"init": str(init), "data": str(root), "steps": cfg.steps, "train_config": cfg.to_dict(), **(meta or {})}
    save(policy, out, loss_cfg, **record)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    (out / "history.json").write_text(json.dumps(history, indent=1) + "\n")
    final = history[-1] if history else {}
    return {"history": history, "final": final, "out": str(out), "steps": cfg.steps, "seconds": seconds, "rank": 0}
