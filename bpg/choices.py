"""The names of the gradient estimators, update rules and Fisher sources, in one table.

The command line offers these names (``bpg train --estimator``, ``--update``, ``--fisher``;
``bpg reproduce gym-gradient|gym-train --estimators``) and the experiments build from them
(:mod:`bpg.training` on the LQR, :mod:`bpg.gym_experiments` on gymnasium environments). Adding an
estimator or an update rule starts here. The module imports nothing heavy, so that the parser
and ``--help`` stay fast.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "DEFAULT_ESTIMATOR",
    "ESTIMATORS",
    "FISHER_SOURCES",
    "GYM_ADAM_RATE",
    "GYM_ESTIMATORS",
    "GYM_FALLBACK",
    "GYM_KL_RADIUS",
    "GYM_PRESETS",
    "GYM_STEP_LENGTHS",
    "GYM_UPDATES",
    "LQR_ESTIMATORS",
    "UPDATES",
    "Estimator",
    "GymPreset",
    "GymUpdate",
    "Update",
    "gym_default_rate",
    "gym_preset",
]


@dataclass(frozen=True)
class Estimator:
    """A gradient estimator by its command-line name.

    Attributes:
        name: The name on the command line and in configurations (``model1``).
        label: Its label in tables, figures and JSON (``Model 1``).
        cls: The name of its class in :mod:`bq.pg` (``Model1``).
        description: What it is, in words (for help and error messages).
        needs_fisher: Whether it takes a Fisher information (Models 1 and 2).
        needs_steps: Whether it needs per-step samples, which only gymnasium tasks give
            (the baseline and the actor-critic).
        updates: The update rules of the LQR it takes; ``None``: every one of :data:`UPDATES`.
    """

    name: str
    label: str
    cls: str
    description: str
    needs_fisher: bool = False
    needs_steps: bool = False
    updates: tuple[str, ...] | None = None


@dataclass(frozen=True)
class Update:
    """An update rule of the LQR by its command-line name.

    Attributes:
        name: The name on the command line (``natural``).
        algorithm: The journal's algorithm it is the step of (a key of
            ``bpg.training.ALGORITHMS``, whose Table 3 row gives its learning rates).
    """

    name: str
    algorithm: str


#: the estimators by command-line name, in the order of tables and of ``gym-gradient``'s default
ESTIMATORS: dict[str, Estimator] = {
    e.name: e
    for e in (
        Estimator(
            "mc",
            "MC",
            "MonteCarlo",
            "Monte Carlo policy gradient",  # the journal's MCPG
            updates=("conventional",),
        ),
        Estimator(
            "mc-baseline",
            "MC-baseline",
            "MonteCarloBaseline",
            "Monte Carlo policy gradient with a learned value baseline",
            needs_steps=True,
        ),
        Estimator("model1", "Model 1", "Model1", "Bayesian quadrature, Model 1", needs_fisher=True),
        Estimator("model2", "Model 2", "Model2", "Bayesian quadrature, Model 2", needs_fisher=True),
        Estimator(
            "bac", "BAC", "BayesianActorCritic", "the Bayesian actor-critic", needs_steps=True
        ),
    )
}

#: the update rules of the LQR by command-line name (gym tasks take normalised steps)
UPDATES: dict[str, Update] = {
    u.name: u
    for u in (
        Update("conventional", "BPG"),
        Update("natural", "BPNG"),
        Update("var", "BPG-var"),
        Update("snr", "BPG-snr"),
    )
}

#: where Models 1 and 2 take the LQR's Fisher information from: exact, Monte Carlo, model-based
FISHER_SOURCES: tuple[str, ...] = ("exact", "mc", "ml")

#: the estimators of the gymnasium experiments: all of them
GYM_ESTIMATORS: tuple[str, ...] = tuple(ESTIMATORS)

#: the estimators of the LQR: those that need no per-step samples
LQR_ESTIMATORS: tuple[str, ...] = tuple(n for n, e in ESTIMATORS.items() if not e.needs_steps)

#: the estimator of ``bpg train`` without ``--estimator``: on the LQR, and on a gym task
DEFAULT_ESTIMATOR: dict[str, str] = {"lqr": "model1", "gym": "bac"}

#: the step length of each estimator on gym tasks, the default of ``bpg train --learning-rate``
#: there (``bpg.gym_experiments.LEARNING_RATES``, where it says how they were chosen)
GYM_STEP_LENGTHS: dict[str, float] = {
    "mc": 0.1,
    "mc-baseline": 0.1,
    "model1": 0.1,
    "model2": 0.1,
    "bac": 0.1,
}

#: the KL radius of ``--update trust-region`` on gym tasks, the default of its ``--learning-rate``
GYM_KL_RADIUS = 0.01

#: the rate of ``--update adam`` on gym tasks, the default of its ``--learning-rate``: of 0.003
#: and 0.01 on CartPole-v1 (3 seeds, 60 updates of 10 episodes), 0.01 reached 475 first for
#: both REINFORCE with the baseline and the actor-critic (docs/environments.md)
GYM_ADAM_RATE = 0.01


#: the rate of ``--update clipped-surrogate`` on gym tasks (PPO's on Pendulum in the zoo)
GYM_SURROGATE_RATE = 1e-3


@dataclass(frozen=True)
class GymUpdate:
    """An update rule of gym tasks by its command-line name.

    Attributes:
        name: The name on the command line (``trust-region``).
        description: What it does, for the help.
        rate: What ``--learning-rate`` is under it (``KL radius``).
        record: What a run's ``history.json`` says of it.
        default_rate: The default of ``--learning-rate``; ``None``: the estimator's step length
            (:data:`GYM_STEP_LENGTHS`).
    """

    name: str
    description: str
    rate: str
    record: str
    default_rate: float | None = None


#: the update rules of gym tasks by command-line name, the first the default: a step of fixed
#: length along the estimate (``bpg.gym_experiments.NormalisedStep``), the natural gradient
#: scaled to a KL radius (``bq.pg.TrustRegion``), or Adam (``bq.pg.TorchOptimizer``)
GYM_UPDATES: dict[str, GymUpdate] = {
    u.name: u
    for u in (
        GymUpdate(
            "normalised",
            "steps of fixed length along the estimate",
            "step length",
            "NormalisedStep (step length = learning_rate), constant schedule",
        ),
        GymUpdate(
            "trust-region",
            "the natural gradient scaled to a KL radius",
            "KL radius",
            "TrustRegion (KL radius = learning_rate), constant schedule",
            GYM_KL_RADIUS,
        ),
        GymUpdate(
            "adam",
            "torch's Adam on the estimate",
            "Adam's rate",
            "TorchOptimizer(torch.optim.Adam, lr = learning_rate)",
            GYM_ADAM_RATE,
        ),
        GymUpdate(
            "clipped-surrogate",
            "epochs of Adam on PPO's clipped surrogate of the estimate's step weights",
            "Adam's rate",
            "ClippedSurrogate (Adam's rate = learning_rate, 10 epochs of minibatches of 64, "
            "clip 0.2)",
            GYM_SURROGATE_RATE,
        ),
    )
}


@dataclass(frozen=True)
class GymPreset:
    """What ``bpg train --task ID`` runs with on one environment, for the options not given.

    Attributes:
        estimator: The estimator (``--estimator``).
        update: The update rule (``--update``, a name of :data:`GYM_UPDATES`).
        learning_rate: Its step length, KL radius or rate (``--learning-rate`` under that rule;
            under another rule, that rule's default); ``None``: the rule's default for the
            estimator.
        sample_size: Episodes per update (``--sample-size``).
        discount: The discount of the per-step estimators' returns to go (``--discount``).
        measured: The measurement that chose it (docs/benchmarks.md).
        decay: Whether the rate falls linearly to zero over the run (``--decay``).
    """

    estimator: str
    update: str
    learning_rate: float | None
    sample_size: int
    discount: float = 1.0
    measured: str = ""
    decay: bool = False


#: the configuration of a gym task without a preset: the actor-critic's fixed-length steps
GYM_FALLBACK = GymPreset("bac", "normalised", None, 10, 1.0, "the first gym training, untuned")

#: the most updates of a gym training with a budget of environment steps and no ``--updates``
#: (``bpg train --env-steps``, ``bpg reproduce gym-train --env-steps``)
GYM_MAX_UPDATES = 10_000

#: the recommended configuration per environment, chosen by ``benchmarks/bench_rl.py``
#: (docs/benchmarks.md, "Policy optimisation against PPO"), the default of ``bpg train --task
#: ID``; other environments take :data:`GYM_FALLBACK`
GYM_PRESETS: dict[str, GymPreset] = {
    "CartPole-v1": GymPreset(
        "bac",
        "adam",
        0.01,
        5,
        1.0,
        "5 seeds, 1e5 steps: with the decay a median of 20,306 environment steps to 475 and 500 "
        "at the end, without it 21,624 and 411 (one seed fell), against 26,168 and 500 for PPO "
        "(zoo); of Adam's rates 0.005 to 0.02 at 5, 8 and 10 episodes per update (6e4 steps), "
        "the fastest that held 475",
        decay=True,
    ),
    "Acrobot-v1": GymPreset(
        "mc-baseline",
        "clipped-surrogate",
        GYM_SURROGATE_RATE,
        5,
        0.99,
        "5 seeds: REINFORCE with the baseline reached -100 on all, a median of 63,970 "
        "environment steps (PPO (zoo): 51,440), the actor-critic on 3 (122,747; two of its seeds "
        "stayed at -500, and 3 of 5 again without the time left in its state kernel); with "
        "Adam at 0.01 REINFORCE reached it on 3 of 5",
    ),
    "InvertedPendulum-v5": GymPreset(
        "mc-baseline",
        "clipped-surrogate",
        GYM_SURROGATE_RATE,
        5,
        0.99,
        "3 seeds, 1e5 steps: REINFORCE with the baseline reached 950 on all, a median of 34,781 "
        "environment steps (PPO (zoo): 18,921), the actor-critic on 2 (92,227); with Adam at "
        "0.01, decaying, REINFORCE on 2 (90,347) and the actor-critic on 1",
    ),
    "Pendulum-v1": GymPreset(
        "bac",
        "clipped-surrogate",
        GYM_SURROGATE_RATE,
        5,
        0.95,
        "5 seeds: 3 reached -200, a median of 92,400 environment steps, against 44,800 for PPO "
        "(zoo); Adam reached it on no seed (at 0.01 with 5 and 10 episodes per update and "
        "discounts 1 and 0.95 in 1e5 steps, at 0.01 and 0.03 with 3 episodes in 6e4); of the "
        "surrogate's rates 0.001 and 0.003 and discounts 0.9 and 0.95 on 3 seeds, this one "
        "reached it with 2; on 5 seeds discount 0.9 (PPO's) reached it on 2 and 10 episodes "
        "per update at 0.002 on none",
    ),
}


def gym_default_rate(update: str, estimator: str) -> float:
    """The default ``--learning-rate`` of the gym update rule ``update`` for ``estimator``: the
    rule's own (a KL radius, Adam's rate), or the estimator's step length
    (:data:`GYM_STEP_LENGTHS`) for the fixed-length step."""
    rate = GYM_UPDATES[update].default_rate
    return GYM_STEP_LENGTHS[estimator] if rate is None else rate


def gym_preset(env_id: str) -> GymPreset:
    """The preset of the gymnasium environment ``env_id`` (:data:`GYM_FALLBACK` without one)."""
    return GYM_PRESETS.get(env_id, GYM_FALLBACK)
