"""A symmetric positive definite metric (a Fisher information) applied only through solves.

The Fisher kernels and the score measures take their metric :math:`G` as a dense ``batch x n x n``
tensor or as a ``linear_operator`` operator with structure that makes :math:`G^{-1}` cheap:

* ``DiagLinearOperator`` (and ``ConstantDiagLinearOperator``): :math:`O(n)` per solve;
* ``LowRankRootAddedDiagLinearOperator`` :math:`V V^\\top + D` (a damped empirical Fisher
  :math:`U^\\top U / M + \\lambda I`, see :func:`bq.pg.damped_empirical_fisher`): solves by the
  Woodbury identity through one ``k x k`` Cholesky factor of :math:`I + V^\\top D^{-1} V`, so
  :math:`U G^{-1} U^\\top` for ``M`` scores costs :math:`O(M k n + M^2 n)`;
* ``KroneckerProductLinearOperator`` :math:`A \\otimes B` of dense factors (a Kronecker-factored,
  K-FAC, Fisher of a layer): solves through the factors' Cholesky factors;
* any other operator is made dense (``to_dense()``) once.

:class:`Metric` wraps one of them with the operations the estimators need (solve, inverse
quadratic forms, whitening, draws of :math:`\\mathcal N(0, G)`, the inverse as an operator) and
never forms :math:`G^{-1}`. The checks are relative to the matrix's scale, as
:func:`bq.validation.check_spd` is for dense matrices.
"""

from __future__ import annotations

import torch
from linear_operator.operators import (
    DenseLinearOperator,
    DiagLinearOperator,
    KroneckerProductLinearOperator,
    LinearOperator,
    LowRankRootAddedDiagLinearOperator,
    LowRankRootLinearOperator,
)
from torch import Tensor

from bq import _linalg
from bq.exceptions import InputDataError
from bq.validation import (
    as_tensor,
    broadcast_shapes,
    check_finite,
    check_spd,
    check_spd_factor,
    rcond_tolerance,
)

__all__ = ["Metric", "as_metric", "metric_at"]

MetricLike = Tensor | LinearOperator

#: up to this dimension, whitening many scores multiplies by the inverse factor
SMALL = 32

#: up to this dimension (and without a batch), whitening scales and adds rows of scores
TINY = 4


