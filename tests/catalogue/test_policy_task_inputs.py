"""Bad inputs to policies, tasks, rollouts, update rules, schedules and ``bq.pg.optimize``.

Each case is one bad input. It must raise one of the library's own exceptions (``bq.exceptions``)
with a message that names the argument, before any work is done.
"""

from __future__ import annotations

import math

import pytest
import torch

import bq
import policies
import tasks
from bq.exceptions import BQError, InputDataError, UnsupportedError

F64 = torch.float64
LG = policies.LinearGaussianPolicy
BLG = policies.BoundedLinearGaussianPolicy
GB = policies.GaussianBanditPolicy
NAN, INF = math.nan, math.inf


def _set(obj, name, value):
    setattr(obj, name, value)


def _set_theta(policy, value):
    policy.theta = value


def _in_place(policy, name, value):
    """A parameter changed in place, behind the policy's back (as an optimiser step would)."""
    with torch.no_grad():
        getattr(policy, name).fill_(value)
    return policy


def _paths(num_paths=4, horizon=3):
    return tasks.rollout(
        tasks.LQR(horizon=horizon), LG(), num_paths, generator=torch.Generator().manual_seed(0)
    )


def _posterior(fisher=None):
    return bq.pg.GradientPosterior(
        torch.tensor([1.0, -1.0], dtype=F64), torch.eye(2, dtype=F64), fisher
    )


# --- policies: every constructor, setter and method that takes a value -----------------------
POLICY_CASES = [
    pytest.param(lambda: LG(std=-1.0), InputDataError, "`std`", id="linear-negative-std"),
    pytest.param(lambda: LG(std=0.0), InputDataError, "`std`", id="linear-zero-std"),
    pytest.param(lambda: LG(gain=NAN), InputDataError, "`gain`", id="linear-nan-gain"),
    pytest.param(lambda: LG(gain=INF), InputDataError, "`gain`", id="linear-inf-gain"),
    pytest.param(lambda: LG(gain="-0.2"), InputDataError, "`gain`", id="linear-str-gain"),
    pytest.param(lambda: LG(gain=True), InputDataError, "`gain`", id="linear-bool-gain"),
    pytest.param(lambda: LG(std=None), InputDataError, "`std`", id="linear-none-std"),
    pytest.param(
        lambda: LG(torch.zeros(3, dtype=F64), torch.ones(2, dtype=F64)),
        InputDataError,
        "`gain` \\(3,\\), `std` \\(2,\\)",
        id="linear-batch-mismatch",
    ),
    pytest.param(lambda: GB(std=NAN), InputDataError, "`std`", id="bandit-policy-nan-std"),
    pytest.param(lambda: GB(std=-2.0), InputDataError, "`std`", id="bandit-policy-negative-std"),
    pytest.param(lambda: GB(mean=[1.0, "a"]), InputDataError, "`mean`", id="bandit-policy-list"),
    pytest.param(lambda: BLG(k1=INF), InputDataError, "`k1`", id="bounded-inf-k1"),
    pytest.param(lambda: BLG(k2=object()), InputDataError, "`k2`", id="bounded-object-k2"),
    pytest.param(
        lambda: BLG.from_gain_std(-2.5, 0.5), InputDataError, "`gain`", id="bounded-gain-out"
    ),
    pytest.param(
        lambda: BLG.from_gain_std(-0.5, NAN), InputDataError, "`std`", id="bounded-nan-std"
    ),
    pytest.param(
        lambda: BLG.from_gain_std(-0.5, 1.5), InputDataError, "`std`", id="bounded-std-out"
    ),
    pytest.param(
        lambda: _set_theta(LG(), torch.tensor([-0.2, -1.0], dtype=F64)),
        InputDataError,
        "`theta",
        id="theta-negative-std",
    ),
    pytest.param(
        lambda: _set_theta(GB(), torch.tensor([0.0, 0.0], dtype=F64)),
        InputDataError,
        "`theta",
        id="theta-zero-std",
    ),
    pytest.param(
        lambda: _set_theta(LG(), torch.tensor([NAN, 1.0], dtype=F64)),
        InputDataError,
        "`theta`",
        id="theta-nan",
    ),
    pytest.param(lambda: _set_theta(BLG(), [0.0, INF]), InputDataError, "`theta`", id="theta-inf"),
    pytest.param(
        lambda: _set_theta(LG(), torch.zeros(3, dtype=F64)),
        InputDataError,
        "`theta`",
        id="theta-wrong-length",
    ),
    pytest.param(
        lambda: _set_theta(LG(torch.zeros(3, dtype=F64), 1.0), torch.ones(2, 2, dtype=F64)),
        InputDataError,
        "`theta`",
        id="theta-wrong-batch",
    ),
    pytest.param(lambda: _set_theta(LG(), "0 1"), InputDataError, "`theta`", id="theta-str"),
    pytest.param(lambda: _set(LG(), "std", -0.5), InputDataError, "`std`", id="std-setter-neg"),
    pytest.param(lambda: _set(LG(), "gain", NAN), InputDataError, "`gain`", id="gain-setter-nan"),
    pytest.param(
        lambda: _set(LG(), "std", torch.ones(3, dtype=F64)),
        InputDataError,
        "`std`",
        id="std-setter-batch",
    ),
    pytest.param(lambda: _set(GB(), "mean", INF), InputDataError, "`mean`", id="mean-setter-inf"),
    pytest.param(lambda: _set(BLG(), "k1", True), InputDataError, "`k1`", id="k1-setter-bool"),
    pytest.param(
        lambda: LG().sample(torch.zeros(4, 1, dtype=F64), generator=0),
        UnsupportedError,
        "`generator`",
        id="sample-int-generator",
    ),
    pytest.param(
        lambda: LG(torch.zeros(3, dtype=F64), 1.0).sample(torch.zeros(4, 5, 1, dtype=F64)),
        InputDataError,
        "`states`",
        id="sample-states-of-another-batch",
    ),
    pytest.param(
        lambda: LG().sample(torch.zeros(4, 2, dtype=F64)),
        InputDataError,
        "`states`",
        id="sample-vector-states",
    ),
    pytest.param(
        lambda: LG().scores(torch.zeros(4, 1, dtype=F64), torch.zeros(4, 3, dtype=F64)),
        InputDataError,
        "`actions`",
        id="scores-vector-actions",
    ),
    pytest.param(
        lambda: GB().log_prob(torch.zeros(4, 1, dtype=F64), "a"),
        InputDataError,
        "`actions`",
        id="log-prob-str-actions",
    ),
    pytest.param(
        lambda: _in_place(GB(), "std", NAN).fisher_information(),
        InputDataError,
        "`policy.std`",
        id="bandit-fisher-of-nan-std",
    ),
]

