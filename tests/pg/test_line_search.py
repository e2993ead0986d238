"""The line searches of ``bq.pg.optimize``: TRPO's backtracking on a policy divergence."""

from __future__ import annotations

import math

import pytest
import torch

import bq
import policies
import tasks

F64 = torch.float64


def half_square(theta, new_theta, batch):
    """A divergence with a closed form: half the squared distance of the parameters."""
    return 0.5 * (new_theta - theta).square().sum(-1)


def test_each_run_keeps_the_first_halving_within_the_radius():
    search = bq.pg.KLBacktracking(half_square, max_kl=0.01)
    theta = torch.zeros(4, 3, dtype=F64)
    lengths = torch.tensor([0.1, 0.5, 3.0, 1e6], dtype=F64)  # KL model 0.005, 0.125, 4.5, huge
    step = torch.zeros(4, 3, dtype=F64)
    step[:, 0] = lengths
    factor = search.factor(theta, step, batch=None)
    # 0.1 is within; 0.5 needs 1/4 (1/2 gives 0.031); 3 needs 1/32; 1e6 never within 10 halvings
    expected = torch.tensor([1.0, 0.25, 1.0 / 32.0, 0.0], dtype=F64)
    torch.testing.assert_close(factor, expected, rtol=0, atol=0)
    kept = half_square(theta, theta + factor.unsqueeze(-1) * step, None)
    assert (kept <= 0.01).all()
    for k, length in enumerate(lengths[:3].tolist()):  # the largest fraction within the radius
        fraction = expected[k].item()
        assert fraction == 1.0 or 0.5 * (2 * fraction * length) ** 2 > 0.01
        assert math.isclose(kept[k].item(), 0.5 * (fraction * length) ** 2)


def test_with_a_surrogate_a_fraction_must_also_improve_it():
    """A surrogate that improves only for steps shorter than 0.3 in the first coordinate: the
    runs halve past the radius until it does, and a run whose surrogate never improves takes no
    step."""

    def improvement(theta, new_theta, batch):
        moved = (new_theta - theta)[:, 0]
        return torch.where(moved.abs() < 0.3, moved.abs(), -moved.abs())

    search = bq.pg.KLBacktracking(half_square, max_kl=0.5, surrogate=improvement)
    theta = torch.zeros(3, 2, dtype=F64)
    step = torch.tensor([[0.2, 0.0], [1.0, 0.0], [0.0, 0.5]], dtype=F64)
    factor = search.factor(theta, step, batch=None)
    # 0.2 is within both; 1.0 is within the radius (KL 0.5) but needs 1/4 for the surrogate;
    # the third moves no first coordinate: no improvement at any fraction, no step
    torch.testing.assert_close(factor, torch.tensor([1.0, 0.25, 0.0], dtype=F64), rtol=0, atol=0)
    with pytest.raises(bq.exceptions.UnsupportedError, match="`surrogate`"):
        bq.pg.KLBacktracking(half_square, surrogate=3)
    with pytest.raises(bq.exceptions.NumericalError, match="surrogate improvement"):
        nan = bq.pg.KLBacktracking(half_square, surrogate=lambda t, n, b: t[:, 0] * math.nan)
        nan.factor(theta, step, batch=None)


def test_bad_arguments_and_divergences_are_refused():
    for kwargs, name in (
        ({"max_kl": 0.0}, "max_kl"),
        ({"max_kl": float("nan")}, "max_kl"),
        ({"shrink": 1.0}, "shrink"),
        ({"shrink": 0.0}, "shrink"),
        ({"max_halvings": -1}, "max_halvings"),
    ):
        with pytest.raises(bq.exceptions.InputDataError, match=f"`{name}`"):
            bq.pg.KLBacktracking(half_square, **kwargs)
    with pytest.raises(bq.exceptions.UnsupportedError, match="`kl`"):
        bq.pg.KLBacktracking("not callable")
    theta = torch.zeros(2, 3, dtype=F64)
    with pytest.raises(bq.exceptions.InputDataError, match="one divergence per run"):
        bq.pg.KLBacktracking(lambda a, b, batch: torch.zeros(3)).factor(theta, theta, None)
    with pytest.raises(bq.exceptions.NumericalError, match="not finite"):
        nan = bq.pg.KLBacktracking(lambda a, b, batch: torch.full((2,), math.nan))
        nan.factor(theta, theta + 1, None)


def test_optimize_takes_the_line_searchs_fraction_of_each_step():
    """On Table 2's bandit, with the fraction fixed at 1/4: every step is a quarter of the
    unsearched one from the same parameters (one update, so the same paths)."""

    class Quarter(bq.pg.LineSearch):
        def factor(self, theta, step, batch):
            assert isinstance(batch, bq.pg.PathBatch) and batch.scores.shape[:-2] == (3,)
            return torch.full(theta.shape[:-1], 0.25, dtype=theta.dtype)

    bandit = tasks.Bandit(lambda a: -(a[..., 0] - 2.0).square())

    def sampler(theta, m, generator):
        policy = policies.GaussianBanditPolicy(theta[..., 0], theta[..., 1])
        paths = tasks.rollout(bandit, policy, m, generator=generator)
        return bq.pg.PathBatch(paths.scores, paths.returns)

    theta = torch.tensor([[0.0, 1.0]] * 3, dtype=F64)
    runs = [
        bq.pg.optimize(
            sampler, bq.pg.MonteCarlo(), theta, num_updates=1, sample_size=20,
            learning_rate=0.1, generator=torch.Generator().manual_seed(0), line_search=search,
        )
        for search in (None, Quarter())
    ]  # fmt: skip
    full, quarter = (run.theta[1] - theta for run in runs)
    torch.testing.assert_close(quarter, 0.25 * full)
    with pytest.raises(bq.exceptions.UnsupportedError, match="`line_search`"):
        bq.pg.optimize(
            sampler, bq.pg.MonteCarlo(), theta, num_updates=1, sample_size=5,
            learning_rate=0.1, line_search=half_square,
        )  # fmt: skip
