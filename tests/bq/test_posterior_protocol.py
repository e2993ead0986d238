"""The posterior protocol (``bq.posteriors.Posterior``): every posterior answers it alike.

The integral, gradient (Gaussian, Student-t, lazy, sampled by the estimator), marginal
(mixture of Student-t laws) and warped posteriors each get the same checks: every method answers
with the documented shapes, ``interval`` and ``confidence_interval`` agree, draws are seeded and
have the posterior's moments, and ``cdf`` at the interval's ends gives the level's tails.
"""

from __future__ import annotations

import math

import gpytorch
import pytest
import torch
from linear_operator.operators import (
    DiagLinearOperator,
    LinearOperator,
    LowRankRootLinearOperator,
)

import bq
from bq.exceptions import InputDataError, UnsupportedError
from bq.pg import GradientPosterior
from bq.posteriors import Posterior

F64 = torch.float64


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _integral_scalar():
    nu = bq.measures.GaussianMeasure(torch.zeros(2, dtype=F64), torch.eye(2, dtype=F64))
    x = torch.randn(8, 2, dtype=F64, generator=_gen(1))
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel()).double()
    return bq.integrate(kernel, nu, x, x.sin().sum(-1), noise=1e-3)


def _integral_outputs():  # a batch of 2 problems with 3 outputs each
    nu = bq.measures.GaussianMeasure(torch.zeros(1, dtype=F64), torch.ones(1, dtype=F64))
    x = torch.randn(2, 6, 1, dtype=F64, generator=_gen(2))
    y = torch.cat([x.sin(), x.cos(), x], -1)
    return bq.integrate(gpytorch.kernels.RBFKernel().double(), nu, x, y, noise=1e-2)


def _gradient(kind: str):
    n = 3
    mean = torch.randn(2, n, dtype=F64, generator=_gen(3))
    a = torch.randn(2, n, n, dtype=F64, generator=_gen(4))
    dense = a @ a.mT + 0.1 * torch.eye(n, dtype=F64)
    if kind == "dense":
        return GradientPosterior(mean, dense)
    if kind == "diag":
        return GradientPosterior(mean, DiagLinearOperator(dense.diagonal(dim1=-2, dim2=-1)))
    if kind == "low-rank":
        return GradientPosterior(mean, LowRankRootLinearOperator(a))
    if kind == "t":
        return GradientPosterior(mean, dense, df=5.0)
    if kind == "t-per-problem":
        return GradientPosterior(mean, dense, df=torch.tensor([4.0, 30.0], dtype=F64))
    u = torch.randn(3, 4, dtype=F64, generator=_gen(5))  # kernel space: a Matheron sampler
    return bq.pg.Model2(fisher=torch.eye(4, dtype=F64), noise=0.05).estimate(u, u[:, 0])


def _marginal():
    box = bq.measures.UniformMeasure(torch.zeros(1, dtype=F64), torch.ones(1, dtype=F64))
    x = torch.linspace(0.05, 0.95, 6, dtype=F64).unsqueeze(-1)
    kernel = gpytorch.kernels.MaternKernel(nu=0.5)
    return bq.integrate_marginal(kernel, box, x, torch.exp(x[:, 0]), num_samples=16)


def _warped(method: str):
    nu = bq.measures.GaussianMeasure(torch.zeros(1, dtype=F64), torch.ones(1, dtype=F64))
    x = torch.linspace(-3, 3, 10, dtype=F64).unsqueeze(-1)
    f = torch.exp(-2 * (x[:, 0] - 0.5) ** 2)
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel()).double()
    return bq.wsabi_integrate(kernel, nu, x, f, method=method, fit=False, noise=1e-6)


BUILDERS = {
    "integral": _integral_scalar,
    "integral-outputs": _integral_outputs,
    "gradient-dense": lambda: _gradient("dense"),
    "gradient-diag": lambda: _gradient("diag"),
    "gradient-low-rank": lambda: _gradient("low-rank"),
    "gradient-t": lambda: _gradient("t"),
    "gradient-t-per-problem": lambda: _gradient("t-per-problem"),
    "gradient-sampler": lambda: _gradient("sampler"),
    "marginal": _marginal,
    "warped-L": lambda: _warped("L"),
    "warped-M": lambda: _warped("M"),
}


