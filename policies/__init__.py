"""Parameterised stochastic policies (torch modules) with log-probabilities and scores."""

from policies.base import Policy
from policies.gaussian import (
    BoundedLinearGaussianPolicy,
    GaussianBanditPolicy,
    LinearGaussianPolicy,
)
from policies.mlp import CategoricalMLPPolicy, GaussianMLPPolicy

__all__ = [
    "BoundedLinearGaussianPolicy",
    "CategoricalMLPPolicy",
    "GaussianBanditPolicy",
    "GaussianMLPPolicy",
    "LinearGaussianPolicy",
    "Policy",
]
