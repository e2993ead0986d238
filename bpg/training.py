"""Policy optimisation on the LQR: samplers, Fisher sources and the journal's algorithms.

This module wires ``tasks.LQR``, ``policies.BoundedLinearGaussianPolicy`` and ``bq.pg`` together
(the application layer). Each algorithm is an estimator, an update rule, a schedule, a Fisher
source and initial learning rates; :func:`run` optimises a batch of independent runs at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

import bq
import policies
import tasks
from bpg import choices
from bq.exceptions import InputDataError, UnsupportedError

#: the journal's optimum of the bounded LQR problem: lambda* ~ -0.92, sigma* = 0.001
OPTIMUM = 0.3067
SAMPLE_SIZES = (5, 10, 20, 40)

#: journal Table 3: initial learning rates (k1, k2) per algorithm and sample size
TABLE3_RATES = {
    "MCPG": {5: (0.01, 0.05), 10: (0.05, 0.05), 20: (0.05, 0.10), 40: (0.05, 0.10)},
    "BPG": {5: (0.01, 0.05), 10: (0.07, 0.10), 20: (0.15, 0.15), 40: (0.10, 0.30)},
    "BPNG": {5: (0.010, 0.005), 10: (0.010, 0.005), 20: (0.015, 0.005), 40: (0.015, 0.005)},
    "BPG-var": {5: (0.05, 0.05), 10: (0.10, 0.10), 20: (0.10, 0.15), 40: (0.15, 0.30)},
}


def policy_at(theta: Tensor) -> policies.BoundedLinearGaussianPolicy:
    """The bounded linear-Gaussian policies of a ``batch x 2`` parameter tensor ``(k1, k2)``."""
    return policies.BoundedLinearGaussianPolicy(theta[..., 0], theta[..., 1])


def initial_parameters(runs: int, generator: torch.Generator) -> Tensor:
    """Random initial ``(k1, k2) ~ N(0, I)`` per run: gain about -1 +- 0.45, std about 0.5."""
    return torch.randn(runs, 2, dtype=torch.float64, generator=generator)


@dataclass
class LQRSampler:
    """``bq.pg`` path sampler for the LQR under bounded linear-Gaussian policies."""

    task: tasks.LQR = field(default_factory=tasks.LQR)

    def __call__(self, theta: Tensor, num_paths: int, generator) -> bq.pg.PathBatch:
        paths = tasks.rollout(self.task, policy_at(theta), num_paths, generator=generator)
        return bq.pg.PathBatch(paths.scores, paths.returns, extras=paths)

    def expected_cost(self, theta: Tensor) -> Tensor:
        with torch.no_grad():
            return self.task.expected_return(policy_at(theta))

    def exact_fisher(self, theta: Tensor, batch: bq.pg.PathBatch) -> Tensor:
        return _regularised(self.task.fisher_information(policy_at(theta)).detach())

    def monte_carlo_fisher(self, theta: Tensor, batch: bq.pg.PathBatch) -> Tensor:
        """Per-step outer products of the scores of the same paths (unbiased, low variance)."""
        return _regularised(bq.pg.stepwise_fisher(batch.extras.step_scores))

    def model_fisher(self, theta: Tensor, batch: bq.pg.PathBatch) -> Tensor:
        """Maximum-likelihood dynamics fitted to the same paths, then the exact formula."""
        model = tasks.fit_lqr(batch.extras, self.task)
        return _regularised(model.fisher_information(policy_at(theta)).detach())


def _regularised(fisher: Tensor, relative: float = 1e-9) -> Tensor:
    """Add ``relative`` times the largest diagonal entry to the diagonal.

    Where the sigmoid parameterisation saturates (a learning rate too large sends ``k2`` far
    out), a component of the Fisher information underflows to zero and the matrix is singular;
    the gradient in that direction vanishes as well, so a tiny ridge changes nothing else.
    """
    diag = fisher.diagonal(dim1=-2, dim2=-1)
    ridge = relative * diag.amax(-1).clamp_min(torch.finfo(fisher.dtype).tiny)
    eye = torch.eye(fisher.shape[-1], dtype=fisher.dtype, device=fisher.device)
    return fisher + ridge[..., None, None] * eye


@dataclass(frozen=True)
class Algorithm:
    """A policy-gradient algorithm: how the gradient is estimated and how the step is taken."""

    name: str
    estimator: type[bq.pg.GradientEstimator] = bq.pg.Model1
    update: bq.pg.UpdateRule = bq.pg.Conventional()
    schedule: bq.pg.Schedule = bq.pg.HarmonicSchedule()
    fisher: str = "exact"  # exact | mc | ml
    rates_from: str | None = None  # the Table 3 row that gives its learning rates
    adaptive: bq.pg.AdaptiveSampleSize | None = None
    #: of a Bayesian estimator: the journal's "homoscedastic" (the algorithms of Table 3), or
    #: "heteroscedastic", "sandwich" (the library's default); ``None`` for Monte Carlo
    noise_model: str | None = "homoscedastic"

    def make_estimator(self) -> bq.pg.GradientEstimator:
        if self.noise_model is None:
            return self.estimator()
        return self.estimator(noise_model=self.noise_model)


_BPNG = Algorithm(
    "BPNG",
    update=bq.pg.Natural(scale_by_determinant=True),
    schedule=bq.pg.ConstantSchedule(),
    rates_from="BPNG",
)
_BPG = Algorithm("BPG", rates_from="BPG")

ALGORITHMS = {
    "MCPG": Algorithm("MCPG", estimator=bq.pg.MonteCarlo, rates_from="MCPG", noise_model=None),
    "BPG": _BPG,
    "BPNG": _BPNG,
    # the same algorithms with the Fisher information estimated from the paths (journal Fig. 4)
    "BPG-MC": replace(_BPG, name="BPG-MC", fisher="mc"),
    "BPG-ML": replace(_BPG, name="BPG-ML", fisher="ml"),
    "BPNG-MC": replace(_BPNG, name="BPNG-MC", fisher="mc"),
    "BPNG-ML": replace(_BPNG, name="BPNG-ML", fisher="ml"),
    "BPG-var": Algorithm("BPG-var", update=bq.pg.VarianceScaled(), rates_from="BPG-var"),
    "BPG-snr": Algorithm("BPG-snr", update=bq.pg.SignalToNoise(), rates_from="BPG"),
    "BPG-adaptive": replace(_BPG, name="BPG-adaptive", adaptive=bq.pg.AdaptiveSampleSize()),
}
# the covariance-aware algorithms with the calibrated (heteroscedastic) Model 1
for _name in ("BPG", "BPG-var", "BPG-snr", "BPG-adaptive"):
    ALGORITHMS[f"{_name}-het"] = replace(
        ALGORITHMS[_name], name=f"{_name}-het", noise_model="heteroscedastic"
    )
# ... and with the sandwich Model 1 (the library's default posterior, calibrated at every
# M >= 10 on the LQR), beside the journal's in Figures 3-5
for _name in (
    "BPG",
    "BPNG",
    "BPG-MC",
    "BPG-ML",
    "BPNG-MC",
    "BPNG-ML",
    "BPG-var",
    "BPG-snr",
    "BPG-adaptive",
):
    ALGORITHMS[f"{_name}-sw"] = replace(
        ALGORITHMS[_name], name=f"{_name}-sw", noise_model="sandwich"
    )
# BPG and BPG-var with the default Model 2 (c = n): homoscedastic, heteroscedastic, sandwich
for _name in ("BPG", "BPG-var"):
    ALGORITHMS[f"{_name}-M2"] = replace(
        ALGORITHMS[_name], name=f"{_name}-M2", estimator=bq.pg.Model2
    )
    ALGORITHMS[f"{_name}-M2-het"] = replace(
        ALGORITHMS[_name],
        name=f"{_name}-M2-het",
        estimator=bq.pg.Model2,
        noise_model="heteroscedastic",
    )
    ALGORITHMS[f"{_name}-M2-sw"] = replace(
        ALGORITHMS[_name], name=f"{_name}-M2-sw", estimator=bq.pg.Model2, noise_model="sandwich"
    )


def fisher_source(sampler: LQRSampler, algorithm: Algorithm, estimator):
    if not estimator.fisher_use.in_model:
        return sampler.exact_fisher  # only kept for natural steps
    return {
        "exact": sampler.exact_fisher,
        "mc": sampler.monte_carlo_fisher,
        "ml": sampler.model_fisher,
    }[algorithm.fisher]


@dataclass(frozen=True)
class RunConfig:
    """One algorithm at one sample size over ``runs`` independent runs."""

    algorithm: str | Algorithm = "BPG"
    sample_size: int = 10
    runs: int = 1000
    num_updates: int = 100
    seed: int = 0
    learning_rate: tuple[float, float] | None = None  # default: Table 3


#: the LQR's estimators, update rules (-> the algorithm of their Table 3 row) and Fisher sources,
#: by the command-line names of :mod:`bpg.choices`
ESTIMATORS = {n: getattr(bq.pg, choices.ESTIMATORS[n].cls) for n in choices.LQR_ESTIMATORS}
UPDATES = {name: update.algorithm for name, update in choices.UPDATES.items()}
FISHER_SOURCES = choices.FISHER_SOURCES


def build_algorithm(
    estimator: str, update: str = "conventional", fisher: str = "exact"
) -> Algorithm:
    """An algorithm from command-line choices (rates from the matching row of Table 3).

    Monte Carlo (``estimator="mc"``) is the journal's MCPG: conventional steps and no Fisher
    information; any other ``update`` with it raises :class:`~bq.exceptions.UnsupportedError`.
    """
    for name, value, allowed in (
        ("estimator", estimator, ESTIMATORS),
        ("update", update, UPDATES),
        ("fisher", fisher, FISHER_SOURCES),
    ):
        if value not in allowed:
            raise InputDataError(f"Expected `{name}` to be one of {list(allowed)}, got {value!r}.")
    if estimator == "mc":
        if update != "conventional":
            raise UnsupportedError(
                f"`update`={update!r} does not apply to `estimator`='mc': Monte Carlo policy "
                "gradient (MCPG) takes conventional steps."
            )
        return ALGORITHMS["MCPG"]
    base = ALGORITHMS[UPDATES[update]]
    return replace(
        base,
        name=f"{base.name}({estimator}, fisher={fisher})",
        estimator=ESTIMATORS[estimator],
        fisher=fisher,
    )


def learning_rate(algorithm: Algorithm, sample_size: int) -> tuple[float, float]:
    """Table 3's rates (the nearest tabulated sample size for other sizes)."""
    row, size = table3_entry(algorithm, sample_size)
    return TABLE3_RATES[row][size]