# --- tasks: LQR and Bandit constructors, setters and methods ---------------------------------
TASK_CASES = [
    pytest.param(lambda: tasks.LQR(horizon=0), InputDataError, "`horizon`", id="lqr-horizon-0"),
    pytest.param(lambda: tasks.LQR(horizon=2.5), InputDataError, "`horizon`", id="lqr-horizon-2.5"),
    pytest.param(
        lambda: tasks.LQR(horizon=True), InputDataError, "`horizon`", id="lqr-horizon-bool"
    ),
    pytest.param(
        lambda: tasks.LQR(horizon="20"), InputDataError, "`horizon`", id="lqr-horizon-str"
    ),
    pytest.param(
        lambda: tasks.LQR(initial_mean=NAN), InputDataError, "`initial_mean`", id="lqr-nan-mean"
    ),
    pytest.param(
        lambda: tasks.LQR(initial_variance=INF),
        InputDataError,
        "`initial_variance`",
        id="lqr-inf-initial-variance",
    ),
    pytest.param(
        lambda: tasks.LQR(initial_variance=-0.1),
        InputDataError,
        "`initial_variance`",
        id="lqr-negative-initial-variance",
    ),
    pytest.param(
        lambda: tasks.LQR(state_coef=NAN), InputDataError, "`state_coef`", id="lqr-nan-state-coef"
    ),
    pytest.param(
        lambda: tasks.LQR(action_coef=-INF),
        InputDataError,
        "`action_coef`",
        id="lqr-inf-action-coef",
    ),
    pytest.param(lambda: tasks.LQR(offset="0"), InputDataError, "`offset`", id="lqr-str-offset"),
    pytest.param(
        lambda: tasks.LQR(noise_variance=-0.01),
        InputDataError,
        "`noise_variance`",
        id="lqr-negative-noise",
    ),
    pytest.param(
        lambda: tasks.LQR(action_cost=-0.1), InputDataError, "`action_cost`", id="lqr-neg-cost"
    ),
    pytest.param(
        lambda: tasks.LQR(reward_noise_variance=NAN),
        InputDataError,
        "`reward_noise_variance`",
        id="lqr-nan-reward-noise",
    ),
    pytest.param(
        lambda: tasks.LQR(state_coef=torch.ones(3), action_coef=torch.ones(2)),
        InputDataError,
        "`state_coef` \\(3,\\), `action_coef` \\(2,\\)",
        id="lqr-coefficient-batches",
    ),
    pytest.param(
        lambda: _set(tasks.LQR(), "horizon", -1), InputDataError, "`horizon`", id="lqr-set-horizon"
    ),
    pytest.param(
        lambda: _set(tasks.LQR(), "noise_variance", NAN),
        InputDataError,
        "`noise_variance`",
        id="lqr-set-nan-noise",
    ),
    pytest.param(
        lambda: _set(tasks.LQR(state_coef=torch.ones(2)), "offset", torch.zeros(3)),
        InputDataError,
        "`offset` \\(3,\\)",
        id="lqr-set-offset-of-another-batch",
    ),
    pytest.param(
        lambda: tasks.LQR().expected_return(GB()),
        UnsupportedError,
        "`policy`",
        id="lqr-return-of-bandit-policy",
    ),
    pytest.param(
        lambda: tasks.LQR().fisher_information("policy"),
        UnsupportedError,
        "`policy`",
        id="lqr-fisher-of-str",
    ),
    pytest.param(
        lambda: tasks.LQR().gradient(None), UnsupportedError, "`policy`", id="lqr-gradient-none"
    ),
    pytest.param(
        lambda: tasks.LQR(state_coef=torch.ones(2)).expected_return(
            LG(torch.zeros(3, dtype=F64), 1.0)
        ),
        InputDataError,
        "`task` \\(2,\\), `policy` \\(3,\\)",
        id="lqr-task-and-policy-batches",
    ),
    pytest.param(
        lambda: tasks.LQR().gradient(_in_place(LG(), "std", NAN)),
        InputDataError,
        "`policy.std`",
        id="lqr-gradient-of-nan-policy",
    ),
    pytest.param(
        lambda: tasks.LQR().fisher_information(_in_place(LG(), "std", -1.0)),
        InputDataError,
        "`policy.std`",
        id="lqr-fisher-of-negative-std",
    ),
    pytest.param(
        lambda: tasks.LQR().state_moments(torch.tensor(NAN), torch.tensor(1.0)),
        InputDataError,
        "`gain`",
        id="lqr-moments-nan-gain",
    ),
    pytest.param(
        lambda: tasks.LQR().state_moments(-0.2, -1.0),
        InputDataError,
        "`std`",
        id="lqr-moments-negative-std",
    ),
    pytest.param(
        lambda: tasks.LQR().reset((4,), generator="seed"),
        UnsupportedError,
        "`generator`",
        id="lqr-reset-str-generator",
    ),
    pytest.param(
        lambda: tasks.LQR().reset((-4,)), InputDataError, "`shape", id="lqr-reset-negative-shape"
    ),
    pytest.param(lambda: tasks.Bandit(3), UnsupportedError, "`reward`", id="bandit-int-reward"),
    pytest.param(
        lambda: tasks.Bandit(lambda a: a[..., 0], "E[r]"),
        UnsupportedError,
        "`expected_reward`",
        id="bandit-str-expected-reward",
    ),
    pytest.param(
        lambda: _set(tasks.Bandit.linear(), "reward", None),
        UnsupportedError,
        "`reward`",
        id="bandit-set-reward-none",
    ),
    pytest.param(
        lambda: tasks.Bandit.linear().expected_return(LG()),
        UnsupportedError,
        "`policy`",
        id="bandit-return-of-lqr-policy",
    ),
    pytest.param(
        lambda: tasks.Bandit.quadratic().gradient(object()),
        UnsupportedError,
        "`policy`",
        id="bandit-gradient-of-object",
    ),
    pytest.param(
        lambda: tasks.Bandit.linear().expected_return(_in_place(GB(), "mean", INF)),
        InputDataError,
        "`policy.mean`",
        id="bandit-return-of-inf-mean",
    ),
    pytest.param(
        lambda: tasks.Bandit.linear().reset([2.5]),
        InputDataError,
        "`shape",
        id="bandit-reset-fractional-shape",
    ),
    pytest.param(lambda: tasks.fit_lqr("paths"), UnsupportedError, "`paths`", id="fit-lqr-str"),
    pytest.param(
        lambda: tasks.fit_lqr(_paths(), template=3),
        UnsupportedError,
        "`template`",
        id="fit-lqr-int-template",
    ),
    pytest.param(
        lambda: tasks.fit_lqr(_paths(num_paths=1, horizon=2)),
        InputDataError,
        "`paths`",
        id="fit-lqr-too-few-transitions",
    ),
]

