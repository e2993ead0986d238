r"""Warped Bayesian quadrature for non-negative integrands: WSABI-L and WSABI-M.

WSABI (Gunter et al., 2014) models a non-negative integrand through a square-root warping,
:math:`f(x) = \alpha + \tfrac12 g(x)^2` with :math:`g \sim \mathcal{GP}(0, k)`, and observes
:math:`g_i = \sqrt{2 (f_i - \alpha)}`. Given the GP posterior :math:`g \mid \mathcal{D} \sim
\mathcal{GP}(m, C)`, :math:`f` is no longer Gaussian; it is approximated by one of two GPs:

* **WSABI-L** (linearised about :math:`m`): mean :math:`\alpha + \tfrac12 m^2`, covariance
  :math:`m(x) C(x, x') m(x')`;
* **WSABI-M** (moment-matched): mean :math:`\alpha + \tfrac12 (m^2 + C(x, x))`, covariance
  :math:`\tfrac12 C(x, x')^2 + m(x) C(x, x') m(x')`, the exact first two moments of
  :math:`\alpha + \tfrac12 g^2`.

For ``ScaleKernel(RBFKernel)`` under a Gaussian measure :math:`\pi = \mathcal{N}(\mu, \Sigma)`,
with :math:`s` the output scale, :math:`\Lambda = \mathrm{diag}(\ell^2)`, :math:`u = x - \mu`,
:math:`K` the kernel matrix plus noise and :math:`a = K^{-1} g`, the integral
:math:`F = \int f \, d\pi` has (``docs/mathematics.md`` derives every term)

.. math::
    \Psi_{ij} = \int k(x_i, x) k(x, x_j) \, d\pi
      = s^2 |I + 2\Lambda^{-1}\Sigma|^{-1/2}
        e^{-\frac14 (x_i - x_j)^\top \Lambda^{-1} (x_i - x_j)
           - \frac12 c_{ij}^\top (\Lambda/2 + \Sigma)^{-1} c_{ij}},
      \quad c_{ij} = \tfrac12 (u_i + u_j),

    T_{ij} = \iint k(x_i, x) k(x, x') k(x', x_j) \, d\pi \, d\pi
      = s^3 \Big(\frac{|\Lambda|^2}{|\Lambda + \Sigma| |\Lambda + 3\Sigma|}\Big)^{1/2}
        e^{-\frac14 (u_i + u_j)^\top (\Lambda + \Sigma)^{-1} (u_i + u_j)
           - \frac14 (u_i - u_j)^\top N (u_i - u_j)},

with :math:`N = \tfrac23 \Lambda^{-1} + \tfrac19 (\Lambda/3 + \Sigma)^{-1}`, and

.. math::
    E_L[F] = \alpha + \tfrac12 a^\top \Psi a, \qquad
    V_L[F] = a^\top T a - a^\top \Psi K^{-1} \Psi a,

    E_M[F] = E_L[F] + \tfrac12 (s - \mathrm{tr}\, K^{-1} \Psi), \qquad
    V_M[F] = V_L[F] + \tfrac12 \big(s^2 |I + 4 \Lambda^{-1} \Sigma|^{-1/2}
      - 2\, \mathrm{tr}\, K^{-1} T + \mathrm{tr}\, K^{-1} \Psi K^{-1} \Psi\big).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace

import torch
from gpytorch.kernels import Kernel, RBFKernel, RBFKernelGrad, ScaleKernel
from torch import Tensor

from bq import _linalg
from bq.design import AdaptiveResult
from bq.embeddings.rbf import squared_lengthscales
from bq.exceptions import InputDataError, NumericalWarning
from bq.fitting import fit_hyperparameters
from bq.inputs import check_points, clamp_diagonal, evaluate_integrand, kernel_like
from bq.measures import GaussianMeasure
from bq.posterior import IntegralPosterior
from bq.validation import (
    as_tensor,
    broadcast_batch,
    check_callable,
    check_finite,
    check_generator,
    check_int,
    check_real,
)

__all__ = ["WarpedIntegralPosterior", "wsabi_adaptive", "wsabi_integrate"]

#: the approximations of the warped GP, by name
METHODS = ("L", "M")

#: the options of :func:`bq.fit_hyperparameters` that a fit of the warped GP takes
FIT_OPTIONS = ("min_noise", "max_iter", "initialize")

#: the default offset is this fraction of the smallest observation (Gunter et al., 2014)
ALPHA_FRACTION = 0.8


class WarpedIntegralPosterior(IntegralPosterior):
    """The Gaussian posterior of a WSABI integral, with the warped model it came from.

    It has the whole :class:`~bq.posteriors.Posterior` protocol of an
    :class:`~bq.IntegralPosterior` (``mean``, ``variance``, ``covariance_operator``,
    ``interval`` alias ``confidence_interval``, ``cdf``, ``sample``: those of the Gaussian
    approximation) and also:

    Attributes:
        method: ``"L"`` (linearised) or ``"M"`` (moment-matched).
        alpha: the offset :math:`\\alpha`, ``batch_shape``.
        kernel: the kernel of :math:`g` (fitted, unless ``fit=False``).
        noise: the noise variance of the observations of :math:`g`.
        x: the inputs; ``g``: the warped observations :math:`\\sqrt{2(f - \\alpha)}`.
    """

    def __init__(self, mean, covariance, *, method, alpha, kernel, noise, x, g, scale) -> None:
        super().__init__(mean, covariance, torch.Size(), torch.Size())
        self.method = method
        self.alpha = alpha
        self.kernel = kernel
        self.noise = noise
        self.x = x
        self.g = g
        self._scale = scale  # batch: the power of two that brought y to order one

    def predict(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """The approximate GP of the integrand at new points: mean and variance.

        Args:
            x: ``batch x N x D`` points (the batch broadcasts against the posterior's).

        Returns:
            ``(mean, variance)``, each ``batch x N``: :math:`\\alpha + \\tfrac12 m^2` and
            :math:`m^2 C` under WSABI-L, with :math:`\\tfrac12 C` and :math:`\\tfrac12 C^2` added
            under WSABI-M.
        """
        x = check_finite(as_tensor(x, "x", dtype=self.x.dtype, device=self.x.device), "x")
        if x.dim() == 1 and self.x.shape[-1] == 1:
            x = x.unsqueeze(-1)
        if x.dim() < 2 or x.shape[-1] != self.x.shape[-1]:
            raise InputDataError(
                f"Expected `x` of shape `batch x N x {self.x.shape[-1]}`, got {tuple(x.shape)}."
            )
        broadcast_batch(x.shape[:-2], self.batch_shape, names=("x", "the posterior"))
        state = _State.of(self.kernel, self.noise, self.x, self.g, self.alpha, self._scale)
        mean, var = state.predict(x.to(torch.float64), self.method)
        return mean.to(x.dtype), var.to(x.dtype)


def wsabi_integrate(
    kernel: Kernel,
    measure: GaussianMeasure,
    x: Tensor,
    y: Tensor,
    *,
    method: str = "L",
    alpha: float | Tensor | None = None,
    fit: bool = True,
    noise: float | None = None,
    **fit_kwargs,
) -> WarpedIntegralPosterior:
    r"""Posterior of :math:`\int f \, d\pi` for a non-negative ``f`` by warped BQ (WSABI).

    The square root :math:`g = \sqrt{2 (f - \alpha)}` is modelled by a zero-mean GP, whose
    hyperparameters are fitted by marginal likelihood (:func:`bq.fit_hyperparameters`) unless
    ``fit=False``. The integral's posterior follows from the linearised (``"L"``) or the
    moment-matched (``"M"``) approximation of :math:`\alpha + g^2 / 2` in closed form.

    WSABI suits integrands that are non-negative and span orders of magnitude, such as a
    likelihood integrated against its prior (a model's evidence): the warped GP cannot go below
    :math:`\alpha`, and :math:`g` is smoother than :math:`f` near a peak. For integrands that
    change sign, or are smooth and of one scale, plain :func:`bq.integrate_fitted` does as well or
    better.

    Args:
        kernel: ``RBFKernel`` or ``ScaleKernel(RBFKernel)`` (one lengthscale or ``D`` of them), the
            prior of :math:`g`; fitted in place when ``fit`` is true.
        measure: the Gaussian measure :math:`\pi` (full or diagonal covariance).
        x: ``batch x M x D`` inputs (``M`` when ``D = 1``); unbatched when ``fit`` is true.
        y: ``batch x M`` non-negative values of :math:`f`.
        method: ``"L"`` (WSABI-L) or ``"M"`` (WSABI-M).
        alpha: the offset, ``0 <= alpha <= min(y)``; ``None`` (default) takes
            ``0.8 * min(y)``, as Gunter et al. do.
        fit: fit the kernel's hyperparameters (and, unless ``noise`` is given, the noise) to
            :math:`g` first.
        noise: the noise variance of :math:`g`'s observations; ``None`` fits it (``fit=True``)
            or uses none beyond the jitter a factorisation may need (``fit=False``).
        fit_kwargs: other options of :func:`bq.fit_hyperparameters` (``min_noise``,
            ``max_iter``, ``initialize``).

    Returns:
        A :class:`WarpedIntegralPosterior` of scalar event shape.

    Example:
        >>> import torch, gpytorch, bq
        >>> nu = bq.measures.GaussianMeasure(torch.zeros(1, dtype=torch.float64), 1.0)
        >>> x = torch.linspace(-3, 3, 12, dtype=torch.float64).unsqueeze(-1)
        >>> f = torch.exp(-2 * (x[:, 0] - 0.5) ** 2)  # integral sqrt(1/5) exp(-0.1)
        >>> kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel())
        >>> post = bq.wsabi_integrate(kernel, nu, x, f)
        >>> abs(float(post.mean) - 0.2 ** 0.5 * torch.e ** -0.1) < 3 * float(post.stddev) + 1e-4
        True
    """
    method = _check_method(method)
    _check_pair(kernel, measure)
    x = check_points(x, measure)
    y = _check_values(y, x)
    noise = _check_fit_options(fit, fit_kwargs, noise, kernel, x, y)
    alpha = _alpha(alpha, y)
    batch = broadcast_batch(
        x.shape[:-2],
        y.shape[:-1],
        measure.batch_shape,
        kernel.batch_shape,
        names=("x", "y", "measure", "kernel"),
    )
    g = torch.sqrt((2.0 * (y - alpha.unsqueeze(-1))).clamp_min(0.0))

    if fit:
        result = fit_hyperparameters(kernel, x, g, noise=noise, **fit_kwargs)
        kernel, noise_value = result.kernel, float(result.noise)
    else:
        kernel = kernel_like(kernel, x)
        noise_value = 0.0 if noise is None else noise
    scale = _nearest_power_of_two(y.amax(-1))
    state = _State.of(kernel, noise_value, x, g, alpha, scale)
    mean, var = state.moments(measure, method)
    mean = mean.to(x.dtype).expand(batch).reshape(*batch, 1, 1)
    cov = clamp_diagonal(var.to(x.dtype).expand(batch).reshape(*batch, 1, 1, 1))
    return WarpedIntegralPosterior(
        mean,
        cov,
        method=method,
        alpha=alpha.expand(batch),
        kernel=kernel,
        noise=noise_value,
        x=x,
        g=g,
        scale=scale,
    )


def wsabi_adaptive(
    f,
    kernel: Kernel,
    measure: GaussianMeasure,
    *,
    method: str = "L",
    num_initial: int = 5,
    budget: int = 50,
    target_std: float | None = None,
    batch_size: int = 1,
    num_candidates: int = 1024,
    generator: torch.Generator | None = None,
    callback=None,
) -> AdaptiveResult:
    r"""Integrate a non-negative black box by WSABI with active sampling (Gunter et al., 2014).

    Starts from ``num_initial`` draws of the measure. Every round refits the warped GP
    (:func:`wsabi_integrate`, from data-driven initial hyperparameters), then
    adds the ``batch_size`` points of largest :math:`V(x)\, \pi(x)^2`, the variance of the
    integrand's approximate GP times the squared density: where the integral is least known.
    Points of a batch are chosen one at a time, each as if the ones before it had been observed
    with :math:`g` at its posterior mean (which leaves that mean unchanged and shrinks the
    variance; under WSABI-M the warped mean falls with it). The
    candidates are ``num_candidates`` points: half drawn from the measure, half from Gaussians
    about the evaluated points with the largest values (the fitted lengthscales as standard
    deviations), so that the search also looks closely where the mass is.

    Args:
        f: maps ``N x D`` points to ``N`` non-negative values.
        kernel: ``RBFKernel`` or ``ScaleKernel(RBFKernel)``, fitted in place.
        measure: a Gaussian measure without batch dimensions.
        method: ``"L"`` or ``"M"``, for the posterior and the acquisition.
        num_initial: initial draws of the measure (an integer >= 2).
        budget: total number of evaluations of ``f``.
        target_std: stop once the posterior standard deviation is at most this, from the
            second round on (the first posterior has seen only draws of the prior, which may
            all miss the peak: it can be confident and wrong).
        batch_size: points per round, evaluated as one call of ``f``.
        num_candidates: candidate points per chosen point (>= 2).
        generator: random generator for the initial design and the candidates.
        callback: called as ``callback(num_evaluations, posterior)`` after every round.

    Returns:
        An :class:`~bq.AdaptiveResult` whose ``posterior`` is a :class:`WarpedIntegralPosterior`.
    """
    check_callable(f, "f")
    method = _check_method(method)
    _check_pair(kernel, measure)
    if measure.batch_shape != torch.Size():
        raise InputDataError(
            "Expected a measure without batch dimensions, got batch shape "
            f"{tuple(measure.batch_shape)}."
        )
    num_initial = check_int(num_initial, "num_initial", minimum=2)
    budget = check_int(budget, "budget", minimum=num_initial)
    batch_size = check_int(batch_size, "batch_size", minimum=1)
    num_candidates = check_int(num_candidates, "num_candidates", minimum=2)
    if target_std is not None:
        target_std = check_real(target_std, "target_std", minimum=0.0)
    check_generator(generator)
    check_callable(callback, "callback", optional=True)
    x = measure.sample(num_initial, generator=generator)
    y = _nonnegative(evaluate_integrand(f, x))
    history: list[dict] = []
    while True:
        # a fresh data-driven start every round: a warm start keeps a lengthscale that an early
        # fit on a few small values sent to infinity there, where its gradient vanishes
        post = wsabi_integrate(kernel, measure, x, y, method=method, max_iter=100)
        std = float(post.stddev)
        history.append({"num_evaluations": x.shape[0], "mean": float(post.mean), "std": std})
        if callback is not None:
            callback(x.shape[0], post)
        # the first posterior has seen only draws of the prior, which may all miss the peak:
        # it can be confident and wrong, so it never ends the loop
        converged = target_std is not None and len(history) > 1 and std <= target_std
        if converged or x.shape[0] >= budget:
            return AdaptiveResult(post, x, y, history, converged)
        new = _select(
            post, measure, y, min(batch_size, budget - x.shape[0]), num_candidates, generator
        )
        x = torch.cat([x, new])
        y = torch.cat([y, _nonnegative(evaluate_integrand(f, new))])


def _nonnegative(values: Tensor) -> Tensor:
    if bool((values < 0).any()):
        raise InputDataError(
            f"Expected `f` to be non-negative, got {float(values.min()):.3g}; WSABI's warping "
            "f = alpha + g^2 / 2 cannot represent negative values."
        )
    return values


def _select(post, measure, y, count, num_candidates, generator):
    """``count`` points of largest ``V(x) pi(x)^2``, greedily with mean-valued fantasies."""
    state = _State.of(post.kernel, post.noise, post.x, post.g, post.alpha, post._scale)
    x = post.x
    ell = state.ell.to(x)
    top = x[y.argsort(descending=True)[: min(10, len(y))]]
    chosen = []
    for _ in range(count):
        local = num_candidates // 2
        pool = measure.sample(num_candidates - local, generator=generator).to(x)
        centres = top[torch.randint(len(top), (local,), generator=generator, device=x.device)]
        eps = torch.randn(local, measure.dim, dtype=x.dtype, device=x.device, generator=generator)
        pool = torch.cat([pool, centres + eps * ell])
        _, var = state.predict(pool.to(torch.float64), post.method)
        tiny = torch.finfo(var.dtype).tiny
        score = var.clamp_min(tiny).log() + 2.0 * measure.log_density(pool).to(var)
        best = pool[score.argmax()].unsqueeze(0)
        chosen.append(best)
        state = state.with_mean_observation(best.to(torch.float64))
    return torch.cat(chosen)


# --- closed forms -------------------------------------------------------------------------------
def _pair_sq(a: Tensor, b: Tensor) -> Tensor:
    """Squared distances of every row of ``a`` to every row of ``b``, without cancellation."""
    return torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist").square()


def _logdet(matrix: Tensor) -> Tensor:
    chol = _linalg.cholesky(matrix, name="measure covariance plus lengthscale matrix")
    return 2 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)


def _unit_embeddings(ell: Tensor, measure: GaussianMeasure, x: Tensor):
    """``(Psi, T, Q)`` of the unit-scale RBF kernel (lengthscales ``ell``, ``kb x D``).

    Every exponent is a negative sum of squares (differences and sums of whitened points), so
    none can come out positive by cancellation, whatever the lengthscales.
    """
    lam = ell.square()
    lam_mat = torch.diag_embed(lam)
    log_lam = lam.log().sum(-1)
    sigma = measure.covariance_matrix.to(x)
    u = x - measure.mean.to(x).unsqueeze(-2)  # b x M x D

    def whiten(matrix):  # rows L^-1 u_i with L L^T = matrix
        chol = _linalg.cholesky(matrix, name="measure covariance plus lengthscale matrix")
        return torch.linalg.solve_triangular(chol, u.mT, upper=False).mT

    # Psi: exp(-|d|^2_{Lambda^-1} / 4 - |c|^2_{(Lambda/2 + Sigma)^-1} / 8),
    # d = u_i - u_j and c = u_i + u_j
    scaled = u / ell.unsqueeze(-2)
    half = whiten(0.5 * lam_mat + sigma)
    log_psi = -0.25 * _pair_sq(scaled, scaled) - 0.125 * _pair_sq(half, -half)
    log_psi = log_psi - 0.5 * (_logdet(lam_mat + 2 * sigma) - log_lam)[..., None, None]
    # T: exp(-|c|^2_{(Lambda + Sigma)^-1} / 4 - |d|^2_M / 4),
    # M = 2/3 Lambda^-1 + 1/9 (Lambda/3 + Sigma)^-1
    sums = whiten(lam_mat + sigma)
    third = torch.cholesky_inverse(
        _linalg.cholesky(lam_mat / 3 + sigma, name="measure covariance plus lengthscale matrix")
    )
    diff_metric = torch.diag_embed(2.0 / (3.0 * lam)) + third / 9.0
    root = _linalg.cholesky(diff_metric, name="difference metric of the triple embedding")
    diffs = u @ root  # (u_i - u_j)^T root root^T (u_i - u_j) = |root^T (u_i - u_j)|^2
    log_t = -0.25 * _pair_sq(sums, -sums) - 0.25 * _pair_sq(diffs, diffs)
    log_det_t = 0.5 * (_logdet(lam_mat + sigma) + _logdet(lam_mat + 3 * sigma) - 2 * log_lam)
    log_t = log_t - log_det_t[..., None, None]
    # Q: the unit kernel squared has squared lengthscales Lambda / 2
    q = torch.exp(-0.5 * (_logdet(lam_mat + 4 * sigma) - log_lam))
    return log_psi.exp(), log_t.exp(), q


def warped_embeddings(kernel: Kernel, measure: GaussianMeasure, x: Tensor):
    """``(Psi, T, Q)``: the pair and triple embeddings of the points and :math:`\\iint k^2`.

    ``Psi`` and ``T`` are ``batch x M x M`` (see the module docstring), ``Q`` is ``batch``; they
    are computed in float64 and returned in ``x``'s dtype.
    """
    with torch.no_grad():
        x64 = x.to(torch.float64)
        s = _outputscale(kernel, x64)
        ell = _squared_lengthscales(kernel, measure.dim, x64).sqrt()
        psi, t, q = _unit_embeddings(ell, measure.to(dtype=torch.float64, device=x.device), x64)
        s2 = s.square()
        out = (s2[..., None, None] * psi, (s2 * s)[..., None, None] * t, s2 * q)
    return tuple(v.to(x.dtype) for v in out)


@dataclass(frozen=True)
class _State:
    """The GP of ``g`` in float64 and in units where ``y`` is of order one.

    With ``y = c y'`` (``c`` a power of two), ``g = sqrt(c) g'``; the kernel is
    ``s k_1`` with ``k_1`` the unit-scale RBF kernel, and ``B = K_1 + (noise / s) I``. Then
    ``m = k_1(x, X) B^-1 g`` and ``C = s (k_1(x, x) - k_1(x, X) B^-1 k_1(X, x))``, and in the
    scaled units the output scale is ``s' = s / c``: no power of ``s`` or ``y`` beyond the
    second is ever formed, so tiny or huge likelihoods neither underflow nor overflow on the
    way (only the variance of the result, ``c^2`` times its scaled value, can).
    """

    x: Tensor  # b x M x D
    g: Tensor  # b x M, scaled
    alpha: Tensor  # b, scaled
    ell: Tensor  # kb x D
    s: Tensor  # b: the output scale, scaled
    ratio: Tensor  # b: noise / s
    scale: Tensor  # b: c

    @classmethod
    def of(cls, kernel, noise, x, g, alpha, scale):
        with torch.no_grad():
            f64 = torch.float64
            scale = scale.to(f64)
            s = _outputscale(kernel, x).to(f64)
            ell = _squared_lengthscales(kernel, x.shape[-1], x).to(f64).sqrt()
            ratio = torch.as_tensor(noise, dtype=f64, device=x.device) / s
            return cls(
                x=x.to(f64),
                g=g.to(f64) / scale.sqrt().unsqueeze(-1),
                alpha=alpha.to(f64) / scale,
                ell=ell,
                s=s / scale,
                ratio=ratio,
                scale=scale,
            )

    def _unit(self, a: Tensor, b: Tensor) -> Tensor:
        e = self.ell.unsqueeze(-2)
        return torch.exp(-0.5 * _pair_sq(a / e, b / e))

    def _factor(self) -> Tensor:
        gram = self._unit(self.x, self.x)
        eye = torch.eye(gram.shape[-1], dtype=gram.dtype, device=gram.device)
        return _linalg.cholesky(gram + self.ratio[..., None, None] * eye, name="kernel matrix of g")

    def conditional(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``g``'s posterior mean and variance at ``x`` (``batch x N``), scaled."""
        chol = self._factor()
        w = torch.linalg.solve_triangular(chol, self._unit(self.x, x), upper=False)
        r = torch.linalg.solve_triangular(chol, self.g.unsqueeze(-1), upper=False)
        m = (w.mT @ r).squeeze(-1)
        c = self.s.unsqueeze(-1) * (1.0 - w.square().sum(-2)).clamp_min(0.0)
        return m, c

    def predict(self, x: Tensor, method: str) -> tuple[Tensor, Tensor]:
        """The warped GP's mean and variance at ``x``, in the units of ``y``."""
        m, c = self.conditional(x)
        mean = self.alpha.unsqueeze(-1) + 0.5 * m.square()
        var = m.square() * c
        if method == "M":
            mean = mean + 0.5 * c
            var = var + 0.5 * c.square()
        scale = self.scale.unsqueeze(-1)
        return torch.broadcast_tensors(mean * scale, var * scale.square())

    def with_mean_observation(self, x: Tensor) -> _State:
        """The state with ``g`` observed at ``x`` at its posterior mean (a fantasy: the mean of
        ``g`` stays as it is, its variance shrinks)."""
        m, _ = self.conditional(x)
        return replace(self, x=torch.cat([self.x, x], dim=-2), g=torch.cat([self.g, m], dim=-1))

    def moments(self, measure: GaussianMeasure, method: str) -> tuple[Tensor, Tensor]:
        """The integral's mean and variance (module docstring), in the units of ``y``."""
        with torch.no_grad():
            measure = measure.to(dtype=torch.float64, device=self.x.device)
            psi, t, q = _unit_embeddings(self.ell, measure, self.x)
            chol = self._factor()
            a = torch.cholesky_solve(self.g.unsqueeze(-1), chol)  # B^-1 g
            psi_a = psi @ a
            mean = self.alpha + 0.5 * (a.mT @ psi_a)[..., 0, 0]
            proj = torch.linalg.solve_triangular(chol, psi_a, upper=False)
            var = self.s * ((a.mT @ t @ a)[..., 0, 0] - proj.square().sum((-2, -1)))
            if method == "M":
                b_psi = torch.cholesky_solve(psi, chol)
                b_t = torch.cholesky_solve(t, chol)
                trace_psi = b_psi.diagonal(dim1=-2, dim2=-1).sum(-1)
                trace_t = b_t.diagonal(dim1=-2, dim2=-1).sum(-1)
                trace_pp = (b_psi * b_psi.mT).sum((-2, -1))
                mean = mean + 0.5 * self.s * (1.0 - trace_psi).clamp_min(0.0)
                var = var + 0.5 * self.s.square() * (q - 2 * trace_t + trace_pp).clamp_min(0.0)
            var = var.clamp_min(0.0)
            mean, var = mean * self.scale, var * self.scale.square()
        if bool(((var == 0) & (self.s > 0)).any()) or not bool(torch.isfinite(var).all()):
            warnings.warn(
                "The posterior variance of the integral is not representable in float64 at the "
                f"scale of `y` (largest value {float(self.scale.max()):.3g}): it is "
                f"{float(var.min()):.3g}; the mean is exact. Scale `y` to order one.",
                NumericalWarning,
                stacklevel=4,
            )
        return mean, var


def _nearest_power_of_two(largest: Tensor) -> Tensor:
    """``2**round(log2(largest))``, or 1 where ``largest`` is 0."""
    exponent = torch.where(largest > 0, largest.clamp_min(torch.finfo(largest.dtype).tiny), 1.0)
    return torch.exp2(torch.round(torch.log2(exponent.to(torch.float64))))


def _outputscale(kernel, like: Tensor) -> Tensor:
    if isinstance(kernel, ScaleKernel):
        return kernel.outputscale.detach().to(like)
    return torch.ones(kernel.batch_shape, dtype=like.dtype, device=like.device)


def _squared_lengthscales(kernel, dim, like):
    base = kernel.base_kernel if isinstance(kernel, ScaleKernel) else kernel
    return squared_lengthscales(base, dim, like).detach()


# --- checks -------------------------------------------------------------------------------------
def _check_values(y, x: Tensor) -> Tensor:
    """``y`` as a finite, non-negative tensor of one value per point of ``x``."""
    y = check_finite(as_tensor(y, "y", dtype=x.dtype, device=x.device), "y")
    if y.dim() < 1 or y.shape[-1] != x.shape[-2]:
        raise InputDataError(
            f"Expected `y` of shape `batch x {x.shape[-2]}` (one value per point of `x` "
            f"{tuple(x.shape)}), got {tuple(y.shape)}."
        )
    if bool((y < 0).any()):
        raise InputDataError(
            "Expected a non-negative integrand: `y` has negative values (smallest "
            f"{float(y.min()):.3g}); WSABI's warping f = alpha + g^2 / 2 cannot represent them."
        )
    return y


def _check_fit_options(fit, fit_kwargs: dict, noise, kernel: Kernel, x: Tensor, y: Tensor):
    """Check ``fit`` and its options against the problem's shapes; return the checked
    ``noise``."""
    if not isinstance(fit, bool):
        raise InputDataError(f"Expected `fit` to be True or False, got {fit!r}.")
    if fit and (x.dim() > 2 or y.dim() > 1):
        raise InputDataError(
            "Hyperparameters are fitted to one problem at a time: with `fit=True`, expected `x` "
            f"of shape `M x D` and `y` of shape `M`, got {tuple(x.shape)} and {tuple(y.shape)}. "
            "Fit first, then pass `fit=False` for a batch."
        )
    if fit_kwargs and not fit:
        raise InputDataError(
            f"Fitting options {sorted(fit_kwargs)} were given with `fit=False`; drop them or fit."
        )
    unknown = set(fit_kwargs) - set(FIT_OPTIONS)
    if unknown:
        raise InputDataError(
            f"Unknown fitting option(s) {sorted(unknown)} of `wsabi_integrate`; expected some of "
            f"{', '.join(FIT_OPTIONS)} (the GP of g has a zero mean and its noise is `noise`)."
        )
    if fit and kernel.batch_shape != torch.Size():
        raise InputDataError(
            "Hyperparameters are fitted to one problem at a time: with `fit=True`, expected a "
            f"kernel without batch dimensions, got batch shape {tuple(kernel.batch_shape)}."
        )
    if noise is not None:
        noise = check_real(noise, "noise", minimum=0.0)
    return noise


def _check_method(method) -> str:
    if not isinstance(method, str) or method.upper() not in METHODS:
        raise InputDataError(
            f"Expected `method` to be 'L' (linearised) or 'M' (moment-matched), got {method!r}."
        )
    return method.upper()


def _check_pair(kernel, measure) -> None:
    """A Gaussian measure and an RBF kernel on all of its coordinates (the closed forms)."""
    if not isinstance(measure, GaussianMeasure):
        raise InputDataError(
            "Expected `measure` to be a bq.measures.GaussianMeasure (WSABI's embeddings are in "
            f"closed form under a Gaussian), got {type(measure).__name__}."
        )
    _check_kernel(kernel, measure.dim)


def _check_kernel(kernel, dim: int) -> None:
    base = kernel.base_kernel if isinstance(kernel, ScaleKernel) else kernel
    if not isinstance(base, RBFKernel) or isinstance(base, RBFKernelGrad):
        raise InputDataError(
            "Expected `kernel` to be gpytorch's RBFKernel or ScaleKernel(RBFKernel) (WSABI's "
            f"embeddings are in closed form for it), got {_describe(kernel)}."
        )
    for part in (kernel, base):
        if part.active_dims is not None and part.active_dims.tolist() != list(range(dim)):
            raise InputDataError(
                "WSABI's kernel must act on every coordinate; got `active_dims` "
                f"{part.active_dims.tolist()} for a measure on R^{dim}."
            )
    num = base.lengthscale.shape[-1]
    if num not in (1, dim):
        raise InputDataError(
            f"The kernel has {num} lengthscales but the measure lives on R^{dim}; set "
            f"ard_num_dims={dim} or use one lengthscale."
        )


def _describe(kernel) -> str:
    if isinstance(kernel, ScaleKernel):
        return f"ScaleKernel({type(kernel.base_kernel).__name__})"
    return type(kernel).__name__


def _alpha(alpha, y: Tensor) -> Tensor:
    smallest = y.min(-1).values
    if alpha is None:
        return ALPHA_FRACTION * smallest
    if isinstance(alpha, bool):
        raise InputDataError(f"Expected `alpha` to be a number or a tensor, got {alpha!r}.")
    value = check_finite(as_tensor(alpha, "alpha", dtype=y.dtype, device=y.device), "alpha")
    try:
        shape = torch.broadcast_shapes(value.shape, smallest.shape)
    except RuntimeError:
        shape = None
    if shape != smallest.shape:
        raise InputDataError(
            f"Expected `alpha` to be a number or of the batch shape {tuple(smallest.shape)} of "
            f"`y`, got shape {tuple(value.shape)}."
        )
    if bool((value < 0).any()) or bool((value > smallest).any()):
        raise InputDataError(
            "Expected 0 <= `alpha` <= min(y) (the warping cannot go below alpha), got alpha "
            f"{value.tolist()} with min(y) {smallest.tolist()}."
        )
    return value.expand(shape)
