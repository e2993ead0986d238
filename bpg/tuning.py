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
    """The best grid point per algorithm and sample size, with every point's final cost.

    ``progress(done, total, label)`` is called after every update of every optimisation.
    """
    points = list(itertools.product(config.grid, config.grid))
    rates = torch.tensor(points, dtype=torch.float64).repeat_interleave(config.runs_per_point, 0)
    best, table = {}, {}
    total = len(config.algorithms) * len(config.sample_sizes) * config.num_updates
    done = 0
    for name in config.algorithms:
        best[name], table[name] = {}, {}
        for m in config.sample_sizes:
            callback = training.progress_callback(progress, done, total, f"tune {name} M={m}")
            history = training.run(
                training.RunConfig(
                    algorithm=name,
                    sample_size=m,
                    runs=len(rates),
                    num_updates=config.num_updates,
                    seed=config.seed,
                ),
                rates=rates,
                callback=callback,
            )
            done += config.num_updates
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
    return {"config": vars(config) | {"grid": list(config.grid)}, "best": best, "table": table}


def evaluate(
    best: dict, runs: int = 10_000, num_updates: int = 100, seed: int = 0, progress=None
) -> dict:
    """Rerun every algorithm at its tuned rates on the evaluation seed: figure-style curves.

    ``progress(done, total, label)`` is called after every update of every optimisation.
    """
    curves, stderr = {}, {}
    total = sum(len(by_m) for by_m in best.values()) * num_updates
    done = 0
    for name, by_m in best.items():
        curves[name], stderr[name] = {}, {}
        for m, choice in by_m.items():
            callback = training.progress_callback(progress, done, total, f"evaluate {name} M={m}")
            history = training.run(
                training.RunConfig(
                    algorithm=name,
                    sample_size=int(m),
                    runs=runs,
                    num_updates=num_updates,
                    seed=seed,
                    learning_rate=tuple(choice["rates"]),
                ),
                callback=callback,
            )
            done += num_updates
            costs = torch.stack(history.expected_return)
            curves[name][m] = costs.mean(-1).tolist()
            stderr[name][m] = (costs.std(-1) / math.sqrt(runs)).tolist()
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