class Metric:
    """A checked SPD ``batch x n x n`` metric in one of the structured forms (module docstring).

    Build it with :func:`as_metric`, which validates; the constructor trusts its arguments.

    Args:
        kind: ``"dense"``, ``"diag"``, ``"lowrank"`` or ``"kron"``.
        parts: the tensors of that form: ``(G,)``; ``(d,)``; ``(V, d)`` for :math:`V V^\\top +
            \\mathrm{diag}(d)`; ``(A, B)`` for :math:`A \\otimes B`.
        operator: what the user gave (kept for :attr:`operator`), or ``None`` to rebuild it.
    """

    def __init__(self, kind: str, parts: tuple[Tensor, ...], operator: MetricLike | None = None):
        self.kind = kind
        self.parts = parts
        self._operator = operator
        self._cache: dict[str, Tensor] = {}

    # -- description -------------------------------------------------------------------------
    @property
    def n(self) -> int:
        if self.kind == "kron":
            return self.parts[0].shape[-1] * self.parts[1].shape[-1]
        return self.parts[0].shape[-1] if self.kind == "diag" else self.parts[0].shape[-2]

    @property
    def batch_shape(self) -> torch.Size:
        if self.kind == "diag":
            return self.parts[0].shape[:-1]
        if self.kind == "lowrank":
            return broadcast_shapes(self.parts[0].shape[:-2], self.parts[1].shape[:-1])
        return broadcast_shapes(*(p.shape[:-2] for p in self.parts))

    @property
    def shape(self) -> torch.Size:
        return torch.Size([*self.batch_shape, self.n, self.n])

    @property
    def dtype(self) -> torch.dtype:
        return self.parts[0].dtype

    @property
    def device(self) -> torch.device:
        return self.parts[0].device

    @property
    def is_dense(self) -> bool:
        return self.kind == "dense"

    @property
    def operator(self) -> MetricLike:
        """The metric as given: a dense tensor, or a ``linear_operator`` operator."""
        if self._operator is None:
            self._operator = self._build_operator()
        return self._operator

    def _build_operator(self) -> MetricLike:
        if self.kind == "dense":
            return self.parts[0]
        if self.kind == "diag":
            return DiagLinearOperator(self.parts[0])
        if self.kind == "lowrank":
            v, d = self.parts
            return LowRankRootAddedDiagLinearOperator(
                LowRankRootLinearOperator(v), DiagLinearOperator(d)
            )
        return KroneckerProductLinearOperator(*(DenseLinearOperator(p) for p in self.parts))

    def linear_operator(self) -> LinearOperator:
        """The metric as a ``linear_operator`` operator (a dense one wrapped)."""
        op = self.operator
        return op if isinstance(op, LinearOperator) else DenseLinearOperator(op)

    def scaled(self, factor: Tensor) -> Metric:
        r""":math:`c\,G` for a ``batch``-shaped positive ``factor`` (the batch may grow)."""
        c1, c2 = factor.unsqueeze(-1), factor[..., None, None]
        if self.kind == "dense":
            return Metric("dense", (self.parts[0] * c2,))
        if self.kind == "diag":
            return Metric("diag", (self.parts[0] * c1,))
        if self.kind == "lowrank":
            v, d = self.parts
            return Metric("lowrank", (v * factor.sqrt()[..., None, None], d * c1))
        a, b = self.parts
        return Metric("kron", (a * c2, b.expand(*factor.shape, *b.shape[-2:])))

    def to(self, dtype: torch.dtype | None = None, device=None) -> Metric:
        """The same metric with its tensors in ``dtype`` on ``device`` (no new checks)."""
        if all(
            (dtype is None or p.dtype == dtype)
            and (device is None or p.device == torch.device(device))
            for p in self.parts
        ):
            return self
        parts = tuple(p.to(dtype=dtype or p.dtype, device=device or p.device) for p in self.parts)
        operator = parts[0] if self.kind == "dense" else None
        return Metric(self.kind, parts, operator)

    def same_as(self, other: Metric) -> bool:
        """Whether ``other`` is the same matrix (the same tensors, or equal ones)."""
        if other is self:
            return True
        if other.kind != self.kind or len(other.parts) != len(self.parts):
            return False
        return all(
            a is b or (a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b))
            for a, b in zip(self.parts, other.parts, strict=True)
        )

    # -- algebra -----------------------------------------------------------------------------
    def to_dense(self) -> Tensor:
        """``batch x n x n`` (for small ``n`` only: it forms the matrix)."""
        if self.kind == "dense":
            return self.parts[0]
        if self.kind == "diag":
            return torch.diag_embed(self.parts[0])
        if self.kind == "lowrank":
            v, d = self.parts
            return v @ v.mT + torch.diag_embed(d)
        a, b = self.parts
        return torch.kron(a, b) if a.dim() == b.dim() == 2 else self.operator.to_dense()

    def diagonal(self) -> Tensor:
        """``batch x n``, the diagonal of :math:`G`."""
        if self.kind == "dense":
            return self.parts[0].diagonal(dim1=-2, dim2=-1)
        if self.kind == "diag":
            return self.parts[0]
        if self.kind == "lowrank":
            v, d = self.parts
            return d + v.square().sum(-1)
        a, b = self.parts
        da, db = a.diagonal(dim1=-2, dim2=-1), b.diagonal(dim1=-2, dim2=-1)
        return (da.unsqueeze(-1) * db.unsqueeze(-2)).flatten(-2)

    def matmul(self, rhs: Tensor) -> Tensor:
        """:math:`G X` for ``... x n x k`` ``rhs``."""
        if self.kind == "dense":
            return self.parts[0] @ rhs
        if self.kind == "diag":
            return self.parts[0].unsqueeze(-1) * rhs
        if self.kind == "lowrank":
            v, d = self.parts
            return d.unsqueeze(-1) * rhs + v @ (v.mT @ rhs)
        return self._kron_apply(rhs, self.parts[0], self.parts[1], inverse=False)

    def solve(self, rhs: Tensor) -> Tensor:
        """:math:`G^{-1} X` for ``... x n x k`` ``rhs``, never forming :math:`G^{-1}`."""
        if self.kind == "dense":
            return torch.cholesky_solve(rhs, self.cholesky())
        if self.kind == "diag":
            return rhs / self.parts[0].unsqueeze(-1)
        if self.kind == "lowrank":
            v, d = self.parts
            scaled = rhs / d.unsqueeze(-1)  # D^-1 X
            inner = torch.cholesky_solve(v.mT @ scaled, self._capacitance_cholesky())
            return scaled - (v / d.unsqueeze(-1)) @ inner
        return self._kron_apply(rhs, *self._kron_choleskys(), inverse=True)

    def gram(self, u1: Tensor, u2: Tensor | None = None) -> Tensor:
        """:math:`U_1 G^{-1} U_2^\\top` for ``... x M x n`` scores (``M x M'``)."""
        if self.kind == "diag":
            scaled = u1 / self.parts[0].unsqueeze(-2)
            return scaled @ (u1 if u2 is None else u2).mT
        if u2 is None and self.kind in ("dense", "kron"):
            w = self.whiten(u1)
            return w @ w.mT
        return u1 @ self.solve((u1 if u2 is None else u2).mT)

    def inv_quad(self, u: Tensor) -> Tensor:
        """:math:`u_i^\\top G^{-1} u_i` for each row of ``... x M x n`` scores (``... x M``)."""
        if self.kind == "diag":
            return (u.square() / self.parts[0].unsqueeze(-2)).sum(-1)
        if self.kind in ("dense", "kron"):
            return self.whiten(u).square().sum(-1)
        return (u * self.solve(u.mT).mT).sum(-1)

    def whiten(self, u: Tensor) -> Tensor:
        """Whitened scores ``W`` with :math:`W W^\\top = U G^{-1} U^\\top` (``... x M x n``).

        :math:`W = U L^{-\\top}` for :math:`G = L L^\\top`; a low-rank-plus-diagonal metric is made
        dense for its Cholesky factor (whitening is only used when ``n`` is small next to ``M``).
        """
        return self.whiten_rows(u.mT).mT

    def whiten_rows(self, ut: Tensor, out: Tensor | None = None) -> Tensor:
        """:math:`L^{-1} U^\top` for transposed scores ``... x n x M``; with ``out`` (rows of a
        larger buffer, of the broadcast shape, outside autograd) written there in place."""
        if out is None:
            if self.kind == "diag":
                return ut * self.parts[0].rsqrt().unsqueeze(-1)
            if self.kind == "kron":
                return self._kron_triangular(ut, *self._kron_choleskys())
            if self.n <= SMALL and not ut.requires_grad:
                return self._inverse_cholesky() @ ut
            return torch.linalg.solve_triangular(self.cholesky(), ut, upper=False)
        if self.kind == "diag":
            return torch.mul(ut, self.parts[0].rsqrt().unsqueeze(-1), out=out)
        if self.kind == "dense" and self.n <= TINY and not self.batch_shape:
            # rows of L^-1 U^T as scaled sums of score rows: no transposed copy of the scores
            inverse = self._inverse_cholesky().tolist()
            for i, row in enumerate(inverse):
                torch.mul(ut[..., 0, :], row[0], out=out[..., i, :])
                for j in range(1, i + 1):
                    out[..., i, :].add_(ut[..., j, :], alpha=row[j])
            return out
        if self.kind == "dense" and self.n <= SMALL:  # many columns: multiply by L^-1
            return torch.matmul(self._inverse_cholesky(), ut.contiguous(), out=out)
        out.copy_(self.whiten_rows(ut))
        return out

    def _cached(self, key: str, compute):
        """``compute()``, kept for later calls, unless autograd tracks the metric's parts: then
        every call builds its own (a graph is freed by its backward pass, and a factor cached
        without one would cut the gradient off)."""
        if torch.is_grad_enabled() and any(p.requires_grad for p in self.parts):
            return compute()
        if key not in self._cache:
            self._cache[key] = compute()
        return self._cache[key]

    def _inverse_cholesky(self) -> Tensor:
        """:math:`L^{-1}` (cached; for small ``n`` only)."""

        def compute() -> Tensor:
            chol = self.cholesky()
            eye = torch.eye(self.n, dtype=chol.dtype, device=chol.device)
            return torch.linalg.solve_triangular(chol, eye, upper=False)

        return self._cached("inverse_chol", compute)

    def cholesky(self) -> Tensor:
        """Lower Cholesky factor of the dense matrix (cached; jitter, if any, is reported with a
        NumericalWarning)."""
        return self._cached(
            "chol", lambda: _linalg.cholesky(self.to_dense(), name="Fisher information")
        )

    def inverse_operator(self) -> LinearOperator:
        """:math:`G^{-1}` as a lazy operator: diagonal, diagonal minus low rank (Woodbury),
        Kronecker of inverses, or dense (small ``n``)."""
        if self.kind == "diag":
            return DiagLinearOperator(1.0 / self.parts[0])
        if self.kind == "lowrank":
            d = self.parts[1]
            return DiagLinearOperator(1.0 / d) - LowRankRootLinearOperator(self._woodbury_root())
        if self.kind == "kron":
            return KroneckerProductLinearOperator(
                *(DenseLinearOperator(torch.cholesky_inverse(c)) for c in self._kron_choleskys())
            )
        return DenseLinearOperator(torch.cholesky_inverse(self.cholesky()))

    def inverse_sandwich_diagonal(self, variances: Tensor) -> Tensor:
        r"""The diagonal of :math:`G^{-1} \mathrm{diag}(v) G^{-1}` for ``batch x n`` variances
        ``v`` (the natural gradient's variance under a diagonal covariance), without ``n x n``
        work for the structured kinds."""
        if self.kind == "diag":
            return variances / self.parts[0].square()
        if self.kind == "lowrank":  # G^-1 = D^-1 - W W^T
            d = self.parts[1]
            w = self._woodbury_root()  # n x k
            inner = w.mT @ (variances.unsqueeze(-1) * w)  # k x k: W^T diag(v) W
            cross = (w.square().sum(-1)) * variances / d
            return variances / d.square() - 2 * cross + ((w @ inner) * w).sum(-1)
        if self.kind == "kron":
            ia, ib = (torch.cholesky_inverse(c) for c in self._kron_choleskys())
            na, nb = ia.shape[-1], ib.shape[-1]
            grid = variances.reshape(*variances.shape[:-1], na, nb)
            return (ia.square() @ grid @ ib.square().mT).flatten(-2)
        inverse = torch.cholesky_inverse(self.cholesky())
        return (inverse.square() @ variances.unsqueeze(-1)).squeeze(-1)

    def sample_noise(self, shape: torch.Size, generator: torch.Generator | None) -> Tensor:
        """Draws of :math:`\\mathcal N(0, G)`, ``shape x n`` (``shape`` ends with the batch)."""
        kw = {"dtype": self.dtype, "device": self.device, "generator": generator}
        n = self.n
        if self.kind == "diag":
            return self.parts[0].sqrt() * torch.randn((*shape, n), **kw)
        if self.kind == "lowrank":
            v, d = self.parts
            e1 = torch.randn((*shape, n), **kw)
            e2 = torch.randn((*shape, v.shape[-1], 1), **kw)
            return d.sqrt() * e1 + (v @ e2).squeeze(-1)
        if self.kind == "kron":
            la, lb = self._kron_choleskys()
            e = torch.randn((*shape, n, 1), **kw)
            return self._kron_apply(e, la, lb, inverse=False).squeeze(-1)
        e = torch.randn((*shape, n, 1), **kw)
        return (self.cholesky() @ e).squeeze(-1)

    def logdet(self) -> Tensor:
        """:math:`\\log\\det G` (``batch``)."""
        if self.kind == "diag":
            return self.parts[0].log().sum(-1)
        if self.kind == "lowrank":
            d = self.parts[1]
            cap = self._capacitance_cholesky()
            return d.log().sum(-1) + 2 * cap.diagonal(dim1=-2, dim2=-1).log().sum(-1)
        if self.kind == "kron":
            la, lb = self._kron_choleskys()
            na, nb = la.shape[-1], lb.shape[-1]
            lda = 2 * la.diagonal(dim1=-2, dim2=-1).log().sum(-1)
            ldb = 2 * lb.diagonal(dim1=-2, dim2=-1).log().sum(-1)
            return nb * lda + na * ldb
        return 2 * self.cholesky().diagonal(dim1=-2, dim2=-1).log().sum(-1)

    # -- structured pieces -------------------------------------------------------------------
    def _capacitance_cholesky(self) -> Tensor:
        """Cholesky factor of :math:`I + V^\\top D^{-1} V` (``k x k``, cached)."""

        def compute() -> Tensor:
            v, d = self.parts
            cap = v.mT @ (v / d.unsqueeze(-1))
            cap.diagonal(dim1=-2, dim2=-1).add_(1.0)
            return torch.linalg.cholesky(cap)

        return self._cached("cap", compute)

    def _woodbury_root(self) -> Tensor:
        """:math:`W = D^{-1} V L_{cap}^{-\\top}` (``n x k``): :math:`G^{-1} = D^{-1} - W W^\\top`
        (the Woodbury identity)."""
        v, d = self.parts
        cap = self._capacitance_cholesky()
        return torch.linalg.solve_triangular(cap, (v / d.unsqueeze(-1)).mT, upper=False).mT

    def _kron_choleskys(self) -> tuple[Tensor, Tensor]:
        return self._cached("kron", lambda: tuple(torch.linalg.cholesky(p) for p in self.parts))

    @staticmethod
    def _kron_apply(rhs: Tensor, a: Tensor, b: Tensor, *, inverse: bool) -> Tensor:
        """:math:`(A \\otimes B) X`, or with Cholesky factors and ``inverse`` its solve, for
        ``... x n x k`` ``rhs`` (row-major: row ``i * nb + j`` pairs ``A``'s ``i``, ``B``'s
        ``j``)."""
        na, nb, k = a.shape[-1], b.shape[-1], rhs.shape[-1]
        batch = rhs.shape[:-2]
        x = rhs.reshape(*batch, na, nb * k)
        x = torch.cholesky_solve(x, a) if inverse else a @ x
        x = x.reshape(*x.shape[:-2], na, nb, k)
        x = torch.cholesky_solve(x, b.unsqueeze(-3)) if inverse else b.unsqueeze(-3) @ x
        return x.reshape(*x.shape[:-3], na * nb, k)

    @staticmethod
    def _kron_triangular(rhs: Tensor, la: Tensor, lb: Tensor) -> Tensor:
        """:math:`(L_A \\otimes L_B)^{-1} X` for ``... x n x k`` ``rhs``."""
        na, nb, k = la.shape[-1], lb.shape[-1], rhs.shape[-1]
        x = rhs.reshape(*rhs.shape[:-2], na, nb * k)
        x = torch.linalg.solve_triangular(la, x, upper=False)  # the metric's batch may be larger
        x = x.reshape(*x.shape[:-2], na, nb, k)
        x = torch.linalg.solve_triangular(lb.unsqueeze(-3), x, upper=False)
        return x.reshape(*x.shape[:-3], na * nb, k)

    def __repr__(self) -> str:
        return f"Metric(kind={self.kind!r}, n={self.n}, batch_shape={tuple(self.batch_shape)})"


