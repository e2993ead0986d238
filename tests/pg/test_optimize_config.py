"""The checked configuration of the optimisation loop, and the loop run from it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

import bq
from bq.exceptions import InputDataError, UnsupportedError
from bq.pg.config import OptimizeConfig
from bq.pg.optimize import run
from tests.pg.test_optimize import BanditSampler

F64 = torch.float64


def config(**kwargs) -> OptimizeConfig:
    sampler = BanditSampler()
    args = dict(
        sampler=sampler,
        estimator=bq.pg.Model2(),
        theta=[[0.0, 1.0]] * 3,
        num_updates=4,
        sample_size=10,
        learning_rate=[0.2, 0.02],
        fisher=sampler.fisher,
        generator=torch.Generator().manual_seed(0),
    )
    return OptimizeConfig(**(args | kwargs))


def test_the_checked_values_replace_the_given_ones():
    c = config(checkpoint="state.pt", fingerprint={"seed": (1, 2)})
    assert c.theta.dtype == F64 and c.theta.shape == (3, 2)
    assert c.learning_rate.shape == (3, 2)
    assert c.checkpoint == Path("state.pt") and c.fingerprint == {"seed": [1, 2]}
    assert c.sign == 1.0 and config(maximize=False).sign == -1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.num_updates = 5  # type: ignore[misc]


@pytest.mark.parametrize(
    ("change", "error", "match"),
    [
        ({"sampler": 3}, UnsupportedError, "`sampler` to be a callable"),
        ({"estimator": object()}, UnsupportedError, "bq.pg.GradientEstimator, got object"),
        ({"theta": torch.zeros(3, 0)}, InputDataError, "`theta` of shape"),
        ({"num_updates": -1}, InputDataError, "num_updates"),
        ({"sample_size": 0}, InputDataError, "sample_size"),
        ({"learning_rate": [0.1, 0.2, 0.3]}, InputDataError, "learning_rate"),
        ({"schedule": lambda j: -1.0}, InputDataError, r"schedule\(0\)"),
        ({"update": "natural"}, UnsupportedError, "bq.pg.UpdateRule, got str"),
        ({"maximize": 1}, InputDataError, "`maximize` to be a bool"),
        ({"checkpoint_every": 0}, InputDataError, "checkpoint_every"),
        ({"resume": "yes"}, InputDataError, "`resume` to be a bool"),
        ({"covariance": "lazy"}, InputDataError, "`covariance` 'full' or 'diagonal'"),
        ({"fingerprint": {"f": object()}}, InputDataError, "plain JSON values"),
    ],
)
def test_every_option_is_checked_before_any_work(change, error, match):
    with pytest.raises(error, match=match):
        config(**change)


@pytest.mark.parametrize("estimator", [bq.pg.MonteCarlo(), bq.pg.MonteCarloBaseline()])
def test_a_natural_update_asks_the_estimator_for_its_fisher_information(estimator):
    natural = bq.pg.Natural()
    name = type(estimator).__name__
    with pytest.raises(UnsupportedError, match=f"needs a Fisher information.*a {name}"):
        config(estimator=estimator, update=natural, fisher=None)
    config(estimator=estimator, update=natural)  # a Fisher source
    config(estimator=bq.pg.Model1(), update=natural, fisher=None)  # Model 1 models one


def test_run_of_a_configuration_is_optimize_of_its_options():
    via_config = run(config())
    sampler = BanditSampler()
    direct = bq.pg.optimize(
        sampler,
        bq.pg.Model2(),
        [[0.0, 1.0]] * 3,
        num_updates=4,
        sample_size=10,
        learning_rate=[0.2, 0.02],
        fisher=sampler.fisher,
        generator=torch.Generator().manual_seed(0),
    )
    assert torch.equal(torch.stack(via_config.theta), torch.stack(direct.theta))
    with pytest.raises(UnsupportedError, match="OptimizeConfig"):
        run({"num_updates": 3})


def test_the_checkpoint_fingerprint_keeps_its_layout():
    loop = config().checkpoint_fingerprint()["loop"]
    assert list(loop) == [
        "shape",
        "initial_theta",
        "sampler",
        "estimator",
        "sample_size",
        "learning_rate",
        "schedule",
        "update",
        "fisher",
        "maximize",
        "evaluate",
        "generator",
    ]
    assert loop["estimator"] == "Model2" and loop["generator"] is True
    assert config(covariance="diagonal").checkpoint_fingerprint()["loop"]["covariance"] == (
        "diagonal"
    )
