"""Wall time of ``bq.integrate`` against a plain numpy/scipy Bayes-Hermite closed form.

Run from the repository root::

    python benchmarks/bench_integrate.py --threads 1
    python benchmarks/bench_integrate.py --sizes 100 1000 --dims 2

``--threads N`` sets torch's threads and, through ``threadpoolctl`` when it is installed, those
of numpy's and scipy's BLAS, so that both sides run on the same number of threads (without it,
each library keeps its default). On a machine shared with other jobs use ``--threads 1`` and
repeat the run: the best of several runs is the stable number.

Problem: a ``ScaleKernel(RBFKernel(ard_num_dims=D))`` in float64 (lengthscale ``0.5 * sqrt(D)``
per dimension, outputscale 1) under the standard Gaussian measure ``N(0, I)`` with a diagonal
covariance, ``N`` points drawn from the measure, ``y = sum_d sin(x_d)`` and ``noise = 1e-6``.
``bq.integrate`` runs under ``torch.no_grad()``; the baseline builds the Gram matrix with
``scipy.spatial.distance.cdist`` and solves with ``scipy.linalg.cho_factor``/``cho_solve``.
Each timing is the best of k runs (k = 5 for N <= 1000, 3 above) after one warm-up call, and the
two posterior means and variances are checked to agree to 1e-6 relative.

Targets: ``bq.integrate`` is no slower than the numpy/scipy closed form (ratio <= 1), and takes
about 0.05 s at N = 1000 and 0.5 s at N = 3000 on a 2-core machine.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import gpytorch
import numpy as np
import scipy
import scipy.linalg
import torch
from scipy.spatial.distance import cdist

import bq

NOISE = 1e-6
RTOL = 1e-6


def make_problem(n: int, d: int):
    """The kernel, measure, inputs and values of the benchmark problem for ``n`` points in R^d."""
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=d)).double()
    kernel.base_kernel.lengthscale = torch.full((d,), 0.5 * math.sqrt(d), dtype=torch.float64)
    kernel.outputscale = 1.0
    kernel.requires_grad_(False)
    measure = bq.measures.GaussianMeasure(
        torch.zeros(d, dtype=torch.float64), torch.ones(d, dtype=torch.float64)
    )
    x = measure.sample(n, generator=torch.Generator().manual_seed(0))
    y = torch.sin(x).sum(-1)
    return kernel, measure, x, y


def run_bq(kernel, measure, x: torch.Tensor, y: torch.Tensor) -> tuple[float, float]:
    """Posterior mean and variance of the integral from ``bq.integrate``."""
    with torch.no_grad():
        post = bq.integrate(kernel, measure, x, y, noise=NOISE)
    return post.mean.item(), post.variance.item()


def run_numpy(
    x: np.ndarray,
    y: np.ndarray,
    lengthscale: np.ndarray,
    outputscale: float,
    mu: np.ndarray,
    var: np.ndarray,
) -> tuple[float, float]:
    """The same posterior from the Bayes-Hermite closed form in numpy/scipy."""
    ell2 = lengthscale**2
    scaled = x / lengthscale
    gram = outputscale * np.exp(-0.5 * cdist(scaled, scaled, "sqeuclidean"))
    gram[np.diag_indices_from(gram)] += NOISE
    factor = scipy.linalg.cho_factor(gram, lower=True, overwrite_a=True, check_finite=False)

    s = ell2 + var
    z = outputscale * np.sqrt(np.prod(ell2 / s)) * np.exp(-0.5 * ((x - mu) ** 2 / s).sum(-1))
    z0 = outputscale / np.sqrt(np.prod(1.0 + 2.0 * var / ell2))

    sol = scipy.linalg.cho_solve(factor, np.column_stack([y, z]), check_finite=False)
    return float(z @ sol[:, 0]), float(z0 - z @ sol[:, 1])


def best_of(fn: Callable[[], object], repeats: int) -> float:
    """Best wall time of ``repeats`` calls of ``fn`` after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def rel_diff(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-300)


def bench(n: int, d: int) -> dict:
    """Time both implementations on one problem and compare their results."""
    kernel, measure, x, y = make_problem(n, d)
    np_args = (
        x.numpy(),
        y.numpy(),
        kernel.base_kernel.lengthscale.detach().reshape(-1).numpy(),
        kernel.outputscale.item(),
        measure.mean.numpy(),
        measure.covariance.numpy(),
    )
    repeats = 5 if n <= 1000 else 3
    t_bq = best_of(lambda: run_bq(kernel, measure, x, y), repeats)
    t_np = best_of(lambda: run_numpy(*np_args), repeats)

    (mean_bq, var_bq), (mean_np, var_np) = run_bq(kernel, measure, x, y), run_numpy(*np_args)
    diff_mean, diff_var = rel_diff(mean_bq, mean_np), rel_diff(var_bq, var_np)
    return {
        "d": d,
        "n": n,
        "t_bq": t_bq,
        "t_np": t_np,
        "diff": max(diff_mean, diff_var),
        "check": (
            f"D={d:>2} N={n:>4}: mean {mean_bq:.10g} vs {mean_np:.10g} (rel {diff_mean:.1e}), "
            f"variance {var_bq:.6g} vs {var_np:.6g} (rel {diff_var:.1e}): "
            f"{'OK' if max(diff_mean, diff_var) <= RTOL else 'MISMATCH'}"
        ),
    }


def print_environment() -> None:
    print(f"torch {torch.__version__}, numpy {np.__version__}, scipy {scipy.__version__}")
    print(f"torch.get_num_threads() = {torch.get_num_threads()}, os.cpu_count() = {os.cpu_count()}")
    # Other processes on the machine skew the timings (torch's intra-op threads especially).
    print("load average (1, 5, 15 min): " + ", ".join(f"{v:.2f}" for v in os.getloadavg()))
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return
    for pool in threadpool_info():
        where = "/".join(Path(pool["filepath"]).parts[-3:-1])
        print(f"{pool['internal_api']} ({where}): {pool['num_threads']} threads")


def set_threads(threads: int | None) -> None:
    """Give torch and numpy/scipy's BLAS ``threads`` threads (``None``: leave the defaults)."""
    if threads is None:
        return
    torch.set_num_threads(threads)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return
    threadpool_limits(limits=threads)


def main(sizes: list[int], dims: list[int], threads: int | None = None) -> None:
    set_threads(threads)
    print_environment()
    rows = [bench(n, d) for d in dims for n in sizes]

    print("\nAgreement (relative, tolerance 1e-6):")
    for row in rows:
        print(row["check"])

    print("\n| D | N | bq.integrate (s) | numpy/scipy (s) | ratio | max rel diff |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        print(
            f"| {row['d']} | {row['n']} | {row['t_bq']:.4g} | {row['t_np']:.4g} "
            f"| {row['t_bq'] / row['t_np']:.2f} | {row['diff']:.1e} |"
        )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 3000], metavar="N")
    parser.add_argument("--dims", type=int, nargs="+", default=[2, 10], metavar="D")
    parser.add_argument(
        "--threads", type=int, default=None, metavar="N", help="threads of torch and of the BLAS"
    )
    args = parser.parse_args()
    main(args.sizes, args.dims, args.threads)
