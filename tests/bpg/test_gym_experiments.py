"""Policy gradients of MLP policies on gymnasium tasks: sampler, reference, experiments, CLI."""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import math

import pytest
import torch

import bq
import tasks
from bpg import choices, cli
from bpg import gym_experiments as gym

HIDDEN = (8,)


@pytest.fixture(scope="module")
def task():
    return gym.make_task("CartPole-v1")


@pytest.fixture
def policy(task):
    return gym.mlp_policy(task, HIDDEN, seed=0)


def test_policy_factory_follows_the_action_space(task):
    policy = gym.mlp_policy(task, HIDDEN, seed=3)
    assert policy.num_parameters == 4 * 8 + 8 + 8 * 2 + 2
    assert torch.equal(policy.theta, gym.mlp_policy(task, HIDDEN, seed=3).theta)
    assert not torch.equal(policy.theta, gym.mlp_policy(task, HIDDEN, seed=4).theta)
    box = gym.mlp_policy(gym.make_task("Pendulum-v1"), HIDDEN, seed=0)
    assert type(box).__name__ == "GaussianMLPPolicy"


def test_sampler_pads_the_runs_to_one_length_with_a_mask(task, policy):
    theta = torch.stack([policy.theta, gym.mlp_policy(task, HIDDEN, seed=1).theta])
    sampler = gym.GymSampler(task, policy, record=[])
    batch = sampler(theta, 3, torch.Generator().manual_seed(0))
    steps, n = batch.steps, policy.num_parameters
    assert batch.scores.shape == (2, 3, n) and batch.returns.shape == (2, 3)
    assert steps.scores.shape[:2] == (2, 3) and steps.scores.shape[-1] == n
    assert steps.mask.shape == steps.scores.shape[:-1]
    lengths = batch.extras["lengths"]
    assert torch.equal(steps.mask.sum(-1), lengths)
    assert steps.horizon == lengths.max().item()
    # CartPole pays 1 per step: the returns are the lengths; padding carries nothing
    assert torch.equal(batch.returns, lengths.double())
    assert (steps.scores[~steps.mask] == 0).all() and (steps.rewards[~steps.mask] == 0).all()
    assert torch.allclose(batch.scores, steps.path_scores)
    assert torch.equal(sampler.record[0][1], lengths)
    # run r's episodes are those of theta[r] from the seeds of (seed, call 0, index r * M + i)
    env = task.make_env()
    for r in range(2):
        policy.theta = theta[r]
        for i, seed in enumerate(tasks.episode_seeds(0, 0, 3, start=3 * r)):
            episode = tasks.run_episode(task, env, policy, seed)
            t = episode["rewards"].shape[0]
            assert torch.equal(steps.scores[r, i, :t], episode["step_scores"])
            assert steps.mask[r, i, :t].all() and not steps.mask[r, i, t:].any()
    # the next call draws the next update's episodes
    assert sampler.calls == 1
    again = sampler(theta, 3, torch.Generator().manual_seed(0))
    assert not torch.equal(again.returns, batch.returns)


def test_reference_gradient_matches_monte_carlo_within_its_stated_error(task, policy):
    ref, se = gym.reference_gradient(
        task, policy, 1_000, torch.Generator().manual_seed(0), chunk=200
    )
    assert ref.shape == (policy.num_parameters,) and (se > 0).all()
    paths = tasks.rollout(task, policy, 500, generator=torch.Generator().manual_seed(1))
    post = bq.pg.MonteCarlo().estimate(paths.scores, paths.returns)
    assert se.norm() < 0.1 * ref.norm()  # a reference worth the name
    z = (ref - post.mean) / (se.square() + post.variance).sqrt()
    # the components are strongly correlated (the errors of both lie mostly along the gradient),
    # so each is compared on its own
    assert z.abs().max() < 4.0


