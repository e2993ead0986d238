"""Models 1 and 2 at scale: kernel space against explicit features, structured Fisher operators,
the lazy Model 2 covariance and its Matheron draws, ALD sparsification, the bias feature, and
float32.

References are written out here with dense solves on explicit features (never through the
estimators' own spectral or kernel-space code).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from linear_operator.operators import (
    DenseLinearOperator,
    DiagLinearOperator,
    KroneckerProductLinearOperator,
    LinearOperator,
)
from torch.utils._python_dispatch import TorchDispatchMode

import bq
import bq.pg.estimators
import policies
import tasks
from bq.exceptions import InputDataError, NumericalWarning
from bq.kernels import FisherKernel, QuadraticFisherKernel
from bq.pg import Model1, Model2, MonteCarlo, RewardNoise, damped_empirical_fisher

F64 = torch.float64
FLOOR = Model1.floor_noise  # the smallest fitted noise, and the noise kept under a reward noise


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def spd(n: int, *batch: int, seed: int = 0) -> torch.Tensor:
    a = torch.randn(*batch, n, n, dtype=F64, generator=_gen(seed))
    return a @ a.mT / n + torch.eye(n, dtype=F64)


def problem(m: int, n: int, *batch: int, seed: int = 0):
    """Scores with unequal scales and returns with a linear signal plus noise."""
    gen = _gen(seed)
    u = torch.randn(*batch, m, n, dtype=F64, generator=gen)
    u = u * (0.5 + torch.rand(n, dtype=F64, generator=gen))
    w = torch.randn(n, dtype=F64, generator=gen)
    r = u @ w + 0.3 * torch.randn(*batch, m, dtype=F64, generator=gen) + 1.0
    return u, r


def rel_err(actual: torch.Tensor, expected: torch.Tensor) -> float:
    """Largest entrywise error relative to the reference's largest magnitude."""
    actual = actual.to_dense() if isinstance(actual, LinearOperator) else actual
    assert actual.shape == expected.shape, (actual.shape, expected.shape)
    return float((actual - expected).abs().max() / expected.abs().max().clamp_min(1e-300))


# -- a reference from explicit features -----------------------------------------------------
def reference(model: int, g, u, r, noise=None, reward=None, bias=None):
    """The posterior of Model 1 or 2 by dense solves with ``K = Phi Phi^T`` (explicit features).

    Model 2's kernel is ``c + u^T G^-1 u'`` with ``c = bias``; ``None`` is the estimator's
    default ``c = n``.

    The noise is fitted on the features (``bq.fit_feature_scale_and_noise``; with a reward noise,
    ``bq.fit_feature_scale`` under the known total noise), as the estimators' docstring states.

    Returns ``(mean, covariance)``: ``batch x n`` and, for Model 1, the ``batch x n`` variances;
    for Model 2 the ``batch x n x n`` covariance.
    """
    g_dense = g.to_dense() if isinstance(g, LinearOperator) else g
    n = u.shape[-1]
    batch = torch.broadcast_shapes(u.shape[:-2], r.shape[:-1], g_dense.shape[:-2])
    u, r = u.expand(*batch, *u.shape[-2:]), r.expand(*batch, r.shape[-1])
    g_dense = g_dense.expand(*batch, n, n)
    m = u.shape[-2]
    if model == 1:
        phi = QuadraticFisherKernel(g_dense).features(u)
        y = r.unsqueeze(-1) * u  # batch x M x n
        z = (1 + (u * torch.linalg.solve(g_dense, u.mT).mT).sum(-1)).unsqueeze(-1)  # M x 1
        z0 = torch.full((*batch, 1, 1), 1.0 + n, dtype=F64)
    else:
        phi = FisherKernel(g_dense, bias=float(n) if bias is None else bias).features(u)
        y = r.unsqueeze(-1)
        z, z0 = u, g_dense
    scale = torch.ones(batch, dtype=F64)
    gram = phi @ phi.mT
    if reward is None and noise is None:
        rho, _ = bq.fit_feature_scale_and_noise(phi, y)
        # the profiled scale at that noise, by dense solves: the weight-space fit's own scale
        # loses digits (~1e-9 here) to b^2 / lambda for eigenvalues of Phi^T Phi near 1e-9 of
        # the largest, which a square Phi (M = r) has
        eye = torch.eye(m, dtype=F64)
        sol_y = torch.linalg.solve(gram + rho[..., None, None] * eye, y)
        scale = (y * sol_y).sum((-2, -1)) / (m * y.shape[-1])
        cols = rho.clamp_min(FLOOR)[..., None, None].expand(*batch, 1, m)
    else:
        base = torch.as_tensor(FLOOR if noise is None else noise, dtype=F64)
        base = base.expand(*batch, m)
        if reward is None:
            cols = base.unsqueeze(-2)
        else:
            tv = reward.horizon * reward.variance
            total = base.unsqueeze(-2) + (tv * u.square().mT if model == 1 else tv)
            cols = total.expand(*batch, total.shape[-2], m)  # batch x d' x M
            scale = bq.fit_feature_scale(phi, y, cols)
            cols = cols / scale[..., None, None]
    k = gram.unsqueeze(-3) + torch.diag_embed(cols)  # batch x d' x M x M
    sol = torch.linalg.solve(k, z.unsqueeze(-3).expand(*k.shape[:-1], z.shape[-1]))
    d = y.shape[-1]
    sol_d = sol.expand(*batch, d, *sol.shape[-2:])
    mean = torch.einsum("...id,...dim->...dm", y, sol_d)  # batch x d x m
    cov = (z0.unsqueeze(-3) - z.unsqueeze(-3).mT @ sol) * scale[..., None, None, None]
    if model == 1:
        return mean[..., 0], cov[..., 0, 0].expand(*batch, n)
    return mean[..., 0, :], 0.5 * (cov[..., 0, :, :] + cov[..., 0, :, :].mT)


