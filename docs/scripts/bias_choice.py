"""Model 2's bias feature: the constant ``c`` of the kernel ``c + u^T G^-1 u'``, measured.

The tables behind the choice of ``Model2(bias=...)``'s default in ``docs/policy_gradient.md``,
all with the default fitted noise and the exact Fisher information:

* (a) Table 2's bandit (``r = a`` and ``r = a^2``): mean of the estimate, its bias against the
  exact gradient, its standard deviation over runs and the mean posterior standard deviation.
* (b) Figure 1's LQR (gain -0.2, std 1, M = 5, 10, ..., 100): MSE of Model 2 against the exact
  gradient, relative to Monte Carlo's on the same paths, and the mean squared z-score.
* (c) A Gaussian bandit in ``n`` dimensions (``a ~ N(theta, I)`` at ``theta = 0``, scores
  ``u = a``, ``G = I``, cost ``|a - 1|^2``, exact gradient ``-2``; n = 2, 10, 50): whether ``c``
  should be an absolute number or relative to the mean of the Fisher part's diagonal,
  ``E[u^T G^-1 u] = n``.

Every cell is one batched estimator call on ``runs x M x n`` scores. Run:
``python docs/scripts/bias_choice.py [--runs N] [--json PATH]`` (90 s on one core).
"""

from __future__ import annotations

import argparse
import json
import math

import torch
from torch import Tensor

import bq
import policies
import tasks

#: absolute biases; on the 2-parameter problems ``2`` is ``c = n``
BIASES = (0.0, 0.1, 1.0, 2.0, 10.0, 100.0)
BANDIT_SIZES = (5, 10, 20, 40, 100)
LQR_SIZES = tuple(range(5, 101, 5))
#: part (c): dimensions, sample sizes, absolute biases and biases relative to n
NDIM_DIMS = (2, 10, 50)
NDIM_SIZES = (5, 10, 20, 50, 100, 200)
NDIM_ABSOLUTE = (0.0, 0.1, 1.0, 10.0)
NDIM_RELATIVE = (0.1, 0.5, 1.0, 5.0, 10.0)


def _label(c: float) -> str:
    return f"c={c:g}"


def _fmt(values) -> str:
    return ", ".join(f"{v:.3g}" for v in values)


# --- (a) Table 2's bandit -------------------------------------------------------------------
def bandit(runs: int, seed: int) -> dict:
    policy = policies.GaussianBanditPolicy(0.0, 1.0)
    fisher = policy.fisher_information()
    generator = torch.Generator().manual_seed(seed)
    out = {}
    problems = (("r(a) = a", tasks.Bandit.linear()), ("r(a) = a^2", tasks.Bandit.quadratic()))
    for name, task in problems:
        exact = task.gradient(policy).detach()
        paths = tasks.rollout(
            task, policy, max(BANDIT_SIZES), generator=generator, batch_shape=(runs,)
        )
        rows = {}
        for m in BANDIT_SIZES:
            sub = paths.first(m)
            for c in BIASES:
                post = bq.pg.Model2(fisher, bias=c, noise_model="homoscedastic").estimate(
                    sub.scores, sub.returns
                )
                mean = post.mean  # runs x n
                rows[f"{m}/{_label(c)}"] = {
                    "M": m,
                    "bias_c": c,
                    "mean": mean.mean(0).tolist(),
                    "bias": (mean.mean(0) - exact).tolist(),
                    "std": mean.std(0).tolist(),
                    "posterior_std": post.variance.sqrt().mean(0).tolist(),
                }
        out[name] = {"exact": exact.tolist(), "rows": rows}
    return out