def table3_entry(algorithm: Algorithm, sample_size: int) -> tuple[str, int]:
    """The row and the column of Table 3 that give ``algorithm``'s rates at ``sample_size``:
    the algorithm's row, at the tabulated sample size nearest ``sample_size`` (the smaller of
    two equally near)."""
    row = algorithm.rates_from or algorithm.name
    return row, min(TABLE3_RATES[row], key=lambda m: abs(m - sample_size))


def run(
    config: RunConfig,
    *,
    rates: Tensor | None = None,
    checkpoint=None,
    checkpoint_every: int = 10,
    resume: bool = False,
    callback=None,
    fingerprint: dict | None = None,
) -> bq.pg.History:
    """Optimise ``config.runs`` independent LQR policies with one algorithm.

    ``rates`` (``runs x 2``) overrides the learning rates per run (used by the grid search).
    ``fingerprint`` describes the run in a checkpoint (by default :func:`fingerprint_of`); a
    resume from a checkpoint with another description raises
    :class:`~bq.exceptions.InputDataError`.
    """
    algorithm = (
        config.algorithm
        if isinstance(config.algorithm, Algorithm)
        else ALGORITHMS[config.algorithm]
    )
    sampler = LQRSampler()
    estimator = algorithm.make_estimator()
    generator = torch.Generator().manual_seed(config.seed)
    theta0 = initial_parameters(config.runs, generator)
    if rates is None:
        rates = torch.tensor(
            config.learning_rate or learning_rate(algorithm, config.sample_size),
            dtype=torch.float64,
        )
    size = config.sample_size
    if algorithm.adaptive is not None:  # the sample size is the budget cap of each update
        step = max(2, size // 4)
        # a heteroscedastic or sandwich (Student-t) posterior needs 3 paths
        first = max(step, 3) if algorithm.noise_model in ("heteroscedastic", "sandwich") else step
        size = bq.pg.AdaptiveSampleSize(
            initial=min(first, size), increment=step, max_paths=size, z=algorithm.adaptive.z
        )
    return bq.pg.optimize(
        sampler,
        estimator,
        theta0,
        num_updates=config.num_updates,
        sample_size=size,
        learning_rate=rates,
        schedule=algorithm.schedule,
        update=algorithm.update,
        fisher=fisher_source(sampler, algorithm, estimator),
        maximize=False,
        evaluate=sampler.expected_cost,
        generator=generator,
        checkpoint=checkpoint,
        checkpoint_every=checkpoint_every,
        resume=resume,
        fingerprint=fingerprint if fingerprint is not None else fingerprint_of(config, rates),
        callback=callback,
    )


def fingerprint_of(config: RunConfig, rates: Tensor) -> dict:
    """What a checkpoint of :func:`run` records of its configuration (plain values)."""
    algorithm = config.algorithm
    if isinstance(algorithm, Algorithm):
        algorithm = algorithm.name
    rates = rates.detach().cpu()
    return {
        "algorithm": algorithm,
        "sample_size": config.sample_size,
        "runs": config.runs,
        "seed": config.seed,
        "learning_rate": rates.tolist() if rates.numel() <= 8 else f"{rates.numel()} per-run rates",
    }


def progress_callback(progress, done: int, total: int, label: str):
    """A per-update ``callback`` for :func:`run` that reports ``progress(done, total, label)``
    (``done`` updates before this run); ``None`` without ``progress``."""
    if progress is None:
        return None
    progress(done, total, label)
    return lambda j, _: progress(done + j + 1, total, label)


QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


def summarize(history: bq.pg.History, per_run: bool = False) -> dict:
    """A compact record of a batched run: per update, statistics across the runs.

    For each recorded quantity (``theta``, ``expected_return``, ``gradient_mean``,
    ``gradient_covariance``, ``num_paths``) of shape ``T x runs x ...``: the ``mean``, its
    standard error ``stderr`` and the :data:`QUANTILES` across runs, each ``T x ...``. With
    ``per_run=True`` the full arrays (``History.to_dict``) are added under ``"per_run"``.
    """
    out: dict = {"completed": history.completed, "interrupted": history.interrupted}
    stats = {}
    for name, values in history.stacked().items():
        values = values.double().flatten(1, -1 - _event_dims(name))  # T x runs x event
        runs = values.shape[1]
        stderr = values.std(1) / math.sqrt(runs) if runs > 1 else torch.zeros_like(values[:, 0])
        q = torch.tensor(QUANTILES, dtype=torch.float64)
        stats[name] = {
            "mean": values.mean(1).tolist(),
            "stderr": stderr.tolist(),
            "quantiles": torch.quantile(values, q, dim=1).movedim(0, 1).tolist(),
        }
        out["runs"] = runs
    out["quantiles"] = list(QUANTILES)
    out["summary"] = stats
    if per_run:
        out["per_run"] = history.to_dict()
    return out


def _event_dims(name: str) -> int:
    return {"theta": 1, "gradient_mean": 1, "gradient_covariance": 2}.get(name, 0)