@pytest.fixture
def spaces(monkeypatch):
    """Records which space the estimators solved in: 'weight' (features built) or 'kernel' (the
    M x M Gram built)."""
    used = set()
    for cls in (Model1, Model2):
        for name, space in (("features", "weight"), ("rows", "weight"), ("gram", "kernel")):
            original = getattr(cls, name, None)
            if original is None:
                continue

            def spy(self, *args, _original=original, _space=space, **kwargs):
                used.add(_space)
                return _original(self, *args, **kwargs)

            monkeypatch.setattr(cls, name, spy)
    return used


# (model, n, M, space, bias): Model 1 has r = (n+1)(n+2)/2 = 10 features at n = 3; Model 2
# r = n + 1 = 7 with its default constant (bias None: c = n), r = n = 6 with the papers' kernel
SIZES = [
    (1, 3, 8, "kernel", None),
    (1, 3, 10, "kernel", None),  # M = r
    (1, 3, 25, "weight", None),
    (2, 6, 5, "kernel", None),
    (2, 6, 7, "kernel", None),  # M = r
    (2, 6, 20, "weight", None),
    (2, 6, 6, "kernel", 0.0),  # M = r
    (2, 6, 20, "weight", 0.0),
]
NOISES = {
    "fitted": lambda batch, m: {},
    "fixed": lambda batch, m: {"noise": 0.05},
    "per-path": lambda batch, m: {
        "noise": 0.02 + 0.2 * torch.rand(*batch, m, dtype=F64, generator=_gen(7))
    },
    "reward": lambda batch, m: {"reward": RewardNoise(0.01, 5)},
    "reward-and-noise": lambda batch, m: {"noise": 0.05, "reward": RewardNoise(0.01, 5)},
}


def _estimator(model: int, g, noise=None, reward=None, bias=None, **kwargs):
    if model == 2:
        kwargs["bias"] = bias  # None: the default constant c = n
    cls = Model1 if model == 1 else Model2
    kwargs.setdefault("noise_model", "homoscedastic")  # the formulas checked here: the papers'
    return cls(fisher=g, noise=noise, reward_noise=reward, **kwargs)


@pytest.mark.parametrize("noise_case", NOISES.keys())
@pytest.mark.parametrize(("model", "n", "m", "space", "bias"), SIZES)
def test_both_spaces_equal_explicit_features(model, n, m, space, bias, noise_case, spaces):
    u, r = problem(m, n, 2, 3)
    g = spd(n, 3, seed=1)  # broadcast against the scores' batch (2, 3)
    kwargs = NOISES[noise_case]((2, 3), m)
    post = _estimator(model, g, bias=bias, **kwargs).estimate(u, r)
    assert spaces == {space}
    mean, cov = reference(model, g, u, r, bias=bias, **kwargs)
    assert post.mean.shape == (2, 3, n)
    assert rel_err(post.mean, mean) < 1e-10
    if model == 1:
        assert rel_err(post.variance, cov) < 1e-10
    else:
        assert rel_err(post.covariance, cov) < 1e-10


