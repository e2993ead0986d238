"""Bad inputs to the BQ layer: each raises a ``bq.exceptions`` error naming the argument.

Covers ``bq.integrate``, the measures, the posterior's methods, the design functions
(``select_points``, ``integral_variance``, ``adaptive_integrate``), warped BQ
(``wsabi_integrate``), ``integrate_marginal``, the embedding functions and
``bq.testing.check_embedding``, the kernel and pair checks of ``fit_hyperparameters`` and
``integrate_fitted``, and the ALD threshold of ``ald_dictionary`` and ``inducing_points``. The
``bq.integrate``, ``wsabi_integrate`` and fitting cases run with a kernel that counts its
evaluations: none may happen before the error (validation comes before any work); the fitting
cases also build no optimiser and leave the kernel's parameters bit for bit as they were.
"""

from __future__ import annotations

import math

import gpytorch
import numpy as np
import pytest
import torch

import bq
from bq.exceptions import InputDataError, UnsupportedError
from bq.measures import GaussianMeasure, ScoreGradientMeasure, ScoreMeasure, UniformMeasure
from tests._fits import kernel_state

F64 = torch.float64
NAN, INF = math.nan, math.inf


class CountingRBF(gpytorch.kernels.RBFKernel):
    """An RBF kernel that counts its evaluations."""

    calls = 0

    def forward(self, x1, x2, diag=False, **params):
        CountingRBF.calls += 1
        return super().forward(x1, x2, diag=diag, **params)


def counting_kernel(**kwargs):
    kernel = CountingRBF(ard_num_dims=2, **kwargs).double().requires_grad_(False)
    kernel.lengthscale = torch.tensor([0.8, 1.2], dtype=F64)
    return kernel


def rbf(dims=2):
    return gpytorch.kernels.RBFKernel(ard_num_dims=dims).double().requires_grad_(False)


GAUSS = GaussianMeasure(torch.zeros(2, dtype=F64), 1.0)
BOX = UniformMeasure([0.0, 0.0], [1.0, 1.0])
X = torch.randn(5, 2, dtype=F64, generator=torch.Generator().manual_seed(0))
Y = torch.sin(X[:, 0])
POSITIVE = torch.exp(-X.square().sum(-1))
XB = torch.randn(4, 5, 2, dtype=F64, generator=torch.Generator().manual_seed(1))
YB = torch.zeros(4, 5, dtype=F64)
FISHER = torch.diag(torch.tensor([1.0, 2.0], dtype=F64))


def with_nan(t, index=1):
    t = t.clone()
    t.view(-1)[index] = NAN
    return t


def with_inf(t, index=1):
    t = t.clone()
    t.view(-1)[index] = INF
    return t


