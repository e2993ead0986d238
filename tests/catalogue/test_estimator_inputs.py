"""Bad inputs to the gradient estimators, the Fisher estimators and the fits.

Covers ``bq.pg.Model1``, ``Model2``, ``MonteCarlo`` (constructors and ``estimate``),
``RewardNoise``, ``bq.pg.empirical_fisher``, ``stepwise_fisher``, ``sherman_morrison_inverse``,
the natural step of a ``GradientPosterior``, ``bq.fit_hyperparameters``, ``bq.integrate_fitted``,
``bq.fit_feature_scale_and_noise`` and ``bq.fit_feature_scale``. Each case raises a
``bq.exceptions`` error whose message names the argument; the estimator and fitting cases also
check that the error comes before any work (no fit, no integration, no kernel evaluation).
"""

from __future__ import annotations

import math
import re

import gpytorch
import pytest
import torch

import bq
import bq.pg.estimators
from bq.exceptions import BQError, InputDataError, NumericalError

F64 = torch.float64
NAN, INF = math.nan, math.inf


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def scores(m: int = 6, n: int = 2, *batch: int) -> torch.Tensor:
    return torch.randn(*batch, m, n, dtype=F64, generator=_gen(1))


def returns(m: int = 6, *batch: int) -> torch.Tensor:
    return torch.randn(*batch, m, dtype=F64, generator=_gen(2))


def eye(n: int = 2) -> torch.Tensor:
    return torch.eye(n, dtype=F64)


def with_entry(t: torch.Tensor, value: float) -> torch.Tensor:
    t = t.clone()
    t.view(-1)[0] = value
    return t


SINGULAR = torch.tensor([[1.0, 1.0], [1.0, 1.0]], dtype=F64)
INDEFINITE = torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=F64)
ASYMMETRIC = torch.tensor([[2.0, 0.5], [0.0, 1.0]], dtype=F64)
# positive pivots in float64 Cholesky, yet rank one to working precision
NEARLY_SINGULAR = torch.tensor([[1.0, 1.0], [1.0, 1.0 + 1e-15]], dtype=F64)

