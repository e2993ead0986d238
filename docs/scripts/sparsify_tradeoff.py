"""The seed's online sparsification (Algorithm 1 with an ALD dictionary): accuracy against time.

For ALD thresholds from ``None`` (the full posterior) to 0.3 and sample sizes M = 20 to 500:
the mean dictionary size, the MSE of Models 1 and 2 against the exact gradient (seeded runs, the
sparsified and the full estimators on the same paths), how far the sparsified mean moves from the
full one, and the median wall time of one estimate on one problem with one thread.

* LQR at gain -0.2, std 1, exact Fisher information (the seed's and the journal's set-up).
* A larger policy with a known gradient: the Gaussian bandit in ``n`` dimensions
  (``a ~ N(theta, I)`` at ``theta = 0``, scores ``u = a``, ``G = I``, cost ``|a - 1|^2``, exact
  gradient ``-2``) for Model 1, whose quadratic Fisher kernel has rank ``(n + 1)(n + 2) / 2``
  (66 features at n = 10, 231 at n = 20).

Run: ``python docs/scripts/sparsify_tradeoff.py [--runs N] [--json PATH]`` (about two minutes).
Timings depend on the machine's load: run it on an idle one.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

import bq
import policies
import tasks

THRESHOLDS = (None, 1e-9, 1e-6, 1e-4, 1e-3, 1e-2, 0.05, 0.1, 0.3)
SIZES = (20, 50, 100, 200, 500)
#: the larger policy: (n, M) cases and thresholds
NDIM_CASES = ((10, 20), (10, 50), (10, 100), (10, 500), (20, 100), (20, 500))
NDIM_THRESHOLDS = (None, 1e-6, 1e-3, 1e-2, 0.1, 0.3, 0.6, 0.9)


def _models(fisher, threshold, bias: float) -> dict:
    return {
        "Model 1": bq.pg.Model1(fisher, sparsify=threshold),
        "Model 2": bq.pg.Model2(fisher, sparsify=threshold),
        f"Model 2, bias {bias:g}": bq.pg.Model2(fisher, bias=bias, sparsify=threshold),
    }


def _median_time(estimator, scores, returns, repeats: int) -> float:
    """Median wall time of one unbatched estimate, over the first ``repeats`` problems."""
    estimator.estimate(scores[0], returns[0])  # warm-up
    times = []
    for i in range(repeats):
        start = time.perf_counter()
        estimator.estimate(scores[i], returns[i])
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _cell(estimator, scores, returns, exact, full_mean, timing_repeats) -> dict:
    post = estimator.estimate(scores, returns)
    sq = (post.mean - exact).square().sum(-1)
    size = getattr(post, "dictionary_size", None)
    cell = {
        "mse": sq.mean().item(),
        "mse_se": (sq.std() / sq.numel() ** 0.5).item(),
        "dictionary_size": None if size is None else size.double().mean().item(),
        "seconds": _median_time(estimator, scores, returns, timing_repeats),
    }
    if full_mean is not None:
        shift = (post.mean - full_mean).norm(dim=-1) / exact.norm()
        cell["max_relative_shift"] = shift.max().item()
    return cell, post.mean


def lqr(runs: dict, seed: int, bias: float, timing_repeats: int) -> dict:
    task, policy = tasks.LQR(), policies.LinearGaussianPolicy(gain=-0.2, std=1.0)
    exact = task.gradient(policy).detach()
    fisher = task.fisher_information(policy).detach()
    generator = torch.Generator().manual_seed(seed)
    out = {}
    for m in SIZES:
        paths = tasks.rollout(task, policy, m, generator=generator, batch_shape=(runs[m],))
        u, r = paths.scores, paths.returns
        full = {}
        rows = {}
        for threshold in THRESHOLDS:
            row = {}
            for name, est in _models(fisher, threshold, bias).items():
                cell, mean = _cell(est, u, r, exact, full.get(name), timing_repeats)
                if threshold is None:
                    full[name] = mean
                else:
                    cell["mse_ratio_to_full"] = cell["mse"] / rows["full"][name]["mse"]
                row[name] = cell
            rows["full" if threshold is None else f"{threshold:g}"] = row
        # the full estimator batched over the runs: time per problem
        amortised = {}
        for name, est in _models(fisher, None, bias).items():
            start = time.perf_counter()
            est.estimate(u, r)
            amortised[name] = (time.perf_counter() - start) / runs[m]
        out[str(m)] = {"runs": runs[m], "rows": rows, "full_batched_seconds": amortised}
        print(f"  LQR, M = {m} done", flush=True)
    return {"exact_gradient": exact.tolist(), "sizes": out}


def format_lqr(out: dict) -> str:
    names = list(next(iter(out["sizes"].values()))["rows"]["full"])
    head = " | ".join(f"{n}: size, MSE, ms" for n in names)
    lines = [f"| M | threshold | {head} |", "|---|---|" + "---|" * len(names)]
    for m, part in out["sizes"].items():
        for label, row in part["rows"].items():
            cells = []
            for n in names:
                c = row[n]
                size = "-" if c["dictionary_size"] is None else f"{c['dictionary_size']:.2f}"
                cells.append(f"{size}, {c['mse']:.4g}, {1e3 * c['seconds']:.2f}")
            lines.append(f"| {m} | {label} | {' | '.join(cells)} |")
        batched = ", ".join(f"{n} {1e3 * s:.3f}" for n, s in part["full_batched_seconds"].items())
        label = f"full, batched over {part['runs']} runs (ms per problem)"
        lines.append(f"| {m} | {label} | {batched} |")
    return "\n".join(lines)


def ndim(runs: int, seed: int, timing_repeats: int) -> dict:
    generator = torch.Generator().manual_seed(seed)
    out = {}
    for n, m in NDIM_CASES:
        fisher = torch.eye(n, dtype=torch.float64)
        exact = torch.full((n,), -2.0, dtype=torch.float64)
        u = torch.randn(runs, m, n, dtype=torch.float64, generator=generator)
        r = (u - 1.0).square().sum(-1)
        rows, full = {}, None
        for threshold in NDIM_THRESHOLDS:
            est = bq.pg.Model1(fisher, sparsify=threshold)
            cell, mean = _cell(est, u, r, exact, full, timing_repeats)
            if threshold is None:
                full, mse_full = mean, cell["mse"]
            else:
                cell["mse_ratio_to_full"] = cell["mse"] / mse_full
            rows["full" if threshold is None else f"{threshold:g}"] = cell
        mc = (bq.pg.MonteCarlo().estimate(u, r).mean - exact).square().sum(-1).mean().item()
        out[f"{n}/{m}"] = {"n": n, "M": m, "features": (n + 1) * (n + 2) // 2, "mc_mse": mc}
        out[f"{n}/{m}"]["rows"] = rows
        print(f"  n = {n}, M = {m} done", flush=True)
    return out


def format_ndim(out: dict) -> str:
    lines = [
        "| n (features) | M | threshold | dictionary size | Model 1 MSE | / full | "
        "max shift / |g| | ms per estimate |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for case in out.values():
        for label, c in case["rows"].items():
            size = "-" if c["dictionary_size"] is None else f"{c['dictionary_size']:.1f}"
            ratio = f"{c['mse_ratio_to_full']:.3f}" if "mse_ratio_to_full" in c else "-"
            shift = f"{c['max_relative_shift']:.2g}" if "max_relative_shift" in c else "-"
            lines.append(
                f"| {case['n']} ({case['features']}) | {case['M']} | {label} | {size} | "
                f"{c['mse']:.4g} | {ratio} | {shift} | {1e3 * c['seconds']:.2f} |"
            )
        lines.append(
            f"| {case['n']} ({case['features']}) | {case['M']} | Monte Carlo | | "
            f"{case['mc_mse']:.4g} | | | |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200, help="LQR runs for M <= 100")
    parser.add_argument("--ndim-runs", type=int, default=50, help="runs of the larger policy")
    parser.add_argument("--timing-repeats", type=int, default=25)
    parser.add_argument("--bias", type=float, default=2.0, help="Model 2's bias in one column")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="write the numbers to this path")
    args = parser.parse_args()
    torch.set_num_threads(1)
    # the sparsified estimators loop over the runs: fewer runs for the larger samples
    runs = {m: max(args.runs // (1 if m <= 100 else 2 if m <= 200 else 4), 1) for m in SIZES}
    repeats = min(args.timing_repeats, *runs.values(), args.ndim_runs)
    out = {"config": vars(args) | {"runs_per_size": runs, "thresholds": list(THRESHOLDS)}}
    out["lqr"] = lqr(runs, args.seed, args.bias, repeats)
    print("LQR (dictionary size, MSE, median ms per estimate):\n" + format_lqr(out["lqr"]))
    out["ndim"] = ndim(args.ndim_runs, args.seed + 1, repeats)
    print("\nn-dim Gaussian bandit, Model 1:\n" + format_ndim(out["ndim"]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
