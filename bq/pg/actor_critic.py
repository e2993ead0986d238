r"""The Bayesian actor-critic (journal section 7): Bayesian quadrature on every step.

A GP on the action-value function :math:`Q(z)`, :math:`z = (x, a)`, with kernel

.. math::
    k(z, z') = c_x\, k_x(x, x') + s_F\, u(z)^\top G^{-1} u(z'),

is integrated against the gradient measure :math:`g(z) = \pi_\mu(z) \nabla \log \mu(a | x)`.
The state kernel's embedding is zero (:math:`\int \nabla \mu(a | x)\, da = 0`) and the Fisher
kernel's is the score itself (Proposition 6), so with the returns-to-go :math:`y` as noisy
observations of :math:`Q`,

.. math::
    E[\nabla \eta \mid D] = s_F\, U^\top (K + \sigma^2 I)^{-1} (y - m), \qquad
    \mathrm{Cov}[\nabla \eta \mid D] = s_F\, G - s_F^2\, U^\top (K + \sigma^2 I)^{-1} U.

The state kernel acts as a learned baseline: it absorbs what the state explains of the return,
and only the rest moves the gradient.

By default (``posterior="gp"``) the estimator returns this Gaussian-process posterior;
``posterior="deshrunk"`` returns its mean de-shrunk along its own direction with a covariance
from the spread of the episodes' terms and Student-t intervals on the episodes' degrees of
freedom (:mod:`bq.pg.episode_covariance`).
"""

from __future__ import annotations

import copy
import itertools
import math
import warnings

import gpytorch
import torch
from gpytorch.kernels import Kernel
from linear_operator import to_dense
from linear_operator.operators import (
    LowRankRootLinearOperator,
)
from torch import Tensor

from bq._linalg import cholesky
from bq._metric import Metric, MetricLike, as_metric, metric_at
from bq.exceptions import InputDataError, NumericalError, NumericalWarning, UnsupportedError
from bq.pg._checks import check_fisher, check_sparsify
from bq.pg.episode_covariance import (
    episode_degrees_of_freedom,
    episode_root,
    episode_terms,
    shrinkage_along_mean,
)
from bq.pg.fisher import damped_step_fisher
from bq.pg.interface import FisherUse
from bq.pg.posterior import GradientPosterior
from bq.pg.steps import StepBatch, StepEstimator, check_discount
from bq.sparsify import ald_dictionary
from bq.validation import check_int, check_real, on_device

__all__ = ["BayesianActorCritic"]

#: white noise, in units of the targets' variance, that every fit keeps
NOISE_FLOOR = 1e-6

#: the ridge on the dictionary's kernel matrix, relative to its mean diagonal
INDUCING_JITTER = 1e-8

#: scales and noises of the fit (in standardised units) stay within exp(+-LOG_RANGE)
LOG_RANGE = 10.0

#: the posteriors the estimator returns: the Gaussian process's own (the default) and the
#: de-shrunk one of :mod:`bq.pg.episode_covariance`
POSTERIORS = ("gp", "deshrunk")


