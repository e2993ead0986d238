"""Algorithm 2: update rules, schedules, the loop, adaptive sample sizes and checkpoints."""

from __future__ import annotations

import os
import signal

import hypothesis.strategies as st
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis.extra.numpy import arrays

import bq
import policies
import tasks

F64 = torch.float64


def posterior(mean, cov, fisher=None, prior=None):
    return bq.pg.GradientPosterior(
        torch.tensor(mean, dtype=F64),
        torch.tensor(cov, dtype=F64),
        None if fisher is None else torch.tensor(fisher, dtype=F64),
        prior_variance=None if prior is None else torch.tensor(prior, dtype=F64),
    )


def test_update_rules():
    post = posterior([1.0, -2.0], [[0.5, 0.1], [0.1, 2.0]], fisher=[[2.0, 0.0], [0.0, 4.0]])
    torch.testing.assert_close(bq.pg.Conventional().direction(post), post.mean)
    torch.testing.assert_close(
        bq.pg.Natural().direction(post), torch.tensor([0.5, -0.5], dtype=F64)
    )
    torch.testing.assert_close(
        bq.pg.Natural(scale_by_determinant=True).direction(post),
        8.0 * torch.tensor([0.5, -0.5], dtype=F64),
    )
    # BPG-var with the journal's unit-scale prior: [(1 + n) I - Cov] / (1 + n) times the mean
    expected = (3 * torch.eye(2, dtype=F64) - post.covariance) @ post.mean / 3
    torch.testing.assert_close(bq.pg.VarianceScaled().direction(post), expected)
    scaled = posterior([1.0, -2.0], [[0.5, 0.1], [0.1, 2.0]], prior=[3.0, 3.0])
    torch.testing.assert_close(bq.pg.VarianceScaled().direction(scaled), expected)
    snr = bq.pg.SignalToNoise().direction(post)
    torch.testing.assert_close(snr, torch.tensor([1.0 / 1.5, -2.0 * 4.0 / 6.0], dtype=F64))


@given(
    mean=arrays(np.float64, (3, 4), elements=st.floats(-1e3, 1e3, allow_subnormal=False)),
    root=arrays(np.float64, (3, 4, 4), elements=st.floats(-3, 3)),
    radius=st.floats(1e-6, 1.0),
)
@settings(max_examples=40, deadline=None, derandomize=True)
def test_a_trust_region_step_meets_its_kl_radius(mean, root, radius):
    """Its KL model, half the step's squared Fisher norm, is the radius for every nonzero mean;
    the step is the natural gradient's direction; a zero mean gives no step."""
    mean, root = torch.from_numpy(mean), torch.from_numpy(root)
    mean[0] = 0.0  # no step
    fisher = root @ root.mT + 0.1 * torch.eye(4, dtype=F64)
    post = bq.pg.GradientPosterior(mean, fisher, fisher, 10)
    step = bq.pg.TrustRegion(radius).direction(post)
    kl = 0.5 * (step.unsqueeze(-2) @ fisher @ step.unsqueeze(-1)).squeeze((-2, -1))
    assert (step[0] == 0).all()
    nonzero = mean.abs().amax(-1) > 1e-150  # g^T G^-1 g far above the underflow
    torch.testing.assert_close(kl[nonzero], torch.full_like(kl[nonzero], radius), rtol=1e-8, atol=0)
    natural = torch.linalg.solve(fisher, mean.unsqueeze(-1)).squeeze(-1)
    cosine = (step * natural).sum(-1) / (step.norm(dim=-1) * natural.norm(dim=-1))
    torch.testing.assert_close(cosine[nonzero], torch.ones_like(cosine[nonzero]))