@pytest.fixture(params=sorted(BUILDERS), scope="module")
def post(request) -> Posterior:
    return BUILDERS[request.param]()


def _flat(post: Posterior, t: torch.Tensor) -> torch.Tensor:
    """``... + batch + event`` to ``... + batch + (N,)``."""
    lead = t.dim() - len(post.event_shape)
    return t.reshape(*t.shape[:lead], math.prod(post.event_shape))


def test_every_posterior_answers_every_method(post):
    assert isinstance(post, Posterior)
    shape = post.batch_shape + post.event_shape
    assert post.mean.shape == post.variance.shape == post.stddev.shape == shape
    assert post.mean.dtype == post.dtype == F64
    assert post.covariance.shape == shape + post.event_shape
    assert isinstance(post.covariance_operator, LinearOperator)
    size = math.prod(post.event_shape)
    dense = post.covariance_operator.to_dense()
    assert dense.shape == (*post.batch_shape, size, size)
    torch.testing.assert_close(dense.reshape(post.covariance.shape), post.covariance)
    torch.testing.assert_close(_flat(post, post.variance), dense.diagonal(dim1=-2, dim2=-1))
    torch.testing.assert_close(post.stddev, post.variance.sqrt())
    lower, upper = post.interval(0.8)
    assert lower.shape == upper.shape == shape and bool((lower < upper).all())
    assert post.cdf(post.mean).shape == shape
    assert post.sample((2,), generator=_gen(0)).shape == (2, *shape)


