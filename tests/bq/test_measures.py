"""Measures: sampling, densities, marginals, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats

from bq.exceptions import InputDataError, UnsupportedError
from bq.measures import GaussianMeasure, UniformMeasure

F64 = torch.float64
FULL = torch.tensor([[1.0, 0.4, 0.0], [0.4, 0.8, -0.2], [0.0, -0.2, 0.5]], dtype=F64)


@pytest.mark.parametrize("covariance", [FULL, FULL.diagonal(), 0.7], ids=["full", "diag", "iso"])
def test_gaussian_samples_have_the_right_moments(covariance, generator):
    mean = torch.tensor([0.5, -1.0, 2.0], dtype=F64)
    measure = GaussianMeasure(mean, covariance)
    x = measure.sample(200_000, generator=generator)
    assert x.shape == (200_000, 3) and x.dtype == F64
    cov = measure.covariance_matrix
    se = (cov.diagonal() / 200_000).sqrt()
    assert ((x.mean(0) - mean).abs() < 5 * se).all()
    torch.testing.assert_close(torch.cov(x.T), cov, atol=0.02, rtol=0.0)


def test_gaussian_log_density_matches_scipy():
    mean = torch.tensor([0.5, -1.0, 2.0], dtype=F64)
    x = torch.randn(6, 3, dtype=F64, generator=torch.Generator().manual_seed(0))
    ref = stats.multivariate_normal(mean.numpy(), FULL.numpy()).logpdf(x.numpy())
    np.testing.assert_allclose(GaussianMeasure(mean, FULL).log_density(x), ref, rtol=1e-12)
    diag = GaussianMeasure(mean, FULL.diagonal())
    ref = stats.multivariate_normal(mean.numpy(), np.diag(FULL.diagonal())).logpdf(x.numpy())
    np.testing.assert_allclose(diag.log_density(x), ref, rtol=1e-12)


def test_gaussian_marginal_and_factorisation():
    measure = GaussianMeasure(torch.tensor([0.5, -1.0, 2.0], dtype=F64), FULL)
    sub = measure.marginal([2, 0])
    torch.testing.assert_close(sub.mean, torch.tensor([2.0, 0.5], dtype=F64))
    torch.testing.assert_close(sub.covariance, torch.tensor([[0.5, 0.0], [0.0, 1.0]], dtype=F64))
    assert measure.factorizes([[0, 1], [2]]) is False  # cov[1, 2] != 0
    assert measure.factorizes([[0, 2], [1]]) is False
    assert GaussianMeasure(torch.zeros(3), FULL.diagonal()).factorizes([[0], [1, 2]])
    block = FULL.clone()
    block[1, 2] = block[2, 1] = 0.0
    assert GaussianMeasure(torch.zeros(3, dtype=F64), block).factorizes([[0, 1], [2]])


def test_gaussian_batches():
    means = torch.zeros(4, 2, dtype=F64)
    measure = GaussianMeasure(means, torch.ones(4, 2, dtype=F64))
    assert measure.batch_shape == (4,)
    assert measure.sample(7).shape == (4, 7, 2)
    assert measure.mass.shape == (4,)
    assert GaussianMeasure(torch.zeros(2, dtype=F64), FULL[:2, :2].expand(5, 2, 2)).batch_shape == (
        5,
    )


def test_python_numbers_become_float64_and_tensors_keep_their_dtype():
    assert GaussianMeasure([0.0, 1.0], 1.0).dtype == F64
    assert GaussianMeasure(torch.zeros(2, dtype=torch.float32), 1.0).dtype == torch.float32
    assert UniformMeasure([0.0], [1.0]).to(torch.float32).lower.dtype == torch.float32


@pytest.mark.parametrize(
    ("covariance", "match"),
    [
        (torch.tensor([[1.0, 0.5], [0.4, 1.0]]), "symmetric"),
        (torch.tensor([[1.0, 2.0], [2.0, 1.0]]), "positive definite"),
        (torch.tensor([1.0, -0.1]), "positive"),
        (torch.tensor([1.0, float("nan")]), "finite"),
        (torch.ones(3), "match"),
        (torch.ones(2, 2), "positive definite"),  # D x D: always a matrix
        (torch.ones(2, 3, 3), r"`covariance` of shape `\.\.\. x 2` \(variances\)"),
        (-1.0, "positive"),
    ],
)
def test_gaussian_rejects_bad_covariances(covariance, match):
    with pytest.raises(InputDataError, match=match):
        GaussianMeasure(torch.zeros(2), covariance)


def test_gaussian_rejects_non_finite_mean():
    with pytest.raises(InputDataError, match="`mean` must be finite"):
        GaussianMeasure(torch.tensor([0.0, math.inf]), 1.0)


def test_uniform_mass_sampling_and_density(generator):
    box = UniformMeasure([0.0, -1.0], [2.0, 1.0])
    assert box.mass.item() == pytest.approx(4.0)
    assert UniformMeasure([0.0, -1.0], [2.0, 1.0], normalized=True).mass.item() == 1.0
    x = box.sample(50_000, generator=generator)
    assert ((x >= box.lower) & (x <= box.upper)).all()
    torch.testing.assert_close(x.mean(0), torch.tensor([1.0, 0.0], dtype=F64), atol=0.02, rtol=0)
    inside, outside = torch.tensor([[1.0, 0.0]]), torch.tensor([[3.0, 0.0]])
    assert box.log_density(inside.double()).item() == 0.0
    assert box.log_density(outside.double()).item() == -math.inf
    normed = UniformMeasure([0.0, -1.0], [2.0, 1.0], normalized=True)
    assert normed.log_density(inside.double()).item() == pytest.approx(-math.log(4.0))
    torch.testing.assert_close(box.weights(x[:3]), torch.full((3,), 4.0, dtype=F64))


def test_uniform_marginal():
    box = UniformMeasure([0.0, -1.0, 2.0], [2.0, 1.0, 5.0])
    sub = box.marginal([2])
    assert sub.mass.item() == pytest.approx(3.0)
    assert box.factorizes([[0], [1, 2]])


@pytest.mark.parametrize(
    ("lower", "upper", "match"),
    [
        ([0.0, 1.0], [1.0, 1.0], "upper"),
        ([0.0], [1.0, 2.0], "same last dimension"),
        ([0.0, float("inf")], [1.0, 2.0], "finite"),
    ],
)
def test_uniform_rejects_bad_boxes(lower, upper, match):
    with pytest.raises(InputDataError, match=match):
        UniformMeasure(lower, upper)


def test_bad_marginal_dims():
    with pytest.raises(InputDataError, match="distinct coordinates"):
        UniformMeasure([0.0, 0.0], [1.0, 1.0]).marginal([0, 0])
    with pytest.raises(InputDataError, match="distinct coordinates"):
        GaussianMeasure(torch.zeros(2), 1.0).marginal([2])


def test_log_density_checks_the_dimension():
    with pytest.raises(InputDataError, match=r"\.\.\. x 2"):
        GaussianMeasure(torch.zeros(2), 1.0).log_density(torch.zeros(3, 3))


def test_base_class_defaults_raise_unsupported():
    from bq.measures import Measure

    class Points(Measure):
        dim, batch_shape, dtype, device = 1, torch.Size(), F64, torch.device("cpu")
        mass = torch.tensor(1.0, dtype=F64)

        def sample(self, num_samples, generator=None):
            return torch.zeros(num_samples, 1, dtype=F64)

        def to(self, dtype=None, device=None):
            return self

    with pytest.raises(UnsupportedError, match="Points does not provide marginals"):
        Points().marginal([0])
    assert Points().factorizes([[0]]) is False


def test_a_shared_full_covariance_with_a_batch_of_means():
    cov = torch.tensor([[1.0, 0.9], [0.9, 1.0]], dtype=F64)
    measure = GaussianMeasure(torch.zeros(2, 2, dtype=F64), cov)
    assert not measure.is_diagonal and measure.batch_shape == (2,)
    with pytest.raises(InputDataError, match="do not broadcast"):
        GaussianMeasure(torch.zeros(3, 2, dtype=F64), torch.ones(4, 2, dtype=F64))
