"""Measures to integrate against."""

from bq.measures.base import Measure
from bq.measures.gaussian import GaussianMeasure
from bq.measures.score import ScoreGradientMeasure, ScoreMeasure, gaussian_bandit_scores
from bq.measures.uniform import UniformMeasure

__all__ = [
    "GaussianMeasure",
    "Measure",
    "ScoreGradientMeasure",
    "ScoreMeasure",
    "UniformMeasure",
    "gaussian_bandit_scores",
]
