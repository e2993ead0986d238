"""Policy optimisation against what RL users run: Stable-Baselines3's PPO with the
rl-baselines3-zoo hyperparameters, the project's Bayesian configuration and Monte Carlo under
the same optimiser, on the same seeds.

Run from the repository root on a quiet machine (``pip install -e ".[ppo,mujoco]"``; the
``mujoco`` extra only for InvertedPendulum-v5, InvertedDoublePendulum-v5 and Hopper-v5)::

    python benchmarks/bench_rl.py --envs CartPole-v1 --seeds 5      # one row of docs/benchmarks.md
    python benchmarks/bench_rl.py --quick                           # a smoke run (minutes)
    python benchmarks/bench_rl.py --envs Pendulum-v1 --json out.json --figures figures/
    python benchmarks/bench_rl.py --envs Hopper-v5 --seeds 3 --methods bayesian mc --update \\
        trust-region --rate 0.01 --episodes 10    # the two estimators under TRPO's step

Every method trains ``--seeds`` times (seeds 0, 1, ...) until it has run the environment's
budget of environment steps, one thread each, one after the other. Its learning curve is the
mean return of its last 10 training episodes against the environment steps at the end of each
episode (the criterion of RL papers and of Stable-Baselines3's logs); the script prints per method:

* the median environment steps to the threshold (``-`` when fewer than half of the seeds reach
  it; a seed that never reaches it counts as beyond the budget) and how many seeds reach it;
* the mean (over seeds) of that curve at fixed fractions of the budget;
* the environment steps per second of the whole training (sampling and learning);
* the median wall time to the threshold.

PPO is ``stable_baselines3.PPO`` with the zoo's ``hyperparams/ppo.yml`` entry for the
environment (:data:`ZOO_PPO`; the MuJoCo entries are the zoo's for the ``-v3`` tasks): its
learning-rate and clipping schedules are laid over the zoo's ``n_timesteps``, and training
stops at the budget. The project's methods run :func:`bpg.gym_experiments.train_estimator` with
one seed per run and ``env_steps`` as the budget, in the configuration that ``bpg train --task
ID`` takes by default on the environment (its preset, ``bpg.choices.GYM_PRESETS``), with the
actor-critic and with REINFORCE with the baseline (:func:`project_method`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import statistics
import time
import warnings
from pathlib import Path

import torch

#: the zoo's PPO hyperparameters (rl-baselines3-zoo, hyperparams/ppo.yml): keyword arguments of
#: ``stable_baselines3.PPO``, with ``n_envs``, ``normalize`` and ``n_timesteps`` beside them;
#: ``lin_X`` is a schedule falling linearly from X to 0 over ``n_timesteps``
ZOO_PPO = {
    "CartPole-v1": {
        "n_envs": 8, "n_timesteps": 1e5, "n_steps": 32, "batch_size": 256, "gae_lambda": 0.8,
        "gamma": 0.98, "n_epochs": 20, "ent_coef": 0.0, "learning_rate": "lin_0.001",
        "clip_range": "lin_0.2",
    },
    "Acrobot-v1": {
        "normalize": True, "n_envs": 16, "n_timesteps": 1e6, "n_steps": 256, "gae_lambda": 0.94,
        "gamma": 0.99, "n_epochs": 4, "ent_coef": 0.0,
    },
    "Pendulum-v1": {
        "n_envs": 4, "n_timesteps": 1e5, "n_steps": 1024, "gae_lambda": 0.95, "gamma": 0.9,
        "n_epochs": 10, "ent_coef": 0.0, "learning_rate": 1e-3, "clip_range": 0.2,
        "use_sde": True, "sde_sample_freq": 4,
    },
    "InvertedPendulum-v5": {
        "normalize": True, "n_envs": 1, "n_timesteps": 1e6, "batch_size": 64, "n_steps": 32,
        "gamma": 0.999, "learning_rate": 0.000222425, "ent_coef": 1.37976e-07, "clip_range": 0.4,
        "n_epochs": 5, "gae_lambda": 0.9, "max_grad_norm": 0.3, "vf_coef": 0.19816,
    },
    "InvertedDoublePendulum-v5": {
        "normalize": True, "n_envs": 1, "n_timesteps": 1e6, "batch_size": 512, "n_steps": 128,
        "gamma": 0.98, "learning_rate": 0.000155454, "ent_coef": 1.05057e-06, "clip_range": 0.4,
        "n_epochs": 10, "gae_lambda": 0.8, "max_grad_norm": 0.5, "vf_coef": 0.695929,
    },
    "Hopper-v5": {
        "normalize": True, "n_envs": 1, "n_timesteps": 1e6, "batch_size": 32, "n_steps": 512,
        "gamma": 0.999, "learning_rate": 9.80828e-05, "ent_coef": 0.00229519, "clip_range": 0.2,
        "n_epochs": 5, "gae_lambda": 0.99, "max_grad_norm": 0.7, "vf_coef": 0.835671,
        "policy_kwargs": {"log_std_init": -2, "ortho_init": False, "activation_fn": "relu",
                          "net_arch": {"pi": [256, 256], "vf": [256, 256]}},
    },
}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Environment:
    """An environment of the benchmark: its threshold (the mean return of the last 10 training
    episodes to reach: the env's ``reward_threshold`` where its spec has one, -200 for
    Pendulum-v1, whose spec has none) and its budget of environment steps."""

    threshold: float
    budget: int


ENVIRONMENTS = {
    "CartPole-v1": Environment(475.0, 100_000),
    "Acrobot-v1": Environment(-100.0, 300_000),
    "Pendulum-v1": Environment(-200.0, 100_000),
    "InvertedPendulum-v5": Environment(950.0, 300_000),
    "InvertedDoublePendulum-v5": Environment(9100.0, 300_000),
    "Hopper-v5": Environment(3800.0, 300_000),
}


@dataclasses.dataclass(frozen=True)
class ProjectMethod:
    """A configuration of :class:`bpg.gym_experiments.GymTrainConfig`: an estimator under an
    update rule at a rate (``None``: the rule's default)."""

    label: str
    estimator: str
    update: str
    rate: float | None = None
    sample_size: int = 10
    discount: float = 1.0
    uncertainty_rank: int = 0
    decay: bool = False


#: the update rules by name, as the table says them
RULES = {
    "normalised": "fixed step",
    "trust-region": "trust region",
    "adam": "Adam",
    "clipped-surrogate": "clipped surrogate",
}

#: the methods of the table: PPO, the project's configuration for the env, Monte Carlo under it
METHODS = ("ppo", "bayesian", "mc")


def project_method(env_id: str, which: str, **override) -> ProjectMethod:
    """The environment's preset (``bpg train --task ID``'s defaults, ``bpg.choices.gym_preset``)
    with the actor-critic (``which="bayesian"``) or with REINFORCE with the baseline under the
    same rule, rate, episodes per update and discount (``which="mc"``); ``override`` replaces
    fields of the preset (``update``, ``learning_rate``, ``sample_size``, ``discount``)."""
    from bpg import choices

    preset = dataclasses.replace(choices.gym_preset(env_id), **override)
    estimator = "bac" if which == "bayesian" else "mc-baseline"
    label = f"{'BAC' if which == 'bayesian' else 'MC-baseline'} + {RULES[preset.update]}"
    label += " (decaying)" if preset.decay else ""
    return ProjectMethod(
        label,
        estimator,
        preset.update,
        preset.learning_rate,
        preset.sample_size,
        preset.discount,
        decay=preset.decay,
    )


#: the last training episodes whose mean return is the learning curve
WINDOW = 10

#: the fractions of the budget at which the table reports the mean return
FRACTIONS = (0.25, 0.5, 1.0)


@dataclasses.dataclass
class Curve:
    """One training run: per episode, the environment steps and the wall seconds at its end
    and its return."""

    steps: list[float]
    seconds: list[float]
    returns: list[float]
    total_steps: int
    total_seconds: float

    def smoothed(self) -> list[float]:
        """The mean return of the last :data:`WINDOW` episodes (``nan`` before the
        :data:`WINDOW`-th)."""
        out = []
        for i in range(len(self.returns)):
            window = self.returns[max(0, i + 1 - WINDOW) : i + 1]
            out.append(sum(window) / len(window) if len(window) == WINDOW else math.nan)
        return out

    def first_reach(self, threshold: float, budget: int) -> tuple[float, float] | None:
        """``(steps, seconds)`` when the curve first reaches ``threshold`` within ``budget``."""
        for n, t, r in zip(self.steps, self.seconds, self.smoothed(), strict=True):
            if n > budget:
                return None
            if r >= threshold:
                return n, t
        return None

    def at(self, steps: float) -> float:
        """The curve at ``steps`` (its last value before; ``nan`` before it has one)."""
        value = math.nan
        for n, r in zip(self.steps, self.smoothed(), strict=True):
            if n > steps:
                break
            value = r
        return value


# --- PPO -----------------------------------------------------------------------------------------
def _schedule(value):
    """The zoo's ``lin_X`` as SB3's schedule of the remaining progress; a number as it is."""
    if isinstance(value, str) and value.startswith("lin_"):
        start = float(value[4:])
        return lambda remaining: remaining * start
    return value


def ppo_model(env_id: str, seed: int):
    """``stable_baselines3.PPO`` with the zoo's hyperparameters for ``env_id``, and its total
    timesteps (over which its schedules run)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    zoo = dict(ZOO_PPO[env_id])
    n_envs, normalize = zoo.pop("n_envs", 1), zoo.pop("normalize", False)
    total = int(zoo.pop("n_timesteps"))
    env = make_vec_env(env_id, n_envs=n_envs, seed=seed)
    if normalize:
        env = VecNormalize(env, gamma=zoo.get("gamma", 0.99))
    for key in ("learning_rate", "clip_range"):
        if key in zoo:
            zoo[key] = _schedule(zoo[key])
    if "policy_kwargs" in zoo:
        kwargs = dict(zoo["policy_kwargs"])
        kwargs["activation_fn"] = {"relu": torch.nn.ReLU}[kwargs["activation_fn"]]
        zoo["policy_kwargs"] = kwargs
    return PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **zoo), total


def run_ppo(env_id: str, seed: int, budget: int) -> Curve:
    """One PPO training of ``budget`` environment steps (the zoo's schedules over its own
    ``n_timesteps``, or over the budget where that is longer); the returns of its monitored
    episodes."""
    from stable_baselines3.common.callbacks import BaseCallback

    model, total = ppo_model(env_id, seed)
    curve = Curve([], [], [], 0, 0.0)
    start = time.perf_counter()

    class Record(BaseCallback):
        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    curve.steps.append(float(self.num_timesteps))
                    curve.seconds.append(time.perf_counter() - start)
                    curve.returns.append(float(info["episode"]["r"]))
            return self.num_timesteps < budget

    model.learn(total_timesteps=max(total, budget), callback=Record())
    curve.total_steps, curve.total_seconds = model.num_timesteps, time.perf_counter() - start
    return curve


# --- the project's -------------------------------------------------------------------------------
def run_project(env_id: str, method: ProjectMethod, seed: int, budget: int) -> Curve:
    """One training of the project's ``method`` until ``budget`` environment steps."""
    from bpg import gym_experiments as gym

    config = gym.GymTrainConfig(
        env=env_id,
        estimators=(method.estimator,),
        seeds=1,
        seed=seed,
        sample_size=method.sample_size,
        num_updates=100_000,
        learning_rate=method.rate,
        update=method.update,
        env_steps=budget,
        discount=method.discount,
        uncertainty_rank=method.uncertainty_rank,
        decay=method.decay,
    )
    ends: list[float] = []
    start = time.perf_counter()
    _, records = gym.train_estimator(
        config, method.estimator, callback=lambda *_: ends.append(time.perf_counter() - start)
    )
    total_seconds = time.perf_counter() - start
    returns, lengths = records["returns"][:, 0], records["lengths"][:, 0]  # updates x M
    steps = lengths.reshape(-1).double().cumsum(0)
    seconds = torch.tensor(ends, dtype=torch.float64).repeat_interleave(lengths.shape[-1])
    return Curve(
        steps.tolist(),
        seconds.tolist(),
        returns.reshape(-1).tolist(),
        int(steps[-1]),
        total_seconds,
    )


# --- the table -----------------------------------------------------------------------------------
def summary(curves: list[Curve], environment: Environment) -> dict:
    """What the table prints of one method's runs."""
    reached = [c.first_reach(environment.threshold, environment.budget) for c in curves]
    beyond = (math.inf, math.inf)
    steps = statistics.median(r[0] if r else beyond[0] for r in reached)
    wall = statistics.median(r[1] if r else beyond[1] for r in reached)
    at = {f: statistics.fmean(c.at(f * environment.budget) for c in curves) for f in FRACTIONS}
    return {
        "median_steps_to_threshold": None if math.isinf(steps) else steps,
        "median_seconds_to_threshold": None if math.isinf(wall) else wall,
        "steps_to_threshold": [r[0] if r else None for r in reached],
        "seeds_reaching": sum(r is not None for r in reached),
        "mean_return_at": {str(f): None if math.isnan(v) else v for f, v in at.items()},
        "steps_per_second": sum(c.total_steps for c in curves)
        / sum(c.total_seconds for c in curves),
    }


def steps_to_monte_carlos_final(runs: dict[str, list[Curve]], budget: int) -> dict | None:
    """DBQPG's measure: the median steps each method's curve needs to first reach Monte Carlo's
    final return (the mean over its seeds at the budget), ``None`` without a Monte Carlo row."""
    mc = next((label for label in runs if label.startswith("MC-baseline")), None)
    if mc is None:
        return None
    level = statistics.fmean(c.at(budget) for c in runs[mc])
    out = {"level": level}
    for label, curves in runs.items():
        reached = [c.first_reach(level, budget) for c in curves]
        steps = statistics.median(r[0] if r else math.inf for r in reached)
        out[label] = None if math.isinf(steps) else steps
    return out


def _cell(value, fmt: str) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else fmt % value


def format_table(env_id: str, environment: Environment, rows: dict[str, dict], seeds: int) -> str:
    fractions = " | ".join(f"return at {f * environment.budget:,.0f}" for f in FRACTIONS)
    lines = [
        f"{env_id}: threshold {environment.threshold:g} (mean of the last {WINDOW} training "
        f"episodes), budget {environment.budget:,} steps, {seeds} seeds",
        "",
        f"| method | median steps to threshold | seeds reaching it | {fractions} | steps/s | "
        "median wall s to threshold |",
        "|---" * (5 + len(FRACTIONS)) + "|",
    ]
    for label, row in rows.items():
        returns = " | ".join(_cell(v, "%.1f") for v in row["mean_return_at"].values())
        lines.append(
            f"| {label} | {_cell(row['median_steps_to_threshold'], '%.0f')} | "
            f"{row['seeds_reaching']}/{seeds} | {returns} | {row['steps_per_second']:.0f} | "
            f"{_cell(row['median_seconds_to_threshold'], '%.1f')} |"
        )
    return "\n".join(lines)


def plot(env_id: str, environment: Environment, runs: dict[str, list[Curve]], path: Path) -> None:
    """The learning curves (mean over seeds on a grid of steps, each seed's faintly)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    grid = np.linspace(0, environment.budget, 200)
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for (label, curves), color in zip(runs.items(), ("C0", "C1", "C2", "C3"), strict=False):
        values = np.array([[c.at(n) for n in grid] for c in curves])
        for row in values:
            ax.plot(grid, row, color=color, alpha=0.2, linewidth=0.8)
        with warnings.catch_warnings():  # steps before every seed's tenth episode: no mean
            warnings.simplefilter("ignore", RuntimeWarning)
            mean = np.nanmean(values, axis=0)
        ax.plot(grid, mean, color=color, label=label)
    ax.axhline(environment.threshold, color="grey", linestyle="--", linewidth=0.8)
    ax.set(xlabel="environment steps", ylabel=f"mean return of the last {WINDOW} episodes")
    ax.set_title(env_id)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --- main ----------------------------------------------------------------------------------------
def benchmark(
    env_id: str, seeds: int, budget: int | None, methods: tuple[str, ...], override: dict
) -> tuple:
    environment = ENVIRONMENTS[env_id]
    if budget is not None:
        environment = dataclasses.replace(environment, budget=budget)
    runs: dict[str, list[Curve]] = {}
    for which in methods:
        project = None if which == "ppo" else project_method(env_id, which, **override)
        label = "PPO (zoo)" if project is None else project.label
        runs[label] = []
        for seed in range(seeds):
            if project is None:
                curve = run_ppo(env_id, seed, environment.budget)
            else:
                curve = run_project(env_id, project, seed, environment.budget)
            runs[label].append(curve)
            print(
                f"  {env_id} {label} seed {seed}: {curve.total_steps} steps in "
                f"{curve.total_seconds:.1f} s, reached at "
                f"{curve.first_reach(environment.threshold, environment.budget)}",
                flush=True,
            )
    return environment, runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="+", default=list(ENVIRONMENTS), choices=ENVIRONMENTS)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--budget", type=int, default=None, help="steps (default: per env)")
    parser.add_argument(
        "--methods",
        nargs="+",
        default=list(METHODS),
        choices=METHODS,
        help="ppo, bayesian (the env's preset), mc (Monte Carlo under the preset's rule)",
    )
    parser.add_argument("--update", default=None, help="the project's rule (default: preset's)")
    parser.add_argument("--rate", type=float, default=None, help="its rate (default: preset's)")
    parser.add_argument("--episodes", type=int, default=None, help="episodes per update")
    parser.add_argument("--discount", type=float, default=None)
    parser.add_argument("--decay", action=argparse.BooleanOptionalAction, default=None)
    parser.add_argument("--quick", action="store_true", help="CartPole, 1 seed, 5000 steps")
    parser.add_argument("--json", default=None)
    parser.add_argument("--figures", default=None, help="folder for one figure per env")
    args = parser.parse_args()
    if args.quick:
        args.envs, args.seeds, args.budget = ["CartPole-v1"], 1, 5000
    given = {"update": args.update, "learning_rate": args.rate, "sample_size": args.episodes}
    given |= {"discount": args.discount, "decay": args.decay}
    override = {k: v for k, v in given.items() if v is not None}
    torch.set_num_threads(1)
    out = {"machine": platform.processor() or platform.machine(), "threads": 1, "envs": {}}
    for env_id in args.envs:
        environment, runs = benchmark(
            env_id, args.seeds, args.budget, tuple(args.methods), override
        )
        rows = {label: summary(curves, environment) for label, curves in runs.items()}
        print(format_table(env_id, environment, rows, args.seeds), flush=True)
        to_mc = steps_to_monte_carlos_final(runs, environment.budget)
        if to_mc is not None:
            cells = ", ".join(f"{k} {_cell(v, '%.0f')}" for k, v in to_mc.items() if k != "level")
            print(f"median steps to Monte Carlo's final return {to_mc['level']:.1f}: {cells}")
        out["envs"][env_id] = {"environment": dataclasses.asdict(environment), "methods": rows}
        out["envs"][env_id]["steps_to_monte_carlos_final"] = to_mc
        out["envs"][env_id]["curves"] = {
            label: [dataclasses.asdict(c) for c in curves] for label, curves in runs.items()
        }
        if args.figures:
            Path(args.figures).mkdir(parents=True, exist_ok=True)
            plot(env_id, environment, runs, Path(args.figures) / f"bench_rl_{env_id}.png")
    if args.json:
        Path(args.json).write_text(json.dumps(out, allow_nan=False, default=str))


if __name__ == "__main__":
    main()
