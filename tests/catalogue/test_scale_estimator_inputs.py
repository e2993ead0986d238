"""Bad inputs to the scaled-up estimators: each raises a ``bq.exceptions`` error naming the
argument, before any fit, solve or dictionary.

Covers ``Model1``/``Model2(sparsify=)``, ``Model2(bias=)``, ``bq.pg.damped_empirical_fisher``,
structured Fisher operators (diagonal, low-rank plus diagonal) given to the estimators, and the
``bias`` of ``bq.kernels.FisherKernel`` / ``QuadraticFisherKernel``.
"""

from __future__ import annotations

import math
import re

import pytest
import torch
from linear_operator.operators import (
    DiagLinearOperator,
    LowRankRootAddedDiagLinearOperator,
    LowRankRootLinearOperator,
)

from bq.exceptions import InputDataError
from bq.kernels import FisherKernel, QuadraticFisherKernel
from bq.pg import Model1, Model2, MonteCarlo, damped_empirical_fisher

F64 = torch.float64
NAN, INF = math.nan, math.inf
U = torch.randn(6, 2, dtype=F64, generator=torch.Generator().manual_seed(1))
R = torch.randn(6, dtype=F64, generator=torch.Generator().manual_seed(2))
EYE = torch.eye(2, dtype=F64)


def diag(*values) -> DiagLinearOperator:
    return DiagLinearOperator(torch.tensor(values, dtype=F64))


def lowrank(root_scale: float, damping: float) -> LowRankRootAddedDiagLinearOperator:
    root = root_scale * torch.ones(2, 1, dtype=F64)
    return LowRankRootAddedDiagLinearOperator(
        LowRankRootLinearOperator(root), DiagLinearOperator(torch.full((2,), damping, dtype=F64))
    )