# --- rollouts and paths -------------------------------------------------------------------------
ROLLOUT_CASES = [
    pytest.param(
        lambda: tasks.rollout("LQR", LG(), 5), UnsupportedError, "`task`", id="rollout-str-task"
    ),
    pytest.param(
        lambda: tasks.rollout(tasks.LQR(), lambda s: s, 5),
        UnsupportedError,
        "`policy`",
        id="rollout-function-policy",
    ),
    pytest.param(
        lambda: tasks.rollout(tasks.LQR(), LG(), 0), InputDataError, "`num_paths`", id="paths-0"
    ),
    pytest.param(
        lambda: tasks.rollout(tasks.LQR(), LG(), -3),
        InputDataError,
        "`num_paths`",
        id="paths-negative",
    ),
    pytest.param(
        lambda: tasks.rollout(tasks.LQR(), LG(), 2.5), InputDataError, "`num_paths`", id="paths-2.5"
    ),
    pytest.param(
        lambda: tasks.rollout(tasks.LQR(), LG(), "10"),
        InputDataError,
        "`num_paths`",
        id="paths-str",
    ),
    pytest.param(
        lambda: tasks.rollout(tasks.LQR(), LG(), True),
        InputDataError,
        "`num_paths`",
        id="paths-bool",
    ),
    pytest.param(
        lambda: tasks.rollout(tasks.LQR(), LG(), NAN),
        InputDataError,
        "`num_paths`",
        id="paths-nan",
    ),
    pytest.param(
        lambda: tasks.rollout(tasks.LQR(), LG(), 5, generator=0),
        UnsupportedError,
        "`generator`",
        id="rollout-int-generator",
    ),
    pytest.param(
        lambda: tasks.rollout(tasks.LQR(), LG(), 5, generator=torch.Generator),
        UnsupportedError,
        "`generator`",
        id="rollout-generator-class",
    ),
    pytest.param(
        lambda: tasks.rollout(tasks.LQR(), LG(torch.zeros(3, dtype=F64), 1.0), 5, batch_shape=(4,)),
        InputDataError,
        "`policy`",
        id="rollout-policy-batch-vs-batch-shape",
    ),
    pytest.param(
        lambda: tasks.rollout(tasks.LQR(state_coef=torch.ones(2)), LG(), 5, batch_shape=(3,)),
        InputDataError,
        "`task`",
        id="rollout-task-batch-vs-batch-shape",
    ),
    pytest.param(
        lambda: tasks.rollout(
            tasks.LQR(state_coef=torch.ones(2)), LG(torch.zeros(3, dtype=F64), 1.0), 5
        ),
        InputDataError,
        "`policy` \\(3,\\), `task` \\(2,\\)",
        id="rollout-policy-batch-vs-task-batch",
    ),
    pytest.param(
        lambda: tasks.rollout(tasks.LQR(), LG(), 5, batch_shape=3),
        InputDataError,
        "`batch_shape`",
        id="rollout-int-batch-shape",
    ),
    pytest.param(
        lambda: tasks.rollout(tasks.LQR(), LG(), 5, batch_shape=(2.5,)),
        InputDataError,
        "`batch_shape",
        id="rollout-fractional-batch-shape",
    ),
    pytest.param(
        lambda: tasks.rollout(tasks.LQR(), _in_place(LG(), "std", NAN), 5),
        InputDataError,
        "`policy.std`",
        id="rollout-nan-policy",
    ),
    pytest.param(
        lambda: tasks.rollout(tasks.LQR(), _in_place(LG(), "std", -1.0), 5),
        InputDataError,
        "`policy.std`",
        id="rollout-negative-std-in-place",
    ),
    pytest.param(
        lambda: tasks.rollout(tasks.Bandit(lambda a: a), GB(), 5),
        InputDataError,
        "`task`",
        id="rollout-reward-of-wrong-shape",
    ),
    pytest.param(
        lambda: tasks.rollout(tasks.Bandit(lambda a: 1.0), GB(), 5),
        InputDataError,
        "`task`",
        id="rollout-reward-not-a-tensor",
    ),
    pytest.param(lambda: _paths().first(0), InputDataError, "`num_paths`", id="first-0"),
    pytest.param(lambda: _paths().first(5), InputDataError, "`num_paths`", id="first-too-many"),
    pytest.param(
        lambda: tasks.Paths(
            torch.zeros(4, 4, 1), torch.zeros(4, 2, 1), torch.zeros(4, 3), torch.zeros(4, 3, 2)
        ),
        InputDataError,
        "`actions`",
        id="paths-of-mismatched-shapes",
    ),
]

