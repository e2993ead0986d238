"""Parameterised stochastic policies (torch modules) with log-probabilities and scores."""

from policies.base import Policy
from policies.gaussian import (
    BoundedLinearGaussianPolicy,
    GaussianBanditPolicy,
    LinearGaussianPolicy,
)

__all__ = ["BoundedLinearGaussianPolicy", "GaussianBanditPolicy", "LinearGaussianPolicy", "Policy"]
