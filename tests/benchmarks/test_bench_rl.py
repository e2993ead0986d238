"""benchmarks/bench_rl.py: its learning-curve arithmetic, and each method's run on a small
budget (PPO only with Stable-Baselines3, the ``ppo`` extra)."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_rl", ROOT / "benchmarks" / "bench_rl.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_rl"] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    yield module
    del sys.modules["bench_rl"]


def _curve(bench, returns, steps_per_episode=10):
    steps = [float(steps_per_episode * (i + 1)) for i in range(len(returns))]
    seconds = [0.5 * (i + 1) for i in range(len(returns))]
    return bench.Curve(steps, seconds, list(returns), int(steps[-1]), seconds[-1])


def test_the_curve_is_the_mean_of_the_last_ten_episodes(bench):
    curve = _curve(bench, [float(i) for i in range(1, 16)])
    smoothed = curve.smoothed()
    assert all(math.isnan(v) for v in smoothed[:9])
    assert smoothed[9] == 5.5 and smoothed[14] == 10.5  # mean of 1..10, of 6..15
    assert curve.first_reach(8.0, budget=1_000) == (130.0, 6.5)  # mean of 4..13 = 8.5
    assert curve.first_reach(8.0, budget=120) is None  # reached only beyond the budget
    assert curve.first_reach(99.0, budget=1_000) is None
    assert math.isnan(curve.at(50.0)) and curve.at(125.0) == 7.5 and curve.at(1e9) == 10.5


def test_the_summary_counts_a_seed_that_never_reaches_as_beyond_the_budget(bench):
    environment = bench.Environment(threshold=8.0, budget=1_000)
    reached = _curve(bench, [float(i) for i in range(1, 16)])
    never = _curve(bench, [0.0] * 15)
    row = bench.summary([reached, never, reached], environment)
    assert row["steps_to_threshold"] == [130.0, None, 130.0]
    assert row["median_steps_to_threshold"] == 130.0 and row["seeds_reaching"] == 2
    assert bench.summary([reached, never], environment)["median_steps_to_threshold"] is None
    assert row["steps_per_second"] == pytest.approx(450 / 22.5)
    assert row["mean_return_at"]["1.0"] == pytest.approx((10.5 + 0.0 + 10.5) / 3)
    table = bench.format_table("Toy-v0", environment, {"A": row}, 3)
    assert "| A | 130 | 2/3 |" in table
    json.dumps(row, allow_nan=False)


def test_the_projects_methods_train_to_their_budget(bench):
    method = bench.ProjectMethod("BAC + Adam", "bac", "adam", 0.01, sample_size=3)
    curve = bench.run_project("CartPole-v1", method, seed=0, budget=300)
    assert (
        curve.total_steps >= 300 and curve.total_steps - 3 * 500 < 300
    )  # the update that spent it
    assert curve.steps[-1] == curve.total_steps and curve.steps == sorted(curve.steps)
    assert len(curve.seconds) == len(curve.returns) == len(curve.steps)


def test_ppo_runs_the_zoo_hyperparameters_to_the_budget(bench):
    pytest.importorskip("stable_baselines3", reason="the ppo extra")
    model, total = bench.ppo_model("CartPole-v1", seed=0)
    assert total == 100_000 and model.n_steps == 32 and model.n_envs == 8
    assert model.learning_rate(1.0) == pytest.approx(0.001)  # lin_0.001 over the zoo's 1e5
    curve = bench.run_ppo("CartPole-v1", seed=0, budget=512)
    assert 512 <= curve.total_steps < 512 + 256 and curve.returns
    assert all(n <= curve.total_steps for n in curve.steps)


def test_the_projects_methods_are_the_envs_preset_with_either_estimator(bench):
    from bpg import choices

    preset = choices.gym_preset("CartPole-v1")
    bayesian = bench.project_method("CartPole-v1", "bayesian")
    mc = bench.project_method("CartPole-v1", "mc")
    assert (bayesian.estimator, mc.estimator) == ("bac", "mc-baseline")
    for method in (bayesian, mc):  # one optimiser for both
        assert (method.update, method.rate) == (preset.update, preset.learning_rate)
        assert (method.sample_size, method.discount) == (preset.sample_size, preset.discount)
    assert bayesian.decay == mc.decay == preset.decay
    assert bayesian.label == "BAC + Adam (decaying)" and mc.label == "MC-baseline + Adam (decaying)"


def test_the_steps_to_monte_carlos_final_return(bench):
    slow = _curve(bench, [float(i) for i in range(1, 21)])  # ends at mean(11..20) = 15.5
    fast = _curve(bench, [float(2 * i) for i in range(1, 21)])
    out = bench.steps_to_monte_carlos_final(
        {"BAC + x": [fast], "MC-baseline + x": [slow]}, budget=1_000
    )
    assert out["level"] == 15.5
    assert out["MC-baseline + x"] == 200.0  # its own last episode
    assert out["BAC + x"] == 130.0  # 2 x mean(3..12) = 15 < 15.5, 2 x mean(4..13) = 17
    assert bench.steps_to_monte_carlos_final({"BAC + x": [fast]}, budget=1_000) is None