# (scores batch, returns batch, metric batch)
LAYOUTS = {
    "all-batched": ((2, 3), (2, 3), (2, 3)),
    "metric-broadcast": ((2, 3), (2, 3), (1, 3)),
    "metric-unbatched": ((2, 3), (2, 3), ()),
    "metric-larger": ((3,), (3,), (2, 1)),
    "returns-larger": ((3,), (2, 3), (3,)),
}


@pytest.mark.parametrize("layout", LAYOUTS.keys())
@pytest.mark.parametrize(
    ("model", "n", "m", "space", "bias"), [SIZES[i] for i in (0, 2, 4, 5, 6, 7)]
)
def test_batch_layouts(model, n, m, space, bias, layout):
    s_batch, r_batch, g_batch = LAYOUTS[layout]
    u, _ = problem(m, n, *s_batch)
    _, r = problem(m, n, *r_batch, seed=3)
    g = spd(n, *g_batch, seed=1)
    for noise in (None, 0.05):
        post = _estimator(model, g, noise, bias=bias).estimate(u, r)
        mean, cov = reference(model, g, u, r, noise, bias=bias)
        assert post.mean.shape == (2, 3, n)
        assert rel_err(post.mean, mean) < 1e-10
        assert rel_err(post.covariance if model == 2 else post.variance, cov) < 1e-10
    # each problem of the batch alone gives the same answer
    full = _estimator(model, g, bias=bias).estimate(u, r)
    ub, rb = u.expand(2, 3, m, n), r.expand(2, 3, m)
    gb = g.expand(2, 3, n, n)
    for i, j in ((0, 0), (1, 2)):
        one = _estimator(model, gb[i, j], bias=bias).estimate(ub[i, j], rb[i, j])
        assert rel_err(full.mean[i, j], one.mean) < 1e-12
        assert rel_err(full.covariance[i, j], one.covariance) < 1e-12


def test_model1_kernel_space_equals_the_direct_formula_at_n_30():
    """n = 30, M = 40: r = 496 > M, so kernel space, against ``(1 + U G^-1 U^T)^2`` in numpy."""
    n, m, noise = 30, 40, 0.1
    u, r = problem(m, n, seed=4)
    g = spd(n, seed=5)
    un, rn, gn = u.numpy(), r.numpy(), g.numpy()
    lin = un @ np.linalg.solve(gn, un.T)
    k = (1 + lin) ** 2 + noise * np.eye(m)
    z = 1 + np.diag(lin)
    cz = np.linalg.solve(k, z)
    mean = (rn[:, None] * un).T @ cz
    var = (1 + n) - z @ cz
    post = Model1(g, noise=noise).estimate(u, r)
    assert rel_err(post.mean, torch.from_numpy(mean)) < 1e-10
    assert rel_err(post.variance, torch.full((n,), var, dtype=F64)) < 1e-10


# -- structured Fisher information ----------------------------------------------------------
def _structured(kind: str, n: int = 6):
    """``(operator, dense)`` for a structured Fisher information of dimension 6."""
    gen = _gen(21)
    if kind == "diag":
        d = 0.5 + torch.rand(n, dtype=F64, generator=gen)
        return DiagLinearOperator(d), torch.diag(d)
    if kind == "damped-empirical":
        op = damped_empirical_fisher(torch.randn(4, n, dtype=F64, generator=gen), 0.3)
        return op, op.to_dense()
    a, b = spd(2, seed=22), spd(3, seed=23)
    op = KroneckerProductLinearOperator(DenseLinearOperator(a), DenseLinearOperator(b))
    return op, torch.kron(a, b)


# (estimator, M) on both sides of r: Model 1 r = 28, Model 2 r = 7 (its default c = n)
STRUCTURED_SIZES = [("model1", 10), ("model1", 40), ("model2", 4), ("model2", 20), ("mc", 20)]


@pytest.mark.parametrize("noise", [None, 0.1])
@pytest.mark.parametrize(("name", "m"), STRUCTURED_SIZES)
@pytest.mark.parametrize("kind", ["diag", "damped-empirical", "kron"])
def test_structured_fisher_equals_its_dense_matrix(kind, name, m, noise):
    op, dense = _structured(kind)
    u, r = problem(m, 6, 2, seed=8)

    def make(g):
        if name == "mc":
            return MonteCarlo(fisher=g)
        return (Model1 if name == "model1" else Model2)(fisher=g, noise=noise)

    a, b = make(op).estimate(u, r), make(dense).estimate(u, r)
    assert rel_err(a.mean, b.mean) < 1e-10
    assert rel_err(a.variance, b.variance) < 1e-10
    assert rel_err(a.covariance, b.covariance) < 1e-10
    na, nb = a.natural, b.natural
    assert rel_err(na.mean, nb.mean) < 1e-10
    assert rel_err(na.variance, nb.variance) < 1e-10
    assert rel_err(na.covariance, nb.covariance) < 1e-10