# (changes to the default arguments of bq.integrate, exception type, pattern naming the argument)
INTEGRATE = {
    "y-shorter-than-x": ({"y": torch.zeros(4, dtype=F64)}, InputDataError, "`y` of shape"),
    "y-longer-than-x": ({"y": torch.zeros(6, dtype=F64)}, InputDataError, "`y` of shape"),
    "x-nan": ({"x": with_nan(X)}, InputDataError, "`x` must be finite.*NaN"),
    "x-inf": ({"x": with_inf(X)}, InputDataError, "`x` must be finite.*infinite"),
    "y-nan": ({"y": with_nan(Y)}, InputDataError, "`y` must be finite.*NaN"),
    "y-inf": ({"y": with_inf(Y)}, InputDataError, "`y` must be finite.*infinite"),
    "x-empty": (
        {"x": torch.zeros(0, 2, dtype=F64), "y": torch.zeros(0, dtype=F64)},
        InputDataError,
        "`x` is an empty sample",
    ),
    "x-wrong-dimension-for-measure": (
        {"x": torch.zeros(5, 3, dtype=F64)},
        InputDataError,
        "`x` of shape `batch x M x 2`",
    ),
    "x-scalar": ({"x": torch.tensor(1.0, dtype=F64)}, InputDataError, "`x` of shape"),
    "x-string": ({"x": "points"}, InputDataError, "`x` to be a tensor"),
    "x-complex": ({"x": X.to(torch.complex128)}, InputDataError, "`x` to be a real tensor"),
    "x-bool": ({"x": X > 0}, InputDataError, "`x` to be a real tensor"),
    "x-numpy-complex": (
        {"x": X.numpy().astype(np.complex128)},
        InputDataError,
        "`x` to be a real tensor",
    ),
    "y-numpy-bool": ({"y": Y.numpy() > 0}, InputDataError, "`y` to be a real tensor"),
    "noise-numpy-complex": (
        {"noise": np.complex128(1e-4)},
        InputDataError,
        "`noise` to be a real tensor",
    ),
    "y-string": ({"y": "values"}, InputDataError, "`y` to be a tensor"),
    "y-scalar": ({"y": torch.tensor(1.0, dtype=F64)}, InputDataError, "`y` of shape"),
    "batch-of-y-does-not-broadcast": (
        {"x": torch.randn(3, 5, 2, dtype=F64), "y": YB},
        InputDataError,
        r"do not broadcast.*`y` \(4,\)",
    ),
    "noise-negative": ({"noise": -1e-3}, InputDataError, "`noise` must be non-negative"),
    "noise-negative-entry": (
        {"noise": torch.tensor([0.1, -0.1, 0.1, 0.1, 0.1], dtype=F64)},
        InputDataError,
        "`noise` must be non-negative",
    ),
    "noise-nan": ({"noise": NAN}, InputDataError, "`noise` must be finite"),
    "noise-inf": ({"noise": INF}, InputDataError, "`noise` must be finite"),
    "noise-nan-entry": (
        {"noise": with_nan(torch.ones(5, dtype=F64))},
        InputDataError,
        "`noise` must be finite",
    ),
    "noise-wrong-length": ({"noise": torch.ones(3)}, InputDataError, "`noise` as a number"),
    "noise-wrong-matrix": ({"noise": torch.eye(4)}, InputDataError, "`noise` as a number"),
    "noise-m-by-3": ({"noise": torch.ones(5, 3)}, InputDataError, "`noise` as a number"),
    "noise-bool": ({"noise": True}, InputDataError, "`noise` to be a real tensor"),
    "noise-none": ({"noise": None}, InputDataError, "`noise` to be a tensor"),
    "noise-string": ({"noise": "small"}, InputDataError, "`noise` to be a tensor"),
    "noise-asymmetric-matrix": (
        {"noise": torch.triu(torch.ones(5, 5, dtype=F64))},
        InputDataError,
        "`noise` must be a symmetric",
    ),
    "noise-indefinite-matrix": (
        {"noise": 2 * torch.ones(5, 5, dtype=F64) - torch.eye(5, dtype=F64)},
        InputDataError,
        "`noise` must be positive semi-definite",
    ),
    "noise-negative-diagonal-matrix": (
        {"noise": -torch.eye(5, dtype=F64)},
        InputDataError,
        "`noise` must have a non-negative diagonal",
    ),
    "noise-batch-does-not-broadcast": (
        {"x": XB, "y": YB, "noise": 0.1 * torch.ones(3, 5, dtype=F64)},
        InputDataError,
        r"do not broadcast.*`noise` \(3,\)",
    ),
    "multi-output-noise-wrong-shape": (
        {"y": torch.zeros(5, 2, dtype=F64), "noise": torch.ones(5, 3, dtype=F64)},
        InputDataError,
        "`noise` as a number",
    ),
    "kernel-a-function": ({"kernel": lambda a, b: a @ b.T}, InputDataError, "`kernel`"),
    "kernel-a-class": ({"kernel": gpytorch.kernels.RBFKernel}, InputDataError, "`kernel`"),
    "kernel-none": ({"kernel": None}, InputDataError, "`kernel` to be a gpytorch Kernel"),
    "pair-without-embedding": (
        {"kernel": gpytorch.kernels.MaternKernel().double()},
        UnsupportedError,
        "kernel MaternKernel under measure GaussianMeasure",
    ),
    "pair-registered-unsupported": (
        {
            "kernel": bq.kernels.QuadraticFisherKernel(FISHER),
            "measure": ScoreGradientMeasure(FISHER),
        },
        UnsupportedError,
        "QuadraticFisherKernel under measure ScoreGradientMeasure",
    ),
    "kernel-lengthscales-do-not-match-measure": (
        {"kernel": rbf(3)},
        InputDataError,
        "RBFKernel has 3 lengthscales.*ard_num_dims=2",
    ),
    "kernel-batch-does-not-broadcast": (
        {"kernel": counting_kernel(batch_shape=torch.Size([3])), "x": XB, "y": YB},
        InputDataError,
        r"do not broadcast.*`kernel` \(3,\)",
    ),
    "kernel-active-dims-out-of-range": (
        {"kernel": counting_kernel(active_dims=[1, 5])},
        InputDataError,
        "`CountingRBF.active_dims`",
    ),
    "measure-a-string": ({"measure": "gaussian"}, InputDataError, "`measure` to be a bq Measure"),
    "measure-a-distribution": (
        {"measure": torch.distributions.Normal(0.0, 1.0)},
        InputDataError,
        "`measure` to be a bq Measure",
    ),
    "measure-batch-does-not-broadcast": (
        {"measure": GaussianMeasure(torch.zeros(3, 2, dtype=F64), 1.0), "x": XB, "y": YB},
        InputDataError,
        r"do not broadcast.*`measure` \(3,\)",
    ),
    "measure-of-another-dimension": (
        {"measure": GaussianMeasure(torch.zeros(3, dtype=F64), 1.0)},
        InputDataError,
        "`x` of shape `batch x M x 3`",
    ),
    "prior-mean-wrong-length": (
        {"prior_mean": torch.ones(4)},
        InputDataError,
        "constant `prior_mean`",
    ),
    "prior-mean-matrix": ({"prior_mean": torch.ones(2, 2)}, InputDataError, "`prior_mean`"),
    "prior-mean-nan": ({"prior_mean": NAN}, InputDataError, "`prior_mean` must be finite"),
    "prior-mean-string": ({"prior_mean": "zero"}, InputDataError, "`prior_mean` to be a tensor"),
    "prior-mean-triple": ({"prior_mean": (1.0, 2.0, 3.0)}, InputDataError, "`prior_mean` as a"),
    "prior-mean-pair-f0-wrong-shape": (
        {"prior_mean": (torch.ones(4), torch.tensor(1.0))},
        InputDataError,
        "`prior_mean` = \\(f0 shaped like `y`",
    ),
    "prior-mean-pair-rho0-nan": (
        {"prior_mean": (torch.ones(5), torch.tensor(NAN))},
        InputDataError,
        r"`prior_mean\[1\]` must be finite",
    ),
    "prior-mean-pair-f0-inf": (
        {"prior_mean": (with_inf(torch.ones(5)), torch.tensor(1.0))},
        InputDataError,
        r"`prior_mean\[0\]` must be finite",
    ),
    "prior-mean-per-output-wrong-count": (
        {"y": torch.zeros(5, 2, dtype=F64), "prior_mean": torch.ones(3)},
        InputDataError,
        "`prior_mean`: a number or a tensor of 2 per-output constants",
    ),
}


@pytest.mark.parametrize(("changes", "error", "match"), INTEGRATE.values(), ids=INTEGRATE.keys())
def test_integrate_rejects_bad_input_before_any_work(changes, error, match):
    args = {"kernel": counting_kernel(), "measure": GAUSS, "x": X, "y": Y, "noise": 1e-4}
    args.update(changes)
    CountingRBF.calls = 0
    with pytest.raises(error, match=match):
        bq.integrate(args.pop("kernel"), args.pop("measure"), args.pop("x"), args.pop("y"), **args)
    assert CountingRBF.calls == 0, "the kernel was evaluated before the input was rejected"


