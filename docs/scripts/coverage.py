"""Coverage of the gradient posteriors' marginal intervals on the journal's LQR and bandit.

For each estimator and sample size M, the fraction of independent repetitions whose nominal
``level`` marginal interval (mean +- z * stddev, per gradient component) covers the exact gradient,
and the mean squared z-score (1 for a calibrated Gaussian posterior). The exact gradient comes in
closed form (``task.gradient``), so no reference Monte Carlo run is needed. "Model 2" is the
papers' kernel (``bias=0``), "Model 2 (c = n)" the library's default kernel ``n + u^T G^-1 u'``.

Run: ``python docs/scripts/coverage.py`` (about a minute on two cores).
"""

from __future__ import annotations

import argparse
import math

import torch

import bq
import policies
import tasks


def coverage(task, policy, fisher, sizes, runs, level, seed):
    z = math.sqrt(2.0) * torch.erfinv(torch.tensor(level, dtype=torch.float64)).item()
    exact = task.gradient(policy).detach()
    estimators = {
        "Model 1": bq.pg.Model1(fisher),
        "Model 2": bq.pg.Model2(fisher, bias=0.0),
        "Model 2 (c = n)": bq.pg.Model2(fisher),
        "Monte Carlo": bq.pg.MonteCarlo(fisher),
    }
    generator = torch.Generator().manual_seed(seed)
    rows = {name: {} for name in estimators}
    for m in sizes:
        paths = tasks.rollout(task, policy, m, generator=generator, batch_shape=(runs,))
        for name, estimator in estimators.items():
            post = estimator.estimate(paths.scores, paths.returns)
            std = post.covariance.diagonal(dim1=-2, dim2=-1).sqrt()
            score = (post.mean - exact) / std
            rows[name][m] = (
                (score.abs() <= z).double().mean().item(),
                score.square().mean().item(),
            )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=1500)
    parser.add_argument("--level", type=float, default=0.9)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    sizes = (10, 20, 50, 100)
    lqr, linear = tasks.LQR(), policies.LinearGaussianPolicy(gain=-0.2, std=1.0)
    bandit = policies.GaussianBanditPolicy(0.0, 1.0)
    setups = {  # title: (task, policy, exact Fisher information)
        "LQR (gain -0.2, std 1)": (lqr, linear, lqr.fisher_information(linear)),
        "bandit r(a) = a": (tasks.Bandit.linear(), bandit, bandit.fisher_information()),
        "bandit r(a) = a^2": (tasks.Bandit.quadratic(), bandit, bandit.fisher_information()),
    }
    for title, (task, policy, fisher) in setups.items():
        rows = coverage(task, policy, fisher, sizes, args.runs, args.level, args.seed)
        print(f"\n{title}: nominal {args.level:.0%} marginal intervals, {args.runs} runs")
        print("| estimator | " + " | ".join(f"M = {m}" for m in sizes) + " |")
        print("|---" * (len(sizes) + 1) + "|")
        for name, row in rows.items():
            cells = " | ".join(f"{row[m][0]:.0%} (z² {row[m][1]:.1f})" for m in sizes)
            print(f"| {name} | {cells} |")


if __name__ == "__main__":
    main()