def format_bandit(out: dict) -> str:
    lines = [
        "| reward | M | c | mean | bias | std over runs | mean posterior std |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, part in out.items():
        for row in part["rows"].values():
            lines.append(
                f"| {name} | {row['M']} | {row['bias_c']:g} | {_fmt(row['mean'])} | "
                f"{_fmt(row['bias'])} | {_fmt(row['std'])} | {_fmt(row['posterior_std'])} |"
            )
    return "\n".join(lines)


# --- (b) Figure 1's LQR ---------------------------------------------------------------------
def _summary(sq: Tensor) -> dict:
    return {"mse": sq.mean().item(), "mse_se": (sq.std() / math.sqrt(sq.numel())).item()}


def lqr(runs: int, seed: int, chunk: int = 2500) -> dict:
    task, policy = tasks.LQR(), policies.LinearGaussianPolicy(gain=-0.2, std=1.0)
    exact = task.gradient(policy).detach()
    fisher = task.fisher_information(policy).detach()
    generator = torch.Generator().manual_seed(seed)
    sq = {(k, m): [] for m in LQR_SIZES for k in ("MC", *BIASES)}
    z2 = {(c, m): [] for m in LQR_SIZES for c in BIASES}
    done = 0
    while done < runs:
        size = min(chunk, runs - done)
        paths = tasks.rollout(
            task, policy, max(LQR_SIZES), generator=generator, batch_shape=(size,)
        )
        for m in LQR_SIZES:
            sub = paths.first(m)
            mc = bq.pg.MonteCarlo().estimate(sub.scores, sub.returns).mean
            sq[("MC", m)].append((mc - exact).square().sum(-1))
            for c in BIASES:
                post = bq.pg.Model2(fisher, bias=c, noise_model="homoscedastic").estimate(
                    sub.scores, sub.returns
                )
                err = post.mean - exact
                sq[(c, m)].append(err.square().sum(-1))
                z2[(c, m)].append((err.square() / post.variance).mean(-1))
        done += size
    sq = {key: torch.cat(v) for key, v in sq.items()}
    rows = {}
    for m in LQR_SIZES:
        mc = sq[("MC", m)]
        rows[str(m)] = {"MC": _summary(mc)}
        for c in BIASES:
            s = sq[(c, m)]
            diff = s - sq[(2.0, m)]  # paired against c = n
            rows[str(m)][_label(c)] = _summary(s) | {
                "ratio_to_mc": (s.mean() / mc.mean()).item(),
                "mean_z2": torch.cat(z2[(c, m)]).mean().item(),
                "paired_diff_vs_n_in_se": (
                    diff.mean() / (diff.std() / math.sqrt(diff.numel())).clamp_min(1e-300)
                ).item(),
            }
    decision = {}
    for c in BIASES:
        ratios = [rows[str(m)][_label(c)]["ratio_to_mc"] for m in LQR_SIZES]
        worse = [m for m in LQR_SIZES if rows[str(m)][_label(c)]["paired_diff_vs_n_in_se"] > 2]
        better = [m for m in LQR_SIZES if rows[str(m)][_label(c)]["paired_diff_vs_n_in_se"] < -2]
        decision[_label(c)] = {
            "geomean_ratio_to_mc": math.exp(sum(map(math.log, ratios)) / len(ratios)),
            "max_ratio_to_mc": max(ratios),
            "sizes_worse_than_n": worse,
            "sizes_better_than_n": better,
        }
    return {"exact_gradient": exact.tolist(), "rows": rows, "decision": decision}


def format_lqr(out: dict) -> str:
    head = " | ".join(f"c={c:g}" for c in BIASES)
    lines = [f"| M | MC MSE | {head} |", "|---|---|" + "---|" * len(BIASES)]
    for m, row in out["rows"].items():
        cells = [f"{row[_label(c)]['ratio_to_mc']:.4f}" for c in BIASES]
        lines.append(f"| {m} | {row['MC']['mse']:.4g} | {' | '.join(cells)} |")
    lines += [
        "",
        "| c | geometric mean of MSE / MC over M | worst MSE / MC | M worse than c = n "
        "(paired, > 2 SE) | M better than c = n | mean z^2 at M = 10, 50, 100 |",
        "|---|---|---|---|---|---|",
    ]
    for c in BIASES:
        d = out["decision"][_label(c)]
        z = [out["rows"][str(m)][_label(c)]["mean_z2"] for m in (10, 50, 100)]
        lines.append(
            f"| {c:g} | {d['geomean_ratio_to_mc']:.4f} | {d['max_ratio_to_mc']:.4f} | "
            f"{d['sizes_worse_than_n'] or '-'} | {d['sizes_better_than_n'] or '-'} | {_fmt(z)} |"
        )
    return "\n".join(lines)


# --- (c) the Gaussian bandit in n dimensions ------------------------------------------------
def ndim(runs: int, seed: int) -> dict:
    generator = torch.Generator().manual_seed(seed)
    out = {}
    for n in NDIM_DIMS:
        fisher = torch.eye(n, dtype=torch.float64)
        exact = torch.full((n,), -2.0, dtype=torch.float64)  # grad |theta - 1|^2 + n at 0
        scores = torch.randn(runs, max(NDIM_SIZES), n, dtype=torch.float64, generator=generator)
        returns = (scores - 1.0).square().sum(-1)
        biases = {_label(c): c for c in NDIM_ABSOLUTE}
        biases |= {f"c={k:g}n": k * n for k in NDIM_RELATIVE}
        rows = {}
        for m in NDIM_SIZES:
            u, r = scores[:, :m], returns[:, :m]
            mc = (bq.pg.MonteCarlo().estimate(u, r).mean - exact).square().sum(-1).mean()
            rows[str(m)] = {"MC": mc.item()}
            for label, c in biases.items():
                est = bq.pg.Model2(fisher, bias=c, noise_model="homoscedastic").estimate(u, r).mean
                rows[str(m)][label] = ((est - exact).square().sum(-1).mean() / mc).item()
        out[str(n)] = {"biases": biases, "rows": rows}
    return out


def format_ndim(out: dict) -> str:
    labels = list(next(iter(out.values()))["biases"])
    lines = [
        f"| n | M | MC MSE | {' | '.join(labels)} |",
        "|---|---|---|" + "---|" * len(labels),
    ]
    for n, part in out.items():
        for m, row in part["rows"].items():
            best = min(row[lab] for lab in labels)
            cells = [
                f"**{row[lab]:.3g}**" if row[lab] == best else f"{row[lab]:.3g}" for lab in labels
            ]
            lines.append(f"| {n} | {m} | {row['MC']:.3g} | {' | '.join(cells)} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10_000, help="runs of (a) and (b)")
    parser.add_argument("--ndim-runs", type=int, default=2_000, help="runs of (c)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="write the numbers to this path")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = {"config": vars(args) | {"biases": list(BIASES)}}
    out["bandit"] = bandit(args.runs, args.seed)
    print("(a) Table 2's bandit, Model 2, fitted noise", flush=True)
    print(format_bandit(out["bandit"]), flush=True)
    out["lqr"] = lqr(args.runs, args.seed + 1)
    print("\n(b) LQR: Model 2's MSE / Monte Carlo's\n" + format_lqr(out["lqr"]), flush=True)
    out["ndim"] = ndim(args.ndim_runs, args.seed + 2)
    print("\n(c) n-dim Gaussian bandit: Model 2's MSE / MC's\n" + format_ndim(out["ndim"]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