def test_step_fisher_is_the_damped_stepwise_fisher(task, policy):
    paths = tasks.rollout(task, policy, 3, generator=torch.Generator().manual_seed(2))
    steps = gym.step_batch(paths, task)
    dense = gym.step_fisher(steps)
    u = paths.step_scores[paths.mask]
    g = u.T @ u / 3
    expected = g + 1e-3 * g.trace() / g.shape[0] * torch.eye(g.shape[0], dtype=g.dtype)
    assert torch.allclose(torch.as_tensor(dense), expected)
    few = gym.step_batch(paths.first(1), task)
    if few.scores.flatten(-3, -2).shape[0] < policy.num_parameters:  # the low-rank form
        u1 = paths.first(1).step_scores[paths.first(1).mask]
        g1 = u1.T @ u1
        g1 = g1 + 1e-3 * g1.trace() / g1.shape[0] * torch.eye(g1.shape[0], dtype=g1.dtype)
        assert torch.allclose(gym.step_fisher(few).to_dense(), g1)


def test_estimator_factory():
    assert isinstance(gym.make_estimator("mc"), bq.pg.MonteCarlo)
    assert isinstance(gym.make_estimator("mc-baseline"), bq.pg.MonteCarloBaseline)
    assert isinstance(gym.make_estimator("model2"), bq.pg.Model2)
    with pytest.raises(bq.exceptions.InputDataError, match="`estimator`"):
        gym.make_estimator("ppo")
    assert isinstance(gym.make_estimator("bac"), bq.pg.BayesianActorCritic)
    bac = gym.make_estimator("bac", time_limit=500, training=True)
    assert bac.time_limit == 500 and bac.warm_start and bac.max_exact == 1024
    assert gym.make_estimator("bac").time_limit is None
    assert tuple(gym.ESTIMATORS) == cli.GYM_ESTIMATORS  # the CLI's choices


TINY_GRADIENT = dict(
    runs=2,
    sample_sizes=(2, 3),
    hidden_sizes=HIDDEN,
    reference_episodes=1_000,
    reference_chunk=500,
)


@pytest.mark.slow
def test_gym_gradient_json_with_every_estimator(task):
    out = gym.gym_gradient(gym.GymGradientConfig(**TINY_GRADIENT))
    labels = list(gym.ESTIMATORS.values())
    for key in ("cosine", "stderr", "relative_mse", "relative_mse_stderr"):
        assert list(out[key]) == labels
        assert all(len(v) == 2 and all(math.isfinite(x) for x in v) for v in out[key].values())
    assert all(-1 <= c <= 1 for v in out["cosine"].values() for c in v)
    assert out["env"] == "CartPole-v1" and out["sample_sizes"] == [2, 3]
    assert out["reference_episodes"] == 1_000 and out["num_parameters"] == 58
    assert {"how", "stderr_relative"} <= set(out["reference"])
    json.dumps(out, allow_nan=False)
    assert "| MC |" in gym.format_gym_gradient(out)


def test_gym_train_curves_and_threshold(tmp_path):
    config = gym.GymTrainConfig(
        estimators=("mc", "model2"),
        seeds=2,
        sample_size=2,
        num_updates=2,
        hidden_sizes=HIDDEN,
        evaluation_episodes=2,
        threshold=15.0,
    )
    out = gym.gym_train(config)
    assert list(out["curves"]) == ["MC", "Model 2"] and out["threshold"] == 15.0
    for label, c in out["curves"].items():
        assert len(c["return"]) == 2 and len(c["evaluation"]) == 3
        steps = torch.tensor(c["per_seed"]["env_steps"])
        assert steps.shape == (2, 2) and (steps[:, 1] > steps[:, 0]).all()
        hits = out["steps_to_threshold"][label]
        returns = torch.tensor(c["per_seed"]["return"])
        for s in range(2):
            reached = (returns[s] >= 15.0).nonzero()
            assert hits[s] == (steps[s, reached[0, 0]].item() if len(reached) else None)
    json.dumps(out, allow_nan=False)
    gym.plot_gym_train(out, str(tmp_path / "curve.png"))
    assert (tmp_path / "curve.png").stat().st_size > 0
    assert gym.GymTrainConfig().threshold is None  # CartPole-v1's own: 475
    assert gym._threshold(gym.GymTrainConfig()) == 475.0


