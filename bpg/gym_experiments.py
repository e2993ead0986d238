"""Policy gradients of MLP policies on gymnasium environments (beyond the journal's LQR).

This module wires ``tasks.GymTask``, the MLP policies of ``policies`` and ``bq.pg`` together
(the application layer):

* :class:`GymSampler`: the path sampler of :func:`bq.pg.optimize` (one rollout per run, the
  runs' episodes padded to a common length, per-step samples kept for the Markov estimators);
* :func:`mlp_policy` and :func:`make_estimator`: the policy and the estimators by name;
* :func:`reference_gradient`: a Monte Carlo reference gradient over many episodes, with its
  standard error, computed without per-step scores (one backward pass per chunk);
* :func:`gym_gradient`: gradient quality (cosine similarity, relative MSE) of each estimator
  against the reference, at several sample sizes, on the same episodes;
* :func:`gym_train`: learning curves (return against environment steps) of several
  estimators over seeds, and the steps each seed needed to reach the environment's reward
  threshold.
"""

from __future__ import annotations

import copy
import functools
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

import bq
import policies
import tasks
from bpg import choices
from bq.exceptions import InputDataError, NumericalError, UnsupportedError
from bq.validation import check_int, check_real

#: the estimators by command-line name (:data:`bpg.choices.ESTIMATORS`), and their labels in
#: tables and JSON
ESTIMATORS = {name: estimator.label for name, estimator in choices.ESTIMATORS.items()}

#: the relative damping of the empirical Fisher information of Models 1 and 2
FISHER_DAMPING = 1e-3


# --- task, policy, sampler -----------------------------------------------------------------------
def check_env_id(env_id: str) -> str:
    """``env_id`` if gymnasium registers it; otherwise :class:`InputDataError` (no env is made)."""
    import gymnasium

    if not isinstance(env_id, str) or env_id not in gymnasium.envs.registry:
        raise InputDataError(
            f"Expected `env` to be a registered gymnasium id (e.g. 'CartPole-v1'), got {env_id!r}."
        )
    return env_id


def make_task(env_id: str) -> tasks.GymTask:
    """The gymnasium environment ``env_id`` as a task (its own time limit as the horizon)."""
    return tasks.GymTask(check_env_id(env_id))


def mlp_policy(
    task: tasks.GymTask, hidden_sizes=(32, 32), seed: int = 0, activation: str = "tanh"
) -> policies.Policy:
    """An MLP policy for ``task``: categorical for Discrete actions, Gaussian for Box actions.

    The initial weights are drawn from a generator seeded with ``seed`` (float64).
    """
    generator = torch.Generator().manual_seed(seed)
    if task.num_actions is not None:
        return policies.CategoricalMLPPolicy(
            task.observation_dim,
            task.num_actions,
            hidden_sizes=tuple(hidden_sizes),
            activation=activation,
            generator=generator,
        )
    return policies.GaussianMLPPolicy(
        task.observation_dim,
        task.action_dim,
        hidden_sizes=tuple(hidden_sizes),
        activation=activation,
        generator=generator,
    )


def step_batch(paths, task: tasks.GymTask) -> bq.pg.StepBatch:
    """The per-step samples of gym ``paths`` (scores, rewards, policy inputs, mask)."""
    return bq.pg.StepBatch(
        paths.step_scores, paths.rewards, task.features(paths.observations), paths.mask
    )


#: the metadata of a field that a checkpoint's fingerprint leaves out (bq.pg.checkpoint.describe)
_NOT_FINGERPRINTED = {"fingerprint": False}


@dataclass
class GymSampler:
    """``bq.pg`` path sampler: ``sampler(theta, num_paths, generator) -> PathBatch``.

    ``theta`` is ``runs x n``. The episodes run on ``episodes`` (an
    :class:`tasks.samplers.EpisodeSampler`; by default in process), and their seeds derive from
    ``(seed, call, episode index)`` (:func:`tasks.episode_seeds`), the index counting over the
    runs' episodes: the ``k``-th call draws the same episodes whichever sampler runs them, and
    ``generator`` is not used. The runs' episodes are padded to a common length. The batch
    carries the per-step samples (``steps``) and, in ``extras``, the ``runs x M`` episode
    lengths and the actions taken (``runs x M x T x A``, for :class:`SampledKL`). With
    ``record`` a list, every call appends ``(returns, lengths)`` (both ``runs x
    M``) to it: the learning curves of :func:`gym_train` read them.
    """

    task: tasks.GymTask
    policy: policies.Policy
    #: where the episodes run and what the sampler keeps along a run: not in a checkpoint's
    #: fingerprint, so that a run resumes on another episode sampler
    record: list | None = field(default=None, metadata=_NOT_FINGERPRINTED)
    episodes: tasks.samplers.EpisodeSampler | None = field(
        default=None, metadata=_NOT_FINGERPRINTED
    )
    seed: int = 0
    calls: int = field(default=0, metadata=_NOT_FINGERPRINTED)

    def __post_init__(self) -> None:
        if self.episodes is None:
            self.episodes = tasks.samplers.InProcessSampler(self.task, self.policy)

    def __call__(self, theta: Tensor, num_paths: int, generator) -> bq.pg.PathBatch:
        if theta.dim() != 2 or theta.shape[-1] != self.policy.num_parameters:
            raise InputDataError(
                f"Expected `theta` of shape `runs x {self.policy.num_parameters}`, got "
                f"{tuple(theta.shape)}."
            )
        seeds = [
            tasks.episode_seeds(self.seed, self.calls, num_paths, start=r * num_paths)
            for r in range(theta.shape[0])
        ]
        self.calls += 1
        paths = self.episodes.sample(theta, seeds)
        steps = step_batch(paths, self.task)
        lengths = paths.lengths
        if self.record is not None:
            self.record.append((steps.returns.detach().clone(), lengths))
        extras = {"lengths": lengths, "actions": paths.actions}
        return bq.pg.PathBatch.from_steps(steps, extras=extras)

    def state_dict(self) -> dict:
        """The calls made (they seed the next episodes) and the record so far: what a
        checkpoint of :func:`bq.pg.optimize` keeps of the sampler."""
        record = None if self.record is None else [list(entry) for entry in self.record]
        return {"calls": self.calls, "record": record}

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned (the record in place)."""
        self.calls = int(state["calls"])
        if self.record is not None:
            self.record[:] = [tuple(entry) for entry in state["record"]]


def log_ratios(
    policy: policies.Policy, theta: Tensor, new_theta: Tensor, batch: bq.pg.PathBatch
) -> list[tuple[Tensor, Tensor]]:
    r"""Per run of ``theta`` (``runs x n``), the log-ratio :math:`\log \pi_{\text{new}}(a_t \mid
    x_t) - \log \pi(a_t \mid x_t)` on the steps of ``batch`` that happened, and the mask of those
    steps (``M x T``); ``policy`` (a copy the caller owns) is set to each run's parameters."""
    inputs, actions = batch.steps.observations, batch.extras["actions"]
    mask = batch.steps.weights > 0
    out = []
    with torch.no_grad():
        for r in range(theta.shape[0]):
            x, a = inputs[r][mask[r]], actions[r][mask[r]]
            policy.theta = theta[r]
            before = policy.log_prob(x, a)
            policy.theta = new_theta[r]
            out.append((policy.log_prob(x, a) - before, mask[r]))
    return out