# (id, call, argument named in the message)
CASES = [
    # sparsify
    ("model1-sparsify-negative", lambda: Model1(EYE, sparsify=-1e-3), "sparsify"),
    ("model2-sparsify-negative", lambda: Model2(EYE, sparsify=-1.0), "sparsify"),
    ("model1-sparsify-nan", lambda: Model1(EYE, sparsify=NAN), "sparsify"),
    ("model2-sparsify-inf", lambda: Model2(EYE, sparsify=INF), "sparsify"),
    ("model1-sparsify-a-string", lambda: Model1(EYE, sparsify="1e-3"), "sparsify"),
    ("model2-sparsify-a-string", lambda: Model2(EYE, sparsify="1e-3"), "sparsify"),
    ("model1-sparsify-bool", lambda: Model1(EYE, sparsify=True), "sparsify"),
    ("model2-sparsify-bool", lambda: Model2(EYE, sparsify=False), "sparsify"),
    ("model2-sparsify-a-vector", lambda: Model2(EYE, sparsify=torch.ones(2)), "sparsify"),
    # bias
    ("model2-bias-negative", lambda: Model2(EYE, bias=-1.0), "bias"),
    ("model2-bias-nan", lambda: Model2(EYE, bias=NAN), "bias"),
    ("model2-bias-inf", lambda: Model2(EYE, bias=INF), "bias"),
    ("model2-bias-bool", lambda: Model2(EYE, bias=True), "bias"),
    ("model2-bias-a-string", lambda: Model2(EYE, bias="1"), "bias"),
    ("model2-bias-a-list", lambda: Model2(EYE, bias=[1.0]), "bias"),  # (None is valid: c = n)
    ("model2-bias-a-vector", lambda: Model2(EYE, bias=torch.ones(2)), "bias"),
    ("fisher-kernel-bias-negative", lambda: FisherKernel(EYE, bias=-1), "bias"),
    ("fisher-kernel-bias-nan", lambda: FisherKernel(EYE, bias=NAN), "bias"),
    ("fisher-kernel-bias-bool", lambda: FisherKernel(EYE, bias=True), "bias"),
    ("quadratic-fisher-kernel-bias", lambda: QuadraticFisherKernel(EYE, bias=1.0), "bias"),
    ("quadratic-fisher-kernel-bias-zero", lambda: QuadraticFisherKernel(EYE, bias=0.0), "bias"),
    # damped_empirical_fisher
    ("damping-zero", lambda: damped_empirical_fisher(U, 0.0), "damping"),
    ("damping-negative", lambda: damped_empirical_fisher(U, -0.1), "damping"),
    ("damping-nan", lambda: damped_empirical_fisher(U, NAN), "damping"),
    ("damping-inf", lambda: damped_empirical_fisher(U, INF), "damping"),
    ("damping-bool", lambda: damped_empirical_fisher(U, True), "damping"),
    ("damping-a-string", lambda: damped_empirical_fisher(U, "0.1"), "damping"),
    ("damping-none", lambda: damped_empirical_fisher(U, None), "damping"),
    (
        "damped-scores-nan",
        lambda: damped_empirical_fisher(U.index_fill(0, torch.tensor([0]), NAN), 0.1),
        "scores",
    ),
    (
        "damped-scores-inf",
        lambda: damped_empirical_fisher(U.index_fill(1, torch.tensor([1]), INF), 0.1),
        "scores",
    ),
    (
        "damped-scores-vector",
        lambda: damped_empirical_fisher(torch.ones(4, dtype=F64), 0.1),
        "scores",
    ),
    (
        "damped-scores-empty",
        lambda: damped_empirical_fisher(torch.ones(0, 2, dtype=F64), 0.1),
        "scores",
    ),
    (
        "damped-scores-no-parameters",
        lambda: damped_empirical_fisher(torch.ones(3, 0, dtype=F64), 0.1),
        "scores",
    ),
    ("damped-scores-a-string", lambda: damped_empirical_fisher("scores", 0.1), "scores"),
    ("damped-scores-bool", lambda: damped_empirical_fisher(U > 0, 0.1), "scores"),
    # structured Fisher operators
    ("diag-zero-entry", lambda: Model2(diag(1.0, 0.0)), "fisher"),
    ("diag-negative-entry", lambda: Model1(diag(-1.0, 1.0)), "fisher"),
    ("diag-nan-entry", lambda: Model2(diag(1.0, NAN)), "fisher"),
    ("diag-inf-entry", lambda: MonteCarlo(diag(INF, 1.0)), "fisher"),
    ("diag-singular-to-working-precision", lambda: Model2(diag(1.0, 1e-18)), "fisher"),
    ("lowrank-zero-diagonal", lambda: Model1(lowrank(1.0, 0.0)), "fisher"),
    ("lowrank-negative-diagonal", lambda: Model2(lowrank(1.0, -0.5)), "fisher"),
    ("lowrank-damping-too-small", lambda: Model2(lowrank(1e8, 1e-8)), "fisher"),
    (
        "damped-empirical-damping-too-small",
        lambda: Model2(damped_empirical_fisher(1e8 * U, 1e-8)),
        "fisher",
    ),
    ("diag-wrong-size", lambda: Model2(diag(1.0, 2.0, 3.0)).estimate(U, R), "fisher"),
    ("diag-wrong-size-model1", lambda: Model1(diag(1.0, 2.0, 3.0)).estimate(U, R), "fisher"),
    (
        "lowrank-wrong-size",
        lambda: Model1(damped_empirical_fisher(torch.ones(4, 3, dtype=F64), 0.1)).estimate(U, R),
        "fisher",
    ),
    ("mc-diag-wrong-size", lambda: MonteCarlo(diag(1.0, 2.0, 3.0)).estimate(U, R), "fisher"),
    (
        "estimate-diag-wrong-size",
        lambda: Model2(sparsify=1e-6).estimate(U, R, fisher=diag(1.0, 2.0, 3.0)),
        "fisher",
    ),
    (
        "estimate-diag-batch-mismatch",
        lambda: Model2(DiagLinearOperator(torch.ones(3, 2, dtype=F64))).estimate(
            U.expand(4, 6, 2), R.expand(4, 6)
        ),
        "fisher",
    ),
    (
        "estimate-sparse-diag-nan",
        lambda: Model1(sparsify=1e-6).estimate(U, R, fisher=diag(1.0, NAN)),
        "fisher",
    ),
]


def _ids(cases):
    return [c[0] for c in cases]


@pytest.mark.parametrize(("case", "call", "argument"), CASES, ids=_ids(CASES))
def test_scale_estimator_inputs(case, call, argument, no_work):
    with pytest.raises(InputDataError, match=re.escape(f"`{argument}`")):
        call()


def test_the_catalogue_is_as_large_as_promised():
    assert len(CASES) >= 45