def test_cli_train_on_a_gym_task(tmp_path, capsys):
    argv = ["train", "--task", "CartPole-v1", "--hidden", "8", "--estimator", "mc-baseline"]
    argv += ["--updates", "2", "--sample-size", "2", "--out", str(tmp_path)]
    assert cli.main(argv) == 0
    record = json.loads((tmp_path / "history.json").read_text())
    assert record["config"]["task"] == "CartPole-v1" and list(record["curves"]) == ["MC-baseline"]
    assert len(record["curves"]["MC-baseline"]["return"]) == 2
    assert (tmp_path / "learning_curve.png").stat().st_size > 0
    assert "MC-baseline" in capsys.readouterr().out


def test_cli_train_with_a_trust_region_step(tmp_path, capsys):
    argv = ["train", "--task", "CartPole-v1", "--hidden", "8", "--estimator", "bac"]
    argv += ["--update", "trust-region", "--updates", "2", "--sample-size", "3"]
    assert cli.main([*argv, "--out", str(tmp_path)]) == 0
    assert capsys.readouterr().err.startswith("bpg: KL radius 0.01 (the default of trust-region)\n")
    record = json.loads((tmp_path / "history.json").read_text())
    assert record["config"]["update"].startswith("TrustRegion (KL radius = learning_rate)")
    assert record["learning_rate"] == {"BAC": 0.01}


def test_cli_train_with_adam(tmp_path, capsys):
    argv = ["train", "--task", "CartPole-v1", "--hidden", "8", "--estimator", "mc-baseline"]
    argv += ["--update", "adam", "--updates", "3", "--sample-size", "3"]
    assert cli.main([*argv, "--out", str(tmp_path)]) == 0
    assert capsys.readouterr().err.startswith("bpg: Adam's rate 0.01 (the preset of CartPole-v1)\n")
    record = json.loads((tmp_path / "history.json").read_text())
    assert record["config"]["update"] == "TorchOptimizer(torch.optim.Adam, lr = learning_rate)"
    assert record["learning_rate"] == {"MC-baseline": 0.01}


def test_adams_first_step_moves_every_parameter_by_its_rate():
    """Whatever the estimate's scale: Adam's first step is its rate times ``g / (|g| + eps)``
    for the posterior mean ``g`` (the signs, but where ``|g|`` is near Adam's ``eps``)."""
    config = gym.GymTrainConfig(
        estimators=("mc-baseline",), seeds=2, sample_size=3, num_updates=1,
        hidden_sizes=HIDDEN, update="adam", learning_rate=0.02,
    )  # fmt: skip
    history, _ = gym.train_estimator(config, "mc-baseline")
    step = history.theta[1] - history.theta[0]
    mean = history.gradient_mean[0]
    expected = 0.02 * mean / (mean.abs() + 1e-8)
    torch.testing.assert_close(step, expected, rtol=1e-6, atol=1e-12)


def test_cli_reproduce_gym_gradient(tmp_path, monkeypatch, capsys):
    tiny = functools.partial(gym.GymGradientConfig, **TINY_GRADIENT, estimators=("mc", "model2"))
    monkeypatch.setattr(gym, "GymGradientConfig", tiny)
    path = tmp_path / "g.json"
    argv = ["reproduce", "gym-gradient", "--env", "CartPole-v1", "--runs", "3", "--json"]
    assert cli.main([*argv, str(path)]) == 0
    out = json.loads(path.read_text())
    assert out["config"]["runs"] == 3 and list(out["cosine"]) == ["MC", "Model 2"]
    assert cli.main([*argv, str(path), "--estimators", "model2", "mc", "model2"]) == 0
    assert list(json.loads(path.read_text())["cosine"]) == ["Model 2", "MC"]
    keys = {"env", "num_parameters", "sample_sizes", "reference_episodes", "cosine", "stderr"}
    assert keys | {"relative_mse", "relative_mse_stderr", "reference", "config"} <= set(out)
    assert all(len(v) == 2 for v in out["relative_mse"].values())
    assert "cosine similarity" in capsys.readouterr().out


