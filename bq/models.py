r"""A trained GPyTorch or BoTorch model taken apart into what :func:`bq.integrate` needs.

``bq.integrate(model, measure)`` integrates the model a user already has. This module reads the
model's parts, exactly as GPyTorch's exact prediction uses them: the training inputs and
targets, the kernel (``covar_module``), the prior mean (``mean_module``: zero, constant or
linear, whose integrals are closed forms), and the likelihood's noise (``GaussianLikelihood``,
``FixedNoiseGaussianLikelihood``). A BoTorch model's ``Normalize`` (or ``InputStandardize``)
input transform becomes the affine push-forward of the measure (the measure stays in the
original units) and its ``Standardize`` outcome transform an affine map of the integral,

.. math::
    \rho = \int f \, d\nu = \mu_y\, \nu(\mathbb{R}^D) + \sigma_y \int f_{\mathrm{std}} \, dT_\#\nu,

where :math:`T` is the input normalisation and :math:`f_{\mathrm{std}}` the model's function in
standardised units.
"""

from __future__ import annotations

from dataclasses import dataclass

import gpytorch
import torch
from gpytorch.kernels import Kernel
from gpytorch.likelihoods import FixedNoiseGaussianLikelihood, GaussianLikelihood
from gpytorch.means import ConstantMean, LinearMean, ZeroMean
from linear_operator.operators import DiagLinearOperator
from torch import Tensor

from bq.exceptions import InputDataError, UnsupportedError
from bq.measures import Measure
from bq.measures.base import check_measure

__all__ = ["ModelParts", "OutcomeScaling", "model_parts"]

#: the likelihoods whose noise a model's parts can carry
LIKELIHOODS = (GaussianLikelihood, FixedNoiseGaussianLikelihood)

#: the prior means whose integral is a closed form
MEANS = (ZeroMean, ConstantMean, LinearMean)


@dataclass(frozen=True)
class OutcomeScaling:
    """An affine map of the outputs, ``y = scale * y_model + shift`` (BoTorch's ``Standardize``
    undone): ``batch`` shaped like the model's batch (its outputs last for BoTorch)."""

    scale: Tensor
    shift: Tensor


@dataclass(frozen=True)
class ModelParts:
    """What ``bq.integrate(kernel, measure, x, y, noise=..., prior_mean=...)`` takes, read from a
    trained model.

    Attributes:
        kernel: the model's ``covar_module``.
        measure: the measure in the model's input coordinates (pushed forward through BoTorch's
            ``Normalize`` or ``InputStandardize`` where the model has one).
        x: ``batch x M x D`` training inputs, as the model holds them.
        y: ``batch x M`` training targets, as the model holds them (standardised for BoTorch's
            ``Standardize``).
        noise: ``batch x M`` noise variances, the likelihood's.
        prior_mean: ``None`` (a zero mean) or the pair ``(f0 at x, its integral)``.
        outcome: the map from the model's outputs to the user's, or ``None``.
    """

    kernel: Kernel
    measure: Measure
    x: Tensor
    y: Tensor
    noise: Tensor
    prior_mean: tuple[Tensor, Tensor] | None
    outcome: OutcomeScaling | None


def model_parts(model: gpytorch.models.ExactGP, measure: Measure) -> ModelParts:
    """Take a trained exact GP (a GPyTorch ``ExactGP`` or a BoTorch ``SingleTaskGP``) apart.

    Args:
        model: an ``ExactGP`` in eval mode with one training input tensor, a ``mean_module`` of
            a type in :data:`MEANS`, a ``covar_module`` and a likelihood in :data:`LIKELIHOODS`;
            for BoTorch, an input transform that is ``Normalize`` or ``InputStandardize`` (or
            none) and an outcome transform that is ``Standardize`` (or none).
        measure: the measure, in the units of the user's inputs.

    Raises:
        InputDataError: a model in training mode, without training data or GPyTorch's
            ``mean_module``/``covar_module``, or whose forward is not their Gaussian.
        UnsupportedError: a mean, likelihood or transform outside those listed, naming it.
    """
    x, y = _training_data(model)
    measure = _model_measure(model, measure, x)
    kernel, mean = _modules(model)
    noise = _noise(model.likelihood, x, y)
    prior_mean = _prior_mean(mean, x, measure)
    _check_forward(model, kernel, x, prior_mean)
    return ModelParts(kernel, measure, x, y, noise, prior_mean, _outcome(model, x))


def _training_data(model) -> tuple[Tensor, Tensor]:
    if not isinstance(model, gpytorch.models.ExactGP):
        raise InputDataError(
            f"Expected `model` to be a gpytorch.models.ExactGP, got {type(model).__name__}."
        )
    if model.training:
        raise InputDataError(
            f"Expected `model` ({type(model).__name__}) in eval mode: call `model.eval()` after "
            "training, as before predicting."
        )
    inputs = model.train_inputs
    if inputs is None or model.train_targets is None:
        raise InputDataError(f"`model` ({type(model).__name__}) has no training data.")
    if len(inputs) != 1:
        raise UnsupportedError(
            f"Expected `model` with one training input tensor, got {len(inputs)}."
        )
    x, y = inputs[0], model.train_targets
    if not x.is_floating_point():
        raise InputDataError(f"Expected floating training inputs, got {x.dtype}.")
    return x, y.to(x.dtype)


