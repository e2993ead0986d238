"""Coverage of ``bq.integrate_fitted`` and ``bq.integrate_marginal`` on Genz's test integrands.

For each family, dimension and number of points, random problems are drawn (``bq.genz``: shape
``a`` with entries uniform in [1, 5] scaled to the family's usual difficulty, shift ``u``
uniform in the cube) and integrated over ``[0, 1]^D`` from uniform random points with an RBF
kernel (ARD) or, with ``--kernel matern12`` or ``matern32``, a product of one-dimensional Matern
kernels. ``--method fitted`` (default) fits the hyperparameters and a constant mean by marginal
likelihood (``integrate_fitted``); ``--method marginal`` integrates them out
(``integrate_marginal``); ``--method mc`` gives Monte Carlo's t-interval on the same points,
as a yardstick. Printed: the fraction of nominal-90 % equal-tailed intervals
(``confidence_interval(0.9)``) that contain the exact integral, and the median of |z| (0.67
for a calibrated Gaussian posterior). A fit that fails with a ``NumericalError`` is counted
apart, and so is a problem whose values are all equal (every point missed the support of the
discontinuous family): no method can tell its integral from those values.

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
    z, hits, failed, blind = [], [], 0, 0
    for f, exact in problems(family, dim, count, generator):
        x = torch.rand(size, dim, dtype=torch.float64, generator=generator)
        y = f(x)
        blind += bool((y == y[0]).all())  # every point missed the support: no method can tell
        try:
            post = integrate(measure, x, y)
        except bq.exceptions.NumericalError:  # a fit that diverged, reported as such
            failed += 1
            continue
        lower, upper = post.confidence_interval(0.9)
        hits.append(float(lower) <= exact <= float(upper))
        z.append((float(post.mean) - exact) / max(float(post.stddev), 1e-300))
    z = torch.tensor(z)
    return sum(hits) / len(hits), z.abs().median().item(), failed, blind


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


def marginal(make_kernel):
    def integrate(measure, x, y):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the point-mass warning of a constant y
            return bq.integrate_marginal(make_kernel(x.shape[-1]), measure, x, y)

    return integrate


class _MonteCarlo:
    """The sample mean of the values with its Student-t interval, as a yardstick."""

    def __init__(self, measure, y):
        count = y.shape[0]
        self.mean = measure.mass * y.mean()
        self.stddev = measure.mass * y.std() / count**0.5
        self.df = count - 1

    def confidence_interval(self, level):
        from scipy.stats import t

        half = t.ppf(0.5 + level / 2, self.df) * self.stddev
        return self.mean - half, self.mean + half


def monte_carlo(make_kernel):
    def integrate(measure, x, y):
        return _MonteCarlo(measure, y)

    return integrate


METHODS = {"fitted": fitted, "marginal": marginal, "mc": monte_carlo}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", type=int, default=25, help="problems per cell (25)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--kernel", choices=list(KERNELS), default="rbf")
    parser.add_argument(
        "--method",
        choices=list(METHODS),
        default="fitted",
        help="fitted: integrate_fitted (marginal likelihood); marginal: integrate_marginal; "
        "mc: the sample mean with its t-interval (the kernel is not used)",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    sizes = (8, 16, 32)
    for dim in (1, 2):
        print(
            f"\nD = {dim}, {args.kernel}, {args.method}: nominal-90 % coverage (median |z|), "
            f"{args.problems} problems each"
        )
        print("| family | " + " | ".join(f"n = {n}" for n in sizes) + " |")
        print("|---" * (len(sizes) + 1) + "|")
        for family in GENZ_FAMILIES:
            cells = []
            for n in sizes:
                integrate = METHODS[args.method](KERNELS[args.kernel])
                rate, med, failed, blind = coverage(
                    family, dim, n, args.problems, args.seed, integrate
                )
                notes = [f"{failed} failed"] * bool(failed) + [f"{blind} constant"] * bool(blind)
                cells.append(
                    f"{rate:.0%} ({med:.2f})" + (f" [{', '.join(notes)}]" if notes else "")
                )
            print(f"| {family} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
