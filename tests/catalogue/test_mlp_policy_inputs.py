"""Bad inputs to the MLP policies: constructors, log-probabilities, sampling and scores.

Each case is one bad input. It must raise one of the library's own exceptions (``bq.exceptions``)
with a message that names the argument, before any work is done.
"""

from __future__ import annotations

import math

import pytest
import torch

import policies.mlp
from bq.exceptions import BQError, InputDataError, UnsupportedError
from policies import CategoricalMLPPolicy, GaussianMLPPolicy, Policy

F64 = torch.float64
NAN, INF = math.nan, math.inf
CAT, GAUSS = CategoricalMLPPolicy, GaussianMLPPolicy


def _cat():
    return CAT(4, 3, hidden_sizes=(5,), generator=torch.Generator().manual_seed(0))


def _gauss():
    return GAUSS(4, 2, hidden_sizes=(5,), generator=torch.Generator().manual_seed(0))


def _states(*lead, width=4):
    return torch.zeros(*lead, width, dtype=F64)


def _nan_states():
    states = _states(3)
    states[1, 2] = NAN
    return states


def _actions(*values):
    return torch.tensor(values, dtype=F64).reshape(-1, 1)


# --- constructors ------------------------------------------------------------------------------
CONSTRUCTOR_CASES = [
    pytest.param(lambda: CAT(0, 2), InputDataError, "`observation_dim`", id="cat-obs-dim-0"),
    pytest.param(lambda: CAT(2.5, 2), InputDataError, "`observation_dim`", id="cat-obs-dim-2.5"),
    pytest.param(lambda: CAT("4", 2), InputDataError, "`observation_dim`", id="cat-obs-dim-str"),
    pytest.param(lambda: CAT(True, 2), InputDataError, "`observation_dim`", id="cat-obs-dim-bool"),
    pytest.param(lambda: CAT(4, 0), InputDataError, "`num_actions`", id="cat-num-actions-0"),
    pytest.param(lambda: CAT(4, -2), InputDataError, "`num_actions`", id="cat-num-actions-neg"),
    pytest.param(lambda: CAT(4, NAN), InputDataError, "`num_actions`", id="cat-num-actions-nan"),
    pytest.param(lambda: GAUSS(-1, 1), InputDataError, "`observation_dim`", id="gauss-obs-neg"),
    pytest.param(lambda: GAUSS(4, 0), InputDataError, "`action_dim`", id="gauss-action-dim-0"),
    pytest.param(lambda: GAUSS(4, 1.5), InputDataError, "`action_dim`", id="gauss-action-dim-1.5"),
    pytest.param(lambda: CAT(4, 2, 32), InputDataError, "`hidden_sizes`", id="hidden-int"),
    pytest.param(lambda: CAT(4, 2, "32"), InputDataError, "`hidden_sizes`", id="hidden-str"),
    pytest.param(
        lambda: CAT(4, 2, torch.tensor([32, 32])),
        InputDataError,
        "`hidden_sizes`",
        id="hidden-tensor",
    ),
    pytest.param(lambda: CAT(4, 2, (32, 0)), InputDataError, "`hidden_sizes\\[1\\]`", id="h-0"),
    pytest.param(lambda: CAT(4, 2, (-8,)), InputDataError, "`hidden_sizes\\[0\\]`", id="h-neg"),
    pytest.param(lambda: GAUSS(4, 1, (8.5,)), InputDataError, "`hidden_sizes\\[0\\]`", id="h-frac"),
    pytest.param(
        lambda: GAUSS(4, 1, (8, None)), InputDataError, "`hidden_sizes\\[1\\]`", id="h-none"
    ),
    pytest.param(
        lambda: CAT(4, 2, activation="sigmoid"), InputDataError, "`activation`", id="act-unknown"
    ),
    pytest.param(
        lambda: GAUSS(4, 1, activation="Tanh"), InputDataError, "`activation`", id="act-case"
    ),
    pytest.param(
        lambda: CAT(4, 2, activation=torch.tanh), UnsupportedError, "`activation`", id="act-fn"
    ),
    pytest.param(lambda: CAT(4, 2, dtype=torch.int64), InputDataError, "`dtype`", id="dtype-int"),
    pytest.param(lambda: GAUSS(4, 1, dtype="float64"), InputDataError, "`dtype`", id="dtype-str"),
    pytest.param(
        lambda: CAT(4, 2, dtype=torch.float16), InputDataError, "`dtype`", id="dtype-half"
    ),
    pytest.param(lambda: CAT(4, 2, generator=0), UnsupportedError, "`generator`", id="gen-int"),
    pytest.param(
        lambda: GAUSS(4, 1, generator=torch.Generator),
        UnsupportedError,
        "`generator`",
        id="gen-class",
    ),
    pytest.param(lambda: GAUSS(4, 2, log_std=NAN), InputDataError, "`log_std`", id="log-std-nan"),
    pytest.param(
        lambda: GAUSS(4, 2, log_std=[0.0, INF]), InputDataError, "`log_std`", id="log-std-inf"
    ),
    pytest.param(
        lambda: GAUSS(4, 2, log_std=[0.0, 0.0, 0.0]),
        InputDataError,
        "`log_std`",
        id="log-std-width",
    ),
    pytest.param(lambda: GAUSS(4, 2, log_std="0"), InputDataError, "`log_std`", id="log-std-str"),
    pytest.param(lambda: GAUSS(4, 2, log_std=True), InputDataError, "`log_std`", id="log-std-bool"),
]

