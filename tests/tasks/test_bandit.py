"""The bandit: exact gradients of the journal's two instances."""

from __future__ import annotations

import torch

import policies
import tasks


def test_exact_gradients_of_table_2():
    policy = policies.GaussianBanditPolicy(0.0, 1.0)
    for task, expected in [
        (tasks.Bandit.linear(), [1.0, 0.0]),
        (tasks.Bandit.quadratic(), [0.0, 2.0]),
    ]:
        torch.testing.assert_close(
            task.gradient(policy), torch.tensor(expected, dtype=torch.float64)
        )


def test_bandit_paths_are_single_actions():
    task, policy = tasks.Bandit.quadratic(), policies.GaussianBanditPolicy(0.0, 1.0)
    paths = tasks.rollout(task, policy, 5, generator=torch.Generator().manual_seed(0))
    a = paths.actions[:, 0, 0]
    torch.testing.assert_close(paths.returns, a.square())
    torch.testing.assert_close(paths.scores, torch.stack([a, a.square() - 1], -1))