def _modules(model) -> tuple[Kernel, gpytorch.means.Mean]:
    kernel = getattr(model, "covar_module", None)
    mean = getattr(model, "mean_module", None)
    if not isinstance(kernel, Kernel) or not isinstance(mean, gpytorch.means.Mean):
        raise InputDataError(
            f"Expected `model` ({type(model).__name__}) to hold its kernel in `covar_module` and "
            "its prior mean in `mean_module` (GPyTorch's convention), got "
            f"{type(kernel).__name__} and {type(mean).__name__}."
        )
    if type(mean) not in MEANS:
        raise UnsupportedError(
            f"The prior mean {type(mean).__name__} has no closed-form integral; bq.integrate "
            f"takes a model whose `mean_module` is one of {[m.__name__ for m in MEANS]}."
        )
    return kernel, mean


def _noise(likelihood, x: Tensor, y: Tensor) -> Tensor:
    """The noise variances that GPyTorch's exact prediction adds at the training inputs."""
    if type(likelihood) not in LIKELIHOODS:
        raise UnsupportedError(
            f"The likelihood {type(likelihood).__name__} is not Gaussian noise on one output; "
            f"bq.integrate takes one of {[c.__name__ for c in LIKELIHOODS]}."
        )
    zero = torch.zeros_like(y)
    prior = gpytorch.distributions.MultivariateNormal(zero, DiagLinearOperator(zero))
    return likelihood(prior, x).variance


def _prior_mean(mean, x: Tensor, measure: Measure) -> tuple[Tensor, Tensor] | None:
    """The prior mean at ``x`` and its integral under ``measure``."""
    if isinstance(mean, ZeroMean):
        return None
    f0 = mean(x).to(x.dtype)
    extra = len(measure.event_shape)
    mass = measure.mass
    if isinstance(mean, ConstantMean):
        constant = mean.constant.to(x.dtype)
        rho0 = constant.reshape(constant.shape + (1,) * extra) * mass
    else:
        moment = measure.first_moment()  # batch + event + (D,)
        weights = mean.weights.to(x.dtype).squeeze(-1)  # batch x D
        weights = weights.reshape(weights.shape[:-1] + (1,) * extra + weights.shape[-1:])
        rho0 = (moment * weights).sum(-1)
        if mean.bias is not None:
            bias = mean.bias.to(x.dtype).squeeze(-1)
            rho0 = rho0 + bias.reshape(bias.shape + (1,) * extra) * mass
    return f0, rho0


def _check_forward(model, kernel: Kernel, x: Tensor, prior_mean) -> None:
    """The model's prior at ``x`` must be the Gaussian of its ``mean_module`` and
    ``covar_module`` (a forward that rescales or warps them would be integrated wrongly)."""
    with torch.no_grad(), gpytorch.settings.lazily_evaluate_kernels(True):
        prior = model.forward(x)
        diagonal = kernel(x, diag=True)
        row = kernel(x[..., :1, :], x).to_dense()  # the diagonal and one row of the covariance
        covariance = prior.lazy_covariance_matrix
        mean = torch.zeros_like(prior.mean) if prior_mean is None else prior_mean[0]
        same_mean = torch.allclose(prior.mean, mean.expand_as(prior.mean))
        same_cov = torch.allclose(covariance.diagonal(), diagonal) and torch.allclose(
            covariance[..., :1, :].to_dense(), row
        )
    if not (same_mean and same_cov):
        raise InputDataError(
            f"The forward of `model` ({type(model).__name__}) is not "
            "MultivariateNormal(mean_module(x), covar_module(x)) at its training inputs, which "
            "is what bq.integrate integrates."
        )


def _model_measure(model, measure: Measure, x: Tensor) -> Measure:
    check_measure(measure)
    measure = measure.to(dtype=x.dtype, device=x.device)
    transform = getattr(model, "input_transform", None)
    if transform is None:
        return measure
    from bq.botorch import normalize_map  # only a BoTorch model has input transforms

    scale, shift = normalize_map(transform, measure.dim)
    if getattr(model, "num_outputs", 1) > 1:  # the model's batch is `batch x m`, outputs last
        scale, shift = scale.unsqueeze(-2), shift.unsqueeze(-2)
    return measure.affine(scale.to(x), shift.to(x))


def _outcome(model, x: Tensor) -> OutcomeScaling | None:
    transform = getattr(model, "outcome_transform", None)
    if transform is None:
        return None
    from bq.botorch import standardize_map

    scale, shift = standardize_map(transform, model)
    return OutcomeScaling(scale.to(x), shift.to(x))