def as_metric(fisher, name: str = "fisher", *, like: Tensor | None = None) -> Metric:
    """Validate a dense or structured SPD metric and wrap it as a :class:`Metric`.

    Args:
        fisher: a ``batch x n x n`` tensor (or nested list), a :class:`Metric`, or a
            ``linear_operator`` operator (see the module docstring for the structured ones).
        name: the argument's name in error messages.
        like: a tensor whose dtype and device the metric takes.

    Raises:
        InputDataError: non-finite entries, a non-positive or singular (relative to its scale)
            matrix, a non-square shape, an asymmetric dense matrix.
    """
    dtype, device = (like.dtype, like.device) if like is not None else (None, None)
    if isinstance(fisher, Metric):
        return fisher.to(dtype=dtype, device=device)
    if not isinstance(fisher, LinearOperator):
        return _dense_metric(as_tensor(fisher, name, dtype=dtype, device=device), name)
    if fisher.dim() < 2 or fisher.shape[-1] != fisher.shape[-2] or fisher.shape[-1] == 0:
        raise InputDataError(
            f"Expected `{name}` to be a square operator `... x n x n` with n >= 1, got shape "
            f"{tuple(fisher.shape)}."
        )
    if isinstance(fisher, DiagLinearOperator):
        metric = Metric("diag", (_part(fisher.diagonal(dim1=-2, dim2=-1), name, dtype, device),))
    elif isinstance(fisher, LowRankRootAddedDiagLinearOperator):
        root = _part(fisher._linear_op.root.to_dense(), name, dtype, device)
        diag = _part(fisher._diag_tensor.diagonal(dim1=-2, dim2=-1), name, dtype, device)
        metric = Metric("lowrank", (root, diag))
    elif isinstance(fisher, KroneckerProductLinearOperator) and len(fisher.linear_ops) == 2:
        factors = tuple(_part(op.to_dense(), name, dtype, device) for op in fisher.linear_ops)
        metric = Metric("kron", factors)
    else:  # any other operator: dense once
        return _dense_metric(_part(fisher.to_dense(), name, dtype, device), name)
    metric = check_metric(metric, name)
    if dtype is None and device is None:
        metric._operator = fisher
    return metric


