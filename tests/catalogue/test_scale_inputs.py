"""Bad inputs to the sparsification and low-rank API: each raises a ``bq.exceptions`` error
naming the argument, before any kernel evaluation.

Covers ``bq.ald_dictionary``, ``bq.inducing_points``, ``bq.kernels.NystromKernel`` (its
construction and ``features``) and the Nystrom embedding under a measure its base kernel has no
embedding for.
"""

from __future__ import annotations

import math

import gpytorch
import numpy as np
import pytest
import torch

import bq
from bq.exceptions import InputDataError, UnsupportedError
from bq.kernels import NystromKernel
from bq.measures import GaussianMeasure, ScoreGradientMeasure

F64 = torch.float64
NAN, INF = math.nan, math.inf
X = torch.randn(6, 2, dtype=F64, generator=torch.Generator().manual_seed(0))
FISHER = torch.eye(2, dtype=F64)


class CountingRBF(gpytorch.kernels.RBFKernel):
    """An RBF kernel that counts its evaluations."""

    calls = 0

    def forward(self, x1, x2, diag=False, **params):
        CountingRBF.calls += 1
        return super().forward(x1, x2, diag=diag, **params)


def counting():
    return CountingRBF().double().requires_grad_(False)


def with_value(t, value, index=1):
    t = t.clone()
    t.view(-1)[index] = value
    return t


# (keyword changes to ald_dictionary(kernel=counting(), x=X, threshold=1e-3), error, pattern)
ALD = {
    "kernel-a-string": ({"kernel": "rbf"}, InputDataError, "`kernel` to be a gpytorch Kernel"),
    "kernel-none": ({"kernel": None}, InputDataError, "`kernel` to be a gpytorch Kernel"),
    "kernel-a-class": (
        {"kernel": gpytorch.kernels.RBFKernel},
        InputDataError,
        "`kernel` to be a gpytorch Kernel",
    ),
    "kernel-a-function": ({"kernel": lambda a, b: a @ b.T}, InputDataError, "`kernel`"),
    "kernel-batched": (
        {"kernel": CountingRBF(batch_shape=torch.Size([3])).double()},
        InputDataError,
        r"`kernel` without batch dimensions.*\(3,\)",
    ),
    "x-nan": ({"x": with_value(X, NAN)}, InputDataError, "`x` must be finite.*NaN"),
    "x-inf": ({"x": with_value(X, INF)}, InputDataError, "`x` must be finite.*infinite"),
    "x-batched": (
        {"x": torch.zeros(3, 6, 2, dtype=F64)},
        InputDataError,
        r"`x` of shape `M x D`.*loop.*\(3, 6, 2\)",
    ),
    "x-scalar": ({"x": torch.tensor(1.0, dtype=F64)}, InputDataError, "`x` of shape `M x D`"),
    "x-empty": ({"x": torch.zeros(0, 2, dtype=F64)}, InputDataError, "`x` is an empty sample"),
    "x-bool": ({"x": torch.ones(6, 2, dtype=torch.bool)}, InputDataError, "`x` to be a real"),
    "x-complex": ({"x": torch.ones(6, 2, dtype=torch.complex128)}, InputDataError, "`x`"),
    "x-numpy-complex": ({"x": np.ones((6, 2), dtype=complex)}, InputDataError, "`x`"),
    "x-a-string": ({"x": "points"}, InputDataError, "`x`"),
    "threshold-negative": ({"threshold": -1e-3}, InputDataError, "`threshold` >= 0"),
    "threshold-nan": ({"threshold": NAN}, InputDataError, "`threshold` to be finite"),
    "threshold-inf": ({"threshold": INF}, InputDataError, "`threshold` to be finite"),
    "threshold-a-string": ({"threshold": "small"}, InputDataError, "`threshold` to be a real"),
    "threshold-a-bool": ({"threshold": True}, InputDataError, "`threshold` to be a real"),
    "threshold-a-vector": (
        {"threshold": torch.tensor([1e-3, 1e-2])},
        InputDataError,
        "`threshold` to be a real",
    ),
    "threshold-none": ({"threshold": None}, InputDataError, "`threshold` to be a real"),
    "max-size-zero": ({"max_size": 0}, InputDataError, "`max_size` >= 1"),
    "max-size-fractional": ({"max_size": 2.5}, InputDataError, "`max_size` to be an integer"),
    "max-size-a-bool": ({"max_size": True}, InputDataError, "`max_size` to be an integer"),
    "max-size-negative": ({"max_size": -2}, InputDataError, "`max_size` >= 1"),
    "max-size-a-string": ({"max_size": "10"}, InputDataError, "`max_size` to be an integer"),
}


@pytest.mark.parametrize(("changes", "error", "match"), ALD.values(), ids=ALD.keys())
def test_ald_dictionary_rejects_bad_input_before_any_work(changes, error, match):
    args = {"kernel": counting(), "x": X, "threshold": 1e-3} | changes
    CountingRBF.calls = 0
    with pytest.raises(error, match=match):
        bq.ald_dictionary(args.pop("kernel"), args.pop("x"), args.pop("threshold"), **args)
    assert CountingRBF.calls == 0