# (id, call, exception, argument named in the message)
ESTIMATOR_CASES = [
    ("model1-fisher-nan", lambda: bq.pg.Model1(fisher=with_entry(eye(), NAN)), "fisher"),
    ("model2-fisher-inf", lambda: bq.pg.Model2(fisher=with_entry(eye(), INF)), "fisher"),
    ("model1-fisher-asymmetric", lambda: bq.pg.Model1(fisher=ASYMMETRIC), "fisher"),
    ("model2-fisher-singular", lambda: bq.pg.Model2(fisher=SINGULAR), "fisher"),
    ("model2-fisher-nearly-singular", lambda: bq.pg.Model2(fisher=NEARLY_SINGULAR), "fisher"),
    ("model1-fisher-indefinite", lambda: bq.pg.Model1(fisher=INDEFINITE), "fisher"),
    ("model1-fisher-not-square", lambda: bq.pg.Model1(fisher=torch.ones(2, 3)), "fisher"),
    ("model2-fisher-vector", lambda: bq.pg.Model2(fisher=torch.ones(2)), "fisher"),
    ("model2-fisher-empty", lambda: bq.pg.Model2(fisher=torch.ones(0, 0)), "fisher"),
    ("model2-fisher-str", lambda: bq.pg.Model2(fisher="identity"), "fisher"),
    ("model1-fisher-bool", lambda: bq.pg.Model1(fisher=torch.eye(2, dtype=torch.bool)), "fisher"),
    ("mc-fisher-singular", lambda: bq.pg.MonteCarlo(fisher=SINGULAR), "fisher"),
    ("mc-fisher-nan", lambda: bq.pg.MonteCarlo(fisher=with_entry(eye(), NAN)), "fisher"),
    ("mc-fisher-indefinite", lambda: bq.pg.MonteCarlo(fisher=INDEFINITE), "fisher"),
    ("model1-noise-negative", lambda: bq.pg.Model1(noise=-1.0), "noise"),
    ("model2-noise-nan", lambda: bq.pg.Model2(noise=NAN), "noise"),
    ("model2-noise-inf", lambda: bq.pg.Model2(noise=INF), "noise"),
    ("model1-noise-str", lambda: bq.pg.Model1(noise="small"), "noise"),
    ("model1-noise-bool", lambda: bq.pg.Model1(noise=True), "noise"),
    ("model2-noise-negative-entry", lambda: bq.pg.Model2(noise=-torch.ones(6)), "noise"),
    ("model2-noise-nan-entry", lambda: bq.pg.Model2(noise=with_entry(torch.ones(6), NAN)), "noise"),
    ("model2-reward-noise-type", lambda: bq.pg.Model2(reward_noise=0.5), "reward_noise"),
    ("model1-noise-model-unknown", lambda: bq.pg.Model1(noise_model="robust"), "noise_model"),
    ("model2-noise-model-type", lambda: bq.pg.Model2(noise_model=1), "noise_model"),
    (
        "model2-heteroscedastic-with-noise",
        lambda: bq.pg.Model2(noise=0.1, noise_model="heteroscedastic"),
        "noise",
    ),
    (
        "model1-heteroscedastic-with-sparsify",
        lambda: bq.pg.Model1(sparsify=0.1, noise_model="heteroscedastic"),
        "sparsify",
    ),
    (
        "model2-heteroscedastic-with-reward-noise",
        lambda: bq.pg.Model2(
            reward_noise=bq.pg.RewardNoise(1.0, 20), noise_model="heteroscedastic"
        ),
        "reward_noise",
    ),
    (
        "model2-heteroscedastic-estimate-noise",
        lambda: bq.pg.Model2(noise_model="heteroscedastic").estimate(
            scores(), returns(), noise=0.1
        ),
        "noise",
    ),
    (
        "model1-sandwich-with-noise",
        lambda: bq.pg.Model1(noise=0.1, noise_model="sandwich"),
        "noise",
    ),
    (
        "model2-sandwich-with-sparsify",
        lambda: bq.pg.Model2(sparsify=0.1, noise_model="sandwich"),
        "sparsify",
    ),
    (
        "model1-sandwich-with-reward-noise",
        lambda: bq.pg.Model1(reward_noise=bq.pg.RewardNoise(1.0, 20), noise_model="sandwich"),
        "reward_noise",
    ),
    (
        "model2-sandwich-estimate-noise",
        lambda: bq.pg.Model2(noise_model="sandwich").estimate(scores(), returns(), noise=0.1),
        "noise",
    ),
    (  # the default is the sandwich: a noise per call needs the journal's model
        "model1-default-estimate-noise",
        lambda: bq.pg.Model1(eye()).estimate(scores(), returns(), noise=0.1),
        "noise",
    ),
    (
        "model2-sandwich-two-paths",
        lambda: bq.pg.Model2(noise_model="sandwich").estimate(scores()[:2], returns()[:2]),
        "scores",
    ),
    (
        "posterior-df-two",
        lambda: bq.pg.GradientPosterior(torch.zeros(2), torch.eye(2), df=2.0),
        "df",
    ),
    (
        "model2-heteroscedastic-two-paths",
        lambda: bq.pg.Model2(eye(), noise_model="heteroscedastic").estimate(scores(2), returns(2)),
        "scores",
    ),
    ("reward-noise-negative", lambda: bq.pg.RewardNoise(-1.0, 20), "RewardNoise.variance"),
    ("reward-noise-nan", lambda: bq.pg.RewardNoise(NAN, 20), "RewardNoise.variance"),
    ("reward-noise-str", lambda: bq.pg.RewardNoise("loud", 20), "RewardNoise.variance"),
    ("reward-horizon-fraction", lambda: bq.pg.RewardNoise(0.1, 2.5), "RewardNoise.horizon"),
    ("reward-horizon-zero", lambda: bq.pg.RewardNoise(0.1, 0), "RewardNoise.horizon"),
    ("reward-horizon-bool", lambda: bq.pg.RewardNoise(0.1, True), "RewardNoise.horizon"),
    # estimate(...)
    ("scores-nan", lambda: bq.pg.Model1().estimate(with_entry(scores(), NAN), returns()), "scores"),
    (
        "scores-inf",
        lambda: bq.pg.MonteCarlo().estimate(with_entry(scores(), INF), returns()),
        "scores",
    ),
    (
        "returns-inf",
        lambda: bq.pg.Model2().estimate(scores(), with_entry(returns(), INF)),
        "returns",
    ),
    (
        "returns-nan",
        lambda: bq.pg.MonteCarlo().estimate(scores(), with_entry(returns(), NAN)),
        "returns",
    ),
    ("scores-vector", lambda: bq.pg.Model2().estimate(torch.ones(6), returns()), "scores"),
    ("returns-wrong-length", lambda: bq.pg.Model1().estimate(scores(), returns(5)), "returns"),
    ("returns-scalar", lambda: bq.pg.MonteCarlo().estimate(scores(), 1.0), "returns"),
    ("returns-str", lambda: bq.pg.MonteCarlo().estimate(scores(), "high"), "returns"),
    ("empty-sample", lambda: bq.pg.Model1().estimate(scores(0), returns(0)), "scores"),
    ("no-parameters", lambda: bq.pg.Model2().estimate(scores(6, 0), returns()), "scores"),
    ("scores-bool", lambda: bq.pg.Model2().estimate(scores() > 0, returns()), "scores"),
    (
        "scores-complex",
        lambda: bq.pg.Model2().estimate(scores().to(torch.cdouble), returns()),
        "scores",
    ),
    (
        "batch-mismatch",
        lambda: bq.pg.Model1(eye()).estimate(scores(6, 2, 3), returns(6, 4)),
        "returns",
    ),
    (
        "mc-batch-mismatch",
        lambda: bq.pg.MonteCarlo().estimate(scores(6, 2, 3), returns(6, 2)),
        "returns",
    ),
    (
        "estimate-fisher-wrong-n",
        lambda: bq.pg.Model2().estimate(scores(), returns(), fisher=eye(3)),
        "fisher",
    ),
    (
        "estimate-fisher-batch",
        lambda: bq.pg.Model1().estimate(
            scores(6, 2, 4), returns(6, 4), fisher=eye().expand(3, 2, 2)
        ),
        "fisher",
    ),
    (
        "estimate-fisher-singular",
        lambda: bq.pg.Model2().estimate(scores(), returns(), fisher=SINGULAR),
        "fisher",
    ),
    (
        "mc-estimate-fisher-asymmetric",
        lambda: bq.pg.MonteCarlo().estimate(scores(), returns(), fisher=ASYMMETRIC),
        "fisher",
    ),
    (
        "mc-estimate-fisher-wrong-n",
        lambda: bq.pg.MonteCarlo(eye(3)).estimate(scores(), returns()),
        "fisher",
    ),
    (
        "noise-wrong-length",
        lambda: bq.pg.Model2(eye(), noise_model="homoscedastic").estimate(
            scores(), returns(), noise=torch.ones(5)
        ),
        "noise",
    ),
    (
        "noise-batch-mismatch",
        lambda: bq.pg.Model1(eye(), noise_model="homoscedastic").estimate(
            scores(6, 2, 4), returns(6, 4), noise=torch.ones(3, 6)
        ),
        "noise",
    ),
    (
        "estimate-noise-nan",
        lambda: bq.pg.Model1(eye(), noise_model="homoscedastic").estimate(
            scores(), returns(), noise=NAN
        ),
        "noise",
    ),
    (
        "reward-noise-with-bad-noise",
        lambda: bq.pg.Model2(eye(), reward_noise=bq.pg.RewardNoise(0.1, 5)).estimate(
            scores(), returns(), noise=-1.0
        ),
        "noise",
    ),
    (
        "empirical-fisher-rank-deficient",
        lambda: bq.pg.Model2().estimate(scores(1), returns(1)),
        "scores",
    ),
    (
        "empirical-fisher-duplicated-paths",
        lambda: bq.pg.Model1().estimate(scores(1, 3).repeat(50, 1), returns(50)),
        "scores",
    ),
    (
        "empirical-fisher-zero-scores",
        lambda: bq.pg.Model2().estimate(torch.zeros(6, 2, dtype=F64), returns()),
        "scores",
    ),
]