def check_metric(metric: Metric, name: str = "fisher") -> Metric:
    """Validate a metric's parts for its kind (again after a change of dtype: a matrix that is
    positive definite in float64 can be singular in float32). Returns the checked metric (a
    dense or Kronecker one symmetrised)."""
    if metric.kind == "dense":
        return _dense_metric(metric.parts[0], name)
    if metric.kind == "diag":
        _check_diagonal(metric.parts[0], name)
    elif metric.kind == "lowrank":
        _check_low_rank(*metric.parts, name)
    else:
        factors = tuple(
            check_spd(f, f"{name} (Kronecker factor {i})") for i, f in enumerate(metric.parts)
        )
        return Metric("kron", tuple(0.5 * (f + f.mT) for f in factors), metric._operator)
    return metric


def _dense_metric(dense: Tensor, name: str) -> Metric:
    """A checked dense metric, keeping the Cholesky factor the check computed."""
    chol = check_spd_factor(dense, name)
    metric = Metric("dense", (0.5 * (dense + dense.mT),), dense)
    if chol is not None:
        metric._cache["chol"] = chol
    return metric


def _part(tensor: Tensor, name: str, dtype, device) -> Tensor:
    tensor = as_tensor(tensor, name, dtype=dtype, device=device)
    return check_finite(tensor, name)


