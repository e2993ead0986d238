r"""Mountain car (journal section 8.2, Figure 8): the Bayesian actor-critic against Monte Carlo
policy gradient, in average steps to the goal against policy updates.

The application layer's wiring of :func:`tasks.mountain_car_task`, a softmax policy on the
journal's 16 Gaussian features (:class:`FeatureSoftmaxPolicy`) and ``bq.pg``:

* observations are the state mapped to the unit square; the policy computes the features itself,
  so the actor-critic's state kernel (a Gaussian of width :math:`\sigma_k = 1.3 \times 0.25`)
  acts on the state, as in the journal, and the policy on its features;
* MCPG is :class:`bq.pg.MonteCarlo` on the discounted path returns
  :math:`\sum_t \gamma^t r_t`; BAC is :class:`bq.pg.BayesianActorCritic` with ``discount =
  0.99``, its Fisher information the discounted empirical one (journal Algorithm 3);
* the step is the posterior mean times :math:`\beta_t = \beta_0 \beta_c / (\beta_c + t)`
  (:data:`LEARNING_RATES`, the journal's Table 5);
* every ``evaluate_every`` updates each run's policy is evaluated on ``evaluation_episodes``
  fresh episodes: the average number of steps to the goal, 200 for an episode that does not reach
  it.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import gpytorch
import torch
from torch import Tensor, nn

import bq
import tasks
from bq.exceptions import InputDataError
from bq.validation import check_generator
from policies import Policy
from tasks.mountain_car import GRID, KAPPA, grid_centres, grid_features

#: the estimators by name
ESTIMATORS = ("MCPG", "BAC")

#: the journal's Table 5: ``(beta_0, beta_c)`` per estimator and sample size ``M``
#: (``beta_c = inf``: a constant learning rate)
LEARNING_RATES = {
    "MCPG": {5: (0.025, math.inf), 10: (0.1, 100.0), 20: (0.2, 100.0), 40: (0.25, math.inf)},
    "BAC": {5: (0.025, math.inf), 10: (0.05, math.inf), 20: (0.1, math.inf), 40: (0.1, 250.0)},
}

#: the discount factor of the journal's mountain car
DISCOUNT = 0.99
#: the width of the actor-critic's Gaussian state kernel on the unit square (journal 8.2)
SIGMA_K = 1.3 * 0.25
#: the standard deviation of a uniform variable on [0, 1]: the actor-critic standardises its
#: state inputs, so a width of ``SIGMA_K`` on the unit square is ``SIGMA_K / UNIT_STD`` there
UNIT_STD = 1.0 / math.sqrt(12.0)


class FeatureSoftmaxPolicy(Policy):
    r"""The journal's mountain-car policy: a softmax over :math:`\phi(x, a)^\top \theta`.

    .. math::
        \mu(a_i \mid x) = \frac{\exp(\phi(x)^\top \theta_i)}{\sum_j \exp(\phi(x)^\top \theta_j)},

    with :math:`\phi(x)` the Gaussian features of the unit-square state :math:`x`
    (:func:`tasks.mountain_car.grid_features`) and :math:`\theta = (\theta_1, \theta_2,
    \theta_3)`, one block of ``K = 16`` weights per action (no bias), so that
    :math:`\phi(x, a_i)` is :math:`\phi(x)` in block ``i``. Scores in closed form:
    :math:`\nabla \log \mu(a \mid x) = (e_a - \mu(\cdot \mid x)) \otimes \phi(x)`.

    Args:
        num_actions: the number of actions (3).
        grid: the centres' coordinates on each axis of the unit square.
        kappa: the features' width.
        theta: the initial parameters (``num_actions * K``); default zero (the uniform policy).
    """

    def __init__(
        self, num_actions: int = 3, grid=GRID, kappa: float = KAPPA, theta: Tensor | None = None
    ) -> None:
        super().__init__()
        self.num_actions = int(num_actions)
        self.kappa = float(kappa)
        self.register_buffer("centres", grid_centres(grid))
        k = self.centres.shape[0]
        self.weight = nn.Parameter(torch.zeros(self.num_actions, k, dtype=torch.float64))
        if theta is not None:
            self.theta = theta

    def features(self, states: Tensor) -> Tensor:
        """``... x K`` features of ``... x 2`` unit-square states."""
        if not isinstance(states, Tensor) or states.dim() < 1 or states.shape[-1] != 2:
            got = tuple(states.shape) if isinstance(states, Tensor) else type(states).__name__
            raise InputDataError(f"Expected `states` of shape `... x 2`, got {got}.")
        return grid_features(states.to(self.weight.dtype), self.centres, self.kappa)

    def _log_softmax(self, states: Tensor) -> Tensor:
        return torch.log_softmax(self.features(states) @ self.weight.mT, -1)

    def log_prob(self, states: Tensor, actions: Tensor) -> Tensor:
        index = self._index(actions)
        return self._log_softmax(states).gather(-1, index.unsqueeze(-1)).squeeze(-1)

    def sample(self, states: Tensor, generator: torch.Generator | None = None) -> Tensor:
        check_generator(generator)
        with torch.no_grad():
            probs = self._log_softmax(states).exp()
            flat = probs.reshape(-1, self.num_actions)
            if flat.shape[0] == 0:
                return probs.new_zeros((*probs.shape[:-1], 1))
            draws = torch.multinomial(flat, 1, generator=generator)
        return draws.to(probs.dtype).reshape(*probs.shape[:-1], 1)

    def scores(self, states: Tensor, actions: Tensor) -> Tensor:
        index = self._index(actions)
        with torch.no_grad():
            phi = self.features(states)
            probs = torch.softmax(phi @ self.weight.mT, -1)
            onehot = nn.functional.one_hot(index, self.num_actions).to(probs.dtype)
            out = (onehot - probs).unsqueeze(-1) * phi.unsqueeze(-2)
        return out.flatten(-2)

    def _index(self, actions: Tensor) -> Tensor:
        if not isinstance(actions, Tensor) or actions.dim() < 1 or actions.shape[-1] != 1:
            got = tuple(actions.shape) if isinstance(actions, Tensor) else type(actions).__name__
            raise InputDataError(f"Expected `actions` of shape `... x 1` (indices), got {got}.")
        ok = (actions >= 0) & (actions < self.num_actions) & (actions == actions.round())
        if not bool(ok.all()):
            raise InputDataError(
                f"Expected `actions` to hold indices 0 .. {self.num_actions - 1}, got others."
            )
        return actions[..., 0].long()


def state_kernel() -> gpytorch.kernels.Kernel:
    r"""The actor-critic's Gaussian state kernel of width :math:`\sigma_k = 1.3 \times 0.25` on
    the unit square: an RBF kernel with the lengthscale fixed (not fitted) at
    ``SIGMA_K / UNIT_STD`` in the actor-critic's standardised units, its output scale fitted."""
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel())
    kernel.base_kernel.lengthscale = SIGMA_K / UNIT_STD
    kernel.base_kernel.raw_lengthscale.requires_grad_(False)
    kernel.outputscale = 1.0
    return kernel


