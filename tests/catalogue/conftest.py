"""Shared fixtures of the bad-input catalogue."""

from __future__ import annotations

import pytest

import bq
import bq.pg.fisher_solves
import bq.sparsify
from bq.pg import Model1, Model2


@pytest.fixture
def no_work(monkeypatch):
    """Fail if an estimator starts a fit, a solve, a dictionary or its features."""

    def forbidden(*args, **kwargs):
        raise AssertionError("work started before the inputs were validated")

    for name in (
        "feature_spectrum",
        "gram_spectrum",
        "fit_feature_scale",
        "gram_scale",
        "weight_space",
        "kernel_space",
    ):
        monkeypatch.setattr(bq.pg.fisher_solves, name, forbidden)
    monkeypatch.setattr(bq.sparsify, "ald_dictionary", forbidden)
    for cls in (Model1, Model2):
        for name in ("features", "gram", "rows"):
            monkeypatch.setattr(cls, name, forbidden)