# --- update rules and schedules -------------------------------------------------------------
UPDATE_CASES = [
    pytest.param(
        lambda: bq.pg.HarmonicSchedule(0.0), InputDataError, "`offset`", id="harmonic-offset-0"
    ),
    pytest.param(
        lambda: bq.pg.HarmonicSchedule(-20.0),
        InputDataError,
        "`offset`",
        id="harmonic-offset-divides-by-zero-at-j-20",
    ),
    pytest.param(
        lambda: bq.pg.HarmonicSchedule(NAN), InputDataError, "`offset`", id="harmonic-nan-offset"
    ),
    pytest.param(
        lambda: bq.pg.HarmonicSchedule(INF), InputDataError, "`offset`", id="harmonic-inf-offset"
    ),
    pytest.param(
        lambda: bq.pg.HarmonicSchedule("20"), InputDataError, "`offset`", id="harmonic-str-offset"
    ),
    pytest.param(lambda: bq.pg.HarmonicSchedule()(-1), InputDataError, "`j`", id="harmonic-j-neg"),
    pytest.param(lambda: bq.pg.HarmonicSchedule()(2.5), InputDataError, "`j`", id="harmonic-j-2.5"),
    pytest.param(lambda: bq.pg.ConstantSchedule()(-3), InputDataError, "`j`", id="constant-j-neg"),
    pytest.param(
        lambda: bq.pg.Natural(scale_by_determinant="yes"),
        InputDataError,
        "`scale_by_determinant`",
        id="natural-str-flag",
    ),
    pytest.param(
        lambda: bq.pg.Conventional().direction("posterior"),
        UnsupportedError,
        "`posterior`",
        id="conventional-of-str",
    ),
    pytest.param(
        lambda: bq.pg.VarianceScaled().direction(torch.zeros(2)),
        UnsupportedError,
        "`posterior`",
        id="variance-scaled-of-tensor",
    ),
    pytest.param(
        lambda: bq.pg.SignalToNoise().direction(None),
        UnsupportedError,
        "`posterior`",
        id="signal-to-noise-of-none",
    ),
    pytest.param(
        lambda: bq.pg.Natural().direction(_posterior(fisher=None)),
        InputDataError,
        "`posterior`",
        id="natural-without-fisher",
    ),
]


