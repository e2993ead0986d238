"""The structured SPD metric (``bq._metric``): every kind against its dense matrix, and its checks.

Kinds: a dense tensor, ``DiagLinearOperator``, ``ConstantDiagLinearOperator``,
``LowRankRootAddedDiagLinearOperator``, ``KroneckerProductLinearOperator`` of two dense SPD
factors, and operators of other types (made dense once).
"""

from __future__ import annotations

import math
import re

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from linear_operator.operators import (
    AddedDiagLinearOperator,
    ConstantDiagLinearOperator,
    DenseLinearOperator,
    DiagLinearOperator,
    KroneckerProductLinearOperator,
    LinearOperator,
    LowRankRootAddedDiagLinearOperator,
    LowRankRootLinearOperator,
)

import bq
from bq._metric import Metric, as_metric
from bq.exceptions import InputDataError

F64 = torch.float64
NAN, INF = math.nan, math.inf
N = 6  # 2 x 3 for the Kronecker kind
KINDS = ["dense", "diag", "constant-diag", "lowrank", "kron", "dense-operator", "added-diag"]
#: what each kind becomes inside the metric
STORED = {
    "dense": "dense",
    "diag": "diag",
    "constant-diag": "diag",
    "lowrank": "lowrank",
    "kron": "kron",
    "dense-operator": "dense",
    "added-diag": "dense",
}


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def spd(n: int, *batch: int, seed: int = 0) -> torch.Tensor:
    a = torch.randn(*batch, n, n, dtype=F64, generator=_gen(seed))
    return a @ a.mT / n + torch.eye(n, dtype=F64)


def positive(*shape: int, seed: int = 0) -> torch.Tensor:
    return 0.5 + torch.rand(*shape, dtype=F64, generator=_gen(seed))


def build(kind: str, batch: tuple[int, ...] = (), seed: int = 0):
    """``(operator, dense matrix)`` of one kind, ``batch x N x N``."""
    if kind == "dense":
        g = spd(N, *batch, seed=seed)
        return g, g
    if kind == "diag":
        d = positive(*batch, N, seed=seed)
        return DiagLinearOperator(d), torch.diag_embed(d)
    if kind == "constant-diag":
        c = positive(*batch, 1, seed=seed)
        op = ConstantDiagLinearOperator(c, diag_shape=N)
        return op, c.unsqueeze(-1) * torch.eye(N, dtype=F64)
    if kind == "lowrank":
        v = torch.randn(*batch, N, 3, dtype=F64, generator=_gen(seed))
        d = positive(*batch, N, seed=seed + 1)
        op = LowRankRootAddedDiagLinearOperator(LowRankRootLinearOperator(v), DiagLinearOperator(d))
        return op, v @ v.mT + torch.diag_embed(d)
    if kind == "kron":
        a, b = spd(2, *batch, seed=seed), spd(3, *batch, seed=seed + 1)
        op = KroneckerProductLinearOperator(DenseLinearOperator(a), DenseLinearOperator(b))
        dense = (a[..., :, None, :, None] * b[..., None, :, None, :]).reshape(*batch, N, N)
        return op, dense
    if kind == "dense-operator":
        g = spd(N, *batch, seed=seed)
        return DenseLinearOperator(g), g
    if kind == "added-diag":
        s, d = spd(N, *batch, seed=seed), positive(*batch, N, seed=seed + 1)
        op = AddedDiagLinearOperator(DenseLinearOperator(s), DiagLinearOperator(d))
        return op, s + torch.diag_embed(d)
    raise AssertionError(kind)


def scores(m: int, *batch: int, n: int = N, seed: int = 10) -> torch.Tensor:
    return torch.randn(*batch, m, n, dtype=F64, generator=_gen(seed))


