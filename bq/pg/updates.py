"""Update rules and learning-rate schedules of policy-gradient ascent (journal Algorithm 2).

An update rule turns a :class:`~bq.pg.GradientPosterior` into a step direction; the optimiser
multiplies it by the per-component learning rate of the schedule. Every rule is batched.
"""

from __future__ import annotations

import abc
import copy
import warnings
from dataclasses import dataclass

import torch
from linear_operator.utils import linear_cg
from linear_operator.utils.warnings import NumericalWarning as LinearOperatorNumericalWarning
from torch import Tensor

from bq.exceptions import InputDataError, UnsupportedError
from bq.pg.posterior import GradientPosterior
from bq.validation import check_int, check_real

__all__ = [
    "BatchUpdateRule",
    "ConstantSchedule",
    "Conventional",
    "HarmonicSchedule",
    "Natural",
    "Schedule",
    "SignalToNoise",
    "TorchOptimizer",
    "TrustRegion",
    "UncertaintyAware",
    "UpdateRule",
    "VarianceScaled",
    "top_eigenpairs",
]


class Schedule(abc.ABC):
    """The factor ``beta_j / beta_0`` of update ``j`` (a finite number >= 0, for ``j >= 0``)."""

    @abc.abstractmethod
    def __call__(self, j: int) -> float: ...


@dataclass(frozen=True)
class HarmonicSchedule(Schedule):
    """``beta_j = beta_0 * offset / (offset + j)`` (the journal's, with ``offset = 20``).

    Args:
        offset: a finite number > 0, so that the denominator never vanishes for ``j >= 0``.

    Raises:
        InputDataError: ``offset`` is not a finite number > 0; at a call, ``j`` is not an
            integer >= 0.
    """

    offset: float = 20.0

    def __post_init__(self) -> None:
        offset = check_real(self.offset, "offset", minimum=0, strict=True)
        object.__setattr__(self, "offset", offset)

    def __call__(self, j: int) -> float:
        j = check_int(j, "j", minimum=0)
        return self.offset / (self.offset + j)


@dataclass(frozen=True)
class ConstantSchedule(Schedule):
    """``beta_j = beta_0``."""

    def __call__(self, j: int) -> float:
        check_int(j, "j", minimum=0)
        return 1.0


def _check_posterior(posterior) -> GradientPosterior:
    if not isinstance(posterior, GradientPosterior):
        raise UnsupportedError(
            f"Expected `posterior` to be a bq.pg.GradientPosterior, got {type(posterior).__name__}."
        )
    return posterior


class UpdateRule(abc.ABC):
    """Maps a gradient posterior to a step direction (``batch x n``).

    Raises (every rule):
        UnsupportedError: ``posterior`` is not a :class:`~bq.pg.GradientPosterior`.
    """

    @abc.abstractmethod
    def direction(self, posterior: GradientPosterior) -> Tensor: ...


class BatchUpdateRule(UpdateRule):
    """A rule that reads the batch of the estimate as well as its posterior: ``step(theta,
    posterior, batch) -> batch x n``, e.g. several optimiser steps on a surrogate that
    re-weights the batch's steps at new parameters. :func:`~bq.pg.optimize` calls :meth:`step`
    in place of :meth:`direction` (which it cannot serve without the batch).
    """

    @abc.abstractmethod
    def step(self, theta: Tensor, posterior: GradientPosterior, batch) -> Tensor: ...

    def direction(self, posterior: GradientPosterior) -> Tensor:
        raise UnsupportedError(
            f"{type(self).__name__} needs the batch of the estimate: call step(theta, posterior, "
            "batch), as bq.pg.optimize does."
        )


@dataclass(frozen=True)
class Conventional(UpdateRule):
    """The posterior mean of the gradient (BPG, and MCPG with the Monte Carlo estimator)."""

    def direction(self, posterior: GradientPosterior) -> Tensor:
        return _check_posterior(posterior).mean