# --- measures ------------------------------------------------------------------------------------
SCORES = ScoreMeasure(FISHER, sampler=bq.testing.gaussian_bandit_scores)
MEASURES = {
    "gaussian-not-spd": (
        lambda: GaussianMeasure(torch.zeros(2), torch.tensor([[1.0, 2.0], [2.0, 1.0]])),
        "`covariance` must be symmetric positive definite",
    ),
    "gaussian-asymmetric": (
        lambda: GaussianMeasure(torch.zeros(2), torch.tensor([[1.0, 0.5], [0.4, 1.0]])),
        "`covariance` must be symmetric",
    ),
    "gaussian-nan-covariance": (
        lambda: GaussianMeasure(torch.zeros(2), torch.tensor([[1.0, NAN], [NAN, 1.0]])),
        "`covariance` must be finite",
    ),
    "gaussian-nan-variance": (
        lambda: GaussianMeasure(torch.zeros(2), torch.tensor([1.0, NAN])),
        "`covariance` must be finite",
    ),
    "gaussian-nan-scalar-covariance": (
        lambda: GaussianMeasure(torch.zeros(2), NAN),
        "`covariance` must be finite",
    ),
    "gaussian-negative-variance": (
        lambda: GaussianMeasure(torch.zeros(2), torch.tensor([1.0, -0.1])),
        "`covariance` must be positive",
    ),
    "gaussian-zero-covariance": (
        lambda: GaussianMeasure(torch.zeros(2), 0.0),
        "`covariance` must be positive",
    ),
    "gaussian-nan-mean": (
        lambda: GaussianMeasure(torch.tensor([0.0, NAN]), 1.0),
        "`mean` must be finite",
    ),
    "gaussian-inf-mean": (
        lambda: GaussianMeasure(torch.tensor([INF, 0.0]), 1.0),
        "`mean` must be finite",
    ),
    "gaussian-matrix-of-another-size": (
        lambda: GaussianMeasure(torch.zeros(2), torch.eye(3)),
        "`covariance` of shape `... x 2`",
    ),
    "gaussian-variances-of-another-size": (
        lambda: GaussianMeasure(torch.zeros(2), torch.ones(3)),
        "`covariance` of shape `... x 2`",
    ),
    "gaussian-batches-do-not-broadcast": (
        lambda: GaussianMeasure(torch.zeros(3, 2), torch.ones(4, 2)),
        "batch shapes of `mean`",
    ),
    "gaussian-empty-mean": (lambda: GaussianMeasure(torch.zeros(0), 1.0), "`mean` of shape"),
    "gaussian-string-mean": (lambda: GaussianMeasure("origin", 1.0), "`mean` to be a tensor"),
    "gaussian-bool-covariance": (
        lambda: GaussianMeasure(torch.zeros(2), True),
        "`covariance` to be a tensor",
    ),
    "uniform-lower-above-upper": (
        lambda: UniformMeasure([0.0, 1.0], [1.0, 0.5]),
        "`upper` > `lower`",
    ),
    "uniform-lower-equals-upper": (lambda: UniformMeasure([0.0], [0.0]), "`upper` > `lower`"),
    "uniform-nan-lower": (lambda: UniformMeasure([NAN], [1.0]), "`lower` must be finite"),
    "uniform-nan-upper": (lambda: UniformMeasure([0.0], [NAN]), "`upper` must be finite"),
    "uniform-infinite-upper": (lambda: UniformMeasure([0.0], [INF]), "`upper` must be finite"),
    "uniform-mismatched-dimensions": (
        lambda: UniformMeasure([0.0, 0.0], [1.0, 1.0, 1.0]),
        "`lower` and `upper` must have the same last dimension",
    ),
    "uniform-batches-do-not-broadcast": (
        lambda: UniformMeasure(torch.zeros(3, 2), torch.ones(4, 2)),
        r"do not broadcast: `lower` \(3,\), `upper` \(4,\)",
    ),
    "uniform-empty-box": (
        lambda: UniformMeasure(torch.zeros(0), torch.zeros(0)),
        "`lower` and `upper` of shape",
    ),
    "uniform-normalized-not-bool": (
        lambda: UniformMeasure([0.0], [1.0], normalized="yes"),
        "`normalized` to be a bool",
    ),
    "score-fisher-not-spd": (lambda: ScoreMeasure(torch.ones(2, 2)), "`fisher` must be"),
    "score-sampler-not-callable": (
        lambda: ScoreMeasure(FISHER, sampler=3),
        "`sampler` to be a callable",
    ),
    "gaussian-sample-negative": (lambda: GAUSS.sample(-1), "`num_samples` >= 0"),
    "gaussian-sample-fraction": (lambda: GAUSS.sample(2.5), "`num_samples` to be an integer"),
    "gaussian-sample-string": (lambda: GAUSS.sample("3"), "`num_samples` to be an integer"),
    "uniform-sample-negative": (lambda: BOX.sample(-1), "`num_samples` >= 0"),
    "uniform-sample-fraction": (lambda: BOX.sample(2.5), "`num_samples` to be an integer"),
    "score-sample-negative": (lambda: SCORES.sample(-1), "`num_samples` >= 0"),
    "to-integer-dtype": (lambda: GAUSS.to(torch.int64), "`dtype` to be a floating"),
    "marginal-out-of-range": (lambda: GAUSS.marginal([5]), "`dims`"),
    "marginal-empty": (lambda: BOX.marginal([]), "`dims` to be one or more"),
    "marginal-fraction": (lambda: BOX.marginal([0.5]), "`dims` to be a sequence of integer"),
    "marginal-repeated": (lambda: BOX.marginal([0, 0]), "`dims` to be one or more distinct"),
    "weights-wrong-dimension": (lambda: BOX.weights(torch.zeros(3, 3)), "`x` of shape `... x 2`"),
    "log-density-wrong-dimension": (
        lambda: GAUSS.log_density(torch.zeros(3, 3)),
        "`x` of shape `... x 2`",
    ),
}


@pytest.mark.parametrize(("build", "match"), MEASURES.values(), ids=MEASURES.keys())
def test_measures_reject_bad_input(build, match):
    with pytest.raises(InputDataError, match=match):
        build()


# --- the posterior's methods ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def posterior():
    return bq.integrate(rbf(), GAUSS, X, Y, noise=1e-4)