class LargeTensors(TorchDispatchMode):
    """Records the largest tensor any torch operation produces."""

    def __init__(self):
        super().__init__()
        self.largest = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in out if isinstance(out, tuple | list) else (out,):
            if isinstance(t, torch.Tensor):
                self.largest = max(self.largest, t.numel())
        return out


@pytest.mark.parametrize("noise", [None, 0.05])
def test_model2_keeps_a_lazy_covariance_for_a_diagonal_fisher(noise):
    """n = 3000, M = 50: variance, natural gradient, draws and direction confidence without any
    n x n matrix; checked against the M x M system (fixed noise) or the dense matrix."""
    n, m = 3000, 50
    gen = _gen(30)
    d = 0.5 + torch.rand(n, dtype=F64, generator=gen)
    u = torch.randn(m, n, dtype=F64, generator=gen)
    r = u[:, :5].sum(-1) + torch.randn(m, dtype=F64, generator=gen)
    with LargeTensors() as mode:
        post = Model2(fisher=DiagLinearOperator(d), noise=noise).estimate(u, r)
        assert isinstance(post.covariance_operator, LinearOperator)
        assert not isinstance(post.covariance_operator, DenseLinearOperator)
        variance = post.variance
        natural = post.natural
        nat_mean, nat_var = natural.mean, natural.variance
        confidence = post.direction_confidence()
        draws = post.sample((20,), generator=_gen(31))
        nat_draws = natural.sample((20,), generator=_gen(31))
    assert mode.largest < n * n // 10, mode.largest  # nothing close to n x n was formed
    assert isinstance(post._covariance, LinearOperator)
    assert isinstance(natural._covariance, LinearOperator)
    assert draws.shape == nat_draws.shape == (20, n)
    assert torch.isfinite(draws).all() and torch.isfinite(confidence)
    if noise is None:  # the same estimator with the dense matrix (its own kernel-space fit)
        dense = Model2(fisher=torch.diag(d)).estimate(u, r)
        mean, var = dense.mean, dense.variance
    else:  # the M x M system: K = n + U D^-1 U^T (the default c = n), C = (K + rho I)^-1
        k = (u / d) @ u.T + n
        eye = torch.eye(m, dtype=F64)
        cu = torch.linalg.solve(k + noise * eye, u)  # C U, M x n
        mean, var = r @ cu, d - (u * cu).sum(0)
    assert rel_err(post.mean, mean) < 1e-10
    assert rel_err(variance, var) < 1e-10
    assert rel_err(nat_mean, mean / d) < 1e-10
    assert rel_err(nat_var, var / d.square()) < 1e-10
    # m^T Sigma m, with Sigma applied as an operator to one vector
    quad = (mean * (post.covariance_operator @ mean.unsqueeze(-1)).squeeze(-1)).sum()
    assert abs(float(confidence - mean.square().sum() / quad.sqrt())) < 1e-9 * float(confidence)
    if noise is not None:  # and against the M x M system
        um = u @ mean
        quad2 = (mean.square() * d).sum() - um @ torch.linalg.solve(k + noise * eye, um)
        assert abs(float(quad - quad2)) < 1e-10 * float(quad2)
    # the natural draws are the draws through G^-1 (the same generator seed)
    assert rel_err(nat_draws, (draws - post.mean) / d + natural.mean) < 1e-12


# -- Matheron sampling ----------------------------------------------------------------------
def _assert_sample_moments(draws: torch.Tensor, mean: torch.Tensor, cov: torch.Tensor):
    """Sample mean and covariance within 5 standard errors, entrywise."""
    num = draws.shape[0]
    var = cov.diagonal()
    centred = draws - draws.mean(0)
    sample_cov = centred.T @ centred / (num - 1)
    # Gaussian: Var(S_ij) = (S_ii S_jj + S_ij^2) / num
    se = ((var.unsqueeze(-1) * var.unsqueeze(-2) + cov.square()) / num).sqrt()
    assert ((sample_cov - cov).abs() <= 5 * se).all(), ((sample_cov - cov).abs() / se).max()
    assert ((draws.mean(0) - mean).abs() <= 5 * (var / num).sqrt()).all()


