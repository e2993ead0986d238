"""Coverage of ``bq.integrate_fitted`` on Genz's test integrands (``bq.genz``).

For each family, dimension and number of points, random problems are drawn (shape ``a`` with
entries uniform in [1, 5] scaled to the family's usual difficulty, shift ``u`` uniform in the cube)
and integrated over ``[0, 1]^D`` from uniform random points with an RBF kernel (ARD) whose
hyperparameters are fitted by marginal likelihood (``--kernel matern12`` or ``matern32`` for
a product of one-dimensional Matern kernels instead). Printed: the fraction of nominal-90 %
intervals (mean +- 1.645 standard deviations) that contain the exact integral, and the median
of |z| (0.67 for a calibrated Gaussian posterior); a fit that fails with a ``NumericalError`` is
counted apart.

Run: ``python docs/scripts/genz_coverage.py`` (a few minutes on two cores).
"""

from __future__ import annotations

import argparse
import warnings

import gpytorch
import torch

import bq
from bq.genz import GENZ_FAMILIES, genz

Z90 = 1.6448536269514722


def problems(family, dim, count, generator):
    for _ in range(count):
        a = 1.0 + 4.0 * torch.rand(dim, dtype=torch.float64, generator=generator)
        if family in ("product_peak", "gaussian"):
            a = a / dim**0.5
        u = torch.rand(dim, dtype=torch.float64, generator=generator)
        yield genz(family, a, u)


def coverage(family, dim, size, count, seed, integrate):
    generator = torch.Generator().manual_seed(seed)
    measure = bq.measures.UniformMeasure(torch.zeros(dim, dtype=torch.float64), torch.ones(dim))
    z, failed = [], 0
    for f, exact in problems(family, dim, count, generator):
        x = torch.rand(size, dim, dtype=torch.float64, generator=generator)
        try:
            post = integrate(measure, x, f(x))
        except bq.exceptions.NumericalError:  # a fit that diverged, reported as such
            failed += 1
            continue
        z.append((float(post.mean) - exact) / max(float(post.stddev), 1e-300))
    z = torch.tensor(z)
    return (z.abs() <= Z90).double().mean().item(), z.abs().median().item(), failed


def rbf(dim):
    return gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=dim))


def product_matern(nu):
    """Product Matern: one one-dimensional Matern kernel per coordinate."""

    def make(dim):
        parts = [gpytorch.kernels.MaternKernel(nu=nu, active_dims=[d]) for d in range(dim)]
        return gpytorch.kernels.ScaleKernel(gpytorch.kernels.ProductKernel(*parts))

    return make


KERNELS = {"rbf": rbf, "matern12": product_matern(0.5), "matern32": product_matern(1.5)}


def fitted(make_kernel):
    def integrate(measure, x, y):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return bq.integrate_fitted(make_kernel(x.shape[-1]), measure, x, y, constant_mean=True)

    return integrate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", type=int, default=25, help="problems per cell (25)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--kernel", choices=list(KERNELS), default="rbf")
    args = parser.parse_args()
    torch.set_num_threads(1)
    sizes = (8, 16, 32)
    for dim in (1, 2):
        print(
            f"\nD = {dim}, {args.kernel}: nominal-90 % coverage (median |z|), "
            f"{args.problems} problems each"
        )
        print("| family | " + " | ".join(f"n = {n}" for n in sizes) + " |")
        print("|---" * (len(sizes) + 1) + "|")
        for family in GENZ_FAMILIES:
            cells = []
            for n in sizes:
                rate, med, failed = coverage(
                    family, dim, n, args.problems, args.seed, fitted(KERNELS[args.kernel])
                )
                cells.append(f"{rate:.0%} ({med:.2f})" + (f" [{failed} failed]" if failed else ""))
            print(f"| {family} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