FISHER_CASES = [
    ("empirical-nan", lambda: bq.pg.empirical_fisher(with_entry(scores(), NAN)), "scores"),
    ("empirical-vector", lambda: bq.pg.empirical_fisher(torch.ones(4)), "scores"),
    ("empirical-empty", lambda: bq.pg.empirical_fisher(torch.ones(0, 2)), "scores"),
    ("empirical-str", lambda: bq.pg.empirical_fisher("scores"), "scores"),
    ("stepwise-2d", lambda: bq.pg.stepwise_fisher(torch.ones(5, 2)), "step_scores"),
    (
        "stepwise-inf",
        lambda: bq.pg.stepwise_fisher(with_entry(torch.ones(4, 3, 2), INF)),
        "step_scores",
    ),
    ("stepwise-no-steps", lambda: bq.pg.stepwise_fisher(torch.ones(4, 0, 2)), "step_scores"),
    (
        "sherman-step-sizes-length",
        lambda: bq.pg.sherman_morrison_inverse(scores(), step_sizes=torch.full((5,), 0.5)),
        "step_sizes",
    ),
    (
        "sherman-step-sizes-nan",
        lambda: bq.pg.sherman_morrison_inverse(
            scores(), step_sizes=with_entry(torch.full((6,), 0.5), NAN)
        ),
        "step_sizes",
    ),
    (
        "sherman-step-size-one",
        lambda: bq.pg.sherman_morrison_inverse(scores(), step_sizes=torch.ones(6)),
        "step_sizes",
    ),
    (
        "sherman-initial-singular",
        lambda: bq.pg.sherman_morrison_inverse(scores(), initial_inverse=SINGULAR),
        "initial_inverse",
    ),
    (
        "sherman-initial-wrong-n",
        lambda: bq.pg.sherman_morrison_inverse(scores(), initial_inverse=eye(3)),
        "initial_inverse",
    ),
    (
        "natural-without-fisher",
        lambda: bq.pg.MonteCarlo().estimate(scores(), returns()).natural,
        "fisher",
    ),
    (
        "natural-wrong-shape",
        lambda: bq.pg.GradientPosterior(torch.ones(2, dtype=F64), eye(), eye(3)).natural,
        "fisher",
    ),
]