@dataclass
class SampledKL:
    r"""``kl(theta, new_theta, batch) -> runs``: the policy's divergence on a gym batch, the
    mean over the steps that happened of Schulman's estimator :math:`(r - 1) - \log r` with
    :math:`r = \pi_{\text{new}}(a_t \mid x_t) / \pi(a_t \mid x_t)`: unbiased for
    :math:`\mathrm{KL}(\pi \,\|\, \pi_{\text{new}})` on the actions the batch drew from
    :math:`\pi`, never negative (a :data:`bq.pg.PolicyDivergence` for
    :class:`bq.pg.KLBacktracking`). Any :class:`policies.Policy` works: only its log-probabilities
    are read, on a copy."""

    policy: policies.Policy

    def __post_init__(self) -> None:
        self._copy = copy.deepcopy(self.policy)  # the parameters it sets are not the sampler's

    def __call__(self, theta: Tensor, new_theta: Tensor, batch: bq.pg.PathBatch) -> Tensor:
        ratios = log_ratios(self._copy, theta, new_theta, batch)
        return torch.stack([(torch.expm1(lr) - lr).mean() for lr, _ in ratios])


class ClippedSurrogate(bq.pg.BatchUpdateRule):
    r"""Several Adam steps per batch on PPO's clipped surrogate, with the estimator's step
    weights as the steps' advantages: for each run,

    .. math::
        L(\theta) = \frac1N \sum_t \min\big(r_t(\theta) A_t,\;
        \mathrm{clip}(r_t(\theta), 1 - \epsilon, 1 + \epsilon) A_t\big), \qquad
        r_t = \pi_\theta(a_t \mid x_t) / \pi_{\theta_0}(a_t \mid x_t),

    over the steps the posterior weighs (:attr:`bq.pg.GradientPosterior.step_weights`: those of
    the actor-critic, the Gaussian process's weights of its steps, or REINFORCE's advantages),
    :math:`A_t` the weights over their standard deviation. Its gradient at the batch's
    parameters :math:`\theta_0` is the posterior mean (up to that scale), so one step of it is
    the estimator's gradient step; ``epochs`` passes over shuffled minibatches of ``minibatch``
    steps move further on the same batch while the clipping keeps the ratios near 1 (PPO's
    batch reuse, here on a Bayesian estimate). The shuffles are drawn from a generator seeded by
    ``(seed, call)``; the calls are the rule's state. Take ``learning_rate=1`` and a constant
    schedule in :func:`bq.pg.optimize`.
    """

    def __init__(
        self,
        policy: policies.Policy,
        *,
        rate: float = 1e-3,
        epochs: int = 10,
        minibatch: int = 64,
        clip: float = 0.2,
        seed: int = 0,
    ) -> None:
        self._copy = copy.deepcopy(policy)  # the parameters it trains are not the sampler's
        self.rate = check_real(rate, "rate", minimum=0.0, strict=True)
        self.epochs = check_int(epochs, "epochs", minimum=1)
        self.minibatch = check_int(minibatch, "minibatch", minimum=1)
        self.clip = check_real(clip, "clip", minimum=0.0, strict=True)
        self.seed = check_int(seed, "seed", minimum=0)
        self.calls = 0

    def step(self, theta: Tensor, posterior, batch: bq.pg.PathBatch) -> Tensor:
        weights = posterior.step_weights
        if weights is None:
            raise UnsupportedError(
                "ClippedSurrogate needs the posterior's step weights: an estimator whose mean "
                "weighs the steps' scores (bac, mc-baseline)."
            )
        words = np.random.SeedSequence((self.seed, self.calls)).generate_state(2)
        generator = torch.Generator().manual_seed((int(words[0]) << 32) | int(words[1]))
        self.calls += 1
        inputs, actions = batch.steps.observations, batch.extras["actions"]
        moved = []
        for r in range(theta.shape[0]):
            kept = weights[r] != 0
            moved.append(
                self._train(
                    theta[r], inputs[r][kept], actions[r][kept], weights[r][kept], generator
                )
            )
        return torch.stack(moved) - theta

    def _train(self, theta: Tensor, x: Tensor, a: Tensor, w: Tensor, generator) -> Tensor:
        policy = self._copy
        policy.theta = theta
        if w.numel() < 2:
            return theta
        with torch.no_grad():
            before = policy.log_prob(x, a)
        advantage = w / w.std().clamp_min(torch.finfo(w.dtype).tiny)
        optimizer = torch.optim.Adam(policy.parameters(), lr=self.rate)
        with torch.enable_grad():
            for _ in range(self.epochs):
                for chunk in torch.randperm(w.numel(), generator=generator).split(self.minibatch):
                    ratio = (policy.log_prob(x[chunk], a[chunk]) - before[chunk]).exp()
                    clipped = ratio.clamp(1.0 - self.clip, 1.0 + self.clip)
                    gain = torch.minimum(ratio * advantage[chunk], clipped * advantage[chunk])
                    optimizer.zero_grad()
                    (-gain.mean()).backward()
                    optimizer.step()
        return policy.theta

    def state_dict(self) -> dict:
        """The calls made (they seed the next shuffles)."""
        return {"calls": self.calls}

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned."""
        self.calls = int(state["calls"])


@dataclass
class SampledSurrogate:
    r"""``surrogate(theta, new_theta, batch) -> runs``: TRPO's importance-weighted surrogate
    improvement on a gym batch, :math:`\frac1N \sum_t (r_t - 1)(G_t - \bar G)` over the steps
    that happened, :math:`r_t` the new policy's probability ratio on the action taken,
    :math:`G_t` the step's return to go (discounted by ``discount``) and :math:`\bar G` its mean
    over the run's steps (a constant baseline). Positive where the new policy puts more weight
    on the actions that were followed by more return: the check of
    :class:`bq.pg.KLBacktracking`'s ``surrogate``. Any :class:`policies.Policy` works (its
    log-probabilities on a copy)."""

    policy: policies.Policy
    discount: float = 1.0

    def __post_init__(self) -> None:
        self._copy = copy.deepcopy(self.policy)

    def __call__(self, theta: Tensor, new_theta: Tensor, batch: bq.pg.PathBatch) -> Tensor:
        returns = batch.steps.returns_to_go(self.discount)
        out = []
        for r, (log_ratio, kept) in enumerate(log_ratios(self._copy, theta, new_theta, batch)):
            g = returns[r][kept]
            out.append((torch.expm1(log_ratio) * (g - g.mean())).mean())
        return torch.stack(out)


@dataclass
class GymEvaluation:
    """``evaluate(theta) -> runs``: the mean return of ``episodes_per_run`` fresh episodes per
    run (no scores), seeded from ``(seed, call, episode index)`` on the ``"evaluation"`` stream
    of :func:`tasks.episode_seeds`, so that the ``k``-th call runs the same episodes on any
    sampler; its calls are its state (checkpointed with the run's)."""

    episodes: tasks.samplers.EpisodeSampler = field(metadata=_NOT_FINGERPRINTED)
    seed: int
    episodes_per_run: int
    calls: int = field(default=0, metadata=_NOT_FINGERPRINTED)

    def __call__(self, theta: Tensor) -> Tensor:
        m = self.episodes_per_run
        seeds = [
            tasks.episode_seeds(self.seed, self.calls, m, start=r * m, stream="evaluation")
            for r in range(theta.shape[0])
        ]
        self.calls += 1
        return self.episodes.sample(theta, seeds, scores=False).returns.mean(-1)

    def state_dict(self) -> dict:
        return {"calls": self.calls}

    def load_state_dict(self, state: dict) -> None:
        self.calls = int(state["calls"])


def check_sampler_options(workers: int, async_envs: int, address: str | None) -> None:
    """Ray ``workers`` or ``async_envs``, not both; an ``address`` only with workers."""
    if workers and async_envs:
        raise InputDataError(
            f"Expected Ray `workers` or `async_envs`, not both; got {workers} and {async_envs}."
        )
    if address is not None and not (isinstance(address, str) and workers):
        raise InputDataError(
            f"`address` ({address!r}) applies to Ray workers only (a string, with workers > 0)."
        )


def episode_sampler(
    task: tasks.GymTask,
    policy: policies.Policy,
    workers: int = 0,
    async_envs: int = 0,
    address: str | None = None,
) -> tasks.samplers.EpisodeSampler:
    """In process (``workers = async_envs = 0``), on ``async_envs`` subprocesses of
    gymnasium's ``AsyncVectorEnv``, or on ``workers`` Ray actors (joining ``address``)."""
    check_sampler_options(workers, async_envs, address)
    if workers:
        return tasks.samplers.RaySampler(task, policy, workers, address=address)
    if async_envs:
        return tasks.samplers.VectorEnvSampler(task, policy, async_envs)
    return tasks.samplers.InProcessSampler(task, policy)


# --- estimators -----------------------------------------------------------------------------------
def step_fisher(steps: bq.pg.StepBatch, damping: float = FISHER_DAMPING):
    """The damped empirical Fisher information of the steps (:func:`bq.pg.damped_step_fisher`)
    that Models 1 and 2 use here."""
    return bq.pg.damped_step_fisher(steps, damping)


#: the actor-critic's options along a policy optimisation (:func:`gym_train`): on CartPole-v1
#: batches of 10 episodes (1700 to 4000 steps, 1282 parameters, one thread) its cost per
#: update falls from 4-7 s to 0.7-1.1 s, and its mean keeps a cosine of at least 0.9988 to
#: that of the default options
TRAINING_BAC = {
    "max_exact": 1024,
    "fit_size": 256,
    "num_inducing": 256,
    "max_iterations": 10,
    "warm_start": True,
}


def make_estimator(
    name: str, time_limit: int | None = None, training: bool = False, discount: float = 1.0
) -> bq.pg.GradientEstimator:
    """An estimator by name: ``mc``, ``mc-baseline``, ``model1``, ``model2`` or ``bac``.

    Models 1 and 2 take their Fisher information from the steps (:func:`step_fisher`, given by
    :func:`fisher_source` or :func:`estimate`). The actor-critic takes the env's ``time_limit``
    (the steps left join its state kernel's inputs on batches an episode of which reached it)
    and, with ``training``, the cheaper options :data:`TRAINING_BAC`. ``discount < 1`` is the
    discount of the per-step estimators' returns to go (``mc-baseline``, ``bac``); the others,
    which see whole paths' returns, refuse it.
    """
    if name not in ESTIMATORS:
        raise InputDataError(f"Expected `estimator` to be one of {list(ESTIMATORS)}, got {name!r}.")
    if discount != 1.0 and not choices.ESTIMATORS[name].needs_steps:
        raise InputDataError(
            f"Expected `discount` 1 for the estimator {name!r}, which sees whole paths' returns "
            f"(a discount applies to mc-baseline and bac), got {discount!r}."
        )
    if name == "mc":
        return bq.pg.MonteCarlo()
    if name == "mc-baseline":
        return bq.pg.MonteCarloBaseline(discount=discount)
    if name == "model1":  # the journal's models (their calibration is measured on the LQR)
        return bq.pg.Model1(noise_model="homoscedastic")
    if name == "model2":
        return bq.pg.Model2(noise_model="homoscedastic")
    options = TRAINING_BAC if training else {}
    return bq.pg.BayesianActorCritic(discount=discount, time_limit=time_limit, **options)


def fisher_source(theta: Tensor, batch: bq.pg.PathBatch):
    """A ``bq.pg.optimize`` Fisher source: :func:`step_fisher` of the batch's steps."""
    return step_fisher(batch.steps)


def takes_step_fisher(estimator: bq.pg.GradientEstimator) -> bool:
    """Whether ``estimator`` would estimate its Fisher information from the path scores
    (Models 1 and 2): here it takes :func:`step_fisher` of the steps instead."""
    return estimator.fisher_use is bq.pg.FisherUse.PATHS


def estimate(
    estimator: bq.pg.GradientEstimator, steps: bq.pg.StepBatch, fisher=None
) -> bq.pg.GradientPosterior:
    """The gradient posterior of ``estimator`` from per-step samples (with ``fisher``, by
    default :func:`step_fisher` of the steps, where :func:`takes_step_fisher`)."""
    if takes_step_fisher(estimator):
        return estimator.estimate(steps, fisher=step_fisher(steps) if fisher is None else fisher)
    return estimator.estimate(steps)


# --- the reference gradient ----------------------------------------------------------------------
def reference_gradient(
    task: tasks.GymTask,
    policy: policies.Policy,
    episodes: int,
    generator: torch.Generator,
    chunk: int = 5_000,
) -> tuple[Tensor, Tensor]:
    r"""A Monte Carlo policy gradient over ``episodes`` episodes, and its standard error.

    .. math::
        \hat g_c = \frac{1}{N_c} \nabla_\theta \sum_i \sum_t \log \mu(a_{it} \mid x_{it})
        \bigl(G_{it} - b_t\bigr),

    per chunk ``c`` of ``chunk`` episodes, with :math:`G_{it}` the returns-to-go and
    :math:`b_t` the mean return-to-go at step ``t`` of the episodes of the *previous* chunk
    (zero for the first), which is independent of the chunk's actions and so keeps every chunk
    unbiased. The rollouts carry no per-step scores; one backward pass per chunk. The estimate
    is the episode-weighted mean of the chunks, its standard error the spread of the chunk
    estimates (``n`` per component; ``inf`` with a single chunk).
    """
    episodes = int(episodes)
    if episodes < 1:
        raise InputDataError(f"Expected `episodes` >= 1, got {episodes}.")
    if chunk < 1:
        raise InputDataError(f"Expected `chunk` >= 1, got {chunk}.")
    estimates, sizes = [], []
    baseline = torch.zeros(0, dtype=torch.float64)
    done = 0
    while done < episodes:
        size = min(chunk, episodes - done)
        paths = tasks.rollout(task, policy, size, generator=generator, scores=False)
        mask = paths.mask
        rewards = paths.rewards * mask
        to_go = rewards.flip(-1).cumsum(-1).flip(-1)  # M x T
        horizon = to_go.shape[-1]
        b = torch.zeros(horizon, dtype=to_go.dtype)
        k = min(horizon, baseline.shape[0])
        b[:k] = baseline[:k]
        advantage = (to_go - b)[mask]
        policy.zero_grad(set_to_none=True)
        with torch.enable_grad():
            log_p = policy.log_prob(task.features(paths.observations[mask]), paths.actions[mask])
            (log_p * advantage).sum().div(size).backward()
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in policy.parameters()]
        estimates.append(torch.cat([g.reshape(-1) for g in grads]).detach().clone())
        sizes.append(size)
        policy.zero_grad(set_to_none=True)
        alive = mask.sum(0)
        baseline = (to_go.sum(0) / alive.clamp_min(1)).where(alive > 0, torch.zeros(()))
        done += size
    g = torch.stack(estimates)  # C x n
    w = torch.tensor(sizes, dtype=g.dtype)
    mean = (w.unsqueeze(-1) * g).sum(0) / w.sum()
    if len(sizes) < 2:
        return mean, torch.full_like(mean, math.inf)
    # the chunks' estimates have variance sigma^2 / N_c: weighted spread around the mean
    var = (w.unsqueeze(-1) * (g - mean).square()).sum(0) / (len(sizes) - 1)
    return mean, (var / w.sum()).sqrt()


