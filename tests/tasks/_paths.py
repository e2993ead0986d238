"""Shared by the sampler tests: paths equal bit for bit."""

from __future__ import annotations

import torch

FIELDS = ("visited", "actions", "rewards", "step_scores", "mask")


def assert_same_paths(a, b) -> None:
    for field in FIELDS:
        assert torch.equal(getattr(a, field), getattr(b, field)), field
