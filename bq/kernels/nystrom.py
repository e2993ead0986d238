"""The Nystrom (subset-of-regressors) approximation of a kernel: low-rank BQ for large samples."""

from __future__ import annotations

import copy

import gpytorch
import torch
from gpytorch.kernels import Kernel
from linear_operator import to_dense
from linear_operator.operators import LowRankRootLinearOperator, MatmulLinearOperator
from torch import Tensor

from bq import _linalg
from bq.exceptions import InputDataError
from bq.kernels._batch import batch_index, expanded, index_buffers
from bq.validation import as_tensor, broadcast_batch, check_finite, on_device

#: rows of ``k(x, Z)`` built at a time by :meth:`NystromKernel.features` outside autograd
CHUNK_SIZE = 16384


class NystromKernel(Kernel):
    r"""The Nystrom kernel :math:`k_Z(x, x') = k(x, Z) K_{ZZ}^{-1} k(Z, x')` of a base kernel.

    With :math:`K_{ZZ} = L L^\top` on ``m`` inducing points :math:`Z`, its features are
    :math:`\phi(x) = L^{-1} k(Z, x)`, so the kernel matrix of ``M`` points is the low-rank root
    :math:`\Phi \Phi^\top` and a BQ posterior costs :math:`O(M m^2)` in weight space: the
    subset-of-regressors posterior of the base kernel. Its embedding under any measure comes from
    the base kernel's (``bq.embeddings.nystrom``): :math:`Z(x) = \phi(x)^\top a` with
    :math:`a = L^{-1} z_Z`, :math:`z_Z = \int k(Z, x) \, d\nu(x)`, and :math:`Z_0 = a^\top a`.

    The base kernel is a submodule: its hyperparameters are parameters of this kernel (they train
    through it). The inducing points are a buffer (fixed; they follow ``.to()``). The batch shape
    is the base kernel's and the inducing points' broadcast, and ``kernel[i]`` indexes both with
    it. The factor :math:`L` is cached while no gradient is needed and recomputed when a
    hyperparameter or the inducing points change; if :math:`K_{ZZ}` is numerically singular,
    jitter is added with a :class:`~bq.exceptions.NumericalWarning`.

    Args:
        base_kernel: the GPyTorch kernel to approximate (its batch shape broadcasts with the
            inducing points').
        inducing_points: ``batch x m x D`` inducing points :math:`Z` (``m`` when ``D = 1``),
            finite, ``m >= 1``; e.g. from :func:`bq.inducing_points` or :func:`bq.ald_dictionary`.
        **kwargs: passed to ``gpytorch.kernels.Kernel`` (``active_dims``, ...; a
            ``batch_shape`` broadcasts with the others).

    Example:
        >>> import torch, gpytorch, bq
        >>> base = gpytorch.kernels.RBFKernel().double()
        >>> z = torch.linspace(-2, 2, 5, dtype=torch.float64).unsqueeze(-1)
        >>> kernel = bq.kernels.NystromKernel(base, z)
        >>> kernel.num_features, kernel(z).shape
        (5, torch.Size([5, 5]))
        >>> torch.allclose(kernel(z).to_dense(), base(z).to_dense())  # exact on Z
        True
    """

    is_stationary = False

    def __init__(self, base_kernel: Kernel, inducing_points: Tensor, **kwargs) -> None:
        if not isinstance(base_kernel, Kernel):
            raise InputDataError(
                f"Expected `base_kernel` to be a gpytorch Kernel, got {type(base_kernel).__name__}."
            )
        points = check_finite(as_tensor(inducing_points, "inducing_points"), "inducing_points")
        if points.dim() == 1:
            points = points.unsqueeze(-1)
        if points.dim() < 2 or points.shape[-2] == 0:
            raise InputDataError(
                "Expected `inducing_points` of shape `batch x m x D` with m >= 1, got shape "
                f"{tuple(points.shape)}."
            )
        batch_shape = broadcast_batch(
            kwargs.pop("batch_shape", None) or (),
            base_kernel.batch_shape,
            points.shape[:-2],
            names=("batch_shape", "base_kernel", "inducing_points"),
        )
        with on_device(points.device):  # GPyTorch's own buffers beside the points
            super().__init__(batch_shape=batch_shape, **kwargs)
        self.base_kernel = base_kernel
        self.register_buffer("inducing_points", points.clone())
        self._cache: tuple | None = None

    @property
    def dtype(self) -> torch.dtype:
        """The parameters' dtype as for any GPyTorch kernel; without parameters (a Fisher base
        kernel), the base kernel's if it reports one, else the inducing points'."""
        if next(self.parameters(), None) is not None:
            return super().dtype
        if self.base_kernel.device is not None:
            return self.base_kernel.dtype
        return self.inducing_points.dtype

    @property
    def device(self) -> torch.device:
        """The parameters' device; without parameters found as for :attr:`dtype`."""
        if next(self.parameters(), None) is not None:
            return super().device
        if self.base_kernel.device is not None:
            return self.base_kernel.device
        return self.inducing_points.device

    def __getitem__(self, index) -> NystromKernel:
        """The kernel of the batch ``index`` picks: the inducing points and the base kernel
        indexed with it (as GPyTorch's ``Kernel.__getitem__`` indexes parameters), each expanded
        to the batch shape first where it broadcasts over it."""
        batch_shape = self.batch_shape
        if not batch_shape:
            return self
        index = batch_index(index, batch_shape)
        new = copy.deepcopy(self)
        base = new.base_kernel
        if base.batch_shape:
            if base.batch_shape != batch_shape:
                base = base.expand_batch(batch_shape)
            new.base_kernel = base[index]
        new.batch_shape = index_buffers(new, {"inducing_points": 2}, batch_shape, index)
        new._cache = None
        return new

    def expand_batch(self, *sizes) -> NystromKernel:
        """The kernel with a larger batch shape (the base kernel and the inducing points
        broadcast to it, uncopied)."""
        return expanded(self, sizes)

    @property
    def num_features(self) -> int:
        """``m``, the number of inducing points (the rank of the kernel matrix)."""
        return self.inducing_points.shape[-2]

    def _state(self) -> list[Tensor]:
        """Copies of every parameter and buffer: the cache key (GPyTorch's setters write through
        ``.data``, which version counters do not see, so values are compared)."""
        return [t.detach().clone() for t in [*self.parameters(), *self.buffers()]]

    def _cached(self, state: list[Tensor], like: Tensor) -> Tensor | None:
        if self._cache is None:
            return None
        old, chol = self._cache
        if chol.dtype != like.dtype or chol.device != like.device or len(old) != len(state):
            return None
        same = all(
            a.shape == b.shape and a.dtype == b.dtype and a.device == b.device and torch.equal(a, b)
            for a, b in zip(old, state, strict=True)
        )
        return chol if same else None

    def cholesky(self, like: Tensor | None = None) -> Tensor:
        """The ``batch x m x m`` lower factor :math:`L` of :math:`K_{ZZ}`, in ``like``'s dtype
        and device (the inducing points' by default)."""
        z = self.inducing_points if like is None else self.inducing_points.to(like)
        tracked = torch.is_grad_enabled() and (
            z.requires_grad or any(p.requires_grad for p in self.parameters())
        )
        state = None if tracked else self._state()
        if state is not None:
            cached = self._cached(state, z)
            if cached is not None:
                return cached
        with gpytorch.settings.lazily_evaluate_kernels(False):
            gram = to_dense(self.base_kernel(z, z)).to(z.dtype)
        chol = _linalg.cholesky(0.5 * (gram + gram.mT), name="inducing-point Gram K_ZZ")
        if state is not None:
            self._cache = (state, chol)
        return chol

    def features(self, x: Tensor) -> Tensor:
        r""":math:`\phi(x) = L^{-1} k(Z, x)` for ``... x M x D`` inputs: ``... x M x m``, so that
        :math:`k_Z(x, x') = \phi(x)^\top \phi(x')`.

        Outside autograd the ``M x m`` result is the only buffer of that size: ``k(x, Z)`` is
        built and solved ``CHUNK_SIZE`` rows at a time, in place."""
        if x.shape[-1] != self.inducing_points.shape[-1]:
            raise InputDataError(
                f"Expected `x` of shape `... x M x {self.inducing_points.shape[-1]}` to match the "
                f"inducing points {tuple(self.inducing_points.shape)}, got {tuple(x.shape)}."
            )
        chol = self.cholesky(like=x)
        z = self.inducing_points.to(x)
        tracked = torch.is_grad_enabled() and (
            x.requires_grad or chol.requires_grad or z.requires_grad
        )
        with gpytorch.settings.lazily_evaluate_kernels(False):
            if tracked or x.shape[-2] <= CHUNK_SIZE:
                cross = self._cross(x, z)  # ... x M x m
                return _solve_into(chol, cross, cross if not tracked else None)
            first = self._cross(x[..., :CHUNK_SIZE, :], z)
            out = first.new_empty(*first.shape[:-2], x.shape[-2], first.shape[-1])
            out[..., :CHUNK_SIZE, :] = _solve_into(chol, first, first)
            for start in range(CHUNK_SIZE, x.shape[-2], CHUNK_SIZE):
                block = self._cross(x[..., start : start + CHUNK_SIZE, :], z)
                out[..., start : start + CHUNK_SIZE, :] = _solve_into(chol, block, block)
            return out

    def _cross(self, x: Tensor, z: Tensor) -> Tensor:
        """``k(x, Z)`` in ``x``'s dtype (a base kernel of another dtype promotes)."""
        cross = to_dense(self.base_kernel(x, z))
        return cross if cross.dtype == x.dtype else cross.to(x.dtype)

    def forward(self, x1: Tensor, x2: Tensor, diag: bool = False, **params):
        """``... x N x D, ... x M x D -> ... x N x M``: a low-rank root when ``x1`` is ``x2``."""
        f1 = self.features(x1)
        same = x1.shape == x2.shape and torch.equal(x1, x2)
        if diag:
            return f1.square().sum(-1) if same else (f1 * self.features(x2)).sum(-1)
        if same:
            return LowRankRootLinearOperator(f1)
        return MatmulLinearOperator(f1, self.features(x2).mT)


def _solve_into(chol: Tensor, cross: Tensor, out: Tensor | None) -> Tensor:
    """``cross L^-T`` (that is, ``(L^-1 cross^T)^T``), written over ``out`` when it fits."""
    upper = chol.mT
    batch = torch.broadcast_shapes(upper.shape[:-2], cross.shape[:-2])
    if out is not None and batch == out.shape[:-2] and out.is_contiguous():
        return torch.linalg.solve_triangular(upper, cross, upper=True, left=False, out=out)
    return torch.linalg.solve_triangular(upper, cross, upper=True, left=False)
