"""The embedding contract, run over every registered (kernel, measure) pair.

In the manner of GPyTorch's ``KernelTestCase``: :class:`EmbeddingContract` holds the generic
checks, and a concrete class only says how to build its kernel, its measure and its points. One
concrete class is made for every example of every embedding registered by the package
(``Embedding.examples()``, which ``test_every_registered_embedding_has_examples`` demands), so a
new pair joins the suite by registering itself with examples.
"""

from __future__ import annotations

import copy
import dataclasses

import gpytorch
import pytest
import torch
from gpytorch.kernels import Kernel
from linear_operator import to_dense

import bq
from bq._metric import Metric
from bq.embeddings import initial_variance, kernel_mean, registered_embeddings
from bq.embeddings.registry import resolve_pair
from bq.exceptions import UnsupportedError
from bq.measures import (
    EmpiricalMeasure,
    GaussianMeasure,
    Measure,
    MixtureMeasure,
    ProductMeasure,
    UniformMeasure,
)

F64 = torch.float64


# --- generic builders ----------------------------------------------------------------------------
def perturbed_kernel(kernel: Kernel, step: float) -> Kernel:
    """A copy with every raw hyperparameter shifted by ``step`` and floating buffers (metrics)
    scaled by ``1 + step``: a different, valid kernel of the same structure."""
    out = copy.deepcopy(kernel)
    with torch.no_grad():
        for p in out.parameters():
            p.add_(step)
        for name, b in out.named_buffers():
            if b.is_floating_point() and not name.endswith("active_dims"):
                b.mul_(1 + step)
    return out


def stacked_kernel(kernels: list[Kernel]) -> Kernel:
    """One kernel of batch shape ``(B,)`` whose batch members are ``kernels`` (same structure)."""
    out = copy.deepcopy(kernels[0])
    states = [dict(k.named_parameters()) | dict(k.named_buffers()) for k in kernels]
    for name, param in list(out.named_parameters()) + list(out.named_buffers()):
        if name.endswith("active_dims"):
            continue
        param.data = torch.stack([s[name].data for s in states])
    for module in out.modules():
        if isinstance(module, Kernel):
            module.batch_shape = torch.Size([len(kernels)]) + module.batch_shape
    return out


def measure_tensors(measure: Measure) -> dict[str, torch.Tensor]:
    """The measure's floating tensors by name; a metric's parts are ``"<name>.<i>"``, and the
    tensors of the measures it is built from (a mixture's components, a product's factors)
    ``"<name>.<i>.<their name>"``."""
    out = {}
    for key, value in vars(measure).items():
        if _is_float_tensor(value):
            out[key] = value
        elif isinstance(value, Metric):
            out |= {f"{key}.{i}": part for i, part in enumerate(value.parts)}
        elif _is_measures(value):
            for i, part in enumerate(value):
                out |= {f"{key}.{i}.{k}": t for k, t in measure_tensors(part).items()}
    return out


def with_tensors(measure: Measure, tensors: dict[str, torch.Tensor]) -> Measure:
    """The measure with the named tensors of :func:`measure_tensors` replaced."""
    changes = {k: v for k, v in tensors.items() if "." not in k}
    for key, value in vars(measure).items():
        if isinstance(value, Metric):
            parts = tuple(tensors.get(f"{key}.{i}", p) for i, p in enumerate(value.parts))
            changes[key] = Metric(value.kind, parts)
        elif _is_measures(value):
            changes[key] = tuple(
                with_tensors(part, _nested(tensors, f"{key}.{i}.")) for i, part in enumerate(value)
            )
    return measure._replace(**changes)


def _is_measures(value) -> bool:
    return isinstance(value, tuple) and bool(value) and all(isinstance(v, Measure) for v in value)


def _nested(tensors: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}


def scaled_measure(measure: Measure, factor: float) -> Measure:
    """The measure with every floating tensor (and metric part) times ``factor`` > 0 (a valid
    measure of the same type: covariances stay SPD, boxes stay ordered)."""
    return with_tensors(measure, {k: v * factor for k, v in measure_tensors(measure).items()})


def stacked_measure(measures: list[Measure]) -> Measure:
    """One measure of batch shape ``(B,)`` from ``measures`` of the same type and shapes."""
    fields = [measure_tensors(m) for m in measures]
    return with_tensors(measures[0], {k: torch.stack([f[k] for f in fields]) for k in fields[0]})


