"""The Bayes-Hermite kernel: an RBF kernel with an output scale, by its quadrature name."""

from __future__ import annotations

from gpytorch.kernels import RBFKernel, ScaleKernel


class BayesHermiteKernel(ScaleKernel):
    r"""``ScaleKernel(RBFKernel(ard_num_dims=D))``, the kernel of Bayes-Hermite quadrature.

    .. math::
        k(x, x') = s^2 \exp\left(-\tfrac12 \sum_d (x_d - x'_d)^2 / \ell_d^2\right)

    It is the stock GPyTorch composition, named for discoverability (O'Hagan 1991): its
    embeddings under Gaussian measures and boxes come from the ``RBFKernel`` and ``ScaleKernel``
    entries of the registry.

    Args:
        dim: input dimension ``D`` (one lengthscale per dimension); ``None`` for one shared
            lengthscale.
        **kwargs: passed to ``ScaleKernel`` (e.g. ``batch_shape``).

    Example:
        >>> kernel = BayesHermiteKernel(dim=2)
        >>> kernel.base_kernel.lengthscale.shape
        torch.Size([1, 2])
    """

    def __init__(self, dim: int | None = None, **kwargs) -> None:
        batch_shape = kwargs.get("batch_shape")
        base_kwargs = {} if batch_shape is None else {"batch_shape": batch_shape}
        super().__init__(RBFKernel(ard_num_dims=dim, **base_kwargs), **kwargs)