# --- gradient quality --------------------------------------------------------------------------
@dataclass(frozen=True)
class GymGradientConfig:
    """The gradient-quality experiment on one environment.

    ``runs = 5`` keeps ``bpg reproduce gym-gradient --env CartPole-v1`` under five minutes on
    one thread: on the project's idle 2-core machine, for the (32, 32) MLP (1282 parameters),
    it took 206 s: the reference's 100000 episodes 31 s, each run about 34 s, 32 s of them the
    Bayesian actor-critic's five estimates.
    """

    env: str = "CartPole-v1"
    runs: int = 10
    sample_sizes: tuple[int, ...] = (5, 10, 20, 50, 100)
    hidden_sizes: tuple[int, ...] = (32, 32)
    reference_episodes: int = 100_000
    reference_chunk: int = 5_000
    estimators: tuple[str, ...] | None = None  # default: every available one
    seed: int = 0


def _mean_se(values: list[float]) -> tuple[float, float]:
    t = torch.tensor(values, dtype=torch.float64)
    se = t.std().item() / math.sqrt(t.numel()) if t.numel() > 1 else math.nan
    return t.mean().item(), se


def _cosine(g: Tensor, ref: Tensor) -> float:
    """The cosine of the angle between ``g`` and ``ref`` (0 for ``g = 0``), scaled first so
    that the norm of a tiny ``g`` does not underflow."""
    scale = g.abs().max()
    if scale == 0:
        return 0.0
    u = g / scale
    return ((u @ ref) / (u.norm() * ref.norm())).clamp(-1.0, 1.0).item()