@pytest.mark.parametrize("bias", [0.0, 1.0])
@pytest.mark.parametrize("noise", [None, 0.05])
@pytest.mark.parametrize("kind", ["dense", "diag"])
def test_matheron_draws_have_the_posterior_covariance(kind, noise, bias):
    n, m = 4, 3  # kernel space: M <= r
    u, r = problem(m, n, seed=40)
    d = 0.5 + torch.rand(n, dtype=F64, generator=_gen(41))
    g = DiagLinearOperator(d) if kind == "diag" else spd(n, seed=42)
    post = Model2(fisher=g, noise=noise, bias=bias, noise_model="homoscedastic").estimate(u, r)
    assert post._sampler is not None  # the Matheron sampler, not a factorisation
    draws = post.sample((20000,), generator=_gen(43))
    assert draws.shape == (20000, n)
    assert torch.equal(draws, post.sample((20000,), generator=_gen(43)))
    assert not torch.equal(draws[:10], post.sample((10,), generator=_gen(44)))
    cov = post.covariance
    _assert_sample_moments(draws, post.mean, cov)
    natural = post.natural
    nat_draws = natural.sample((20000,), generator=_gen(45))
    _assert_sample_moments(nat_draws, natural.mean, natural.covariance)
    assert torch.equal(nat_draws, natural.sample((20000,), generator=_gen(45)))


def test_matheron_draws_are_batched():
    u, r = problem(3, 4, 2, seed=46)
    post = Model2(fisher=spd(4, seed=47), noise=0.05).estimate(u, r)
    draws = post.sample((20000,), generator=_gen(48))
    assert draws.shape == (20000, 2, 4)
    for i in range(2):
        _assert_sample_moments(draws[:, i], post.mean[i], post.covariance[i])


# -- sparsification on the LQR --------------------------------------------------------------
@pytest.fixture(scope="module")
def lqr():
    task, policy = tasks.LQR(), policies.LinearGaussianPolicy(gain=-0.2, std=1.0)
    paths = tasks.rollout(task, policy, 50, generator=_gen(0))
    batched = tasks.rollout(task, policy, 50, generator=_gen(1), batch_shape=(3,))
    return paths, batched, task.fisher_information(policy)


# (estimator, its kernel's rank on the LQR, n = 2): 6 quadratic features for Model 1; Model 2's
# 2 linear ones with the papers' kernel (bias 0), and the constant besides by default (c = n)
RANKS = [(Model1, {}, 6), (Model2, {"bias": 0.0}, 2), (Model2, {}, 3)]


def _rank_id(case) -> str:
    cls, kwargs, _ = case
    return cls.__name__ + ("-papers" if kwargs else "")


@pytest.mark.parametrize("noise", [None, 1e-2])
@pytest.mark.parametrize(("cls", "kwargs", "rank"), RANKS, ids=map(_rank_id, RANKS))
def test_sparsified_posterior_equals_the_full_one(lqr, cls, kwargs, rank, noise):
    paths, _, g = lqr
    full = cls(fisher=g, noise=noise, noise_model="homoscedastic", **kwargs).estimate(
        paths.scores, paths.returns
    )
    est = cls(fisher=g, noise=noise, sparsify=1e-6, **kwargs)
    sparse = est.estimate(paths.scores, paths.returns)
    # the kernels have finite rank: the dictionary holds that many paths
    assert int(sparse.dictionary_size) == rank
    assert full.dictionary_size is None
    assert rel_err(sparse.mean, full.mean) < 1e-10
    # Model 1's variance is Z0 - a^T a + a^T (I + S)^-1 a with Z0 = 1 + n = 3 and a^T a ~ Z0:
    # the difference cancels to ~1e-9 of the posterior variance, which is far below Z0
    tol = 1e-6 if cls is Model1 else 1e-10
    assert rel_err(sparse.variance, full.variance) < tol
    assert rel_err(sparse.covariance, full.covariance) < tol


@pytest.mark.parametrize(("cls", "kwargs", "rank"), RANKS, ids=map(_rank_id, RANKS))
def test_sparsified_batches_and_thresholds(lqr, cls, kwargs, rank):
    _, batched, g = lqr
    sparse = cls(fisher=g, sparsify=1e-6, **kwargs).estimate(batched.scores, batched.returns)
    assert sparse.dictionary_size.shape == (3,)
    assert (sparse.dictionary_size == rank).all()
    full = cls(fisher=g, noise_model="homoscedastic", **kwargs).estimate(
        batched.scores, batched.returns
    )
    assert rel_err(sparse.mean, full.mean) < 1e-10
    for i in range(3):  # one problem alone: the same dictionary and posterior
        one = cls(fisher=g, sparsify=1e-6, **kwargs).estimate(batched.scores[i], batched.returns[i])
        assert int(one.dictionary_size) == rank
        assert rel_err(sparse.mean[i], one.mean) < 1e-12
    for threshold in (1e-6, 1e-3, 0.1, 0.5, 0.99):
        coarse = cls(fisher=g, sparsify=threshold, **kwargs).estimate(
            batched.scores, batched.returns
        )
        assert (coarse.dictionary_size <= rank).all()
        assert torch.isfinite(coarse.mean).all() and torch.isfinite(coarse.variance).all()
        # the first path's relative residual is 1: it is always kept
        assert (coarse.dictionary_size >= 1).all()
    for threshold in (1.0, 10.0):  # no path would be kept: refused
        with pytest.raises(InputDataError, match="sparsify"):
            cls(fisher=g, sparsify=threshold)


