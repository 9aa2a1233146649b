"""The pilot study of the paper's Section 3.2 (Figures 3 and 7-8) on our policy: `faster study`.

    faster study [--checkpoint reaction/faster] [--data data/reaction-heldout] [--samples 200] [--out DIR]

Without ``--data`` a shipped checkpoint is studied on its task's ``data/TASK-heldout``, which
the first run collects (:func:`faster.sim.rollout.heldout_dataset`, about a minute).

For ``samples`` held-out observations, the policy samples a chunk with the constant schedule
(the conventional sampler the pilot analyses; ``--schedule has`` for HAS) and records, at
every Euler step j, the actions A^{tau_j} and the velocity v_j, in the model's normalized
action units. Per action index i (the norm over the action dimensions):

- the straightness of the denoising path (the discretized S(A) of Section 3.2)::

      S_i = sum_j || (A^1_i - A^0_i) - v_theta(o, A^{tau_j}, tau_j)_i ||^2 * (tau_j,i - tau_{j+1},i)

  where A^1 is the noise and A^0 the final output (our velocity points from data to noise,
  ``x_tau = tau eps + (1 - tau) a``, so a straight path has ``v = A^1 - A^0``); 0 is a
  perfectly straight path;
- the deviation of the clean estimate ``x0_hat = A^{tau_j} - tau_j v_j`` (Section 3.2's
  extrapolation) from the final output, ``|| x0_hat_i - A^0_i ||``, per step j.

Each with its mean and +-2 standard errors over the samples. The paper's finding is that early
indices are straighter and their estimates settle sooner; :func:`summary` says whether ours
shows it. Also the hit-time curves u_i of HAS for alpha from 0.4 to 1.0 (Figure 6, eq. 5).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .._extras import requires

with requires("policy", __name__):
    import torch

from ..errors import InvalidArgumentError

__all__ = ["pilot_study", "summary", "format_tables", "plot", "ALPHAS"]

ALPHAS = (0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def _paths(policy, obs, noise: np.ndarray, schedule: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One sampling call, step by step: A^{tau_j} [N, H, D], v_j [N, H, D], the table [N + 1, H]
    and A^0 [H, D], normalized units."""
    table = policy.schedule(schedule).timestep_table(0)
    cache = policy.encode(obs)
    velocity = policy.velocity_fn(cache)
    x = torch.from_numpy(noise.copy())
    xs, vs = [], []
    for j in range(len(table) - 1):
        tau = torch.from_numpy(table[j])
        v = velocity(x, tau).float()
        xs.append(x.numpy().copy())
        vs.append(v.numpy().copy())
        x = x + v * torch.from_numpy(table[j + 1] - table[j])[:, None]
    return np.stack(xs), np.stack(vs), table, x.numpy()


def pilot_study(
    policy, dataset, samples: int = 200, seed: int = 0, schedule: str = "constant", progress: bool = True
) -> dict[str, Any]:
    """Straightness and clean-estimate deviation per action index (see the module)."""
    with requires("policy", __name__):
        from tqdm import tqdm

    from .openloop import held_out_samples

    if schedule not in ("constant", "has"):
        raise InvalidArgumentError(f"schedule must be 'constant' or 'has', got {schedule!r}")
    if samples < 2:
        raise InvalidArgumentError(f"samples must be >= 2 (standard errors), got {samples}")
    straight, deviation = [], []
    points = held_out_samples(policy, dataset, samples, seed)
    for obs, _item, noise in tqdm(points, total=samples, desc="pilot study", disable=not progress):
        xs, vs, table, a0 = _paths(policy, obs, noise, schedule)
        a1 = noise
        dtau = (table[:-1] - table[1:])[:, :, None]  # [N, H, 1], >= 0
        straight.append((((a1 - a0)[None] - vs) ** 2 * dtau).sum(-1).sum(0))  # [H]
        x0_hat = xs - table[:-1, :, None] * vs
        deviation.append(np.linalg.norm(x0_hat - a0[None], axis=-1))  # [N, H]
    s = np.stack(straight)
    dev = np.stack(deviation)
    n = len(s)
    early, late = s[:, :5].mean(1), s[:, -5:].mean(1)  # per sample: the verdict needs its uncertainty
    diff = late - early
    u = {f"{a:.1f}": [float(x) for x in _hit_times(policy, a)] for a in ALPHAS}
    return {
        "samples": n,
        "schedule": schedule,
        "horizon": policy.config.horizon,
        "steps": policy.config.num_steps,
        "straightness": {"mean": s.mean(0).tolist(), "sem": (s.std(0, ddof=1) / np.sqrt(n)).tolist()},
        "deviation": {"mean": dev.mean(0).tolist(), "sem": (dev.std(0, ddof=1) / np.sqrt(n)).tolist()},
        "late_minus_early": {"mean": float(diff.mean()), "sem": float(diff.std(ddof=1) / np.sqrt(n))},
        "hit_times": u,
    }


def _hit_times(policy, alpha: float) -> np.ndarray:
    from ..schedule import HorizonAwareSchedule

    cfg = policy.config
    return HorizonAwareSchedule(cfg.horizon, cfg.num_steps, alpha=alpha, u0=cfg.u0).hit_times(0)


