"""Fisher kernels on score vectors (seed paper, Table 1), in weight or kernel space.

A Fisher kernel has explicit features of dimension ``r`` (``n`` for the Fisher kernel,
:math:`(n + 1)(n + 2) / 2` for the quadratic one). For ``M > r`` points the kernel matrix is the
lazy low-rank root :math:`\\Phi \\Phi^\\top` (a posterior costs :math:`O(M r^2)`); for ``M <= r``
it is the ``M x M`` Gram matrix built from :math:`U G^{-1} U^\\top` without forming any feature
(:math:`O(M^2 n)` time, :math:`O(M^2 + M n)` memory). The metric :math:`G` is a dense tensor or a
structured ``linear_operator`` operator, applied only through solves (:mod:`bq._metric`).
"""

from __future__ import annotations

import copy
import math

import torch
from gpytorch.kernels import Kernel
from linear_operator.operators import (
    DenseLinearOperator,
    LowRankRootLinearOperator,
    MatmulLinearOperator,
)
from torch import Tensor

from bq._metric import PART_DIMS, Metric, MetricLike, as_metric, check_metric
from bq.exceptions import InputDataError
from bq.kernels._batch import (
    batch_index,
    common_device,
    common_dtype,
    expanded,
    index_buffers,
)
from bq.validation import broadcast_batch, check_real, on_device


class FisherKernel(Kernel):
    r"""The Fisher kernel :math:`k(u, u') = c + u^\top G^{-1} u'` on score vectors (Model 2).

    Args:
        fisher: the ``batch x n x n`` symmetric positive definite metric :math:`G` (the Fisher
            information of the path law): a dense tensor or a ``linear_operator`` operator
            (``DiagLinearOperator``, ``LowRankRootAddedDiagLinearOperator``,
            ``KroneckerProductLinearOperator``; others are made dense).
        bias: the constant :math:`c \ge 0` (default 0, the papers' kernel). Under the gradient
            measure the constant integrates to zero, so it absorbs the mean return like a
            baseline.
        **kwargs: passed to ``gpytorch.kernels.Kernel``; a ``batch_shape`` broadcasts with the
            metric's.

    The metric's tensors are buffers: ``.to()``, ``.double()`` and ``.cuda()`` move them,
    ``kernel.dtype`` and ``kernel.device`` are theirs, and ``kernel[i]`` indexes them with the
    batch.

    Example:
        >>> import torch
        >>> kernel = FisherKernel(torch.diag(torch.tensor([1.0, 2.0], dtype=torch.float64)))
        >>> u = torch.tensor([[1.0, 0.0], [0.0, 2.0]], dtype=torch.float64)
        >>> torch.allclose(kernel(u).to_dense(), torch.tensor([[1.0, 0.0], [0.0, 2.0]]).double())
        True
    """

    is_stationary = False

    def __init__(self, fisher: MetricLike, bias: float = 0.0, **kwargs) -> None:
        metric = as_metric(fisher, "fisher")
        bias = check_real(bias, "bias", minimum=0.0)
        batch_shape = broadcast_batch(
            kwargs.pop("batch_shape", None) or (),
            metric.batch_shape,
            names=("batch_shape", "fisher"),
        )
        with on_device(metric.device):  # GPyTorch's own buffers on the metric's device
            super().__init__(batch_shape=batch_shape, **kwargs)
        self._metric_kind = metric.kind
        self._num_metric_parts = len(metric.parts)
        for i, part in enumerate(metric.parts):
            self.register_buffer(f"metric_part{i}", part)
        self._metric = metric
        self._metric_key = _key(metric.parts)
        self.bias = bias

    def _metric_parts(self) -> tuple[Tensor, ...]:
        return tuple(getattr(self, f"metric_part{i}") for i in range(self._num_metric_parts))

    @property
    def metric(self) -> Metric:
        """The metric :math:`G`, rebuilt (with fresh factorisations) whenever its buffers change:
        ``.to()``, ``.double()``, in-place edits or new data. A new dtype is checked again: a
        matrix positive definite in float64 can be singular in float32."""
        parts = self._metric_parts()
        key = _key(parts)
        if key != self._metric_key:
            metric = Metric(self._metric_kind, parts)
            if metric.dtype != self._metric.dtype:
                metric = check_metric(metric, "fisher")
            self._metric, self._metric_key = metric, key
        return self._metric

    @property
    def dtype(self) -> torch.dtype:
        """The metric's dtype (GPyTorch's ``Kernel.dtype`` reads only parameters, and this
        kernel has none); a ``RuntimeError`` if parameters added to it have another."""
        return common_dtype([*self.parameters(), *self._metric_parts()])

    @property
    def device(self) -> torch.device:
        """The metric's device; a ``RuntimeError`` if parameters added to it are elsewhere."""
        return common_device([*self.parameters(), *self._metric_parts()])

    def __getitem__(self, index) -> FisherKernel:
        """The kernel of the batch ``index`` picks, its metric indexed with it (as GPyTorch's
        ``Kernel.__getitem__`` indexes parameters; a part shared by the batch is expanded
        first)."""
        if not self.batch_shape:
            return self
        trailing = {f"metric_part{i}": dims for i, dims in enumerate(PART_DIMS[self._metric_kind])}
        new = copy.deepcopy(self)
        new.batch_shape = index_buffers(
            new, trailing, self.batch_shape, batch_index(index, self.batch_shape)
        )
        return new

    def expand_batch(self, *sizes) -> FisherKernel:
        """The kernel with a larger batch shape (its metric broadcasts to it, uncopied)."""
        return expanded(self, sizes)

    @property
    def fisher(self) -> MetricLike:
        """:math:`G` as given: a dense tensor or a ``linear_operator`` operator."""
        return self.metric.operator

    @property
    def num_parameters(self) -> int:
        """``n``, the dimension of the score vectors."""
        return self.metric.n

    @property
    def num_features(self) -> int:
        """The dimension ``r`` of the explicit features."""
        return self.num_parameters + (1 if self.bias > 0 else 0)

    def _check_scores(self, scores: Tensor) -> None:
        n = self.num_parameters
        if scores.shape[-1] != n:
            raise InputDataError(
                f"Expected scores of shape `... x M x {n}` to match the {n} x {n} Fisher matrix, "
                f"got {tuple(scores.shape)}."
            )

    def whiten(self, scores: Tensor) -> Tensor:
        """:math:`W` with :math:`W W^\\top = U G^{-1} U^\\top` for ``... x M x n`` scores."""
        self._check_scores(scores)
        return self.metric.to(scores.dtype, scores.device).whiten(scores)

    def features(self, scores: Tensor) -> Tensor:
        """Explicit features :math:`\\phi(u)` with :math:`k(u, u') = \\phi(u)^\\top \\phi(u')`."""
        w = self.whiten(scores)
        if self.bias > 0:
            const = torch.full_like(w[..., :1], math.sqrt(self.bias))
            w = torch.cat([const, w], dim=-1)
        return w

    def gram(self, x1: Tensor, x2: Tensor | None = None) -> Tensor:
        """The dense ``M x M'`` kernel matrix from :math:`U_1 G^{-1} U_2^\\top` (no features)."""
        self._check_scores(x1)
        if x2 is not None:
            self._check_scores(x2)
        inner = self.metric.to(x1.dtype, x1.device).gram(x1, x2)
        return inner.add_(self.bias) if self.bias > 0 else inner

    def _inner_diag(self, x1: Tensor, x2: Tensor) -> Tensor:
        """:math:`u_{1i}^\\top G^{-1} u_{2i}` for each row."""
        self._check_scores(x1)
        metric = self.metric.to(x1.dtype, x1.device)
        if x1.shape == x2.shape and torch.equal(x1, x2):
            return metric.inv_quad(x1)
        return (x1 * metric.solve(x2.mT).mT).sum(-1)

    def forward(self, x1: Tensor, x2: Tensor, diag: bool = False, **params):
        if diag:
            return self._inner_diag(x1, x2) + self.bias
        return self._lazy(x1, x2)

    def _lazy(self, x1: Tensor, x2: Tensor):
        """A low-rank root when ``r`` is below the number of points, else the dense Gram."""
        r = self.num_features
        if x1.shape == x2.shape and torch.equal(x1, x2):
            if r < x1.shape[-2]:
                return LowRankRootLinearOperator(self.features(x1))
            return DenseLinearOperator(self.gram(x1))
        if r < min(x1.shape[-2], x2.shape[-2]):
            return MatmulLinearOperator(self.features(x1), self.features(x2).mT)
        return DenseLinearOperator(self.gram(x1, x2))