@pytest.mark.parametrize(("cls", "kwargs", "rank"), RANKS, ids=map(_rank_id, RANKS))
def test_sparsified_zero_scores(lqr, cls, kwargs, rank):
    paths, _, g = lqr
    u, r = paths.scores.clone(), paths.returns
    u[7] = 0.0  # one path with a zero score: k(u, u) = 0 (Model 2, bias 0) is never kept
    full = cls(fisher=g, noise=1e-2, **kwargs).estimate(u, r)
    sparse = cls(fisher=g, noise=1e-2, sparsify=1e-6, **kwargs).estimate(u, r)
    assert int(sparse.dictionary_size) == rank
    assert rel_err(sparse.mean, full.mean) < 1e-10
    # every score zero: an empty dictionary for Model 2 with bias 0, one path with the constant
    zeros = torch.zeros(5, 2, dtype=F64)
    full = cls(fisher=g, noise=1e-2, **kwargs).estimate(zeros, r[:5])
    sparse = cls(fisher=g, noise=1e-2, sparsify=1e-6, **kwargs).estimate(zeros, r[:5])
    if cls is Model2:
        assert int(sparse.dictionary_size) == (0 if kwargs else 1)
    assert torch.isfinite(sparse.mean).all() and torch.isfinite(sparse.variance).all()
    assert torch.allclose(sparse.mean, full.mean, rtol=0, atol=1e-12 * float(r.abs().max()))
    assert rel_err(sparse.variance, full.variance) < 1e-10


# -- the bias feature of Model 2 ------------------------------------------------------------
@pytest.mark.parametrize("m", [4, 5, 20])
@pytest.mark.parametrize("bias", [0.0, 0.5, 3.0])
def test_bias_equals_integrate_with_a_biased_fisher_kernel(bias, m, spaces):
    """``bias=0`` is the papers' kernel: Model 2 is ``bq.integrate`` with ``FisherKernel(G)``."""
    n, noise = 4, 0.05  # r = n + 1 = 5 features, r = n = 4 without the constant
    u, r = problem(m, n, 2, seed=50)
    g = spd(n, seed=51)
    post = Model2(fisher=g, noise=noise, bias=bias).estimate(u, r)
    assert spaces == {"kernel" if m <= n + (bias > 0) else "weight"}
    ref = bq.integrate(
        FisherKernel(g, bias=bias), bq.measures.ScoreGradientMeasure(g), u, r, noise=noise
    )
    assert rel_err(post.mean, ref.mean) < 1e-10
    assert rel_err(post.covariance, ref.covariance) < 1e-10
    mean, cov = reference(2, g, u, r, noise, bias=bias)
    assert rel_err(post.mean, mean) < 1e-10
    assert rel_err(post.covariance, cov) < 1e-10


@pytest.mark.parametrize("n", [2, 4, 9])
@pytest.mark.parametrize("m", [3, 20])
def test_the_default_constant_is_n(n, m):
    """``Model2()`` uses ``c = n`` (``docs/scripts/bias_choice.py``), whatever the space."""
    assert Model2().constant(n) == n and Model2(bias=0.0).constant(n) == 0.0
    assert Model2(bias=2.5).constant(n) == 2.5
    u, r = problem(m, n, seed=52)
    g = spd(n, seed=53)
    for noise in (None, 0.05):
        a = Model2(fisher=g, noise=noise, bias=float(n)).estimate(u, r)
        b = Model2(fisher=g, noise=noise).estimate(u, r)
        assert torch.equal(a.mean, b.mean) and torch.equal(a.covariance, b.covariance)
        papers = Model2(fisher=g, noise=noise, bias=0.0).estimate(u, r)
        assert not torch.equal(papers.mean, b.mean)


