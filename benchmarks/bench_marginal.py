"""Wall time of ``bq.integrate_marginal`` against ``bq.integrate_fitted`` on the same data.

Run from the repository root::

    python benchmarks/bench_marginal.py
    python benchmarks/bench_marginal.py --sizes 8 32 --samples 64 256

Problem: Genz's continuous integrand on ``[0, 1]^2`` (shape ``(4, 3)``, shift ``(0.3, 0.6)``)
at ``M`` uniform random points (seed 0), with a product of one-dimensional Matern-1/2 kernels
under a ``ScaleKernel``. ``integrate_fitted`` fits the hyperparameters and a constant mean by
marginal likelihood (L-BFGS); ``integrate_marginal`` integrates them out with ``S`` lengthscale
samples (batched factorisations of ``S`` matrices of size ``M x M``). Each timing is the best
of 5 calls after one warm-up call, at one torch thread. Also printed: the effective sample size
of the importance weights and the ratio of the two nominal-90 % interval widths.

Target (none is set by an issue; for orientation): ``integrate_marginal`` with the default 256
samples costs no more than the fit of ``integrate_fitted`` up to ``M = 64``.
"""

from __future__ import annotations

import argparse
import time
import warnings

import gpytorch
import torch

import bq


def problem(size: int):
    box = bq.measures.UniformMeasure(torch.zeros(2, dtype=torch.float64), torch.ones(2))
    f, _ = bq.genz.genz("continuous", torch.tensor([4.0, 3.0]), torch.tensor([0.3, 0.6]))
    x = torch.rand(size, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    return box, x, f(x)


def product_matern():
    parts = [gpytorch.kernels.MaternKernel(nu=0.5, active_dims=[d]) for d in range(2)]
    return gpytorch.kernels.ScaleKernel(gpytorch.kernels.ProductKernel(*parts))


def best_of(call, *args, repeats: int = 5, **kwargs) -> tuple[float, object]:
    """The best wall time of ``repeats`` calls (after a warm-up) with a fresh kernel each."""
    result = call(product_matern(), *args, **kwargs)  # warm-up
    best = float("inf")
    for _ in range(repeats):
        kernel = product_matern()
        start = time.perf_counter()
        result = call(kernel, *args, **kwargs)
        best = min(best, time.perf_counter() - start)
    return best, result


def width(post) -> float:
    lower, upper = post.confidence_interval(0.9)
    return float(upper - lower)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[8, 16, 32, 64, 128])
    parser.add_argument("--samples", type=int, nargs="+", default=[256])
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, gpytorch {gpytorch.__version__}, 1 thread")
    print("| M | S | integrate_fitted | integrate_marginal | ESS | width ratio |")
    print("|---|---|---|---|---|---|")
    for size in args.sizes:
        box, x, y = problem(size)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fit_time, fitted = best_of(bq.integrate_fitted, box, x, y, constant_mean=True)
        for samples in args.samples:
            marginal_time, marginal = best_of(bq.integrate_marginal, box, x, y, num_samples=samples)
            print(
                f"| {size} | {samples} | {1e3 * fit_time:.0f} ms | {1e3 * marginal_time:.0f} ms "
                f"| {marginal.effective_sample_size:.0f} | {width(marginal) / width(fitted):.2f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
