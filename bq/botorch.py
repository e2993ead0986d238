"""BoTorch's input and outcome transforms as the affine maps that :mod:`bq.models` applies.

BoTorch is an optional dependency (``pip install "bq[botorch]"``); this module imports it only
when a model that has transforms is integrated.
"""

from __future__ import annotations

import torch
from torch import Tensor

from bq.exceptions import UnsupportedError

__all__ = ["normalize_map", "standardize_map"]


def _transforms():
    try:
        from botorch.models.transforms.input import InputStandardize, Normalize
        from botorch.models.transforms.outcome import Standardize
    except ImportError as exc:  # a model with transforms but no BoTorch to read them
        raise UnsupportedError(
            "Integrating a model with input or outcome transforms needs BoTorch: "
            'pip install "bq[botorch]".'
        ) from exc
    return (Normalize, InputStandardize), Standardize


def normalize_map(transform, dim: int) -> tuple[Tensor, Tensor]:
    """``(scale, shift)`` of BoTorch's ``Normalize`` (or another of its affine input transforms,
    ``InputStandardize``), ``x_model = scale * x + shift`` (``batch x D`` each, the identity on
    coordinates it leaves alone).

    Raises:
        UnsupportedError: any other input transform, or an affine one that is reversed or not
            applied both in training and in evaluation.
    """
    affine, _ = _transforms()
    if type(transform) not in affine:
        raise UnsupportedError(
            f"The input transform {type(transform).__name__} is not affine; bq.integrate takes "
            "a model whose input transform is BoTorch's Normalize or InputStandardize (or none)."
        )
    if transform.reverse or not (transform.transform_on_train and transform.transform_on_eval):
        raise UnsupportedError(
            f"bq.integrate takes BoTorch's {type(transform).__name__} with its defaults "
            "(reverse=False, applied in training and in evaluation)."
        )
    offset, coefficient = transform.offset.squeeze(-2), transform.coefficient.squeeze(-2)
    batch = offset.shape[:-1]
    scale = torch.ones(*batch, dim, dtype=offset.dtype, device=offset.device)
    shift = torch.zeros_like(scale)
    indices = getattr(transform, "indices", None)  # a buffer only when some are given
    index = torch.arange(dim, device=offset.device) if indices is None else indices
    scale[..., index] = 1.0 / coefficient
    shift[..., index] = -offset / coefficient
    return scale, shift


def standardize_map(transform, model) -> tuple[Tensor, Tensor]:
    """``(scale, shift)`` that undo BoTorch's ``Standardize``, ``y = scale * y_model + shift``,
    shaped like the model's batch (its outputs last when it has several).

    Raises:
        UnsupportedError: any other outcome transform (they are not affine).
    """
    _, standardize = _transforms()
    if type(transform) is not standardize:
        raise UnsupportedError(
            f"The outcome transform {type(transform).__name__} is not affine; bq.integrate "
            "takes a model whose outcome transform is BoTorch's Standardize (or none)."
        )
    means, stdvs = transform.means.squeeze(-2), transform.stdvs.squeeze(-2)  # batch x m
    if getattr(model, "num_outputs", 1) == 1:
        means, stdvs = means.squeeze(-1), stdvs.squeeze(-1)
    return stdvs, means