def test_bias_acts_as_a_baseline_on_the_quadratic_bandit():
    """r = a^2, theta = (0, 1), M = 10, 2000 repetitions: the kernel's constant absorbs the mean
    return, so the gradient's bias against the exact (0, 2) drops, and shifting every return by
    a constant barely moves the mean."""
    task, policy = tasks.Bandit.quadratic(), policies.GaussianBanditPolicy(0.0, 1.0)
    paths = tasks.rollout(task, policy, 10, generator=_gen(60), batch_shape=(2000,))
    u, r = paths.scores, paths.returns
    g = torch.diag(torch.tensor([1.0, 2.0], dtype=F64))
    exact = torch.tensor([0.0, 2.0], dtype=F64)
    noise = 1e-2

    def bias_and_shift(c):
        est = Model2(fisher=g, noise=noise, bias=c)
        mean = est.estimate(u, r).mean
        shifted = est.estimate(u, r + 5.0).mean
        err = (mean.mean(0) - exact).abs()
        se = mean.std(0) / 2000**0.5
        return err, se, (shifted - mean).abs().mean(0)

    err0, se0, shift0 = bias_and_shift(0.0)
    assert err0[1] > 10 * se0[1]  # without the constant: a clear bias in the std's component
    for c in (1.0, 10.0):
        err, _, shift = bias_and_shift(c)
        assert err[1] < 0.1 * err0[1]
        assert (shift < 0.05 * shift0).all()


# -- float32 --------------------------------------------------------------------------------
@pytest.mark.parametrize("noise", [None, 0.1])
@pytest.mark.parametrize(("cls", "m"), [(Model1, 8), (Model1, 30), (Model2, 4), (Model2, 12)])
def test_float32_follows_float64(cls, m, noise):
    """Model 1 at n = 3 has r = 10, Model 2 at n = 6 r = 7 (c = n): both spaces."""
    n = 3 if cls is Model1 else 6
    u, r = problem(m, n, 2, seed=70)
    g = spd(n, seed=71)
    double = cls(fisher=g, noise=noise).estimate(u, r)
    single = cls(fisher=g.float(), noise=noise).estimate(u.float(), r.float())
    assert single.mean.dtype == single.variance.dtype == torch.float32
    assert single.covariance.dtype == torch.float32
    # the float32 kernel matrix carries relative errors ~1e-7 times its condition number
    assert rel_err(single.mean.double(), double.mean) < 1e-4
    assert rel_err(single.variance.double(), double.variance) < 1e-4
    assert torch.isfinite(single.sample((3,), generator=_gen(72))).all()


@pytest.mark.parametrize("structure", ["lowrank", "kron"])
def test_natural_variance_of_a_lazy_covariance_forms_no_n_by_n_matrix(structure):
    """Model 2 with a low-rank-plus-diagonal or Kronecker Fisher: the natural gradient's
    covariance stays s^2 G^-1 - (G^-1 B)(G^-1 B)^T, and its variance is the dense one's."""
    m = 40
    gen = _gen(50)
    if structure == "lowrank":
        n = 2500
        u = torch.randn(m, n, dtype=F64, generator=gen)
        fisher = damped_empirical_fisher(u, 0.1)
    else:
        a, b = spd(50, seed=51), spd(50, seed=52)
        n = 2500
        fisher = KroneckerProductLinearOperator(DenseLinearOperator(a), DenseLinearOperator(b))
        u = torch.randn(m, n, dtype=F64, generator=gen)
    r = u[:, :5].sum(-1) + torch.randn(m, dtype=F64, generator=gen)
    post = Model2(fisher=fisher, noise=0.05).estimate(u, r)
    with LargeTensors() as mode:
        natural = post.natural
        variance = natural.variance
    assert mode.largest < n * n // 10, mode.largest
    dense = Model2(fisher=fisher.to_dense(), noise=0.05).estimate(u, r).natural
    assert rel_err(variance, dense.variance) < 1e-8


def test_model1_natural_variance_under_a_structured_fisher():
    """Model 1's diagonal covariance: diag(G^-1 Sigma G^-1) in closed form for every kind."""
    m, n = 30, 12
    gen = _gen(60)
    u = torch.randn(m, n, dtype=F64, generator=gen)
    r = torch.randn(m, dtype=F64, generator=gen)
    fisher = damped_empirical_fisher(u, 0.3)
    post = Model1(fisher=fisher, noise=0.1).estimate(u, r)
    dense = Model1(fisher=fisher.to_dense(), noise=0.1).estimate(u, r)
    assert rel_err(post.natural.variance, dense.natural.variance) < 1e-10
    assert rel_err(post.natural.covariance, dense.natural.covariance) < 1e-10


