"""Mean squared error of Models 1 and 2 on the journal's LQR for fixed noises and the fitted one.

The table behind the choice of the default noise in ``docs/policy_gradient.md``: 4000 runs at
gain -0.2, std 1, exact Fisher information, Monte Carlo on the same paths beside them. Model 2 is
the papers' kernel ``u^T G^-1 u'`` (``bias=0``), with which the noise was chosen.

Run: ``python docs/scripts/noise_choice.py`` (about half a minute on two cores).
"""

from __future__ import annotations

from functools import partial

import torch

import bq
import policies
import tasks

SIZES = (5, 10, 20, 100)
NOISES = {"Model 1": (1e-6, 1e-3, 1e-1, None), "Model 2": (1e-6, 1.0, 10.0, None)}


def _mse(estimator, paths, exact) -> float:
    mean = estimator.estimate(paths.scores, paths.returns).mean
    return (mean - exact).square().sum(-1).mean().item()


def main(runs: int = 4000, seed: int = 0) -> None:
    torch.set_num_threads(1)
    task, policy = tasks.LQR(), policies.LinearGaussianPolicy(gain=-0.2, std=1.0)
    exact, fisher = task.gradient(policy).detach(), task.fisher_information(policy)
    models = {"Model 1": bq.pg.Model1, "Model 2": partial(bq.pg.Model2, bias=0.0)}
    generator = torch.Generator().manual_seed(seed)
    paths = tasks.rollout(task, policy, max(SIZES), generator=generator, batch_shape=(runs,))
    header = ["M", "MC"]
    for name, noises in NOISES.items():
        header += [f"{name}, {'fitted' if v is None else f'fixed {v:g}'}" for v in noises]
    print("| " + " | ".join(header) + " |")
    print("|---" * len(header) + "|")
    for m in SIZES:
        first = paths.first(m)
        cells = [str(m), f"{_mse(bq.pg.MonteCarlo(), first, exact):.3g}"]
        for name, noises in NOISES.items():
            cells += [f"{_mse(models[name](fisher, noise=v), first, exact):.3g}" for v in noises]
        print("| " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