POSTERIOR = {
    "level-zero": (lambda p: p.confidence_interval(0.0), "`level` in the open interval"),
    "level-one": (lambda p: p.confidence_interval(1.0), "`level` in the open interval"),
    "level-above-one": (lambda p: p.confidence_interval(1.5), "`level` in the open interval"),
    "level-negative": (lambda p: p.confidence_interval(-0.5), "`level` in the open interval"),
    "level-nan": (lambda p: p.confidence_interval(NAN), "`level` to be finite"),
    "level-string": (lambda p: p.confidence_interval("95%"), "`level` to be a real number"),
    "level-bool": (lambda p: p.confidence_interval(True), "`level` to be a real number"),
    "sample-negative": (lambda p: p.sample((-1,)), "`sample_shape`"),
    "sample-fraction": (lambda p: p.sample((2.5,)), "`sample_shape`"),
    "sample-negative-int": (lambda p: p.sample(-3), "`sample_shape`"),
    "sample-string": (lambda p: p.sample(("a",)), "`sample_shape`"),
}


@pytest.mark.parametrize(("call", "match"), POSTERIOR.values(), ids=POSTERIOR.keys())
def test_posterior_methods_reject_bad_input(posterior, call, match):
    with pytest.raises(InputDataError, match=match):
        call(posterior)


# --- design --------------------------------------------------------------------------------------
def f(x):
    return x[:, 0]


def never_evaluated(x):
    raise AssertionError("`f` was evaluated before the arguments were checked")


VECTOR = (bq.kernels.FisherKernel(FISHER), ScoreGradientMeasure(FISHER))
DESIGN = {
    "select-num-points-zero": (lambda: bq.select_points(rbf(), BOX, X, 0), "`num_points` >= 1"),
    "select-num-points-fraction": (
        lambda: bq.select_points(rbf(), BOX, X, 2.5),
        "`num_points` to be an integer",
    ),
    "select-num-points-string": (
        lambda: bq.select_points(rbf(), BOX, X, "2"),
        "`num_points` to be an integer",
    ),
    "select-num-candidates-zero": (
        lambda: bq.select_points(rbf(), BOX, X, 1, num_candidates=0),
        "`num_candidates` >= 1",
    ),
    "select-refine-steps-negative": (
        lambda: bq.select_points(rbf(), BOX, X, 1, refine_steps=-1),
        "`refine_steps` >= 0",
    ),
    "select-noise-negative": (
        lambda: bq.select_points(rbf(), BOX, X, 1, noise=-1.0),
        "`noise` >= 0",
    ),
    "select-noise-nan": (
        lambda: bq.select_points(rbf(), BOX, X, 1, noise=NAN),
        "`noise` to be finite",
    ),
    "select-candidates-wrong-dimension": (
        lambda: bq.select_points(rbf(), BOX, X, 1, candidates=torch.zeros(4, 3)),
        "`candidates` of shape `N x 2`",
    ),
    "select-candidates-empty": (
        lambda: bq.select_points(rbf(), BOX, X, 1, candidates=torch.zeros(0, 2)),
        "`candidates` to hold at least one point",
    ),
    "select-candidates-nan": (
        lambda: bq.select_points(rbf(), BOX, X, 1, candidates=with_nan(torch.zeros(3, 2))),
        "`candidates` must be finite",
    ),
    "select-x-batched": (
        lambda: bq.select_points(rbf(), BOX, X[None], 1),
        "`x` of shape `N x 2`",
    ),
    "select-measure-a-string": (
        lambda: bq.select_points(rbf(), "box", X, 1),
        "`measure` to be a bq Measure",
    ),
    "select-kernel-a-string": (
        lambda: bq.select_points("rbf", BOX, X, 1),
        "`kernel` to be a gpytorch Kernel",
    ),
    "variance-candidates-one-dimensional": (
        lambda: bq.integral_variance(rbf(), BOX, X, torch.zeros(2)),
        "`candidates` of shape `N x 2`",
    ),
    "variance-candidates-empty": (
        lambda: bq.integral_variance(rbf(), BOX, X, torch.zeros(0, 2)),
        "`candidates` to hold at least one point",
    ),
    "variance-noise-negative": (
        lambda: bq.integral_variance(rbf(), BOX, X, X, noise=-1.0),
        "`noise` >= 0",
    ),
    "variance-noise-string": (
        lambda: bq.integral_variance(rbf(), BOX, X, X, noise="low"),
        "`noise` to be a real number",
    ),
    "variance-noise-tensor": (
        lambda: bq.integral_variance(rbf(), BOX, X, X, noise=torch.ones(5)),
        "`noise` to be a real number",
    ),
    "adaptive-budget-zero": (
        lambda: bq.adaptive_integrate(f, rbf(), BOX, budget=0),
        "`budget` >= 1",
    ),
    "adaptive-budget-fraction": (
        lambda: bq.adaptive_integrate(f, rbf(), BOX, budget=2.5),
        "`budget` to be an integer",
    ),
    "adaptive-num-initial-zero": (
        lambda: bq.adaptive_integrate(f, rbf(), BOX, num_initial=0),
        "`num_initial` >= 1",
    ),
    "adaptive-batch-size-zero": (
        lambda: bq.adaptive_integrate(f, rbf(), BOX, batch_size=0),
        "`batch_size` >= 1",
    ),
    "adaptive-target-negative": (
        lambda: bq.adaptive_integrate(f, rbf(), BOX, target_std=-1.0),
        "`target_std` >= 0",
    ),
    "adaptive-target-nan": (
        lambda: bq.adaptive_integrate(f, rbf(), BOX, target_std=NAN),
        "`target_std` to be finite",
    ),
    "adaptive-f-not-callable": (
        lambda: bq.adaptive_integrate(3, rbf(), BOX),
        "`f` to be a callable",
    ),
    "adaptive-fit-not-bool": (
        lambda: bq.adaptive_integrate(f, rbf(), BOX, fit="no"),
        "`fit` to be a bool",
    ),
    "adaptive-callback-not-callable": (
        lambda: bq.adaptive_integrate(f, rbf(), BOX, callback=3),
        "`callback` to be a callable",
    ),
    "adaptive-noise-negative": (
        lambda: bq.adaptive_integrate(f, rbf(), BOX, noise=-1.0),
        "`noise` >= 0",
    ),
    "adaptive-lengthscales-do-not-match-measure": (
        lambda: bq.adaptive_integrate(never_evaluated, rbf(3), BOX),
        r"RBFKernel has 3 lengthscales but the measure lives on R\^2",
    ),
    "adaptive-inner-lengthscales-do-not-match-measure": (
        lambda: bq.adaptive_integrate(
            never_evaluated, gpytorch.kernels.ScaleKernel(rbf(3)), BOX, fit=False
        ),
        r"RBFKernel has 3 lengthscales but the measure lives on R\^2",
    ),
    "adaptive-f-returns-nan": (
        lambda: bq.adaptive_integrate(lambda x: x[:, 0] * NAN, rbf(), BOX, fit=False),
        r"`f\(x\)` must be finite",
    ),
    "genz-unknown-family": (lambda: bq.genz.genz("peak", [1.0], [0.5]), "`family`"),
    "genz-a-negative": (lambda: bq.genz.genz("gaussian", [-1.0], [0.5]), "`a` > 0"),
    "genz-u-outside": (lambda: bq.genz.genz("continuous", [1.0], [1.5]), "`u` in"),
    "genz-sizes-differ": (lambda: bq.genz.genz("oscillatory", [1.0, 2.0], [0.5]), "`a` and `u`"),
    "genz-a-nan": (lambda: bq.genz.genz("corner_peak", [NAN], [0.5]), "`a`"),
}


