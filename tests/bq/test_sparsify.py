"""Online ALD sparsification (``bq.ald_dictionary``) and ``bq.inducing_points``."""

from __future__ import annotations

import math

import gpytorch
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import bq
import bq.sparsify
from bq.kernels import FisherKernel, QuadraticFisherKernel

F64 = torch.float64


def rbf(lengthscale=0.5, outputscale=None, dims=None):
    kernel = gpytorch.kernels.RBFKernel(ard_num_dims=dims).double()
    kernel.lengthscale = lengthscale
    if outputscale is not None:
        kernel = gpytorch.kernels.ScaleKernel(kernel).double()
        kernel.outputscale = outputscale
    return kernel.requires_grad_(False)


def sample(num, dim=2, seed=0, dtype=F64):
    return torch.randn(num, dim, dtype=dtype, generator=torch.Generator().manual_seed(seed))


def gram(kernel, a, b=None):
    with torch.no_grad():
        return kernel(a, a if b is None else b).to_dense()


def residuals(kernel, x, dictionary):
    """``delta_t / k(x_t, x_t)`` of every point against ``x[dictionary]``, through a fresh
    factorisation of ``K_D`` (float64)."""
    with torch.no_grad():
        prior = kernel(x, diag=True)
        if len(dictionary) == 0:
            return torch.ones_like(prior)
        chol = torch.linalg.cholesky(gram(kernel, x[dictionary]))
        proj = torch.linalg.solve_triangular(chol, gram(kernel, x[dictionary], x), upper=False)
        return (prior - proj.square().sum(0)) / prior


def naive_ald(kernel, x, threshold):
    """Reference: refactorise K_D at every step; the same rule and round-off floor."""
    floor = max(threshold, math.sqrt(torch.finfo(x.dtype).eps))
    kept = []
    with torch.no_grad():
        for t in range(x.shape[0]):
            prior = float(kernel(x[t : t + 1], diag=True))
            delta = prior
            if kept:
                k_d = gram(kernel, x[kept])
                k_t = gram(kernel, x[kept], x[t : t + 1])
                delta = prior - float(k_t.mT @ torch.linalg.solve(k_d, k_t))
            if delta > floor * prior:
                kept.append(t)
    return kept


