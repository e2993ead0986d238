"""Parameterised stochastic policies (torch modules) with log-probabilities and path scores."""

from policies.base import Policy

__all__ = ["Policy"]