# --- bq.pg.optimize and its dataclasses ------------------------------------------------------
class CountingSampler:
    """Gaussian bandit policies on r(a) = -(a - 2)^2; counts its calls (there must be none)."""

    task = tasks.Bandit(lambda a: -(a[..., 0] - 2.0).square())

    def __init__(self, wrong_shape: bool = False) -> None:
        self.calls = 0
        self.wrong_shape = wrong_shape

    def __call__(self, theta, num_paths, generator):
        self.calls += 1
        policy = GB(theta[..., 0], theta[..., 1])
        paths = tasks.rollout(self.task, policy, num_paths, generator=generator)
        if self.wrong_shape:  # the scores of one run only
            return bq.pg.PathBatch(paths.scores[:1], paths.returns[:1])
        return bq.pg.PathBatch(paths.scores, paths.returns)


def _optimize(sampler=None, **changes):
    args = dict(
        sampler=sampler if sampler is not None else CountingSampler(),
        estimator=bq.pg.MonteCarlo(),
        theta=torch.tensor([[0.0, 1.0]] * 3, dtype=F64),
        num_updates=3,
        sample_size=10,
        learning_rate=0.1,
        generator=torch.Generator().manual_seed(0),
    )
    args.update(changes)
    return bq.pg.optimize(**args)