class CountingRBF(gpytorch.kernels.RBFKernel):
    """An RBF kernel that counts its evaluations."""

    calls = 0

    def forward(self, x1, x2, diag=False, **params):
        CountingRBF.calls += 1
        return super().forward(x1, x2, diag=diag, **params)


def kernel():
    return gpytorch.kernels.ScaleKernel(CountingRBF())


def xs(m: int = 8, d: int = 1) -> torch.Tensor:
    return torch.rand(m, d, dtype=F64, generator=_gen(3))


def ys(m: int = 8) -> torch.Tensor:
    return torch.randn(m, dtype=F64, generator=_gen(4))


NU = bq.measures.GaussianMeasure(torch.zeros(1, dtype=F64), 1.0)

FIT_CASES = [
    ("fit-kernel-type", lambda: bq.fit_hyperparameters("rbf", xs(), ys()), "kernel"),
    ("fit-x-nan", lambda: bq.fit_hyperparameters(kernel(), with_entry(xs(), NAN), ys()), "x"),
    ("fit-y-inf", lambda: bq.fit_hyperparameters(kernel(), xs(), with_entry(ys(), INF)), "y"),
    ("fit-y-wrong-length", lambda: bq.fit_hyperparameters(kernel(), xs(), ys(7)), "y"),
    ("fit-x-batched", lambda: bq.fit_hyperparameters(kernel(), torch.rand(2, 8, 1), ys()), "x"),
    ("fit-x-no-dims", lambda: bq.fit_hyperparameters(kernel(), torch.rand(8, 0), ys()), "x"),
    ("fit-one-point", lambda: bq.fit_hyperparameters(kernel(), xs(1), ys(1)), "x"),
    ("fit-x-str", lambda: bq.fit_hyperparameters(kernel(), "points", ys()), "x"),
    (
        "fit-noise-negative",
        lambda: bq.fit_hyperparameters(kernel(), xs(), ys(), noise=-1.0),
        "noise",
    ),
    ("fit-noise-nan", lambda: bq.fit_hyperparameters(kernel(), xs(), ys(), noise=NAN), "noise"),
    ("fit-noise-str", lambda: bq.fit_hyperparameters(kernel(), xs(), ys(), noise="low"), "noise"),
    (
        "fit-min-noise-negative",
        lambda: bq.fit_hyperparameters(kernel(), xs(), ys(), min_noise=-1e-6),
        "min_noise",
    ),
    (
        "fit-min-noise-inf",
        lambda: bq.fit_hyperparameters(kernel(), xs(), ys(), min_noise=INF),
        "min_noise",
    ),
    (
        "fit-max-iter-zero",
        lambda: bq.fit_hyperparameters(kernel(), xs(), ys(), max_iter=0),
        "max_iter",
    ),
    (
        "fit-max-iter-fraction",
        lambda: bq.fit_hyperparameters(kernel(), xs(), ys(), max_iter=2.5),
        "max_iter",
    ),
    (
        "fit-max-iter-bool",
        lambda: bq.fit_hyperparameters(kernel(), xs(), ys(), max_iter=True),
        "max_iter",
    ),
    (
        "fit-max-iter-str",
        lambda: bq.fit_hyperparameters(kernel(), xs(), ys(), max_iter="10"),
        "max_iter",
    ),
    (
        "fit-constant-mean-str",
        lambda: bq.fit_hyperparameters(kernel(), xs(), ys(), constant_mean="yes"),
        "constant_mean",
    ),
    (
        "fit-initialize-int",
        lambda: bq.fit_hyperparameters(kernel(), xs(), ys(), initialize=1),
        "initialize",
    ),
    (
        "integrate-fitted-measure",
        lambda: bq.integrate_fitted(kernel(), "normal", xs(), ys()),
        "measure",
    ),
    ("integrate-fitted-x-dims", lambda: bq.integrate_fitted(kernel(), NU, xs(8, 2), ys()), "x"),
    (
        "integrate-fitted-option",
        lambda: bq.integrate_fitted(kernel(), NU, xs(), ys(), max_iters=5),
        "max_iters",
    ),
    (
        "integrate-fitted-max-iter",
        lambda: bq.integrate_fitted(kernel(), NU, xs(), ys(), max_iter=0),
        "max_iter",
    ),
    (
        "integrate-fitted-y-nan",
        lambda: bq.integrate_fitted(kernel(), NU, xs(), with_entry(ys(), NAN)),
        "y",
    ),
]