def _check_diagonal(diag: Tensor, name: str) -> None:
    if (diag <= 0).any():
        raise InputDataError(
            f"`{name}` must be symmetric positive definite, got a diagonal operator with a "
            f"smallest entry of {diag.min().item():.3g}."
        )
    ratio = diag.amin(-1) / diag.amax(-1)
    tol = rcond_tolerance(diag.dtype, diag.shape[-1])
    if (ratio <= tol).any():
        raise InputDataError(
            f"`{name}` must be symmetric positive definite, got a diagonal operator with a "
            f"reciprocal condition number of {ratio.min().item():.3g}, at or below {tol:.3g}: it "
            "is singular to working precision."
        )


def _check_low_rank(root: Tensor, diag: Tensor, name: str) -> None:
    r"""``V V^T + D`` is positive definite when ``D > 0``; its reciprocal condition number is at
    least :math:`\min D / (\max D + \|V\|_F^2)`, which must clear the singularity threshold."""
    if root.shape[-2] != diag.shape[-1]:
        raise InputDataError(
            f"Expected `{name}` as a low-rank root `n x k` plus an `n` diagonal, got "
            f"{tuple(root.shape)} and {tuple(diag.shape)}."
        )
    if (diag <= 0).any():
        raise InputDataError(
            f"`{name}` must be symmetric positive definite: the diagonal of a low-rank-plus-"
            f"diagonal operator must be positive (a damping > 0), got a minimum of "
            f"{diag.min().item():.3g}."
        )
    bound = diag.amin(-1) / (diag.amax(-1) + root.square().sum((-2, -1)))
    tol = rcond_tolerance(diag.dtype, diag.shape[-1])
    if (bound <= tol).any():
        raise InputDataError(
            f"`{name}` is too close to singular: its diagonal (damping) is {bound.min().item():.3g}"
            f" of its scale, at or below {tol:.3g}; increase the damping."
        )


#: trailing (non-batch) dimensions of each part of a metric
PART_DIMS = {"dense": (2,), "diag": (1,), "lowrank": (2, 1), "kron": (2, 2)}


def metric_at(metric: Metric, index: tuple) -> Metric:
    """The metric of one problem (broadcast batch dimensions index as 0)."""
    parts = []
    for part, trailing in zip(metric.parts, PART_DIMS[metric.kind], strict=True):
        batch = part.shape[: part.dim() - trailing]
        tail = index[len(index) - len(batch) :] if batch else ()
        parts.append(part[tuple(0 if b == 1 else i for b, i in zip(batch, tail, strict=True))])
    return Metric(metric.kind, tuple(parts))
