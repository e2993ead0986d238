r"""The actor-critic's de-shrunk posterior: its mean de-shrunk, its covariance from the episodes.

The Gaussian-process posterior of :class:`~bq.pg.BayesianActorCritic` is

.. math::
    g = s\, U^\top \alpha, \qquad \Sigma = s\, G - B B^\top, \qquad
    \alpha = (K + \sigma^2 I)^{-1} (y - m),

with :math:`\alpha` the dual coefficients of the steps. On few episodes its error is mostly
*shrinkage*: with one Fisher scale for every direction of a policy of thousands of parameters,
the mean is pulled towards zero by a common factor along its own direction, and the posterior
covariance, shaped by the isotropic prior, does not cover that bias. Two pieces address it
(``BayesianActorCritic(posterior="deshrunk")``; its mean is more accurate, its intervals are
not calibrated either: docs/calibration.md, "The actor-critic's intervals"):

* **The shrinkage along the mean.** In the prior's metric, the share of the prior variance along
  the mean's natural direction :math:`h = G^{-1} g` that the data removed,

  .. math::
      \hat\lambda = 1 - \frac{h^\top \Sigma h}{s\, h^\top G h}
                  = \frac{\lVert B^\top h \rVert^2}{s\, g^\top G^{-1} g} \in [0, 1],

  is the factor by which the posterior mean is shrunk along its own direction (for a ridge
  regression, :math:`h^\top (X^\top X + \rho I)^{-1} X^\top X h / h^\top h`). The de-shrunk mean
  is :math:`g / \hat\lambda`: its direction (and so its cosine to any vector) is the posterior
  mean's, its length is not shrunk.
* **The covariance of the episodes.** The mean is a sum over episodes,
  :math:`g = \sum_c t_c` with :math:`t_c = s \sum_{t \in c} u_t \alpha_t` (episode ``c``'s scores
  weighted by its dual coefficients, which are its residuals after the fit divided by the noise);
  as for Monte Carlo, whose terms are :math:`R_c u_c / M`, the covariance is that of a sum of
  :math:`M` exchangeable terms, :math:`\frac{M}{M - 1} \sum_c (t_c - \bar t)(t_c - \bar t)^\top`,
  divided by :math:`\hat\lambda^2` with the mean. Intervals are Student-t on the episodes'
  degrees of freedom :math:`\nu = M - 1` (at least :data:`MIN_DF`), and the covariance held is the
  t's: its scale matrix times :math:`\nu / (\nu - 2)`. It is a root of ``M`` columns, whatever
  the number of parameters.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from bq._metric import Metric
from bq.exceptions import InputDataError

__all__ = [
    "MIN_DF",
    "MIN_EPISODES",
    "episode_degrees_of_freedom",
    "episode_root",
    "episode_terms",
    "shrinkage_along_mean",
]

#: the fewest degrees of freedom of the intervals (a Student-t with a variance needs more than 2;
#: the sandwich noise model of Models 1 and 2 keeps the same floor)
MIN_DF = 3.0

#: the fewest episodes of a batch entry: two or fewer give no spread of the episodes' terms
MIN_EPISODES = 3


def shrinkage_along_mean(mean: Tensor, root: Tensor, scale: Tensor, metric: Metric) -> Tensor:
    r""":math:`\hat\lambda = \lVert B^\top G^{-1} g \rVert^2 / (s\, g^\top G^{-1} g)`, the
    posterior's shrinkage along its mean ``g`` (``n``) for the covariance :math:`s G - B B^\top`
    (``root`` ``B`` of size ``n x k``); 1 for a zero mean, and never below the smallest positive
    float (so that ``mean / shrinkage`` stays finite).

    Args:
        mean: the posterior mean ``g``, ``n``.
        root: ``B``, ``n x k``.
        scale: the Fisher scale ``s``, a 0-d tensor.
        metric: the Fisher information ``G`` of one problem.
    """
    h = metric.solve(mean.unsqueeze(-1)).squeeze(-1)
    energy = scale * (mean * h).sum()
    if not bool(energy > 0):
        return torch.ones((), dtype=mean.dtype, device=mean.device)
    removed = (root.mT @ h).square().sum()
    tiny = torch.finfo(mean.dtype).tiny
    return (removed / energy).clamp(tiny, 1.0)


def episode_terms(
    scores: Tensor, coefficients: Tensor, episodes: Tensor, num_episodes: int
) -> Tensor:
    r"""``num_episodes x n`` terms :math:`t_c = \sum_{t \in c} u_t \beta_t`.

    Args:
        scores: the steps' scores ``u_t``, ``T x n``.
        coefficients: their weights :math:`\beta_t = s \alpha_t`, ``T``.
        episodes: the episode of each step, ``T`` integers in ``[0, num_episodes)``.
        num_episodes: ``M``.
    """
    terms = torch.zeros((num_episodes, scores.shape[-1]), dtype=scores.dtype, device=scores.device)
    return terms.index_add_(0, episodes, scores * coefficients.unsqueeze(-1))


def episode_degrees_of_freedom(num_episodes: int) -> float:
    """:math:`\\nu = M - 1`, at least :data:`MIN_DF`; refuses fewer than :data:`MIN_EPISODES`."""
    if num_episodes < MIN_EPISODES:
        raise InputDataError(
            f"Expected `steps` with at least {MIN_EPISODES} episodes in each batch entry for "
            "the actor-critic's de-shrunk posterior (`posterior='deshrunk'`: the spread of the "
            f"episodes' terms is its covariance), got {num_episodes}; give more episodes or take "
            "`posterior='gp'`."
        )
    return max(float(num_episodes - 1), MIN_DF)


def episode_root(terms: Tensor, shrinkage: Tensor, df: float) -> Tensor:
    r"""``n x M`` root :math:`R` with :math:`R R^\top = \frac{\nu}{\nu - 2} \frac{M}{M - 1}
    \sum_c (t_c - \bar t)(t_c - \bar t)^\top / \hat\lambda^2`: the Student-t covariance of the
    de-shrunk mean ``terms.sum(0) / shrinkage`` for ``M x n`` episode ``terms``."""
    m = terms.shape[-2]
    factor = math.sqrt(m / (m - 1) * df / (df - 2.0))
    return (terms - terms.mean(-2, keepdim=True)).mT * (factor / shrinkage)