def phi(m: int = 8, r: int = 3, *batch: int) -> torch.Tensor:
    return torch.randn(*batch, m, r, dtype=F64, generator=_gen(5))


def obs(m: int = 8, d: int = 1, *batch: int) -> torch.Tensor:
    return torch.randn(*batch, m, d, dtype=F64, generator=_gen(6))


def var(m: int = 8, d: int = 1) -> torch.Tensor:
    return torch.ones(d, m, dtype=F64)


FEATURE_CASES = [
    (
        "ffsn-features-nan",
        lambda: bq.fit_feature_scale_and_noise(with_entry(phi(), NAN), obs()),
        "features",
    ),
    (
        "ffsn-features-vector",
        lambda: bq.fit_feature_scale_and_noise(torch.ones(8), obs()),
        "features",
    ),
    ("ffsn-y-inf", lambda: bq.fit_feature_scale_and_noise(phi(), with_entry(obs(), INF)), "y"),
    ("ffsn-y-wrong-m", lambda: bq.fit_feature_scale_and_noise(phi(), obs(7)), "y"),
    ("ffsn-y-vector", lambda: bq.fit_feature_scale_and_noise(phi(), torch.ones(8)), "y"),
    (
        "ffsn-batch-mismatch",
        lambda: bq.fit_feature_scale_and_noise(phi(8, 3, 3), obs(8, 1, 4)),
        "y",
    ),
    ("ffsn-empty", lambda: bq.fit_feature_scale_and_noise(phi(0), obs(0)), "features"),
    (
        "ffsn-ratios-negative",
        lambda: bq.fit_feature_scale_and_noise(phi(), obs(), ratios=torch.tensor([-1.0, 1.0])),
        "ratios",
    ),
    (
        "ffsn-ratios-2d",
        lambda: bq.fit_feature_scale_and_noise(phi(), obs(), ratios=torch.ones(2, 2)),
        "ratios",
    ),
    (
        "ffsn-ratios-empty",
        lambda: bq.fit_feature_scale_and_noise(phi(), obs(), ratios=torch.ones(0)),
        "ratios",
    ),
    ("ffs-noise-zero", lambda: bq.fit_feature_scale(phi(), obs(), torch.zeros(1, 8)), "noise"),
    ("ffs-noise-nan", lambda: bq.fit_feature_scale(phi(), obs(), with_entry(var(), NAN)), "noise"),
    ("ffs-noise-wrong-m", lambda: bq.fit_feature_scale(phi(), obs(), var(7)), "noise"),
    ("ffs-noise-wrong-d", lambda: bq.fit_feature_scale(phi(), obs(8, 2), var(8, 3)), "noise"),
    ("ffs-noise-vector", lambda: bq.fit_feature_scale(phi(), obs(), torch.ones(8)), "noise"),
    (
        "ffs-scales-nan",
        lambda: bq.fit_feature_scale(phi(), obs(), var(), scales=torch.tensor([NAN])),
        "scales",
    ),
    ("ffs-y-nan", lambda: bq.fit_feature_scale(phi(), with_entry(obs(), NAN), var()), "y"),
]


