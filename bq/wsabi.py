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
        e^{-\frac12 u_i^\top Q u_i - \frac12 u_j^\top Q u_j + u_i^\top R u_j},

with :math:`Q, R = \tfrac13 \Lambda^{-1} \pm \tfrac12 (\Lambda + \Sigma)^{-1}
+ \tfrac1{18} (\Lambda/3 + \Sigma)^{-1}`, and

.. math::
    E_L[F] = \alpha + \tfrac12 a^\top \Psi a, \qquad
    V_L[F] = a^\top T a - a^\top \Psi K^{-1} \Psi a,

    E_M[F] = E_L[F] + \tfrac12 (s - \mathrm{tr}\, K^{-1} \Psi), \qquad
    V_M[F] = V_L[F] + \tfrac12 \big(s^2 |I + 4 \Lambda^{-1} \Sigma|^{-1/2}
      - 2\, \mathrm{tr}\, K^{-1} T + \mathrm{tr}\, K^{-1} \Psi K^{-1} \Psi\big).
"""

from __future__ import annotations

import torch
from gpytorch.kernels import Kernel, RBFKernel, ScaleKernel
from torch import Tensor

from bq import _linalg
from bq._validation import (
    as_tensor,
    broadcast_batch,
    check_callable,
    check_finite,
    check_generator,
    check_int,
    check_real,
)
from bq.design import AdaptiveResult, _evaluate
from bq.exceptions import InputDataError
from bq.fitting import fit_hyperparameters
from bq.integrate import _clamp_diagonal, _kernel_like
from bq.measures import GaussianMeasure
from bq.posterior import IntegralPosterior

__all__ = ["WarpedIntegralPosterior", "wsabi_adaptive", "wsabi_integrate"]

#: the approximations of the warped GP, by name
METHODS = ("L", "M")

#: the default offset is this fraction of the smallest observation (Gunter et al., 2014)
ALPHA_FRACTION = 0.8


class WarpedIntegralPosterior(IntegralPosterior):
    """The Gaussian posterior of a WSABI integral, with the warped model it came from.

    It has the whole :class:`~bq.IntegralPosterior` interface (``mean``, ``variance``,
    ``confidence_interval``, ``sample``) and also:

    Attributes:
        method: ``"L"`` (linearised) or ``"M"`` (moment-matched).
        alpha: the offset :math:`\\alpha`, ``batch_shape``.
        kernel: the kernel of :math:`g` (fitted, unless ``fit=False``).
        noise: the noise variance of the observations of :math:`g`.
        x: the inputs; ``g``: the warped observations :math:`\\sqrt{2(f - \\alpha)}`.
    """

    def __init__(self, mean, covariance, *, method, alpha, kernel, noise, x, g) -> None:
        super().__init__(mean, covariance, torch.Size(), torch.Size())
        self.method = method
        self.alpha = alpha
        self.kernel = kernel
        self.noise = noise
        self.x = x
        self.g = g

    def predict(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """The approximate GP of the integrand at new points: mean and variance.

        Args:
            x: ``batch x N x D`` points.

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
        m, c = _conditional(self.kernel, self.noise, self.x, self.g, x)
        alpha = self.alpha.unsqueeze(-1)
        mean = alpha + 0.5 * m.square()
        var = m.square() * c
        if self.method == "M":
            mean = mean + 0.5 * c
            var = var + 0.5 * c.square()
        return mean, var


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
    if not isinstance(measure, GaussianMeasure):
        raise InputDataError(
            "Expected `measure` to be a bq.measures.GaussianMeasure (WSABI's embeddings are in "
            f"closed form under a Gaussian), got {type(measure).__name__}."
        )
    _check_kernel(kernel, measure.dim)
    x = check_finite(as_tensor(x, "x"), "x")
    if x.dim() == 1 and measure.dim == 1:
        x = x.unsqueeze(-1)
    if x.dim() < 2 or x.shape[-1] != measure.dim:
        raise InputDataError(
            f"Expected `x` of shape `batch x M x {measure.dim}` for a measure on "
            f"R^{measure.dim}, got shape {tuple(x.shape)}."
        )
    if x.shape[-2] == 0:
        raise InputDataError("`x` is an empty sample (M = 0); give at least one point.")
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
    if noise is not None:
        noise = check_real(noise, "noise", minimum=0.0)
    alpha = _alpha(alpha, y)
    batch = broadcast_batch(
        x.shape[:-2], y.shape[:-1], measure.batch_shape, names=("x", "y", "measure")
    )
    g = torch.sqrt((2.0 * (y - alpha.unsqueeze(-1))).clamp_min(0.0))

    if fit:
        result = fit_hyperparameters(kernel, x, g, noise=noise, **fit_kwargs)
        kernel, noise_value = result.kernel, float(result.noise)
    else:
        kernel = _kernel_like(kernel, x)
        noise_value = 0.0 if noise is None else noise
    measure = measure.to(dtype=x.dtype, device=x.device)
    with torch.no_grad():
        mean, var = _moments(kernel, measure, x, g, alpha, noise_value, method)
    mean = mean.expand(batch).reshape(*batch, 1, 1)
    cov = _clamp_diagonal(var.expand(batch).reshape(*batch, 1, 1, 1))
    return WarpedIntegralPosterior(
        mean,
        cov,
        method=method,
        alpha=alpha.expand(batch),
        kernel=kernel,
        noise=noise_value,
        x=x,
        g=g,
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
    at the warped GP's mean (which leaves the mean unchanged and shrinks the variance). The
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
        target_std: stop once the posterior standard deviation is at most this.
        batch_size: points per round, evaluated as one call of ``f``.
        num_candidates: candidate points per chosen point (>= 2).
        generator: random generator for the initial design and the candidates.
        callback: called as ``callback(num_evaluations, posterior)`` after every round.

    Returns:
        An :class:`~bq.AdaptiveResult` whose ``posterior`` is a :class:`WarpedIntegralPosterior`.
    """
    check_callable(f, "f")
    method = _check_method(method)
    if not isinstance(measure, GaussianMeasure):
        raise InputDataError(
            "Expected `measure` to be a bq.measures.GaussianMeasure (WSABI's embeddings are in "
            f"closed form under a Gaussian), got {type(measure).__name__}."
        )
    if measure.batch_shape != torch.Size():
        raise InputDataError(
            "Expected a measure without batch dimensions, got batch shape "
            f"{tuple(measure.batch_shape)}."
        )
    _check_kernel(kernel, measure.dim)
    num_initial = check_int(num_initial, "num_initial", minimum=2)
    budget = check_int(budget, "budget", minimum=num_initial)
    batch_size = check_int(batch_size, "batch_size", minimum=1)
    num_candidates = check_int(num_candidates, "num_candidates", minimum=2)
    if target_std is not None:
        target_std = check_real(target_std, "target_std", minimum=0.0)
    check_generator(generator)
    check_callable(callback, "callback", optional=True)
    x = measure.sample(num_initial, generator=generator)
    y = _evaluate(f, x)
    history: list[dict] = []
    while True:
        # a fresh data-driven start every round: a warm start keeps a lengthscale that an early
        # fit on a few small values sent to infinity there, where its gradient vanishes
        post = wsabi_integrate(kernel, measure, x, y, method=method, max_iter=100)
        std = float(post.stddev)
        history.append({"num_evaluations": x.shape[0], "mean": float(post.mean), "std": std})
        if callback is not None:
            callback(x.shape[0], post)
        converged = target_std is not None and std <= target_std
        if converged or x.shape[0] >= budget:
            return AdaptiveResult(post, x, y, history, converged)
        new = _select(
            post, measure, y, min(batch_size, budget - x.shape[0]), num_candidates, generator
        )
        x = torch.cat([x, new])
        values = _evaluate(f, new)
        if bool((values < 0).any()):
            raise InputDataError(
                f"Expected `f` to be non-negative, got {float(values.min()):.3g} at a new point."
            )
        y = torch.cat([y, values])


def _select(post, measure, y, count, num_candidates, generator):
    """``count`` points of largest ``V(x) pi(x)^2``, greedily with mean-valued fantasies."""
    x_obs, g_obs = post.x, post.g
    ell = _squared_lengthscales(post.kernel, measure.dim, x_obs).detach().sqrt()
    top = x_obs[y.argsort(descending=True)[: min(10, len(y))]]
    chosen = []
    for _ in range(count):
        local = num_candidates // 2
        pool = measure.sample(num_candidates - local, generator=generator).to(x_obs)
        centres = top[torch.randint(len(top), (local,), generator=generator)]
        eps = torch.randn(local, measure.dim, dtype=x_obs.dtype, generator=generator)
        pool = torch.cat([pool, centres + eps * ell])
        m, c = _conditional(post.kernel, post.noise, x_obs, g_obs, pool)
        var = m.square() * c + (0.5 * c.square() if post.method == "M" else 0.0)
        score = var.clamp_min(1e-300).log() + 2.0 * measure.log_density(pool)
        best = pool[score.argmax()].unsqueeze(0)
        chosen.append(best)
        m_best, _ = _conditional(post.kernel, post.noise, x_obs, g_obs, best)
        x_obs, g_obs = torch.cat([x_obs, best]), torch.cat([g_obs, m_best])
    return torch.cat(chosen)


# --- closed forms -------------------------------------------------------------------------------
def warped_embeddings(kernel: Kernel, measure: GaussianMeasure, x: Tensor):
    """``(Psi, T, q)``: the pair and triple embeddings of the points and :math:`\\iint k^2`.

    ``Psi`` and ``T`` are ``batch x M x M`` (see the module docstring), ``q`` is ``batch``.
    """
    s = _outputscale(kernel, x)  # kb
    lam = _squared_lengthscales(kernel, measure.dim, x)  # kb x D
    sigma = measure.covariance_matrix.to(x)  # mb x D x D
    u = x - measure.mean.to(x).unsqueeze(-2)  # b x M x D
    lam_mat = torch.diag_embed(lam)
    log_lam = lam.log().sum(-1)

    def logdet(matrix):
        return 2 * _linalg.cholesky(matrix, name="measure plus lengthscale matrix").diagonal(
            dim1=-2, dim2=-1
        ).log().sum(-1)

    def inverse(matrix):
        return torch.cholesky_inverse(_linalg.cholesky(matrix, name="measure matrix"))

    def form(left, matrix, right):  # u_i^T A u_j for every pair: b x M x M
        return left @ matrix @ right.mT

    # Psi
    w = inverse(0.5 * lam_mat + sigma)
    p = torch.diag_embed(1.0 / lam)
    cross_w = form(u, w, u)
    quad_w = cross_w.diagonal(dim1=-2, dim2=-1)  # u_i^T W u_i
    quad_p = (u.square() / lam.unsqueeze(-2)).sum(-1)
    cross_p = form(u, p, u)
    delta = quad_p.unsqueeze(-1) + quad_p.unsqueeze(-2) - 2 * cross_p
    centre = 0.25 * (quad_w.unsqueeze(-1) + quad_w.unsqueeze(-2) + 2 * cross_w)
    log_det_psi = 0.5 * (logdet(lam_mat + 2 * sigma) - log_lam)
    s2 = s.square()
    psi = s2[..., None, None] * torch.exp(
        -0.25 * delta - 0.5 * centre - log_det_psi[..., None, None]
    )

    # T
    e = inverse(lam_mat + sigma)
    f = inverse(lam_mat / 3.0 + sigma)
    q_mat = p / 3.0 + 0.5 * e + f / 18.0
    r_mat = p / 3.0 - 0.5 * e + f / 18.0
    quad_q = form(u, q_mat, u).diagonal(dim1=-2, dim2=-1)
    log_det_t = 0.5 * (logdet(lam_mat + sigma) + logdet(lam_mat + 3 * sigma) - 2 * log_lam)
    expo = -0.5 * quad_q.unsqueeze(-1) - 0.5 * quad_q.unsqueeze(-2) + form(u, r_mat, u)
    t = (s2 * s)[..., None, None] * torch.exp(expo - log_det_t[..., None, None])

    # the double integral of k^2 (an RBF kernel with half the squared lengthscales)
    q = s2 * torch.exp(-0.5 * (logdet(lam_mat + 4 * sigma) - log_lam))
    return psi, t, q


def _moments(kernel, measure, x, g, alpha, noise, method):
    psi, t, q = warped_embeddings(kernel, measure, x)
    gram = _dense(kernel, x, x)
    chol = _factor(gram, noise)
    a = torch.cholesky_solve(g.unsqueeze(-1), chol)  # b x M x 1
    psi_a = psi @ a
    mean = alpha + 0.5 * (a.mT @ psi_a).reshape(a.shape[:-2])
    proj = torch.linalg.solve_triangular(chol, psi_a, upper=False)
    var = (a.mT @ t @ a).reshape(a.shape[:-2]) - proj.square().sum((-2, -1))
    if method == "M":
        s = _outputscale(kernel, x)
        k_psi = torch.cholesky_solve(psi, chol)  # K^-1 Psi
        k_t = torch.cholesky_solve(t, chol)
        trace_psi = k_psi.diagonal(dim1=-2, dim2=-1).sum(-1)
        trace_t = k_t.diagonal(dim1=-2, dim2=-1).sum(-1)
        trace_pp = (k_psi * k_psi.mT).sum((-2, -1))
        mean = mean + 0.5 * (s - trace_psi).clamp_min(0.0)
        var = var + 0.5 * (q - 2 * trace_t + trace_pp).clamp_min(0.0)
    return mean, var.clamp_min(0.0)


def _conditional(kernel, noise, x_obs, g_obs, x):
    """The GP posterior of ``g`` at ``x``: mean and variance, each ``batch x N``."""
    with torch.no_grad():
        chol = _factor(_dense(kernel, x_obs, x_obs), noise)
        w = torch.linalg.solve_triangular(chol, _dense(kernel, x_obs, x), upper=False)
        r = torch.linalg.solve_triangular(chol, g_obs.unsqueeze(-1), upper=False)
        m = (w.mT @ r).squeeze(-1)
        prior = _outputscale(kernel, x).unsqueeze(-1)
        return m, (prior - w.square().sum(-2)).clamp_min(0.0)


def _dense(kernel, x1, x2):
    return kernel(x1, x2).to_dense()


def _factor(gram, noise):
    matrix = gram + noise * torch.eye(gram.shape[-1], dtype=gram.dtype, device=gram.device)
    return _linalg.cholesky(matrix, name="kernel matrix of g plus noise")


def _outputscale(kernel, like: Tensor) -> Tensor:
    if isinstance(kernel, ScaleKernel):
        return kernel.outputscale.to(like)
    return torch.ones(kernel.batch_shape, dtype=like.dtype, device=like.device)


def _squared_lengthscales(kernel, dim, like):
    base = kernel.base_kernel if isinstance(kernel, ScaleKernel) else kernel
    ell = base.lengthscale.to(like).squeeze(-2)
    return ell.square().expand(*ell.shape[:-1], dim)


# --- checks -------------------------------------------------------------------------------------
def _check_method(method) -> str:
    if not isinstance(method, str) or method.upper() not in METHODS:
        raise InputDataError(
            f"Expected `method` to be 'L' (linearised) or 'M' (moment-matched), got {method!r}."
        )
    return method.upper()


def _check_kernel(kernel, dim: int) -> None:
    base = kernel.base_kernel if isinstance(kernel, ScaleKernel) else kernel
    if not isinstance(base, RBFKernel):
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