def test_the_uncertainty_aware_rule_shrinks_the_most_uncertain_directions_to_the_kth():
    """Against the closed form on a known eigenbasis: the components along the ``k`` largest
    eigenvalues scaled by ``sqrt(lambda_k / lambda_i)``, the rest kept; then the base rule."""
    q = torch.linalg.qr(torch.randn(6, 6, generator=torch.Generator().manual_seed(3), dtype=F64)).Q
    values = torch.tensor([16.0, 9.0, 4.0, 1.0, 0.25, 0.01], dtype=F64)
    cov = (q * values) @ q.mT
    mean = torch.tensor([[1.0, -2.0, 0.5, 3.0, -1.0, 2.0], [0.0] * 6], dtype=F64)
    fisher = torch.eye(6, dtype=F64).expand(2, 6, 6)
    post = bq.pg.GradientPosterior(mean, cov.expand(2, 6, 6), fisher, 10)
    along = mean @ q  # components in the eigenbasis
    factor = torch.tensor([(4 / 16) ** 0.5, (4 / 9) ** 0.5, 1.0, 1.0, 1.0, 1.0], dtype=F64)
    expected = (along * factor) @ q.mT
    rule = bq.pg.UncertaintyAware(rank=3)
    torch.testing.assert_close(rule.shrunk_mean(post), expected, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(rule.direction(post), expected, rtol=1e-10, atol=1e-12)
    natural = bq.pg.UncertaintyAware(bq.pg.TrustRegion(0.02), rank=3).direction(post)
    torch.testing.assert_close(natural, bq.pg.TrustRegion(0.02).direction(post.with_mean(expected)))
    # the eigenpairs from the operator's products only, the lazy covariance of a GradientPosterior
    lazy = bq.pg.GradientPosterior(mean, post.covariance_operator, fisher, 10)
    torch.testing.assert_close(rule.shrunk_mean(lazy), expected, rtol=1e-10, atol=1e-12)
    values_found, _ = bq.pg.updates.top_eigenpairs(cov, 3)
    torch.testing.assert_close(values_found, values[:3])
    with pytest.raises(bq.exceptions.InputDataError, match="`rank`"):
        bq.pg.UncertaintyAware(rank=1)
    with pytest.raises(bq.exceptions.UnsupportedError, match="`base`"):
        bq.pg.UncertaintyAware("adam")
    with pytest.raises(bq.exceptions.InputDataError, match="a mean of shape"):
        post.with_mean(torch.zeros(6, dtype=F64))


def test_the_uncertainty_aware_rule_keeps_the_directions_a_low_rank_covariance_lacks():
    """A Monte Carlo covariance of M - 1 = 2 directions and rank 5: the two are shrunk to the
    smaller's uncertainty, the four it lacks keep the mean's components."""
    q = torch.linalg.qr(torch.randn(6, 6, generator=torch.Generator().manual_seed(4), dtype=F64)).Q
    cov = (q[:, :2] * torch.tensor([9.0, 1.0], dtype=F64)) @ q[:, :2].mT
    mean = torch.tensor([[1.0, -2.0, 0.5, 3.0, -1.0, 2.0]], dtype=F64)
    post = bq.pg.GradientPosterior(mean, cov.unsqueeze(0), None, 3)
    along = mean @ q
    expected = (along * torch.tensor([1 / 3, 1.0, 1.0, 1.0, 1.0, 1.0], dtype=F64)) @ q.mT
    shrunk = bq.pg.UncertaintyAware(rank=5).shrunk_mean(post)
    torch.testing.assert_close(shrunk, expected, rtol=1e-8, atol=1e-10)
    with pytest.raises(bq.exceptions.InputDataError, match="with its base rule's"):
        adam = bq.pg.TorchOptimizer(lambda p: torch.optim.Adam(p, lr=0.1))
        bq.pg.UncertaintyAware(adam).load_state_dict({})


def test_the_uncertainty_aware_rule_carries_its_bases_state(tmp_path):
    """With Adam as the base, a resumed run continues Adam's moments: the uninterrupted path."""
    adam = lambda: bq.pg.TorchOptimizer(lambda p: torch.optim.Adam(p, lr=0.05))  # noqa: E731
    kwargs = dict(learning_rate=1.0, schedule=bq.pg.ConstantSchedule(), num_updates=6)
    full = optimize(update=bq.pg.UncertaintyAware(adam(), rank=2), **kwargs)
    checkpoint = tmp_path / "state.pt"

    def interrupt(j, history):
        if j == 3:
            raise KeyboardInterrupt

    rule = bq.pg.UncertaintyAware(adam(), rank=2)
    optimize(update=rule, checkpoint=checkpoint, checkpoint_every=1, callback=interrupt, **kwargs)
    assert set(rule.state_dict()) == {"base"}
    resumed = optimize(
        update=bq.pg.UncertaintyAware(adam(), rank=2), checkpoint=checkpoint, resume=True, **kwargs
    )
    torch.testing.assert_close(torch.stack(resumed.theta), torch.stack(full.theta))
    assert bq.pg.UncertaintyAware(rank=2).state_dict() == {}


def test_a_trust_region_step_refuses_a_bad_radius_and_a_posterior_without_fisher():
    for bad in (0.0, -1.0, float("nan"), float("inf"), "0.1"):
        with pytest.raises(bq.exceptions.InputDataError, match="`max_kl`"):
            bq.pg.TrustRegion(bad)
    no_fisher = bq.pg.GradientPosterior(
        torch.ones(1, 2, dtype=F64), torch.eye(2, dtype=F64), None, 5
    )
    with pytest.raises(bq.exceptions.InputDataError, match="no Fisher information"):
        bq.pg.TrustRegion().direction(no_fisher)


def test_schedules():
    assert bq.pg.HarmonicSchedule()(0) == 1.0
    assert bq.pg.HarmonicSchedule()(20) == pytest.approx(0.5)
    assert bq.pg.ConstantSchedule()(99) == 1.0


def test_direction_confidence():
    sure = posterior([3.0, 0.0], [[0.01, 0.0], [0.0, 0.01]])
    unsure = posterior([0.1, 0.0], [[1.0, 0.0], [0.0, 1.0]])
    assert sure.direction_confidence() > 10 > unsure.direction_confidence()


class BanditSampler:
    """Gaussian bandit policies N(theta1, theta2^2) on r(a) = -(a - 2)^2."""

    task = tasks.Bandit(
        lambda a: -(a[..., 0] - 2.0).square(), lambda p: -((p.mean - 2.0).square() + p.std.square())
    )

    def policy(self, theta):
        return policies.GaussianBanditPolicy(theta[..., 0], theta[..., 1])

    def __call__(self, theta, num_paths, generator):
        paths = tasks.rollout(self.task, self.policy(theta), num_paths, generator=generator)
        return bq.pg.PathBatch(paths.scores, paths.returns, extras=paths)

    def evaluate(self, theta):
        with torch.no_grad():
            return self.task.expected_return(self.policy(theta))

    def fisher(self, theta, batch):
        return self.policy(theta).fisher_information()


def optimize(estimator=None, **kwargs):
    sampler = BanditSampler()
    args = dict(
        num_updates=30,
        sample_size=20,
        learning_rate=torch.tensor([0.2, 0.02]),
        fisher=sampler.fisher,
        evaluate=sampler.evaluate,
        generator=torch.Generator().manual_seed(0),
    )
    args.update(kwargs)
    theta = torch.tensor([[0.0, 1.0]] * 8, dtype=F64)
    return bq.pg.optimize(sampler, estimator or bq.pg.Model2(), theta, **args)


@pytest.mark.parametrize("estimator", [bq.pg.Model1(), bq.pg.Model2(), bq.pg.MonteCarlo()])
def test_ascent_moves_the_mean_to_the_optimum(estimator):
    history = optimize(estimator)
    returns = torch.stack(history.expected_return)
    assert returns.shape == (31, 8) and history.completed == 30
    assert (returns[-1] > returns[0] + 3.0).all()  # from -5 towards the optimum -std^2
    assert (torch.stack(history.theta)[-1, :, 0] - 2.0).abs().max() < 0.3


def test_descent_on_costs_goes_the_other_way():
    history = optimize(maximize=False, num_updates=3, learning_rate=torch.tensor([0.05, 0.005]))
    returns = torch.stack(history.expected_return)
    assert (returns[-1] < returns[0]).all()


def test_non_finite_parameters_are_reported():
    with pytest.raises(FloatingPointError, match="lower the learning rate"):
        optimize(learning_rate=torch.tensor([1e308, 0.0], dtype=F64), num_updates=3)


def test_adaptive_sample_size_stops_when_the_direction_is_clear():
    rule = bq.pg.AdaptiveSampleSize(initial=5, increment=5, max_paths=40, z=1.645)
    history = optimize(sample_size=rule, num_updates=10)
    used = torch.stack(history.num_paths)
    assert used.shape == (10, 8) and (used >= 5).all() and (used <= 40).all()
    assert used.double().mean() < 40  # far from the optimum the gradient's direction is clear


def test_diagonal_covariance_keeps_the_variances_and_changes_nothing_else():
    full = optimize(num_updates=4)
    diagonal = optimize(num_updates=4, covariance="diagonal")
    for a, b in zip(full.gradient_covariance, diagonal.gradient_covariance, strict=True):
        assert a.shape == (8, 2, 2) and b.shape == (8, 2)
        torch.testing.assert_close(a.diagonal(dim1=-2, dim2=-1).clamp_min(0), b)
    torch.testing.assert_close(torch.stack(full.theta), torch.stack(diagonal.theta))
    with pytest.raises(bq.exceptions.InputDataError, match="`covariance`"):
        optimize(num_updates=1, covariance="lazy")


def test_checkpoint_resume_continues_to_the_same_result(tmp_path):
    full = optimize(num_updates=12)
    checkpoint = tmp_path / "state.pt"

    def interrupt(j, history):
        if j == 6:  # killed during update 7; the last checkpoint is after update 4
            raise KeyboardInterrupt

    partial = optimize(
        num_updates=12, checkpoint=checkpoint, checkpoint_every=4, callback=interrupt
    )
    assert partial.interrupted and partial.completed == 7
    resumed = optimize(num_updates=12, checkpoint=checkpoint, resume=True)
    assert resumed.completed == 12 and not resumed.interrupted
    torch.testing.assert_close(torch.stack(resumed.theta), torch.stack(full.theta))
    torch.testing.assert_close(
        torch.stack(resumed.expected_return), torch.stack(full.expected_return)
    )


def test_until_ends_the_loop_early_on_the_same_path(tmp_path):
    full = optimize(num_updates=12)
    seen = []

    def five_done(history):
        seen.append(history.completed)
        return history.completed >= 5

    checkpoint = tmp_path / "state.pt"
    early = optimize(num_updates=12, until=five_done, checkpoint=checkpoint, checkpoint_every=4)
    assert early.completed == 5 and not early.interrupted and seen == [0, 1, 2, 3, 4, 5]
    torch.testing.assert_close(torch.stack(early.theta), torch.stack(full.theta[:6]))
    # the end is saved although 5 is no multiple of 4; a resume asks `until` first
    again = optimize(num_updates=12, until=five_done, checkpoint=checkpoint, resume=True)
    assert again.completed == 5
    longer = optimize(num_updates=12, checkpoint=checkpoint, resume=True)
    torch.testing.assert_close(torch.stack(longer.theta), torch.stack(full.theta))
    none = optimize(num_updates=12, until=lambda history: True)
    assert none.completed == 0 and len(none.theta) == 1
    with pytest.raises(bq.exceptions.UnsupportedError, match="`until`"):
        optimize(num_updates=1, until=5)


class CountingSampler(BanditSampler):
    """A sampler with a state: the ``k``-th call draws from a generator seeded by ``k`` (the
    loop's generator unused), as the gym sampler seeds its episodes by its calls."""

    def __init__(self):
        self.calls = 0

    def __call__(self, theta, num_paths, generator):
        self.calls += 1
        return super().__call__(theta, num_paths, torch.Generator().manual_seed(self.calls))

    def state_dict(self):
        return {"calls": self.calls}

    def load_state_dict(self, state):
        self.calls = state["calls"]


def _counting_run(**kwargs):
    sampler = CountingSampler()
    theta = torch.tensor([[0.0, 1.0]] * 3, dtype=F64)
    rates = torch.tensor([0.2, 0.02])
    return bq.pg.optimize(
        sampler, bq.pg.Model2(), theta, num_updates=8, sample_size=10, learning_rate=rates, **kwargs
    )


def test_a_stateful_samplers_state_is_checkpointed_and_restored(tmp_path):
    """A sampler with ``state_dict`` / ``load_state_dict`` resumes where it was: without its
    state a resumed run would repeat the first draws."""
    full = _counting_run()
    checkpoint = tmp_path / "state.pt"

    def interrupt(j, history):
        if j == 4:
            raise KeyboardInterrupt

    cut = _counting_run(checkpoint=checkpoint, checkpoint_every=2, callback=interrupt)
    assert cut.interrupted and cut.completed == 5
    state = torch.load(checkpoint, weights_only=True)
    assert state["format"] == bq.pg.checkpoint.CHECKPOINT_FORMAT
    assert state["states"] == {"sampler": {"calls": 5}}  # Model 2 keeps no state
    resumed = _counting_run(checkpoint=checkpoint, resume=True)
    for a, b in zip(resumed.theta, full.theta, strict=True):
        assert torch.equal(a, b)
    # a checkpoint without the sampler's state is another run's
    del state["states"]["sampler"]
    torch.save(state, checkpoint)
    with pytest.raises(bq.exceptions.InputDataError, match="holds the states of"):
        _counting_run(checkpoint=checkpoint, resume=True)


def test_a_checkpoint_of_the_previous_layout_still_resumes(tmp_path):
    """Written before the parts' states were kept (version 2): read as one without states."""
    full = optimize(num_updates=6)
    checkpoint = tmp_path / "state.pt"
    optimize(num_updates=3, checkpoint=checkpoint)
    state = torch.load(checkpoint, weights_only=True)
    state["format"] = bq.pg.checkpoint.PREVIOUS_FORMAT
    del state["states"]
    torch.save(state, checkpoint)
    resumed = optimize(num_updates=6, checkpoint=checkpoint, resume=True)
    for a, b in zip(resumed.theta, full.theta, strict=True):
        assert torch.equal(a, b)


def test_resume_needs_a_checkpoint(tmp_path):
    with pytest.raises(FileNotFoundError, match="No checkpoint"):
        optimize(checkpoint=tmp_path / "missing.pt", resume=True)


# --- torch.optim as the update rule ------------------------------------------------------------
def test_a_torch_optimiser_takes_the_step_from_the_posterior_mean():
    """SGD at rate b steps b times the mean (an ascent step); Adam's first step is its rate
    times the mean's signs; the runs of a batch stay independent."""
    mean = torch.tensor([[1.0, -2.0, 0.5], [-3.0, 0.25, 4.0]], dtype=F64)
    post = bq.pg.GradientPosterior(mean, torch.eye(3, dtype=F64).expand(2, 3, 3))
    sgd = bq.pg.TorchOptimizer(lambda p: torch.optim.SGD(p, lr=0.1))
    torch.testing.assert_close(sgd.direction(post), 0.1 * mean)
    adam = bq.pg.TorchOptimizer(lambda p: torch.optim.Adam(p, lr=0.01))
    torch.testing.assert_close(adam.direction(post), 0.01 * mean.sign(), rtol=1e-6, atol=0)
    second = adam.direction(bq.pg.GradientPosterior(torch.stack([mean[0], 0 * mean[1]]), None))
    alone = bq.pg.TorchOptimizer(lambda p: torch.optim.Adam(p, lr=0.01))
    alone.direction(bq.pg.GradientPosterior(mean[:1], None))
    torch.testing.assert_close(
        second[0], alone.direction(bq.pg.GradientPosterior(mean[:1], None))[0]
    )


def test_a_torch_optimiser_refuses_what_it_cannot_serve():
    with pytest.raises(bq.exceptions.UnsupportedError, match="`factory`"):
        bq.pg.TorchOptimizer("adam")
    post = bq.pg.GradientPosterior(torch.ones(1, 2, dtype=F64), None)
    with pytest.raises(bq.exceptions.UnsupportedError, match=r"torch\.optim\.Optimizer"):
        bq.pg.TorchOptimizer(lambda p: p).direction(post)
    decayed = bq.pg.TorchOptimizer(lambda p: torch.optim.AdamW(p, lr=0.1, weight_decay=0.01))
    with pytest.raises(bq.exceptions.InputDataError, match="weight decay"):
        decayed.direction(post)
    rule = bq.pg.TorchOptimizer(lambda p: torch.optim.SGD(p, lr=0.1))
    rule.direction(post)
    with pytest.raises(bq.exceptions.InputDataError, match="the first call's"):
        rule.direction(bq.pg.GradientPosterior(torch.ones(2, 2, dtype=F64), None))


def test_a_torch_optimisers_state_is_checkpointed_and_resumed(tmp_path):
    """Adam's moments are the rule's state: a run cut after 5 updates and resumed ends where
    the uninterrupted run ends, bit for bit."""

    def run(**kwargs):
        rule = bq.pg.TorchOptimizer(lambda p: torch.optim.Adam(p, lr=0.05))
        return optimize(
            num_updates=10, update=rule, learning_rate=1.0, schedule=bq.pg.ConstantSchedule(),
            **kwargs,
        )  # fmt: skip

    full = run()
    checkpoint = tmp_path / "adam.pt"

    def interrupt(j, history):
        if j == 4:
            raise KeyboardInterrupt

    assert run(checkpoint=checkpoint, checkpoint_every=3, callback=interrupt).completed == 5
    state = torch.load(checkpoint, weights_only=True)["states"]["update"]
    assert set(state) == {"shadow", "optimizer"}
    resumed = run(checkpoint=checkpoint, resume=True)
    for a, b in zip(resumed.theta, full.theta, strict=True):
        assert torch.equal(a, b)
    assert not torch.equal(full.theta[-1], full.theta[0])


def test_a_resumed_optimisers_state_is_not_the_snapshots(tmp_path):
    """Resumed, interrupted again during its first update (after the step, in the evaluation)
    and resumed once more, an Adam run still ends where the uninterrupted one does: the state
    loaded from a checkpoint is a copy, which the optimiser may change in place."""
    sampler = BanditSampler()

    class Evaluation:  # one description in every run's fingerprint
        stop = False

        def __call__(self, theta):
            if self.stop:
                self.stop = False
                raise KeyboardInterrupt
            return sampler.evaluate(theta)

    evaluation = Evaluation()

    def run(**kwargs):
        rule = bq.pg.TorchOptimizer(lambda p: torch.optim.Adam(p, lr=0.05))
        return optimize(
            num_updates=8, update=rule, learning_rate=1.0, schedule=bq.pg.ConstantSchedule(),
            evaluate=evaluation, **kwargs,
        )  # fmt: skip

    full = run()
    checkpoint = tmp_path / "adam.pt"

    def interrupt(j, history):
        if j == 2:
            raise KeyboardInterrupt

    assert run(checkpoint=checkpoint, callback=interrupt).completed == 3
    evaluation.stop = True  # the evaluation of update 4, after its step
    cut = run(checkpoint=checkpoint, resume=True)
    assert cut.interrupted and cut.completed == 3
    resumed = run(checkpoint=checkpoint, resume=True)
    for a, b in zip(resumed.theta, full.theta, strict=True):
        assert torch.equal(a, b)


def test_a_torch_optimiser_loaded_with_the_empty_state_starts_afresh():
    post = bq.pg.GradientPosterior(torch.tensor([[1.0, -1.0]], dtype=F64), None)
    rule = bq.pg.TorchOptimizer(lambda p: torch.optim.Adam(p, lr=0.1))
    first = rule.direction(post)
    rule.direction(post)
    rule.load_state_dict({})  # what a checkpoint of update 0 holds
    torch.testing.assert_close(rule.direction(post), first)
    with pytest.raises(bq.exceptions.InputDataError, match="maximize=False"):
        bq.pg.TorchOptimizer(lambda p: torch.optim.SGD(p, lr=0.1, maximize=True)).direction(post)


def test_a_line_searchs_fractions_are_checked():
    class Bad(bq.pg.LineSearch):
        def __init__(self, value):
            self.value = value

        def factor(self, theta, step, batch):
            return self.value

    for value, match in (
        (torch.ones(3), "one fraction per run"),
        (torch.full((8,), 2.0), r"\[0, 1\]"),
    ):
        with pytest.raises(bq.exceptions.InputDataError, match=match):
            optimize(num_updates=1, line_search=Bad(value))


@pytest.mark.skipif(not hasattr(signal, "SIGINT"), reason="needs SIGINT")
def test_a_ctrl_c_during_a_checkpoints_write_waits_for_the_whole_file(tmp_path, monkeypatch):
    """The signal arrives inside torch.save: the file is written whole, then the interrupt."""
    from bq.pg import checkpoint as module

    real = torch.save

    def interrupted_save(obj, file):
        os.kill(os.getpid(), signal.SIGINT)  # delivered at once, inside the write
        real(obj, file)

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        monkeypatch.setattr(module.torch, "save", interrupted_save)
        path = tmp_path / "state.pt"
        snapshot = module.Snapshot(0, None, torch.get_rng_state(), {})
        with pytest.raises(KeyboardInterrupt):
            module.save(path, snapshot, bq.pg.History(), {"config": None})
        monkeypatch.setattr(module.torch, "save", real)
        assert torch.load(path, weights_only=True)["update"] == 0  # whole, readable
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, previous)