def make_estimator(name: str, fit_iterations: int = 0):
    """``"MCPG"`` (:class:`bq.pg.MonteCarlo`) or ``"BAC"`` (:class:`bq.pg.BayesianActorCritic`
    with the journal's discount and :func:`state_kernel`).

    ``fit_iterations`` are the actor-critic's L-BFGS iterations on its marginal likelihood; with
    0 (the default) its hyperparameters stay at their initial values, fixed kernels as in the
    journal's experiment: state-kernel scale 1, Fisher-kernel scale 0.5 over the mean diagonal
    of the Fisher kernel, noise variance 0.1, all in units of the standardised returns to go.
    """
    if name == "MCPG":
        return bq.pg.MonteCarlo()
    if name == "BAC":
        return bq.pg.BayesianActorCritic(
            state_kernel(), discount=DISCOUNT, max_iterations=fit_iterations
        )
    raise InputDataError(f"Expected an estimator among {ESTIMATORS}, got {name!r}.")


@dataclass
class MountainCarSampler:
    """``bq.pg`` path sampler: one rollout of ``num_paths`` episodes per run (row of ``theta``),
    padded to a common length; path returns discounted by ``discount``, per-step samples kept
    (with the undiscounted rewards: the actor-critic discounts them itself)."""

    task: tasks.GymTask
    policy: FeatureSoftmaxPolicy
    discount: float = DISCOUNT

    def __call__(self, theta: Tensor, num_paths: int, generator) -> bq.pg.PathBatch:
        batches = []
        for row in theta:
            self.policy.theta = row
            paths = tasks.rollout(self.task, self.policy, num_paths, generator=generator)
            batches.append(
                bq.pg.StepBatch(paths.step_scores, paths.rewards, paths.observations, paths.mask)
            )
        steps = bq.pg.StepBatch.stack(batches)
        gamma = self.discount ** torch.arange(steps.horizon, dtype=steps.rewards.dtype)
        returns = (steps.rewards * steps.weights * gamma).sum(-1)
        return bq.pg.PathBatch(steps.path_scores, returns, None, steps)