class CountingRBF(gpytorch.kernels.RBFKernel):
    """Records the shape of every kernel block it is asked for."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.shapes = []

    def forward(self, x1, x2, diag=False, **params):
        self.shapes.append((x1.shape[-2], x2.shape[-2], diag))
        return super().forward(x1, x2, diag=diag, **params)


# --- finite-rank kernels ------------------------------------------------------------------------
@pytest.mark.parametrize("threshold", [0.0, 1e-10, 1e-6])
def test_quadratic_fisher_kernel_keeps_its_rank(threshold):
    kernel = QuadraticFisherKernel(torch.eye(2, dtype=F64))  # rank 6 on R^2
    x = sample(300)
    kept = bq.ald_dictionary(kernel, x, threshold)
    assert kept.tolist() == list(range(6))  # generic points: the first six are independent
    assert residuals(kernel, x, kept).abs().max() < 1e-8  # the dictionary spans the data


@pytest.mark.parametrize("n", [1, 3, 7])
def test_fisher_kernel_keeps_at_most_n(n):
    fisher = torch.diag(torch.linspace(0.5, 3.0, n, dtype=F64))
    x = sample(50, dim=n, seed=n)
    kept = bq.ald_dictionary(FisherKernel(fisher), x, 1e-6)
    assert kept.numel() == n
    assert residuals(FisherKernel(fisher), x, kept).abs().max() < 1e-8


def test_dependent_points_are_skipped():
    kernel = FisherKernel(torch.eye(3, dtype=F64))
    u = torch.tensor(
        [[1.0, 0, 0], [2.0, 0, 0], [0, 1.0, 0], [1.0, 1.0, 0], [3.0, -1.0, 0], [0, 0, 1e-3]],
        dtype=F64,
    )
    assert bq.ald_dictionary(kernel, u, 1e-6).tolist() == [0, 2, 5]  # a small norm still counts


def test_zero_feature_points_are_never_kept():
    kernel = FisherKernel(torch.eye(2, dtype=F64))
    u = torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 2.0], [0.0, 0.0], [1.0, 1.0]], dtype=F64)
    assert bq.ald_dictionary(kernel, u, 0.0).tolist() == [2, 4]
    empty = bq.ald_dictionary(kernel, torch.zeros(4, 2, dtype=F64), 0.0)
    assert empty.dtype == torch.long and empty.shape == (0,)


# --- RBF kernels ---------------------------------------------------------------------------------
def test_threshold_zero_keeps_distinct_well_separated_points():
    x = torch.cartesian_prod(*[torch.linspace(-3.0, 3.0, 6, dtype=F64)] * 2)  # spacing 1.2
    kept = bq.ald_dictionary(rbf(0.5), x, 0.0)
    assert kept.tolist() == list(range(36))


def test_threshold_zero_keeps_up_to_the_numerical_rank():
    x = sample(400, dim=1)  # dense points: the Gram is singular to working precision
    kept = bq.ald_dictionary(rbf(1.0), x, 0.0)
    assert 10 < kept.numel() < 400
    assert residuals(rbf(1.0), x, kept).max() < math.sqrt(torch.finfo(F64).eps)


def test_larger_thresholds_give_smaller_dictionaries_on_a_fixed_sample():
    kernel, x = rbf(0.6), sample(400)
    sizes = [bq.ald_dictionary(kernel, x, t).numel() for t in (1e-8, 1e-6, 1e-4, 1e-2, 0.1, 0.5)]
    assert sizes == sorted(sizes, reverse=True) and sizes[0] > sizes[-1] > 0


def test_dictionary_sizes_are_not_monotone_in_general():
    """What the docs say: dropping an early point can let two later ones in."""
    x = 6 * torch.rand(8, 1, dtype=F64, generator=torch.Generator().manual_seed(12))
    kernel = rbf(1.0)
    small, large = bq.ald_dictionary(kernel, x, 0.32), bq.ald_dictionary(kernel, x, 0.34)
    assert small.numel() == 4 and large.numel() == 5
    assert small.tolist() == naive_ald(kernel, x, 0.32)
    assert large.tolist() == naive_ald(kernel, x, 0.34)


@pytest.mark.parametrize("threshold", [1e-6, 1e-3, 0.05, 0.4])
@pytest.mark.parametrize(
    "kernel",
    [rbf(0.7), rbf([0.5, 1.5], outputscale=40.0, dims=2), QuadraticFisherKernel(torch.eye(2))],
    ids=["rbf", "scaled-ard-rbf", "quadratic-fisher"],
)
def test_agrees_with_a_reference_that_refactorises(kernel, threshold):
    x = sample(80, seed=3)
    assert bq.ald_dictionary(kernel, x, threshold).tolist() == naive_ald(kernel, x, threshold)


def test_blocks_of_candidates_agree_with_one_block(monkeypatch):
    kernel, x = rbf(0.4), sample(150, seed=5)
    whole = bq.ald_dictionary(kernel, x, 1e-3)
    monkeypatch.setattr(bq.sparsify, "BLOCK_SIZE", 7)
    assert torch.equal(bq.ald_dictionary(kernel, x, 1e-3), whole)
    assert whole.tolist() == naive_ald(kernel, x, 1e-3)


def test_the_threshold_is_relative_to_the_prior_variance():
    x = sample(200, seed=2)
    plain = bq.ald_dictionary(rbf(0.8, outputscale=1.0), x, 1e-3)
    for scale in (1e-6, 1e6):
        assert torch.equal(bq.ald_dictionary(rbf(0.8, outputscale=scale), x, 1e-3), plain)


def test_the_first_point_is_kept_under_any_permutation():
    kernel, x = rbf(0.5), sample(200, seed=4)
    for seed in range(5):
        order = torch.randperm(200, generator=torch.Generator().manual_seed(seed))
        kept = bq.ald_dictionary(kernel, x[order], 0.05)
        assert kept[0] == 0 and torch.equal(kept, kept.sort().values)
        assert residuals(kernel, x[order], kept).max() <= 0.05


def test_max_size_stops_early():
    kernel, x = rbf(0.5), sample(300)
    full = bq.ald_dictionary(kernel, x, 1e-3)
    assert torch.equal(bq.ald_dictionary(kernel, x, 1e-3, max_size=10), full[:10])
    assert torch.equal(bq.ald_dictionary(kernel, x, 1e-3, max_size=10_000), full)


def test_kernel_is_evaluated_lazily_by_columns():
    kernel = CountingRBF().double().requires_grad_(False)
    x = sample(3000, seed=1)
    kept = bq.ald_dictionary(kernel, x, 1e-2)
    assert 10 < kept.numel() < 500
    biggest = max(rows * cols for rows, cols, diag in kernel.shapes if not diag)
    assert biggest <= kept.numel() * bq.sparsify.BLOCK_SIZE  # k(D, block), never M x M


def test_one_dimensional_x_is_a_column_and_float32_is_kept():
    x = torch.linspace(-2, 2, 50, dtype=F64)
    assert torch.equal(
        bq.ald_dictionary(rbf(0.3), x, 1e-3), bq.ald_dictionary(rbf(0.3), x[:, None], 1e-3)
    )
    x32 = sample(200, dtype=torch.float32)
    kept = bq.ald_dictionary(rbf(0.5), x32, 1e-2)  # a float64 kernel evaluated in float32
    assert kept.dtype == torch.long and kept[0] == 0
    assert residuals(rbf(0.5), x32.double(), kept).max() <= 1e-2 + 1e-4


@settings(deadline=None, derandomize=True, max_examples=15)
@given(
    seed=st.integers(0, 2**31 - 1),
    num=st.integers(1, 40),
    dim=st.integers(1, 3),
    lengthscale=st.floats(0.2, 3.0),
    threshold=st.floats(1e-5, 0.9),
)
def test_every_dropped_point_is_within_the_threshold_of_the_dictionary(
    seed, num, dim, lengthscale, threshold
):
    """The ALD guarantee: a point left out had residual <= threshold against the dictionary of
    its time, and the final dictionary (a superset) explains it at least as well."""
    kernel, x = rbf(lengthscale), sample(num, dim=dim, seed=seed)
    kept = bq.ald_dictionary(kernel, x, threshold).tolist()
    assert kept[0] == 0 and kept == sorted(set(kept))
    final = residuals(kernel, x, kept)
    slack = 1e-9
    for t in set(range(num)) - set(kept):
        at_time = residuals(kernel, x[: t + 1], [i for i in kept if i < t])[t]
        assert final[t] <= at_time + slack
        assert at_time <= threshold + slack
    for t in kept:  # and every kept point was not explained by the points kept before it
        assert residuals(kernel, x[: t + 1], [i for i in kept if i < t])[t] > threshold - slack


@pytest.mark.parametrize("threshold", [1.0, 1.5, 1e6])
def test_a_threshold_of_one_or_more_is_refused_before_any_kernel_evaluation(threshold):
    """At 1 or more no residual exceeds the threshold: the dictionary would be empty."""
    kernel = CountingRBF().double().requires_grad_(False)
    with pytest.raises(bq.exceptions.InputDataError, match=r"`threshold` in \[0, 1\).*got "):
        bq.ald_dictionary(kernel, sample(20), threshold)
    with pytest.raises(bq.exceptions.InputDataError, match=r"`threshold` in \[0, 1\).*got "):
        bq.inducing_points(kernel, sample(20), 5, method="ald", threshold=threshold)
    assert kernel.shapes == []


@settings(deadline=None, derandomize=True, max_examples=40)
@given(
    seed=st.integers(0, 2**31 - 1),
    num=st.integers(1, 30),
    dim=st.integers(1, 3),
    log_lengthscale=st.floats(-4.0, 2.0),
    outputscale=st.sampled_from([None, 1e-6, 3.0, 1e6]),
    duplicates=st.booleans(),
    threshold=st.one_of(
        st.just(0.0), st.floats(0.0, 1.0, exclude_max=True), st.just(1.0 - 2.0**-52)
    ),
)
def test_a_dictionary_is_never_empty_and_its_indices_are_sorted_distinct_and_in_range(
    seed, num, dim, log_lengthscale, outputscale, duplicates, threshold
):
    """For any threshold in [0, 1) and a kernel of positive prior variance, the first point
    enters the dictionary; the indices are ascending, distinct and within the sample."""
    x = sample(num, dim=dim, seed=seed)
    if duplicates:  # repeated points: each copy after the first is dependent
        x = torch.cat([x, x]).flip(0)
    kernel = rbf(10.0**log_lengthscale, outputscale=outputscale)
    kept = bq.ald_dictionary(kernel, x, threshold)
    assert kept.dtype == torch.long and kept.numel() >= 1 and int(kept[0]) == 0
    assert kept.tolist() == sorted(set(kept.tolist()))
    assert int(kept.min()) >= 0 and int(kept.max()) < x.shape[0]


def test_ald_inducing_points_of_nearly_independent_points_are_not_empty():
    """Points far apart under the kernel are all kept at every threshold below 1: the search
    then takes the first `num` of them rather than nothing."""
    kernel = rbf(1e-3)
    x = torch.arange(10, dtype=F64).unsqueeze(-1)
    z = bq.inducing_points(kernel, x, 4, method="ald")
    torch.testing.assert_close(z, x[:4], rtol=0, atol=0)


# --- inducing points -----------------------------------------------------------------------------
def test_random_inducing_points_are_a_seeded_subset():
    x = sample(100)
    z = bq.inducing_points(None, x, 10, method="random", generator=torch.Generator().manual_seed(3))
    again = bq.inducing_points(
        rbf(), x, 10, method="random", generator=torch.Generator().manual_seed(3)
    )
    assert torch.equal(z, again) and z.shape == (10, 2)
    rows = [int(((x - p).abs().sum(-1) == 0).nonzero()) for p in z]
    assert len(set(rows)) == 10 and rows == sorted(rows)


def test_kmeans_finds_separated_clusters():
    centres = torch.tensor([[-5.0, 0.0], [0.0, 5.0], [5.0, 0.0]], dtype=F64)
    x = torch.cat([c + 0.1 * sample(200, seed=i) for i, c in enumerate(centres)])
    found = None
    for seed in range(3):
        z = bq.inducing_points(None, x, 3, generator=torch.Generator().manual_seed(seed))
        dist = torch.cdist(z, centres)
        if dist.min(0).values.max() < 0.05:  # a start with one point per cluster converges
            found = z
    assert found is not None
    means = torch.stack([x[200 * i : 200 * (i + 1)].mean(0) for i in range(3)])
    order = torch.cdist(means, found).argmin(-1)
    torch.testing.assert_close(found[order], means, rtol=0, atol=1e-12)


def test_kmeans_lowers_the_objective():
    x = sample(400, seed=7)

    def cost(z):
        return torch.cdist(x, z).square().min(-1).values.sum()

    def seeded():
        return torch.Generator().manual_seed(0)

    start = bq.inducing_points(None, x, 12, iterations=0, generator=seeded())
    end = bq.inducing_points(None, x, 12, iterations=30, generator=seeded())
    assert cost(end) < 0.8 * cost(start)


def test_ald_inducing_points():
    kernel, x = rbf(0.5), sample(250, seed=8)
    with_threshold = bq.inducing_points(kernel, x, 15, method="ald", threshold=1e-3)
    torch.testing.assert_close(with_threshold, x[bq.ald_dictionary(kernel, x, 1e-3)[:15]])
    searched = bq.inducing_points(kernel, x, 40, method="ald")
    assert 30 <= searched.shape[0] <= 40
    rows = [int(((x - p).abs().sum(-1) == 0).nonzero()) for p in searched]
    assert rows == sorted(rows) and rows[0] == 0  # an ALD dictionary: in order, from the first
    assert residuals(kernel, x, bq.ald_dictionary(kernel, x, 1e-3)).max() <= 1e-3