def summary(result: dict[str, Any], early: int = 5) -> dict[str, Any]:
    """Whether the early indices are straighter (and their estimates closer at the first steps):
    means over the first ``early`` and the last ``early`` indices, and the Spearman rank
    correlation of straightness with the index."""
    s = np.asarray(result["straightness"]["mean"])
    dev = np.asarray(result["deviation"]["mean"])
    rank = np.argsort(np.argsort(s))
    idx = np.arange(len(s))
    rho = float(np.corrcoef(rank, idx)[0, 1])
    first_steps = dev[: max(1, len(dev) // 2)].mean(0)
    return {
        "straightness_early": float(s[:early].mean()),
        "straightness_late": float(s[-early:].mean()),
        "straightness_ratio_late_over_early": float(s[-early:].mean() / max(s[:early].mean(), 1e-12)),
        "straightness_spearman_with_index": rho,
        "deviation_first_half_early": float(first_steps[:early].mean()),
        "deviation_first_half_late": float(first_steps[-early:].mean()),
        # shown only if the per-sample difference (last 5 minus first 5 indices) exceeds 2 SEM
        "early_straighter": bool(result["late_minus_early"]["mean"] > 2 * result["late_minus_early"]["sem"]),
    }


def format_tables(result: dict[str, Any], indices=None) -> str:
    """The printed tables: straightness per index, deviation per step and index (both mean
    +- 2 SEM), the early-vs-late summary, and the hit times per alpha."""
    h = result["horizon"]
    indices = list(indices or sorted({0, 1, 2, 3, 5, 8, 12, 16, 20, h - 1} & set(range(h))))
    s, se = np.asarray(result["straightness"]["mean"]), np.asarray(result["straightness"]["sem"])
    dev, dse = np.asarray(result["deviation"]["mean"]), np.asarray(result["deviation"]["sem"])
    head = "index      " + " ".join(f"{i:>13}" for i in indices)
    lines = [
        f"Straightness S(A) per action index ({result['schedule']} schedule, {result['samples']} samples, "
        f"mean +- 2 SEM; 0 = straight)",
        head,
        "S(A)       " + " ".join(f"{s[i]:>6.3f}+-{2 * se[i]:<5.3f}" for i in indices),
        "",
        "Deviation || x0_hat - A^0 || per sampling step (rows) and action index (columns), mean +- 2 SEM",
        head,
    ]
    for j in range(len(dev)):
        lines.append(f"step {j + 1:>2}    " + " ".join(f"{dev[j, i]:>6.3f}+-{2 * dse[j, i]:<5.3f}" for i in indices))
    sm = summary(result)
    lines += [
        "",
        f"early indices (0-4) vs late ({h - 5}-{h - 1}): S = {sm['straightness_early']:.4f} vs "
        f"{sm['straightness_late']:.4f} (late / early = {sm['straightness_ratio_late_over_early']:.2f}); "
        f"Spearman(S, index) = {sm['straightness_spearman_with_index']:+.2f}; late - early = "
        f"{result['late_minus_early']['mean']:.4f} +- {2 * result['late_minus_early']['sem']:.4f} (2 SEM); "
        f"early straighter: {'yes' if sm['early_straighter'] else 'not shown'}",
    ]
    u = result["hit_times"]
    lines += ["", "Hit times u_i (eq. 5, d = 0) per alpha", "alpha  " + " ".join(f"{i:>6}" for i in indices)]
    for a, row in u.items():
        lines.append(f"{a:<6} " + " ".join(f"{row[i]:>6.3f}" for i in indices))
    return "\n".join(lines)


def plot(result: dict[str, Any], path: str | Path, title: str = "") -> Path:
    """A PNG with (a) straightness per index, (b) deviation per step for a few indices, both
    with +-2 SEM bands (Figure 3), and (c) the hit-time curves (Figure 6)."""
    from .._plotting import pyplot, save_figure

    plt = pyplot(f"{__name__}.plot")

    h = result["horizon"]
    idx = np.arange(h)
    fig, (ax_s, ax_d, ax_u) = plt.subplots(1, 3, figsize=(15, 4))
    s, se = np.asarray(result["straightness"]["mean"]), np.asarray(result["straightness"]["sem"])
    ax_s.plot(idx, s, color="#1f4e9c")
    ax_s.fill_between(idx, s - 2 * se, s + 2 * se, color="#1f4e9c", alpha=0.25)
    ax_s.set_xlabel("action index")
    ax_s.set_ylabel("straightness S(A) (+-2 SEM)")
    ax_s.set_title("(a) straightness of the denoising path")
    dev, dse = np.asarray(result["deviation"]["mean"]), np.asarray(result["deviation"]["sem"])
    cmap = plt.get_cmap("viridis")
    steps = np.arange(1, len(dev) + 1)
    for i in sorted({0, 2, 5, 10, 15, h - 1} & set(range(h))):
        c = cmap(i / max(1, h - 1))
        ax_d.plot(steps, dev[:, i], color=c, label=f"index {i}")
        ax_d.fill_between(steps, dev[:, i] - 2 * dse[:, i], dev[:, i] + 2 * dse[:, i], color=c, alpha=0.2)
    ax_d.set_xlabel("sampling step")
    ax_d.set_ylabel("|| x0_hat - A^0 || (+-2 SEM)")
    ax_d.set_title("(b) clean-estimate deviation")
    ax_d.legend(fontsize=8)
    for a, row in result["hit_times"].items():
        ax_u.plot(idx, row, label=f"alpha = {a}")
    ax_u.set_xlabel("action index")
    ax_u.set_ylabel("hit time u_i")
    ax_u.set_title("(c) HAS hit times (eq. 5)")
    ax_u.legend(fontsize=8)
    fig.suptitle(title or f"pilot study, {result['schedule']} schedule, {result['samples']} samples")
    return save_figure(fig, path)