def assert_close(actual, expected, rtol=1e-12):
    """Entrywise to ``rtol`` of the reference's largest magnitude."""
    actual = actual.to_dense() if isinstance(actual, LinearOperator) else actual
    assert actual.shape == expected.shape, (actual.shape, expected.shape)
    scale = expected.abs().max().clamp_min(1e-300)
    err = (actual - expected).abs().max()
    assert err <= rtol * scale, f"error {err.item():.3g} against scale {scale.item():.3g}"


# metric batch x rhs batch -> broadcast batch
BATCHES = [((), ()), ((), (3,)), ((2, 1), ()), ((2, 1), (3,)), ((3,), (3,))]


@pytest.mark.parametrize("kind", KINDS)
def test_kind_is_recognised_and_reads_back_what_was_given(kind):
    op, dense = build(kind)
    metric = as_metric(op)
    assert metric.kind == STORED[kind]
    assert metric.n == N and metric.shape == dense.shape
    assert_close(metric.to_dense(), dense)
    if STORED[kind] != "dense" or kind == "dense":
        assert metric.operator is op  # structured operators are kept as given


@pytest.mark.parametrize(("metric_batch", "rhs_batch"), BATCHES)
@pytest.mark.parametrize("kind", KINDS)
def test_operations_equal_the_dense_matrix(kind, metric_batch, rhs_batch):
    op, g = build(kind, metric_batch)
    metric = as_metric(op)
    assert metric.batch_shape == g.shape[:-2]
    u1, u2 = scores(5, *rhs_batch), scores(4, *rhs_batch, seed=11)
    rhs = torch.randn(*rhs_batch, N, 3, dtype=F64, generator=_gen(12))
    g_inv = torch.linalg.inv(g)
    assert_close(metric.solve(rhs), torch.linalg.solve(g, rhs))
    assert_close(metric.matmul(rhs), g @ rhs)
    assert_close(metric.gram(u1, u2), u1 @ g_inv @ u2.mT)
    assert_close(metric.gram(u1), u1 @ g_inv @ u1.mT)
    assert_close(metric.inv_quad(u1), (u1 @ g_inv * u1).sum(-1))
    w = metric.whiten(u1)
    assert w.shape[-2:] == u1.shape[-2:]
    assert_close(w @ w.mT, u1 @ g_inv @ u1.mT)
    inverse = metric.inverse_operator()
    assert isinstance(inverse, LinearOperator)
    assert_close(inverse.to_dense(), g_inv.expand_as(inverse.to_dense()))
    assert_close(metric.logdet(), torch.logdet(g))
    assert_close(metric.diagonal(), g.diagonal(dim1=-2, dim2=-1))
    assert_close(metric.to_dense(), g)


@pytest.mark.parametrize("kind", KINDS)
def test_inverse_operator_keeps_the_structure(kind):
    inverse = as_metric(build(kind)[0]).inverse_operator()
    expected = {
        "diag": DiagLinearOperator,
        "kron": KroneckerProductLinearOperator,
        "dense": DenseLinearOperator,
    }.get(STORED[kind])
    if expected is not None:
        assert isinstance(inverse, expected)
    else:  # Woodbury: a diagonal minus a low-rank root, never n x n
        assert not isinstance(inverse, DenseLinearOperator)


@pytest.mark.parametrize("metric_batch", [(), (2, 1)])
@pytest.mark.parametrize("kind", KINDS)
def test_sample_noise_has_the_metric_as_covariance(kind, metric_batch):
    op, g = build(kind, metric_batch)
    metric = as_metric(op)
    draws = 20000
    shape = torch.Size([draws, *metric.batch_shape])
    x = metric.sample_noise(shape, _gen(5))
    assert x.shape == (*shape, N) and x.dtype == F64
    assert torch.equal(x, metric.sample_noise(shape, _gen(5)))  # same seed, same draws
    cov = torch.einsum("s...i,s...j->...ij", x, x) / draws  # the mean is known: zero
    var = g.diagonal(dim1=-2, dim2=-1)
    # standard error of a second moment of N(0, G): sqrt((G_ii G_jj + G_ij^2) / draws)
    se = ((var.unsqueeze(-1) * var.unsqueeze(-2) + g.square()) / draws).sqrt()
    assert ((cov - g).abs() <= 5 * se).all(), ((cov - g).abs() / se).max()
    assert (x.mean(0).abs() <= 5 * (var / draws).sqrt()).all()