class BayesianActorCritic(StepEstimator, fisher_use=FisherUse.STEPS):
    r"""The Bayesian actor-critic's gradient posterior from the steps of a batch of episodes.

    Every step that happened is one observation :math:`y_t` of :math:`Q(x_t, a_t)`: its return
    to go :math:`G_t = \sum_{k \ge t} \gamma^{k - t} r_k` (a Monte Carlo target; the journal's
    GPTD uses temporal differences instead). The hyperparameters (the state kernel's, the
    Fisher kernel's scale :math:`s_F`, the noise :math:`\sigma^2` and a constant prior mean
    :math:`m`, which integrates to zero like the state kernel) maximise the exact marginal
    likelihood of at most ``fit_size`` evenly spaced steps; observations are standardised, and
    the state kernel sees standardised observations.

    The Fisher information :math:`G = E_{\pi_\mu}[u u^\top]` under the discounted occupancy is,
    unless given, the empirical one :math:`\frac1M \sum_i \sum_t \gamma^t u_{it} u_{it}^\top`
    (journal eq. 42 and Algorithm 3) plus ``damping`` times its mean diagonal, kept low-rank
    when the steps are fewer than the parameters.

    With more than ``max_exact`` steps, or with ``sparsify``, the GP uses a dictionary of steps
    (journal section 7.3): ALD with the threshold ``sparsify`` (at most ``num_inducing``
    steps) or ``num_inducing`` evenly spaced steps, a Nyström approximation of the kernel on
    them (subset of regressors for the mean, the exact prior :math:`s_F G` for the covariance:
    journal Proposition 7).

    With ``time_limit`` :math:`H`, the state kernel of every batch entry in which some
    episode lasted :math:`H` steps (was cut off by the time limit) takes the steps left,
    :math:`H - t`, as one more input column (standardised like the observations): under a time
    limit the Markov state is :math:`(x, H - t)`, and the return to go depends on the steps left
    as much as on :math:`x`. Any function of the state integrates to zero against the gradient
    measure, so the gradient's prior is unchanged. Where no episode reached the limit, it never
    bound, and the state kernel sees :math:`x` alone (the time index there only tells the
    episodes' lengths apart, and fitting it costs accuracy when episodes are few).

    With ``warm_start``, each fit starts from the hyperparameters the previous call fitted for
    the same batch entry (when the batch's shape and the entry's parameters' shapes are the same):
    along a policy optimisation the posterior moves little between updates, and few L-BFGS
    iterations then suffice.

    The posterior returned (``posterior``): ``"gp"`` (the default) is the Gaussian process's
    above. ``"deshrunk"`` divides its mean :math:`g` by the shrinkage along its own direction
    :math:`\hat\lambda = \lVert B^\top G^{-1} g \rVert^2 / (s_F\, g^\top G^{-1} g)` (for
    the covariance :math:`s_F G - B B^\top`) and gives it the covariance of a sum of ``M``
    exchangeable episode terms :math:`t_c = s_F \sum_{t \in c} u_t \alpha_t`
    (:math:`\alpha = (K + \sigma^2 I)^{-1}(y - m)`, the steps' dual coefficients), divided by
    :math:`\hat\lambda^2`, with Student-t intervals on ``M - 1`` degrees of freedom (at least
    3; :mod:`bq.pg.episode_covariance`). Its direction is the Gaussian process's; on CartPole-v1
    and Pendulum-v1 its relative mean squared error is lower at every size measured, but its
    intervals are not calibrated either (docs/calibration.md, "The actor-critic's intervals").
    It needs at least 3 episodes per batch entry, holds its covariance as a root of ``M``
    columns and keeps no ``(s, B)`` structure; the shrinkage is recorded in
    :attr:`hyperparameters` (``"shrinkage"``).

    Args:
        state_kernel: a GPyTorch kernel on observations; default a ``ScaleKernel(RBFKernel)``
            with one lengthscale per observation dimension. It is copied, never changed.
        time_limit: the episodes' time limit :math:`H` (e.g. a gymnasium env's
            ``max_episode_steps``), or ``None``. A given ``state_kernel`` must then accept
            observations one column wider (no fixed ``ard_num_dims``).
        discount: :math:`\gamma \in (0, 1]`; the gradient is that of
            :math:`E[\sum_t \gamma^t r_t]`.
        fisher: the Fisher information (``batch x n x n``, dense or a ``linear_operator``
            operator); ``estimate_steps(fisher=...)`` overrides it.
        damping: relative damping of the empirical Fisher information, > 0.
        fit_size: the most steps the marginal likelihood is fitted on.
        max_exact: the most steps of an exact posterior.
        num_inducing: the dictionary size of the sparse posterior.
        sparsify: an ALD threshold in ``[0, 1)`` (relative to :math:`k(z, z)`, see
            :func:`bq.ald_dictionary`), or ``None``.
        max_iterations: L-BFGS iterations of the fit.
        warm_start: start each fit from the previous call's fitted hyperparameters.
        posterior: ``"gp"`` or ``"deshrunk"`` (see above).
    """

    def __init__(
        self,
        state_kernel: Kernel | None = None,
        *,
        discount: float = 1.0,
        fisher: MetricLike | None = None,
        damping: float = 1e-3,
        fit_size: int = 512,
        max_exact: int = 4096,
        num_inducing: int = 1024,
        sparsify: float | None = None,
        max_iterations: int = 50,
        time_limit: int | None = None,
        warm_start: bool = False,
        posterior: str = "gp",
    ) -> None:
        if state_kernel is not None and not isinstance(state_kernel, Kernel):
            raise UnsupportedError(
                f"Expected `state_kernel` to be a gpytorch Kernel, got "
                f"{type(state_kernel).__name__}."
            )
        if not isinstance(warm_start, bool):
            raise InputDataError(f"Expected `warm_start` a bool, got {warm_start!r}.")
        if not isinstance(posterior, str) or posterior not in POSTERIORS:
            raise InputDataError(
                f"Expected `posterior` to be one of {list(POSTERIORS)}, got {posterior!r}."
            )
        self.posterior = posterior
        self.state_kernel = state_kernel
        self.time_limit = (
            None if time_limit is None else check_int(time_limit, "time_limit", minimum=1)
        )
        self.warm_start = warm_start
        self._warm: tuple | None = None  # (batch shape, width, [state dict per entry])
        self.discount = check_discount(discount)
        self._metric = None if fisher is None else check_fisher(fisher)
        self.damping = check_real(damping, "damping", minimum=0.0, strict=True)
        self.fit_size = check_int(fit_size, "fit_size", minimum=2)
        self.max_exact = check_int(max_exact, "max_exact", minimum=2)
        self.num_inducing = check_int(num_inducing, "num_inducing", minimum=1)
        self.sparsify = check_sparsify(sparsify)
        self.max_iterations = check_int(max_iterations, "max_iterations", minimum=0)
        #: the fitted hyperparameters of the last estimate, one dict per batch entry
        self.hyperparameters: list[dict[str, float]] = []

    @property
    def fisher(self) -> MetricLike | None:
        return None if self._metric is None else self._metric.operator

    def state_dict(self) -> dict:
        """What one call leaves for the next: with ``warm_start``, the hyperparameters it fitted
        per batch entry (torch's protocol, so that :func:`bq.pg.optimize` checkpoints it)."""
        if self._warm is None:
            return {"warm": None}
        batch, width, fitted = self._warm
        return {"warm": {"batch": list(batch), "width": width, "entries": list(fitted)}}

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned."""
        warm = state.get("warm", ()) if isinstance(state, dict) else ()
        if warm is not None and not (
            isinstance(warm, dict) and {"batch", "width", "entries"} <= warm.keys()
        ):
            raise InputDataError(
                "Expected `state` from BayesianActorCritic.state_dict() ({'warm': None or "
                f"{{'batch', 'width', 'entries'}}}}), got {state!r:.200}."
            )
        if warm is None:
            self._warm = None
            return
        self._warm = (torch.Size(warm["batch"]), int(warm["width"]), list(warm["entries"]))

    def estimate_steps(
        self, steps: StepBatch, *, fisher: MetricLike | None = None
    ) -> GradientPosterior:
        if not isinstance(steps, StepBatch):
            raise UnsupportedError(
                f"Expected `steps` to be a bq.pg.StepBatch, got {type(steps).__name__}."
            )
        metric = check_fisher(fisher, like=steps.scores) if fisher is not None else self._metric
        n = steps.num_parameters
        if metric is not None:
            metric = metric.to(steps.scores.dtype, steps.scores.device)
            if metric.n != n:
                raise InputDataError(
                    f"Expected `fisher` of size {n} x {n} for scores of {n} parameters, got "
                    f"{metric.n} x {metric.n}."
                )
        batch = steps.batch_shape
        if metric is not None and metric.batch_shape not in (torch.Size(), batch):
            raise InputDataError(
                f"Expected `fisher` with no batch dimensions or the steps' batch {tuple(batch)}, "
                f"got batch {tuple(metric.batch_shape)}."
            )
        if metric is None:
            metric = as_metric(damped_step_fisher(steps, self.damping, self.discount))
        mask = steps.weights > 0
        if self.posterior == "deshrunk":  # refuses fewer than MIN_EPISODES episodes
            episode_degrees_of_freedom(steps.num_paths)
        largest = int(mask.flatten(-2).sum(-1).max())
        sparse = self.sparsify is not None or largest > self.max_exact
        self.hyperparameters = []
        width = steps.observations.shape[-1]
        starts = None
        if self.warm_start and self._warm is not None and self._warm[:2] == (batch, width):
            starts = self._warm[2]
        fitted, parts = [], []
        weights = torch.zeros_like(steps.weights)
        for k, (index, entry) in enumerate(self._entries(steps)):
            m = metric_at(metric, index)
            start = None if starts is None else starts[k]
            *part, coefficients, state = self._one(entry, m, sparse, start)
            weights[index][mask[index]] = coefficients
            fitted.append(state)
            parts.append((*part, part[2] * m.diagonal()))
        self._warm = (batch, width, fitted) if self.warm_start else None
        return _assemble(batch, parts, metric, steps.num_paths).with_step_weights(weights)

    def _entries(self, steps: StepBatch):
        """``(index, _Entry)`` for each batch entry: the steps that happened, flattened."""
        returns_to_go = steps.returns_to_go(self.discount)
        mask = steps.weights > 0
        times = torch.arange(steps.scores.shape[-2], dtype=steps.scores.dtype, device=mask.device)
        times = times.expand(*steps.observations.shape[:-1])
        episodes = torch.arange(mask.shape[-2], device=mask.device).unsqueeze(-1)
        episodes = episodes.expand(mask.shape[-2:])
        lengths = mask.sum(-1)  # batch x M
        for index in itertools.product(*(range(b) for b in steps.batch_shape)):
            keep = mask[index]
            yield (
                index,
                _Entry(
                    scores=steps.scores[index][keep],
                    observations=steps.observations[index][keep],
                    targets=returns_to_go[index][keep],
                    times=times[index][keep],
                    truncated=self.time_limit is not None
                    and bool((lengths[index] >= self.time_limit).any()),
                    episodes=episodes[keep],
                ),
            )

    # --- one batch entry ----------------------------------------------------------------------
    def _one(self, entry: _Entry, metric: Metric, sparse: bool, start: dict | None):
        x, y = _standardised(entry.observations), entry.targets
        if entry.truncated:  # the steps left as one more input (standardised: H - t ~ -t)
            left = self.time_limit - entry.times.unsqueeze(-1)
            x = torch.cat([x, _standardised(left)], dim=-1)
        y_mean, y_std = y.mean(), y.std() if y.numel() > 1 else y.new_tensor(0.0)
        y_std = torch.where(y_std > 0, y_std, torch.ones_like(y_std))
        y = (y - y_mean) / y_std
        total = y.shape[0]
        fit_index = _evenly_spaced(total, min(total, self.fit_size), y.device)
        with on_device(x.device):  # the fit's modules are built on the steps' device
            gp = _Hyperparameters(self.state_kernel, x, metric, entry, fit_index)
        if start is not None and _same_shapes(start, gp.state_dict()):
            gp.load_state_dict(start)
        gp.fit(x, y, fit_index, self.max_iterations)
        self.hyperparameters.append(gp.describe())
        with torch.no_grad():
            if not sparse:
                mean, root, alpha, coefficients = gp.exact_posterior(x, y)
                size = None
            else:
                index = self._dictionary(gp, x, entry.scores)
                mean, root, alpha, coefficients = gp.sparse_posterior(x, y, index)
                size = index.numel()
            df = None
            if self.posterior == "deshrunk":
                mean, root, df, shrinkage = _deshrunk(mean, root, alpha, gp, entry)
                coefficients = coefficients / shrinkage
                self.hyperparameters[-1]["shrinkage"] = float(shrinkage)
        scale = gp.fisher_scale * y_std**2
        state = {k: v.detach().clone() for k, v in gp.state_dict().items()}
        return mean * y_std, root * y_std, scale, size, df, coefficients * y_std, state

    def _dictionary(self, gp: _Hyperparameters, x: Tensor, scores: Tensor) -> Tensor:
        total = x.shape[0]
        if self.sparsify is None:
            return _evenly_spaced(total, min(total, self.num_inducing), x.device)
        with on_device(x.device):
            joint = _JointKernel(gp, x.shape[-1])
        z = torch.cat([x, scores], dim=-1)
        index = ald_dictionary(joint, z, self.sparsify, max_size=self.num_inducing)
        if index.numel() == 0:
            raise NumericalError("The ALD dictionary of the steps is empty (all-zero kernel).")
        return index


class _Entry:
    """The steps of one batch entry that happened, flattened (``episodes``: each step's)."""

    def __init__(self, scores, observations, targets, times, truncated, episodes):
        self.scores, self.observations, self.targets = scores, observations, targets
        self.times, self.truncated, self.episodes = times, truncated, episodes


def _deshrunk(mean: Tensor, root: Tensor, alpha: Tensor, gp, entry: _Entry):
    """The de-shrunk mean, the episodes' covariance root (``n x M``), the degrees of freedom and
    the shrinkage of one entry, in standardised units (:mod:`bq.pg.episode_covariance`)."""
    s = gp.fisher_scale
    count = int(entry.episodes.max()) + 1  # every episode has a step (StepBatch checks)
    df = episode_degrees_of_freedom(count)
    shrinkage = shrinkage_along_mean(mean, root, s, gp.metric)
    terms = episode_terms(entry.scores, s * alpha, entry.episodes, count)
    return mean / shrinkage, episode_root(terms, shrinkage, df), df, shrinkage


class _Hyperparameters(torch.nn.Module):
    """State kernel, Fisher scale, noise and constant mean of one fit, in standardised units."""

    def __init__(self, state_kernel, x: Tensor, metric: Metric, entry, fit_index: Tensor):
        super().__init__()
        d = x.shape[-1]
        if state_kernel is None:
            state_kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=d))
            state_kernel.base_kernel.lengthscale = 1.0
            state_kernel.outputscale = 0.5
        self.state = copy.deepcopy(state_kernel).to(dtype=x.dtype, device=x.device)
        self.metric, self.entry = metric, entry
        self.scores = entry.scores
        # the Fisher kernel's unit: its mean diagonal on the fitted steps (on all, if zero there)
        diag = metric.inv_quad(entry.scores[fit_index]).mean()
        if not bool(diag > 0):
            diag = metric.inv_quad(entry.scores).mean()
        if not bool(diag > 0):
            raise InputDataError(
                "The per-step `scores` are all zero (or underflow): the Fisher kernel is zero "
                "on every step, and the steps say nothing of the gradient."
            )
        self.fisher_unit = diag  # s_F = exp(raw) / mean diag(K_F)
        self.raw_fisher = torch.nn.Parameter(_unbounded(0.5, x.dtype))
        self.raw_white = torch.nn.Parameter(_unbounded(0.1, x.dtype))
        self.constant = torch.nn.Parameter(torch.zeros((), dtype=x.dtype))

    @property
    def fisher_scale(self) -> Tensor:
        return self._fisher().detach()

    def _fisher(self) -> Tensor:
        return _bounded(self.raw_fisher) / self.fisher_unit

    def _white(self) -> Tensor:
        return _bounded(self.raw_white) + NOISE_FLOOR

    def noise_matrix(self, index: Tensor) -> Tensor:
        """White noise on the returns to go of the steps ``index``."""
        return self._white() * torch.eye(
            index.numel(), dtype=self.raw_white.dtype, device=self.raw_white.device
        )

    def state_gram(self, x1: Tensor, x2: Tensor | None = None) -> Tensor:
        return to_dense(self.state(x1, x1 if x2 is None else x2))

    def kernel(self, x: Tensor, fisher_gram: Tensor) -> Tensor:
        return self.state_gram(x) + self._fisher() * fisher_gram

    def fit(self, x: Tensor, y: Tensor, index: Tensor, iterations: int) -> None:
        if iterations == 0:
            return
        x, y = x[index], y[index]
        fisher_gram = self.metric.gram(self.scores[index])
        params = [p for p in self.parameters() if p.requires_grad]
        optimizer = torch.optim.LBFGS(
            params, lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe"
        )

        last = [torch.nn.utils.parameters_to_vector(params).detach().clone()]

        def closure():
            optimizer.zero_grad()
            loss = self._negative_mll_backward(x, fisher_gram, y, index)
            if bool(torch.isfinite(loss)):
                last[0] = torch.nn.utils.parameters_to_vector(params).detach().clone()
            return loss

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            try:
                optimizer.step(closure)
            except NumericalError:  # a trial point of the line search: back to the last good one
                with torch.no_grad():
                    torch.nn.utils.vector_to_parameters(last[0], params)
        for p in self.parameters():
            if not bool(torch.isfinite(p).all()):
                raise NumericalError(
                    "The actor-critic's marginal-likelihood fit diverged; give fewer, "
                    "better-scaled observations."
                )

    def _negative_mll_backward(self, x, fisher_gram, y, index) -> Tensor:
        r"""The negative log marginal likelihood per observation, its gradient accumulated.

        :math:`\partial L / \partial K = \frac12 (K^{-1} - \alpha \alpha^\top) / T` in
        closed form, then one backward pass through the kernel's construction only (autograd
        through the Cholesky factorisation costs several times more).
        """
        cov = self.kernel(x, fisher_gram) + self.noise_matrix(index)
        total = y.shape[0]
        with torch.no_grad():
            chol = cholesky(cov.detach(), name="actor-critic kernel matrix plus noise")
            centred = y - self.constant
            alpha = torch.cholesky_solve(centred.unsqueeze(-1), chol).squeeze(-1)
            loss = 0.5 * ((centred * alpha).sum() + 2 * chol.diagonal().log().sum()) / total
            weight = 0.5 * (torch.cholesky_inverse(chol) - alpha.outer(alpha)) / total
        surrogate = (weight * cov).sum() - alpha.sum() / total * self.constant
        surrogate.backward()
        return loss + 0.5 * math.log(2 * math.pi)

    def describe(self) -> dict[str, float]:
        out = {
            "fisher_scale": float(self.fisher_scale),
            "white_noise": float(self._white().detach()),
            "constant_mean": float(self.constant.detach()),
        }
        for name, param in self.state.named_parameters():
            value = _constrained(self.state, name, param)
            out[f"state.{name.replace('raw_', '')}"] = value.detach().flatten().tolist()
        return out

    def exact_posterior(self, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Mean, root ``B`` (covariance :math:`s G - B B^\\top`), the dual coefficients and the
        mean's weights of the steps' scores (``mean = scores^T weights``)."""
        s, scores = self.fisher_scale, self.scores
        everything = torch.arange(x.shape[0])
        cov = self.kernel(x, self.metric.gram(scores)) + self.noise_matrix(everything)
        centred = (y - self.constant.detach()).unsqueeze(-1)
        try:
            chol = cholesky(cov.detach(), name="actor-critic kernel matrix plus noise")
        except NumericalError:  # the Fisher kernel's solves rounded it indefinite
            alpha, root = _eigen_solves(cov.detach(), centred, scores)
        else:
            alpha = torch.cholesky_solve(centred, chol).squeeze(-1)
            root = torch.linalg.solve_triangular(chol, scores, upper=False).mT  # n x T
        mean = s * (scores.mT @ alpha)
        return mean, s * root, alpha, s * alpha

    def sparse_posterior(self, x, y, index) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        r"""Subset of regressors on the dictionary ``index`` (journal Proposition 7).

        With :math:`A = K_{mm} + K_{mT} K_{Tm} / \sigma^2`: mean
        :math:`s_F U_m^\top A^{-1} K_{mT} (y - m) / \sigma^2` and covariance
        :math:`s_F G - s_F^2 U_m^\top (K_{mm}^{-1} - A^{-1}) U_m`, with ``K_mm`` ridged by
        :data:`INDUCING_JITTER` times its mean diagonal. Computed in the stable form of sparse
        GP regression: :math:`K_{mm} = L L^\top`, :math:`Q = L^{-1} K_{mT}` and
        :math:`B = I + Q Q^\top / \sigma^2 = V \Lambda V^\top` (eigenvalues at least 1), so
        that :math:`A^{-1} = L^{-\top} B^{-1} L^{-1}` and
        :math:`K_{mm}^{-1} - A^{-1} = L^{-\top} V (I - \Lambda^{-1}) V^\top L^{-1}`. The dual
        coefficients of the steps are their residuals after the fit over the noise,
        :math:`(y - m - K_{Tm} \beta) / \sigma^2` with
        :math:`\beta = A^{-1} K_{mT} (y - m) / \sigma^2` (the exact ones when every step is in
        the dictionary). The mean's weights of the steps' scores are :math:`s_F \beta` on the
        dictionary's steps, zero elsewhere.
        """
        s, scores = self.fisher_scale, self.scores
        u_m = scores[index]
        k_mt = self.state_gram(x[index], x).detach() + s * self.metric.gram(scores, u_m).mT
        # K_mm from whitened scores, positive semi-definite by construction: taken from K_mT,
        # the rounding of the solves with G can leave it indefinite
        w_m = self.metric.whiten(u_m)
        k_mm = self.state_gram(x[index]).detach() + s * (w_m @ w_m.mT)
        k_mm = 0.5 * (k_mm + k_mm.mT)
        # a relative ridge on K_mm, as inducing-point methods take: the dictionary's steps are
        # as close as their states and scores, and K_mm is only as well conditioned as that
        k_mm = k_mm + INDUCING_JITTER * k_mm.diagonal().mean() * torch.eye(
            index.numel(), dtype=k_mm.dtype, device=k_mm.device
        )
        solve, solve_t = _root_solves(k_mm)
        noise = self._white().detach()
        q = solve(k_mt)  # m x T
        b = q @ q.mT / noise
        vals, vecs = torch.linalg.eigh(0.5 * (b + b.mT))
        vals = 1.0 + vals.clamp_min(0.0)  # the eigenvalues of B = I + Q Q^T / noise
        centred = y - self.constant.detach()
        r = vecs.mT @ (q @ centred) / noise
        weights = solve_t(vecs)  # L^-T V
        beta = weights @ (r / vals)
        mean = s * (u_m.mT @ beta)
        root = s * (u_m.mT @ (weights * (1.0 - 1.0 / vals).sqrt()))  # n x m
        alpha = (centred - k_mt.mT @ beta) / noise
        coefficients = torch.zeros_like(alpha)
        coefficients[index] = s * beta
        return mean, root, alpha, coefficients


def _eigen_solves(cov: Tensor, centred: Tensor, scores: Tensor) -> tuple[Tensor, Tensor]:
    """``(cov^-1 centred, U^T L^-T)`` of an exact posterior whose kernel matrix plus noise is
    not numerically positive definite even with jitter: from its eigendecomposition, the
    eigenvalues raised to :data:`INDUCING_JITTER` times the mean diagonal, with a warning (a
    training run goes on, as the dictionary's fallback does)."""
    inv_root, vecs = _clamped_inverse_root(cov, "kernel matrix plus noise")
    alpha = vecs @ (inv_root.square().unsqueeze(-1) * (vecs.mT @ centred))
    return alpha.squeeze(-1), (scores.mT @ vecs) * inv_root


def _clamped_inverse_root(matrix: Tensor, what: str) -> tuple[Tensor, Tensor]:
    """``(lambda^-1/2, V)`` of a symmetric ``matrix`` that is not numerically positive definite,
    its eigenvalues raised to :data:`INDUCING_JITTER` times its mean diagonal, with a warning
    naming it (``what``) and its smallest eigenvalue."""
    vals, vecs = torch.linalg.eigh(0.5 * (matrix + matrix.mT))
    floor = INDUCING_JITTER * matrix.diagonal().mean()
    warnings.warn(
        f"The actor-critic {what} {tuple(matrix.shape)} is indefinite (smallest eigenvalue "
        f"{float(vals.min()):.1e}, mean diagonal {float(matrix.diagonal().mean()):.1e}): its "
        f"eigenvalues were raised to {float(floor):.1e}.",
        NumericalWarning,
        stacklevel=5,
    )
    return vals.clamp_min(floor).rsqrt(), vecs


def _root_solves(k_mm: Tensor):
    """``(X -> L^-1 X, X -> L^-T X)`` for a square root ``L L^T = K_mm``: the Cholesky factor
    (with jitter if needed) or, where even that fails (a kernel evaluated at near-duplicate
    inputs with a tiny lengthscale rounds to an indefinite matrix), the eigendecomposition with
    the eigenvalues raised to :data:`INDUCING_JITTER` times the mean diagonal, with a warning."""
    try:
        chol = cholesky(k_mm, name="actor-critic kernel matrix of the dictionary")
    except NumericalError:
        inv_root, vecs = _clamped_inverse_root(k_mm, "kernel matrix of the dictionary")
        return (lambda m: inv_root.unsqueeze(-1) * (vecs.mT @ m)), (
            lambda m: vecs @ (inv_root.unsqueeze(-1) * m)
        )
    return (
        lambda m: torch.linalg.solve_triangular(chol, m, upper=False),
        lambda m: torch.linalg.solve_triangular(chol.mT, m, upper=True),
    )


def _bounded(raw: Tensor) -> Tensor:
    """A positive scale from an unconstrained parameter, within ``exp(+-LOG_RANGE)``: in
    standardised units nothing outside is meaningful, and L-BFGS cannot step to infinity."""
    return (LOG_RANGE * torch.tanh(raw / LOG_RANGE)).exp()


def _unbounded(value: float, dtype: torch.dtype) -> Tensor:
    """The parameter that :func:`_bounded` maps to ``value``."""
    return LOG_RANGE * torch.tensor(math.log(value) / LOG_RANGE, dtype=dtype).atanh()


class _JointKernel(Kernel):
    """The fitted actor-critic kernel on ``[standardised observation, score]`` rows (for ALD)."""

    def __init__(self, gp: _Hyperparameters, d: int) -> None:
        super().__init__()
        self._gp, self._d = [gp], d  # a list: not a submodule of this kernel

    def forward(self, x1, x2, diag: bool = False, **params):
        gp, d = self._gp[0], self._d
        s = gp.fisher_scale
        if diag:
            state = to_dense(gp.state(x1[..., :d], x2[..., :d], diag=True))
            fisher = (x1[..., d:] * gp.metric.solve(x2[..., d:].mT).mT).sum(-1)
            return state + s * fisher
        state = gp.state_gram(x1[..., :d], x2[..., :d])
        return state + s * gp.metric.gram(x1[..., d:], x2[..., d:])


def _constrained(module: torch.nn.Module, name: str, raw: Tensor) -> Tensor:
    *path, leaf = name.split(".")
    owner = module
    for part in path:
        owner = getattr(owner, part)
    constraint = getattr(owner, f"{leaf}_constraint", None)
    return constraint.transform(raw) if constraint is not None else raw


def _same_shapes(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(a[k].shape == b[k].shape for k in a)


def _standardised(x: Tensor) -> Tensor:
    mean = x.mean(0)
    std = x.std(0) if x.shape[0] > 1 else torch.ones_like(mean)
    std = torch.where(std > 0, std, torch.ones_like(std))
    return (x - mean) / std


def _evenly_spaced(total: int, num: int, device) -> Tensor:
    if num >= total:
        return torch.arange(total, device=device)
    return torch.linspace(0, total - 1, num, device=device).round().long().unique()


def _assemble(batch, parts, metric, num_paths) -> GradientPosterior:
    """The batch's posterior from each entry's ``(mean, root, scale, size, df, prior)``: the
    Gaussian process's (``df`` None) or the de-shrunk one (a root of the episodes' terms)."""
    means, roots, scales, sizes, dfs, priors = zip(*parts, strict=True)
    mean = torch.stack(means).reshape(*batch, -1)
    scale = torch.stack(scales).reshape(batch)
    prior = torch.stack(priors).reshape(*batch, -1)
    width = max(r.shape[-1] for r in roots)
    root = torch.stack([torch.nn.functional.pad(r, (0, width - r.shape[-1])) for r in roots])
    root = root.reshape(*batch, *root.shape[-2:])
    finite = [torch.isfinite(t).all() for t in (mean, root, scale, prior)]
    if not all(bool(f) for f in finite):
        raise NumericalError(
            "The actor-critic's posterior is not finite (scores or returns beyond the "
            "floating-point range)."
        )
    dictionary = None if sizes[0] is None else torch.tensor(sizes).reshape(batch)
    if dfs[0] is None:  # the Gaussian process's posterior, s G - B B^T
        cov = metric.scaled(scale).linear_operator() - LowRankRootLinearOperator(root)
        structure, df = (scale, root), None
    else:
        cov, structure = LowRankRootLinearOperator(root), None
        df = dfs[0]  # every entry has the batch's M episodes
    return GradientPosterior(
        mean,
        cov,
        metric,
        num_paths,
        prior,
        dictionary_size=dictionary,
        structure=structure,
        df=df,
    )