def gym_gradient(config: GymGradientConfig = GymGradientConfig(), progress=None) -> dict:
    """Cosine similarity and relative MSE of each estimator against a reference gradient.

    One fixed, seeded, randomly initialised MLP policy. Per run, ``max(sample_sizes)`` episodes
    are rolled out once and each sample size ``m`` takes the first ``m`` of them, so every
    estimator and every size sees the same episodes. ``progress(done, total, label)`` is called
    after the reference and after each run.
    """
    names, sizes = _check_gradient_config(config)
    task = make_task(config.env)
    policy = mlp_policy(task, config.hidden_sizes, seed=config.seed)
    estimators = {name: make_estimator(name, task.horizon) for name in names}
    generator = torch.Generator().manual_seed(config.seed)
    total = config.runs + 1
    start = time.perf_counter()
    ref, ref_se = reference_gradient(
        task, policy, config.reference_episodes, generator, config.reference_chunk
    )
    reference_seconds = time.perf_counter() - start
    if progress is not None:
        progress(1, total, "reference")
    ref_norm2 = ref.square().sum().item()
    if ref_norm2 == 0.0:
        raise NumericalError("The reference gradient is zero; cannot compare.")
    measured = _gradient_runs(config, task, policy, estimators, ref, generator, progress)
    out = {
        "env": config.env,
        "num_parameters": policy.num_parameters,
        "sample_sizes": list(sizes),
        "reference_episodes": config.reference_episodes,
    } | _gradient_summary(measured, names, sizes)
    out["reference"] = {
        "how": (
            f"Monte Carlo over {config.reference_episodes} episodes in chunks of "
            f"{config.reference_chunk}: returns-to-go minus the previous chunk's mean "
            "return-to-go per time step, one backward pass of the log-likelihood per chunk"
        ),
        "norm": math.sqrt(ref_norm2),
        "stderr_relative": ref_se.square().sum().sqrt().item() / math.sqrt(ref_norm2),
        "seconds": reference_seconds,
    }
    out["estimator_seconds"] = {ESTIMATORS[n]: s for n, s in measured["seconds"].items()}
    out["estimator_seconds"]["Fisher information (Models 1 and 2, shared)"] = measured[
        "fisher_seconds"
    ]
    out["config"] = asdict(config) | {
        "sample_sizes": list(sizes),
        "hidden_sizes": list(config.hidden_sizes),
        "estimators": list(names),
    }
    return out


def _check_gradient_config(config: GymGradientConfig) -> tuple[tuple[str, ...], tuple[int, ...]]:
    """The estimators' names and the sample sizes of ``config``, checked."""
    names = config.estimators or tuple(ESTIMATORS)
    for name in names:
        if name not in ESTIMATORS:
            raise InputDataError(f"Expected `estimators` among {list(ESTIMATORS)}, got {name!r}.")
    if config.runs < 1:
        raise InputDataError(f"Expected `runs` >= 1, got {config.runs}.")
    sizes = tuple(config.sample_sizes)
    if not sizes or min(sizes) < 2:
        raise InputDataError(f"Expected `sample_sizes` of integers >= 2, got {sizes}.")
    return names, sizes


def _gradient_runs(config, task, policy, estimators: dict, ref: Tensor, generator, progress):
    """Every run of :func:`gym_gradient`: per estimator and sample size the cosines and the
    relative squared errors against ``ref``, and the seconds spent."""
    sizes = tuple(config.sample_sizes)
    ref_norm2 = ref.square().sum().item()
    cosine = {name: {m: [] for m in sizes} for name in estimators}
    rel = {name: {m: [] for m in sizes} for name in estimators}
    seconds = dict.fromkeys(estimators, 0.0)
    fisher_seconds = 0.0
    shared_fisher = any(map(takes_step_fisher, estimators.values()))
    for r in range(config.runs):
        paths = tasks.rollout(task, policy, max(sizes), generator=generator)
        for m in sizes:
            steps = step_batch(paths.first(m), task)
            t0 = time.perf_counter()
            fisher = step_fisher(steps) if shared_fisher else None
            fisher_seconds += time.perf_counter() - t0
            for name, est in estimators.items():
                t0 = time.perf_counter()
                g = estimate(est, steps, fisher).mean.detach()
                seconds[name] += time.perf_counter() - t0
                cosine[name][m].append(_cosine(g, ref))
                rel[name][m].append((g - ref).square().sum().item() / ref_norm2)
        if progress is not None:
            progress(r + 2, config.runs + 1, f"run {r + 1}")
    return {"cosine": cosine, "rel": rel, "seconds": seconds, "fisher_seconds": fisher_seconds}


def _gradient_summary(measured: dict, names, sizes) -> dict:
    """Mean and standard error over runs of the cosines and relative errors, by label."""
    out = {"cosine": {}, "stderr": {}, "relative_mse": {}, "relative_mse_stderr": {}}
    for name in names:
        label = ESTIMATORS[name]
        c = [_mean_se(measured["cosine"][name][m]) for m in sizes]
        e = [_mean_se(measured["rel"][name][m]) for m in sizes]
        out["cosine"][label] = [v for v, _ in c]
        out["stderr"][label] = [s for _, s in c]
        out["relative_mse"][label] = [v for v, _ in e]
        out["relative_mse_stderr"][label] = [s for _, s in e]
    return out