@dataclass(frozen=True)
class Natural(UpdateRule):
    """The natural gradient :math:`G^{-1} E[\\nabla\\eta]` (BPNG).

    Args:
        scale_by_determinant: multiply by :math:`\\det G`, as the journal's BPNG does with its
            fixed learning rate.
    """

    scale_by_determinant: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.scale_by_determinant, bool):
            raise InputDataError(
                f"Expected `scale_by_determinant` to be a bool, got "
                f"{type(self.scale_by_determinant).__name__} {self.scale_by_determinant!r}."
            )

    def direction(self, posterior: GradientPosterior) -> Tensor:
        step = _check_posterior(posterior).natural.mean
        if self.scale_by_determinant:
            step = step * posterior.fisher_metric().logdet().exp().unsqueeze(-1)
        return step


@dataclass(frozen=True)
class VarianceScaled(UpdateRule):
    """BPG-var (journal 6.2.2): the mean times :math:`[(1 + n) I - \\mathrm{Cov}] / (1 + n)`.

    :math:`1 + n` is Model 1's prior variance :math:`Z_0` for a unit-scale prior; with a fitted
    output scale the same rule reads :math:`I - \\mathrm{Cov} / \\mathrm{Cov}_0`, the posterior
    covariance relative to the prior's, which is what this rule uses (``prior_variance`` of the
    posterior), so small steps follow large posterior uncertainty whatever the prior's scale.
    """

    def direction(self, posterior: GradientPosterior) -> Tensor:
        n = _check_posterior(posterior).mean.shape[-1]
        prior = posterior.prior_variance
        if prior is None:
            prior = torch.full(posterior.mean.shape, 1.0 + n, dtype=posterior.mean.dtype)
        root = prior.sqrt()
        eye = torch.eye(n, dtype=posterior.mean.dtype, device=posterior.mean.device)
        shrink = eye - posterior.covariance / (root.unsqueeze(-1) * root.unsqueeze(-2))
        return (shrink @ posterior.mean.unsqueeze(-1)).squeeze(-1)


@dataclass(frozen=True)
class SignalToNoise(UpdateRule):
    """Shrink each component by its posterior signal-to-noise ratio: :math:`m_i^3 / (m_i^2 +
    v_i)`.

    It is the mean times the factor :math:`m_i^2 / (m_i^2 + v_i)`: a component whose sign the
    posterior is unsure of moves little, a well-determined one moves as in BPG. A beyond-the-paper
    use of the posterior covariance, in the spirit of uncertainty-aware policy gradient.
    """

    def direction(self, posterior: GradientPosterior) -> Tensor:
        m2 = _check_posterior(posterior).mean.square()
        return posterior.mean * m2 / (m2 + posterior.variance).clamp_min(1e-300)