@pytest.mark.parametrize("kind", KINDS)
def test_scaled(kind):
    op, g = build(kind, (2, 1))
    metric = as_metric(op)
    factor = torch.tensor([[0.5], [3.0]], dtype=F64)
    scaled = metric.scaled(factor)
    assert scaled.kind == metric.kind
    assert_close(scaled.to_dense(), factor[..., None, None] * g)
    u = scores(4)
    assert_close(scaled.gram(u), u @ torch.linalg.inv(factor[..., None, None] * g) @ u.mT)
    # a batch that grows: one scale per entry of a new batch
    grow = torch.tensor([0.25, 1.0, 4.0], dtype=F64)
    op1, g1 = build(kind)
    grown = as_metric(op1).scaled(grow)
    assert grown.batch_shape == (3,)
    assert_close(grown.to_dense(), grow[..., None, None] * g1)


@pytest.mark.parametrize("kind", KINDS)
def test_to_dtype(kind):
    op, g = build(kind)
    metric = as_metric(op)
    assert metric.to(F64) is metric  # nothing to convert
    single = metric.to(torch.float32)
    assert single.dtype == torch.float32 and single.kind == metric.kind
    assert all(p.dtype == torch.float32 for p in single.parts)
    assert_close(single.to_dense().double(), g, rtol=1e-6)
    u = scores(4).float()
    assert single.gram(u).dtype == torch.float32
    assert_close(single.gram(u).double(), u.double() @ torch.linalg.inv(g) @ u.double().mT, 1e-5)
    # as_metric(like=) takes the dtype of the data
    assert as_metric(op, like=u).dtype == torch.float32


def test_a_metric_passes_through_as_metric():
    metric = as_metric(build("lowrank")[0])
    assert as_metric(metric) is metric
    assert isinstance(metric, Metric)
    assert metric.same_as(as_metric(metric.operator))


# -- the checks ------------------------------------------------------------------------------
def with_entry(t: torch.Tensor, value: float, index: int = 0) -> torch.Tensor:
    t = t.clone()
    t.view(-1)[index] = value
    return t


def _diag(values) -> DiagLinearOperator:
    return DiagLinearOperator(torch.tensor(values, dtype=F64))


def _lowrank(root: torch.Tensor, diag: torch.Tensor) -> LowRankRootAddedDiagLinearOperator:
    return LowRankRootAddedDiagLinearOperator(
        LowRankRootLinearOperator(root), DiagLinearOperator(diag)
    )


def _kron(a, b) -> KroneckerProductLinearOperator:
    return KroneckerProductLinearOperator(DenseLinearOperator(a), DenseLinearOperator(b))


SINGULAR = torch.tensor([[1.0, 1.0], [1.0, 1.0]], dtype=F64)
INDEFINITE = torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=F64)
ASYMMETRIC = torch.tensor([[2.0, 0.5], [0.0, 1.0]], dtype=F64)
EYE2, EYE3 = torch.eye(2, dtype=F64), torch.eye(3, dtype=F64)
ROOT = torch.randn(3, 2, dtype=F64, generator=_gen(3))

