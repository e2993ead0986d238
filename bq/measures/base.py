"""The measure interface: what an embedding and a Monte Carlo check need to know of ``nu``."""

from __future__ import annotations

import abc
import copy
from collections.abc import Sequence

import torch
from torch import Tensor

from bq.exceptions import InputDataError, UnsupportedError
from bq.validation import check_generator, check_int


class Measure(abc.ABC):
    r"""A known measure :math:`\nu` on :math:`\mathbb{R}^D` with ``event_shape`` components.

    A measure is represented by a probability law :math:`P` it can sample from and the weights
    :math:`w = d\nu / dP`, so that :math:`\int g \, d\nu = E_P[g(X) w(X)]`. A probability measure
    has :math:`w = 1`; a box's Lebesgue measure has :math:`w` equal to the box's volume; a signed
    vector-valued measure (``event_shape = (m,)``) has vector weights.

    Subclasses implement :meth:`sample` and the properties; everything else has a default. Every
    method that builds a new measure from this one (:meth:`to`, :meth:`marginal`, ...) keeps the
    measure's type and its other attributes (through :meth:`_replace`), so a subclass with its own
    registered embedding keeps it.
    """

    #: shape of one value of the measure: ``()`` for a scalar measure, ``(m,)`` for ``m`` components
    event_shape: torch.Size = torch.Size()

    @property
    @abc.abstractmethod
    def dim(self) -> int:
        """The dimension ``D`` of the space the measure lives on."""

    @property
    @abc.abstractmethod
    def batch_shape(self) -> torch.Size:
        """Leading batch shape of the measure's parameters."""

    @property
    @abc.abstractmethod
    def dtype(self) -> torch.dtype: ...

    @property
    @abc.abstractmethod
    def device(self) -> torch.device: ...

    @property
    @abc.abstractmethod
    def mass(self) -> Tensor:
        r"""Total mass :math:`\nu(\mathbb{R}^D)`, of shape ``batch_shape + event_shape``."""

    @property
    def num_components(self) -> int:
        """``m``: the number of components of the measure (1 for a scalar measure)."""
        return int(torch.Size(self.event_shape).numel())

    @abc.abstractmethod
    def sample(self, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
        """Draw ``num_samples`` points from the law :math:`P`: ``batch x num_samples x D``.

        Implementations start with :meth:`_check_sample_args`.
        """

    def _check_sample_args(self, num_samples, generator) -> int:
        """Validate the arguments of :meth:`sample`; return ``num_samples`` as an ``int``."""
        num_samples = check_int(num_samples, "num_samples", minimum=0)
        check_generator(generator)
        return num_samples

    def weights(self, x: Tensor) -> Tensor:
        r"""Weights :math:`d\nu/dP` at ``x`` (``... x N x D``): shape ``... x N + event_shape``.

        The default, a constant weight equal to :attr:`mass`, is right for every measure that is a
        multiple of the law it samples from.
        """
        self._check_points(x)
        mass = self.mass.unsqueeze(len(self.batch_shape))  # batch x 1 (+ event)
        shape = x.shape[:-1] + torch.Size(self.event_shape)
        return mass.expand(torch.broadcast_shapes(shape, mass.shape))

    @property
    def has_constant_weights(self) -> bool:
        """Whether :meth:`weights` is the constant :attr:`mass` everywhere (the measure is a
        multiple of the law it samples from): true exactly when a subclass keeps the default
        :meth:`weights`. A measure built from others (a mixture, a product) overrides it."""
        return type(self).weights is Measure.weights

    def log_density(self, x: Tensor) -> Tensor:
        """Log-density of the measure with respect to Lebesgue measure at ``x`` (``... x D``)."""
        raise UnsupportedError(f"{type(self).__name__} does not provide a log-density.")

    def first_moment(self) -> Tensor:
        r""":math:`\int x \, d\nu(x)`, of shape ``batch_shape + event_shape + (D,)``: what the
        integral of a linear prior mean needs."""
        raise UnsupportedError(f"{type(self).__name__} does not provide its first moment.")

    def affine(self, scale: Tensor, shift: Tensor) -> Measure:
        r"""The push-forward of the measure under :math:`x \mapsto s \odot x + t`: the measure
        :math:`\nu'` with :math:`\int g \, d\nu' = \int g(s \odot x + t) \, d\nu(x)`.

        Args:
            scale: ``D`` (or ``batch x D``) positive factors :math:`s`.
            shift: ``D`` (or ``batch x D``) offsets :math:`t`.

        How a measure given in a model's original units meets inputs that the model normalised
        (BoTorch's ``Normalize``).
        """
        raise UnsupportedError(f"{type(self).__name__} does not provide affine push-forwards.")

    def _check_affine(self, scale, shift) -> tuple[Tensor, Tensor]:
        """``scale`` and ``shift`` as tensors in the measure's dtype and device, checked."""
        out = []
        for value, name in ((scale, "scale"), (shift, "shift")):
            value = torch.as_tensor(value, dtype=self.dtype, device=self.device)
            if value.dim() == 0:
                value = value.expand(self.dim)
            if value.shape[-1] != self.dim or not torch.isfinite(value).all():
                raise InputDataError(
                    f"Expected `{name}` to be finite, of shape `... x {self.dim}`, got shape "
                    f"{tuple(value.shape)}."
                )
            out.append(value)
        if not (out[0] > 0).all():
            raise InputDataError(f"Expected `scale` > 0 everywhere, got {out[0].tolist()}.")
        return out[0], out[1]

    def marginal(self, dims: Sequence[int] | Tensor) -> Measure:
        """The factor of the measure on the coordinates ``dims``.

        For a product measure this is the factor itself (a Gaussian's sub-block, a sub-box); the
        push-forward of the measure onto ``dims`` is ``marginal(dims)`` times
        ``mass / marginal(dims).mass``.
        """
        raise UnsupportedError(f"{type(self).__name__} does not provide marginals.")

    def factorizes(self, groups: Sequence[Sequence[int]]) -> bool:
        """Whether the measure is a product of factors over the disjoint coordinate ``groups``."""
        return False

    def to(self, dtype: torch.dtype | None = None, device=None) -> Measure:
        """The measure with its tensors in ``dtype`` on ``device``: itself when they already are
        (as ``Tensor.to``), else a copy of the same type.

        The default converts every tensor attribute (floating ones to ``dtype``, all to
        ``device``), every measure attribute and every tuple or list of measures (the
        components of a mixture, the factors of a product), and copies the others, so a
        subclass's own state comes along. Like
        :meth:`torch.Tensor.to`, it returns the measure itself when every tensor is already in
        ``dtype`` on ``device`` (measures are never modified in place).
        """
        if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise InputDataError(f"Expected `dtype` to be a floating torch.dtype, got {dtype!r}.")
        changes = {}
        for key, value in vars(self).items():
            if isinstance(value, Tensor):
                target = dtype if (dtype is not None and value.is_floating_point()) else value.dtype
                changes[key] = value.to(dtype=target, device=device or value.device)
            elif isinstance(value, Measure):
                changes[key] = value.to(dtype=dtype, device=device)
            elif _is_measure_sequence(value):
                moved = [part.to(dtype=dtype, device=device) for part in value]
                if any(new is not old for new, old in zip(moved, value, strict=True)):
                    changes[key] = type(value)(moved)
        if all(changes[key] is vars(self)[key] for key in changes):
            return self
        return self._replace(**changes)

    def _replace(self, **attributes) -> Measure:
        """A shallow copy of the measure (same type, same other attributes) with ``attributes``
        set: how every method that derives a measure from this one builds it."""
        out = copy.copy(self)
        vars(out).update(attributes)
        return out

    def _check_points(self, x: Tensor, name: str = "x") -> None:
        if not isinstance(x, Tensor):
            raise InputDataError(f"Expected `{name}` to be a tensor, got {type(x).__name__}.")
        if x.dim() < 1 or x.shape[-1] != self.dim:
            raise InputDataError(
                f"Expected `{name}` of shape `... x {self.dim}` for a measure on R^{self.dim}, "
                f"got shape {tuple(x.shape)}."
            )


def _is_measure_sequence(value) -> bool:
    """Whether ``value`` is a non-empty tuple or list of measures."""
    return (
        isinstance(value, tuple | list)
        and len(value) > 0
        and all(isinstance(part, Measure) for part in value)
    )


def normalize_dims(dims: Sequence[int] | Tensor, dim: int, name: str = "dims") -> list[int]:
    """Turn ``dims`` into a list of distinct valid coordinate indices."""
    try:
        raw = dims.reshape(-1).tolist() if isinstance(dims, Tensor) else list(dims)
        out = [check_int(d, name) for d in raw]
    except (TypeError, InputDataError) as exc:
        raise InputDataError(
            f"Expected `{name}` to be a sequence of integer coordinates, got {dims!r}."
        ) from exc
    out = [d + dim if d < 0 else d for d in out]
    if not out or any(d < 0 or d >= dim for d in out) or len(set(out)) != len(out):
        raise InputDataError(
            f"Expected `{name}` to be one or more distinct coordinates in [0, {dim}), got {out}."
        )
    return out


def check_measure(value, name: str = "measure") -> Measure:
    """``value`` itself when it is a bq :class:`Measure`; else an
    :class:`~bq.exceptions.InputDataError` naming ``name``."""
    if not isinstance(value, Measure):
        raise InputDataError(f"Expected `{name}` to be a bq Measure, got {type(value).__name__}.")
    return value


def check_measure_sequence(value, name: str, *, same_dim: bool) -> tuple[Measure, ...]:
    """``value`` as a tuple of scalar measures that share a dtype and a device (and, with
    ``same_dim``, a dimension): the parts of a measure built from others.

    Raises :class:`~bq.exceptions.InputDataError` naming ``name`` for anything else, and
    :class:`~bq.exceptions.UnsupportedError` for parts with several components.
    """
    if isinstance(value, Measure | Tensor | str) or not isinstance(value, Sequence):
        raise InputDataError(
            f"Expected `{name}` to be a non-empty sequence of bq Measures, got "
            f"{type(value).__name__}."
        )
    parts = tuple(value)
    if not parts:
        raise InputDataError(
            f"Expected `{name}` to be a non-empty sequence of bq Measures, got ()."
        )
    for i, part in enumerate(parts):
        if not isinstance(part, Measure):
            raise InputDataError(
                f"Expected `{name}[{i}]` to be a bq Measure, got {type(part).__name__}."
            )
        if torch.Size(part.event_shape) != torch.Size():
            raise UnsupportedError(
                f"Expected `{name}[{i}]` to be a scalar measure (event_shape ()), got "
                f"{type(part).__name__} with event_shape {tuple(part.event_shape)}."
            )
    first = parts[0]
    for i, part in enumerate(parts[1:], 1):
        for attribute in ("dim", "dtype", "device") if same_dim else ("dtype", "device"):
            if getattr(part, attribute) != getattr(first, attribute):
                raise InputDataError(
                    f"Expected every measure of `{name}` to have the {attribute} of `{name}[0]` "
                    f"({getattr(first, attribute)}), got {getattr(part, attribute)} for "
                    f"`{name}[{i}]` ({type(part).__name__})."
                )
    return parts


def draw_categories(
    probabilities: Tensor, num_samples: int, generator: torch.Generator | None = None
) -> Tensor:
    """``num_samples`` indices into the last dimension of ``probabilities`` (``batch x K``,
    non-negative, not all zero), drawn with replacement with probabilities proportional to it:
    a ``batch x num_samples`` tensor of ``torch.long``."""
    batch, size = probabilities.shape[:-1], probabilities.shape[-1]
    if num_samples == 0:
        return torch.zeros(*batch, 0, dtype=torch.long, device=probabilities.device)
    flat = probabilities.detach().reshape(-1, size)
    index = torch.multinomial(flat, num_samples, replacement=True, generator=generator)
    return index.reshape(*batch, num_samples)
