"""Batch design against sequential design: the integral's variance at equal evaluations.

Run from the repository root on a quiet machine::

    python benchmarks/bench_batch_design.py                 # 5 seeds, q = 10, budget 45
    python benchmarks/bench_batch_design.py --quick         # a smoke run

``bq.adaptive_integrate`` integrates Genz's Gaussian-peak function on the unit square (the
uniform law; ``bq.genz``, exact integral known) with ``ScaleKernel(RBFKernel(ard_num_dims=2))``
and a constant prior mean, hyperparameters refitted by marginal likelihood every round, from
the same 5 initial points per seed: once sequentially (``batch_size=1``, a refit after every
evaluation) and once in batches (``batch_size=q``, a refit after every batch, the batch chosen
greedily with fantasised observations by ``bq.select_points``). At every multiple of ``q``
evaluations it prints, per design, the median over seeds of the integral's variance under one
common kernel (hyperparameters fitted once on 400 random points of the integrand: the yardstick
that compares the designs themselves, apart from the noise of each run's own fits), the median
ratio of the batch design's to the sequential one's (the target: at most 1.5), each run's own
posterior variance and absolute error, and the wall time of each run.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gpytorch
import torch

import bq

MEASURE = bq.measures.UniformMeasure([0.0, 0.0], [1.0, 1.0], normalized=True)


def new_kernel():
    return gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=2)).double()


def reference_kernel(f):
    """Hyperparameters fitted on 400 random points: a common yardstick for the designs."""
    kernel = new_kernel()
    x = MEASURE.sample(400, generator=torch.Generator().manual_seed(12345))
    fit = bq.fit_hyperparameters(kernel, x, f(x))
    return kernel.requires_grad_(False), float(fit.noise)


def run(seed: int, batch_size: int, budget: int, f):
    kernel, measure = new_kernel(), MEASURE
    start = time.perf_counter()
    result = bq.adaptive_integrate(
        f,
        kernel,
        measure,
        num_initial=5,
        budget=budget,
        batch_size=batch_size,
        generator=torch.Generator().manual_seed(seed),
    )
    seconds = time.perf_counter() - start
    return {h["num_evaluations"]: h for h in result.history}, result.x, seconds


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--batch-size", type=int, default=10)
    parser.add_argument("--budget", type=int, default=45)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    if args.quick:
        args.seeds, args.budget = 1, 15
    torch.set_num_threads(1)
    f, exact = bq.genz.genz("gaussian", [5.0, 5.0], [0.4, 0.6])
    q = args.batch_size
    checkpoints = list(range(5 + q, args.budget + 1, q))
    yardstick, noise = reference_kernel(f)
    rows = {n: {"seq": [], "batch": []} for n in checkpoints}
    times = {"seq": [], "batch": []}
    for seed in range(args.seeds):
        for label, size in (("seq", 1), ("batch", q)):
            history, x, seconds = run(seed, size, args.budget, f)
            times[label].append(seconds)
            for n in checkpoints:
                h = history[n]
                with torch.no_grad():
                    common = bq.integrate(
                        yardstick, MEASURE, x[:n], torch.zeros(n, dtype=x.dtype), noise=noise
                    ).variance.item()
                rows[n][label].append((common, h["std"] ** 2, abs(h["mean"] - exact)))
    print(
        f"Genz gaussian (a = 5, 5; u = 0.4, 0.6) on [0, 1]^2, exact {exact:.6f}; "
        f"{args.seeds} seeds, 5 initial points, q = {q}, one torch thread"
    )
    print(
        "| evaluations | variance (common kernel), sequential | batch | ratio (median) | "
        "own variance, sequential | batch | error, sequential | batch |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for n in checkpoints:
        seq, batch = rows[n]["seq"], rows[n]["batch"]
        ratio = statistics.median(b[0] / s[0] for s, b in zip(seq, batch, strict=True))

        def med(values, k):
            return statistics.median(v[k] for v in values)

        print(
            f"| {n} | {med(seq, 0):.3e} | {med(batch, 0):.3e} | {ratio:.2f} | "
            f"{med(seq, 1):.3e} | {med(batch, 1):.3e} | {med(seq, 2):.2e} | "
            f"{med(batch, 2):.2e} |"
        )
    print(
        f"wall time per run: sequential {statistics.mean(times['seq']):.1f} s, "
        f"batch {statistics.mean(times['batch']):.1f} s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
