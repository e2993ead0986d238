"""The shared input handling of the BQ entry points (``bq.inputs``)."""

from __future__ import annotations

import warnings

import gpytorch
import torch

import bq
from bq.inputs import kernel_like

F64 = torch.float64
MEASURE = bq.measures.GaussianMeasure(torch.zeros(1, dtype=F64), 1.0)
X = torch.linspace(-2.0, 2.0, 6, dtype=F64).unsqueeze(-1)
Y = torch.sin(X[:, 0])


def converted_copy_warnings(record) -> list[warnings.WarningMessage]:
    return [w for w in record if "converted copy" in str(w.message)]


def test_a_float32_kernel_is_warned_about_once_per_kernel_object():
    first, second = gpytorch.kernels.RBFKernel(), gpytorch.kernels.RBFKernel()  # float32
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")  # every warning raised is recorded, none deduplicated
        bq.integrate(first, MEASURE, X, Y, noise=1e-4)
        bq.integrate(first, MEASURE, X, Y, noise=1e-4)
        assert len(converted_copy_warnings(record)) == 1
        bq.integrate(second, MEASURE, X, Y, noise=1e-4)  # another kernel: told again
        bq.integrate(second, MEASURE, X, Y, noise=1e-4)
    told = converted_copy_warnings(record)
    assert len(told) == 2
    assert all(w.category is UserWarning for w in told)
    message = str(told[0].message)
    assert "`kernel.double()`" in message and "once per kernel" in message
    assert "torch.float32" in message and "torch.float64" in message
    assert first.raw_lengthscale.dtype == torch.float32  # the user's kernel is left alone


def test_a_kernel_in_the_datas_dtype_is_used_as_it_is_without_a_warning():
    kernel = gpytorch.kernels.RBFKernel().double()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert kernel_like(kernel, X) is kernel
        bq.integrate(kernel, MEASURE, X, Y, noise=1e-4)


def test_no_warning_without_gradients_and_the_copy_is_in_the_datas_dtype():
    kernel = gpytorch.kernels.RBFKernel().requires_grad_(False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        copy = kernel_like(kernel, X)
        with torch.no_grad():
            kernel_like(gpytorch.kernels.RBFKernel(), X)
        kernel_like(gpytorch.kernels.RBFKernel(), X, warn=False)
    assert copy is not kernel and copy.raw_lengthscale.dtype == F64
    assert kernel.raw_lengthscale.dtype == torch.float32