@dataclass(frozen=True)
class MountainCarConfig:
    """The mountain-car experiment (journal Figure 8) at one sample size.

    The defaults are a reduced budget: 4 runs of 60 updates, evaluated every 20 updates on 200
    episodes (the journal: 100 runs of 500 updates, every 50 on 1000 episodes:
    :meth:`journal`). The default run took 217 s on one thread (the project's 2-core machine,
    loaded by other jobs: load average 3.3 to 4.6); MCPG 113 s, BAC 105 s.

    ``learning_rates`` maps an estimator to ``(beta_0, beta_c)``; by default the journal's
    Table 5 (:data:`LEARNING_RATES`), which covers ``sample_size`` 5, 10, 20, 40.
    """

    sample_size: int = 5
    runs: int = 4
    num_updates: int = 60
    evaluate_every: int = 20
    evaluation_episodes: int = 200
    seed: int = 0
    estimators: tuple[str, ...] = ESTIMATORS
    learning_rates: dict | None = None
    horizon: int = 200
    bac_fit_iterations: int = 0

    @classmethod
    def journal(cls, sample_size: int = 5, **kwargs) -> MountainCarConfig:
        """The journal's budget: 100 runs, 500 updates, 1000 evaluation episodes every 50."""
        full = {"runs": 100, "num_updates": 500, "evaluate_every": 50, "evaluation_episodes": 1000}
        return cls(sample_size=sample_size, **(full | kwargs))

    def rates(self, name: str) -> tuple[float, float]:
        """``(beta_0, beta_c)`` of the estimator ``name``."""
        if self.learning_rates is not None and name in self.learning_rates:
            beta0, betac = self.learning_rates[name]
            return float(beta0), float(betac)
        table = LEARNING_RATES.get(name, {})
        if self.sample_size not in table:
            raise InputDataError(
                f"The journal's Table 5 has no learning rate for {name} at `sample_size` "
                f"{self.sample_size} (it has {sorted(table)}); give `learning_rates`."
            )
        return table[self.sample_size]


def _check_config(config: MountainCarConfig) -> None:
    if not isinstance(config, MountainCarConfig):
        raise InputDataError(
            f"Expected `config` to be a MountainCarConfig, got {type(config).__name__}."
        )
    for name, minimum in (
        ("sample_size", 1),
        ("runs", 1),
        ("num_updates", 1),
        ("evaluate_every", 1),
        ("evaluation_episodes", 1),
        ("horizon", 1),
        ("bac_fit_iterations", 0),
    ):
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise InputDataError(f"Expected `{name}` an integer >= {minimum}, got {value!r}.")
    if not config.estimators or any(e not in ESTIMATORS for e in config.estimators):
        raise InputDataError(
            f"Expected `estimators` among {ESTIMATORS}, got {tuple(config.estimators)!r}."
        )
    for name in config.estimators:
        beta0, betac = config.rates(name)
        if not (math.isfinite(beta0) and beta0 > 0 and betac > 0):
            raise InputDataError(
                f"Expected the learning rates of {name} as beta_0 > 0 (finite) and beta_c > 0 "
                f"(inf for a constant rate), got ({beta0}, {betac})."
            )


def _schedule(betac: float) -> bq.pg.Schedule:
    return bq.pg.ConstantSchedule() if math.isinf(betac) else bq.pg.HarmonicSchedule(betac)


def _evaluation_points(config: MountainCarConfig) -> list[int]:
    points = list(range(0, config.num_updates + 1, config.evaluate_every))
    if points[-1] != config.num_updates:
        points.append(config.num_updates)
    return points


def steps_to_goal(task, policy, theta: Tensor, episodes: int, generator) -> Tensor:
    """The average episode length (steps to the goal, ``task.horizon`` where it is not reached)
    of each row of ``theta`` over ``episodes`` fresh episodes."""
    out = []
    for row in theta:
        policy.theta = row
        paths = tasks.rollout(task, policy, episodes, generator=generator, scores=False)
        out.append(paths.lengths.double().mean())
    return torch.stack(out)


