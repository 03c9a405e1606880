"""The study's learning-curve figure: one panel per stage, success against env steps for every algorithm.

Example::

    grouped = group_runs(collect_runs("results"), study)
    plot_curves(grouped, 360, Path("results/study/curves-beams360.png"), {"resamples": 10_000})
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tb3nav.platform.report import RunRecord, mean_curve, newest_per_seed

__all__ = ["plot_curves"]


def plot_curves(grouped: dict[tuple[str, int, int], list[RunRecord]], beams: int, path: Path,
                options: dict[str, Any]) -> Path:
    """The 2 x 3 grid (one panel per stage) of success against env steps: the mean over seeds, a band where two
    or more seeds give an interval, one colour per algorithm. ``options``: :func:`mean_curve`'s bootstrap ones."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stages = sorted({stage for (_, b, stage) in grouped if b == beams})
    algos = list(dict.fromkeys(algo for (algo, b, _) in grouped if b == beams))
    fig, axes = plt.subplots(2, 3, figsize=(13, 7), dpi=110, sharey=True)
    for ax, stage in zip(axes.flat, stages):
        for colour, algo in zip(plt.rcParams["axes.prop_cycle"].by_key()["color"], algos):
            kept, _ = newest_per_seed(grouped[(algo, beams, stage)])
            curve = mean_curve(kept, **options)
            if not curve["env_steps"]:
                continue
            ax.plot(curve["env_steps"], curve["mean"], "o-", ms=3, color=colour, label=f"{algo} (n={len(kept)})")
            band = [(x, lo, hi) for x, lo, hi in zip(curve["env_steps"], curve["ci_low"], curve["ci_high"])
                    if lo is not None]
            if band:
                ax.fill_between(*zip(*band), color=colour, alpha=0.2, lw=0)
        ax.set(title=f"stage {stage}", ylim=(-0.02, 1.02), xlabel="env steps")
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=7, loc="lower right")
    for ax in axes[:, 0]:
        ax.set_ylabel("success rate")
    fig.suptitle(f"{beams} beams: evaluation success (mean over seeds, 95 % bootstrap band)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