@dataclass(frozen=True)
class TrustRegion(UpdateRule):
    r"""The natural gradient scaled to a KL radius: natural policy gradient, TRPO's step.

    .. math::
        d = \sqrt{\frac{2 \delta}{x^\top F x}}\; x, \qquad F x = g, \qquad
        F = G + \lambda\, \frac{\operatorname{tr} G}{n} I,

    so that the quadratic model of the KL divergence between the policy and the stepped one,
    :math:`\tfrac12 d^\top F d`, is :math:`\delta` (``max_kl``) whatever the scale of the
    gradient estimate. :math:`g` is the posterior mean, :math:`G` its Fisher information and
    :math:`\lambda` the relative ``damping``. With ``cg_iterations`` the solve is that many
    conjugate-gradient steps on Fisher-vector products (``linear_operator``'s ``linear_cg``, as
    TRPO does for large policies: few iterations keep to the well-determined directions of an
    empirical Fisher information), else the exact solve of the posterior (Woodbury for a
    low-rank Fisher information). With :func:`~bq.pg.optimize`'s learning rate :math:`\beta`
    and schedule :math:`s(j)` the step's KL model is :math:`(\beta s(j))^2 \delta`: take
    ``learning_rate=1`` and a constant schedule for the radius itself; a
    :class:`~bq.pg.KLBacktracking` line search then holds the radius on the sampled KL. A zero
    mean gives no step.

    Args:
        max_kl: the radius :math:`\delta`, a finite number > 0.
        damping: :math:`\lambda \ge 0`, relative to the mean diagonal of :math:`G`.
        cg_iterations: conjugate-gradient iterations (an integer >= 1), or ``None`` for the
            exact solve (which takes no damping).

    Raises:
        InputDataError: a bad argument, or ``damping`` without ``cg_iterations``; at a call,
            the posterior has no Fisher information.
    """

    max_kl: float = 0.01
    damping: float = 0.0
    cg_iterations: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "max_kl", check_real(self.max_kl, "max_kl", minimum=0.0, strict=True)
        )
        object.__setattr__(self, "damping", check_real(self.damping, "damping", minimum=0.0))
        if self.cg_iterations is not None:
            iterations = check_int(self.cg_iterations, "cg_iterations", minimum=1)
            object.__setattr__(self, "cg_iterations", iterations)
        elif self.damping > 0:
            raise InputDataError(
                f"Expected `damping` 0 for the exact solve (`cg_iterations=None`), got "
                f"{self.damping!r}; give `cg_iterations` to damp the Fisher information."
            )

    def direction(self, posterior: GradientPosterior) -> Tensor:
        mean = _check_posterior(posterior).mean
        if self.cg_iterations is None:
            natural = posterior.natural.mean
            quadratic = (mean * natural).sum(-1, keepdim=True)  # g^T G^-1 g >= 0
        else:
            metric = posterior.fisher_metric()
            ridge = self.damping * metric.diagonal().mean(-1, keepdim=True)

            def fisher_product(v: Tensor) -> Tensor:  # batch x n x k
                return metric.matmul(v) + ridge.unsqueeze(-1) * v

            k = self.cg_iterations
            with warnings.catch_warnings():  # a truncated solve is the point of few iterations
                warnings.simplefilter("ignore", LinearOperatorNumericalWarning)
                natural = linear_cg(
                    fisher_product, mean.unsqueeze(-1), tolerance=1e-10, max_iter=k,
                    max_tridiag_iter=k,
                ).squeeze(-1)  # fmt: skip
            quadratic = (natural * fisher_product(natural.unsqueeze(-1)).squeeze(-1)).sum(
                -1, keepdim=True
            )
        positive = quadratic > 0
        scale = torch.where(positive, (2.0 * self.max_kl / quadratic.clamp_min(1e-300)).sqrt(), 0.0)
        return natural * scale


