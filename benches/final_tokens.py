"""The flow-matching loss of a checkpoint on held-out demonstrations, split by token kind (issue 14).

    .venv/bin/python benches/final_tokens.py --checkpoint runs/norm/pick/faster --data data/pick-heldout \
        [--checkpoint ... --data ...] --json benches/results/recipe/live/final_tokens.json

Eq. supp5 on the same chunks, draws (rho, d, eps) and seed for every checkpoint, three ways: the
HAS rows over every token i >= d (``has_all``, the loss as the paper writes it and as
``val_has`` logged it before), the HAS rows over the tokens with tau_i > 0 only (``has_live``,
the ones whose velocity the sampler uses), and the constant rows (``constant``); also the share
of HAS tokens that are finalized (tau_i = 0 with i >= d). A finalized token's target eps - a is
unpredictable from its clean input, so ``has_all`` carries about that share of irreducible loss:
compare ``has_live`` with ``constant``, not ``has_all``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from faster.policy.checkpoint import load_checkpoint, read_config
from faster.policy.config import TrainConfig
from faster.schedule import HorizonAwareSchedule
from faster.training.data import ChunkLoader, load_datasets
from faster.training.train import draw_training_times, flow_matching_loss, loss_mask


@torch.no_grad()
def split_losses(checkpoint: str, data: str, batches: int = 20, batch: int = 64, seed: int = 0) -> dict:
    net, _ = load_checkpoint(checkpoint)
    net.eval()
    pcfg, meta = read_config(checkpoint)
    h = pcfg.horizon
    train_cfg = meta.get("train_config", {})
    cfg = TrainConfig(data=data, out="", mix_p=0.5, max_delay=int(train_cfg.get("max_delay", 10)))
    schedule = HorizonAwareSchedule(h, pcfg.num_steps, pcfg.alpha, pcfg.u0)
    loader = ChunkLoader(load_datasets(data), h, pcfg.max_prompt_tokens, seed=seed + 1)
    rng, gen = np.random.default_rng(seed + 2), torch.Generator().manual_seed(seed + 3)
    out: dict[str, list[float]] = {"has_all": [], "has_live": [], "constant": [], "final_share": []}
    for _ in range(batches):
        chunk = {k: torch.from_numpy(v) for k, v in loader.sample(batch).items()}
        draws = draw_training_times(rng, batch, cfg, h)
        eps = torch.randn(batch, h, pcfg.action_dim, generator=gen)
        for has in (True, False):
            tau, mask = (torch.from_numpy(x) for x in schedule.training_timesteps(draws["rho"], draws["delay"], has))
            if has:
                live = loss_mask(tau, mask, final_token_loss=False)
                out["has_all"].append(float(flow_matching_loss(net, chunk, tau, mask, eps, net)))
                out["has_live"].append(float(flow_matching_loss(net, chunk, tau, live, eps, net)))
                out["final_share"].append(float((mask & ~live).sum() / mask.sum()))
            else:
                out["constant"].append(float(flow_matching_loss(net, chunk, tau, mask, eps, net)))
    return {
        "checkpoint": checkpoint,
        "data": data,
        "final_token_loss": bool(train_cfg.get("final_token_loss", True)),
        "chunks": batches * batch,
        **{k: float(np.mean(v)) for k, v in out.items()},
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", action="append", required=True)
    p.add_argument("--data", action="append", required=True, help="one per --checkpoint")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    if len(args.data) != len(args.checkpoint):
        raise SystemExit("give one --data per --checkpoint")
    torch.set_num_threads(1)
    rows = [split_losses(c, d) for c, d in zip(args.checkpoint, args.data)]
    head = ("final tokens in loss", "has_all", "has_live", "constant", "final")
    print(f"{'checkpoint':<30} {head[0]:>20} {head[1]:>8} {head[2]:>9} {head[3]:>9} {head[4]:>6}")
    for r in rows:
        print(
            f"{r['checkpoint']:<30} {str(r['final_token_loss']):>20} {r['has_all']:>8.4f} {r['has_live']:>9.4f} "
            f"{r['constant']:>9.4f} {r['final_share']:>6.3f}"
        )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"rows": rows}, indent=1))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