def extended_measure(measure: Measure) -> tuple[Measure, float] | None:
    """A measure on ``R^(D+1)`` whose coordinates ``1..D`` carry ``measure``, and the ratio of the
    masses (the push-forward factor); ``None`` for a measure without marginals."""
    if isinstance(measure, GaussianMeasure):
        mean = torch.cat([torch.tensor([0.3], dtype=measure.dtype), measure.mean], -1)
        if measure.is_diagonal:
            cov = torch.cat([torch.tensor([0.7], dtype=measure.dtype), measure.covariance], -1)
        else:
            cov = torch.block_diag(torch.tensor([[0.7]], dtype=measure.dtype), measure.covariance)
        return measure._replace(mean=mean, covariance=cov), 1.0
    if isinstance(measure, UniformMeasure):
        lower = torch.cat([torch.tensor([-0.5], dtype=measure.dtype), measure.lower], -1)
        upper = torch.cat([torch.tensor([1.5], dtype=measure.dtype), measure.upper], -1)
        return measure._replace(lower=lower, upper=upper), 1.0 if measure.normalized else 2.0
    if isinstance(measure, EmpiricalMeasure | MixtureMeasure | ProductMeasure):
        # a measure built from others: Lebesgue measure on [-0.5, 1.5] times it
        first = UniformMeasure(torch.tensor([-0.5], dtype=measure.dtype), [1.5])
        return ProductMeasure([first, measure]), 2.0
    return None


def shifted_kernel(kernel: Kernel, dim: int) -> Kernel:
    """A copy that reads coordinates ``1..dim`` of its inputs. Only the outer kernel changes: as
    in GPyTorch, the parts' ``active_dims`` index the inputs their parent has already selected."""
    out = copy.deepcopy(kernel)
    if out.active_dims is None:
        out.active_dims = torch.arange(1, dim + 1)
    else:
        out.active_dims = out.active_dims + 1
    return out


def _is_float_tensor(value) -> bool:
    return isinstance(value, torch.Tensor) and value.is_floating_point()


def wrong_forms(check: bq.testing.EmbeddingCheck):
    """The same check with ``Z`` (and so the Monte Carlo of ``Z0`` through it) and with ``Z0``
    1.05 times too large; forms that are identically zero are shifted by 0.05 instead."""
    if bool((check.z == 0).all()):
        wrong_z = dataclasses.replace(check, z=check.z + 0.05)
    else:
        wrong_z = dataclasses.replace(check, z=1.05 * check.z, z0_of_z=1.05 * check.z0_of_z)
    if bool((check.z0 == 0).all()):
        wrong_z0 = dataclasses.replace(check, z0=check.z0 + 0.05)
    else:
        wrong_z0 = dataclasses.replace(check, z0=1.05 * check.z0)
    return wrong_z, wrong_z0


