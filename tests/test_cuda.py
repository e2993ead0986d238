"""The main paths on a CUDA device, where one is present (skipped otherwise): the results live
on the device and agree with the CPU's."""

from __future__ import annotations

import gpytorch
import pytest
import torch

import bq
import policies
import tasks

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")

F64 = torch.float64
CUDA = torch.device("cuda")


def rbf():
    return gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel()).double()


def close(on_device, on_cpu, rtol=1e-8, atol=1e-10) -> bool:
    return on_device.device.type == "cuda" and torch.allclose(
        on_device.cpu(), on_cpu, rtol=rtol, atol=atol
    )


def test_integrate_and_integrate_fitted():
    x = torch.linspace(-2, 2, 15, dtype=F64).unsqueeze(-1)
    y = torch.sin(x).squeeze(-1) + 1
    measure = bq.measures.GaussianMeasure(torch.zeros(1, dtype=F64), 1.0)
    cpu = bq.integrate(rbf(), measure, x, y, noise=1e-6)
    gpu = bq.integrate(rbf().to(CUDA), measure.to(device=CUDA), x.to(CUDA), y.to(CUDA), noise=1e-6)
    assert close(gpu.mean, cpu.mean) and close(gpu.variance, cpu.variance)
    fitted = bq.integrate_fitted(rbf().to(CUDA), measure.to(device=CUDA), x.to(CUDA), y.to(CUDA))
    assert fitted.mean.device.type == "cuda"


def test_gradient_estimators_on_device():
    task = tasks.LQR()
    policy = policies.LinearGaussianPolicy(
        torch.tensor(-0.5, dtype=F64), torch.tensor(0.8, dtype=F64)
    )
    paths = tasks.rollout(task, policy, 10, generator=torch.Generator().manual_seed(0))
    fisher = task.fisher_information(policy).detach()
    for estimator in (bq.pg.Model1, bq.pg.Model2):
        cpu = estimator(fisher=fisher).estimate(paths.scores, paths.returns)
        gpu = estimator(fisher=fisher.to(CUDA)).estimate(
            paths.scores.to(CUDA), paths.returns.to(CUDA)
        )
        assert close(gpu.mean, cpu.mean, rtol=1e-6) and close(
            gpu.covariance, cpu.covariance, rtol=1e-6
        )
    steps = bq.pg.StepBatch(paths.step_scores, paths.rewards, paths.states, paths.mask)
    mask = None if paths.mask is None else paths.mask.to(CUDA)
    on_device = bq.pg.StepBatch(
        *(t.to(CUDA) for t in (paths.step_scores, paths.rewards, paths.states)), mask
    )
    cpu = bq.pg.BayesianActorCritic().estimate_steps(steps)
    gpu = bq.pg.BayesianActorCritic().estimate_steps(on_device)
    assert gpu.mean.device.type == "cuda" and torch.isfinite(gpu.mean).all()
    assert torch.nn.functional.cosine_similarity(gpu.mean.cpu(), cpu.mean, dim=-1) > 0.99


def test_mlp_policy_episodes_on_device():
    task = tasks.GymTask("CartPole-v1", check=False)
    policy = policies.CategoricalMLPPolicy(
        4, 2, hidden_sizes=(8,), generator=torch.Generator().manual_seed(0)
    )
    policy = policy.to(CUDA)
    with tasks.samplers.InProcessSampler(task, policy) as sampler:
        paths = sampler.sample(policy.theta, tasks.episode_seeds(0, 0, 3))
    assert paths.scores.device.type == "cuda" and torch.isfinite(paths.returns).all()


def test_trained_model_and_composed_measures_on_device():
    x = torch.linspace(-2, 2, 12, dtype=F64).unsqueeze(-1)
    y = torch.sin(x).squeeze(-1)

    class Model(gpytorch.models.ExactGP):
        def __init__(self):
            super().__init__(x, y, gpytorch.likelihoods.GaussianLikelihood())
            self.mean_module = gpytorch.means.ConstantMean()
            self.covar_module = rbf()

        def forward(self, z):
            return gpytorch.distributions.MultivariateNormal(
                self.mean_module(z), self.covar_module(z)
            )

    model = Model().double().eval()
    gaussian = bq.measures.GaussianMeasure(torch.zeros(1, dtype=F64), 1.0)
    mixture = bq.measures.MixtureMeasure([0.4, 0.6], [gaussian, gaussian.affine(2.0, 1.0)])
    for measure in (gaussian, mixture, bq.measures.EmpiricalMeasure(x[::2])):
        cpu = bq.integrate(model, measure)
        model.to(CUDA)
        try:
            gpu = bq.integrate(model, measure)  # the measure follows the model's data
        finally:
            model.cpu()
        assert close(gpu.mean, cpu.mean) and close(gpu.variance, cpu.variance)