OPTIMIZE_CASES = [
    pytest.param({"num_updates": -1}, InputDataError, "`num_updates`", id="updates-negative"),
    pytest.param({"num_updates": 2.5}, InputDataError, "`num_updates`", id="updates-2.5"),
    pytest.param({"num_updates": "10"}, InputDataError, "`num_updates`", id="updates-str"),
    pytest.param({"num_updates": True}, InputDataError, "`num_updates`", id="updates-bool"),
    pytest.param({"sample_size": 0}, InputDataError, "`sample_size`", id="sample-size-0"),
    pytest.param({"sample_size": 2.5}, InputDataError, "`sample_size`", id="sample-size-2.5"),
    pytest.param({"sample_size": "10"}, InputDataError, "`sample_size`", id="sample-size-str"),
    pytest.param({"learning_rate": NAN}, InputDataError, "`learning_rate`", id="rate-nan"),
    pytest.param({"learning_rate": -0.1}, InputDataError, "`learning_rate`", id="rate-negative"),
    pytest.param({"learning_rate": INF}, InputDataError, "`learning_rate`", id="rate-inf"),
    pytest.param(
        {"learning_rate": torch.tensor([0.1, NAN], dtype=F64)},
        InputDataError,
        "`learning_rate`",
        id="rate-component-nan",
    ),
    pytest.param(
        {"learning_rate": torch.full((3,), 0.1, dtype=F64)},
        InputDataError,
        "`learning_rate`",
        id="rate-of-wrong-length",
    ),
    pytest.param(
        {"learning_rate": torch.full((2, 2), 0.1, dtype=F64)},
        InputDataError,
        "`learning_rate`",
        id="rate-of-wrong-batch",
    ),
    pytest.param({"learning_rate": "0.1"}, InputDataError, "`learning_rate`", id="rate-str"),
    pytest.param(
        {"theta": torch.tensor([[0.0, NAN]], dtype=F64)}, InputDataError, "`theta`", id="theta-nan"
    ),
    pytest.param({"theta": torch.tensor(0.5)}, InputDataError, "`theta`", id="theta-0d"),
    pytest.param({"theta": torch.zeros(3, 0)}, InputDataError, "`theta`", id="theta-n-0"),
    pytest.param({"theta": [[0.0, "a"]]}, InputDataError, "`theta`", id="theta-str-entry"),
    pytest.param({"estimator": "mc"}, UnsupportedError, "`estimator`", id="estimator-str"),
    pytest.param({"sampler": 42}, UnsupportedError, "`sampler`", id="sampler-int"),
    pytest.param(
        {"schedule": lambda j: 1.0 / (2 - j)},
        InputDataError,
        "`schedule`",
        id="schedule-dividing-by-zero",
    ),
    pytest.param({"schedule": lambda j: -1.0}, InputDataError, "`schedule", id="schedule-negative"),
    pytest.param({"schedule": lambda j: math.nan}, InputDataError, "`schedule", id="schedule-nan"),
    pytest.param({"schedule": 0.5}, UnsupportedError, "`schedule`", id="schedule-number"),
    pytest.param({"update": "natural"}, UnsupportedError, "`update`", id="update-str"),
    pytest.param(
        {"update": bq.pg.Natural()}, UnsupportedError, "`update`", id="natural-without-fisher"
    ),
    pytest.param({"fisher": "exact"}, UnsupportedError, "`fisher`", id="fisher-source-str"),
    pytest.param({"evaluate": 1.0}, UnsupportedError, "`evaluate`", id="evaluate-number"),
    pytest.param({"callback": "print"}, UnsupportedError, "`callback`", id="callback-str"),
    pytest.param({"maximize": "yes"}, InputDataError, "`maximize`", id="maximize-str"),
    pytest.param({"generator": 0}, UnsupportedError, "`generator`", id="generator-int"),
    pytest.param(
        {"checkpoint_every": 0}, InputDataError, "`checkpoint_every`", id="checkpoint-every-0"
    ),
    pytest.param(
        {"checkpoint_every": 2.5},
        InputDataError,
        "`checkpoint_every`",
        id="checkpoint-every-2.5",
    ),
    pytest.param({"resume": "no"}, InputDataError, "`resume`", id="resume-str"),
]

