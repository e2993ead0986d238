"""Coverage of nominal-90 % intervals on noisy Genz integrands: bq.noise.Homoscedastic against
bq.noise.Sandwich, through ``bq.integrate(kernel, measure, x, y, noise=...)``.

Each problem draws Genz parameters, ``M`` uniform points on the unit square and observations
``f(x) + eps`` with heteroscedastic noise (standard deviation ``noise * (0.2 + 2 |x_1|)`` times
the integrand's spread), then asks whether the interval holds the exact integral. The kernel is
``RBFKernel`` with the lengthscales of a ``ScaleKernel(RBFKernel)`` fitted once per problem by
bq.fit_hyperparameters (the output scale and the noise are then the noise model's business).

    python docs/scripts/noisy_genz_coverage.py --problems 100
"""

from __future__ import annotations

import argparse

import gpytorch
import torch

import bq


def coverage(family: str, problems: int, num_points: int, noise: float, seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    measure = bq.measures.UniformMeasure(torch.zeros(2, dtype=torch.float64), torch.ones(2))
    models = {"homoscedastic": bq.noise.Homoscedastic(), "sandwich": bq.noise.Sandwich()}
    hits = dict.fromkeys(models, 0)
    for _ in range(problems):
        a = 1.0 + 4.0 * torch.rand(2, generator=g, dtype=torch.float64)
        u = torch.rand(2, generator=g, dtype=torch.float64)
        f, truth = bq.genz.genz(family, a, u)
        x = torch.rand(num_points, 2, generator=g, dtype=torch.float64)
        clean = f(x)
        spread = float(clean.std()) + 1e-12
        sd = noise * spread * (0.2 + 2.0 * x[:, 0].abs())
        y = clean + sd * torch.randn(num_points, generator=g, dtype=torch.float64)
        fitted = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=2)).double()
        bq.fit_hyperparameters(fitted, x, y, constant_mean=False)
        kernel = fitted.base_kernel.requires_grad_(False)  # the scale: the noise model's
        for name, model in models.items():
            post = bq.integrate(kernel, measure, x, y, noise=model)
            lower, upper = post.interval(0.9)
            hits[name] += int(float(lower) <= truth <= float(upper))
    return {name: hits[name] / problems for name in models}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", type=int, default=100)
    parser.add_argument("--points", type=int, nargs="+", default=[20, 50])
    parser.add_argument("--noise", type=float, default=0.3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"nominal-90 % coverage, {args.problems} problems per cell, noise {args.noise}")
    print(f"{'family':>14} {'M':>4} {'homoscedastic':>14} {'sandwich':>9}")
    for family in ("oscillatory", "product_peak", "gaussian", "continuous"):
        for m in args.points:
            cov = coverage(family, args.problems, m, args.noise, args.seed)
            print(f"{family:>14} {m:>4} {cov['homoscedastic']:>14.2f} {cov['sandwich']:>9.2f}")


if __name__ == "__main__":
    main()
