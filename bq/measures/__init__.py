"""Measures to integrate against."""

from bq.measures.base import Measure
from bq.measures.gaussian import GaussianMeasure
from bq.measures.score import ScoreGradientMeasure, ScoreMeasure
from bq.measures.uniform import UniformMeasure

__all__ = ["GaussianMeasure", "Measure", "ScoreGradientMeasure", "ScoreMeasure", "UniformMeasure"]
