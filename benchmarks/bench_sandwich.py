"""What the default (sandwich) posterior of Models 1 and 2 costs against the journal's model.

Run from the repository root::

    python benchmarks/bench_sandwich.py
    python benchmarks/bench_sandwich.py --sizes 300x400 1000x1000

For each size ``n x M`` (parameters x paths): a random SPD Fisher information
(``G = A A^T / n + I``), standard normal scores and returns (seeded), and
``bq.pg.Model1`` / ``Model2`` with ``noise_model="homoscedastic"`` (the journal's, one fitted
noise level) and ``"sandwich"`` (the default). Both fit the noise by marginal likelihood; the
sandwich adds leave-one-out residuals, and Model 1's fits each component on its own. With
``n >= M`` Model 2's sandwich stays lazy (``s^2 G - B B^T``) and Model 1's components share one
eigen-decomposition. Each timing is the best of 3 after a warm-up, under ``torch.no_grad()``, at
one torch thread, for ``estimate`` plus the marginal variances.
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import torch

import bq

MODELS = {"Model 1": bq.pg.Model1, "Model 2": bq.pg.Model2}
NOISE_MODELS = ("homoscedastic", "sandwich")


def problem(n: int, m: int):
    gen = torch.Generator().manual_seed(n * 7919 + m)
    a = torch.randn(n, n, generator=gen, dtype=torch.float64)
    fisher = a @ a.T / n + torch.eye(n, dtype=torch.float64)
    scores = torch.randn(m, n, generator=gen, dtype=torch.float64)
    returns = torch.randn(m, generator=gen, dtype=torch.float64)
    return fisher, scores, returns


def best_of(fn, repeats: int = 3) -> float:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def run(estimator, scores, returns) -> torch.Tensor:
    """One estimate and its marginal variances (what an interval needs)."""
    with torch.no_grad():
        return estimator.estimate(scores, returns).variance


def size(text: str) -> tuple[int, int]:
    n, _, m = text.partition("x")
    return int(n), int(m)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", type=size, default=[(100, 200), (300, 400)])
    args = parser.parse_args()
    torch.set_num_threads(1)
    print("| n | M | estimator | homoscedastic (s) | sandwich (s) | ratio |")
    print("|---|---|---|---|---|---|")
    for n, m in args.sizes:
        fisher, *data = problem(n, m)
        for name, cls in MODELS.items():
            times = {
                noise_model: best_of(partial(run, cls(fisher, noise_model=noise_model), *data))
                for noise_model in NOISE_MODELS
            }
            h, s = times["homoscedastic"], times["sandwich"]
            print(f"| {n} | {m} | {name} | {h:.4g} | {s:.4g} | {s / h:.3g} |", flush=True)


if __name__ == "__main__":
    main()
