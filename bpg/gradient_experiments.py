"""Reproductions of the journal's gradient-estimation experiments (section 6.1 and 6.2.1).

* :func:`table2`: the bandit, MC and BQ (Models 1 and 2) on the same sample, M = 10 and 100.

"Model 2" is the journal's Model 2, the papers' Fisher kernel :math:`u^\top G^{-1} u'`
(``bias=0``), so that the tables compare with the journal; "Model 2 (c = n)" is the library's
default Model 2, whose kernel :math:`c + u^\top G^{-1} u'` carries the constant ``c = n``.
* :func:`figure1`: the LQR, MSE and mean absolute angular error against the exact gradient.
* :func:`noisy_rewards`: the LQR with noisy rewards (journal Figure 2): BQ with and without noise.

Every experiment is batched over runs: the runs of one chunk are one batch dimension of every
rollout and estimator call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

import bq
import policies
import tasks

#: Journal Table 2: (mean, std) per gradient component, for MC and BQ at M = 10 and 100
JOURNAL_TABLE2 = {
    "r(a) = a": {
        "exact": [1.0, 0.0],
        "MC(10)": [(0.995, 0.438), (-0.001, 0.977)],
        "BQ(10)": [(0.986, 0.050), (0.001, 0.060)],
        "MC(100)": [(1.000, 0.140), (0.004, 0.317)],
        "BQ(100)": [(1.000, 0.000001), (0.000, 0.000004)],
    },
    "r(a) = a^2": {
        "exact": [0.0, 2.0],
        "MC(10)": [(0.014, 1.246), (2.034, 2.831)],
        "BQ(10)": [(0.001, 0.082), (1.925, 0.226)],
        "MC(100)": [(0.005, 0.390), (1.987, 0.857)],
        "BQ(100)": [(0.000, 0.000003), (2.000, 0.000011)],
    },
}


def _estimators(fisher: Tensor, reward_noise: bq.pg.RewardNoise | None = None) -> dict:
    return {
        "MC": bq.pg.MonteCarlo(fisher),
        "Model 1": bq.pg.Model1(fisher, reward_noise=reward_noise),
        # the journal's Model 2: the papers' kernel, without the constant
        "Model 2": bq.pg.Model2(fisher, reward_noise=reward_noise, bias=0.0),
        # the library's default: the kernel n + u^T G^-1 u'
        "Model 2 (c = n)": bq.pg.Model2(fisher, reward_noise=reward_noise),
    }


def _chunks(runs: int, chunk: int):
    done = 0
    while done < runs:
        size = min(chunk, runs - done)
        yield size
        done += size


# --- Table 2 -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Table2Config:
    runs: int = 10_000
    sample_sizes: tuple[int, ...] = (10, 100)
    seed: int = 0


def table2(config: Table2Config = Table2Config(), progress=None) -> dict:
    """Mean and standard deviation over runs of each estimate, for both bandit rewards.

    ``progress(done, total, label)`` is called after each reward and sample size.
    """
    total, done = 2 * len(config.sample_sizes), 0
    policy = policies.GaussianBanditPolicy(0.0, 1.0)
    fisher = policy.fisher_information()
    generator = torch.Generator().manual_seed(config.seed)
    results = {}
    for name, task in (
        ("r(a) = a", tasks.Bandit.linear()),
        ("r(a) = a^2", tasks.Bandit.quadratic()),
    ):
        rows = {"exact": task.gradient(policy).tolist()}
        for m in config.sample_sizes:
            if progress is not None:
                progress(done, total, f"{name}, M={m}")
            paths = tasks.rollout(task, policy, m, generator=generator, batch_shape=(config.runs,))
            for label, estimator in _estimators(fisher).items():
                means = estimator.estimate(paths.scores, paths.returns).mean  # runs x n
                rows[f"{label}({m})"] = {
                    "mean": means.mean(0).tolist(),
                    "std": means.std(0).tolist(),
                }
            done += 1
        results[name] = rows
    if progress is not None:
        progress(done, total, "done")
    return {
        "config": vars(config) | {"sample_sizes": list(config.sample_sizes)},
        "results": results,
        "journal": JOURNAL_TABLE2,
    }


def format_table2(out: dict) -> str:
    lines = [
        "| reward | estimator | mean (theta1, theta2) | std (theta1, theta2) | journal |",
        "|---|---|---|---|---|",
    ]
    for reward, rows in out["results"].items():
        exact = ", ".join(f"{v:.3f}" for v in rows["exact"])
        lines.append(f"| {reward} | exact | {exact} | | |")
        journal = out["journal"][reward]
        for label, row in rows.items():
            if label == "exact":
                continue
            key = label.replace("Model 1", "BQ")
            ref = journal.get(key)
            ref_text = (
                ""
                if ref is None or not label.startswith(("MC", "Model 1"))
                else ", ".join(f"{m:.3f} +- {s:.3g}" for m, s in ref)
            )
            lines.append(
                f"| {reward} | {label} | {', '.join(f'{v:.3f}' for v in row['mean'])} | "
                f"{', '.join(f'{v:.3g}' for v in row['std'])} | {ref_text} |"
            )
    return "\n".join(lines)


# --- Figure 1 and the noisy-reward experiment ---------------------------------------------------
@dataclass(frozen=True)
class Figure1Config:
    runs: int = 10_000
    sample_sizes: tuple[int, ...] = tuple(range(5, 101, 5))
    gain: float = -0.2
    std: float = 1.0
    reward_noise_variance: float = 0.0
    chunk: int = 2_500
    seed: int = 0


@dataclass
class _Accumulator:
    """Running sums of squared errors and angles, per estimator and sample size."""

    sums: dict = field(default_factory=dict)

    def add(self, key, sq_error: Tensor, angle: Tensor) -> None:
        s = self.sums.setdefault(key, [0.0, 0.0, 0.0, 0.0, 0])
        s[0] += sq_error.sum().item()
        s[1] += sq_error.square().sum().item()
        s[2] += angle.sum().item()
        s[3] += angle.square().sum().item()
        s[4] += sq_error.numel()

    def summary(self, key) -> dict:
        se, se2, an, an2, n = self.sums[key]
        mse, ang = se / n, an / n
        return {
            "mse": mse,
            "mse_se": math.sqrt(max(se2 / n - mse**2, 0.0) / n),
            "angle": ang,
            "angle_se": math.sqrt(max(an2 / n - ang**2, 0.0) / n),
        }


def _errors(estimate: Tensor, truth: Tensor) -> tuple[Tensor, Tensor]:
    sq = (estimate - truth).square().sum(-1)
    cos = (estimate @ truth) / (estimate.norm(dim=-1) * truth.norm()).clamp_min(1e-300)
    return sq, torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0)))


def figure1(config: Figure1Config = Figure1Config(), progress=None) -> dict:
    """MSE and mean absolute angular error of MC and BQ (Models 1 and 2, Model 2 with and without
    its constant) on the LQR.

    For each run, ``max(sample_sizes)`` paths are drawn and each sample size uses the first ``M``
    of them, so the estimators and the sample sizes share paths, as in the journal.
    ``progress(done, total, label)`` is called after each chunk of runs and sample size.
    """
    total = math.ceil(config.runs / config.chunk) * len(config.sample_sizes)
    done = 0
    noisy = config.reward_noise_variance > 0
    task = tasks.LQR(reward_noise_variance=config.reward_noise_variance)
    policy = policies.LinearGaussianPolicy(config.gain, config.std)
    truth = task.gradient(policy).detach()
    fisher = task.fisher_information(policy).detach()
    reward_noise = bq.pg.RewardNoise(config.reward_noise_variance, task.horizon) if noisy else None
    estimators = _estimators(fisher, reward_noise)
    generator = torch.Generator().manual_seed(config.seed)
    acc = _Accumulator()
    for size in _chunks(config.runs, config.chunk):
        paths = tasks.rollout(
            task, policy, max(config.sample_sizes), generator=generator, batch_shape=(size,)
        )
        for m in config.sample_sizes:
            if progress is not None:
                progress(done, total, f"M={m}")
            sub = paths.first(m)
            for label, estimator in estimators.items():
                est = estimator.estimate(sub.scores, sub.returns).mean
                acc.add((label, m), *_errors(est, truth))
            done += 1
    if progress is not None:
        progress(done, total, "done")
    curves = {
        label: {str(m): acc.summary((label, m)) for m in config.sample_sizes}
        for label in estimators
    }
    return {
        "config": vars(config) | {"sample_sizes": list(config.sample_sizes)},
        "exact_gradient": truth.tolist(),
        "fisher": fisher.tolist(),
        "curves": curves,
    }


def format_figure1(out: dict) -> str:
    labels = list(out["curves"])
    bayesian = [lab for lab in labels if lab != "MC"]
    head = " | ".join(f"{lab} MSE | {lab} angle" for lab in labels)
    ratios_head = " | ".join(f"MC / {lab}" for lab in bayesian)
    lines = [
        f"| M | {head} | {ratios_head} |",
        "|---|" + "---|" * (2 * len(labels) + len(bayesian)),
    ]
    for m in out["config"]["sample_sizes"]:
        cells = []
        for lab in labels:
            s = out["curves"][lab][str(m)]
            cells.append(f"{s['mse']:.4g} | {s['angle']:.2f}")
        mc = out["curves"]["MC"][str(m)]["mse"]
        ratios = " | ".join(f"{mc / out['curves'][lab][str(m)]['mse']:.1f}" for lab in bayesian)
        lines.append(f"| {m} | {' | '.join(cells)} | {ratios} |")
    return "\n".join(lines)


def plot_figure1(out: dict, path: str, reference: dict | None = None) -> None:
    """The journal's layout: rows Model 1 and Model 2, columns MSE (log) and angle.

    The Model 2 row carries both Model 2 curves: the journal's kernel and the default ``c = n``.
    With ``reference`` (the noiseless run), each Bayesian curve has a dashed noiseless twin.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = out["config"]["sample_sizes"]
    colours = {"Model 1": "tab:blue", "Model 2": "tab:blue", "Model 2 (c = n)": "tab:green"}
    legends = {
        "Model 1": "BQ (Model 1)",
        "Model 2": "BQ (Model 2, c = 0)",
        "Model 2 (c = n)": "BQ (Model 2, c = n)",
    }
    fig, axes = plt.subplots(2, 2, figsize=(9, 6.5), sharex=True)
    for row, models in enumerate((["Model 1"], ["Model 2", "Model 2 (c = n)"])):
        models = [label for label in models if label in out["curves"]]
        for col, (key, ylabel) in enumerate(
            (("mse", "mean squared error"), ("angle", "mean absolute angular error (deg)"))
        ):
            ax = axes[row, col]
            # (source, label, legend, colour, dashed)
            series = [(out, "MC", "MC", "tab:red", False)]
            for label in models:
                legend = legends[label]
                series.append((out, label, legend, colours[label], False))
                if reference is not None:
                    series.append(
                        (reference, label, f"{legend}, noiseless rewards", colours[label], True)
                    )
            for source, label, legend, colour, dashed in series:
                vals = [source["curves"][label][str(m)][key] for m in sizes]
                errs = [source["curves"][label][str(m)][f"{key}_se"] for m in sizes]
                ax.errorbar(
                    sizes,
                    vals,
                    yerr=errs,
                    label=legend,
                    color=colour,
                    marker="o",
                    markersize=3,
                    capsize=2,
                    linestyle="--" if dashed else "-",
                    alpha=0.55 if dashed else 1.0,
                )
            if key == "mse":
                ax.set_yscale("log")
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
            if row == 1:
                ax.set_xlabel("number of paths M")
            ax.legend(fontsize=8)
    noise = out["config"]["reward_noise_variance"]
    fig.suptitle(
        f"LQR gradient estimation, {out['config']['runs']} runs"
        + (f", reward noise variance {noise:g}" if noise else "")
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def noisy_rewards(
    config: Figure1Config = Figure1Config(reward_noise_variance=1.0), progress=None
) -> dict:
    """The journal's Figure 2: BQ estimates with noisy rewards beside those without noise.

    ``progress(done, total, label)`` counts the steps of both :func:`figure1` runs together.
    """

    def part(offset: int, what: str):
        if progress is None:
            return None
        return lambda done, total, label: progress(
            offset * total + done, 2 * total, f"{what}, {label}"
        )

    noiseless = figure1(
        Figure1Config(**(vars(config) | {"reward_noise_variance": 0.0})), part(0, "noiseless")
    )
    noisy = figure1(config, part(1, "noisy"))
    return {"noisy": noisy, "noiseless": noiseless}
