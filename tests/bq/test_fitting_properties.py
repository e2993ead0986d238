"""Laws of the fits: equivariance to the units of x and y, permutation invariance, degenerate data.

The optimiser of :func:`bq.fit_hyperparameters` works on standardised data, so rescaled data give
the same iterates up to round-off: the tolerances below are a few orders of magnitude above the
differences measured (about 1e-9 relative), well below any effect of the units.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import bq
from bq.exceptions import NumericalWarning

F64 = torch.float64
FAST = settings(deadline=None, derandomize=True, max_examples=5)


def _problem():
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(14, 1, dtype=F64, generator=gen) * 4 - 2
    y = torch.sin(2 * x[:, 0]) + 0.5 * x[:, 0] + 1.0
    return x, y


def _measure(a: float = 1.0):
    return bq.measures.GaussianMeasure(torch.full((1,), 0.3 * a, dtype=F64), a * a)


def _integrate(x, y, measure, **kwargs):
    kernel = bq.kernels.BayesHermiteKernel(dim=1)
    post = bq.integrate_fitted(kernel, measure, x, y, max_iter=60, **kwargs)
    return post, kernel


@pytest.fixture(scope="module")
def reference():
    x, y = _problem()
    post, kernel = _integrate(x, y, _measure())
    return x, y, post, kernel


def _signed_scale(exponent: float, negative: bool) -> float:
    return (-1.0 if negative else 1.0) * 10.0**exponent


@FAST
@given(exponent=st.floats(-8, 8), negative=st.booleans())
def test_integrate_fitted_is_equivariant_to_the_units_of_y(reference, exponent, negative):
    x, y, ref, ref_kernel = reference
    c = _signed_scale(exponent, negative)
    post, kernel = _integrate(x, c * y, _measure())
    assert post.mean.item() == pytest.approx(c * ref.mean.item(), rel=1e-5)
    assert post.stddev.item() == pytest.approx(abs(c) * ref.stddev.item(), rel=1e-5)
    # the fitted hyperparameters are in the user's units
    outputscale = ref_kernel.outputscale.item()
    assert kernel.outputscale.item() == pytest.approx(c * c * outputscale, rel=1e-4)
    assert kernel.base_kernel.lengthscale.item() == pytest.approx(
        ref_kernel.base_kernel.lengthscale.item(), rel=1e-4
    )


@settings(deadline=None, derandomize=True, max_examples=4)
@given(exponent=st.floats(-3, 3), negative=st.booleans())
def test_integrate_fitted_is_equivariant_to_the_units_of_x(reference, exponent, negative):
    """``x -> a x`` with the measure moved along: the same integral, lengthscales times |a|."""
    x, y, ref, ref_kernel = reference
    a = _signed_scale(exponent, negative)
    post, kernel = _integrate(a * x, y, _measure(a))
    assert post.mean.item() == pytest.approx(ref.mean.item(), rel=1e-5)
    assert post.stddev.item() == pytest.approx(ref.stddev.item(), rel=1e-4)
    assert kernel.base_kernel.lengthscale.item() == pytest.approx(
        abs(a) * ref_kernel.base_kernel.lengthscale.item(), rel=1e-4
    )


def test_fit_result_is_in_the_units_of_the_data():
    x, y = _problem()
    y2 = torch.stack([y, 2 - y], -1)
    fits = []
    for a, c in [(1.0, 1.0), (250.0, -3e-4)]:
        kernel = bq.kernels.BayesHermiteKernel(dim=1)
        fit = bq.fit_hyperparameters(kernel, a * x, c * y2, constant_mean=True, max_iter=60)
        fits.append((a, c, fit))
    (_, _, ref), (a, c, fit) = fits
    # hyperparameters along a flat direction of the likelihood (outputscale against constant
    # mean) are resolved to about 1e-5 by L-BFGS on a float64 loss: a tolerance of 1e-4
    assert fit.noise.item() == pytest.approx(c * c * ref.noise.item(), rel=1e-4)
    torch.testing.assert_close(fit.prior_mean, c * ref.prior_mean, rtol=1e-4, atol=0)
    assert fit.kernel.outputscale.item() == pytest.approx(
        c * c * ref.kernel.outputscale.item(), rel=1e-4
    )
    assert fit.kernel.base_kernel.lengthscale.item() == pytest.approx(
        a * ref.kernel.base_kernel.lengthscale.item(), rel=1e-4
    )
    # log p(c y) = log p(y) - M d log|c|, per point (GPyTorch's normalisation), summed over outputs
    shift = 2 * torch.log(torch.tensor(abs(c))).item()
    assert fit.log_marginal_likelihood == pytest.approx(ref.log_marginal_likelihood - shift, 1e-6)


def test_integrate_fitted_is_invariant_to_the_order_of_the_points(reference):
    x, y, ref, _ = reference
    perm = torch.randperm(len(x), generator=torch.Generator().manual_seed(5))
    post, _ = _integrate(x[perm], y[perm], _measure())
    assert post.mean.item() == pytest.approx(ref.mean.item(), rel=1e-5)
    assert post.stddev.item() == pytest.approx(ref.stddev.item(), rel=1e-4)


def test_huge_outputs(reference):
    """1e20 fits as well as 1; at 1e200 the squares overflow float64 but the mean is right."""
    x, y, ref, _ = reference
    post, _ = _integrate(x, 1e20 * y, _measure())
    assert post.mean.item() == pytest.approx(1e20 * ref.mean.item(), rel=1e-5)
    assert post.stddev.item() == pytest.approx(1e20 * ref.stddev.item(), rel=1e-5)
    with pytest.warns(NumericalWarning, match="overflow"):
        post, kernel = _integrate(x, 1e200 * y, _measure())
    assert post.mean.item() == pytest.approx(1e200 * ref.mean.item(), rel=1e-5)
    assert torch.isinf(post.variance).all() and torch.isinf(kernel.outputscale).all()


def test_tiny_outputs_keep_their_posterior(reference):
    x, y, ref, _ = reference
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        post, _ = _integrate(x, 1e-150 * y, _measure())
    assert post.mean.item() == pytest.approx(1e-150 * ref.mean.item(), rel=1e-5)
    assert post.stddev.item() == pytest.approx(1e-150 * ref.stddev.item(), rel=1e-5)


# --- the explicit-feature fits of bq.pg ---------------------------------------------------------


def _features(seed: int, kind: str):
    gen = torch.Generator().manual_seed(seed)
    m, r = 12, 4
    if kind == "random":
        phi = torch.randn(m, r, dtype=F64, generator=gen)
    elif kind == "duplicated":
        phi = torch.randn(3, r, dtype=F64, generator=gen).repeat(4, 1)
    elif kind == "few":  # fewer paths than features
        phi = torch.randn(3, r, dtype=F64, generator=gen)
    elif kind == "zero":
        phi = torch.zeros(m, r, dtype=F64)
    w = torch.randn(r, 2, dtype=F64, generator=gen)
    y = phi @ w + 0.3 * torch.randn(phi.shape[0], 2, dtype=F64, generator=gen)
    if kind == "duplicated":
        y = (phi @ w)[:3].repeat(4, 1)  # equal returns on equal paths
    return phi, y


KINDS = ["random", "duplicated", "few", "zero"]


@settings(deadline=None, derandomize=True, max_examples=30)
@given(
    seed=st.integers(0, 10_000),
    kind=st.sampled_from(KINDS),
    exponent=st.floats(-6, 6),
    negative=st.booleans(),
    feature_exponent=st.floats(-3, 3),
)
def test_fit_feature_scale_and_noise_laws(seed, kind, exponent, negative, feature_exponent):
    phi, y = _features(seed, kind)
    c, a = _signed_scale(exponent, negative), 10.0**feature_exponent
    if kind == "zero":
        a = 1.0  # zero features have no scale to change
    rho, scale = bq.fit_feature_scale_and_noise(phi, y)
    perm = torch.randperm(len(phi), generator=torch.Generator().manual_seed(seed))
    rho_p, scale_p = bq.fit_feature_scale_and_noise(phi[perm], y[perm])
    assert rho_p == rho and scale_p.item() == pytest.approx(scale.item(), rel=1e-12)
    rho_c, scale_c = bq.fit_feature_scale_and_noise(a * phi, c * y)
    assert rho_c.item() == pytest.approx(a * a * rho.item(), rel=1e-12)
    assert scale_c.item() == pytest.approx(c * c / (a * a) * scale.item(), rel=1e-10)


@settings(deadline=None, derandomize=True, max_examples=30)
@given(
    seed=st.integers(0, 10_000),
    kind=st.sampled_from(KINDS),
    exponent=st.floats(-6, 6),
    negative=st.booleans(),
)
def test_fit_feature_scale_laws(seed, kind, exponent, negative):
    phi, y = _features(seed, kind)
    noise = 0.05 + torch.rand(1, len(phi), dtype=F64, generator=torch.Generator().manual_seed(seed))
    c = _signed_scale(exponent, negative)
    scale = bq.fit_feature_scale(phi, y, noise)
    perm = torch.randperm(len(phi), generator=torch.Generator().manual_seed(seed))
    assert bq.fit_feature_scale(phi[perm], y[perm], noise[:, perm]).item() == pytest.approx(
        scale.item(), rel=1e-12
    )
    scaled = bq.fit_feature_scale(phi, c * y, c * c * noise)
    assert scaled.item() == pytest.approx(c * c * scale.item(), rel=1e-10)


def test_zero_observations_have_a_defined_fit():
    phi, _ = _features(0, "random")
    zero = torch.zeros(len(phi), 2, dtype=F64)
    rho, scale = bq.fit_feature_scale_and_noise(phi, zero)
    assert scale.item() == 0.0
    assert rho.item() == pytest.approx(1e-8 * phi.square().mean().item(), rel=1e-12)
    noise = torch.full((1, len(phi)), 0.1, dtype=F64)
    # the likelihood falls with the prior scale: the smallest scale of the grid
    small = bq.fit_feature_scale(phi, zero, noise)
    assert small.item() == pytest.approx(1e-6 * 0.1 / phi.square().mean().item(), rel=1e-12)


def test_zero_features_break_the_flat_likelihood_towards_the_largest_prior_scale():
    phi, y = _features(0, "zero")
    rho, _ = bq.fit_feature_scale_and_noise(phi, y)
    assert rho.item() == pytest.approx(1e-8, rel=1e-12)  # zero features: the unit scale
    noise = torch.full((1, len(phi)), 0.1, dtype=F64)
    big = bq.fit_feature_scale(phi, y, noise)
    assert big.item() == pytest.approx(1e10 * y.square().mean().item(), rel=1e-12)
