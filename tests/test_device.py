"""Every tensor the library makes follows the inputs' device and dtype.

With ``torch.set_default_device("meta")`` and CPU inputs, a tensor made on the default device
instead of the inputs' (``torch.zeros(n)`` without ``device=``) is a meta tensor, and the first
operation that mixes it with the inputs fails: so each main path, run under that default, shows
that it never relies on the default device. The CUDA paths are in ``tests/test_cuda.py``.
"""

from __future__ import annotations

import gpytorch
import pytest
import torch

import bq
import policies
import tasks

F64 = torch.float64


@pytest.fixture
def meta_default():
    """The default device is ``meta`` inside the test; every input is made on the CPU first."""
    torch.set_default_device("meta")
    try:
        yield
    finally:
        torch.set_default_device(None)


def cpu_finite(*tensors) -> bool:
    return all(t.device.type == "cpu" and bool(torch.isfinite(t).all()) for t in tensors)


def points(num=12, dim=1, seed=0):
    generator = torch.Generator().manual_seed(seed)
    return torch.randn(num, dim, dtype=F64, device="cpu", generator=generator)


def rbf(dim=1):
    return gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=dim)).double()


def test_integrate_and_its_fitted_form(meta_default):
    x = torch.linspace(-2, 2, 12, dtype=F64, device="cpu").unsqueeze(-1)
    y = torch.sin(x).squeeze(-1) + 1
    measures = [
        bq.measures.GaussianMeasure(torch.zeros(1, dtype=F64, device="cpu"), 1.0),
        bq.measures.UniformMeasure(
            torch.tensor([-2.0], device="cpu"), torch.tensor([2.0], device="cpu")
        ),
    ]
    with torch.device("cpu"):
        kernels = [rbf(), gpytorch.kernels.MaternKernel(nu=1.5).double()]
    for measure in measures:
        for kernel in kernels:
            if isinstance(kernel, gpytorch.kernels.MaternKernel) and measure is measures[0]:
                continue
            post = bq.integrate(kernel, measure, x, y, noise=1e-6)
            fitted = bq.integrate_fitted(kernel, measure, x, y)
            assert cpu_finite(post.mean, post.variance, fitted.mean, fitted.variance)


def lqr_paths(num_paths=10, seed=0):
    with torch.device("cpu"):
        task = tasks.LQR()
        policy = policies.LinearGaussianPolicy(
            torch.tensor(-0.5, dtype=F64), torch.tensor(0.8, dtype=F64)
        )
    generator = torch.Generator().manual_seed(seed)
    return task, policy, tasks.rollout(task, policy, num_paths, generator=generator)


def test_lqr_rollout_and_gradient_estimators(meta_default):
    task, policy, paths = lqr_paths()
    assert cpu_finite(paths.scores, paths.returns)
    fisher = task.fisher_information(policy)
    for estimator in (
        bq.pg.Model1(fisher=fisher),
        bq.pg.Model2(fisher=fisher),
        bq.pg.Model1(fisher=fisher, noise_model="homoscedastic"),
        bq.pg.MonteCarlo(),
    ):
        post = estimator.estimate(scores=paths.scores, returns=paths.returns)
        lower, upper = post.interval(0.9)
        assert cpu_finite(post.mean, post.covariance, lower, upper), type(estimator).__name__
        if post.fisher is not None:
            assert cpu_finite(post.natural.mean, post.natural.covariance)
    natural = bq.pg.Model2(fisher=bq.pg.empirical_fisher(paths.scores)).estimate(
        paths.scores, paths.returns
    )
    assert cpu_finite(natural.natural.mean)


def test_actor_critic_and_baseline_on_steps(meta_default):
    _, _, paths = lqr_paths()
    steps = bq.pg.StepBatch(paths.step_scores, paths.rewards, paths.states, paths.mask)
    for estimator in (
        bq.pg.BayesianActorCritic(),
        bq.pg.BayesianActorCritic(posterior="deshrunk"),
        bq.pg.MonteCarloBaseline(),
    ):
        post = estimator.estimate_steps(steps)
        lower, upper = post.interval(0.9)
        assert cpu_finite(post.mean, post.covariance, lower, upper), type(estimator).__name__
        if post.fisher is not None:
            assert cpu_finite(post.natural.mean)


def test_mlp_policies_sample_gym_episodes(meta_default):
    with torch.device("cpu"):
        task = tasks.GymTask("CartPole-v1", check=False)
        policy = policies.CategoricalMLPPolicy(
            4, 2, hidden_sizes=(8,), generator=torch.Generator().manual_seed(0)
        )
    with tasks.samplers.InProcessSampler(task, policy) as sampler:
        paths = sampler.sample(policy.theta, tasks.episode_seeds(0, 0, 3))
    assert cpu_finite(paths.scores, paths.returns)
    with torch.device("cpu"):
        gaussian = policies.GaussianMLPPolicy(
            3, 1, hidden_sizes=(8,), generator=torch.Generator().manual_seed(0)
        )
    states = torch.randn(5, 3, dtype=F64, device="cpu", generator=torch.Generator().manual_seed(1))
    actions = gaussian.sample(states, generator=torch.Generator().manual_seed(2))
    assert cpu_finite(actions, gaussian.log_prob(states, actions))


def test_integrate_a_trained_model(meta_default):
    with torch.device("cpu"):
        x = torch.linspace(-2, 2, 10, dtype=F64).unsqueeze(-1)
        y = torch.sin(x).squeeze(-1)

        class Model(gpytorch.models.ExactGP):
            def __init__(self):
                super().__init__(x, y, gpytorch.likelihoods.GaussianLikelihood())
                self.mean_module = gpytorch.means.LinearMean(1)
                self.covar_module = rbf()

            def forward(self, z):
                return gpytorch.distributions.MultivariateNormal(
                    self.mean_module(z), self.covar_module(z)
                )

        model = Model().double().eval()
        measure = bq.measures.GaussianMeasure(torch.zeros(1, dtype=F64), 1.0)
    post = bq.integrate(model, measure)
    assert cpu_finite(post.mean, post.variance)


def test_integrate_under_composed_measures(meta_default):
    with torch.device("cpu"):
        gaussian = bq.measures.GaussianMeasure(torch.zeros(1, dtype=F64), 1.0)
        box = bq.measures.UniformMeasure(
            torch.tensor([-1.0], dtype=F64), torch.tensor([2.0], dtype=F64)
        )
        mixture = bq.measures.MixtureMeasure([0.3, 0.7], [gaussian, gaussian.affine(2.0, 1.0)])
        empirical = bq.measures.EmpiricalMeasure(points(50, seed=3))
        x2 = points(20, dim=2, seed=4)
        product = bq.measures.ProductMeasure([gaussian, box])
        kernels = [rbf(), gpytorch.kernels.MaternKernel(nu=2.5).double()]
        ard = rbf(dim=2)
    x = points(15, seed=5)
    y = torch.cos(x).squeeze(-1)
    for measure, kernel in (
        (mixture, kernels[0]),
        (empirical, kernels[1]),
        (empirical, kernels[0]),
    ):
        post = bq.integrate(kernel, measure, x, y, noise=1e-6)
        assert cpu_finite(post.mean, post.variance)
    post = bq.integrate(ard, product, x2, torch.sin(x2).sum(-1), noise=1e-6)
    assert cpu_finite(post.mean, post.variance)