class QuadraticFisherKernel(FisherKernel):
    r"""The quadratic Fisher kernel :math:`k(u, u') = (1 + u^\top G^{-1} u')^2` (Model 1).

    Its explicit features have dimension :math:`(n + 1)(n + 2) / 2`: with whitened scores
    :math:`w`, :math:`\phi(w) = (1, \sqrt2 w_i, w_i^2, \sqrt2 w_i w_j)_{i < j}`. For fewer
    points than features the kernel matrix is built as ``M x M`` directly.

    Args:
        fisher: the ``batch x n x n`` metric :math:`G` (dense, or an operator as for
            :class:`FisherKernel`).

    Example:
        >>> import torch
        >>> kernel = QuadraticFisherKernel(torch.eye(2, dtype=torch.float64))
        >>> u = torch.tensor([[1.0, 2.0]], dtype=torch.float64)
        >>> kernel(u, u, diag=True)
        tensor([36.], dtype=torch.float64)
    """

    def __init__(self, fisher: MetricLike, **kwargs) -> None:
        if "bias" in kwargs:
            raise InputDataError(
                "QuadraticFisherKernel has no `bias`: its constant term is part of "
                "(1 + u^T G^-1 u')^2."
            )
        super().__init__(fisher, **kwargs)

    @property
    def num_features(self) -> int:
        n = self.num_parameters
        return (n + 1) * (n + 2) // 2

    def features(self, scores: Tensor) -> Tensor:
        return quadratic_features(self.whiten(scores))

    def gram(self, x1: Tensor, x2: Tensor | None = None) -> Tensor:
        self._check_scores(x1)
        if x2 is not None:
            self._check_scores(x2)
        inner = self.metric.to(x1.dtype, x1.device).gram(x1, x2)
        return inner.add_(1.0).square_()  # in place: one M x M buffer

    def forward(self, x1: Tensor, x2: Tensor, diag: bool = False, **params):
        if diag:
            return (1 + self._inner_diag(x1, x2)).square()
        return self._lazy(x1, x2)


def _key(parts: tuple[Tensor, ...]) -> tuple:
    """What identifies the metric's tensors and their contents' versions."""
    return tuple((id(p), p.data_ptr(), p._version, tuple(p.shape), p.dtype) for p in parts)


def quadratic_features(w: Tensor) -> Tensor:
    """``(1, sqrt2 w_i, w_i^2, sqrt2 w_i w_j (i < j))`` for ``... x n`` vectors ``w``."""
    n = w.shape[-1]
    rows, cols = torch.triu_indices(n, n, offset=1, device=w.device)
    return torch.cat(
        [
            torch.ones_like(w[..., :1]),
            math.sqrt(2.0) * w,
            w.square(),
            math.sqrt(2.0) * w[..., rows] * w[..., cols],
        ],
        dim=-1,
    )
