"""The picture of the README: each action index's flow time over the denoising steps, under the
constant schedule and under the Horizon-Aware Schedule (Section 3.3, eq. supp2 and eq. supp4).

    .venv/bin/python benches/plot_schedule.py     # -> benches/results/has_schedule.png

Nothing is measured: the tables come from the Rust core (``timestep_table``, ``finalize_steps``)
at H = 30, N = 10, alpha = 0.6 and a delay of 3, the shipped policies' shape.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import faster
from faster._plotting import pyplot, save_figure

OUT = Path(__file__).resolve().parent / "results" / "has_schedule.png"


def plot(out: Path, horizon: int = 30, steps: int = 10, alpha: float = 0.6, delay: int = 3) -> Path:
    plt = pyplot("the schedule figure")
    schedules = {
        "constant schedule: every action final after step N": faster.ConstantSchedule(horizon=horizon, steps=steps),
        "HAS: the first action final after one step": faster.HorizonAwareSchedule(
            horizon=horizon, steps=steps, alpha=alpha
        ),
    }
    fig, (*axes, bar) = plt.subplots(1, 3, figsize=(10.5, 3.8), gridspec_kw={"width_ratios": [1, 1, 0.04]})
    axes[1].sharey(axes[0])
    for ax, (title, schedule) in zip(axes, schedules.items()):
        table = np.asarray(
            schedule.timestep_table(delay=delay)
        )  # [N + 1, H]: tau before each step, then after the last
        final = np.asarray(schedule.finalize_steps(delay=delay))
        image = ax.imshow(table[:-1].T, aspect="auto", origin="lower", cmap="magma_r", vmin=0, vmax=1,
                          extent=(0.5, steps + 0.5, -0.5, horizon - 0.5))  # fmt: skip
        valid = np.arange(delay, horizon)
        edge = np.repeat(final[valid] + 0.5, 2)  # index i is final from the right edge of its step on
        rows = np.ravel([(i - 0.5, i + 0.5) for i in valid])
        ax.plot(edge, rows, color="tab:cyan", lw=2, label="final after this step")
        ax.axhspan(-0.5, delay - 0.5, color="tab:green", alpha=0.35, label=f"prefix (d = {delay}): clean")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("Euler step j")
        ax.set_xticks(range(1, steps + 1))
    axes[0].set_ylabel("action index i")
    axes[1].legend(loc="upper left", fontsize=8)
    fig.colorbar(image, cax=bar, label="flow time tau (1 = noise, 0 = clean)")
    fig.suptitle(f"Each action's flow time before each step (H = {horizon}, N = {steps}, alpha = {alpha})", fontsize=11)
    return save_figure(fig, out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=OUT)
    print(f"wrote {plot(parser.parse_args().out)}")


if __name__ == "__main__":
    main()
