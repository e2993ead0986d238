"""Calibration of the gradient posteriors on gymnasium tasks: the cached reference, the scores
of one posterior, a tiny end-to-end run and the refusals of bad configurations."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

import bq
from bpg import cli
from bpg import gym_calibration as cal
from bq.exceptions import InputDataError

F64 = torch.float64


def tiny(tmp_path, **changes) -> cal.GymCalibrationConfig:
    """A configuration that runs in seconds: a small MLP, a reference of 40 episodes."""
    base = cal.GymCalibrationConfig(
        runs=2,
        sample_sizes=(3, 4),
        estimators=tuple(cal.ESTIMATORS),
        hidden_sizes=(4,),
        reference_episodes=40,
        cache_dir=str(tmp_path),
    )
    return dataclasses.replace(base, **changes)


def test_the_reference_is_computed_once_and_read_back_from_its_cache(tmp_path):
    config = tiny(tmp_path)
    assert config.episodes == 40 and config.chunk == 2  # a twentieth: 20 chunks
    path = cal.reference_path(config)
    assert path.parent == tmp_path and "CartPole-v1" in path.name and "40ep" in path.name
    first = cal.cached_reference(config)
    assert not first["cached"] and path.exists() and first["seconds"] > 0
    again = cal.cached_reference(config)
    assert again["cached"] and again["seconds"] == first["seconds"]
    assert torch.equal(again["mean"], first["mean"]) and torch.equal(
        again["stderr"], first["stderr"]
    )
    assert torch.isfinite(first["stderr"]).all() and first["mean"].dtype == F64
    # another policy, another number of episodes, another seed: another file
    for change in ({"policy_seed": 1}, {"reference_episodes": 60}, {"reference_seed": 1}):
        assert cal.reference_path(dataclasses.replace(config, **change)) != path
    defaults = cal.GymCalibrationConfig()
    assert defaults.episodes == 100_000 and defaults.chunk == 5_000
    assert cal.GymCalibrationConfig(env="Pendulum-v1").episodes == 20_000


def test_a_posterior_is_scored_against_the_reference():
    """Intervals mean +- 1.645 std: covered where the error is below 1.645 std; widened by the
    reference's standard error in quadrature."""
    ref = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=F64)
    mean = torch.tensor([1.5, 2.0, 6.0, 4.0], dtype=F64)
    std = torch.tensor([0.25, 1.0, 1.0, 1.0], dtype=F64)
    post = bq.pg.GradientPosterior(mean, torch.diag(std**2))
    se = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=F64)
    layers = {"a": slice(0, 2), "b": slice(2, 4)}
    scores = cal.score_posterior(post, ref, se, 0.9, layers)
    assert scores["coverage"] == 0.5  # components 1 and 3
    assert scores["coverage_widened"] == 0.75  # 0.5 <= 1.645 sqrt(0.25^2 + 1)
    assert scores["layers"] == {"a": 0.5, "b": 0.5}
    assert scores["relative_se"] == pytest.approx((0.25 + 9.0) / 30.0)
    assert scores["cosine"] == pytest.approx(float(mean @ ref / (mean.norm() * ref.norm())))
    assert scores["mean_sq_z"] == pytest.approx((4.0 + 0.0 + 9.0 + 0.0) / 4)
    assert scores["se_to_std"] == 0.0  # the median of (4, 0, 0, 0)


def test_repetitions_have_their_own_generators():
    draw = [cal.repetition_generator(0, r).initial_seed() for r in range(3)]
    assert len(set(draw)) == 3
    assert cal.repetition_generator(0, 1).initial_seed() == draw[1]
    assert cal.repetition_generator(1, 1).initial_seed() != draw[1]


def test_a_tiny_run_gives_every_table_and_is_reproducible(tmp_path):
    torch.set_num_threads(1)
    config = tiny(tmp_path)
    out = cal.gym_calibration(config)
    assert out["sample_sizes"] == [3, 4] and out["runs"] == 2
    for key in ("coverage", "coverage_widened", "cosine", "relative_mse", "mean_sq_z"):
        assert set(out[key]) == set(cal.ESTIMATORS)
        assert all(len(v) == 2 and all(math.isfinite(x) for x in v) for v in out[key].values())
    assert all(0.0 <= c <= 1.0 for v in out["coverage"].values() for c in v)
    layers = out["coverage_by_layer"]["BAC"]
    assert list(layers) == ["layers.0.weight", "layers.0.bias", "layers.1.weight", "layers.1.bias"]
    ref = out["reference"]
    assert ref["episodes"] == 40 and not ref["cached"] and ref["file"].endswith(".pt")
    assert out["config"]["reference_chunk"] == 2
    table = cal.format_gym_calibration(out)
    assert "| coverage of nominal 90% | M=3 | M=4 |" in table and "| BAC (de-shrunk) |" in table
    again = cal.gym_calibration(config)
    assert again["reference"]["cached"]
    assert again["coverage"] == out["coverage"]
    for label, values in out["cosine"].items():
        assert again["cosine"][label] == pytest.approx(values, rel=1e-9)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"env": "NoSuchEnv-v0"}, "env"),
        ({"estimators": ("BAC", "bac")}, "estimators"),
        ({"estimators": ()}, "estimators"),
        ({"runs": 1}, "runs"),
        ({"sample_sizes": (2, 5)}, "sample_sizes"),
        ({"sample_sizes": ()}, "sample_sizes"),
        ({"level": 1.0}, "level"),
        ({"reference_episodes": 1}, "reference_episodes"),
        ({"reference_chunk": 30}, "reference_episodes"),
    ],
)
def test_bad_configurations_are_refused_before_any_work(tmp_path, change, match):
    config = tiny(tmp_path, **change)
    with pytest.raises(InputDataError, match=match):
        cal.gym_calibration(config)
    assert not any(tmp_path.iterdir())  # no reference was computed
    with pytest.raises(InputDataError, match="GymCalibrationConfig"):
        cal.gym_calibration({"env": "CartPole-v1"})


def test_reproduce_calibration_env_writes_the_fractions_and_caches_the_reference(
    tmp_path, monkeypatch, capsys
):
    """``bpg reproduce calibration --env CartPole-v1 --runs R --json F`` on a tiny set-up."""

    @dataclasses.dataclass(frozen=True)
    class Tiny(cal.GymCalibrationConfig):
        sample_sizes: tuple[int, ...] = (3, 4)
        hidden_sizes: tuple[int, ...] = (4,)
        reference_episodes: int | None = 200
        cache_dir: str | None = str(tmp_path / "cache")

    monkeypatch.setattr(cal, "GymCalibrationConfig", Tiny)
    path = tmp_path / "calibration.json"
    argv = ["reproduce", "calibration", "--env", "CartPole-v1", "--runs", "2", "--json", str(path)]
    assert cli.main(argv) == 0
    data = json.loads(path.read_text())
    assert data["sample_sizes"] == [3, 4] and data["runs"] == 2
    assert {"BAC", "MC-baseline"} <= set(data["coverage"]) and set(data["cosine"]) == set(
        data["coverage"]
    )
    assert all(0.0 <= c <= 1.0 for values in data["coverage"].values() for c in values)
    assert data["reference"]["cached"] is False
    assert cli.main(argv) == 0  # the rerun reads the reference back
    again = json.loads(path.read_text())
    assert again["reference"]["cached"] is True and again["coverage"] == data["coverage"]
    assert "BAC" in capsys.readouterr().out
