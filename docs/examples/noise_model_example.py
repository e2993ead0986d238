"""The worked extension of docs/extending.md: a noise model in a few lines.

The code below the marker is the ``python`` block of docs/extending.md, character for character
(``tests/bq/test_extension_example.py`` checks that they are equal and tests this module).
"""

from __future__ import annotations

# --- the block of docs/extending.md starts here ---
import gpytorch
import torch

import bq
from bq.exceptions import InputDataError
from bq.inputs import check_outputs, check_points, kernel_like
from bq.solve import kernel_space
from bq.validation import as_tensor, check_finite, check_real


class KnownRatio(bq.noise.NoiseModel):
    """Noise of variance ``ratio * s2``, the prior's scale ``s2`` integrated out under the
    Jeffreys prior ``p(s2) ~ 1 / s2``: a Student-t posterior with ``M`` degrees of freedom."""

    __eq__, __hash__ = object.__eq__, object.__hash__  # by identity: not a dataclass

    def __init__(self, ratio: float = 1e-6) -> None:
        self.ratio = check_real(ratio, "KnownRatio.ratio", minimum=0.0, strict=True)

    def integral_posterior(self, kernel, measure, x, y) -> bq.IntegralPosterior:
        x = check_points(x, measure)
        y = check_finite(as_tensor(y, "y", dtype=x.dtype, device=x.device), "y")
        Y, output_shape = check_outputs(y, x)  # M x d
        num = x.shape[-2]
        if x.dim() != 2 or num <= 2:
            raise InputDataError(f"Expected `x` of shape `M x D` with M > 2, got {tuple(x.shape)}.")
        kernel, measure = kernel_like(kernel, x), measure.to(dtype=x.dtype, device=x.device)
        with gpytorch.settings.lazily_evaluate_kernels(False):
            gram = kernel(x).to_dense()  # M x M
        z = bq.embeddings.kernel_mean(kernel, measure, x)  # M x m
        z0 = bq.embeddings.initial_variance(kernel, measure)  # m x m
        noise = torch.full((1, num), self.ratio, dtype=x.dtype, device=x.device)  # d' x M
        solution = kernel_space(gram, z, noise, None, Y.mT.unsqueeze(-1))
        quad = (Y.mT * solution.solver()(Y.mT)).sum(-1)  # y_j^T (K + ratio I)^-1 y_j, d
        unit = z0 - solution.root.mT @ solution.root  # 1 x m x m, the unit-scale covariance
        cov = (quad / (num - 2))[:, None, None] * unit  # the Student-t's covariance, d x m x m
        post = bq.IntegralPosterior(solution.mean, cov, output_shape, measure.event_shape)
        post.df = float(num)
        return post