# --- the contract --------------------------------------------------------------------------------
class EmbeddingContract:
    """Generic checks of a (kernel, measure) embedding. Subclasses implement :meth:`make_kernel`
    and :meth:`make_measure` (float64, hyperparameters away from their defaults) and may override
    :meth:`make_points`."""

    def make_kernel(self) -> Kernel:
        raise NotImplementedError

    def make_measure(self) -> Measure:
        raise NotImplementedError

    def make_points(self, measure: Measure, num_points: int = 5, seed: int = 0) -> torch.Tensor:
        return measure.sample(num_points, generator=torch.Generator().manual_seed(seed))

    def setup(self):
        kernel, measure = self.make_kernel().double(), self.make_measure().to(F64)
        return kernel.requires_grad_(False), measure, self.make_points(measure)

    # shapes stated in the docstrings: Z is ... x M x m, Z0 is ... x m x m
    def test_shapes(self):
        kernel, measure, x = self.setup()
        m = measure.num_components
        z, z0 = kernel_mean(kernel, measure, x), initial_variance(kernel, measure)
        assert z.shape == (*x.shape[:-1], m) and z0.shape == (m, m)
        assert z.dtype == z0.dtype == F64
        xb = torch.stack([x, 2 * x, -x]).unsqueeze(1)  # 3 x 1 x M x D: batch dims of x broadcast
        zb = kernel_mean(kernel, measure, xb)
        assert zb.shape == (3, 1, x.shape[-2], m)
        torch.testing.assert_close(zb[0, 0], z)

    def test_both_at_once_equal_each_alone(self):
        """``kernel_mean_and_initial_variance`` (the fused path of bq.integrate) returns exactly
        the two integrals, also with points in another dtype than the measure."""
        kernel, measure, x = self.setup()
        pair = resolve_pair(kernel, measure)
        for points in (x, x.float()):
            z, z0 = pair.kernel_mean_and_initial_variance(kernel, points)
            assert torch.equal(z, kernel_mean(kernel, measure, points))
            assert torch.equal(z0, initial_variance(kernel, measure))

    def test_monte_carlo(self):
        kernel, measure, _ = self.setup()
        check = bq.testing.check_embedding(kernel, measure)
        wrong_z, wrong_z0 = wrong_forms(check)
        assert not wrong_z.passed, f"a 5 % error in Z went unnoticed: {wrong_z}"
        assert not wrong_z0.passed, f"a 5 % error in Z0 went unnoticed: {wrong_z0}"

    def test_z0_is_symmetric_positive_semidefinite(self):
        kernel, measure, _ = self.setup()
        z0 = initial_variance(kernel, measure)
        scale = z0.abs().max().clamp_min(1e-300)
        torch.testing.assert_close(z0, z0.mT, rtol=0, atol=1e-12 * float(scale))
        assert torch.linalg.eigvalsh(0.5 * (z0 + z0.mT)).min() >= -1e-10 * scale

    def test_batch_equals_loop(self):
        kernel, measure, x = self.setup()
        steps = [0.0, 0.15, 0.3]
        kernels = [perturbed_kernel(kernel, s) for s in steps]
        measures = [scaled_measure(measure, 1 + s) for s in steps]
        points = torch.stack([x, 0.5 * x, 1.5 * x])
        bk, bm = stacked_kernel(kernels), stacked_measure(measures)
        assert bm.batch_shape == (3,) and type(bm) is type(measure)
        z, z0 = kernel_mean(bk, bm, points), initial_variance(bk, bm)
        assert z.shape == (3, *x.shape[:-1], measure.num_components)
        for b in range(3):
            torch.testing.assert_close(z[b], kernel_mean(kernels[b], measures[b], points[b]))
            torch.testing.assert_close(z0[b], initial_variance(kernels[b], measures[b]))

    def test_float32_agrees_with_float64(self):
        kernel, measure, x = self.setup()
        z64, z064 = kernel_mean(kernel, measure, x), initial_variance(kernel, measure)
        k32, m32, x32 = copy.deepcopy(kernel).float(), measure.to(torch.float32), x.float()
        z32, z032 = kernel_mean(k32, m32, x32), initial_variance(k32, m32)
        assert z32.dtype == z032.dtype == torch.float32
        torch.testing.assert_close(z32.double(), z64, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(z032.double(), z064, rtol=1e-4, atol=1e-5)
        # a float32 kernel under a float64 measure computes in the data's dtype
        mixed = kernel_mean(k32, measure, x)
        assert mixed.dtype == F64
        torch.testing.assert_close(mixed, z64, rtol=1e-5, atol=1e-6)
        bq.testing.check_embedding(k32, m32, num_samples=20_000)

    def test_to_round_trip_keeps_the_type(self):
        kernel, measure, x = self.setup()
        there = measure.to(torch.float32)
        back = there.to(F64)
        assert type(there) is type(measure) and type(back) is type(measure)
        assert there.dtype == torch.float32 and back.dtype == F64
        assert {k for k in vars(back)} == {k for k in vars(measure)}
        torch.testing.assert_close(
            kernel_mean(kernel, back, x), kernel_mean(kernel, measure, x), rtol=1e-6, atol=1e-7
        )

    def test_active_dims(self):
        kernel, measure, x = self.setup()
        extended = extended_measure(measure)
        if extended is None:  # a measure without marginals: a clear error, not a wrong answer
            subset = copy.deepcopy(kernel)
            subset.active_dims = torch.tensor([0])
            with pytest.raises(UnsupportedError, match="marginals"):
                initial_variance(subset, measure)
            return
        shifted = shifted_kernel(kernel, measure.dim)
        big, factor = extended
        x_big = torch.cat([torch.full_like(x[..., :1], 0.4), x], -1)
        torch.testing.assert_close(
            kernel_mean(shifted, big, x_big), factor * kernel_mean(kernel, measure, x)
        )
        torch.testing.assert_close(
            initial_variance(shifted, big), factor**2 * initial_variance(kernel, measure)
        )
        bq.testing.check_embedding(shifted, big, num_samples=20_000)  # kernel(...) restricts

    def test_gradcheck_kernel_hyperparameters(self):
        kernel, measure, x = self.setup()
        names = [
            n
            for n, t in list(kernel.named_parameters()) + list(kernel.named_buffers())
            if t.is_floating_point() and not n.endswith("active_dims")
        ]
        if not names:
            pytest.skip("the kernel has no floating hyperparameters")
        values = [dict(kernel.named_parameters()) | dict(kernel.named_buffers())]
        inputs = tuple(values[0][n].detach().clone().requires_grad_(True) for n in names)

        def embeddings(*tensors):
            params = {n: _symmetric(t) for n, t in zip(names, tensors, strict=True)}
            with torch.nn.utils.stateless._reparametrize_module(kernel, params):
                return kernel_mean(kernel, measure, x), initial_variance(kernel, measure)

        assert torch.autograd.gradcheck(embeddings, inputs)

    def test_gradcheck_measure_parameters(self):
        kernel, measure, x = self.setup()
        fields = measure_tensors(measure)
        names = list(fields)
        inputs = tuple(fields[n].detach().clone().requires_grad_(True) for n in names)

        def embeddings(*tensors):
            sub = with_tensors(
                measure, {n: _symmetric(t) for n, t in zip(names, tensors, strict=True)}
            )
            return kernel_mean(kernel, sub, x), initial_variance(kernel, sub)

        assert torch.autograd.gradcheck(embeddings, inputs)

    def test_integrate_uses_it(self):
        kernel, measure, x = self.setup()
        y = x.sum(-1)
        post = bq.integrate(kernel, measure, x, y, noise=1e-3)
        assert post.mean.shape == measure.event_shape
        assert torch.isfinite(post.mean).all() and (post.variance >= 0).all()
        post32 = bq.integrate(
            copy.deepcopy(kernel).float(), measure, x.float(), y.float(), noise=1e-3
        )
        assert post32.mean.dtype == torch.float32
        torch.testing.assert_close(post32.mean.double(), post.mean, rtol=1e-3, atol=1e-4)


def _symmetric(t: torch.Tensor) -> torch.Tensor:
    """Symmetrise a square matrix (covariances, metrics): gradcheck perturbs single entries."""
    if t.dim() >= 2 and t.shape[-1] == t.shape[-2] and t.shape[-1] > 1:
        return 0.5 * (t + t.mT)
    return t


# --- one concrete class per registered example ---------------------------------------------------
def _concrete(embedding, index: int, kernel: Kernel, measure: Measure) -> type:
    def make_kernel(self):
        return copy.deepcopy(kernel)

    def make_measure(self):
        return measure

    name = f"Test{type(embedding).__name__}{index}"
    return type(
        name, (EmbeddingContract,), {"make_kernel": make_kernel, "make_measure": make_measure}
    )


for _embedding in registered_embeddings():
    if not type(_embedding).__module__.startswith("bq."):
        continue  # pairs registered by other test modules are tested there
    for _index, (_kernel, _measure) in enumerate(_embedding.examples()):
        _cls = _concrete(_embedding, _index, _kernel, _measure)
        globals()[_cls.__name__] = _cls
del _embedding, _index, _kernel, _measure, _cls


# --- a hand-written concrete class: the named Bayes-Hermite kernel under a correlated Gaussian ---
class TestBayesHermiteUnderCorrelatedGaussian(EmbeddingContract):
    def make_kernel(self):
        kernel = bq.kernels.BayesHermiteKernel(dim=3).double()
        kernel.base_kernel.lengthscale = torch.tensor([0.6, 1.1, 2.0], dtype=F64)
        kernel.outputscale = torch.tensor(1.7, dtype=F64)
        return kernel

    def make_measure(self):
        cov = torch.tensor([[1.0, 0.3, 0.1], [0.3, 0.6, -0.2], [0.1, -0.2, 0.9]], dtype=F64)
        return GaussianMeasure(torch.tensor([0.2, -0.4, 1.0], dtype=F64), cov)


def test_every_registered_pair_has_a_contract_class():
    classes = {n for n, v in globals().items() if isinstance(v, type) and n.startswith("Test")}
    for embedding in registered_embeddings():
        if type(embedding).__module__.startswith("bq."):
            for index in range(len(embedding.examples())):
                assert f"Test{type(embedding).__name__}{index}" in classes


def test_stacking_helpers_build_the_expected_batches():
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=2)).double()
    stacked = stacked_kernel([perturbed_kernel(kernel, s) for s in (0.0, 0.1)])
    assert stacked.batch_shape == (2,) and stacked.base_kernel.lengthscale.shape == (2, 1, 2)
    x = torch.zeros(2, 3, 2, dtype=F64)
    assert to_dense(stacked(x)).shape == (2, 3, 3)