# --- methods -----------------------------------------------------------------------------------
METHOD_CASES = [
    pytest.param(
        lambda: _cat().log_prob(_states(3, width=5), _actions(0, 1, 2)),
        InputDataError,
        "`states`",
        id="cat-log-prob-wrong-obs-width",
    ),
    pytest.param(
        lambda: _gauss().sample(_states(3, width=3)),
        InputDataError,
        "`states`",
        id="gauss-sample-wrong-obs-width",
    ),
    pytest.param(
        lambda: _cat().sample(torch.tensor(0.0, dtype=F64)),
        InputDataError,
        "`states`",
        id="cat-sample-scalar-state",
    ),
    pytest.param(
        lambda: _cat().sample(_nan_states()), InputDataError, "`states`", id="cat-sample-nan-obs"
    ),
    pytest.param(
        lambda: _gauss().log_prob(_nan_states(), torch.zeros(3, 2, dtype=F64)),
        InputDataError,
        "`states`",
        id="gauss-log-prob-nan-obs",
    ),
    pytest.param(
        lambda: _cat().scores(_nan_states(), _actions(0, 1, 2)),
        InputDataError,
        "`states`",
        id="cat-scores-nan-obs",
    ),
    pytest.param(
        lambda: _gauss().mean(torch.full((2, 4), INF, dtype=F64)),
        InputDataError,
        "`states`",
        id="gauss-mean-inf-obs",
    ),
    pytest.param(
        lambda: _cat().probs("state"), InputDataError, "`states`", id="cat-probs-str-states"
    ),
    pytest.param(
        lambda: _cat().log_prob(_states(3), _actions(0, 3, 1)),
        InputDataError,
        "`actions`",
        id="cat-action-too-large",
    ),
    pytest.param(
        lambda: _cat().log_prob(_states(3), _actions(0, -1, 1)),
        InputDataError,
        "`actions`",
        id="cat-action-negative",
    ),
    pytest.param(
        lambda: _cat().scores(_states(3), _actions(0, 1.5, 1)),
        InputDataError,
        "`actions`",
        id="cat-action-fractional",
    ),
    pytest.param(
        lambda: _cat().scores(_states(3), _actions(0, NAN, 1)),
        InputDataError,
        "`actions`",
        id="cat-action-nan",
    ),
    pytest.param(
        lambda: _cat().log_prob(_states(3), torch.tensor([[0], [5], [1]])),
        InputDataError,
        "`actions`",
        id="cat-long-action-out-of-range",
    ),
    pytest.param(
        lambda: _cat().log_prob(_states(3), torch.zeros(3, 2, dtype=F64)),
        InputDataError,
        "`actions`",
        id="cat-actions-of-width-2",
    ),
    pytest.param(
        lambda: _cat().log_prob(_states(3), torch.zeros(3, 1, dtype=torch.bool)),
        InputDataError,
        "`actions`",
        id="cat-bool-actions",
    ),
    pytest.param(
        lambda: _cat().log_prob(_states(3), _actions(0, 1)),
        InputDataError,
        "`actions`",
        id="cat-actions-of-another-length",
    ),
    pytest.param(
        lambda: _gauss().log_prob(_states(3), torch.zeros(3, 1, dtype=F64)),
        InputDataError,
        "`actions`",
        id="gauss-actions-of-width-1",
    ),
    pytest.param(
        lambda: _gauss().scores(_states(3), torch.full((3, 2), NAN, dtype=F64)),
        InputDataError,
        "`actions`",
        id="gauss-nan-actions",
    ),
    pytest.param(
        lambda: _cat().sample(_states(3), generator=0),
        UnsupportedError,
        "`generator`",
        id="cat-sample-int-generator",
    ),
    pytest.param(
        lambda: _gauss().sample(_states(3), generator="seed"),
        UnsupportedError,
        "`generator`",
        id="gauss-sample-str-generator",
    ),
    pytest.param(
        lambda: _cat().path_scores(_states(3), _actions(0, 1, 2)),
        InputDataError,
        "`states`",
        id="path-scores-without-a-time-axis",
    ),
    pytest.param(
        lambda: _cat().path_scores(_states(2, 3), torch.zeros(2, 4, 1, dtype=F64)),
        InputDataError,
        "`actions`",
        id="path-scores-actions-of-another-length",
    ),
    pytest.param(
        lambda: _cat().path_scores(
            _states(2, 3), torch.zeros(2, 3, 1), torch.ones(2, 4, dtype=torch.bool)
        ),
        InputDataError,
        "`mask`",
        id="path-scores-mask-of-another-shape",
    ),
    pytest.param(
        lambda: _gauss().path_scores(
            _states(2, 3), torch.zeros(2, 3, 2), torch.full((2, 3), 2.0, dtype=F64)
        ),
        InputDataError,
        "`mask`",
        id="path-scores-mask-of-2",
    ),
    pytest.param(
        lambda: _gauss().path_scores(_states(2, 3), torch.zeros(2, 3, 2), [[True] * 3] * 2),
        UnsupportedError,
        "`mask`",
        id="path-scores-list-mask",
    ),
    pytest.param(
        lambda: _cat().path_scores(
            _nan_states().reshape(3, 1, 4).expand(3, 2, 4),
            torch.zeros(3, 2, 1),
            torch.ones(3, 2, dtype=torch.bool),
        ),
        InputDataError,
        "`states`",
        id="path-scores-nan-obs-in-a-step",
    ),
    pytest.param(
        lambda: _cat().path_scores(
            _states(2, 3), torch.full((2, 3, 1), 7.0), torch.ones(2, 3, dtype=torch.bool)
        ),
        InputDataError,
        "`actions`",
        id="path-scores-action-out-of-range-in-a-step",
    ),
]