# (keyword changes to inducing_points(kernel=counting(), x=X, num=3), error, pattern)
INDUCING = {
    "method-unknown": ({"method": "greedy"}, InputDataError, "`method` to be one of"),
    "method-not-a-string": ({"method": 1}, InputDataError, "`method` to be one of"),
    "ald-without-a-kernel": (
        {"kernel": None, "method": "ald"},
        InputDataError,
        "`kernel` to be a gpytorch Kernel",
    ),
    "kernel-a-string": ({"kernel": "rbf"}, InputDataError, "`kernel` to be a gpytorch Kernel"),
    "x-nan": ({"x": with_value(X, NAN)}, InputDataError, "`x` must be finite"),
    "x-batched": ({"x": torch.zeros(2, 6, 2, dtype=F64)}, InputDataError, "`x` of shape `M x D`"),
    "x-empty": ({"x": torch.zeros(0, 2, dtype=F64)}, InputDataError, "`x` is an empty sample"),
    "num-zero": ({"num": 0}, InputDataError, "`num` >= 1"),
    "num-too-large": ({"num": 7}, InputDataError, r"`num` <= the number of points in `x` \(6\)"),
    "num-fractional": ({"num": 2.5}, InputDataError, "`num` to be an integer"),
    "num-a-string": ({"num": "3"}, InputDataError, "`num` to be an integer"),
    "threshold-with-kmeans": (
        {"threshold": 1e-3},
        InputDataError,
        "`threshold` is only used by method 'ald'",
    ),
    "threshold-negative": (
        {"threshold": -1.0, "method": "ald"},
        InputDataError,
        "`threshold` >= 0",
    ),
    "iterations-negative": ({"iterations": -1}, InputDataError, "`iterations` >= 0"),
    "iterations-fractional": ({"iterations": 1.5}, InputDataError, "`iterations` to be an int"),
    "generator-an-int": (
        {"generator": 3},
        UnsupportedError,
        "`generator` to be a torch.Generator",
    ),
}


@pytest.mark.parametrize(("changes", "error", "match"), INDUCING.values(), ids=INDUCING.keys())
def test_inducing_points_rejects_bad_input_before_any_work(changes, error, match):
    args = {"kernel": counting(), "x": X, "num": 3} | changes
    CountingRBF.calls = 0
    with pytest.raises(error, match=match):
        bq.inducing_points(args.pop("kernel"), args.pop("x"), args.pop("num"), **args)
    assert CountingRBF.calls == 0


NYSTROM = {
    "base-a-string": (
        lambda: NystromKernel("rbf", X),
        InputDataError,
        "`base_kernel` to be a gpytorch Kernel",
    ),
    "base-a-class": (
        lambda: NystromKernel(gpytorch.kernels.RBFKernel, X),
        InputDataError,
        "`base_kernel` to be a gpytorch Kernel",
    ),
    "inducing-nan": (
        lambda: NystromKernel(counting(), with_value(X, NAN)),
        InputDataError,
        "`inducing_points` must be finite",
    ),
    "inducing-inf": (
        lambda: NystromKernel(counting(), with_value(X, INF)),
        InputDataError,
        "`inducing_points` must be finite",
    ),
    "inducing-empty": (
        lambda: NystromKernel(counting(), torch.zeros(0, 2, dtype=F64)),
        InputDataError,
        "`inducing_points` of shape `batch x m x D` with m >= 1",
    ),
    "inducing-scalar": (
        lambda: NystromKernel(counting(), torch.tensor(1.0)),
        InputDataError,
        "`inducing_points` of shape",
    ),
    "inducing-bool": (
        lambda: NystromKernel(counting(), torch.ones(3, 2, dtype=torch.bool)),
        InputDataError,
        "`inducing_points` to be a real",
    ),
    "inducing-a-string": (
        lambda: NystromKernel(counting(), "grid"),
        InputDataError,
        "`inducing_points`",
    ),
    "features-wrong-dimension": (
        lambda: NystromKernel(counting(), X).features(torch.zeros(4, 3, dtype=F64)),
        InputDataError,
        r"`x` of shape `... x M x 2`",
    ),
    "embedding-base-without-one": (
        lambda: bq.embeddings.kernel_mean(
            NystromKernel(gpytorch.kernels.MaternKernel().double(), X),
            GaussianMeasure(torch.zeros(2, dtype=F64), 1.0),
            X,
        ),
        UnsupportedError,
        "NystromKernel.*MaternKernel.*GaussianMeasure",
    ),
    "integrate-base-unsupported-pair": (
        lambda: bq.integrate(
            NystromKernel(bq.kernels.QuadraticFisherKernel(FISHER), X),
            ScoreGradientMeasure(FISHER),
            X,
            X[:, 0],
        ),
        UnsupportedError,
        "NystromKernel.*QuadraticFisherKernel.*ScoreGradientMeasure",
    ),
    "integrate-inducing-points-of-another-dimension": (
        lambda: bq.integrate(
            NystromKernel(counting(), torch.zeros(4, 3, dtype=F64)),
            GaussianMeasure(torch.zeros(2, dtype=F64), 1.0),
            X,
            X[:, 0],
        ),
        InputDataError,
        r"`inducing_points` of shape `m x 2`.*\(4, 3\)",
    ),
    "integrate-inducing-point-kernel": (
        lambda: bq.integrate(
            gpytorch.kernels.InducingPointKernel(
                gpytorch.kernels.RBFKernel(), X.float(), gpytorch.likelihoods.GaussianLikelihood()
            ),
            GaussianMeasure(torch.zeros(2, dtype=F64), 1.0),
            X,
            X[:, 0],
        ),
        UnsupportedError,
        "InducingPointKernel.*NystromKernel",
    ),
}


@pytest.mark.parametrize(("call", "error", "match"), NYSTROM.values(), ids=NYSTROM.keys())
def test_nystrom_rejects_bad_input_before_any_work(call, error, match):
    CountingRBF.calls = 0
    with pytest.raises(error, match=match):
        call()
    assert CountingRBF.calls == 0


def test_the_catalogue_is_as_large_as_promised():
    assert len(ALD) >= 25 and len(INDUCING) >= 15 and len(NYSTROM) >= 12
