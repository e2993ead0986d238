"""Online sparsification (Engel's approximate linear dependence) and inducing points.

A point :math:`x_t` is *approximately linearly dependent* (ALD) on a dictionary
:math:`D = \\{z_1, \\dots, z_m\\}` when its feature :math:`\\phi(x_t)` is nearly in the span of the
dictionary's features. The squared distance to that span is the ALD residual

.. math::
    \\delta_t = k(x_t, x_t) - k_t^\\top K_D^{-1} k_t, \\qquad k_t = k(D, x_t),

(Engel, Mannor & Meir 2004; the seed paper's Algorithm 1 and journal Section 5.2 use it to keep a
dictionary of path scores). :func:`ald_dictionary` runs the test once over a sample, in order,
and :func:`inducing_points` chooses the inducing points of a :class:`~bq.kernels.NystromKernel`.
"""

from __future__ import annotations

import math

import torch
from gpytorch.kernels import Kernel
from linear_operator import to_dense
from torch import Tensor

from bq.exceptions import InputDataError, NumericalError
from bq.inputs import check_kernel, kernel_like
from bq.validation import (
    as_tensor,
    check_finite,
    check_generator,
    check_int,
    check_real,
)

__all__ = ["ald_dictionary", "check_threshold", "inducing_points"]

#: candidates whose kernel columns are evaluated together (lazily: ``k(block, D)`` only)
BLOCK_SIZE = 2048

#: the methods of :func:`inducing_points`
METHODS = ("kmeans", "random", "ald")


def ald_dictionary(
    kernel: Kernel, x: Tensor, threshold: float, *, max_size: int | None = None
) -> Tensor:
    r"""The indices of ``x`` that online ALD sparsification keeps, in ascending order.

    The points are visited in order. Point :math:`t` joins the dictionary :math:`D` when its ALD
    residual, relative to its own prior variance, exceeds the threshold :math:`\nu`:

    .. math::
        \delta_t = k(x_t, x_t) - k_t^\top K_D^{-1} k_t > \max(\nu, \epsilon) \, k(x_t, x_t).

    The ratio :math:`\delta_t / k(x_t, x_t)` is the squared sine of the angle between
    :math:`\phi(x_t)` and the span of the dictionary's features: it does not depend on the
    kernel's scale (an output scale, the units of the scores), so ``threshold=1e-6`` means
    "numerically independent" for any kernel, and ``threshold=0.01`` keeps the points whose
    features stick out of the dictionary's span by more than a 1 % share of their squared norm.
    For a stationary kernel of output scale :math:`s^2` it is Engel's absolute threshold
    :math:`\nu s^2`. :math:`\epsilon` is the round-off floor, the square root of the machine
    epsilon of ``x``'s dtype (``1.5e-8`` in float64, ``3.5e-4`` in float32): the residuals are
    differences of nearly equal numbers, so pivots below it would make :math:`K_D` singular to
    working precision and the later residuals meaningless. ``threshold=0`` therefore keeps every
    point that is independent to working precision.

    The Cholesky factor of :math:`K_D` grows by one row per kept point (a triangular solve for the
    new column, :math:`\sqrt{\delta_t}` on the diagonal), never refactorised; the kernel is
    evaluated only as the columns :math:`k(x_t, D)` (in blocks of candidates) and the diagonal
    :math:`k(x_t, x_t)`, never as the ``M x M`` Gram. Cost :math:`O(M m^2)` time and
    :math:`O(m^2 + m B)` memory for ``m`` kept points and blocks of ``B`` candidates.

    The threshold is below 1, so a dictionary is never empty: the first point enters it (its
    residual is its whole prior variance). Points with :math:`k(x_t, x_t) = 0` (a zero feature
    vector, e.g. a zero score under a Fisher kernel) are the one exception: they add nothing to
    any span and are never kept, so the first point of positive prior variance enters instead,
    and only a sample of such points alone gives an empty dictionary.

    Args:
        kernel: a GPyTorch kernel without batch dimensions (evaluated in ``x``'s dtype).
        x: ``M x D`` points (``M`` when ``D = 1``), finite. Batched samples are not supported:
            dictionaries of different problems differ in size, so call once per problem.
        threshold: :math:`\nu` in ``[0, 1)``, relative to :math:`k(x_t, x_t)` (see above; at 1
            or more no residual could exceed it).
        max_size: stop once the dictionary holds this many points (``None``: no limit).

    Returns:
        A ``torch.long`` tensor of the kept indices, ascending, on ``x``'s device.

    Raises:
        InputDataError: for a bad argument (before any kernel evaluation).
        NumericalError: if the kernel gives a negative prior variance :math:`k(x, x)`.

    Example:
        >>> import torch, bq
        >>> kernel = bq.kernels.FisherKernel(torch.eye(2, dtype=torch.float64))
        >>> u = torch.tensor([[1.0, 0.0], [2.0, 0.0], [0.0, 1.0], [1.0, 1.0]], dtype=torch.float64)
        >>> bq.ald_dictionary(kernel, u, 1e-6)  # rank 2: the 1st and 3rd points span the rest
        tensor([0, 2])
    """
    check_kernel(kernel, "kernel")
    x = _checked_points(x, "x")
    threshold = check_threshold(threshold)
    if max_size is not None:
        max_size = check_int(max_size, "max_size", minimum=1)
    if kernel.batch_shape != torch.Size():
        raise InputDataError(
            f"Expected `kernel` without batch dimensions (one dictionary per problem), got batch "
            f"shape {tuple(kernel.batch_shape)}."
        )
    with torch.no_grad():
        return _ald(kernel_like(kernel, x, warn=False), x, threshold, max_size)


