"""Bayesian variants against tuned MCPG with 5 paths per update (the Figure 3 set-up).

Every algorithm gets the search of ``bpg tune`` (7 x 7 initial learning rates, 160 runs each,
tuning seed 12345, the lowest average exact cost after update 100) at M = 5, and its chosen
rates are rerun on the evaluation seed 0. MCPG is included so that the comparison is on one
search. Printed: the chosen rates and the average exact cost +- standard error after 10, 50 and
100 updates.

Run: ``python docs/scripts/moonshot_m5.py`` (about 15 minutes on one core;
``--algorithms MCPG BPG-M2`` for a subset).
"""

from __future__ import annotations

import argparse

import torch

from bpg import optimization_experiments, training, tuning

DEFAULT = ("MCPG", "BPG-M2", "BPG-M2-het", "BPG-var-M2-het")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algorithms", nargs="+", default=list(DEFAULT))
    parser.add_argument("--runs", type=int, default=4000, help="evaluation runs (4000)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for name in args.algorithms:
        if name not in training.ALGORITHMS:
            parser.error(
                f"unknown algorithm {name!r}; expected some of {list(training.ALGORITHMS)}"
            )
    config = tuning.TuneConfig(algorithms=tuple(args.algorithms), sample_sizes=(5,))
    out = tuning.tune(config)
    for name, by_m in out["best"].items():
        best = by_m["5"]
        print(f"{name}: rates {best['rates']}, tuning cost {best['final_cost']:.4f}", flush=True)
    evaluation = tuning.evaluate(out["best"], runs=args.runs)
    print(optimization_experiments.format_summary(evaluation))


if __name__ == "__main__":
    main()
