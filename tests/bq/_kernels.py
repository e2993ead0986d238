"""Kernels with exact float64 hyperparameters, shared by the embedding tests."""

from __future__ import annotations

import gpytorch
import numpy as np
import torch

F64 = torch.float64


def rbf(lengthscale, outputscale=None, **kwargs):
    """An RBF kernel (ARD when ``lengthscale`` has several entries), scaled when ``outputscale``
    is given, with its hyperparameters set as float64 tensors (GPyTorch's setters take a Python
    float through float32) and frozen."""
    ell = torch.tensor(np.asarray(lengthscale, float), dtype=F64).reshape(-1)
    base = gpytorch.kernels.RBFKernel(ard_num_dims=ell.numel(), **kwargs).double()
    base.lengthscale = ell
    if outputscale is None:
        return base.requires_grad_(False)
    kernel = gpytorch.kernels.ScaleKernel(base).double()
    kernel.outputscale = torch.as_tensor(outputscale, dtype=F64)
    return kernel.requires_grad_(False)