BAD = {
    "dense-singular": lambda: SINGULAR,
    "dense-indefinite": lambda: INDEFINITE,
    "dense-negative": lambda: -EYE2,
    "dense-nan": lambda: with_entry(EYE2, NAN),
    "dense-inf": lambda: with_entry(EYE2, INF),
    "dense-asymmetric": lambda: ASYMMETRIC,
    "dense-not-square": lambda: torch.ones(2, 3, dtype=F64),
    "dense-vector": lambda: torch.ones(3, dtype=F64),
    "diag-zero": lambda: _diag([1.0, 0.0]),
    "diag-negative": lambda: _diag([1.0, -2.0]),
    "diag-nan": lambda: _diag([1.0, NAN]),
    "diag-inf": lambda: _diag([INF, 1.0]),
    "diag-singular-to-working-precision": lambda: _diag([1.0, 1e-17]),
    "constant-diag-zero": lambda: ConstantDiagLinearOperator(
        torch.zeros(1, dtype=F64), diag_shape=3
    ),
    "constant-diag-negative": lambda: ConstantDiagLinearOperator(
        -torch.ones(1, dtype=F64), diag_shape=3
    ),
    "constant-diag-nan": lambda: ConstantDiagLinearOperator(
        torch.full((1,), NAN, dtype=F64), diag_shape=3
    ),
    "lowrank-zero-diagonal": lambda: _lowrank(ROOT, torch.zeros(3, dtype=F64)),
    "lowrank-negative-diagonal": lambda: _lowrank(ROOT, -torch.ones(3, dtype=F64)),
    "lowrank-nan-diagonal": lambda: _lowrank(ROOT, with_entry(torch.ones(3, dtype=F64), NAN)),
    "lowrank-nan-root": lambda: _lowrank(with_entry(ROOT, NAN), torch.ones(3, dtype=F64)),
    "lowrank-inf-root": lambda: _lowrank(with_entry(ROOT, INF), torch.ones(3, dtype=F64)),
    # V V^T has rank 2 < 3: a damping of 1e-16 of the root's scale leaves it singular
    "lowrank-damping-too-small": lambda: _lowrank(1e4 * ROOT, torch.full((3,), 1e-8, dtype=F64)),
    "kron-singular-factor": lambda: _kron(SINGULAR, EYE3),
    "kron-indefinite-factor": lambda: _kron(EYE2, torch.diag(torch.tensor([1.0, -1.0, 1.0]))),
    "kron-nan-factor": lambda: _kron(with_entry(EYE2, NAN), EYE3),
    "kron-asymmetric-factor": lambda: _kron(ASYMMETRIC, EYE3),
    "kron-not-square": lambda: _kron(torch.ones(2, 3, dtype=F64), EYE3),
    "operator-singular": lambda: DenseLinearOperator(SINGULAR),
    "operator-asymmetric": lambda: DenseLinearOperator(ASYMMETRIC),
    "operator-nan": lambda: DenseLinearOperator(with_entry(EYE2, NAN)),
    "operator-not-square": lambda: DenseLinearOperator(torch.ones(2, 3, dtype=F64)),
    "added-diag-indefinite": lambda: AddedDiagLinearOperator(
        DenseLinearOperator(-3 * EYE2), DiagLinearOperator(torch.ones(2, dtype=F64))
    ),
}


@pytest.mark.parametrize("make", BAD.values(), ids=BAD.keys())
def test_bad_metric_is_refused_naming_fisher(make):
    with pytest.raises(InputDataError, match=re.escape("`fisher")):
        as_metric(make())


def test_bad_metric_error_names_the_given_argument():
    with pytest.raises(InputDataError, match=re.escape("`initial_inverse`")):
        as_metric(_diag([1.0, 0.0]), "initial_inverse")


def test_damping_just_large_enough_is_accepted():
    """The refusal is relative to the root's scale: the same damping on a unit root is fine."""
    metric = as_metric(_lowrank(ROOT, torch.full((3,), 1e-8, dtype=F64)))
    g = metric.to_dense()
    u = scores(2, n=3)
    assert_close(metric.gram(u), u @ torch.linalg.solve(g, u.mT), rtol=1e-6)


# -- property: gram(U) = U G^-1 U^T for every kind built from the same matrix ---------------
def _dense_gram(g, u1, u2):
    return u1 @ torch.linalg.solve(g, u2.mT)


