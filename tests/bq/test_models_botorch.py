"""``bq.integrate(model, measure)`` for a BoTorch ``SingleTaskGP`` with ``Normalize`` and
``Standardize``: the measure is given in the original units."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import bq
from bq.exceptions import UnsupportedError

botorch = pytest.importorskip("botorch")

from botorch.fit import fit_gpytorch_mll  # noqa: E402
from botorch.models import SingleTaskGP  # noqa: E402
from botorch.models.transforms import Log, Normalize, Standardize  # noqa: E402
from botorch.models.transforms.input import Warp  # noqa: E402
from gpytorch.mlls import ExactMarginalLogLikelihood  # noqa: E402

DT = torch.float64
LOWER = torch.tensor([-2.0, 0.0], dtype=DT)
UPPER = torch.tensor([4.0, 10.0], dtype=DT)
MEAN = torch.tensor([1.0, 5.0], dtype=DT)
VARIANCE = torch.tensor([0.5, 2.0], dtype=DT)


def integrand(x):
    return 3 + 2 * torch.sin(x[..., 0]) * torch.exp(-(((x[..., 1] - 5) / 3) ** 2))


#: the integrand's expectation under N(MEAN, diag(VARIANCE)), coordinate by coordinate
EXACT = 3 + 2 * math.sin(1.0) * math.exp(-0.25) / math.sqrt(1 + 2 * 2.0 / 9)


def inputs(num: int = 60) -> torch.Tensor:
    u = torch.rand(num, 2, dtype=DT, generator=torch.Generator().manual_seed(0))
    return LOWER + (UPPER - LOWER) * u


def fitted(y: torch.Tensor, **transforms) -> SingleTaskGP:
    model = SingleTaskGP(inputs(len(y)), y, **transforms)
    fit_gpytorch_mll(ExactMarginalLogLikelihood(model.likelihood, model))
    return model.eval()


@pytest.fixture(scope="module")
def model():
    y = integrand(inputs()).unsqueeze(-1)
    return fitted(y, input_transform=Normalize(2), outcome_transform=Standardize(1))


@pytest.fixture
def measure():
    return bq.measures.GaussianMeasure(MEAN, VARIANCE)


def gauss_hermite_2d(num: int):
    nodes, weights = np.polynomial.hermite_e.hermegauss(num)
    nodes = torch.as_tensor(nodes, dtype=DT)
    weights = torch.as_tensor(weights, dtype=DT) / math.sqrt(2 * math.pi)
    grid = torch.cartesian_prod(nodes, nodes) * VARIANCE.sqrt() + MEAN
    return grid, torch.outer(weights, weights).reshape(-1)


def test_single_task_gp_equals_its_parts_the_quadrature_and_the_exact_integral(model, measure):
    post = bq.integrate(model, measure)
    normalize, standardize = model.input_transform, model.outcome_transform
    scale = 1 / normalize.coefficient.squeeze(0)
    shift = -normalize.offset.squeeze(0) * scale
    parts = bq.integrate(
        model.covar_module,
        measure.affine(scale, shift),
        model.train_inputs[0],
        model.train_targets,
        noise=model.likelihood.noise.item(),
        prior_mean=model.mean_module.constant.item(),
    )
    mu, sigma = standardize.means.item(), standardize.stdvs.item()
    assert abs(post.mean.item() - (mu + sigma * parts.mean.item())) < 1e-10
    assert abs(post.variance.item() - sigma**2 * parts.variance.item()) < 1e-10
    assert abs(post.mean.item() - EXACT) < 3 * post.stddev.item()
    grid, weights = gauss_hermite_2d(60)
    with torch.no_grad():
        quadrature = (model.posterior(grid).mean.squeeze(-1) * weights).sum()
    assert abs(post.mean.item() - quadrature.item()) < 1e-8


def test_uniform_measure_in_original_units(model):
    box = bq.measures.UniformMeasure([0.0, 2.0], [2.0, 8.0], normalized=True)
    post = bq.integrate(model, box)
    nodes, weights = np.polynomial.legendre.leggauss(60)
    nodes, weights = torch.as_tensor(nodes, dtype=DT), torch.as_tensor(weights, dtype=DT) / 2
    grid = (
        torch.cartesian_prod(nodes, nodes) * (box.upper - box.lower) / 2
        + box.upper / 2
        + box.lower / 2
    )
    with torch.no_grad():
        quadrature = (
            model.posterior(grid).mean.squeeze(-1) * torch.outer(weights, weights).reshape(-1)
        ).sum()
    assert abs(post.mean.item() - quadrature.item()) < 1e-8


def test_multi_output_model_gives_one_integral_per_output(measure):
    x = inputs()
    y = torch.stack([integrand(x), 0.5 * integrand(x) ** 2], dim=-1)
    model = fitted(y, input_transform=Normalize(2), outcome_transform=Standardize(2))
    post = bq.integrate(model, measure)
    assert post.mean.shape == (2,)
    grid, weights = gauss_hermite_2d(60)
    with torch.no_grad():
        quadrature = (model.posterior(grid).mean * weights.unsqueeze(-1)).sum(0)
    assert torch.allclose(post.mean, quadrature, atol=1e-8, rtol=0)


@pytest.mark.filterwarnings("ignore::botorch.exceptions.InputDataWarning")
def test_batched_multi_output_model_keeps_each_batch_entrys_normalisation(measure):
    """A batch of two 2-output models, each entry normalised with its own bounds: the model's
    batch is `batch x outputs`, and each integral uses its own entry's map."""
    u = torch.rand(2, 15, 2, dtype=DT, generator=torch.Generator().manual_seed(4))
    x = u * torch.tensor([[[2.0, 6.0]], [[5.0, 9.0]]], dtype=DT) + torch.tensor(
        [[[0.0, 2.0]], [[-2.0, 1.0]]], dtype=DT
    )
    y = torch.stack([integrand(x), 0.1 * x[..., 0] ** 2], dim=-1)
    batch = torch.Size([2])
    model = SingleTaskGP(
        x,
        y,
        input_transform=Normalize(2, batch_shape=batch),
        outcome_transform=Standardize(2, batch_shape=batch),
    ).eval()
    post = bq.integrate(model, measure)
    grid, weights = gauss_hermite_2d(60)
    with torch.no_grad():
        quadrature = (model.posterior(grid.expand(2, -1, -1)).mean * weights.unsqueeze(-1)).sum(-2)
    assert post.mean.shape == (2, 2)
    assert torch.allclose(post.mean, quadrature, atol=1e-8, rtol=0)


@pytest.mark.filterwarnings("ignore::botorch.exceptions.InputDataWarning")
def test_nonlinear_transforms_are_refused_by_name(measure):
    y = integrand(inputs(20)).unsqueeze(-1)
    with pytest.raises(UnsupportedError, match="outcome transform Log is not affine"):
        bq.integrate(fitted(y, outcome_transform=Log()), measure)
    warp = Warp(d=2, indices=[0, 1], bounds=torch.stack([LOWER, UPPER]))
    with pytest.raises(UnsupportedError, match="input transform Warp is not affine"):
        bq.integrate(fitted(y, input_transform=warp), measure)