def check_threshold(threshold, name: str = "threshold") -> float:
    """An ALD threshold in ``[0, 1)``, relative to each point's prior variance (``name`` is the
    argument named in the error)."""
    threshold = check_real(threshold, name, minimum=0.0)
    if threshold >= 1.0:
        raise InputDataError(
            f"Expected `{name}` in [0, 1) (an ALD threshold relative to each point's prior "
            f"variance: 1 or more keeps nothing), got {threshold!r}."
        )
    return threshold


def _ald(kernel: Kernel, x: Tensor, threshold: float, max_size: int | None) -> Tensor:
    num, dtype = x.shape[0], x.dtype
    limit = num if max_size is None else min(max_size, num)
    prior = to_dense(kernel(x, diag=True)).reshape(-1)
    if prior.shape != (num,):
        raise InputDataError(
            f"Expected `kernel` to give one prior variance per point ({num}), got shape "
            f"{tuple(prior.shape)}; use a kernel without batch dimensions."
        )
    if bool((prior < 0).any()):
        raise NumericalError(
            f"The kernel gives a negative prior variance k(x, x) = {prior.min().item():.3g}: it is "
            "not positive semi-definite."
        )
    floor = max(threshold, math.sqrt(torch.finfo(dtype).eps))
    chol = x.new_zeros(min(limit, 64), min(limit, 64))  # the factor of K_D, grown by doubling
    kept: list[int] = []
    for start in range(0, num, BLOCK_SIZE):
        if len(kept) >= limit:
            break
        stop = min(start + BLOCK_SIZE, num)
        block, diag = x[start:stop], prior[start:stop]
        size = len(kept)
        # rows: L^-1 k(D, block) for the current dictionary, grown by one row per kept point
        rows = x.new_empty(min(limit, size + stop - start), stop - start)
        resid = diag.clone()
        if size:
            cross = to_dense(kernel(x[kept], block))  # m x B
            rows[:size] = torch.linalg.solve_triangular(chol[:size, :size], cross, upper=False)
            resid -= rows[:size].square().sum(0)
        pos = 0
        while pos < stop - start and len(kept) < limit:
            size = len(kept)
            candidates = (resid[pos:] > floor * diag[pos:]).nonzero()
            if candidates.numel() == 0:
                break
            pos += int(candidates[0, 0])
            delta = resid[pos]
            if size == chol.shape[0]:  # room for the new row: double the buffer
                bigger = x.new_zeros(min(limit, 2 * size), min(limit, 2 * size))
                bigger[:size, :size] = chol[:size, :size]
                chol = bigger
            root = delta.sqrt()
            chol[size, :size] = rows[:size, pos]
            chol[size, size] = root
            # the new dictionary point's row of L^-1 k(D, block), and the residuals it removes
            column = to_dense(kernel(x[start + pos : start + pos + 1], block[pos:])).reshape(-1)
            # a 1 x m by m x B product over whole rows (contiguous; faster than a gemv on a
            # sliced view, which BLAS threads poorly at this size)
            known = (chol[size : size + 1, :size] @ rows[:size])[0, pos:]
            rows[size, pos:] = (column - known) / root
            resid[pos:] -= rows[size, pos:].square()
            kept.append(start + pos)
            pos += 1
    return torch.tensor(kept, dtype=torch.long, device=x.device)