def format_gym_gradient(out: dict) -> str:
    """Mean cosine similarity (+- s.e. over runs) and relative MSE per estimator and size."""
    sizes = out["sample_sizes"]
    head = " | ".join(f"M={m}" for m in sizes)
    lines = [
        f"{out['env']}, MLP with {out['num_parameters']} parameters; reference over "
        f"{out['reference_episodes']} episodes (relative s.e. "
        f"{out['reference']['stderr_relative']:.3f})",
        "",
        f"| cosine similarity | {head} |",
        "|---|" + "---|" * len(sizes),
    ]
    for label, values in out["cosine"].items():
        cells = [f"{v:.3f} +- {s:.3f}" for v, s in zip(values, out["stderr"][label], strict=True)]
        lines.append(f"| {label} | {' | '.join(cells)} |")
    lines += ["", f"| relative MSE | {head} |", "|---|" + "---|" * len(sizes)]
    for label, values in out["relative_mse"].items():
        errs = out["relative_mse_stderr"][label]
        cells = [f"{v:.3g} +- {s:.2g}" for v, s in zip(values, errs, strict=True)]
        lines.append(f"| {label} | {' | '.join(cells)} |")
    return "\n".join(lines)


# --- policy optimisation -------------------------------------------------------------------------
@dataclass(frozen=True)
class NormalisedStep(bq.pg.UpdateRule):
    """A step of unit length along the posterior mean: ``m / ||m||`` (no step where ``m = 0``).

    With it the learning rate is the step's length in parameter space, the same for every
    estimator whatever the scale of its gradient estimate (which grows with the returns and the
    episodes' length, by orders of magnitude over a CartPole run): the estimators are compared
    on the direction they give.
    """

    def direction(self, posterior: bq.pg.GradientPosterior) -> Tensor:
        mean = posterior.mean
        # scaled by the largest entry first: the norm of a tiny mean would underflow to zero
        scale = mean.abs().amax(-1, keepdim=True)
        unit = torch.where(scale > 0, mean / scale.clamp_min(torch.finfo(mean.dtype).tiny), 0.0)
        return unit / unit.norm(dim=-1, keepdim=True).clamp_min(1.0)


#: the step length of each estimator (with :class:`NormalisedStep`), from a brief search on
#: CartPole-v1, MLP (32, 32), 10 episodes per update, 2 seeds: MC at 0.05, 0.1, 0.2 and 0.5
#: (0.1 best: mean return ~350 after 150 updates; 0.2 and 0.5 stalled near 60), MC-baseline at
#: 0.1 (the threshold 475 within 100 updates, median ~1.4e5 environment steps). Models 1 and 2
#: and the actor-critic take the same 0.1, untuned.
LEARNING_RATES = choices.GYM_STEP_LENGTHS


@dataclass(frozen=True)
class GymTrainConfig:
    """Learning curves of several estimators on one environment, over ``seeds`` runs.

    ``update`` is a name of :data:`bpg.choices.GYM_UPDATES`: ``"normalised"`` steps of
    length ``learning_rate`` along the estimate (:class:`NormalisedStep`), ``"adam"`` torch's
    Adam at rate ``learning_rate`` on the posterior mean (:class:`bq.pg.TorchOptimizer`),
    ``"trust-region"`` natural-gradient steps of KL radius ``learning_rate``
    (:class:`bq.pg.TrustRegion`, then
    halved until the batch's sampled KL is within the radius: :class:`bq.pg.KLBacktracking`
    with :class:`SampledKL`; Monte Carlo estimators then take the damped empirical Fisher
    information of the steps, :func:`step_fisher`, as the actor-critic does).
    ``learning_rate`` overrides the default (:func:`default_rate`) for every estimator;
    ``evaluation_episodes > 0`` adds the mean return of that many fresh episodes (no scores)
    after every update; ``threshold`` defaults to the env's ``spec.reward_threshold``. With
    ``env_steps`` the training of an estimator ends after the update at which every seed has
    run that many environment steps (a budget, as RL benchmarks count), ``num_updates`` being
    then the most it runs. ``discount`` is that of the per-step estimators' returns to go
    (:func:`make_estimator`). ``uncertainty_rank = k > 0`` shrinks the posterior mean along the
    ``k`` most uncertain directions of the covariance before the update rule
    (:class:`bq.pg.UncertaintyAware`, UAPG's rule). ``decay`` lowers the rate linearly to zero
    over the budget of ``env_steps`` (else over the ``num_updates``), as PPO's zoo schedules do
    (:class:`BudgetSchedule`).

    The episodes run in process, on ``async_envs`` subprocesses (gymnasium's ``AsyncVectorEnv``)
    or on ``workers`` Ray actors (joining the cluster at ``address``); the results are the same
    bit for bit (:func:`episode_sampler`).
    """

    env: str = "CartPole-v1"
    estimators: tuple[str, ...] = ("mc", "bac")
    seeds: int = 5
    sample_size: int = 10
    num_updates: int = 200
    hidden_sizes: tuple[int, ...] = (32, 32)
    learning_rate: float | None = None
    evaluation_episodes: int = 0
    threshold: float | None = None
    seed: int = 0
    update: str = "normalised"
    env_steps: int | None = None
    discount: float = 1.0
    uncertainty_rank: int = 0
    decay: bool = False
    workers: int = 0
    async_envs: int = 0
    address: str | None = None


#: the fields of :class:`GymTrainConfig` that say where the episodes run, not what is computed
SAMPLER_FIELDS = ("workers", "async_envs", "address")


def _threshold(config: GymTrainConfig) -> float | None:
    if config.threshold is not None:
        return float(config.threshold)
    import gymnasium

    return gymnasium.spec(config.env).reward_threshold


def _check_train_config(config: GymTrainConfig) -> None:
    check_env_id(config.env)
    if not config.estimators:
        raise InputDataError("Expected at least one estimator in `estimators`, got none.")
    for name in config.estimators:
        if name not in ESTIMATORS:
            raise InputDataError(f"Expected `estimators` among {list(ESTIMATORS)}, got {name!r}.")
    for name, value, minimum in (
        ("seeds", config.seeds, 1),
        ("sample_size", config.sample_size, 2),
        ("num_updates", config.num_updates, 1),
        ("evaluation_episodes", config.evaluation_episodes, 0),
        ("uncertainty_rank", config.uncertainty_rank, 0),
        ("workers", config.workers, 0),
        ("async_envs", config.async_envs, 0),
    ):
        if not isinstance(value, int) or value < minimum:
            raise InputDataError(f"Expected `{name}` an integer >= {minimum}, got {value!r}.")
    if config.env_steps is not None and (
        not isinstance(config.env_steps, int) or config.env_steps < 1
    ):
        raise InputDataError(
            f"Expected `env_steps` an integer >= 1 or None, got {config.env_steps!r}."
        )
    if not isinstance(config.decay, bool):
        raise InputDataError(f"Expected `decay` True or False, got {config.decay!r}.")
    if not (isinstance(config.discount, float | int) and 0 < config.discount <= 1):
        raise InputDataError(f"Expected `discount` in (0, 1], got {config.discount!r}.")
    for name in config.estimators:
        make_estimator(name, discount=config.discount)  # refuses a discount it cannot take
        if config.update == "clipped-surrogate" and not choices.ESTIMATORS[name].needs_steps:
            raise InputDataError(
                f"Expected the estimators of `update` 'clipped-surrogate' among bac and "
                f"mc-baseline (whose means weigh the steps' scores), got {name!r}."
            )
    rate = config.learning_rate
    if rate is not None and not (math.isfinite(rate) and rate > 0):
        raise InputDataError(f"Expected `learning_rate` a finite number > 0, got {rate!r}.")
    if config.update not in choices.GYM_UPDATES:
        raise InputDataError(
            f"Expected `update` among {list(choices.GYM_UPDATES)}, got {config.update!r}."
        )
    check_sampler_options(config.workers, config.async_envs, config.address)