@pytest.mark.parametrize("cls", [Model1, Model2])
def test_zero_noise_with_more_paths_than_features(cls):
    """noise=0 is allowed: the weight space needs a positive noise, so the kernel space (with
    reported jitter) takes over, as bq.integrate does."""
    u, r = problem(50, 2, seed=70)
    g = spd(2, seed=71)
    with pytest.warns(NumericalWarning):
        post = cls(fisher=g, noise=0.0).estimate(u, r)
    assert torch.isfinite(post.mean).all() and torch.isfinite(post.variance).all()
    close = cls(fisher=g, noise=1e-12).estimate(u, r)
    assert rel_err(post.mean, close.mean) < 1e-3


def test_sparsified_reward_noise_with_every_path_kept_equals_the_full_posterior():
    """A dictionary holding every path is the full kernel: the reward-noise scale fit must
    standardise with the model's r features, not the dictionary's size."""
    n, m = 4, 8
    u, r = problem(m, n, seed=80)
    g = spd(n, seed=81)
    noisy = bq.pg.RewardNoise(0.1, 2)
    full = Model1(fisher=g, reward_noise=noisy).estimate(u, r)
    sparse = Model1(fisher=g, reward_noise=noisy, sparsify=1e-6).estimate(u, r)
    assert int(sparse.dictionary_size) == m
    assert rel_err(sparse.mean, full.mean) < 1e-10
    assert rel_err(sparse.prior_variance, full.prior_variance) < 1e-12
    assert rel_err(sparse.variance, full.variance) < 1e-8


def test_monte_carlo_does_not_cancel_in_float32():
    """Terms with a mean 1000 times their spread: the shifted one-product sums keep the
    covariance (float32 and float64 agree to float32 round-off)."""
    gen = _gen(90)
    m = 100_000
    u = 0.001 * torch.randn(m, 2, dtype=F64, generator=gen) + torch.tensor([1.0, -1.0], dtype=F64)
    r = torch.full((m,), 10.0, dtype=F64)
    ref = MonteCarlo().estimate(u, r)
    low = MonteCarlo().estimate(u.float(), r.float())
    terms = r.unsqueeze(-1) * u
    exact = torch.cov(terms.T) / m
    assert rel_err(ref.covariance, exact) < 1e-8
    assert rel_err(low.covariance.double(), exact) < 1e-2
    assert (low.variance > 0).all()


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"noise": 0.05}, {"reward_noise": RewardNoise(0.1, 3)}, {"bias": 0.0}],
    ids=["fitted", "fixed", "reward", "papers-kernel"],
)
def test_sparsified_model2_with_a_structured_fisher_keeps_a_lazy_covariance(kwargs):
    """The dictionary's posterior as s^2 G - B^T B: equal to the dense-metric one, batched."""
    n, m = 30, 40
    gen = _gen(100)
    d = 0.5 + torch.rand(n, dtype=F64, generator=gen)
    u = torch.randn(3, m, n, dtype=F64, generator=gen) * d.sqrt()
    r = u[..., :3].sum(-1) + torch.randn(3, m, dtype=F64, generator=gen)
    lazy = Model2(fisher=DiagLinearOperator(d), sparsify=1e-3, **kwargs).estimate(u, r)
    assert not isinstance(lazy.covariance_operator, DenseLinearOperator)
    dense = Model2(fisher=torch.diag(d), sparsify=1e-3, **kwargs).estimate(u, r)
    assert torch.equal(lazy.dictionary_size, dense.dictionary_size)
    assert rel_err(lazy.mean, dense.mean) < 1e-10
    assert rel_err(lazy.variance, dense.variance) < 1e-10
    assert rel_err(lazy.natural.variance, dense.natural.variance) < 1e-10
    assert rel_err(lazy.covariance, dense.covariance) < 1e-10


def test_sparsified_model2_forms_no_n_by_n_matrix():
    n, m = 3000, 40
    gen = _gen(101)
    d = 0.5 + torch.rand(n, dtype=F64, generator=gen)
    u = torch.randn(m, n, dtype=F64, generator=gen)
    r = u[:, :5].sum(-1) + torch.randn(m, dtype=F64, generator=gen)
    with LargeTensors() as mode:
        post = Model2(fisher=DiagLinearOperator(d), sparsify=1e-3).estimate(u, r)
        post.variance, post.natural.variance, post.direction_confidence()
    assert mode.largest < n * n // 10, mode.largest
    assert int(post.dictionary_size) == m
