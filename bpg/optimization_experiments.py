"""Reproductions of the journal's policy-optimisation experiments (section 6.2.2, Figures 3-5).

Each figure is a set of algorithms run at the sample sizes 5, 10, 20 and 40 for 100 updates,
averaged over independent runs from random initial parameters; every run of an algorithm at a
sample size is one entry of a single batched optimisation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from bpg import training

FIGURES = {
    "fig3": ("MCPG", "BPG", "BPNG"),
    "fig4": ("MCPG", "BPG-ML", "BPG-MC", "BPNG-ML", "BPNG-MC"),
    "fig5": ("MCPG", "BPG", "BPG-var", "BPG-snr", "BPG-adaptive"),
    # Figure 5's covariance-aware rules on the calibrated (heteroscedastic) Model 1
    "fig5-het": ("MCPG", "BPG-het", "BPG-var-het", "BPG-snr-het", "BPG-adaptive-het"),
    # ... and on the sandwich Model 1, the library's default; Figures 3 and 4 with it beside
    # the journal's homoscedastic Model 1
    "fig5-sandwich": ("MCPG", "BPG-sw", "BPG-var-sw", "BPG-snr-sw", "BPG-adaptive-sw"),
    "fig3-sandwich": ("MCPG", "BPG", "BPG-sw", "BPNG", "BPNG-sw"),
    "fig4-sandwich": (
        "MCPG",
        "BPG-ML",
        "BPG-ML-sw",
        "BPG-MC",
        "BPG-MC-sw",
        "BPNG-ML",
        "BPNG-ML-sw",
        "BPNG-MC",
        "BPNG-MC-sw",
    ),
}


@dataclass(frozen=True)
class FigureConfig:
    figure: str = "fig3"
    runs: int = 10_000
    num_updates: int = 100
    sample_sizes: tuple[int, ...] = training.SAMPLE_SIZES
    seed: int = 0
    algorithms: tuple[str, ...] | None = None  # default: the figure's


def run(config: FigureConfig, progress=None) -> dict:
    """Average exact expected cost per update for every algorithm and sample size.

    Returns the JSON layout ``{"sample_sizes", "optimum", "curves": {alg: {"M": [...]}},
    "stderr": {alg: {"M": [...]}}, "paths": {alg: {"M": mean paths per update}}}``.
    ``progress(done, total, label)`` is called after every update of every optimisation.
    """
    algorithms = config.algorithms or FIGURES[config.figure]
    curves, stderr, paths = {}, {}, {}
    total = len(algorithms) * len(config.sample_sizes) * config.num_updates
    done = 0
    for name in algorithms:
        curves[name], stderr[name], paths[name] = {}, {}, {}
        for m in config.sample_sizes:
            callback = training.progress_callback(progress, done, total, f"{name} M={m}")
            history = training.run(
                training.RunConfig(
                    algorithm=name,
                    sample_size=m,
                    runs=config.runs,
                    num_updates=config.num_updates,
                    seed=config.seed,
                ),
                callback=callback,
            )
            done += config.num_updates
            costs = torch.stack(history.expected_return)  # (N + 1) x runs
            curves[name][str(m)] = costs.mean(-1).tolist()
            stderr[name][str(m)] = (costs.std(-1) / math.sqrt(config.runs)).tolist()
            paths[name][str(m)] = torch.stack(history.num_paths).double().mean().item()
    return {
        "figure": config.figure,
        "sample_sizes": list(config.sample_sizes),
        "optimum": training.OPTIMUM,
        "runs": config.runs,
        "curves": curves,
        "stderr": stderr,
        "paths_per_update": paths,
    }


def format_summary(out: dict, updates=(10, 50, 100)) -> str:
    """Average cost +- standard error at the given updates, per algorithm and sample size."""
    head = " | ".join(f"update {u}" for u in updates)
    lines = [
        f"| algorithm | M | {head} | paths/update |",
        "|---|---|" + "---|" * len(updates) + "---|",
    ]
    for name, by_m in out["curves"].items():
        for m, curve in by_m.items():
            cells = [f"{curve[u]:.4f} +- {out['stderr'][name][m][u]:.4f}" for u in updates]
            lines.append(
                f"| {name} | {m} | {' | '.join(cells)} | {out['paths_per_update'][name][m]:.1f} |"
            )
    return "\n".join(lines)


def plot(out: dict, path: str) -> None:
    """One panel per sample size: average expected cost against updates, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = out["sample_sizes"]
    fig, axes = plt.subplots(1, len(sizes), figsize=(4 * len(sizes), 3.6), sharey=True)
    for ax, m in zip(axes, sizes, strict=True):
        for name, by_m in out["curves"].items():
            ax.plot(by_m[str(m)], label=name, linewidth=1.4)
        ax.axhline(out["optimum"], color="black", linestyle=":", label="optimum")
        ax.set_yscale("log")
        ax.set_xlabel("number of updates")
        ax.set_title(f"M = {m}")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("average expected cost")
    axes[-1].legend(fontsize=8)
    fig.suptitle(f"LQR policy optimisation ({out['figure']}), {out['runs']} runs")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