def inducing_points(
    kernel: Kernel | None,
    x: Tensor,
    num: int,
    *,
    method: str = "kmeans",
    threshold: float | None = None,
    iterations: int = 25,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Choose ``num`` inducing points for a :class:`~bq.kernels.NystromKernel` from a sample.

    Methods:

    * ``"kmeans"``: the centres of ``iterations`` plain Lloyd iterations (Euclidean, in ``x``'s
      coordinates), started from ``num`` distinct points of ``x`` drawn with ``generator``; a
      cluster that empties keeps its centre. Centres need not be points of ``x``.
    * ``"random"``: ``num`` distinct points of ``x``, drawn with ``generator``.
    * ``"ald"``: points of ``x`` kept by :func:`ald_dictionary` (in the order of ``x``). With a
      ``threshold``, the first ``num`` points kept at that threshold (fewer if the sample needs
      fewer). Without one, the threshold is searched (bisection on its logarithm between
      ``1e-12`` and ``1``) for the largest dictionary of at most ``num`` points; when even the
      thresholds nearest 1 keep more (points that are all nearly independent under the kernel),
      the first ``num`` points kept at the largest threshold tried. The only method that uses
      ``kernel``.

    Args:
        kernel: the base kernel (for ``"ald"``; may be ``None`` for the other methods).
        x: ``M x D`` sample (``M`` when ``D = 1``), finite.
        num: how many points, ``1 <= num <= M``.
        method: ``"kmeans"``, ``"random"`` or ``"ald"``.
        threshold: the ALD threshold (``"ald"`` only), in ``[0, 1)``.
        iterations: Lloyd iterations (``"kmeans"`` only), ``>= 0``.
        generator: random generator for ``"kmeans"`` and ``"random"`` (``None``: torch's global
            one).

    Returns:
        A ``num' x D`` tensor of inducing points in ``x``'s dtype, ``num' = num`` except for
        ``"ald"``, which may give fewer.

    Example:
        >>> import torch, gpytorch, bq
        >>> x = torch.randn(500, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        >>> z = bq.inducing_points(None, x, 20, generator=torch.Generator().manual_seed(1))
        >>> z.shape
        torch.Size([20, 2])
    """
    if not isinstance(method, str) or method not in METHODS:
        raise InputDataError(f"Expected `method` to be one of {METHODS}, got {method!r}.")
    if method == "ald" or kernel is not None:
        check_kernel(kernel, "kernel")
    x = _checked_points(x, "x")
    num = check_int(num, "num", minimum=1)
    if num > x.shape[0]:
        raise InputDataError(
            f"Expected `num` <= the number of points in `x` ({x.shape[0]}), got {num}."
        )
    if threshold is not None:
        if method != "ald":
            raise InputDataError(
                f"`threshold` is only used by method 'ald', got threshold={threshold!r} with "
                f"method {method!r}."
            )
        threshold = check_threshold(threshold)
    iterations = check_int(iterations, "iterations", minimum=0)
    check_generator(generator)
    if method == "ald":
        return x[_ald_points(kernel, x, num, threshold)]
    first = torch.randperm(x.shape[0], generator=generator, device="cpu")[:num].to(x.device)
    if method == "random":
        return x[first.sort().values]
    return _kmeans(x, x[first].clone(), iterations)


def _ald_points(kernel: Kernel, x: Tensor, num: int, threshold: float | None) -> Tensor:
    if threshold is not None:
        return ald_dictionary(kernel, x, threshold, max_size=num)
    low, high = math.log(1e-12), 0.0  # log thresholds; smaller thresholds keep more points
    best = x.new_empty(0, dtype=torch.long)  # what threshold 1 would keep
    for _ in range(20):
        mid = 0.5 * (low + high)
        kept = ald_dictionary(kernel, x, math.exp(mid), max_size=num + 1)
        if kept.numel() > num:
            low = mid
        else:
            high = mid
            if kept.numel() > best.numel():
                best = kept
            if kept.numel() == num:
                break
    if best.numel() == 0:  # every threshold tried kept more than `num`: the first `num` of them
        best = ald_dictionary(kernel, x, math.exp(low), max_size=num)
    return best


def _kmeans(x: Tensor, centres: Tensor, iterations: int) -> Tensor:
    """Lloyd iterations from ``centres`` (``k x D``)."""
    with torch.no_grad():
        data = x.detach()
        sq = data.square().sum(-1, keepdim=True)
        for _ in range(iterations):
            dist = sq - 2 * data @ centres.mT + centres.square().sum(-1)  # M x k
            label = dist.argmin(-1)
            sums = torch.zeros_like(centres).index_add_(0, label, data)
            counts = torch.bincount(label, minlength=centres.shape[0]).to(data.dtype)
            moved = torch.where(
                counts.unsqueeze(-1) > 0, sums / counts.clamp_min(1).unsqueeze(-1), centres
            )
            if torch.equal(moved, centres):
                break
            centres = moved
    return centres


def _checked_points(x, name: str) -> Tensor:
    """``x`` as a finite ``M x D`` floating tensor with ``M >= 1`` (``M`` becomes ``M x 1``)."""
    x = check_finite(as_tensor(x, name), name)
    if x.dim() == 1:
        x = x.unsqueeze(-1)
    if x.dim() != 2:
        raise InputDataError(
            f"Expected `{name}` of shape `M x D` (one sample; batched samples give dictionaries "
            f"of different sizes, so loop over them), got shape {tuple(x.shape)}."
        )
    if x.shape[0] == 0:
        raise InputDataError(f"`{name}` is an empty sample (M = 0); give at least one point.")
    return x
