"""The policies a gym ``bpg train`` saves, and ``bpg evaluate``: a saved policy loads back with
the trained parameters and gives, for the same episodes' seed, the return the training recorded."""

from __future__ import annotations

import json
import shlex

import pytest
import torch

import policies
from bpg import cli, policy_files
from bpg import gym_experiments as gym

#: a tiny CartPole-v1 run: 2 seeds, 3 updates of 2 episodes, an MLP (8,), evaluation on 4
ARGV = ["train", "--task", "CartPole-v1", "--estimator", "mc", "--hidden", "8", "--runs", "2"]
ARGV += ["--updates", "3", "--sample-size", "2", "--seed", "5", "--eval-episodes", "4"]
ARGV += ["--update", "normalised", "--no-decay"]  # not CartPole's preset: the config below


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple:
    out = tmp_path_factory.mktemp("trained")
    assert cli.main([*ARGV, "--out", str(out)]) == 0
    return out, json.loads((out / "history.json").read_text())


def test_every_run_saves_its_final_and_best_policy(trained):
    out, record = trained
    files = [info["file"] for info in record["policies"]]
    assert files == [f"policies/seed-{s}-{w}.pt" for s in (5, 6) for w in ("final", "best")]
    assert sorted(p.name for p in (out / "policies").iterdir()) == sorted(f[9:] for f in files)
    per_seed = record["curves"]["MC"]["per_seed"]["return"]
    for info in record["policies"]:
        r = info["seed"] - 5
        if info["which"] == "final":
            assert info["update"] == 3 and info["training_return"] is None
        else:  # the highest mean return of an update's episodes, the later of equals
            returns = per_seed[r]
            assert info["training_return"] == max(returns) == returns[info["update"]]
            assert max(returns) not in returns[info["update"] + 1 :]
        assert info["evaluation"]["episodes"] == 4 and info["evaluation"]["seed"] == 5


def test_a_saved_policy_loads_back_with_the_trained_parameters(trained):
    out, record = trained
    config = gym.GymTrainConfig(
        estimators=("mc",), seeds=2, sample_size=2, num_updates=3, hidden_sizes=(8,), seed=5
    )
    history, records = gym.train_estimator(config, "mc")  # the same run again, deterministic
    kept = gym.final_and_best(history, records)
    for info in record["policies"]:
        policy, saved = policy_files.load_policy(out / info["file"])
        expected = kept[info["seed"] - 5][info["which"]]["theta"]
        assert torch.equal(policy.theta, expected) and policy.theta.dtype == torch.float64
        assert saved["task"] == "CartPole-v1" and saved["class"] == "CategoricalMLPPolicy"
        assert saved["arguments"] == {
            "observation_dim": 4,
            "num_actions": 2,
            "hidden_sizes": [8],
            "activation": "tanh",
        }
        # by hand, as docs/environments.md shows
        raw = torch.load(out / info["file"], weights_only=True)
        again = getattr(policies, raw["class"])(**raw["arguments"])
        again.load_state_dict(raw["state_dict"])
        assert torch.equal(again.theta, expected)


def test_bpg_evaluate_gives_the_return_the_training_recorded(trained, capsys):
    out, record = trained
    capsys.readouterr()
    for info in record["policies"]:
        path = out / info["file"]
        policy, _ = policy_files.load_policy(path)
        measured = gym.evaluate_policy(gym.make_task("CartPole-v1"), policy, 4, 5)
        assert measured["mean"] == info["evaluation"]["mean"]
        assert measured["stderr"] == info["evaluation"]["stderr"]
        argv = ["evaluate", "--task", "CartPole-v1", "--policy", str(path), "--episodes", "4"]
        assert cli.main([*argv, "--seed", "5"]) == 0
        lines = capsys.readouterr().out.splitlines()
        expected = f"{info['evaluation']['mean']:.2f} +- {info['evaluation']['stderr']:.2f}"
        assert lines[0] == (
            f"CartPole-v1, {path}: mean return {expected} (standard error) over 4 episodes of "
            "seed 5"
        )
        assert lines[1].startswith(f"recorded by bpg train on CartPole-v1: {expected} (")
    assert cli.main(["evaluate", "--policy", str(path), "--episodes", "1", "--seed", "5"]) == 0
    line = capsys.readouterr().out.splitlines()[0]
    assert line.endswith("(no standard error from one episode) over 1 episode of seed 5"), line
    assert "+-" not in line


def test_evaluation_episodes_depend_on_the_seed_only(trained):
    out, record = trained
    policy, _ = policy_files.load_policy(out / record["policies"][0]["file"])
    task = gym.make_task("CartPole-v1")
    twelve = gym.evaluate_policy(task, policy, 12, 3)
    assert gym.evaluate_policy(task, policy, 5, 3)["returns"] == twelve["returns"][:5]
    assert gym.evaluate_policy(task, policy, 12, 4)["returns"] != twelve["returns"]


def test_the_table_names_the_files_and_the_command_that_measures_them_again(tmp_path, capsys):
    assert cli.main([*ARGV, "--out", str(tmp_path), "--runs", "1"]) == 0
    text = capsys.readouterr().out
    record = json.loads((tmp_path / "history.json").read_text())
    best = record["policies"][1]
    ev = best["evaluation"]
    assert (
        f"| policies/seed-5-best.pt | {best['update']} | {best['training_return']:.1f} | "
        f"{ev['mean']:.1f} +- {ev['stderr']:.1f} |"
    ) in text
    assert "| policies/seed-5-final.pt | 3 | none run |" in text
    command = text.split("the same number again: ", 1)[1].splitlines()[0]
    argv = shlex.split(command)
    assert argv[:2] == ["bpg", "evaluate"] and argv[-4:] == ["--episodes", "4", "--seed", "5"]
    assert cli.main(argv[1:]) == 0
    assert f"mean return {ev['mean']:.2f} +- {ev['stderr']:.2f}" in capsys.readouterr().out


def test_eval_episodes_zero_saves_the_policies_unevaluated(tmp_path, capsys):
    argv = [*ARGV, "--runs", "1", "--eval-episodes", "0", "--out", str(tmp_path)]
    assert cli.main(argv) == 0
    record = json.loads((tmp_path / "history.json").read_text())
    assert [("evaluation" in info) for info in record["policies"]] == [False, False]
    assert "not evaluated" in capsys.readouterr().out
