"""GPyTorch's own kernel test suite, run over every kernel of :mod:`bq.kernels`.

Each class says how to build its kernel; ``BaseKernelTestCase`` supplies the generic checks
(batches against loops, the diagonal against the full matrix, ``active_dims``, batch indexing,
pickling, dtype and device), and :class:`KernelChecks` adds what those leave out (an unpickled or
moved kernel computes the same matrix). They run with float64 as the default dtype, the
package's own.

A Fisher kernel's width is that of its metric (the number of policy parameters) and a Nystrom
kernel's that of its inducing points, so for these the two ``active_dims`` checks, which call the
same kernel factory on data of two and of four or six columns, are restated with a kernel of the
right width (:class:`FixedWidthActiveDims`); every other check runs as GPyTorch wrote it.
"""

from __future__ import annotations

import pickle
import unittest

import gpytorch
import torch
from gpytorch.test.base_kernel_test_case import BaseKernelTestCase
from linear_operator.operators import (
    DenseLinearOperator,
    DiagLinearOperator,
    KroneckerProductLinearOperator,
    LowRankRootAddedDiagLinearOperator,
    LowRankRootLinearOperator,
)

from bq.exceptions import InputDataError
from bq.kernels import BayesHermiteKernel, FisherKernel, NystromKernel, QuadraticFisherKernel

#: the number of inducing points of the Nystrom kernels
NUM_INDUCING = 5

#: batch indices of a ``3 x 2`` kernel, and the same indices of ``3 x 2 x M x D`` data
BATCH_INDICES = (
    ((2, 1), (2, 1)),
    ((slice(1, None), 0), (slice(1, None), 0)),
    ((Ellipsis, 1), (slice(None), 1)),
)