@pytest.mark.parametrize(("call", "match"), DESIGN.values(), ids=DESIGN.keys())
def test_design_rejects_bad_input(call, match):
    with pytest.raises(InputDataError, match=match):
        call()


UNSUPPORTED_DESIGN = {
    "select-vector-measure": lambda: bq.select_points(*VECTOR, X, 1),
    "variance-vector-measure": lambda: bq.integral_variance(*VECTOR, X, X),
    "adaptive-vector-measure": lambda: bq.adaptive_integrate(f, *VECTOR, fit=False),
    "adaptive-batched-measure": lambda: bq.adaptive_integrate(
        f, rbf(), GaussianMeasure(torch.zeros(3, 2, dtype=F64), 1.0), fit=False
    ),
    "adaptive-pair-without-embedding": lambda: bq.adaptive_integrate(
        f, gpytorch.kernels.MaternKernel().double(), BOX, fit=False
    ),
}


@pytest.mark.parametrize("call", UNSUPPORTED_DESIGN.values(), ids=UNSUPPORTED_DESIGN.keys())
def test_design_rejects_unsupported_measures(call):
    with pytest.raises(UnsupportedError, match=r"`measure`|MaternKernel under measure"):
        call()


def counting_scaled():
    return gpytorch.kernels.ScaleKernel(counting_kernel())


WSABI = {
    "wsabi-negative-y": ({"y": POSITIVE - 0.5}, "non-negative integrand"),
    "wsabi-nan-y": ({"y": with_nan(POSITIVE)}, "`y`"),
    "wsabi-y-short": ({"y": POSITIVE[:4]}, "`y` of shape `batch x 5`"),
    "wsabi-x-wrong-dim": ({"x": X[:, :1]}, "`x` of shape `batch x M x 2`"),
    "wsabi-x-empty": ({"x": X[:0], "y": POSITIVE[:0]}, "empty sample"),
    "wsabi-x-nan": ({"x": with_nan(X)}, "`x`"),
    "wsabi-method": ({"method": "Z"}, "`method` to be 'L'"),
    "wsabi-method-not-a-string": ({"method": 1}, "`method` to be 'L'"),
    "wsabi-alpha-above-min": ({"alpha": 1.0}, "`alpha` <= min"),
    "wsabi-alpha-negative": ({"alpha": -0.1}, "0 <= `alpha`"),
    "wsabi-alpha-bool": ({"alpha": True}, "`alpha` to be a number"),
    "wsabi-alpha-nan": ({"alpha": NAN}, "`alpha`"),
    "wsabi-alpha-shape": ({"alpha": torch.zeros(3, dtype=F64)}, "`alpha` to be a number or of"),
    "wsabi-box-measure": ({"measure": BOX}, "GaussianMeasure"),
    "wsabi-matern": ({"kernel": gpytorch.kernels.MaternKernel(nu=2.5)}, "RBFKernel or"),
    "wsabi-lengthscales": (
        {"kernel": gpytorch.kernels.RBFKernel(ard_num_dims=3)},
        "3 lengthscales but the measure lives on R.2",
    ),
    "wsabi-active-dims": (
        {"kernel": gpytorch.kernels.RBFKernel(active_dims=[0])},
        "act on every coordinate",
    ),
    "wsabi-batch-with-fit": ({"x": XB, "y": YB + 1.0}, "one problem at a time"),
    "wsabi-fit-not-bool": ({"fit": 1}, "`fit` to be True or False"),
    "wsabi-fit-options-without-fit": ({"fit": False, "max_iter": 3}, "Fitting options"),
    "wsabi-noise-negative": ({"noise": -1.0}, "`noise`"),
    "wsabi-fit-constant-mean": ({"constant_mean": True}, "Unknown fitting option"),
    "wsabi-fit-unknown-option": ({"lr": 0.1}, "Unknown fitting option"),
    "wsabi-batched-kernel-with-fit": (
        {"kernel": gpytorch.kernels.RBFKernel(batch_shape=torch.Size([3]))},
        "kernel without batch dimensions",
    ),
    "wsabi-batched-kernel-mismatch": (
        {
            "kernel": gpytorch.kernels.RBFKernel(batch_shape=torch.Size([3])),
            "x": XB,
            "fit": False,
        },
        "kernel",
    ),
    "wsabi-rbf-grad-kernel": ({"kernel": gpytorch.kernels.RBFKernelGrad()}, "RBFKernel or"),
    "wsabi-measure-batch": (
        {"measure": GaussianMeasure(torch.zeros(3, 2, dtype=F64), 1.0), "fit": False, "x": XB},
        "do not broadcast",
    ),
}


@pytest.mark.parametrize(("changes", "match"), WSABI.values(), ids=WSABI.keys())
def test_wsabi_rejects_bad_input_before_any_work(changes, match):
    args = {"kernel": counting_scaled(), "measure": GAUSS, "x": X, "y": POSITIVE}
    options = {k: v for k, v in changes.items() if k not in args}
    args.update({k: v for k, v in changes.items() if k in args})
    if "y" not in changes and args["x"].dim() == 3:
        args["y"] = torch.ones(args["x"].shape[:-1], dtype=F64)
    CountingRBF.calls = 0
    with pytest.raises(InputDataError, match=match):
        bq.wsabi_integrate(args["kernel"], args["measure"], args["x"], args["y"], **options)
    assert CountingRBF.calls == 0


