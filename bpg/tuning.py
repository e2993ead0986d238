"""Learning-rate selection on one common grid, with one selection rule, for every algorithm.

Each grid point is a pair of initial learning rates ``(beta_k1, beta_k2)``; all grid points and
their runs are one batched optimisation (a run's rates are part of its batch entry). The rule:
the lowest average exact expected cost after the last update, on a tuning seed that differs from
the seed of the reported experiments.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch

from bpg import training

GRID = (0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0)


@dataclass(frozen=True)
class TuneConfig:
    algorithms: tuple[str, ...] = ("MCPG", "BPG", "BPNG", "BPG-var", "BPG-snr")
    sample_sizes: tuple[int, ...] = training.SAMPLE_SIZES
    grid: tuple[float, ...] = GRID
    runs_per_point: int = 160
    num_updates: int = 100
    seed: int = 12345


def tune(config: TuneConfig = TuneConfig(), progress=None) -> dict:
    """The best grid point per algorithm and sample size, with every point's final cost."""
    points = list(itertools.product(config.grid, config.grid))
    rates = torch.tensor(points, dtype=torch.float64).repeat_interleave(config.runs_per_point, 0)
    best, table = {}, {}
    for name in config.algorithms:
        best[name], table[name] = {}, {}
        for m in config.sample_sizes:
            history = training.run(
                training.RunConfig(
                    algorithm=name,
                    sample_size=m,
                    runs=len(rates),
                    num_updates=config.num_updates,
                    seed=config.seed,
                ),
                rates=rates,
            )
            final = history.expected_return[-1].reshape(len(points), config.runs_per_point)
            means = final.mean(-1)
            means = torch.where(torch.isfinite(means), means, torch.inf)
            i = int(means.argmin())
            best[name][str(m)] = {
                "rates": list(points[i]),
                "final_cost": means[i].item(),
                "stderr": (final[i].std() / math.sqrt(final.shape[-1])).item(),
            }
            table[name][str(m)] = {
                f"{a:g},{b:g}": v for (a, b), v in zip(points, means.tolist(), strict=True)
            }
            if progress is not None:
                progress(name, m, best[name][str(m)])
    return {"config": vars(config) | {"grid": list(config.grid)}, "best": best, "table": table}


def evaluate(
    best: dict, runs: int = 10_000, num_updates: int = 100, seed: int = 0, progress=None
) -> dict:
    """Rerun every algorithm at its tuned rates on the evaluation seed: figure-style curves."""
    curves, stderr = {}, {}
    for name, by_m in best.items():
        curves[name], stderr[name] = {}, {}
        for m, choice in by_m.items():
            history = training.run(
                training.RunConfig(
                    algorithm=name,
                    sample_size=int(m),
                    runs=runs,
                    num_updates=num_updates,
                    seed=seed,
                    learning_rate=tuple(choice["rates"]),
                )
            )
            costs = torch.stack(history.expected_return)
            curves[name][m] = costs.mean(-1).tolist()
            stderr[name][m] = (costs.std(-1) / math.sqrt(runs)).tolist()
            if progress is not None:
                progress(name, m)
    sizes = sorted({int(m) for by_m in best.values() for m in by_m})
    paths = {name: {m: float(m) for m in by_m} for name, by_m in best.items()}
    return {
        "figure": "tuned",
        "sample_sizes": sizes,
        "optimum": training.OPTIMUM,
        "runs": runs,
        "curves": curves,
        "stderr": stderr,
        "paths_per_update": paths,
    }