def seeded(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def batch_of(kwargs: dict) -> torch.Size:
    return torch.Size(kwargs.get("batch_shape") or ())


def dense_metric(width: int, batch_shape: tuple[int, ...] = ()) -> torch.Tensor:
    """A seeded SPD ``batch x n x n`` matrix (the same for the same arguments)."""
    a = torch.randn(*batch_shape, width, width, generator=seeded(width))
    return a @ a.mT / width + torch.eye(width)


def low_rank_metric(width: int, batch_shape: torch.Size) -> LowRankRootAddedDiagLinearOperator:
    """A seeded ``V V^T + D`` metric with a rank-one ``V``: two buffers of different shapes."""
    gen = seeded(width)
    root = torch.randn(*batch_shape, width, 1, generator=gen)
    diag = 0.5 + torch.rand(*batch_shape, width, generator=gen)
    return LowRankRootAddedDiagLinearOperator(
        LowRankRootLinearOperator(root), DiagLinearOperator(diag)
    )


def diag_metric(width: int, batch_shape: torch.Size) -> DiagLinearOperator:
    """A seeded diagonal metric: one scale per score dimension, the Fisher kernels' ARD."""
    return DiagLinearOperator(0.5 + torch.rand(*batch_shape, width, generator=seeded(width)))


def dense(kernel, x: torch.Tensor) -> torch.Tensor:
    return kernel(x).evaluate_kernel().to_dense()


class KernelChecks(BaseKernelTestCase):
    """Seeds every check and runs it with float64 as the default dtype (restored afterwards);
    adds checks of pickling and of moves that compare kernel matrices."""

    seed = 0

    def setUp(self) -> None:
        self.saved_dtype = torch.get_default_dtype()
        torch.set_default_dtype(torch.float64)
        super().setUp()

    def tearDown(self) -> None:
        super().tearDown()
        torch.set_default_dtype(self.saved_dtype)

    def test_unpickled_kernel_computes_the_same_matrix(self) -> None:
        for batch_shape in (torch.Size([]), torch.Size([3, 2])):
            kernel = self.create_kernel_no_ard(batch_shape=batch_shape)
            x = self.create_data_double_batch()
            again = pickle.loads(pickle.dumps(kernel))
            self.assertAllClose(dense(again, x), dense(kernel, x), rtol=1e-12, atol=1e-12)
            self.assertEqual(again.batch_shape, kernel.batch_shape)

    def test_moved_kernel_computes_in_its_dtype(self) -> None:
        kernel = self.create_kernel_no_ard()
        x = self.create_data_single_batch()
        want = dense(kernel, x)
        kernel.float()
        self.assertEqual(kernel.dtype, torch.float32)
        got = dense(kernel, x.float())
        self.assertEqual(got.dtype, torch.float32)
        self.assertAllClose(got.double(), want, rtol=1e-4, atol=1e-5)
        kernel.to(dtype=torch.float64)
        self.assertEqual(kernel.dtype, torch.float64)
        self.assertAllClose(dense(kernel, x), want, rtol=1e-6, atol=1e-6)


class FixedWidthActiveDims(KernelChecks):
    """The two ``active_dims`` checks for a kernel whose input width is fixed at construction.

    GPyTorch's versions evaluate ``create_kernel_no_ard()`` on the selected four (six) columns,
    while the other checks evaluate it on two-column data: no fixed-width kernel fits both.
    Here the factory takes ``width``, and the kernel on the selected columns of the ten-column
    data must equal the same kernel (same seeded construction) on those columns given alone.
    """

    def check_active_dims(self, active_dims: list[int]) -> None:
        x = self.create_data_no_batch()
        width = len(active_dims)
        kernel = self.create_kernel_no_ard(width=width, active_dims=active_dims)
        kernel_basic = self.create_kernel_no_ard(width=width)
        covar_mat_actual = dense(kernel_basic, x[:, active_dims])
        self.assertAllClose(dense(kernel, x), covar_mat_actual, rtol=1e-3, atol=1e-5)
        diag = kernel(x, diag=True)
        self.assertAllClose(diag, covar_mat_actual.diagonal(dim1=-2, dim2=-1), rtol=1e-3)
        with self.assertRaisesRegex(InputDataError, f"`... x M x {width}`"):
            dense(kernel_basic, x)  # all ten columns: the width is checked

    def test_active_dims_list(self) -> None:
        """``active_dims=[0, 2, 4, 6]`` on a kernel of width four (see the class docstring)."""
        self.check_active_dims([0, 2, 4, 6])

    def test_active_dims_range(self) -> None:
        """``active_dims=range(3, 9)`` on a kernel of width six (see the class docstring)."""
        self.check_active_dims(list(range(3, 9)))


class TestBayesHermiteKernel(KernelChecks, unittest.TestCase):
    def create_kernel_no_ard(self, **kwargs):
        return BayesHermiteKernel(**kwargs)

    def create_kernel_ard(self, num_dims, **kwargs):
        return BayesHermiteKernel(dim=num_dims, **kwargs)


class TestFisherKernel(FixedWidthActiveDims, unittest.TestCase):
    """A dense metric and a bias (ARD: a diagonal metric); two scores wide by default."""

    def create_kernel_no_ard(self, width: int = 2, **kwargs):
        return FisherKernel(dense_metric(width, batch_of(kwargs)), bias=0.5, **kwargs)

    def create_kernel_ard(self, num_dims, **kwargs):
        return FisherKernel(diag_metric(num_dims, batch_of(kwargs)), **kwargs)

    def test_getitem_of_a_metric_part_shared_by_the_batch(self) -> None:
        """A Kronecker metric whose second factor broadcasts over the batch of the first."""
        first = dense_metric(1, torch.Size([3, 2])) * torch.arange(1.0, 7.0).reshape(3, 2, 1, 1)
        metric = KroneckerProductLinearOperator(
            DenseLinearOperator(first), DenseLinearOperator(dense_metric(2))
        )
        kernel = FisherKernel(metric)
        x = self.create_data_double_batch()
        self.assertEqual(kernel.batch_shape, torch.Size([3, 2]))
        for index, rows in BATCH_INDICES:
            with self.subTest(index=index):
                want = dense(kernel, x)[rows]
                self.assertAllClose(dense(kernel[index], x[rows]), want, rtol=1e-10)

    def test_a_metric_singular_in_float32_is_refused_there(self) -> None:
        kernel = FisherKernel(DiagLinearOperator(torch.tensor([1.0, 1e-9])))
        x = self.create_data_single_batch()
        self.assertEqual(dense(kernel, x).dtype, torch.float64)  # fine in float64
        kernel.float()
        with self.assertRaisesRegex(InputDataError, "singular"):
            dense(kernel, x.float())


class TestQuadraticFisherKernel(FixedWidthActiveDims, unittest.TestCase):
    """A low-rank-plus-diagonal metric (ARD: a diagonal metric); two scores wide by default."""

    def create_kernel_no_ard(self, width: int = 2, **kwargs):
        return QuadraticFisherKernel(low_rank_metric(width, batch_of(kwargs)), **kwargs)

    def create_kernel_ard(self, num_dims, **kwargs):
        return QuadraticFisherKernel(diag_metric(num_dims, batch_of(kwargs)), **kwargs)


class TestNystromKernel(FixedWidthActiveDims, unittest.TestCase):
    """The Nystrom kernel of a batch of RBF kernels on inducing points they share (ARD: each
    kernel of the batch has its own inducing points)."""

    def create_kernel_no_ard(self, width: int = 2, **kwargs):
        base = gpytorch.kernels.RBFKernel(batch_shape=batch_of(kwargs))
        points = torch.randn(NUM_INDUCING, width, generator=seeded(width))
        return NystromKernel(base, points, **kwargs)

    def create_kernel_ard(self, num_dims, **kwargs):
        batch_shape = batch_of(kwargs)
        base = gpytorch.kernels.RBFKernel(ard_num_dims=num_dims, batch_shape=batch_shape)
        points = torch.randn(*batch_shape, NUM_INDUCING, num_dims, generator=seeded(num_dims))
        return NystromKernel(base, points, **kwargs)

    def test_getitem_of_batched_inducing_points(self) -> None:
        """Inducing points batched with the base kernel, alone, or over part of its batch."""
        x = self.create_data_double_batch()
        layouts = {"both": ((3, 2), (3, 2)), "points": ((), (3, 2)), "part": ((2,), (3, 1))}
        for name, (base_batch, points_batch) in layouts.items():
            base = gpytorch.kernels.RBFKernel(batch_shape=torch.Size(base_batch))
            points = torch.randn(*points_batch, NUM_INDUCING, 2, generator=seeded(0))
            kernel = NystromKernel(base, points)
            self.assertEqual(kernel.batch_shape, torch.Size([3, 2]))
            for index, rows in BATCH_INDICES:
                with self.subTest(layout=name, index=index):
                    new = kernel[index]
                    self.assertAllClose(dense(new, x[rows]), dense(kernel, x)[rows], rtol=1e-8)
                    self.assertEqual(new.inducing_points.shape[:-2], new.batch_shape)

    def test_a_fisher_base_kernel_gives_the_dtype_and_device(self) -> None:
        kernel = NystromKernel(
            FisherKernel(dense_metric(2)), torch.randn(2, 2, generator=seeded(1))
        )
        self.assertEqual(kernel.dtype, torch.float64)
        self.assertEqual(kernel.device, torch.device("cpu"))
        kernel.float()
        self.assertEqual(kernel.dtype, torch.float32)
        self.assertEqual(kernel.base_kernel.metric.dtype, torch.float32)