def test_interval_and_confidence_interval_agree(post):
    for level in (None, 0.5, 0.9, 0.99):
        for a, b in zip(post.interval(level), post.confidence_interval(level), strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    for a, b in zip(post.interval(), post.interval(post.default_level), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_default_levels_are_those_each_class_had():
    assert bq.IntegralPosterior.default_level == 0.95
    assert bq.MarginalIntegralPosterior.default_level == 0.95
    assert bq.WarpedIntegralPosterior.default_level == 0.95
    assert GradientPosterior.default_level == 0.9


@pytest.mark.parametrize("level", [0.5, 0.9, 0.99])
def test_cdf_at_the_interval_ends_gives_the_tails(post, level):
    lower, upper = post.interval(level)
    tail = torch.full_like(lower, (1 - level) / 2)
    torch.testing.assert_close(post.cdf(lower), tail, rtol=0, atol=1e-9)
    torch.testing.assert_close(post.cdf(upper), 1 - tail, rtol=0, atol=1e-9)


def test_sample_shapes_and_seeding(post):
    shape = post.batch_shape + post.event_shape
    assert post.sample().shape == shape
    assert post.sample(4, generator=_gen(1)).shape == (4, *shape)
    assert post.sample((2, 3), generator=_gen(1)).shape == (2, 3, *shape)
    assert post.sample((0,), generator=_gen(1)).shape == (0, *shape)
    torch.testing.assert_close(
        post.sample((5,), generator=_gen(2)), post.sample((5,), generator=_gen(2)), rtol=0, atol=0
    )
    assert not torch.equal(post.sample((5,), generator=_gen(2)), post.sample(5, generator=_gen(3)))


def test_sample_moments_are_the_posteriors(post):
    num = 40_000
    draws = _flat(post, post.sample((num,), generator=_gen(7)))  # num x batch x N
    mean, std = _flat(post, post.mean), _flat(post, post.stddev)
    # the mean within 5 standard errors; the covariance, in correlation units, within 0.05
    assert bool(((draws.mean(0) - mean).abs() <= 5 * std / math.sqrt(num) + 1e-12).all())
    centred = draws - mean
    empirical = (centred.unsqueeze(-1) * centred.unsqueeze(-2)).mean(0)
    cov = post.covariance_operator.to_dense()
    scale = std.unsqueeze(-1) * std.unsqueeze(-2)
    torch.testing.assert_close(empirical / scale, cov / scale, rtol=0, atol=0.05)


def test_draws_follow_the_intervals(post):
    """The fraction of draws inside the 80 % interval is 80 %, within 4 standard errors: the
    draws and the quantiles come from the same law (a t's draws are Student-t, not Gaussian)."""
    num = 20_000
    draws = post.sample((num,), generator=_gen(11))
    lower, upper = post.interval(0.8)
    inside = ((draws >= lower) & (draws <= upper)).double().mean(0)
    assert bool(((inside - 0.8).abs() <= 4 * math.sqrt(0.16 / num)).all()), inside


def test_student_t_draws_are_heavier_tailed_than_gaussian_ones():
    dense = torch.eye(2, dtype=F64).expand(1, 2, 2)
    gaussian = GradientPosterior(torch.zeros(1, 2, dtype=F64), dense)
    t = GradientPosterior(torch.zeros(1, 2, dtype=F64), dense, df=3.0)
    lower, upper = t.interval(0.9)
    g_draws, t_draws = (p.sample((20_000,), generator=_gen(12)) for p in (gaussian, t))
    inside = ((t_draws >= lower) & (t_draws <= upper)).double().mean()
    assert abs(float(inside) - 0.9) < 0.01
    g_inside = ((g_draws >= lower) & (g_draws <= upper)).double().mean()
    # at equal variance a t3's 90 % interval is narrower than a Gaussian's (1.36 against 1.64
    # standard deviations): Gaussian draws would fall inside only 83 % of the time
    assert float(g_inside) < 0.85


@pytest.mark.parametrize("level", [0.0, 1.0, -0.5, 1.5, float("nan"), "95%", True])
def test_bad_levels_are_refused_alike(post, level):
    with pytest.raises(InputDataError, match="`level`"):
        post.interval(level)
    with pytest.raises(InputDataError, match="`level`"):
        post.confidence_interval(level)


def test_bad_sample_arguments_are_refused(post):
    with pytest.raises(InputDataError, match="sample_shape"):
        post.sample((-1,))
    with pytest.raises(InputDataError, match="sample_shape"):
        post.sample((2.5,))
    with pytest.raises(UnsupportedError, match="generator"):
        post.sample((2,), generator=0)


def test_a_posterior_needs_only_its_mean_event_shape_and_covariance():
    class Moments(Posterior):
        def __init__(self, mean, cov):
            self._m, self._c = mean, cov

        @property
        def mean(self):
            return self._m

        @property
        def event_shape(self):
            return self._m.shape[-1:]

        @property
        def covariance_operator(self):
            return LowRankRootLinearOperator(self._c)

    root = torch.tensor([[1.0, 0.0], [0.5, 2.0]], dtype=F64)
    post = Moments(torch.tensor([1.0, -1.0], dtype=F64), root)
    torch.testing.assert_close(post.covariance, root @ root.mT)
    torch.testing.assert_close(post.variance, torch.tensor([1.0, 4.25], dtype=F64))
    lower, upper = post.interval(0.9)
    torch.testing.assert_close(post.cdf(lower), torch.full((2,), 0.05, dtype=F64))
    torch.testing.assert_close(post.cdf(upper), torch.full((2,), 0.95, dtype=F64))
    assert post.batch_shape == () and post.sample((3,), generator=_gen(0)).shape == (3, 2)
    with pytest.raises(TypeError, match="abstract"):
        Posterior()


def test_gradient_posterior_constructors_and_public_fields():
    mean, cov = torch.ones(2, dtype=F64), torch.eye(2, dtype=F64)
    fisher = 2 * torch.eye(2, dtype=F64)
    post = GradientPosterior(mean, cov, fisher, 10, torch.ones(2, dtype=F64))
    assert post.num_paths == 10 and post.structure is None
    assert post.stored_covariance is post._covariance is cov
    structure = (torch.tensor(1.0, dtype=F64), torch.zeros(2, 1, dtype=F64))
    op = DiagLinearOperator(torch.ones(2, dtype=F64))
    post = GradientPosterior(
        mean, op, fisher, df=5.0, structure=structure, dictionary_size=torch.tensor(3)
    )
    assert post.structure is post._structure is structure
    assert post.stored_covariance is op and post.df == 5.0 and int(post.dictionary_size) == 3
    dense = post.covariance  # formed once, and held from then on
    assert post.stored_covariance is dense
    with pytest.raises(AttributeError):
        post.structure = None


def test_the_old_import_paths_still_work():
    from bq.pg.posterior import GradientPosterior as Gradient
    from bq.posterior import IntegralPosterior

    assert IntegralPosterior is bq.posteriors.IntegralPosterior is bq.IntegralPosterior
    assert Gradient is GradientPosterior and issubclass(Gradient, Posterior)