class CountingIntegrand:
    """A non-negative integrand that counts its calls."""

    def __init__(self):
        self.calls = 0

    def __call__(self, x):
        self.calls += 1
        return torch.exp(-x.square().sum(-1))


WSABI_ADAPTIVE = {
    "wsabi-adaptive-f-not-callable": ({"f": 3.0}, UnsupportedError, "`f` to be a callable"),
    "wsabi-adaptive-box": ({"measure": BOX}, InputDataError, "GaussianMeasure"),
    "wsabi-adaptive-batched-measure": (
        {"measure": GaussianMeasure(torch.zeros(3, 2, dtype=F64), 1.0)},
        InputDataError,
        "without batch dimensions",
    ),
    "wsabi-adaptive-matern": (
        {"kernel": gpytorch.kernels.MaternKernel()},
        InputDataError,
        "RBFKernel or",
    ),
    "wsabi-adaptive-method": ({"method": "X"}, InputDataError, "`method` to be 'L'"),
    "wsabi-adaptive-one-initial": ({"num_initial": 1}, InputDataError, "`num_initial`"),
    "wsabi-adaptive-budget-below-initial": (
        {"num_initial": 5, "budget": 4},
        InputDataError,
        "`budget`",
    ),
    "wsabi-adaptive-batch-zero": ({"batch_size": 0}, InputDataError, "`batch_size`"),
    "wsabi-adaptive-candidates": ({"num_candidates": 1}, InputDataError, "`num_candidates`"),
    "wsabi-adaptive-target": ({"target_std": -1.0}, InputDataError, "`target_std`"),
    "wsabi-adaptive-generator": ({"generator": 0}, UnsupportedError, "`generator`"),
    "wsabi-adaptive-callback": ({"callback": 1}, UnsupportedError, "`callback`"),
}


@pytest.mark.parametrize(
    ("changes", "error", "match"), WSABI_ADAPTIVE.values(), ids=WSABI_ADAPTIVE.keys()
)
def test_wsabi_adaptive_rejects_bad_input_before_any_evaluation(changes, error, match):
    f = CountingIntegrand()
    args = {"f": f, "kernel": counting_scaled(), "measure": GAUSS}
    options = {k: v for k, v in changes.items() if k not in args}
    args.update({k: v for k, v in changes.items() if k in args})
    with pytest.raises(error, match=match):
        bq.wsabi_adaptive(args["f"], args["kernel"], args["measure"], **options)
    assert f.calls == 0


def test_wsabi_predict_rejects_points_of_another_batch():
    post = bq.wsabi_integrate(rbf(), GAUSS, XB, torch.ones(4, 5, dtype=F64), fit=False, noise=1e-6)
    with pytest.raises(InputDataError, match="`x`"):
        post.predict(torch.zeros(3, 2, 2, dtype=F64))
    with pytest.raises(InputDataError, match="`x` of shape `batch x N x 2`"):
        post.predict(torch.zeros(3, 1, dtype=F64))


def test_wsabi_adaptive_rejects_a_negative_value_when_it_comes():
    def f(x):
        return torch.cos(3 * x[:, 0])

    with pytest.raises(InputDataError, match="`f` to be non-negative"):
        bq.wsabi_adaptive(f, counting_scaled(), GAUSS, num_initial=4, budget=6)


# a generator of the wrong type is an UnsupportedError (a TypeError), as everywhere
NOT_A_GENERATOR = {
    "gaussian-sample-not-a-generator": lambda p: GAUSS.sample(3, generator=5),
    "gaussian-sample-numpy-generator": lambda p: GAUSS.sample(
        3, generator=np.random.default_rng(0)
    ),
    "uniform-sample-not-a-generator": lambda p: BOX.sample(3, generator="seed"),
    "score-sample-not-a-generator": lambda p: SCORES.sample(3, generator=0),
    "sample-not-a-generator": lambda p: p.sample((3,), generator=1),
    "select-not-a-generator": lambda p: bq.select_points(rbf(), BOX, X, 1, generator=3),
}


@pytest.mark.parametrize("call", NOT_A_GENERATOR.values(), ids=NOT_A_GENERATOR.keys())
def test_sampling_rejects_a_generator_of_the_wrong_type(posterior, call):
    with pytest.raises(UnsupportedError, match=r"`generator` to be a torch\.Generator"):
        call(posterior)


# --- embeddings and bq.testing.check_embedding ---------------------------------------------------
CHECK = {
    "check-num-samples-one": ({"num_samples": 1}, "`num_samples` >= 2"),
    "check-num-samples-fraction": ({"num_samples": 2.5}, "`num_samples` to be an integer"),
    "check-num-points-zero": ({"num_points": 0}, "`num_points` >= 1"),
    "check-significance-zero": ({"significance": 0.0}, "`significance` > 0"),
    "check-significance-one": ({"significance": 1.0}, "`significance` in the open interval"),
    "check-num-sigmas-negative": ({"num_sigmas": -1.0}, "`num_sigmas` > 0"),
    "check-num-sigmas-nan": ({"num_sigmas": NAN}, "`num_sigmas` to be finite"),
    "check-atol-negative": ({"atol": -1.0}, "`atol` >= 0"),
    "check-x-wrong-dimension": ({"x": torch.zeros(3, 3)}, "`x` of shape `... x N x 2`"),
    "check-x-nan": ({"x": with_nan(torch.zeros(3, 2))}, "`x` must be finite"),
    "check-samples-wrong-dimension": (
        {"samples": torch.zeros(100, 3)},
        "`samples` of shape `... x N x 2`",
    ),
    "check-samples-too-few": ({"samples": torch.zeros(3, 2)}, "`samples` of shape"),
    "check-samples-nan": ({"samples": with_nan(torch.zeros(100, 2))}, "`samples` must be finite"),
    "check-raise-not-bool": ({"raise_on_failure": "no"}, "`raise_on_failure` to be a bool"),
}


