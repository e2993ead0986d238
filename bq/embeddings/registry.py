"""The one place where (kernel, measure) pairs get their closed-form embeddings.

For a kernel :math:`k` and a measure :math:`\\nu` with :math:`m` components, the *kernel mean* is
:math:`Z(x) = \\int k(x, x') \\, d\\nu(x')` (``... x M x m`` at ``M`` points) and the *initial
variance* is :math:`Z_0 = \\iint k(x, x') \\, d\\nu(x) \\, d\\nu(x')^\\top` (``... x m x m``).
"""

from __future__ import annotations

import abc
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from gpytorch.kernels import Kernel
from torch import Tensor

from bq.exceptions import InputDataError, UnsupportedError
from bq.measures.base import Measure, normalize_dims
from bq.validation import check_finite

__all__ = [
    "Embedding",
    "ResolvedPair",
    "check_pair",
    "cross_variance",
    "embedded_cross_variance",
    "feature_mean",
    "get_embedding",
    "initial_variance",
    "kernel_mean",
    "register_embedding",
    "register_unsupported",
    "registered_embeddings",
    "resolve_pair",
    "supported_pairs",
]

_REGISTRY: dict[tuple[type, type], Embedding] = {}


class Embedding(abc.ABC):
    """Closed-form integrals of one kernel type under one measure type.

    Implement :meth:`kernel_mean` and :meth:`initial_variance`; both receive the inputs already
    restricted to the kernel's ``active_dims`` and the measure restricted to them likewise, so an
    embedding never looks at ``active_dims`` itself. Register the class with
    :func:`register_embedding`; :meth:`examples` lets the test suite check it against Monte Carlo.
    """

    kernel_type: type[Kernel]
    measure_type: type[Measure]

    @abc.abstractmethod
    def kernel_mean(self, kernel: Kernel, measure: Measure, x: Tensor) -> Tensor:
        """:math:`Z(x)` for ``x`` of shape ``... x M x D``: a ``... x M x m`` tensor."""

    @abc.abstractmethod
    def initial_variance(self, kernel: Kernel, measure: Measure) -> Tensor:
        """:math:`Z_0`: a ``... x m x m`` tensor."""

    def feature_mean(self, kernel: Kernel, measure: Measure) -> Tensor | None:
        """Optional: for a kernel with explicit features :math:`\\phi` (a low-rank root), the
        ``... x r x m`` matrix :math:`a = \\int \\phi \\, d\\nu^\\top`, so that
        :math:`Z = \\Phi a` and :math:`Z_0 = a^\\top a`. It lets the posterior work in the
        ``r``-dimensional weight space (``O(M r^2)``, stable for tiny noise). ``None`` by default.
        """
        return None

    def kernel_mean_and_initial_variance(
        self, kernel: Kernel, measure: Measure, x: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Optional: :meth:`kernel_mean` and :meth:`initial_variance` in one call, to share work
        between them (the kernel's hyperparameters, say). It must return exactly what the two
        calls return; by default it makes them."""
        return self.kernel_mean(kernel, measure, x), self.initial_variance(kernel, measure)

    def cross_variance(self, kernel: Kernel, measure: Measure, other: Measure) -> Tensor:
        """Optional: the cross term :math:`\\iint k(x, x') \\, d\\nu(x) \\, d\\nu'(x')^\\top` of
        ``measure`` (:math:`\\nu`, this embedding's type) and another measure ``other``
        (:math:`\\nu'`, any type, on the same coordinates): a ``... x m x m'`` tensor. Mixtures
        need it for their :math:`Z_0`. Both measures arrive restricted to the kernel's
        ``active_dims``. Raise :class:`~bq.exceptions.UnsupportedError` for an ``other`` it has
        no closed form with; :func:`embedded_cross_variance` then asks ``other``'s embedding."""
        raise UnsupportedError(
            f"No closed-form cross term for kernel {type(kernel).__name__} between measures "
            f"{type(measure).__name__} and {type(other).__name__} ({type(self).__name__} has "
            "none)."
        )

    def check(self, kernel: Kernel, measure: Measure) -> None:
        """Optional: raise :class:`~bq.exceptions.UnsupportedError` before any work when this
        kernel instance has no embedding under ``measure`` after all (a kernel built on another
        one checks that one's pair). :func:`get_embedding` calls it. Nothing by default."""
        return None

    def examples(self) -> list[tuple[Kernel, Measure]]:
        """Representative (kernel, measure) instances for the generic embedding test."""
        return []

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.kernel_type.__name__}, {self.measure_type.__name__})"


def register_embedding(kernel_type: type[Kernel], measure_type: type[Measure]):
    """Class decorator that registers an :class:`Embedding` for a (kernel, measure) pair.

    Lookup follows both classes' method resolution orders, so a subclass of a registered kernel or
    measure is covered unless it registers a pair of its own.

    Example::

        @register_embedding(MyKernel, GaussianMeasure)
        class MyKernelGaussian(Embedding):
            def kernel_mean(self, kernel, measure, x): ...
            def initial_variance(self, kernel, measure): ...
    """

    def decorator(cls: type[Embedding]) -> type[Embedding]:
        if not (isinstance(cls, type) and issubclass(cls, Embedding)):
            raise TypeError(f"register_embedding decorates Embedding subclasses, got {cls!r}.")
        instance = cls()
        instance.kernel_type, instance.measure_type = kernel_type, measure_type
        _REGISTRY[(kernel_type, measure_type)] = instance
        return cls

    return decorator


class _Unsupported(Embedding):
    """A pair known to have no closed form; looking it up raises with the reason."""

    reason = ""

    def kernel_mean(self, kernel, measure, x):
        raise UnsupportedError(self.reason)

    def initial_variance(self, kernel, measure):
        raise UnsupportedError(self.reason)


def register_unsupported(kernel_type: type[Kernel], measure_type: type[Measure], reason: str):
    """Record that a pair has no closed form, so that using it raises ``reason``."""
    instance = _Unsupported()
    instance.kernel_type, instance.measure_type = kernel_type, measure_type
    instance.reason = (
        f"No closed-form embedding for kernel {kernel_type.__name__} under measure "
        f"{measure_type.__name__}: {reason}"
    )
    _REGISTRY[(kernel_type, measure_type)] = instance


def registered_embeddings() -> Iterator[Embedding]:
    """Every registered embedding (pairs registered as unsupported are left out)."""
    return iter([e for e in _REGISTRY.values() if not isinstance(e, _Unsupported)])


def supported_pairs() -> list[tuple[str, str]]:
    """Names of the registered (kernel, measure) pairs."""
    return [(e.kernel_type.__name__, e.measure_type.__name__) for e in registered_embeddings()]


def get_embedding(kernel: Kernel, measure: Measure) -> Embedding:
    """The registered embedding for ``kernel`` under ``measure``, most specific first."""
    _check_types(kernel, measure)
    for kernel_cls in type(kernel).__mro__:
        for measure_cls in type(measure).__mro__:
            embedding = _REGISTRY.get((kernel_cls, measure_cls))
            if isinstance(embedding, _Unsupported):
                raise UnsupportedError(embedding.reason)
            if embedding is not None:
                embedding.check(kernel, measure)
                return embedding
    pairs = ", ".join(f"({k}, {m})" for k, m in supported_pairs())
    raise UnsupportedError(
        f"No closed-form embedding for kernel {type(kernel).__name__} under measure "
        f"{type(measure).__name__}. Supported pairs: {pairs}. Add one with "
        "bq.embeddings.register_embedding."
    )


def _check_types(kernel, measure) -> None:
    if not isinstance(kernel, Kernel):
        raise UnsupportedError(
            f"Expected `kernel` to be a gpytorch Kernel, got {type(kernel).__name__}."
        )
    if not isinstance(measure, Measure):
        raise UnsupportedError(
            f"Expected `measure` to be a bq Measure, got {type(measure).__name__}."
        )


def _active_coordinates(kernel: Kernel, measure: Measure) -> list[int] | None:
    """The kernel's ``active_dims`` as coordinates of the measure, or ``None`` for all of them."""
    active = getattr(kernel, "active_dims", None)
    if active is None:
        return None
    dims = normalize_dims(active, measure.dim, f"{type(kernel).__name__}.active_dims")
    return None if dims == list(range(measure.dim)) else dims


def check_pair(kernel: Kernel, measure: Measure) -> Embedding:
    """The embedding that :func:`kernel_mean` and :func:`initial_variance` will use for the pair
    (after the ``active_dims`` restriction); raises before any work if there is none."""
    return resolve_pair(kernel, measure).embedding


@dataclass(frozen=True, eq=False)
class ResolvedPair:
    """A (kernel, measure) pair looked up once, for a caller that needs several of its integrals.

    Its methods compute what :func:`kernel_mean`, :func:`initial_variance` and
    :func:`feature_mean` compute, without repeating the registry look-up, the ``active_dims``
    restriction and the checks of ``x`` (the caller has checked it: a finite floating
    ``... x M x D`` tensor). Build it with :func:`resolve_pair`; pass it the kernel it was
    resolved for (or a copy of it in another dtype).

    Attributes:
        embedding: the registered embedding of the restricted pair.
        measure: the measure as given.
        restricted: the measure pushed forward onto the kernel's ``active_dims`` (``measure``
            itself when the kernel sees every coordinate).
        dims: the active coordinates, or ``None`` for all of them.
        factor: the push-forward's mass ratio, or ``None``.
        active_dims: whether the kernel has ``active_dims`` at all (then no feature mean).
    """

    embedding: Embedding
    measure: Measure
    restricted: Measure
    dims: list[int] | None
    factor: Tensor | None
    active_dims: bool

    def kernel_mean(self, kernel: Kernel, x: Tensor) -> Tensor:
        """:func:`kernel_mean` at ``x`` (``... x M x D``, checked): ``... x M x m``."""
        z = self.embedding.kernel_mean(kernel, self.restricted, self._restrict(x))
        return self._scaled(z, 1)

    def initial_variance(self, kernel: Kernel) -> Tensor:
        """:func:`initial_variance`: ``... x m x m``."""
        return self._scaled(self.embedding.initial_variance(kernel, self.restricted), 2)

    def kernel_mean_and_initial_variance(self, kernel: Kernel, x: Tensor) -> tuple[Tensor, Tensor]:
        """Both, through :meth:`Embedding.kernel_mean_and_initial_variance`."""
        z, z0 = self.embedding.kernel_mean_and_initial_variance(
            kernel, self.restricted, self._restrict(x)
        )
        return self._scaled(z, 1), self._scaled(z0, 2)

    @property
    def has_feature_mean(self) -> bool:
        """Whether :meth:`feature_mean` can be other than ``None``: the kernel has no
        ``active_dims`` and the embedding implements :meth:`Embedding.feature_mean`."""
        own = type(self.embedding).feature_mean is not Embedding.feature_mean
        return own and not self.active_dims

    def feature_mean(self, kernel: Kernel) -> Tensor | None:
        """:func:`feature_mean`: ``... x r x m``, or ``None``."""
        if self.active_dims:
            return None
        return self.embedding.feature_mean(kernel, self.measure)

    def _restrict(self, x: Tensor) -> Tensor:
        if self.dims is None:
            return x
        return x.index_select(-1, torch.as_tensor(self.dims, device=x.device))

    def _scaled(self, value: Tensor, power: int) -> Tensor:
        if self.factor is None:
            return value
        factor = _mass_factor(self.factor, self.measure, 2)
        return value * (factor if power == 1 else factor.square())


def resolve_pair(kernel: Kernel, measure: Measure) -> ResolvedPair:
    """Look the pair up once (:func:`check_pair`'s checks and errors) for :class:`ResolvedPair`."""
    _check_types(kernel, measure)
    dims = _active_coordinates(kernel, measure)
    sub, factor = measure, None
    if dims is not None:  # push the measure forward onto the active coordinates
        sub = measure.marginal(dims)
        factor = measure.mass / sub.mass
    embedding = get_embedding(kernel, sub)
    active = getattr(kernel, "active_dims", None) is not None
    return ResolvedPair(embedding, measure, sub, dims, factor, active)


def _check_inputs(measure: Measure, x: Tensor) -> None:
    if not isinstance(x, Tensor):
        raise InputDataError(f"Expected `x` to be a tensor, got {type(x).__name__}.")
    if x.dim() < 2 or x.shape[-1] != measure.dim:
        raise InputDataError(
            f"Expected `x` of shape `... x M x {measure.dim}` for a measure on R^{measure.dim}, "
            f"got shape {tuple(x.shape)}."
        )
    if not x.is_floating_point():
        raise InputDataError(f"Expected `x` to be floating point, got dtype {x.dtype}.")
    check_finite(x, "x")


def _mass_factor(factor: Tensor, measure: Measure, trailing: int) -> Tensor:
    """Reshape a ``batch + event`` mass ratio to broadcast against a result with extra dims."""
    if measure.num_components != 1 or factor.shape[len(measure.batch_shape) :].numel() != 1:
        raise UnsupportedError(
            f"active_dims restriction is only supported for scalar measures, got "
            f"{type(measure).__name__}."
        )
    return factor.reshape(*measure.batch_shape, *([1] * trailing))


def kernel_mean(kernel: Kernel, measure: Measure, x: Tensor) -> Tensor:
    """:math:`Z(x) = \\int k(x, x') d\\nu(x')` at ``x`` (``... x M x D``): ``... x M x m``."""
    _check_types(kernel, measure)
    _check_inputs(measure, x)
    return resolve_pair(kernel, measure).kernel_mean(kernel, x)


def feature_mean(kernel: Kernel, measure: Measure) -> Tensor | None:
    """The pair's feature mean ``a`` (``... x r x m``) if its embedding has one, else ``None``."""
    if getattr(kernel, "active_dims", None) is not None:
        return None
    return get_embedding(kernel, measure).feature_mean(kernel, measure)


def initial_variance(kernel: Kernel, measure: Measure) -> Tensor:
    """:math:`Z_0 = \\iint k \\, d\\nu \\, d\\nu^T`: ``... x m x m``."""
    return resolve_pair(kernel, measure).initial_variance(kernel)


def embedded_cross_variance(kernel: Kernel, measure: Measure, other: Measure) -> Tensor:
    """:math:`\\iint k \\, d\\nu \\, d\\nu'^\\top` (``... x m x m'``) for measures already
    restricted to the kernel's ``active_dims``, as an embedding receives them: what an embedding
    built on other embeddings calls (a mixture's, a scaled kernel's).

    Asks the embedding of ``(kernel, measure)`` for :meth:`Embedding.cross_variance` with
    ``other``, and if it has none, the embedding of ``(kernel, other)`` with ``measure``
    (transposed). Raises :class:`~bq.exceptions.UnsupportedError` naming the kernel and both
    measures when neither has a closed form.
    """
    reasons: list[str] = []
    for first, second, flip in ((measure, other, False), (other, measure, True)):
        try:
            value = get_embedding(kernel, first).cross_variance(kernel, first, second)
        except UnsupportedError as exc:
            if str(exc) not in reasons:
                reasons.append(str(exc))
            continue
        return value.mT if flip else value
    raise UnsupportedError(
        f"No closed-form cross term for kernel {type(kernel).__name__} between measures "
        f"{type(measure).__name__} and {type(other).__name__}: " + " | ".join(reasons)
    )


def cross_variance(kernel: Kernel, measure: Measure, other: Measure) -> Tensor:
    """:math:`\\iint k(x, x') \\, d\\nu(x) \\, d\\nu'(x')^\\top` of two measures on the same
    :math:`\\mathbb{R}^D`: ``... x m x m'`` (``initial_variance(kernel, measure)`` when ``other``
    is ``measure``). Like :func:`initial_variance`, it pushes both measures forward onto the
    kernel's ``active_dims`` first; then :func:`embedded_cross_variance`."""
    _check_types(kernel, measure)
    _check_types(kernel, other)
    if other.dim != measure.dim:
        raise InputDataError(
            f"Expected `other` on the space of `measure` (R^{measure.dim}), got a measure on "
            f"R^{other.dim}."
        )
    dims = _active_coordinates(kernel, measure)
    if dims is None:
        return embedded_cross_variance(kernel, measure, other)
    sub, sub_other = measure.marginal(dims), other.marginal(dims)
    value = embedded_cross_variance(kernel, sub, sub_other)
    factor = _mass_factor(measure.mass / sub.mass, measure, 2)
    factor_other = _mass_factor(other.mass / sub_other.mass, other, 2)
    return value * factor * factor_other
