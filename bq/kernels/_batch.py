"""Batch indexing, batch expansion and the dtype and device of kernels that hold tensors in buffers.

GPyTorch's ``Kernel.__getitem__`` and ``Kernel.expand_batch`` treat every parameter and buffer
as ``batch_shape x ...``; a kernel whose buffers broadcast over the batch (inducing points shared
by a batch of base kernels, the parts of a metric) uses these helpers instead: each buffer is
named with its number of trailing (non-batch) dimensions and is expanded to the kernel's batch
shape before being indexed. Expanding a kernel's batch needs no change of its buffers: they
broadcast.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable, Mapping

import torch
from gpytorch.kernels import Kernel
from torch import Tensor


def batch_index(index, batch_shape: torch.Size) -> tuple:
    """The index of ``kernel[index]`` as a tuple, an ``...`` in it written out as the slices of
    the batch dimensions it stands for (so that it never reaches the trailing dimensions)."""
    index = index if isinstance(index, tuple) else (index,)
    at = [k for k, i in enumerate(index) if i is Ellipsis]
    if not at:
        return index
    used = sum(1 for i in index if i is not None and i is not Ellipsis)
    fill = (slice(None),) * max(len(batch_shape) - used, 0)
    return (*index[: at[0]], *fill, *index[at[0] + 1 :])


def batch_sizes(sizes: tuple) -> torch.Size:
    """The batch shape of ``kernel.expand_batch(*sizes)``: sizes, or one sequence of them."""
    if len(sizes) == 1 and not isinstance(sizes[0], int):
        return torch.Size(sizes[0])
    if all(isinstance(size, int) for size in sizes):
        return torch.Size(sizes)
    raise RuntimeError(f"Invalid arguments {sizes} to expand_batch.")


def expand_tensor(tensor: Tensor, batch_shape: torch.Size, trailing: int) -> Tensor:
    """``b x event`` as a ``batch_shape x event`` view (``b`` broadcasts to ``batch_shape``)."""
    event = tensor.shape[tensor.dim() - trailing :]
    return tensor.expand(*batch_shape, *event)


def index_tensor(tensor: Tensor, batch_shape: torch.Size, index: tuple, trailing: int) -> Tensor:
    """The batch ``index`` (from :func:`batch_index`) of ``tensor`` expanded to ``batch_shape``;
    its ``trailing`` last dimensions are kept whole."""
    full = expand_tensor(tensor, batch_shape, trailing)
    return full[(*index, Ellipsis, *(slice(None),) * trailing)]


def index_buffers(
    kernel: Kernel, trailing: Mapping[str, int], batch_shape: torch.Size, index: tuple
) -> torch.Size:
    """Replace the named buffers of ``kernel`` (batch ``batch_shape``) by their batch ``index``
    (see :func:`index_tensor` for ``trailing``); returns the batch shape they then have."""
    new_shape = batch_shape
    for name, dims in trailing.items():
        indexed = index_tensor(getattr(kernel, name), batch_shape, index, dims)
        setattr(kernel, name, indexed)
        new_shape = indexed.shape[: indexed.dim() - dims]
    return new_shape


def expanded(kernel: Kernel, sizes: tuple) -> Kernel:
    """``kernel.expand_batch(*sizes)`` for a kernel whose tensors broadcast to any larger batch:
    itself when the shape is its own, else a copy with the larger ``batch_shape`` only."""
    batch_shape = batch_sizes(sizes)
    if batch_shape == kernel.batch_shape:
        return kernel
    check_expansion(kernel.batch_shape, batch_shape)
    new = copy.deepcopy(kernel)
    new.batch_shape = batch_shape
    return new


def check_expansion(old: torch.Size, new: torch.Size) -> None:
    """``old`` must broadcast to ``new`` (GPyTorch's error otherwise)."""
    try:
        fits = torch.broadcast_shapes(old, new) == new
    except RuntimeError:
        fits = False
    if not fits:
        raise RuntimeError(f"Cannot expand a kernel with batch shape {old} to new shape {new}")


def common_dtype(tensors: Iterable[Tensor]) -> torch.dtype | None:
    """The one dtype of ``tensors`` (``None`` for none); GPyTorch's error for several."""
    dtypes = {t.dtype for t in tensors}
    if len(dtypes) > 1:
        raise RuntimeError(f"The kernel's parameters have multiple dtypes: {dtypes}.")
    return dtypes.pop() if dtypes else None


def common_device(tensors: Iterable[Tensor]) -> torch.device | None:
    """The one device of ``tensors`` (``None`` for none); GPyTorch's error for several."""
    devices = {t.device for t in tensors}
    if len(devices) > 1:
        raise RuntimeError(f"The kernel's parameters are on multiple devices: {devices}.")
    return devices.pop() if devices else None
