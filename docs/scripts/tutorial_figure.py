"""The tutorial's figure: Bayes-Hermite quadrature of a 1-D integrand under N(0, 1).

Run from the repository root (needs matplotlib)::

    python docs/scripts/tutorial_figure.py

Writes ``docs/figures/tutorial_posterior.png``. Left: the integrand, the GP posterior of ``f``
(mean and 2-sigma band) under the fitted hyperparameters, the sample points and the measure's
density (scaled). Right: the posterior density of the integral beside the true value and the
Monte Carlo estimate from the same points.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

import bq

OUT = Path(__file__).resolve().parents[1] / "figures" / "tutorial_posterior.png"
NUM_POINTS = 12
SEED = 3


def integrand(x: torch.Tensor) -> torch.Tensor:
    """``f(x) = sin(3 x) + 2 exp(-x^2)``; under N(0, 1) its integral is ``2 / sqrt(3)``."""
    return torch.sin(3 * x[..., 0]) + 2 * torch.exp(-(x[..., 0] ** 2))


def gp_posterior(kernel, noise, x, y, grid):
    """Posterior mean and standard deviation of ``f`` on ``grid`` (plain torch, zero prior mean)."""
    with torch.no_grad():
        gram = kernel(x).to_dense() + noise * torch.eye(x.shape[0], dtype=x.dtype)
        chol = torch.linalg.cholesky(gram)
        cross = kernel(x, grid).to_dense()  # M x G
        w = torch.linalg.solve_triangular(chol, cross, upper=False)
        alpha = torch.cholesky_solve(y.unsqueeze(-1), chol)
        mean = (cross.mT @ alpha).squeeze(-1)
        var = kernel(grid, diag=True) - w.square().sum(0)
    return mean, var.clamp_min(0.0).sqrt()


def main() -> None:
    measure = bq.measures.GaussianMeasure([0.0], [1.0])  # N(0, 1), float64
    x = measure.sample(NUM_POINTS, generator=torch.Generator().manual_seed(SEED))
    y = integrand(x)

    kernel = bq.kernels.BayesHermiteKernel()
    fit = bq.fit_hyperparameters(kernel, x, y)
    with torch.no_grad():
        post = bq.integrate(fit.kernel, measure, x, y, noise=fit.noise)
    truth = 2 / math.sqrt(3)
    mc_mean = y.mean().item()
    mc_se = (y.std() / math.sqrt(NUM_POINTS)).item()

    grid = torch.linspace(-3.5, 3.5, 400, dtype=torch.float64).unsqueeze(-1)
    f_mean, f_std = gp_posterior(fit.kernel, fit.noise, x, y, grid)
    g = grid.squeeze(-1)

    fig, (left, right) = plt.subplots(
        1, 2, figsize=(9.0, 3.6), gridspec_kw={"width_ratios": [3, 2]}
    )
    left.fill_between(
        g, f_mean - 2 * f_std, f_mean + 2 * f_std, color="C0", alpha=0.2, label="GP posterior, 2 sd"
    )
    left.plot(g, f_mean, color="C0", label="GP posterior mean")
    left.plot(g, integrand(grid), color="k", ls="--", lw=1, label="integrand $f$")
    left.plot(x.squeeze(-1), y, "o", color="C3", ms=4, label=f"{NUM_POINTS} samples")
    density = measure.log_density(grid).exp()
    left.fill_between(g, 0, density * 4, color="C2", alpha=0.25, label=r"$\nu$ density (x4)")
    left.set_xlim(-3.5, 3.5)
    left.set_ylim(-3.4, 4.0)
    left.set_xlabel("$x$")
    left.set_title(r"$f(x) = \sin 3x + 2e^{-x^2}$,  $\nu = \mathcal{N}(0, 1)$", fontsize=10)
    left.legend(fontsize=7, loc="lower center", ncol=3, frameon=False)

    m, s = post.mean.item(), post.stddev.item()
    lo, hi = (
        min(m - 4 * s, mc_mean - 2.5 * mc_se, truth),
        max(m + 4 * s, mc_mean + 2.5 * mc_se, truth),
    )
    r = torch.linspace(lo, hi, 500, dtype=torch.float64)
    pdf = torch.distributions.Normal(m, s).log_prob(r).exp()
    right.plot(r, pdf, color="C0", label=f"BQ posterior: {m:.3f} $\\pm$ {s:.3f}")
    right.fill_between(r, 0, pdf, color="C0", alpha=0.2)
    right.axvline(truth, color="k", ls="--", lw=1, label=f"true value {truth:.3f}")
    right.axvline(
        mc_mean, color="C3", lw=1.2, label=f"Monte Carlo: {mc_mean:.3f} $\\pm$ {mc_se:.3f} (1 s.e.)"
    )
    right.axvspan(mc_mean - mc_se, mc_mean + mc_se, color="C3", alpha=0.1)
    right.set_yticks([])
    right.set_xlabel(r"$\rho = \int f \, d\nu$")
    right.set_title("posterior of the integral", fontsize=10)
    right.set_ylim(0, 1.6 * pdf.max())
    right.legend(fontsize=7, loc="upper right", frameon=False)

    fig.tight_layout()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, dpi=110)
    print(f"BQ {m:.4f} +- {s:.4f}, MC {mc_mean:.4f} +- {mc_se:.4f}, truth {truth:.4f}; wrote {OUT}")


if __name__ == "__main__":
    main()