DATACLASS_CASES = [
    pytest.param(
        lambda: bq.pg.AdaptiveSampleSize(initial=0), InputDataError, "`initial`", id="initial-0"
    ),
    pytest.param(
        lambda: bq.pg.AdaptiveSampleSize(increment=2.5),
        InputDataError,
        "`increment`",
        id="increment-2.5",
    ),
    pytest.param(
        lambda: bq.pg.AdaptiveSampleSize(increment=-5),
        InputDataError,
        "`increment`",
        id="increment-negative",
    ),
    pytest.param(
        lambda: bq.pg.AdaptiveSampleSize(initial=10, max_paths=5),
        InputDataError,
        "`max_paths`",
        id="max-paths-below-initial",
    ),
    pytest.param(
        lambda: bq.pg.AdaptiveSampleSize(max_paths="40"),
        InputDataError,
        "`max_paths`",
        id="max-paths-str",
    ),
    pytest.param(lambda: bq.pg.AdaptiveSampleSize(z=NAN), InputDataError, "`z`", id="z-nan"),
    pytest.param(lambda: bq.pg.AdaptiveSampleSize(z=-1.0), InputDataError, "`z`", id="z-negative"),
    pytest.param(
        lambda: bq.pg.PathBatch(torch.full((2, 5, 2), NAN, dtype=F64), torch.zeros(2, 5)),
        InputDataError,
        "`scores`",
        id="path-batch-nan-scores",
    ),
    pytest.param(
        lambda: bq.pg.PathBatch(torch.zeros(2, 5, 2, dtype=F64), torch.zeros(2, 4)),
        InputDataError,
        "`returns`",
        id="path-batch-returns-of-other-length",
    ),
]


@pytest.mark.parametrize(
    ("make", "error", "pattern"),
    POLICY_CASES + TASK_CASES + ROLLOUT_CASES + UPDATE_CASES + DATACLASS_CASES,
)
def test_bad_input_is_rejected_naming_the_argument(make, error, pattern):
    assert issubclass(error, BQError)
    with pytest.raises(error, match=pattern):
        make()


@pytest.mark.parametrize(("changes", "error", "pattern"), OPTIMIZE_CASES)
def test_bad_optimize_argument_is_rejected_before_any_work(changes, error, pattern):
    changes = dict(changes)
    sampler = changes.pop("sampler", None)
    counting = CountingSampler()
    evaluated = []
    changes.setdefault("evaluate", lambda theta: evaluated.append(theta) or theta[..., 0])
    with pytest.raises(error, match=pattern):
        _optimize(sampler if sampler is not None else counting, **changes)
    assert counting.calls == 0 and not evaluated  # nothing was sampled or evaluated


def test_a_sampler_of_the_wrong_batch_is_reported():
    sampler = CountingSampler(wrong_shape=True)
    with pytest.raises(InputDataError, match="`sampler`"):
        _optimize(sampler)
    assert sampler.calls == 1


def test_invalid_values_leave_the_object_unchanged():
    policy = LG(-0.3, 0.7)
    with pytest.raises(InputDataError, match="`theta"):
        policy.theta = torch.tensor([-0.5, -1.0], dtype=F64)
    with pytest.raises(InputDataError, match="`std`"):
        policy.std = -1.0
    torch.testing.assert_close(policy.theta, torch.tensor([-0.3, 0.7], dtype=F64))
    task = tasks.LQR()
    with pytest.raises(InputDataError, match="`noise_variance`"):
        task.noise_variance = -1.0
    assert task.noise_variance.item() == 0.01


def test_library_errors_keep_the_builtin_types():
    """Old ``except ValueError`` / ``except TypeError`` handlers keep working."""
    with pytest.raises(ValueError, match="`num_paths`"):
        tasks.rollout(tasks.LQR(), LG(), 0)
    with pytest.raises(TypeError, match="`task`"):
        tasks.rollout(None, LG(), 5)