@settings(deadline=None, derandomize=True, max_examples=40)
@given(
    na=st.integers(1, 3),
    nb=st.integers(1, 3),
    m1=st.integers(1, 5),
    m2=st.integers(1, 5),
    rank=st.integers(1, 4),
    seed=st.integers(0, 2**16),
)
def test_gram_equals_the_dense_formula_for_every_kind(na, nb, m1, m2, rank, seed):
    n = na * nb
    gen = _gen(seed)
    u1 = torch.randn(m1, n, dtype=F64, generator=gen)
    u2 = torch.randn(m2, n, dtype=F64, generator=gen)
    a = torch.randn(n, n, dtype=F64, generator=gen)
    g = a @ a.mT + 0.1 * torch.eye(n, dtype=F64)
    d = 0.1 + torch.rand(n, dtype=F64, generator=gen)
    v = torch.randn(n, rank, dtype=F64, generator=gen)
    fa, fb = (
        (lambda x: x @ x.mT + 0.5 * torch.eye(k, dtype=F64))(
            torch.randn(k, k, dtype=F64, generator=gen)
        )
        for k in (na, nb)
    )
    families = {
        "dense": (g, [g, DenseLinearOperator(g)]),
        "diag": (torch.diag(d), [torch.diag(d), DiagLinearOperator(d)]),
        "lowrank": (v @ v.mT + torch.diag(d), [v @ v.mT + torch.diag(d), _lowrank(v, d)]),
        "kron": (torch.kron(fa, fb), [torch.kron(fa, fb), _kron(fa, fb)]),
    }
    for family, (dense, forms) in families.items():
        lam_min = torch.linalg.eigvalsh(dense).min()
        # |u1_i^T G^-1 u2_j| <= |u1_i| |u2_j| / lambda_min: the scale of round-off
        bound = u1.norm(dim=-1).max() * u2.norm(dim=-1).max() / lam_min
        ref12, ref11 = _dense_gram(dense, u1, u2), _dense_gram(dense, u1, u1)
        for form in forms:
            metric = as_metric(form)
            assert (metric.gram(u1, u2) - ref12).abs().max() <= 1e-10 * bound, family
            assert (metric.gram(u1) - ref11).abs().max() <= 1e-10 * bound, family
            inv_quad = metric.inv_quad(u1)
            assert (inv_quad - ref11.diagonal()).abs().max() <= 1e-10 * bound, family


@pytest.mark.parametrize("kind", KINDS)
def test_inverse_sandwich_diagonal(kind):
    """diag(G^-1 diag(v) G^-1), the natural gradient's variance under a diagonal covariance."""
    op, dense = build(kind, (2,))
    metric = as_metric(op)
    v = positive(2, N, seed=5)
    inv = torch.linalg.inv(dense)
    expected = (inv @ torch.diag_embed(v) @ inv).diagonal(dim1=-2, dim2=-1)
    assert_close(metric.inverse_sandwich_diagonal(v), expected, rtol=1e-10)


def test_a_metric_singular_in_the_scores_precision_is_refused():
    """Positive definite in float64 but singular in float32: refused when the scores are float32,
    rather than jittered into a wrong natural gradient."""
    q = torch.linalg.qr(torch.randn(3, 3, dtype=torch.float64, generator=_gen(3)))[0]
    g = q @ torch.diag(torch.tensor([1.0, 1.0, 1e-9], dtype=torch.float64)) @ q.T
    u = torch.randn(200, 3, generator=_gen(4))
    r = torch.randn(200, generator=_gen(5))
    post = bq.pg.MonteCarlo(fisher=g).estimate(u.double(), r.double())  # fine in float64
    assert torch.isfinite(post.natural.mean).all()
    with pytest.raises(InputDataError, match="`fisher`"):
        bq.pg.MonteCarlo(fisher=g).estimate(u, r)