def _named(argument: str) -> str:
    return re.escape(f"`{argument}`")


def _ids(cases):
    return [c[0] for c in cases]


@pytest.mark.parametrize(("case", "call", "argument"), ESTIMATOR_CASES, ids=_ids(ESTIMATOR_CASES))
def test_estimator_inputs(case, call, argument, no_work):
    with pytest.raises(InputDataError, match=_named(argument)):
        call()


@pytest.mark.parametrize(("case", "call", "argument"), FISHER_CASES, ids=_ids(FISHER_CASES))
def test_fisher_inputs(case, call, argument):
    with pytest.raises(InputDataError, match=_named(argument)):
        call()


def test_natural_step_with_a_singular_fisher_is_a_numerical_error():
    post = bq.pg.GradientPosterior(torch.ones(2, dtype=F64), eye(), NEARLY_SINGULAR)
    with pytest.raises(NumericalError, match=_named("fisher")):
        _ = post.natural


@pytest.mark.parametrize(("case", "call", "argument"), FIT_CASES, ids=_ids(FIT_CASES))
def test_fit_inputs(case, call, argument):
    CountingRBF.calls = 0
    with pytest.raises(InputDataError, match=_named(argument)):
        call()
    assert CountingRBF.calls == 0  # no kernel evaluation before the error


def test_failed_fit_leaves_the_kernel_untouched():
    k = kernel()
    before = [p.detach().clone() for p in k.parameters()]
    with pytest.raises(InputDataError, match=_named("max_iter")):
        bq.fit_hyperparameters(k, xs(), ys(), max_iter=0)
    assert all(torch.equal(a, b) for a, b in zip(before, k.parameters(), strict=True))


@pytest.mark.parametrize(("case", "call", "argument"), FEATURE_CASES, ids=_ids(FEATURE_CASES))
def test_feature_fit_inputs(case, call, argument):
    with pytest.raises(InputDataError, match=_named(argument)):
        call()


def test_every_error_is_a_library_error():
    """The exception classes above are the library's own (one hierarchy under ``BQError``)."""
    assert issubclass(InputDataError, BQError) and issubclass(NumericalError, BQError)


def _lqr_steps(num_paths: int) -> bq.pg.StepBatch:
    import policies
    import tasks

    task, policy = tasks.LQR(), policies.LinearGaussianPolicy(gain=-0.5, std=0.5)
    paths = tasks.rollout(task, policy, num_paths, generator=_gen(3))
    return bq.pg.StepBatch(paths.step_scores, paths.rewards, paths.states, paths.mask)


ACTOR_CRITIC_CASES = [
    ("bac-posterior-unknown", lambda: bq.pg.BayesianActorCritic(posterior="bayes"), "posterior"),
    ("bac-posterior-not-str", lambda: bq.pg.BayesianActorCritic(posterior=1), "posterior"),
    (
        "bac-deshrunk-two-episodes",
        lambda: bq.pg.BayesianActorCritic(max_iterations=0, posterior="deshrunk").estimate_steps(
            _lqr_steps(2)
        ),
        "steps",
    ),
]


@pytest.mark.parametrize(
    ("case", "call", "argument"), ACTOR_CRITIC_CASES, ids=_ids(ACTOR_CRITIC_CASES)
)
def test_actor_critic_inputs(case, call, argument):
    with pytest.raises(InputDataError, match=_named(argument)):
        call()