@pytest.mark.parametrize(("make", "error", "pattern"), CONSTRUCTOR_CASES + METHOD_CASES)
def test_bad_input_is_rejected_naming_the_argument(make, error, pattern):
    assert issubclass(error, BQError)
    with pytest.raises(error, match=pattern):
        make()


@pytest.fixture
def no_scores(monkeypatch):
    """Fail if a score computation starts."""

    def forbidden(*args, **kwargs):
        raise AssertionError("scores started before the inputs were validated")

    monkeypatch.setattr(policies.mlp, "vmap", forbidden)
    monkeypatch.setattr(Policy, "scores", forbidden)


@pytest.mark.parametrize(
    "call",
    [
        pytest.param(lambda p: p.scores(_states(3), _actions(0, 4, 1)), id="scores"),
        pytest.param(
            lambda p: p.path_scores(_states(3, 1), _actions(0, 1, 9).reshape(3, 1, 1)),
            id="path-scores",
        ),
    ],
)
def test_bad_scores_input_is_rejected_before_any_work(call, no_scores):
    policy = _cat()
    with pytest.raises(InputDataError, match="`actions`"):
        call(policy)


def test_a_bad_constructor_argument_draws_nothing():
    generator = torch.Generator().manual_seed(0)
    state = generator.get_state()
    with pytest.raises(InputDataError, match="`activation`"):
        CAT(4, 2, activation="sigmoid", generator=generator)
    with pytest.raises(InputDataError, match="`log_std`"):
        GAUSS(4, 2, log_std=NAN, generator=generator)
    assert torch.equal(generator.get_state(), state)


def test_steps_that_did_not_happen_are_not_checked():
    """Padding after the end of a path may hold anything: only the mask's steps are checked."""
    policy = _cat()
    states, actions = _states(2, 3), torch.zeros(2, 3, 1, dtype=F64)
    mask = torch.tensor([[True, True, False], [True, False, False]])
    states[~mask], actions[~mask] = NAN, 99.0
    assert torch.isfinite(policy.path_scores(states, actions, mask)).all()