def test_sampled_kl_is_zero_at_the_same_policy_and_near_the_exact_kl(task, policy):
    """Schulman's estimator on the batch's own actions: 0 for an unchanged policy, positive
    otherwise, and, on 200 episodes, the exact mean KL of the action laws at the visited states
    (the categorical's sum) to a few per cent."""
    theta = policy.theta.unsqueeze(0)
    batch = gym.GymSampler(task, policy)(theta, 200, None)
    kl = gym.SampledKL(policy)
    assert torch.equal(kl(theta, theta, batch), torch.zeros(1, dtype=torch.float64))
    moved = theta + 0.05 * torch.randn(theta.shape, generator=torch.Generator().manual_seed(1))
    sampled = kl(theta, moved, batch)
    steps, keep = batch.steps, batch.steps.weights > 0
    with torch.no_grad():
        policy.theta = theta[0]
        log_p = policy.logits(steps.observations[0][keep[0]])
        policy.theta = moved[0]
        log_q = policy.logits(steps.observations[0][keep[0]])
    exact = (log_p.exp() * (log_p - log_q)).sum(-1).mean()
    assert sampled.item() > 0
    assert abs(sampled.item() / exact.item() - 1) < 0.05


def test_a_trust_region_run_keeps_every_step_within_the_sampled_kl_radius(task, policy):
    """With ``update="trust-region"`` the steps go through TRPO's backtracking: the sampled KL of
    every step on its own batch is at most the radius; Monte Carlo takes the steps' Fisher."""
    config = gym.GymTrainConfig(
        estimators=("mc-baseline",), seeds=2, sample_size=3, num_updates=3,
        hidden_sizes=HIDDEN, update="trust-region", learning_rate=0.02,
    )  # fmt: skip
    batches = []
    original = gym.GymSampler.__call__

    def keep(self, theta, m, generator):
        batches.append(original(self, theta, m, generator))
        return batches[-1]

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(gym.GymSampler, "__call__", keep)
        history, _ = gym.train_estimator(config, "mc-baseline")
    kl = gym.SampledKL(policy)
    for j, batch in enumerate(batches):
        divergence = kl(history.theta[j], history.theta[j + 1], batch)
        assert (divergence <= 0.02 + 1e-12).all(), (j, divergence)
    assert any(bool((h != history.theta[0]).any()) for h in history.theta[1:])
    with pytest.raises(bq.exceptions.InputDataError, match="`update`"):
        gym.train_estimator(dataclasses.replace(config, update="natural"), "mc")


def test_a_checkpoints_fingerprint_ignores_where_the_episodes_run(task, policy):
    """A run resumes on another episode sampler (the episodes are the same on any of them):
    neither the sampler's backend nor its record and calls enter the fingerprint."""
    here = gym.GymSampler(task, policy, [], tasks.samplers.InProcessSampler(task, policy))
    there = gym.GymSampler(task, policy, None, object(), calls=7)
    assert bq.pg.checkpoint.describe(here) == bq.pg.checkpoint.describe(there)
    assert bq.pg.checkpoint.describe(gym.GymSampler(task, policy, seed=1)) != (
        bq.pg.checkpoint.describe(here)
    )
    evaluation = gym.GymEvaluation(object(), 0, 10)
    assert bq.pg.checkpoint.describe(evaluation) == bq.pg.checkpoint.describe(
        gym.GymEvaluation(None, 0, 10, calls=3)
    )


def test_normalised_step_has_unit_length_even_for_tiny_means():
    mean = torch.tensor([[1e-170, -2e-170], [0.0, 0.0], [3.0, 4.0]], dtype=torch.float64)
    post = bq.pg.GradientPosterior(mean, torch.eye(2, dtype=torch.float64).expand(3, 2, 2))
    step = gym.NormalisedStep().direction(post)
    expected = [[1 / 5**0.5, -2 / 5**0.5], [0.0, 0.0], [0.6, 0.8]]
    assert torch.allclose(step, torch.tensor(expected, dtype=torch.float64))


def test_cli_reproduce_gym_train(tmp_path, monkeypatch, capsys):
    tiny = functools.partial(
        gym.GymTrainConfig, sample_size=2, num_updates=2, hidden_sizes=HIDDEN, threshold=15.0
    )
    monkeypatch.setattr(gym, "GymTrainConfig", tiny)
    path = tmp_path / "t.json"
    argv = ["reproduce", "gym-train", "--env", "CartPole-v1", "--seeds", "2", "--json", str(path)]
    assert cli.main([*argv, "--out", str(tmp_path)]) == 0
    out = json.loads(path.read_text())
    assert out["seeds"] == 2 and "MC" in out["curves"]
    assert "BAC" in out["curves"]
    assert (tmp_path / "gym-train.png").stat().st_size > 0
    assert "median steps to threshold" in capsys.readouterr().out
    argv += ["--estimators", "mc-baseline", "--updates", "3", "--no-plot"]
    assert cli.main(argv) == 0
    out = json.loads(path.read_text())
    assert list(out["curves"]) == ["MC-baseline"] and out["config"]["num_updates"] == 3