def train_estimator(
    config: GymTrainConfig,
    name: str,
    callback=None,
    checkpoint: Path | None = None,
    resume: bool = False,
    checkpoint_every: int = 1,
) -> tuple[bq.pg.History, dict]:
    """Optimise ``config.seeds`` MLP policies (seeds ``seed, seed + 1, ...`` of the initial
    weights) with the estimator ``name``; every run is one row of a batched ``bq.pg.optimize``.

    Returns the history (whose ``gradient_covariance`` keeps only the variances: the ``n x n``
    covariances of an MLP would fill the memory) and the per-update records ``{"returns":
    updates x seeds x M, "lengths": ..., "evaluation": (updates + 1) x seeds or None}``. After
    Ctrl-C the history is ``interrupted`` and both hold the updates completed before it (a
    ``KeyboardInterrupt`` is raised again when none was).

    With ``checkpoint`` (a file) the state after every ``checkpoint_every``-th update (and at
    the end, and at Ctrl-C) is saved there atomically (the loop's random states, the sampler's
    calls and record, the actor-critic's warm start, the evaluation's calls), and
    ``resume=True`` continues from it to exactly the result of an
    uninterrupted run; a checkpoint written with another configuration (:func:`train_fingerprint`)
    is refused with an :class:`~bq.exceptions.InputDataError` naming what differs.
    """
    _check_train_config(config)
    task = make_task(config.env)
    policy = mlp_policy(task, config.hidden_sizes, seed=config.seed)
    theta0 = torch.stack(
        [
            mlp_policy(task, config.hidden_sizes, seed=config.seed + s).theta
            for s in range(config.seeds)
        ]
    )
    record: list = []
    estimator = make_estimator(name, task.horizon, training=True, discount=config.discount)
    rate, update, fisher, search = _update_rule(config, name, estimator, policy)
    episodes = episode_sampler(task, policy, config.workers, config.async_envs, config.address)
    sampler = GymSampler(task, policy, record, episodes, seed=config.seed)
    evaluate = None
    if config.evaluation_episodes > 0:
        evaluate = GymEvaluation(episodes, config.seed, config.evaluation_episodes)
    try:
        history = bq.pg.optimize(
            sampler,
            estimator,
            theta0,
            num_updates=config.num_updates,
            sample_size=config.sample_size,
            learning_rate=rate,
            schedule=_schedule(config, record),
            update=update,
            fisher=fisher,
            maximize=True,
            evaluate=evaluate,
            generator=torch.Generator().manual_seed(config.seed),
            callback=callback,
            covariance="diagonal",
            line_search=search,
            checkpoint=checkpoint,
            checkpoint_every=checkpoint_every,
            resume=resume,
            fingerprint=train_fingerprint(config, name),
            until=None if config.env_steps is None else _budget_spent(record, config.env_steps),
        )
    finally:
        episodes.close()
    done = history.completed  # fewer than num_updates after Ctrl-C (history.interrupted)
    if done == 0:  # interrupted before the first update completed: nothing to record
        raise KeyboardInterrupt
    records = {  # without what an interrupted update had sampled
        "returns": torch.stack([r for r, _ in record[:done]]),
        "lengths": torch.stack([n for _, n in record[:done]]),
        "evaluation": torch.stack(history.expected_return) if evaluate is not None else None,
    }
    return history, records


def steps_taken(record: list, updates: int) -> Tensor:
    """The environment steps each run took in its first ``updates`` updates (``runs``), from
    the sampler's ``record`` of ``(returns, lengths)``; zeros before the first."""
    if updates == 0 or not record:
        return torch.zeros(())
    return torch.stack([lengths for _, lengths in record[:updates]]).sum(dim=(0, -1))


@dataclass(frozen=True)
class BudgetSchedule(bq.pg.Schedule):
    """``1 - s_j / N``, floored at 0: the rate falls linearly to zero over a budget of ``N``
    environment steps, ``s_j`` those the run with the fewest had taken before update ``j``
    (from the sampler's ``record`` of the completed updates, so a resumed run has the same).
    Without ``env_steps``, ``1 - j / num_updates``: the same over the run's updates."""

    record: list = field(metadata=_NOT_FINGERPRINTED)
    env_steps: int | None = None
    num_updates: int = 1

    def __call__(self, j: int) -> float:
        if self.env_steps is None:
            return max(0.0, 1.0 - j / self.num_updates)
        spent = steps_taken(self.record, j).min()
        return max(0.0, 1.0 - float(spent) / self.env_steps)


def _schedule(config: GymTrainConfig, record: list) -> bq.pg.Schedule:
    """A constant rate, or with ``config.decay`` one falling to zero over the budget."""
    if not config.decay:
        return bq.pg.ConstantSchedule()
    return BudgetSchedule(record, config.env_steps, config.num_updates)


def _budget_spent(record: list, env_steps: int):
    """``until(history)`` of ``bq.pg.optimize``: whether every run's episodes of the completed
    updates (the sampler's ``record``) add up to ``env_steps`` environment steps."""

    def spent(history: bq.pg.History) -> bool:
        return history.completed > 0 and bool(
            (steps_taken(record, history.completed) >= env_steps).all()
        )

    return spent


#: the passes of :class:`ClippedSurrogate` on gym tasks: PPO's (Stable-Baselines3's defaults
#: are 10 epochs of minibatches of 64 and a clip range of 0.2)
SURROGATE = {"epochs": 10, "minibatch": 64, "clip": 0.2}

#: the solve of the trust-region step on gym tasks: TRPO's (Stable-Baselines3's defaults are
#: 15 conjugate-gradient steps and a damping of 0.1)
TRUST_REGION = {"damping": 0.1, "cg_iterations": 10}


def _update_rule(config: GymTrainConfig, name: str, estimator, policy) -> tuple:
    """:func:`_base_rule`, its rule shrunk by :class:`bq.pg.UncertaintyAware` with
    ``config.uncertainty_rank > 0``."""
    rate, update, fisher, search = _base_rule(config, name, estimator, policy)
    if config.uncertainty_rank > 0:
        update = bq.pg.UncertaintyAware(update, rank=config.uncertainty_rank)
    return rate, update, fisher, search


def _base_rule(config: GymTrainConfig, name: str, estimator, policy) -> tuple:
    """``(learning_rate, update rule, Fisher source or None, line search or None)`` of
    ``bq.pg.optimize`` for the estimator ``name`` under ``config``. A trust-region step takes its
    radius, a learning rate of 1 and TRPO's backtracking on the batch's sampled KL
    (:class:`SampledKL`), and gives Monte Carlo estimators the damped empirical Fisher information
    of the steps (the actor-critic has its own)."""
    rate = rate_used(config, name)
    fisher = fisher_source if takes_step_fisher(estimator) else None
    if config.update == "normalised":
        return rate, NormalisedStep(), fisher, None
    if config.update == "adam":
        return 1.0, bq.pg.TorchOptimizer(functools.partial(torch.optim.Adam, lr=rate)), fisher, None
    if config.update == "clipped-surrogate":
        rule = ClippedSurrogate(policy, rate=rate, seed=config.seed, **SURROGATE)
        return 1.0, rule, fisher, None
    if estimator.fisher_use is bq.pg.FisherUse.CARRIED:
        fisher = fisher_source
    surrogate = SampledSurrogate(policy, config.discount)
    search = bq.pg.KLBacktracking(SampledKL(policy), max_kl=rate, surrogate=surrogate)
    return 1.0, bq.pg.TrustRegion(rate, **TRUST_REGION), fisher, search