@pytest.mark.parametrize(("changes", "match"), CHECK.values(), ids=CHECK.keys())
def test_check_embedding_rejects_bad_arguments(changes, match):
    args = {"kernel": rbf(), "measure": BOX}
    args.update(changes)
    with pytest.raises(InputDataError, match=match):
        bq.testing.check_embedding(args.pop("kernel"), args.pop("measure"), **args)


EMBEDDING_FUNCTIONS = {
    "kernel-mean-x-nan": (
        lambda: bq.embeddings.kernel_mean(rbf(), BOX, with_nan(torch.zeros(3, 2, dtype=F64))),
        InputDataError,
        "`x` must be finite",
    ),
    "kernel-mean-x-one-dimensional": (
        lambda: bq.embeddings.kernel_mean(rbf(), BOX, torch.zeros(2, dtype=F64)),
        InputDataError,
        "`x` of shape `... x M x 2`",
    ),
    "kernel-mean-x-integer": (
        lambda: bq.embeddings.kernel_mean(rbf(), BOX, torch.zeros(3, 2, dtype=torch.long)),
        InputDataError,
        "`x` to be floating point",
    ),
    "kernel-mean-measure-a-string": (
        lambda: bq.embeddings.kernel_mean(rbf(), "box", X),
        UnsupportedError,
        "`measure` to be a bq Measure",
    ),
    "initial-variance-kernel-a-string": (
        lambda: bq.embeddings.initial_variance("rbf", BOX),
        UnsupportedError,
        "`kernel` to be a gpytorch Kernel",
    ),
    "initial-variance-pair-without-embedding": (
        lambda: bq.embeddings.initial_variance(gpytorch.kernels.MaternKernel(), BOX),
        UnsupportedError,
        "kernel MaternKernel under measure UniformMeasure",
    ),
    "check-kernel-a-string": (
        lambda: bq.testing.check_embedding("rbf", BOX),
        UnsupportedError,
        "`kernel` to be a gpytorch Kernel",
    ),
    "check-measure-a-string": (
        lambda: bq.testing.check_embedding(rbf(), "box"),
        UnsupportedError,
        "`measure` to be a bq Measure",
    ),
    "check-not-a-generator": (
        lambda: bq.testing.check_embedding(rbf(), BOX, generator=3),
        UnsupportedError,
        "`generator` to be a torch.Generator",
    ),
    "check-pair-without-embedding": (
        lambda: bq.testing.check_embedding(gpytorch.kernels.MaternKernel(), BOX),
        UnsupportedError,
        "kernel MaternKernel under measure UniformMeasure",
    ),
}


@pytest.mark.parametrize(
    ("call", "error", "match"), EMBEDDING_FUNCTIONS.values(), ids=EMBEDDING_FUNCTIONS.keys()
)
def test_embedding_functions_reject_bad_input(call, error, match):
    with pytest.raises(error, match=match):
        call()


def test_the_catalogue_is_as_large_as_promised():
    total = (
        len(INTEGRATE)
        + len(MEASURES)
        + len(POSTERIOR)
        + len(DESIGN)
        + len(UNSUPPORTED_DESIGN)
        + len(CHECK)
        + len(NOT_A_GENERATOR)
        + len(EMBEDDING_FUNCTIONS)
        + len(WSABI)
        + len(WSABI_ADAPTIVE)
    )
    assert len(INTEGRATE) >= 35 and total >= 100


MARGINAL = {
    "marginal-y-short": ({"y": Y[:4]}, "`y` of shape `5`"),
    "marginal-y-two-dims": ({"y": torch.zeros(5, 2, dtype=F64)}, "`y` of shape `5`"),
    "marginal-y-nan": ({"y": with_nan(Y)}, "`y` must be finite"),
    "marginal-x-nan": ({"x": with_nan(X)}, "`x` must be finite"),
    "marginal-x-wrong-dim": ({"x": X[:, :1]}, "`x` of shape `M x 2`"),
    "marginal-x-batch": ({"x": XB, "y": YB}, "no batch dimensions"),
    "marginal-too-few-points": ({"x": X[:3], "y": Y[:3]}, "at least 4 points"),
    "marginal-too-few-points-zero-mean": (
        {"x": X[:2], "y": Y[:2], "constant_mean": False},
        "at least 3 points",
    ),
    "marginal-constant-mean-not-bool": ({"constant_mean": 1}, "`constant_mean` to be a bool"),
    "marginal-num-samples-odd": ({"num_samples": 7}, "even `num_samples`"),
    "marginal-num-samples-zero": ({"num_samples": 0}, "`num_samples` >= 2"),
    "marginal-num-samples-fraction": ({"num_samples": 2.5}, "`num_samples` to be an integer"),
    "marginal-num-samples-bool": ({"num_samples": True}, "`num_samples` to be an integer"),
    "marginal-range-not-pair": ({"lengthscale_range": (1.0,)}, "`lengthscale_range` as a pair"),
    "marginal-range-number": ({"lengthscale_range": 1.0}, "`lengthscale_range` as a pair"),
    "marginal-range-zero": ({"lengthscale_range": (0.0, 1.0)}, r"`lengthscale_range\[0\]` > 0"),
    "marginal-range-reversed": ({"lengthscale_range": (2.0, 1.0)}, r"`lengthscale_range\[1\]` >"),
    "marginal-range-nan": ({"lengthscale_range": (0.1, NAN)}, r"`lengthscale_range\[1\]`"),
    "marginal-range-string": ({"lengthscale_range": ("a", 1.0)}, r"`lengthscale_range\[0\]`"),
    "marginal-nugget-negative": ({"nugget": -1e-8}, "`nugget` >= 0"),
    "marginal-nugget-inf": ({"nugget": INF}, "`nugget` to be finite"),
    "marginal-measure-not-a-measure": ({"measure": "box"}, "`measure` to be a bq Measure"),
    "marginal-lengthscales-vs-dim": (
        {"kernel": CountingRBF(ard_num_dims=3).double()},
        "3 lengthscales but the measure lives on R.2",
    ),
}