def test_an_env_steps_budget_ends_each_estimator_once_every_seed_has_spent_it():
    config = gym.GymTrainConfig(
        estimators=("mc",), seeds=2, sample_size=2, num_updates=50, hidden_sizes=HIDDEN
    )
    full = gym.gym_train(dataclasses.replace(config, num_updates=12))
    steps = torch.tensor(full["curves"]["MC"]["per_seed"]["env_steps"])  # seeds x updates
    budget = int(steps[:, 3].max())  # both seeds have spent it after update 4, not before
    out = gym.gym_train(dataclasses.replace(config, env_steps=budget))
    curve = out["curves"]["MC"]
    first = int((steps >= budget).all(0).nonzero()[0, 0]) + 1
    assert curve["completed"] == first and not out["interrupted"]
    assert curve["per_seed"]["env_steps"] == steps[:, :first].tolist()  # the same updates
    assert out["config"]["env_steps"] == budget
    with pytest.raises(bq.exceptions.InputDataError, match="`env_steps` an integer >= 1"):
        gym.gym_train(dataclasses.replace(config, env_steps=0))


def test_a_discount_reaches_the_per_step_estimators_and_is_refused_by_the_others():
    assert gym.make_estimator("bac", discount=0.9).discount == 0.9
    assert gym.make_estimator("mc-baseline", discount=0.9).discount == 0.9
    for name in ("mc", "model1", "model2"):
        with pytest.raises(bq.exceptions.InputDataError, match="`discount` 1 for the estimator"):
            gym.make_estimator(name, discount=0.9)
    config = gym.GymTrainConfig(estimators=("mc-baseline",), num_updates=1, seeds=1)
    with pytest.raises(bq.exceptions.InputDataError, match=r"`discount` in \(0, 1\]"):
        gym.gym_train(dataclasses.replace(config, discount=0.0))
    with pytest.raises(bq.exceptions.InputDataError, match="estimator 'mc'"):
        gym.gym_train(dataclasses.replace(config, estimators=("mc",), discount=0.9))
    assert "discount" not in gym.train_fingerprint(config, "mc-baseline")  # older checkpoints
    assert (
        gym.train_fingerprint(dataclasses.replace(config, discount=0.9), "bac")["discount"] == 0.9
    )


def test_cli_reproduce_gym_train_takes_the_update_the_budget_and_the_threshold(
    tmp_path, monkeypatch
):
    tiny = functools.partial(gym.GymTrainConfig, sample_size=2, hidden_sizes=HIDDEN)
    monkeypatch.setattr(gym, "GymTrainConfig", tiny)
    path = tmp_path / "t.json"
    argv = ["reproduce", "gym-train", "--env", "Pendulum-v1", "--seeds", "1", "--no-plot"]
    argv += ["--estimators", "mc-baseline", "--update", "adam", "--env-steps", "700"]
    assert cli.main([*argv, "--threshold", "-1200", "--json", str(path)]) == 0
    out = json.loads(path.read_text())
    assert out["config"]["update"] == choices.GYM_UPDATES["adam"].record
    assert out["config"]["env_steps"] == 700 and out["threshold"] == -1200.0
    assert out["config"]["num_updates"] == choices.GYM_MAX_UPDATES
    assert out["curves"]["MC-baseline"]["completed"] == 2  # 200-step episodes, 2 per update
    assert out["median_steps_to_threshold"]["MC-baseline"] == 400


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"workers": -1}, "`workers` an integer >= 0"),
        ({"async_envs": 1.5}, "`async_envs` an integer >= 0"),
        ({"workers": 2, "async_envs": 2}, "not both"),
        ({"address": "auto"}, "`address`"),
        ({"workers": 2, "address": 7}, "`address`"),
    ],
)
def test_train_config_checks_where_the_episodes_run(fields, match):
    config = gym.GymTrainConfig(num_updates=1, seeds=1, **fields)
    with pytest.raises(bq.exceptions.InputDataError, match=match):
        gym.gym_train(config)