def default_rate(update: str, name: str) -> float:
    """The default ``learning_rate`` of the estimator ``name`` under the update rule ``update``
    (:data:`bpg.choices.GYM_UPDATES`): its step length (:data:`LEARNING_RATES`), the KL radius of
    a trust-region step or Adam's rate."""
    return choices.gym_default_rate(update, name)


def rate_used(config: GymTrainConfig, name: str) -> float:
    """The step length, KL radius or Adam's rate that the estimator ``name`` runs with under
    ``config``."""
    if config.learning_rate is not None:
        return config.learning_rate
    return default_rate(config.update, name)


def train_fingerprint(config: GymTrainConfig, name: str) -> dict:
    """What decides the result of :func:`train_estimator` with the estimator ``name``, as a
    checkpoint stores it and a resume compares it: the configuration without the fields that
    say where the episodes run (:data:`SAMPLER_FIELDS`), how many updates or environment steps
    (a resume may go further) and the threshold (which only the summary reads)."""
    # the length of the run decides a decaying rate; otherwise a resume may go further
    ignored = (
        (*SAMPLER_FIELDS, "threshold")
        if config.decay
        else (*SAMPLER_FIELDS, "num_updates", "env_steps", "threshold")
    )
    for key, off in (("discount", 1.0), ("uncertainty_rank", 0), ("decay", False)):
        if getattr(config, key) == off:  # so that checkpoints written before the option resume
            ignored = (*ignored, key)
    fields = {k: v for k, v in asdict(config).items() if k not in ignored}
    return fields | {"estimators": [name], "hidden_sizes": list(config.hidden_sizes)}


def _grid_curve(steps: Tensor, values: Tensor, points: int = 100) -> tuple[list, list, list]:
    """Each seed's values (``seeds x N`` at cumulative ``steps``) carried forward onto a common
    grid of environment steps up to the smallest seed's total; mean and s.e. over seeds."""
    import numpy as np

    end = steps[:, -1].min().item()
    grid = np.linspace(steps[:, 0].max().item(), end, points)
    rows = []
    for s, v in zip(steps.numpy(), values.numpy(), strict=True):
        index = np.searchsorted(s, grid, side="right") - 1
        rows.append(v[np.clip(index, 0, len(v) - 1)])
    rows = torch.tensor(np.array(rows), dtype=torch.float64)
    k = rows.shape[0]
    if k == 1:  # one seed: no standard error (None, null in JSON)
        return grid.tolist(), rows.mean(0).tolist(), [None] * points
    return grid.tolist(), rows.mean(0).tolist(), (rows.std(0) / math.sqrt(k)).tolist()


def gym_train(
    config: GymTrainConfig = GymTrainConfig(),
    progress=None,
    on_trained=None,
    checkpoints: dict[str, Path] | None = None,
    resume: bool = False,
    checkpoint_every: int = 1,
) -> dict:
    """Learning curves: the mean return of each update's episodes against the cumulative
    environment steps, for every estimator, over ``seeds`` runs; the steps each seed needed to
    first reach ``threshold`` (the mean return of an update's episodes), and their median.

    ``progress(done, total, label)`` is called after every update of every estimator, and
    ``on_trained(name, history, records)`` after each estimator's training (what
    :func:`train_estimator` returns: the parameters of every update are in ``history.theta``,
    for :func:`final_and_best`). After
    Ctrl-C the record holds what was completed: ``"interrupted": True``, the interrupted
    estimator's curve with its ``"completed"`` updates, and no curves of the estimators after
    it (a ``KeyboardInterrupt`` is raised again when its first update was not completed).

    ``checkpoints`` maps estimator names to checkpoint files, written every
    ``checkpoint_every`` updates (:func:`train_estimator`); with ``resume`` each of them
    continues from its file, and an estimator whose file holds every
    update returns its history at once: the record is then the uninterrupted run's, apart from
    the seconds.
    """
    _check_train_config(config)
    checkpoints = checkpoints or {}
    unknown = sorted(set(checkpoints) - set(config.estimators))
    if unknown:
        raise InputDataError(
            f"Expected `checkpoints` for estimators among {list(config.estimators)}, got {unknown}."
        )
    threshold = _threshold(config)
    total = len(config.estimators) * config.num_updates
    out = {
        "env": config.env,
        "threshold": threshold,
        "sample_size": config.sample_size,
        "seeds": config.seeds,
        "curves": {},
        "steps_to_threshold": {},
        "median_steps_to_threshold": {},
        "learning_rate": {},
        "seconds": {},
        "interrupted": False,
    }
    for i, name in enumerate(config.estimators):
        label = ESTIMATORS[name]
        done = i * config.num_updates

        def callback(j, _, done=done, label=label):
            if progress is not None:
                progress(done + j + 1, total, label)

        start = time.perf_counter()
        history, records = train_estimator(
            config, name, callback, checkpoints.get(name), resume, checkpoint_every
        )
        out["seconds"][label] = time.perf_counter() - start
        if on_trained is not None:
            on_trained(name, history, records)
        out["num_parameters"] = history.theta[0].shape[-1]
        _add_estimator(out, label, history, records)
        out["learning_rate"][label] = rate_used(config, name)
        if history.interrupted:  # Ctrl-C: the estimators after this one are not run
            out["interrupted"] = True
            break
    out["sampler"] = {key: getattr(config, key) for key in SAMPLER_FIELDS}
    out["config"] = {k: v for k, v in asdict(config).items() if k not in SAMPLER_FIELDS} | {
        "estimators": list(config.estimators),
        "hidden_sizes": list(config.hidden_sizes),
        "learning_rate": _rates_used(config),
        "threshold": threshold,
        "update": choices.GYM_UPDATES[config.update].record,
    }
    return out


def _rates_used(config: GymTrainConfig) -> float | dict:
    """The step length the estimators used: one number when they all used the same, else one
    per estimator."""
    rates = {name: rate_used(config, name) for name in config.estimators}
    return next(iter(rates.values())) if len(set(rates.values())) == 1 else rates


def final_and_best(history: bq.pg.History, records: dict) -> list[dict]:
    """Per run, its final parameters and its best: those with the highest mean return
    (the evaluation's, when :func:`train_estimator` evaluated every update, else that of the
    training episodes run at them; the later of equals).

    Returns:
        Per run ``{"final": entry, "best": entry}``, each ``{"theta": n, "update": j,
        "training_return": float or None}``: the parameters after ``j`` updates and the mean
        return of the episodes run at them (``None`` for the final parameters of a run without
        evaluation, at which no episode ran).
    """
    done = history.completed
    theta = torch.stack(history.theta)  # (done + 1) x seeds x n
    if records["evaluation"] is not None:
        scores = records["evaluation"]  # (done + 1) x seeds
    else:
        scores = records["returns"].mean(-1)  # done x seeds, at theta[:done]
    out = []
    for r in range(theta.shape[1]):
        column = scores[:, r]
        best = int((column == column.max()).nonzero()[-1, 0])

        def entry(j: int, r=r, column=column) -> dict:
            value = column[j].item() if j < column.shape[0] else None
            return {"theta": theta[j, r].clone(), "update": j, "training_return": value}

        out.append({"final": entry(done), "best": entry(best)})
    return out


