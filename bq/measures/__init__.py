"""Measures to integrate against."""

from bq.measures.base import Measure
from bq.measures.empirical import EmpiricalMeasure
from bq.measures.gaussian import GaussianMeasure
from bq.measures.mixture import MixtureMeasure
from bq.measures.product import ProductMeasure
from bq.measures.score import ScoreGradientMeasure, ScoreMeasure, gaussian_bandit_scores
from bq.measures.uniform import UniformMeasure

__all__ = [
    "EmpiricalMeasure",
    "GaussianMeasure",
    "Measure",
    "MixtureMeasure",
    "ProductMeasure",
    "ScoreGradientMeasure",
    "ScoreMeasure",
    "UniformMeasure",
    "gaussian_bandit_scores",
]