def test_the_episode_sampler_follows_the_options(task, policy):
    with gym.episode_sampler(task, policy) as sampler:
        assert isinstance(sampler, tasks.samplers.InProcessSampler)
    with gym.episode_sampler(task, policy, async_envs=2) as sampler:
        assert isinstance(sampler, tasks.samplers.VectorEnvSampler) and sampler.num_envs == 2
    with pytest.raises(bq.exceptions.InputDataError, match="not both"):
        gym.episode_sampler(task, policy, workers=1, async_envs=1)
    with pytest.raises(bq.exceptions.InputDataError, match="`address`"):
        gym.episode_sampler(task, policy, address="auto")


def _surrogate_batch(policy_seed=0):
    config = gym.GymTrainConfig(
        estimators=("mc-baseline",), seeds=2, sample_size=3, num_updates=1, hidden_sizes=HIDDEN
    )
    task = gym.make_task(config.env)
    policy = gym.mlp_policy(task, HIDDEN, seed=policy_seed)
    sampler = gym.GymSampler(task, policy, seed=0)
    theta = torch.stack([policy.theta, 0.5 * policy.theta])
    batch = sampler(theta, 3, None)
    return policy, theta, batch


def test_one_pass_of_the_clipped_surrogate_is_adams_first_step_along_the_posterior_mean():
    policy, theta, batch = _surrogate_batch()
    post = gym.make_estimator("mc-baseline").estimate(batch.steps)
    rule = gym.ClippedSurrogate(policy, rate=0.01, epochs=1, minibatch=10_000, clip=10.0)
    step = rule.step(theta, post, batch)
    # the surrogate's gradient: the mean over the N weighted steps of A_t u_t, A = w / std(w)
    for r, w in enumerate(post.step_weights):
        kept = w[w != 0]
        g = post.mean[r] / (kept.numel() * kept.std())
        expected = 0.01 * g / (g.abs() + 1e-8)  # Adam's first step, its eps 1e-8
        torch.testing.assert_close(step[r], expected, rtol=1e-6, atol=1e-12)
    assert rule.state_dict() == {"calls": 1}
    # more epochs move further on the same batch, deterministically for the same call
    again = gym.ClippedSurrogate(policy, rate=0.01, epochs=3, minibatch=16)
    other = gym.ClippedSurrogate(policy, rate=0.01, epochs=3, minibatch=16)
    torch.testing.assert_close(again.step(theta, post, batch), other.step(theta, post, batch))
    assert (again.step(theta, post, batch) - step).abs().max() > 0  # the next call's shuffles


def test_the_clipped_surrogate_needs_step_weights_and_a_step_estimator():
    policy, theta, batch = _surrogate_batch()
    post = bq.pg.MonteCarlo().estimate(batch)
    with pytest.raises(bq.exceptions.UnsupportedError, match="step weights"):
        gym.ClippedSurrogate(policy).step(theta, post, batch)
    with pytest.raises(bq.exceptions.UnsupportedError, match="needs the batch"):
        gym.ClippedSurrogate(policy).direction(post)
    config = gym.GymTrainConfig(estimators=("mc",), update="clipped-surrogate", num_updates=1)
    with pytest.raises(bq.exceptions.InputDataError, match="among bac and mc-baseline"):
        gym.gym_train(config)
    with pytest.raises(bq.exceptions.InputDataError, match="`epochs`"):
        gym.ClippedSurrogate(policy, epochs=0)


def test_gym_training_with_the_clipped_surrogate_resumes_to_the_uninterrupted_run(tmp_path):
    config = gym.GymTrainConfig(
        estimators=("bac",), seeds=1, sample_size=3, num_updates=4, hidden_sizes=HIDDEN,
        update="clipped-surrogate",
    )  # fmt: skip
    full, _ = gym.train_estimator(config, "bac")
    steps = [b - a for a, b in itertools.pairwise(full.theta)]
    assert all(bool(step.abs().max() > 0) for step in steps)  # every update moved the policy
    checkpoint = tmp_path / "run.pt"

    def stop(j, history):
        if j == 1:
            raise KeyboardInterrupt

    part, _ = gym.train_estimator(config, "bac", callback=stop, checkpoint=checkpoint)
    assert part.interrupted and part.completed == 2
    resumed, _ = gym.train_estimator(config, "bac", checkpoint=checkpoint, resume=True)
    torch.testing.assert_close(torch.stack(resumed.theta), torch.stack(full.theta), rtol=0, atol=0)