def evaluate_policy(
    task: tasks.GymTask, policy: policies.Policy, episodes: int, seed: int, progress=None
) -> dict:
    """The mean return of ``policy`` over ``episodes`` evaluation episodes, in process.

    The episodes' seeds are ``tasks.episode_seeds(seed, 0, episodes, stream="evaluation")``:
    the same ``seed`` gives the same episodes and, for the same parameters, the same returns
    bit for bit (``bpg train`` evaluates the policies it saves this way, ``bpg evaluate``
    measures a saved one). ``progress(done, episodes)`` is called after every 10 episodes.

    Returns:
        ``{"episodes", "seed", "mean", "stderr", "returns"}``; ``stderr`` (of the mean) is
        ``None`` for one episode.
    """
    if not isinstance(episodes, int) or episodes < 1:
        raise InputDataError(f"Expected `episodes` an integer >= 1, got {episodes!r}.")
    seeds = tasks.episode_seeds(seed, 0, episodes, stream="evaluation")
    returns = []
    with tasks.samplers.InProcessSampler(task, policy) as sampler:
        for start in range(0, episodes, 10):  # each episode on its own: chunks change nothing
            chunk = seeds[start : start + 10]
            returns += sampler.sample(policy.theta.detach(), chunk, scores=False).returns.tolist()
            if progress is not None:
                progress(len(returns), episodes)
    mean, se = _mean_se(returns)
    return {
        "episodes": episodes,
        "seed": seed,
        "mean": mean,
        "stderr": None if math.isnan(se) else se,
        "returns": returns,
    }


def _add_estimator(out: dict, label: str, history: bq.pg.History, records: dict) -> None:
    """The learning curve of one estimator, its steps to the threshold and their median."""
    returns = records["returns"].mean(-1).T  # seeds x N
    steps = records["lengths"].sum(-1).T.double().cumsum(-1)  # seeds x N
    out["curves"][label] = _train_curve(returns, steps, records["evaluation"])
    out["curves"][label]["completed"] = history.completed
    hits = _steps_to_threshold(returns, steps, out["threshold"])
    out["steps_to_threshold"][label] = hits
    ordered = sorted(h if h is not None else math.inf for h in hits)
    mid = ordered[(len(ordered) - 1) // 2], ordered[len(ordered) // 2]
    median = (mid[0] + mid[1]) / 2
    out["median_steps_to_threshold"][label] = median if math.isfinite(median) else None


def _train_curve(returns: Tensor, steps: Tensor, evaluation: Tensor | None) -> dict:
    """One estimator's learning curve from the ``seeds x N`` mean returns of its updates and
    the cumulative environment steps (and the ``(N + 1) x seeds`` evaluations, if any)."""
    grid, grid_mean, grid_se = _grid_curve(steps, returns)
    curve = {
        "env_steps": steps.mean(0).tolist(),
        "return": returns.mean(0).tolist(),
        "stderr": _stderr(returns),
        "grid": {"env_steps": grid, "return": grid_mean, "stderr": grid_se},
        "per_seed": {"return": returns.tolist(), "env_steps": steps.tolist()},
    }
    if evaluation is not None:
        ev = evaluation.T  # seeds x (N + 1)
        curve["evaluation"] = ev.mean(0).tolist()
        curve["evaluation_stderr"] = _stderr(ev)
    return curve


def _stderr(values: Tensor) -> list:
    """The standard error over the seeds (rows) of ``seeds x N`` values: ``None`` per column
    for one seed, where none exists (``null`` in JSON)."""
    seeds = values.shape[0]
    if seeds < 2:
        return [None] * values.shape[1]
    return (values.std(0) / math.sqrt(seeds)).tolist()


def _steps_to_threshold(returns: Tensor, steps: Tensor, threshold: float | None) -> list:
    """Per seed, the environment steps when its mean return first reached ``threshold``
    (``None`` where it never did, or without a threshold)."""
    hits = []
    for s in range(returns.shape[0]):
        reached = (returns[s] >= threshold).nonzero() if threshold is not None else []
        hits.append(steps[s, reached[0, 0]].item() if len(reached) else None)
    return hits


def interruption(out: dict) -> str | None:
    """``"interrupted after k of N updates"`` for a :func:`gym_train` record cut short by
    Ctrl-C (``k`` those of its last estimator), ``None`` for a finished one."""
    if not out.get("interrupted"):
        return None
    last = list(out["curves"].values())[-1]
    return f"interrupted after {last['completed']} of {out['config']['num_updates']} updates"


def _seeds(n: int) -> str:
    return "1 seed" if n == 1 else f"{n} seeds"


def _mean_cell(mean: float, stderr: float | None) -> str:
    """``mean +- s.e.``, or the mean alone where there is no standard error (one seed)."""
    return f"{mean:.1f}" if stderr is None else f"{mean:.1f} +- {stderr:.1f}"


def format_gym_train(out: dict) -> str:
    """Final mean return +- s.e. (the mean alone for one seed) and the median environment steps
    to the threshold (and, after Ctrl-C, after how many updates the run was interrupted)."""
    stopped = interruption(out)
    lines = [
        (f"{stopped}: " if stopped else "")
        + f"{out['env']}: {_seeds(out['seeds'])}, {out['sample_size']} episodes per update, "
        f"threshold {out['threshold']}",
        "",
        "| estimator | step | first return | last return | env steps | median steps to "
        "threshold | seeds reaching it |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, c in out["curves"].items():
        hits = out["steps_to_threshold"][label]
        median = out["median_steps_to_threshold"][label]
        lines.append(
            f"| {label} | {out['learning_rate'][label]:g} | "
            f"{_mean_cell(c['return'][0], c['stderr'][0])} | "
            f"{_mean_cell(c['return'][-1], c['stderr'][-1])} | "
            f"{c['env_steps'][-1]:.0f} | {'not reached' if median is None else f'{median:.0f}'} "
            f"| {sum(h is not None for h in hits)}/{len(hits)} |"
        )
    return "\n".join(lines)


def gym_train_figure(out: dict):
    """The figure of a :func:`gym_train` record: per estimator the mean return over the seeds on
    the common grid of environment steps, +- one standard error (a band, with two seeds or
    more), and a marker per update at its mean environment steps; the title says how many
    seeds, and whether the run was interrupted."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.5, 4))
    ax = fig.subplots()
    for label, c in out["curves"].items():
        g = c["grid"]
        mean = torch.tensor(g["return"])
        (line,) = ax.plot(g["env_steps"], mean, label=label)
        if all(s is not None for s in g["stderr"]):
            se = torch.tensor(g["stderr"])
            ax.fill_between(
                g["env_steps"], mean - se, mean + se, alpha=0.25, color=line.get_color()
            )
        ax.plot(
            c["env_steps"], c["return"], linestyle="none", marker="o", markersize=3,
            color=line.get_color(),
        )  # fmt: skip
    if out["threshold"] is not None:
        ax.axhline(out["threshold"], color="black", linestyle=":", label="threshold")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean return of the update's episodes")
    title = f"{out['env']}, {_seeds(out['seeds'])}, {out['sample_size']} episodes per update"
    if out["seeds"] > 1:
        title += ", +- 1 standard error"
    stopped = interruption(out)
    ax.set_title(title + (f"\n{stopped}" if stopped else ""), fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_gym_train(out: dict, path: str) -> None:
    """:func:`gym_train_figure`, saved to ``path``."""
    gym_train_figure(out).savefig(path, dpi=100)