def _train(config: MountainCarConfig, name: str, task, progress, done: int, total: int):
    """One estimator's runs: ``(points x runs)`` steps to goal at the evaluation points."""
    policy = FeatureSoftmaxPolicy()
    eval_policy = FeatureSoftmaxPolicy()
    sampler = MountainCarSampler(task, policy)
    points = _evaluation_points(config)
    # the same evaluation episodes (starts, action draws) for every estimator at a point
    eval_generator = torch.Generator().manual_seed(config.seed + 1)
    theta0 = torch.zeros(config.runs, policy.num_parameters, dtype=torch.float64)
    curve = [steps_to_goal(task, eval_policy, theta0, config.evaluation_episodes, eval_generator)]

    def callback(j, history):
        if (j + 1) in points:
            theta = history.theta[-1]
            curve.append(
                steps_to_goal(task, eval_policy, theta, config.evaluation_episodes, eval_generator)
            )
        history.gradient_covariance[-1] = history.gradient_covariance[-1].diagonal(dim1=-2, dim2=-1)
        if progress is not None:
            progress(done + j + 1, total, name)

    beta0, betac = config.rates(name)
    bq.pg.optimize(
        sampler,
        make_estimator(name, config.bac_fit_iterations),
        theta0,
        num_updates=config.num_updates,
        sample_size=config.sample_size,
        learning_rate=beta0,
        schedule=_schedule(betac),
        update=bq.pg.Conventional(),
        maximize=True,
        generator=torch.Generator().manual_seed(config.seed),
        callback=callback,
    )
    return torch.stack(curve)


def run(config: MountainCarConfig = MountainCarConfig(), progress=None) -> dict:
    """Average steps to the goal (mean and standard error over runs) at every evaluation point,
    per estimator; JSON-ready. ``progress(done, total, label)`` is called after every update.

    Every estimator starts from the uniform policy (``theta = 0``) and draws its training
    episodes from a generator seeded with ``seed`` (evaluation: ``seed + 1``).
    """
    _check_config(config)
    task = tasks.mountain_car_task(horizon=config.horizon, features=False)
    points = _evaluation_points(config)
    total = len(config.estimators) * config.num_updates
    out = {
        "task": "MountainCar-v0, uniform starts, unit-square state, 16 Gaussian features",
        "updates": points,
        "steps_to_goal": {},
        "stderr": {},
        "per_run": {},
        "learning_rates": {},
        "seconds": {},
    }
    for i, name in enumerate(config.estimators):
        start = time.perf_counter()
        curve = _train(config, name, task, progress, i * config.num_updates, total)
        out["seconds"][name] = time.perf_counter() - start
        runs = curve.shape[1]
        se = curve.std(1) / math.sqrt(runs) if runs > 1 else torch.full((len(points),), math.nan)
        out["steps_to_goal"][name] = curve.mean(1).tolist()
        out["stderr"][name] = se.tolist()
        out["per_run"][name] = curve.T.tolist()
        beta0, betac = config.rates(name)
        out["learning_rates"][name] = {
            "beta_0": beta0,
            "beta_c": None if math.isinf(betac) else betac,
        }
    out["config"] = asdict(config) | {
        "estimators": list(config.estimators),
        "discount": DISCOUNT,
        "grid": list(GRID),
        "kappa": KAPPA,
        "sigma_k": SIGMA_K,
    }
    if config.learning_rates is not None:
        out["config"]["learning_rates"] = {
            k: [v[0], None if math.isinf(v[1]) else v[1]] for k, v in config.learning_rates.items()
        }
    return out


def format_table(out: dict) -> str:
    """Average steps to the goal +- s.e. over runs, one row per evaluation point."""
    names = list(out["steps_to_goal"])
    cfg = out["config"]
    lines = [
        f"Mountain car, M = {cfg['sample_size']} episodes per update, {cfg['runs']} runs, "
        f"{cfg['evaluation_episodes']} evaluation episodes (steps to goal, limit "
        f"{cfg['horizon']})",
        "",
        "| updates | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for k, j in enumerate(out["updates"]):
        cells = [f"{out['steps_to_goal'][n][k]:.1f} +- {out['stderr'][n][k]:.1f}" for n in names]
        lines.append(f"| {j} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(out: dict, path: str) -> None:
    """Average steps to the goal against updates, error bars one standard error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, mean in out["steps_to_goal"].items():
        se = [0.0 if math.isnan(s) else s for s in out["stderr"][name]]
        ax.errorbar(out["updates"], mean, yerr=se, capsize=3, marker="o", ms=3, label=name)
    cfg = out["config"]
    ax.set_xlabel(f"number of updates (M = {cfg['sample_size']})")
    ax.set_ylabel("average steps to goal")
    ax.set_title(f"Mountain car, {cfg['runs']} runs")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
