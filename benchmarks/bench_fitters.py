"""Why the project keeps three hyperparameter fits: each where the others would cost far more.

Run from the repository root::

    python benchmarks/bench_fitters.py

1. **Spectral grid** (the fitted noise of Models 1 and 2, :mod:`bq.spectral`): ``B`` independent
   Model 2 problems (the journal's bandit, ``M`` paths each) fitted in one batched call, one
   eigen-decomposition per problem and a closed-form profile over a 61-point grid. Against it:
   the same problems fitted one at a time by :func:`bq.fit_hyperparameters` (GPyTorch's exact
   marginal likelihood, L-BFGS) with the same kernel. Both report the fitted log marginal
   likelihood per path, averaged over the problems, so that the grid's accuracy shows too.
2. **Closed-form gradient** (the actor-critic's state-kernel fit, ``bq.pg.BayesianActorCritic``):
   one evaluation of the negative log marginal likelihood and its gradient for ``T`` steps of a
   joint kernel ``ScaleKernel(RBF)`` on states plus a scaled Fisher kernel on scores, with
   :math:`\\partial L / \\partial K = \\frac12 (K^{-1} - \\alpha\\alpha^\\top)` in closed form and
   one backward pass through the kernel's construction; against autograd through GPyTorch's
   ``MultivariateNormal.log_prob`` (the route of :func:`bq.fit_hyperparameters`).

Each timing is the best of 5 after a warm-up, at one torch thread.
"""

from __future__ import annotations

import argparse
import time
import warnings

import gpytorch
import torch

import bq
from bq.kernels import FisherKernel


def best_of(call, repeats: int = 5) -> tuple[float, object]:
    result = call()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        result = call()
        best = min(best, time.perf_counter() - start)
    return best, result


def bandit(problems: int, paths: int):
    g = torch.Generator().manual_seed(0)
    a = torch.randn(problems, paths, generator=g, dtype=torch.float64)
    scores = torch.stack([a, a.square() - 1], -1)
    return scores, a.square(), torch.diag(torch.tensor([1.0, 2.0], dtype=torch.float64))


def spectral_against_lbfgs(problems: int, paths: int, lbfgs_problems: int) -> None:
    scores, returns, fisher = bandit(problems, paths)
    model = bq.pg.Model2(fisher=fisher, bias=0.0, noise_model="homoscedastic")
    spectral, _ = best_of(lambda: model.estimate(scores, returns))
    rho, scale = bq.fit_feature_scale_and_noise(
        bq.kernels.FisherKernel(fisher).features(scores), returns.unsqueeze(-1)
    )
    grid_lml = _log_marginal_likelihood(scores, returns, fisher, scale, rho * scale)

    def one_at_a_time():
        values = []
        for i in range(lbfgs_problems):
            kernel = gpytorch.kernels.ScaleKernel(FisherKernel(fisher))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                fit = bq.fit_hyperparameters(kernel, scores[i], returns[i], min_noise=1e-8)
            values.append(fit.log_marginal_likelihood)
        return values

    lbfgs, values = best_of(one_at_a_time, repeats=1)
    print(f"1. Model 2 noise fits, bandit, M = {paths} paths per problem")
    print(f"   spectral grid, {problems} problems batched: {spectral * 1e3:9.2f} ms in all, "
          f"{spectral / problems * 1e6:8.1f} us per problem")  # fmt: skip
    each = lbfgs / lbfgs_problems
    print(f"   L-BFGS (bq.fit_hyperparameters), {lbfgs_problems} problems: "
          f"{lbfgs * 1e3:9.2f} ms in all, {each * 1e6:8.1f} us per problem")  # fmt: skip
    print(f"   per problem, L-BFGS / spectral: {each / (spectral / problems):.0f}x")
    lml = sum(values) / len(values)
    print(f"   mean log marginal likelihood per path on the first {lbfgs_problems}: grid "
          f"{float(grid_lml[:lbfgs_problems].mean()):.4f}, L-BFGS {lml:.4f}")  # fmt: skip


def _log_marginal_likelihood(scores, returns, fisher, scale, noise):
    """Exact log marginal likelihood per path of ``returns`` under ``scale * K + noise * I``."""
    gram = bq.kernels.FisherKernel(fisher).gram(scores)
    cov = scale[..., None, None] * gram
    cov = cov + noise[..., None, None] * torch.eye(scores.shape[-2], dtype=gram.dtype)
    law = torch.distributions.MultivariateNormal(torch.zeros_like(returns), cov)
    return law.log_prob(returns) / scores.shape[-2]


def joint_kernel_problem(steps: int, n: int = 20, d: int = 4):
    g = torch.Generator().manual_seed(1)
    states = torch.randn(steps, d, generator=g, dtype=torch.float64)
    scores = torch.randn(steps, n, generator=g, dtype=torch.float64)
    y = torch.randn(steps, generator=g, dtype=torch.float64)
    state = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=d)).double()
    fisher_gram = scores @ scores.mT / n
    raw_fisher = torch.zeros((), dtype=torch.float64, requires_grad=True)
    raw_noise = torch.full((), -2.0, dtype=torch.float64, requires_grad=True)

    def covariance():
        cov = state(states).to_dense() + torch.nn.functional.softplus(raw_fisher) * fisher_gram
        return cov + (torch.nn.functional.softplus(raw_noise) + 1e-6) * torch.eye(steps).double()

    return covariance, y, [*state.parameters(), raw_fisher, raw_noise]


def one_evaluation(steps: int) -> tuple[float, float]:
    """Best times of the closed-form and of the autograd loss-and-gradient at ``steps``."""
    covariance, y, params = joint_kernel_problem(steps)

    def closed_form():
        for p in params:
            p.grad = None
        cov = covariance()
        with torch.no_grad():
            chol = torch.linalg.cholesky(cov)
            alpha = torch.cholesky_solve(y.unsqueeze(-1), chol).squeeze(-1)
            weight = 0.5 * (torch.cholesky_inverse(chol) - alpha.outer(alpha))
        (weight * cov).sum().backward()

    def autograd():
        for p in params:
            p.grad = None
        law = gpytorch.distributions.MultivariateNormal(torch.zeros_like(y), covariance())
        with gpytorch.settings.max_cholesky_size(10_000):
            (-law.log_prob(y)).backward()

    return best_of(closed_form)[0], best_of(autograd)[0]


def closed_form_against_autograd(sizes: list[int]) -> None:
    print("2. one negative log marginal likelihood and its gradient, joint state + Fisher kernel")
    for steps in sizes:
        fast, slow = one_evaluation(steps)
        print(f"   T = {steps:5d}: closed form {fast * 1e3:8.1f} ms, GPyTorch autograd "
              f"{slow * 1e3:8.1f} ms ({slow / fast:.1f}x)")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", type=int, default=1000)
    parser.add_argument("--paths", type=int, default=10)
    parser.add_argument("--lbfgs-problems", type=int, default=20)
    parser.add_argument("--steps", type=int, nargs="+", default=[500, 2000])
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    spectral_against_lbfgs(args.problems, args.paths, args.lbfgs_problems)
    closed_form_against_autograd(args.steps)


if __name__ == "__main__":
    main()
