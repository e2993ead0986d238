"""Calibration of the gradient posteriors: coverage of their intervals against the nominal level.

For each set-up (the journal's LQR, three held-out LQR policies and the bandit), estimator and
sample size ``M``, independent repetitions are drawn, and for each nominal level the fraction of
marginal credible intervals
(:meth:`bq.pg.GradientPosterior.interval`, per gradient component) that contain the exact
gradient is counted. A calibrated posterior covers its nominal level; the mean squared
standardised error (1 when calibrated) and the mean squared error are recorded too. Every
repetition of a sample size is one entry of a single batched estimator call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

import bq
import policies
import tasks

#: the estimators compared: name -> factory(fisher). "Model 1" and "Model 2" are the library's
#: defaults (the sandwich posterior); the journal's homoscedastic models are labelled as such.
ESTIMATORS = {
    "Model 1": lambda fisher: bq.pg.Model1(fisher),
    "Model 1 (journal's)": lambda fisher: bq.pg.Model1(fisher, noise_model="homoscedastic"),
    "Model 1 (heteroscedastic)": lambda fisher: bq.pg.Model1(fisher, noise_model="heteroscedastic"),
    "Model 2": lambda fisher: bq.pg.Model2(fisher),
    "Model 2 (journal's)": lambda fisher: bq.pg.Model2(fisher, noise_model="homoscedastic"),
    "Model 2 (heteroscedastic)": lambda fisher: bq.pg.Model2(fisher, noise_model="heteroscedastic"),
    "Model 2 (papers' kernel)": lambda fisher: bq.pg.Model2(
        fisher, bias=0.0, noise_model="homoscedastic"
    ),
    "Monte Carlo": lambda fisher: bq.pg.MonteCarlo(fisher),
}

#: the LQR policies (gain, std) of the set-ups: the journal's, and three held out from every
#: choice of the models (an easy one, a stiff one, and one close to instability, whose returns
#: have the heaviest tails)
LQR_POLICIES = {
    "lqr": (-0.2, 1.0),
    "lqr-easy": (-0.5, 0.5),
    "lqr-stiff": (-1.0, 0.3),
    "lqr-heavy": (-0.1, 2.0),
}

#: the set-ups: the LQR policies and Table 2's bandit, r(a) = a^2
SETUPS = (*LQR_POLICIES, "bandit")

TITLES = {
    **{name: f"LQR (gain {g}, std {s})" for name, (g, s) in LQR_POLICIES.items()},
    "bandit": "bandit, r(a) = a^2",
}


@dataclass(frozen=True)
class CalibrationConfig:
    runs: int = 1500
    sample_sizes: tuple[int, ...] = (5, 10, 20, 50, 100)
    levels: tuple[float, ...] = (0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99)
    setups: tuple[str, ...] = SETUPS
    estimators: tuple[str, ...] = tuple(ESTIMATORS)
    seed: int = 0


def _setup(name: str):
    """``(task, policy, exact Fisher information)`` of a set-up."""
    if name in LQR_POLICIES:
        gain, std = LQR_POLICIES[name]
        task, policy = tasks.LQR(), policies.LinearGaussianPolicy(gain=gain, std=std)
        return task, policy, task.fisher_information(policy).detach()
    policy = policies.GaussianBanditPolicy(0.0, 1.0)
    return tasks.Bandit.quadratic(), policy, policy.fisher_information().detach()


def run(config: CalibrationConfig = CalibrationConfig(), progress=None) -> dict:
    """Coverage per set-up, estimator, sample size and level.

    Returns ``{"levels", "sample_sizes", "runs", "coverage": {setup: {estimator: {M: [per
    level]}}}, "mean_sq_z": {...: {M: value}}, "mse": {...: {M: value}}}``.
    ``progress(done, total, label)`` is called after each sample size of each set-up.
    """
    total, done = len(config.setups) * len(config.sample_sizes), 0
    coverage, mean_sq_z, mse = {}, {}, {}
    for setup in config.setups:
        task, policy, fisher = _setup(setup)
        exact = task.gradient(policy).detach()
        estimators = {name: ESTIMATORS[name](fisher) for name in config.estimators}
        generator = torch.Generator().manual_seed(config.seed)
        coverage[setup] = {name: {} for name in estimators}
        mean_sq_z[setup] = {name: {} for name in estimators}
        mse[setup] = {name: {} for name in estimators}
        for m in config.sample_sizes:
            paths = tasks.rollout(task, policy, m, generator=generator, batch_shape=(config.runs,))
            scores, returns = paths.scores.detach(), paths.returns.detach()
            for name, estimator in estimators.items():
                post = estimator.estimate(scores, returns)
                rates = []
                for level in config.levels:
                    lower, upper = post.interval(level)
                    inside = (lower <= exact) & (exact <= upper)
                    rates.append(inside.double().mean().item())
                err = post.mean - exact
                z = err / post.stddev.clamp_min(1e-300)
                coverage[setup][name][str(m)] = rates
                mean_sq_z[setup][name][str(m)] = z.square().mean().item()
                mse[setup][name][str(m)] = err.square().sum(-1).mean().item()
            done += 1
            if progress is not None:
                progress(done, total, f"{setup} M={m}")
    return {
        "levels": list(config.levels),
        "sample_sizes": list(config.sample_sizes),
        "runs": config.runs,
        "seed": config.seed,
        "coverage": coverage,
        "mean_sq_z": mean_sq_z,
        "mse": mse,
    }


def format_table(out: dict, level: float = 0.9) -> str:
    """Coverage of the nominal-``level`` intervals per estimator and ``M``, one table per set-up
    (the mean squared standardised error in brackets)."""
    k = min(range(len(out["levels"])), key=lambda i: abs(out["levels"][i] - level))
    sizes = out["sample_sizes"]
    lines = []
    for setup, rows in out["coverage"].items():
        lines.append(
            f"{TITLES.get(setup, setup)}: nominal {out['levels'][k]:.0%} intervals, "
            f"{out['runs']} runs"
        )
        lines.append("| estimator | " + " | ".join(f"M = {m}" for m in sizes) + " |")
        lines.append("|---" * (len(sizes) + 1) + "|")
        for name, by_m in rows.items():
            cells = [
                f"{by_m[str(m)][k]:.1%} (z² {out['mean_sq_z'][setup][name][str(m)]:.2g})"
                for m in sizes
            ]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines).rstrip()


def plot(out: dict, path: str) -> None:
    """Coverage against nominal level: one row per set-up, one panel per sample size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    setups, sizes, levels = list(out["coverage"]), out["sample_sizes"], out["levels"]
    fig, axes = plt.subplots(
        len(setups), len(sizes), figsize=(3.2 * len(sizes), 3.2 * len(setups)), squeeze=False
    )
    for row, setup in zip(axes, setups, strict=True):
        for ax, m in zip(row, sizes, strict=True):
            ax.plot([0.45, 1.0], [0.45, 1.0], color="black", linestyle=":", linewidth=1)
            for name, by_m in out["coverage"][setup].items():
                ax.plot(levels, by_m[str(m)], marker="o", markersize=3, label=name)
            ax.set_xlim(0.45, 1.0)
            ax.set_ylim(0.2, 1.01)
            ax.set_title(f"{TITLES.get(setup, setup)}, M = {m}", fontsize=8)
            ax.set_xlabel("nominal level")
            ax.grid(alpha=0.3)
        row[0].set_ylabel("coverage")
    axes[0][-1].legend(fontsize=6, loc="lower right")
    fig.suptitle(f"Coverage of the marginal intervals, {out['runs']} runs")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def nominal_z(level: float) -> float:
    """The Gaussian half-width of a central ``level`` interval (1.645 at 90 %)."""
    return math.sqrt(2.0) * torch.erfinv(torch.tensor(level, dtype=torch.float64)).item()
