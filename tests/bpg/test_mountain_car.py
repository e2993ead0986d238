"""The journal's mountain-car experiment: the feature policy, the sampler, a tiny run."""

from __future__ import annotations

import json
import math

import pytest
import torch

import bq
import tasks
from bpg import mountain_car as mc
from bq.exceptions import InputDataError
from tasks.mountain_car import grid_features


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_policy_is_the_softmax_of_the_features():
    theta = torch.randn(48, dtype=torch.float64, generator=_gen(0))
    policy = mc.FeatureSoftmaxPolicy(theta=theta)
    states = torch.rand(6, 2, dtype=torch.float64, generator=_gen(1))
    actions = torch.tensor([0, 1, 2, 2, 1, 0], dtype=torch.float64).unsqueeze(-1)
    logits = grid_features(states) @ theta.reshape(3, 16).mT
    expected = torch.log_softmax(logits, -1).gather(-1, actions.long()).squeeze(-1)
    torch.testing.assert_close(policy.log_prob(states, actions), expected)
    # closed-form scores against autograd, step by step
    rows = []
    for s, a in zip(states, actions, strict=True):
        policy.zero_grad()
        policy.log_prob(s, a).backward()
        rows.append(policy.weight.grad.flatten().clone())
    torch.testing.assert_close(policy.scores(states, actions), torch.stack(rows))
    draws = policy.sample(states.expand(2000, 6, 2), _gen(2))
    assert draws.shape == (2000, 6, 1) and set(draws.unique().tolist()) <= {0.0, 1.0, 2.0}
    freq = torch.stack([(draws[:, 0, 0] == k).double().mean() for k in range(3)])
    torch.testing.assert_close(freq, logits[0].softmax(-1), atol=0.05, rtol=0)


def test_policy_rejects_bad_inputs():
    policy = mc.FeatureSoftmaxPolicy()
    assert policy.num_parameters == 48 and (policy.theta == 0).all()
    with pytest.raises(InputDataError, match="states"):
        policy.log_prob(torch.zeros(3, 16), torch.zeros(3, 1))
    with pytest.raises(InputDataError, match="actions"):
        policy.log_prob(torch.zeros(3, 2), torch.full((3, 1), 3.0))


def test_sampler_discounts_the_path_returns():
    task = tasks.mountain_car_task(horizon=20, features=False)
    sampler = mc.MountainCarSampler(task, mc.FeatureSoftmaxPolicy())
    theta = torch.zeros(2, 48, dtype=torch.float64)
    batch = sampler(theta, 3, _gen(0))
    assert batch.scores.shape == (2, 3, 48) and batch.steps.observations.shape[-1] == 2
    lengths = batch.steps.weights.sum(-1)
    expected = -(1 - mc.DISCOUNT**lengths) / (1 - mc.DISCOUNT)
    torch.testing.assert_close(batch.returns, expected)
    torch.testing.assert_close(batch.steps.returns, -lengths)


def test_table_5_rates_and_configs():
    assert mc.MountainCarConfig().rates("MCPG") == (0.025, math.inf)
    assert mc.MountainCarConfig(sample_size=10).rates("MCPG") == (0.1, 100.0)
    assert mc.MountainCarConfig(sample_size=40).rates("BAC") == (0.1, 250.0)
    full = mc.MountainCarConfig.journal(sample_size=20)
    assert (full.runs, full.num_updates, full.evaluate_every) == (100, 500, 50)
    assert full.evaluation_episodes == 1000
    with pytest.raises(InputDataError, match="Table 5"):
        mc.run(mc.MountainCarConfig(sample_size=7))
    with pytest.raises(InputDataError, match="estimators"):
        mc.run(mc.MountainCarConfig(estimators=("REINFORCE",)))
    with pytest.raises(InputDataError, match="runs"):
        mc.run(mc.MountainCarConfig(runs=0))


def test_tiny_run_returns_finite_json(tmp_path):
    config = mc.MountainCarConfig(
        sample_size=2,
        runs=2,
        num_updates=2,
        evaluate_every=1,
        evaluation_episodes=3,
        horizon=15,
        learning_rates={"MCPG": (0.025, math.inf), "BAC": (0.025, 20.0)},
    )
    calls = []
    out = mc.run(config, progress=lambda done, total, label: calls.append((done, total, label)))
    assert calls[-1] == (4, 4, "BAC")
    assert out["updates"] == [0, 1, 2]
    for key in ("steps_to_goal", "stderr", "per_run"):
        assert set(out[key]) == {"MCPG", "BAC"}
    for name in ("MCPG", "BAC"):
        values = out["steps_to_goal"][name] + out["stderr"][name]
        assert len(values) == 6 and all(math.isfinite(v) for v in values)
        assert all(1 <= v <= 15 for v in out["steps_to_goal"][name])
        assert len(out["per_run"][name]) == 2
    # the same evaluation episodes for both estimators at the uniform start
    assert out["steps_to_goal"]["MCPG"][0] == out["steps_to_goal"]["BAC"][0]
    assert out["learning_rates"]["BAC"] == {"beta_0": 0.025, "beta_c": 20.0}
    assert out["config"]["runs"] == 2
    text = json.dumps(out, allow_nan=False)
    assert json.loads(text)["updates"] == [0, 1, 2]
    table = mc.format_table(out)
    assert "| 2 |" in table and "MCPG" in table and "BAC" in table
    path = tmp_path / "mountain_car.png"
    mc.plot(out, str(path))
    assert path.stat().st_size > 0


def test_bac_estimator_keeps_the_journal_kernel():
    est = mc.make_estimator("BAC")
    assert isinstance(est, bq.pg.BayesianActorCritic) and est.discount == mc.DISCOUNT
    kernel = est.state_kernel
    assert not kernel.base_kernel.raw_lengthscale.requires_grad
    assert kernel.base_kernel.lengthscale.item() == pytest.approx(mc.SIGMA_K / mc.UNIT_STD)
    assert isinstance(mc.make_estimator("MCPG"), bq.pg.MonteCarlo)


def test_cli_reproduce_mountain_car(tmp_path, monkeypatch):
    import dataclasses
    import json

    from bpg import cli

    @dataclasses.dataclass(frozen=True)
    class Tiny(mc.MountainCarConfig):
        num_updates: int = 2
        evaluate_every: int = 1
        evaluation_episodes: int = 3
        horizon: int = 20

    monkeypatch.setattr(mc, "MountainCarConfig", Tiny)
    argv = [
        "reproduce",
        "mountain-car",
        "--runs",
        "2",
        "--sample-size",
        "5",
        "--out",
        str(tmp_path),
    ]
    assert cli.main(argv) == 0
    out = json.loads((tmp_path / "mountain-car.json").read_text())
    assert out["config"]["sample_size"] == 5 and out["config"]["runs"] == 2
    assert (tmp_path / "mountain-car.png").is_file()
