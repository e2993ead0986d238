"""Bayesian policy gradient: gradient estimators as Bayesian quadrature (Models 1 and 2).

The policy gradient :math:`\\nabla_\\theta \\eta = \\int R(\\xi) \\nabla_\\theta \\Pr(\\xi;
\\theta) d\\xi` is an integral; :class:`Model1` and :class:`Model2` are :func:`bq.integrate`
with Fisher kernels, and :class:`MonteCarlo` is the likelihood-ratio estimator on the same paths.
This package speaks to policies and tasks only through score and return tensors.
"""

from bq.pg.actor_critic import BayesianActorCritic
from bq.pg.baseline import MonteCarloBaseline
from bq.pg.batches import PathBatch, StepBatch
from bq.pg.estimators import Model1, Model2, RewardNoise
from bq.pg.fisher import (
    damped_empirical_fisher,
    damped_step_fisher,
    empirical_fisher,
    sherman_morrison_inverse,
    stepwise_fisher,
)
from bq.pg.interface import FisherMixin, FisherModelEstimator, FisherUse, GradientEstimator
from bq.pg.line_search import KLBacktracking, LineSearch, PolicyDivergence
from bq.pg.monte_carlo import MonteCarlo
from bq.pg.optimize import AdaptiveSampleSize, History, OptimizeConfig, optimize
from bq.pg.posterior import GradientPosterior
from bq.pg.steps import StepEstimator
from bq.pg.updates import (
    BatchUpdateRule,
    ConstantSchedule,
    Conventional,
    HarmonicSchedule,
    Natural,
    Schedule,
    SignalToNoise,
    TorchOptimizer,
    TrustRegion,
    UncertaintyAware,
    UpdateRule,
    VarianceScaled,
)

__all__ = [
    "AdaptiveSampleSize",
    "BatchUpdateRule",
    "BayesianActorCritic",
    "ConstantSchedule",
    "Conventional",
    "FisherMixin",
    "FisherModelEstimator",
    "FisherUse",
    "GradientEstimator",
    "GradientPosterior",
    "HarmonicSchedule",
    "History",
    "KLBacktracking",
    "LineSearch",
    "Model1",
    "Model2",
    "MonteCarlo",
    "MonteCarloBaseline",
    "Natural",
    "OptimizeConfig",
    "PathBatch",
    "PolicyDivergence",
    "RewardNoise",
    "Schedule",
    "SignalToNoise",
    "StepBatch",
    "StepEstimator",
    "TorchOptimizer",
    "TrustRegion",
    "UncertaintyAware",
    "UpdateRule",
    "VarianceScaled",
    "damped_empirical_fisher",
    "damped_step_fisher",
    "empirical_fisher",
    "optimize",
    "sherman_morrison_inverse",
    "stepwise_fisher",
]