@pytest.mark.parametrize(("changes", "match"), MARGINAL.values(), ids=MARGINAL.keys())
def test_integrate_marginal_rejects_bad_input_before_any_work(changes, match):
    args = {"kernel": counting_kernel(), "measure": BOX, "x": X, "y": Y}
    options = {k: v for k, v in changes.items() if k not in args}
    args.update({k: v for k, v in changes.items() if k in args})
    CountingRBF.calls = 0
    with pytest.raises(InputDataError, match=match):
        bq.integrate_marginal(args["kernel"], args["measure"], args["x"], args["y"], **options)
    assert CountingRBF.calls == 0


class CountingPeriodic(gpytorch.kernels.PeriodicKernel):
    """A periodic kernel (no embedding under any measure) that counts its evaluations."""

    calls = 0

    def forward(self, x1, x2, diag=False, **params):
        CountingPeriodic.calls += 1
        return super().forward(x1, x2, diag=diag, **params)


def assert_unchanged(kernel, before):
    after = kernel.state_dict()
    assert after.keys() == before.keys()
    assert all(torch.equal(after[name], value) for name, value in before.items())


# (changes to integrate_fitted(kernel=counting_kernel(), measure=GAUSS, x=X, y=Y), error,
# pattern): what bq.integrate checks of the kernel and the pair, checked before the fit
FITTED = {
    "fitted-pair-without-embedding": (
        {"kernel": CountingPeriodic()},
        UnsupportedError,
        "kernel CountingPeriodic under measure GaussianMeasure",
    ),
    "fitted-pair-inside-a-scale-kernel": (
        {"kernel": gpytorch.kernels.ScaleKernel(CountingPeriodic())},
        UnsupportedError,
        "kernel CountingPeriodic under measure GaussianMeasure",
    ),
    "fitted-lengthscales-do-not-match-measure": (
        {"kernel": CountingRBF(ard_num_dims=3)},
        InputDataError,
        r"CountingRBF has 3 lengthscales but the measure lives on R\^2; set ard_num_dims=2",
    ),
    "fitted-inner-lengthscales-do-not-match-measure": (
        {"kernel": gpytorch.kernels.ScaleKernel(CountingRBF(ard_num_dims=3))},
        InputDataError,
        r"CountingRBF has 3 lengthscales but the measure lives on R\^2",
    ),
    "fitted-one-ard-lengthscale-on-two-coordinates": (
        {"kernel": CountingRBF(ard_num_dims=1)},
        InputDataError,
        r"CountingRBF has 1 lengthscale but the measure lives on R\^2; set ard_num_dims=2",
    ),
    "fitted-kernel-batched": (
        {"kernel": counting_kernel(batch_shape=torch.Size([3]))},
        InputDataError,
        r"`kernel` without batch dimensions.*\(3,\)",
    ),
}


@pytest.mark.parametrize(("changes", "error", "match"), FITTED.values(), ids=FITTED.keys())
def test_integrate_fitted_rejects_bad_input_before_any_fit(changes, error, match, no_fit):
    args = {"kernel": counting_kernel(), "measure": GAUSS, "x": X, "y": Y} | changes
    before = kernel_state(args["kernel"])
    CountingRBF.calls = CountingPeriodic.calls = 0
    with pytest.raises(error, match=match):
        bq.integrate_fitted(args["kernel"], args["measure"], args["x"], args["y"])
    assert CountingRBF.calls == 0 and CountingPeriodic.calls == 0
    assert_unchanged(args["kernel"], before)


# (changes to fit_hyperparameters(kernel=counting_kernel(), x=X, y=Y), pattern)
FIT = {
    "fit-lengthscales-do-not-match-x": (
        {"kernel": CountingRBF(ard_num_dims=3)},
        "CountingRBF has 3 lengthscales but `x` has 2 coordinates; set ard_num_dims=2",
    ),
    "fit-inner-lengthscales-do-not-match-x": (
        {"kernel": gpytorch.kernels.ScaleKernel(CountingRBF(ard_num_dims=3))},
        "CountingRBF has 3 lengthscales but `x` has 2 coordinates",
    ),
    "fit-part-lengthscales-do-not-match-its-active-dims": (
        {"kernel": gpytorch.kernels.AdditiveKernel(CountingRBF(ard_num_dims=2, active_dims=[1]))},
        r"CountingRBF has 2 lengthscales but its active_dims \[1\] give it 1 coordinate;",
    ),
    "fit-active-dims-out-of-range": (
        {"kernel": CountingRBF(active_dims=[0, 2])},
        r"`active_dims` of CountingRBF to be coordinates in \[0, 2\).*got \[0, 2\]",
    ),
    "fit-kernel-batched": (
        {"kernel": counting_kernel(batch_shape=torch.Size([3]))},
        r"`kernel` without batch dimensions.*\(3,\)",
    ),
}


@pytest.mark.parametrize(("changes", "match"), FIT.values(), ids=FIT.keys())
def test_fit_hyperparameters_rejects_bad_input_before_any_fit(changes, match, no_fit):
    args = {"kernel": counting_kernel(), "x": X, "y": Y} | changes
    before = kernel_state(args["kernel"])
    CountingRBF.calls = 0
    with pytest.raises(InputDataError, match=match):
        bq.fit_hyperparameters(args["kernel"], args["x"], args["y"])
    assert CountingRBF.calls == 0
    assert_unchanged(args["kernel"], before)


# (a call of the ALD sparsification with a threshold outside [0, 1), pattern)
ALD_THRESHOLD = {
    "ald-threshold-one": (
        lambda: bq.ald_dictionary(counting_kernel(), X, 1.0),
        r"`threshold` in \[0, 1\).*got 1.0",
    ),
    "ald-threshold-above-one": (
        lambda: bq.ald_dictionary(counting_kernel(), X, 1.5),
        r"`threshold` in \[0, 1\).*got 1.5",
    ),
    "inducing-points-threshold-one": (
        lambda: bq.inducing_points(counting_kernel(), X, 3, method="ald", threshold=1.0),
        r"`threshold` in \[0, 1\).*got 1.0",
    ),
}


@pytest.mark.parametrize(("call", "match"), ALD_THRESHOLD.values(), ids=ALD_THRESHOLD.keys())
def test_ald_rejects_a_threshold_of_one_or_more_before_any_kernel_evaluation(call, match):
    CountingRBF.calls = 0
    with pytest.raises(InputDataError, match=match):
        call()
    assert CountingRBF.calls == 0