class TorchOptimizer(UpdateRule):
    r"""The posterior mean as the gradient of a ``torch.optim`` optimiser: Adam, or any other,
    takes the step.

    The optimiser is built by ``factory(params)`` on one parameter, a ``batch x n`` shadow of
    the policies' parameters that starts at zero; each call writes :math:`-m` (the posterior
    mean, negated: torch optimisers descend) into its ``.grad``, takes ``optimizer.step()`` and
    returns the shadow's change, an ascent step for :func:`~bq.pg.optimize` (take
    ``learning_rate=1`` and a constant schedule: the optimiser's own ``lr`` is the rate;
    ``maximize=False`` then descends a cost). Elementwise optimisers (SGD, Adam, RMSprop, ...)
    keep the batch's runs independent. The optimiser's state is the rule's state
    (:meth:`state_dict`), which checkpoints of :func:`~bq.pg.optimize` save and restore; a
    checkpoint's fingerprint knows the rule by its type only, and a resumed optimiser takes the
    checkpoint's hyperparameters (its ``param_groups``, the rate included), not the factory's.

    Args:
        factory: ``factory(params) -> torch.optim.Optimizer``, e.g.
            ``lambda p: torch.optim.Adam(p, lr=3e-4)``. Its weight decay must be zero: the
            shadow's values are not the parameters'.

    Raises:
        UnsupportedError: ``factory`` is not callable or builds no optimiser.
        InputDataError: a weight decay, or a call with another shape than the first.
    """

    def __init__(self, factory) -> None:
        if not callable(factory):
            raise UnsupportedError(
                f"Expected `factory` to be a callable returning a torch optimiser, got "
                f"{type(factory).__name__}."
            )
        self.factory = factory
        self._shadow: Tensor | None = None
        self._optimizer = None
        self._pending: dict | None = None  # a state loaded before the first call

    def _build(self, like: Tensor) -> None:
        self._shadow = torch.zeros_like(like).requires_grad_(True)
        optimizer = self.factory([self._shadow])
        if not isinstance(optimizer, torch.optim.Optimizer):
            raise UnsupportedError(
                f"Expected `factory` to return a torch.optim.Optimizer, got "
                f"{type(optimizer).__name__}."
            )
        decay = [g.get("weight_decay", 0.0) for g in optimizer.param_groups]
        if any(d != 0 for d in decay):
            raise InputDataError(
                f"Expected the optimiser of `factory` without weight decay (its parameter is a "
                f"shadow of the policies' that starts at zero), got weight_decay {decay}."
            )
        if any(g.get("maximize", False) for g in optimizer.param_groups):
            raise InputDataError(
                "Expected the optimiser of `factory` with maximize=False: the rule gives it the "
                "negated mean, and bq.pg.optimize's `maximize` says ascent or descent."
            )
        self._optimizer = optimizer

    def direction(self, posterior: GradientPosterior) -> Tensor:
        mean = _check_posterior(posterior).mean.detach()
        if self._optimizer is None:
            self._build(mean)
            if self._pending is not None:
                self._restore(self._pending)
                self._pending = None
        if self._shadow.shape != mean.shape:
            raise InputDataError(
                f"Expected posterior means of shape {tuple(self._shadow.shape)} (the first "
                f"call's), got {tuple(mean.shape)}."
            )
        before = self._shadow.detach().clone()
        self._shadow.grad = -mean.to(self._shadow.dtype)
        self._optimizer.step()
        return self._shadow.detach() - before

    def state_dict(self) -> dict:
        """The shadow and the optimiser's state (``{}`` before the first call)."""
        if self._optimizer is None:
            return dict(self._pending or {})
        return {
            "shadow": self._shadow.detach().clone(),
            "optimizer": copy.deepcopy(self._optimizer.state_dict()),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned (applied at the first call if the optimiser
        is not built yet)."""
        if not state:  # the state before the first call: no optimiser yet
            self._shadow = self._optimizer = self._pending = None
            return
        if self._optimizer is None:
            self._pending = copy.deepcopy(state)
            return
        self._restore(state)

    def _restore(self, state: dict) -> None:
        """Into the built optimiser, by copies: ``load_state_dict`` keeps tensors of matching
        dtype and device as they are, and the optimiser then changes them in place."""
        with torch.no_grad():
            self._shadow.copy_(state["shadow"])
        self._optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))


#: eigenvalues below this fraction of the largest are directions the covariance does not have
RANK_TOLERANCE = 1e-10


@dataclass(eq=False)
class UncertaintyAware(UpdateRule):
    r"""UAPG's uncertainty-aware rule on the posterior mean, then ``base`` (Akella et al., 2021).

    With :math:`\lambda_1 \ge \dots \ge \lambda_k` the ``rank`` largest eigenvalues of the
    posterior covariance and :math:`V` their eigenvectors, the mean :math:`m` becomes

    .. math::
        \tilde m = m + V \left(\sqrt{\lambda_k / \Lambda} - I\right) V^\top m,

    its components along the :math:`k` most uncertain directions shrunk to the uncertainty of the
    :math:`k`-th, the others kept (an eigenvalue below :data:`RANK_TOLERANCE` times the largest
    is a direction the covariance does not have: kept too); ``base`` (a fixed-length step, Adam
    through :class:`TorchOptimizer`, a trust region, ...) then takes :math:`\tilde m` as the
    gradient.
    The eigenpairs come from the covariance's operator (never formed dense) by ``power_steps``
    subspace iterations from a fixed Gaussian start of ``rank + oversampling`` columns, so the
    rule is deterministic; the base's state is the rule's (:meth:`state_dict`).

    Args:
        base: the rule that takes the shrunk mean (default :class:`Conventional`).
        rank: :math:`k`, the directions shrunk, an integer >= 2 (at 1 nothing would change).
        oversampling: extra columns of the subspace iteration.
        power_steps: its iterations.

    Raises:
        UnsupportedError: ``base`` is not an :class:`UpdateRule`.
        InputDataError: a bad ``rank``, ``oversampling`` or ``power_steps``.
    """

    base: UpdateRule | None = None
    rank: int = 10
    oversampling: int = 10
    power_steps: int = 4

    def __post_init__(self) -> None:
        self.base = Conventional() if self.base is None else self.base
        if not isinstance(self.base, UpdateRule):
            raise UnsupportedError(
                f"Expected `base` to be a bq.pg.UpdateRule, got {type(self.base).__name__}."
            )
        self.rank = check_int(self.rank, "rank", minimum=2)
        self.oversampling = check_int(self.oversampling, "oversampling", minimum=0)
        self.power_steps = check_int(self.power_steps, "power_steps", minimum=1)

    def shrunk_mean(self, posterior: GradientPosterior) -> Tensor:
        """:math:`\\tilde m`, ``batch x n``."""
        mean = _check_posterior(posterior).mean
        n = mean.shape[-1]
        rank = min(self.rank, n)
        values, vectors = top_eigenpairs(
            posterior.covariance_operator, rank, self.oversampling, self.power_steps
        )
        # directions the covariance does not have (a Monte Carlo covariance has rank M - 1 at
        # most) are not uncertain: they keep their component, and the floor is the smallest
        # eigenvalue of the ones it has
        values = values.clamp_min(0.0)
        present = values > RANK_TOLERANCE * values[..., :1]
        floor = torch.where(present, values, torch.inf).amin(-1, keepdim=True)
        factor = torch.where(present, (floor / values.clamp_min(1e-300)).sqrt(), 1.0)
        along = (vectors.mT @ mean.unsqueeze(-1)).squeeze(-1)  # batch x k
        return mean + (vectors @ ((factor - 1.0) * along).unsqueeze(-1)).squeeze(-1)

    def direction(self, posterior: GradientPosterior) -> Tensor:
        return self.base.direction(posterior.with_mean(self.shrunk_mean(posterior)))

    def state_dict(self) -> dict:
        """The base rule's state (``{}`` for a rule without one)."""
        state = getattr(self.base, "state_dict", None)
        return {"base": state()} if callable(state) else {}

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned into the base rule."""
        load = getattr(self.base, "load_state_dict", None)
        if callable(load) != ("base" in state):
            raise InputDataError(
                f"Expected the state of UncertaintyAware({type(self.base).__name__}) "
                f"{'with' if callable(load) else 'without'} its base rule's, got keys "
                f"{sorted(state)}."
            )
        if callable(load):
            load(state["base"])


def top_eigenpairs(
    operator, rank: int, oversampling: int = 10, power_steps: int = 4
) -> tuple[Tensor, Tensor]:
    """The ``rank`` largest eigenvalues (descending, ``batch x rank``) and eigenvectors
    (``batch x n x rank``) of a symmetric positive semi-definite ``batch x n x n`` operator (a
    tensor or a ``linear_operator`` operator: only its products are used), by subspace
    iteration from a Gaussian start drawn from a generator seeded with 0 (deterministic)."""
    n = operator.shape[-1]
    width = min(n, rank + oversampling)
    generator = torch.Generator().manual_seed(0)
    dtype, device = operator.dtype, operator.device
    start = torch.randn(n, width, generator=generator, dtype=dtype).to(device)
    basis = torch.linalg.qr(operator @ start.expand(*operator.shape[:-2], n, width)).Q
    for _ in range(power_steps - 1):
        basis = torch.linalg.qr(operator @ basis).Q
    small = basis.mT @ (operator @ basis)
    values, vectors = torch.linalg.eigh(0.5 * (small + small.mT))
    order = values.flip(-1)[..., :rank], vectors.flip(-1)[..., :rank]
    return order[0], basis @ order[1]
