"""Calibration of the gradient posteriors on gymnasium tasks: coverage against a reference.

For one environment, one fixed seeded MLP policy (:func:`bpg.gym_experiments.mlp_policy`),
several sample sizes and ``runs`` independent seeded repetitions, each estimator's nominal
marginal intervals (``posterior.interval(level)``, per gradient component) are checked against
a high-precision Monte Carlo reference gradient (:func:`bpg.gym_experiments.reference_gradient`),
together with the cosine of its mean to the reference and its relative mean squared error.

The reference is cached on disk (a ``.pt`` file keyed by the environment, the policy's seed and
architecture, the episodes and the seed), so that a second run does not pay for it again. Its
own standard error is reported beside the posterior standard deviations, and coverage is also
given with the interval widened by it (in quadrature): the fraction a calibrated posterior would
reach against a noisy reference.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

import bq
import tasks
from bpg import gym_experiments as gym
from bq.exceptions import InputDataError, NumericalError

__all__ = [
    "ESTIMATORS",
    "GymCalibrationConfig",
    "cached_reference",
    "format_gym_calibration",
    "gym_calibration",
    "reference_path",
]


def _bac(task: tasks.GymTask, **options) -> bq.pg.BayesianActorCritic:
    return bq.pg.BayesianActorCritic(discount=1.0, time_limit=task.horizon, **options)


class StudentT(bq.pg.GradientEstimator, needs_steps=True):
    """A step estimator's posterior with Student-t marginal intervals on ``M - 1`` degrees of
    freedom (``M`` episodes; at least 3): the same mean and scale, the t's covariance
    (the scale's times ``df / (df - 2)``)."""

    def __init__(self, estimator: bq.pg.GradientEstimator) -> None:
        self.estimator = estimator

    def estimate_steps(self, steps: bq.pg.StepBatch, *, fisher=None) -> bq.pg.GradientPosterior:
        post = self.estimator.estimate_steps(steps, fisher=fisher)
        df = max(float(steps.num_paths - 1), 3.0)
        cov = post.covariance_operator * (df / (df - 2.0))
        return bq.pg.GradientPosterior(post.mean, cov, post.fisher, post.num_paths, df=df)


#: the estimators compared: label -> factory(task)
ESTIMATORS = {
    "BAC": lambda task: gym.make_estimator("bac", task.horizon),
    "BAC (de-shrunk)": lambda task: _bac(task, posterior="deshrunk"),
    "MC-baseline": lambda task: gym.make_estimator("mc-baseline"),
    "MC-baseline (t)": lambda task: StudentT(gym.make_estimator("mc-baseline")),
}

#: the reference's episodes where the configuration leaves them open: 10^5 on CartPole-v1,
#: 2 x 10^4 elsewhere (Pendulum-v1's 200-step episodes run through ``SyncVectorEnv``)
REFERENCE_EPISODES = {"CartPole-v1": 100_000}
DEFAULT_REFERENCE_EPISODES = 20_000

#: the reference's chunks where the configuration leaves their size open
REFERENCE_CHUNKS = 20


@dataclass(frozen=True)
class GymCalibrationConfig:
    """The calibration experiment on one environment.

    Args:
        env: a registered gymnasium id.
        runs: independent repetitions ``R``; repetition ``r`` rolls out ``max(sample_sizes)``
            episodes from a generator seeded by ``(seed, r)`` and each sample size takes the
            first episodes of them.
        sample_sizes: episodes per estimate.
        estimators: labels of :data:`ESTIMATORS`.
        hidden_sizes: the MLP policy's hidden layers.
        policy_seed: the seed of the policy's initial weights.
        reference_episodes: the reference's episodes (``None``: :data:`REFERENCE_EPISODES`).
        reference_chunk: episodes per chunk of the reference (``None``: a twentieth of them,
            so that its standard error comes from the spread of 20 chunks).
        reference_seed: the seed of the reference's episodes.
        level: the nominal level of the intervals.
        seed: the seed of the repetitions.
        cache_dir: the folder of cached references (``None``: ``$BPG_CACHE``, else
            ``~/.cache/bpg``).
    """

    env: str = "CartPole-v1"
    runs: int = 50
    sample_sizes: tuple[int, ...] = (5, 10, 20, 50)
    estimators: tuple[str, ...] = ("BAC", "MC-baseline", "MC-baseline (t)")
    hidden_sizes: tuple[int, ...] = (32, 32)
    policy_seed: int = 0
    reference_episodes: int | None = None
    reference_chunk: int | None = None
    reference_seed: int = 0
    level: float = 0.9
    seed: int = 0
    cache_dir: str | None = None

    @property
    def episodes(self) -> int:
        """The reference's episodes."""
        if self.reference_episodes is not None:
            return self.reference_episodes
        return REFERENCE_EPISODES.get(self.env, DEFAULT_REFERENCE_EPISODES)

    @property
    def chunk(self) -> int:
        """Episodes per chunk of the reference."""
        if self.reference_chunk is not None:
            return self.reference_chunk
        return max(1, self.episodes // REFERENCE_CHUNKS)


def _check_config(config: GymCalibrationConfig) -> None:
    if not isinstance(config, GymCalibrationConfig):
        raise InputDataError(f"Expected a GymCalibrationConfig, got {type(config).__name__}.")
    gym.check_env_id(config.env)
    unknown = [name for name in config.estimators if name not in ESTIMATORS]
    if not config.estimators or unknown:
        raise InputDataError(
            f"Expected `estimators` among {list(ESTIMATORS)}, got {list(config.estimators)}."
        )
    if not isinstance(config.runs, int) or config.runs < 2:
        raise InputDataError(f"Expected `runs` an integer >= 2, got {config.runs!r}.")
    sizes = tuple(config.sample_sizes)
    if not sizes or not all(isinstance(m, int) and m >= 3 for m in sizes):
        raise InputDataError(f"Expected `sample_sizes` of integers >= 3, got {sizes}.")
    if not (isinstance(config.level, float) and 0.0 < config.level < 1.0):
        raise InputDataError(f"Expected `level` a float in (0, 1), got {config.level!r}.")
    if not isinstance(config.episodes, int) or config.episodes < 2 * config.chunk:
        raise InputDataError(
            f"Expected `reference_episodes` an integer of at least two chunks "
            f"({2 * config.chunk}), got {config.episodes!r}."
        )


# --- the reference --------------------------------------------------------------------------------
def reference_path(config: GymCalibrationConfig) -> Path:
    """The cache file of ``config``'s reference gradient."""
    folder = config.cache_dir or os.environ.get("BPG_CACHE") or Path.home() / ".cache" / "bpg"
    hidden = "x".join(str(h) for h in config.hidden_sizes) or "linear"
    name = (
        f"reference-{config.env}-mlp{hidden}-tanh-policy{config.policy_seed}-"
        f"{config.episodes}ep-chunk{config.chunk}-seed{config.reference_seed}.pt"
    )
    return Path(folder) / name


def cached_reference(config: GymCalibrationConfig, task=None, policy=None) -> dict:
    """``{"mean", "stderr", "episodes", "seconds", "cached", "path"}``: the reference gradient
    of ``config`` from its cache file, or computed (and the time it took recorded) and saved."""
    path = reference_path(config)
    if path.exists():
        stored = torch.load(path, weights_only=True)
        return stored | {"cached": True, "path": str(path)}
    task = gym.make_task(config.env) if task is None else task
    policy = (
        gym.mlp_policy(task, config.hidden_sizes, seed=config.policy_seed)
        if policy is None
        else policy
    )
    generator = torch.Generator().manual_seed(config.reference_seed)
    start = time.perf_counter()
    mean, stderr = gym.reference_gradient(task, policy, config.episodes, generator, config.chunk)
    seconds = time.perf_counter() - start
    if not bool(mean.abs().sum() > 0):
        raise NumericalError("The reference gradient is zero; cannot compare.")
    stored = {"mean": mean, "stderr": stderr, "episodes": config.episodes, "seconds": seconds}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(stored, tmp)
    tmp.replace(path)
    return stored | {"cached": False, "path": str(path)}


# --- the repetitions ------------------------------------------------------------------------------
def parameter_layers(policy) -> dict[str, slice]:
    """The policy's parameter tensors by name, as slices of the flat parameter vector (the order
    of the per-step scores)."""
    layers, start = {}, 0
    for name, param in policy.named_parameters():
        layers[name] = slice(start, start + param.numel())
        start += param.numel()
    return layers


def repetition_generator(seed: int, run: int) -> torch.Generator:
    """The generator of repetition ``run``: seeded from ``(seed, run)`` by
    ``numpy.random.SeedSequence``, so that repetitions are independent of each other and of how
    many there are."""
    word = np.random.SeedSequence((seed, run)).generate_state(1, dtype=np.uint64)[0]
    return torch.Generator().manual_seed(int(word) >> 1)


def score_posterior(post, ref: Tensor, ref_se: Tensor, level: float, layers: dict) -> dict:
    """Coverage of ``ref`` by the marginal intervals of ``post`` (plain and widened by the
    reference's standard error in quadrature), per layer too, and the mean's accuracy."""
    mean = post.mean.detach()
    lower, upper = post.interval(level)
    half = (upper - lower).detach() / 2
    std = post.stddev.detach()
    inside = (lower <= ref) & (ref <= upper)
    # the interval a calibrated posterior would need against a reference of standard error se
    unit = torch.where(std > 0, half / std, torch.zeros_like(half))
    widened = (mean - ref).abs() <= (half.square() + (unit * ref_se).square()).sqrt()
    error = mean - ref
    scale = mean.abs().max()
    cosine = (
        0.0 if scale == 0 else float((mean / scale) @ ref / ((mean / scale).norm() * ref.norm()))
    )
    ratio = torch.where(std > 0, ref_se / std, torch.full_like(std, math.inf))
    return {
        "coverage": float(inside.double().mean()),
        "coverage_widened": float(widened.double().mean()),
        "layers": {name: float(inside[sl].double().mean()) for name, sl in layers.items()},
        "cosine": cosine,
        "relative_se": float(error.square().sum() / ref.square().sum()),
        "mean_sq_z": float((error.square() / std.square().clamp_min(1e-300)).mean()),
        "se_to_std": float(ratio.median()),
    }


def _repetitions(config, task, policy, estimators: dict, ref: dict, progress) -> dict:
    """Every repetition: per estimator and sample size, the scores of :func:`score_posterior`
    (one dict per repetition) and the seconds spent."""
    sizes, layers = tuple(config.sample_sizes), parameter_layers(policy)
    tallies = {label: {m: [] for m in sizes} for label in estimators}
    seconds = {label: [0.0] * len(sizes) for label in estimators}
    for r in range(config.runs):
        paths = tasks.rollout(
            task, policy, max(sizes), generator=repetition_generator(config.seed, r)
        )
        for k, m in enumerate(sizes):
            steps = gym.step_batch(paths.first(m), task)
            for label, est in estimators.items():
                start = time.perf_counter()
                post = gym.estimate(est, steps)
                seconds[label][k] += time.perf_counter() - start
                tallies[label][m].append(
                    score_posterior(post, ref["mean"], ref["stderr"], config.level, layers)
                )
        if progress is not None:
            progress(r + 1, config.runs, f"repetition {r + 1}")
    return {"scores": tallies, "seconds": seconds}


def _mean_se(values) -> tuple[float, float]:
    t = torch.tensor(values, dtype=torch.float64)
    return t.mean().item(), t.std().item() / math.sqrt(t.numel())


def _summary(config, measured: dict, sizes) -> dict:
    """Means (and standard errors over repetitions) of every score, by label and size."""
    out = {
        key: {}
        for key in (
            "coverage",
            "coverage_stderr",
            "coverage_widened",
            "cosine",
            "cosine_stderr",
            "relative_mse",
            "relative_mse_stderr",
            "mean_sq_z",
            "se_to_std",
            "coverage_by_layer",
        )
    }
    for label, by_size in measured["scores"].items():
        runs = [by_size[m] for m in sizes]
        for key, name in (
            ("coverage", "coverage"),
            ("cosine", "cosine"),
            ("relative_mse", "relative_se"),
        ):
            pairs = [_mean_se([s[name] for s in rs]) for rs in runs]
            out[key][label] = [p[0] for p in pairs]
            out[f"{key}_stderr"][label] = [p[1] for p in pairs]
        for key in ("coverage_widened", "mean_sq_z"):
            out[key][label] = [_mean_se([s[key] for s in rs])[0] for rs in runs]
        out["se_to_std"][label] = [
            float(torch.tensor([s["se_to_std"] for s in rs]).median()) for rs in runs
        ]
        names = runs[0][0]["layers"]
        out["coverage_by_layer"][label] = {
            name: [_mean_se([s["layers"][name] for s in rs])[0] for rs in runs] for name in names
        }
    out["seconds"] = measured["seconds"]
    return out


def gym_calibration(config: GymCalibrationConfig = GymCalibrationConfig(), progress=None) -> dict:
    """Coverage of the nominal ``level`` marginal intervals, cosine and relative MSE of each
    estimator of ``config`` against a cached high-precision reference gradient.

    Returns ``{"env", "runs", "level", "num_parameters", "sample_sizes", "coverage": {label:
    [per size]}, "coverage_stderr", "coverage_widened", "coverage_by_layer": {label: {layer:
    [...]}}, "cosine", "cosine_stderr", "relative_mse", "relative_mse_stderr", "mean_sq_z",
    "se_to_std", "seconds", "reference": {"episodes", "seconds", "cached", "file", "norm",
    "stderr_relative", "stderr_median", "layer_norms"}, "config"}``: fractions and means over the
    repetitions (coverage over every gradient component and repetition), standard errors over
    repetitions; ``coverage_widened`` widens each interval by the reference's standard error in
    quadrature, and ``se_to_std`` is the median ratio of the reference's standard error to the
    posterior standard deviation. ``progress(done, total, label)`` is called after each
    repetition.
    """
    _check_config(config)
    task = gym.make_task(config.env)
    policy = gym.mlp_policy(task, config.hidden_sizes, seed=config.policy_seed)
    ref = cached_reference(config, task, policy)
    estimators = {label: ESTIMATORS[label](task) for label in config.estimators}
    sizes = tuple(config.sample_sizes)
    measured = _repetitions(config, task, policy, estimators, ref, progress)
    mean, se = ref["mean"], ref["stderr"]
    out = {
        "env": config.env,
        "runs": config.runs,
        "level": config.level,
        "num_parameters": policy.num_parameters,
        "sample_sizes": list(sizes),
    } | _summary(config, measured, sizes)
    layers = parameter_layers(policy)
    out["reference"] = {
        "episodes": ref["episodes"],
        "seconds": ref["seconds"],
        "cached": ref["cached"],
        "file": Path(ref["path"]).name,
        "norm": mean.norm().item(),
        "stderr_relative": (se.square().sum().sqrt() / mean.norm()).item(),
        "stderr_median": se.median().item(),
        "layer_norms": {name: mean[sl].norm().item() for name, sl in layers.items()},
    }
    out["config"] = asdict(config) | {
        "sample_sizes": list(sizes),
        "hidden_sizes": list(config.hidden_sizes),
        "estimators": list(config.estimators),
        "reference_episodes": config.episodes,
        "reference_chunk": config.chunk,
    }
    return out


def format_gym_calibration(out: dict) -> str:
    """Markdown tables: coverage (over all components, and over the layer that carries most of
    the reference gradient), cosine and relative MSE, mean +- standard error over repetitions."""
    sizes, ref = out["sample_sizes"], out["reference"]
    main = max(ref["layer_norms"], key=ref["layer_norms"].get)
    share = ref["layer_norms"][main] ** 2 / ref["norm"] ** 2
    head = " | ".join(f"M={m}" for m in sizes)
    rule = "|---|" + "---|" * len(sizes)
    lines = [
        f"{out['env']}, {out['num_parameters']} parameters, {out['runs']} repetitions; "
        f"reference: {ref['episodes']} episodes ({ref['seconds']:.0f} s"
        f"{', cached' if ref['cached'] else ''}), relative s.e. {ref['stderr_relative']:.3f}",
        "",
        f"| coverage of nominal {out['level']:.0%} | {head} |",
        rule,
    ]

    def rows(key, fmt, err=None):
        for label, values in out[key].items():
            errs = out[err][label] if err else [None] * len(values)
            cells = [
                fmt(v) + ("" if e is None else f" +- {fmt(e)}")
                for v, e in zip(values, errs, strict=True)
            ]
            lines.append(f"| {label} | {' | '.join(cells)} |")

    rows("coverage", lambda v: f"{v:.3f}", "coverage_stderr")
    lines += [
        "",
        f"| coverage of `{main}` ({share:.2%} of the reference's squared norm) | {head} |",
        rule,
    ]
    for label, by_layer in out["coverage_by_layer"].items():
        lines.append(f"| {label} | {' | '.join(f'{v:.3f}' for v in by_layer[main])} |")
    lines += ["", f"| coverage, reference s.e. added in quadrature | {head} |", rule]
    rows("coverage_widened", lambda v: f"{v:.3f}")
    lines += ["", f"| reference s.e. / posterior std (median) | {head} |", rule]
    rows("se_to_std", lambda v: f"{v:.2g}")
    lines += ["", f"| cosine to the reference | {head} |", rule]
    rows("cosine", lambda v: f"{v:.3f}", "cosine_stderr")
    lines += ["", f"| relative MSE | {head} |", rule]
    rows("relative_mse", lambda v: f"{v:.3g}", "relative_mse_stderr")
    lines += ["", f"| seconds (all repetitions) | {head} |", rule]
    rows("seconds", lambda v: f"{v:.0f}")
    return "\n".join(lines)