def test_the_sampled_surrogate_weighs_the_ratios_by_the_centred_returns_to_go():
    policy, theta, batch = _surrogate_batch()
    surrogate = gym.SampledSurrogate(policy)
    assert torch.equal(surrogate(theta, theta, batch), torch.zeros(2, dtype=torch.float64))
    new = theta + 0.05 * torch.randn(theta.shape, generator=torch.Generator().manual_seed(1)).to(
        theta.dtype
    )
    got = surrogate(theta, new, batch)
    steps, mask = batch.steps, batch.steps.weights > 0
    g = steps.returns_to_go()
    for r in range(2):  # written out with the policy's log-probabilities
        x, a = steps.observations[r][mask[r]], batch.extras["actions"][r][mask[r]]
        policy.theta = theta[r]
        before = policy.log_prob(x, a)
        policy.theta = new[r]
        ratio = (policy.log_prob(x, a) - before).exp()
        centred = g[r][mask[r]] - g[r][mask[r]].mean()
        torch.testing.assert_close(got[r], ((ratio - 1) * centred).mean())
    # a step along the posterior mean of REINFORCE improves it; against it, not
    mean = gym.make_estimator("mc-baseline").estimate(steps).mean
    up = theta + 1e-3 * mean / mean.norm(dim=-1, keepdim=True)
    down = theta - 1e-3 * mean / mean.norm(dim=-1, keepdim=True)
    assert (surrogate(theta, up, batch) > 0).all() and (surrogate(theta, down, batch) < 0).all()


def test_the_budget_schedule_falls_linearly_with_the_steps_the_slowest_run_took():
    lengths = [torch.tensor([[10, 20], [5, 5]]), torch.tensor([[30, 40], [15, 15]])]
    record = [(None, n) for n in lengths]  # (returns, lengths) per update, runs x M
    schedule = gym.BudgetSchedule(record, env_steps=100)
    assert schedule(0) == 1.0  # nothing taken before the first update
    assert schedule(1) == 1.0 - 10 / 100  # the second run had taken 10, the first 30
    assert schedule(2) == 1.0 - 40 / 100  # 10 + 30 against 30 + 70
    assert gym.BudgetSchedule(record, env_steps=20)(2) == 0.0  # floored past the budget
    over_updates = gym.BudgetSchedule(record, num_updates=4)  # without a budget of steps
    assert [over_updates(j) for j in range(6)] == [1.0, 0.75, 0.5, 0.25, 0.0, 0.0]
    config = gym.GymTrainConfig(estimators=("mc",), num_updates=1, seeds=1, decay=1)
    with pytest.raises(bq.exceptions.InputDataError, match="`decay` True or False"):
        gym.gym_train(config)
    decaying = gym.train_fingerprint(dataclasses.replace(config, decay=True), "mc")
    assert decaying["num_updates"] == 1 and decaying["env_steps"] is None  # a resume keeps them


def test_a_decaying_rate_shortens_each_later_step_by_its_budgets_share():
    config = gym.GymTrainConfig(
        estimators=("mc-baseline",), seeds=1, sample_size=2, num_updates=40, hidden_sizes=HIDDEN,
        update="normalised", env_steps=400, decay=True,
    )  # fmt: skip
    history, records = gym.train_estimator(config, "mc-baseline")
    spent = records["lengths"].sum(-1)[:, 0].cumsum(0)  # after each update
    steps = torch.stack(history.theta).diff(dim=0)[:, 0].norm(dim=-1)
    expected = 0.1 * (1 - torch.cat([torch.zeros(1), spent[:-1].double()]) / 400).clamp_min(0)
    torch.testing.assert_close(steps, expected.to(steps.dtype), rtol=1e-9, atol=1e-12)
    assert "decay" not in gym.train_fingerprint(dataclasses.replace(config, decay=False), "mc")
