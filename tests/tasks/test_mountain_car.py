"""The journal's mountain car: uniform starts, the unit square, the Gaussian features, rollouts."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import tasks
from bq.exceptions import InputDataError, UnsupportedError
from policies import CategoricalMLPPolicy
from tasks import mountain_car as mc


def _starts(seeds) -> np.ndarray:
    env = mc.mountain_car_env(features=False)
    out = []
    for s in seeds:
        obs, _ = env.reset(seed=int(s))
        out.append(np.array(env.unwrapped.state, dtype=np.float64))
        assert np.allclose(obs, mc.to_unit_square(out[-1]), atol=1e-6)
    return np.array(out)


def test_uniform_starts_cover_the_domain():
    starts = _starts(range(2000))
    (x_lo, x_hi), (v_lo, v_hi) = mc.POSITION_RANGE, mc.VELOCITY_RANGE
    assert (starts[:, 0] >= x_lo).all() and (starts[:, 0] < x_hi).all()
    assert (starts[:, 1] >= v_lo).all() and (starts[:, 1] <= v_hi).all()
    # uniform: each quarter of each axis holds about a quarter of the starts (binomial s.d.
    # sqrt(2000 * 0.25 * 0.75) ~ 19, so 5 s.d. is about 100)
    for k, (lo, hi) in enumerate((mc.POSITION_RANGE, mc.VELOCITY_RANGE)):
        counts, _ = np.histogram(starts[:, k], bins=4, range=(lo, hi))
        assert np.abs(counts - 500).max() < 100, counts
    # far beyond gymnasium's own start (x in [-0.6, -0.4], velocity 0)
    assert starts[:, 0].min() < -1.1 and starts[:, 0].max() > 0.4
    assert np.abs(starts[:, 1]).max() > 0.06


def test_seeded_starts_are_reproducible():
    first, again = _starts([3, 7, 11]), _starts([3, 7, 11])
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first[0], first[1])


def test_unit_square_map():
    corners = np.array([[-1.2, -0.07], [0.5, 0.07], [-0.35, 0.0]])
    np.testing.assert_allclose(mc.to_unit_square(corners), [[0, 0], [1, 1], [0.5, 0.5]])
    t = mc.to_unit_square(torch.tensor(corners))
    assert isinstance(t, torch.Tensor) and t.dtype == torch.float64


def test_features_match_the_formula():
    centres = mc.grid_centres()
    assert centres.shape == (16, 2)
    assert set(centres[:, 0].tolist()) == set(mc.GRID)
    points = torch.tensor([[0.0, 0.0], [0.3, 0.8], [1.0, 2.0 / 3.0]], dtype=torch.float64)
    phi = mc.grid_features(points)
    kappa = 1.3 * 0.25
    for p, row in zip(points, phi, strict=True):
        for c, value in zip(centres, row, strict=True):
            d2 = float((p - c).square().sum())
            assert math.isclose(value.item(), math.exp(-d2 / (2 * kappa**2)), rel_tol=1e-12)
    # a point on a centre has that feature equal to 1
    assert phi[0, 0].item() == 1.0 and phi[2, 14].item() == pytest.approx(1.0)
    printed = mc.grid_centres(mc.GRID_AS_PRINTED)
    assert sorted(set(printed[:, 1].tolist())) == [0.0, 0.25, 0.5, 1.0]


def test_feature_observations_are_the_features_of_the_state():
    env = mc.mountain_car_env(features=True)
    obs, _ = env.reset(seed=5)
    assert env.observation_space.shape == (16,) and env.observation_space.contains(obs)
    state = np.array(env.unwrapped.state)
    np.testing.assert_allclose(obs, mc.grid_features(mc.to_unit_square(state)), rtol=1e-6)
    obs, reward, _, truncated, _ = env.step(2)
    assert reward == -1.0 and not truncated
    np.testing.assert_allclose(
        obs, mc.grid_features(mc.to_unit_square(np.array(env.unwrapped.state))), rtol=1e-6
    )


@pytest.mark.parametrize("features", [True, False])
def test_the_wrapped_env_passes_gymnasiums_checker(features):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checker warns that the env is wrapped
        check_env(mc.mountain_car_env(features=features), skip_render_check=True)


def test_the_time_limit_truncates():
    env = mc.mountain_car_env(horizon=3, features=False)
    env.reset(seed=0)
    env.unwrapped.state = np.array([-1.0, 0.0])  # far from the goal
    ends = [env.step(1)[3] for _ in range(3)]
    assert ends == [False, False, True]


@pytest.mark.parametrize("features", [True, False])
def test_rollout_through_gymtask(features):
    task = mc.mountain_car_task(horizon=30, features=features)
    assert isinstance(task, tasks.GymTask) and task.horizon == 30
    assert task.observation_dim == (16 if features else 2) and task.num_actions == 3
    policy = CategoricalMLPPolicy(
        task.observation_dim, 3, hidden_sizes=(), generator=torch.Generator().manual_seed(0)
    )
    paths = tasks.rollout(task, policy, 4, generator=torch.Generator().manual_seed(1))
    again = tasks.rollout(task, policy, 4, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(paths.observations, again.observations)
    assert paths.observations.shape[:2] == (4, paths.mask.shape[-1])
    assert (paths.rewards[paths.mask] == -1).all() and (paths.rewards[~paths.mask] == 0).all()
    torch.testing.assert_close(paths.returns, -paths.lengths.double())
    assert paths.step_scores.shape[-1] == policy.num_parameters
    if not features:  # the unit-square state: the starts spread over the square
        first = paths.observations[:, 0]
        assert (first >= 0).all() and (first <= 1).all()


def test_bad_arguments():
    with pytest.raises(InputDataError, match="features"):
        mc.mountain_car_env(features="yes")
    with pytest.raises(InputDataError, match="horizon"):
        mc.mountain_car_task(horizon=0)
    with pytest.raises(InputDataError, match="unit_state"):
        mc.grid_features(torch.zeros(3, 3))
    with pytest.raises(InputDataError, match="grid"):
        mc.grid_centres((0.0, 2.0))
    with pytest.raises(InputDataError, match="kappa"):
        mc.grid_features(torch.zeros(2), kappa=0.0)
    import gymnasium as gym

    with pytest.raises(UnsupportedError, match="MountainCarEnv"):
        mc.UniformStart(gym.make("CartPole-v1"))
