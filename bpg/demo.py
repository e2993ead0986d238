"""The demos: policy optimisation on the LQR (the main job) and a quadrature example."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

import bq
from bpg import training


# --- the main job: Bayesian policy gradient against Monte Carlo on the same budget ---------------
@dataclass(frozen=True)
class PolicyDemoConfig:
    """BPG and MCPG on the journal's LQR, same paths per update, same number of updates."""

    sample_size: int = 10
    num_updates: int = 100
    runs: int = 500
    seed: int = 0
    algorithms: tuple[str, ...] = ("MCPG", "BPG", "BPNG")


def run_policy_demo(config: PolicyDemoConfig = PolicyDemoConfig(), progress=None) -> dict:
    """Average exact expected cost along the way, per algorithm (Table 3 learning rates).

    ``progress(done, total, label)`` is called after every update of every algorithm.
    """
    curves = {}
    total = len(config.algorithms) * config.num_updates
    for i, name in enumerate(config.algorithms):
        callback = training.progress_callback(progress, i * config.num_updates, total, name)
        history = training.run(
            training.RunConfig(
                algorithm=name,
                sample_size=config.sample_size,
                runs=config.runs,
                num_updates=config.num_updates,
                seed=config.seed,
            ),
            callback=callback,
        )
        costs = torch.stack(history.expected_return)
        curves[name] = {
            "mean": costs.mean(-1).tolist(),
            "stderr": (costs.std(-1) / math.sqrt(config.runs)).tolist(),
        }
    return {
        "config": vars(config) | {"algorithms": list(config.algorithms)},
        "optimum": training.OPTIMUM,
        "curves": curves,
    }


def format_policy_demo(out: dict) -> str:
    cfg = out["config"]
    marks = [u for u in (0, 10, 25, 50, cfg["num_updates"]) if u <= cfg["num_updates"]]
    lines = [
        f"LQR policy optimisation: {cfg['runs']} runs, {cfg['sample_size']} paths per update, "
        f"{cfg['num_updates']} updates (optimum {out['optimum']})",
        "average exact expected cost (+- standard error) after each number of updates:",
        f"{'algorithm':>10}  " + "  ".join(f"{u:>15}" for u in marks),
    ]
    for name, curve in out["curves"].items():
        cells = [f"{curve['mean'][u]:7.4f} +- {curve['stderr'][u]:.3f}" for u in marks]
        lines.append(f"{name:>10}  " + "  ".join(f"{c:>15}" for c in cells))
    return "\n".join(lines)


def plot_policy_demo(out: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, curve in out["curves"].items():
        ax.plot(curve["mean"], label=name)
    ax.axhline(out["optimum"], color="black", linestyle=":", label="optimum")
    ax.set_yscale("log")
    ax.set_xlabel("number of updates")
    ax.set_ylabel("average expected cost")
    ax.set_title(f"LQR, M = {out['config']['sample_size']}, {out['config']['runs']} runs")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --- the quadrature demo --------------------------------------------------------------------------
@dataclass(frozen=True)
class DemoConfig:
    """Settings of the quadrature demo."""

    sample_sizes: tuple[int, ...] = (10, 20, 40, 80)
    seed: int = 0
    variances: tuple[float, float] = (1.0, 0.5)


def integrand(x: Tensor) -> Tensor:
    """``f(x) = exp(-x1^2 / 2) cos(2 x2) + sin(x1 + x2)``, a smooth test function on R^2."""
    return torch.exp(-0.5 * x[..., 0] ** 2) * torch.cos(2 * x[..., 1]) + torch.sin(x.sum(-1))


def true_integral(variances: tuple[float, float]) -> float:
    """``E[f(X)]`` for ``X ~ N(0, diag(variances))``, in closed form."""
    s1, s2 = variances
    return math.exp(-2 * s2) / math.sqrt(1 + s1)


def run(config: DemoConfig = DemoConfig(), progress=None) -> list[dict]:
    """Integrate :func:`integrand` by BQ and by Monte Carlo on the same points, per sample size.

    ``progress(done, total, label)`` is called after each sample size.
    """
    measure = bq.measures.GaussianMeasure(
        torch.zeros(2, dtype=torch.float64), torch.tensor(config.variances, dtype=torch.float64)
    )
    truth = true_integral(config.variances)
    rows = []
    for i, n in enumerate(config.sample_sizes):
        if progress is not None:
            progress(i, len(config.sample_sizes), f"N={n}")
        generator = torch.Generator().manual_seed(config.seed + n)
        x = measure.sample(n, generator=generator)
        y = integrand(x)
        post = bq.integrate_fitted(bq.kernels.BayesHermiteKernel(dim=2), measure, x, y)
        rows.append(
            {
                "n": n,
                "variances": tuple(config.variances),
                "truth": truth,
                "bq_mean": post.mean.item(),
                "bq_std": post.stddev.item(),
                "mc_mean": y.mean().item(),
                "mc_std": (y.std() / math.sqrt(n)).item(),
            }
        )
    if progress is not None:
        progress(len(config.sample_sizes), len(config.sample_sizes), "done")
    return rows


def format_table(rows: list[dict]) -> str:
    """The quadrature demo's results as a plain-text table."""
    lines = [
        "Bayes-Hermite quadrature vs Monte Carlo: E[f(X)], X ~ N(0, diag"
        f"{rows[0]['variances']}), truth {rows[0]['truth']:.5f}",
        f"{'N':>5}  {'BQ mean +- std':>22}  {'|error|':>9}  "
        f"{'MC mean +- s.e.':>22}  {'|error|':>9}",
    ]
    for r in rows:
        lines.append(
            f"{r['n']:>5}  {r['bq_mean']:>10.5f} +- {r['bq_std']:<8.5f}  "
            f"{abs(r['bq_mean'] - r['truth']):>9.2e}  "
            f"{r['mc_mean']:>10.5f} +- {r['mc_std']:<8.5f}  {abs(r['mc_mean'] - r['truth']):>9.2e}"
        )
    return "\n".join(lines)
