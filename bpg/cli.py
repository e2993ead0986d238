"""``bpg``: the command line. Arguments are parsed here and nowhere else."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _demo(args: argparse.Namespace) -> int:
    from bpg import demo

    config = demo.DemoConfig(sample_sizes=tuple(args.sizes), seed=args.seed)
    print(demo.format_table(demo.run(config)))
    return 0


def _write_json(out: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2))
    print(f"wrote {path}")


def _reproduce(args: argparse.Namespace) -> int:
    from bpg import gradient_experiments as exp

    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path = Path(args.json) if args.json else out_dir / f"{args.experiment}.json"
    start = time.perf_counter()
    if args.experiment == "table2":
        out = exp.table2(exp.Table2Config(runs=args.runs, seed=args.seed))
        print(exp.format_table2(out))
    elif args.experiment == "fig1":
        out = exp.figure1(exp.Figure1Config(runs=args.runs, seed=args.seed))
        print(exp.format_figure1(out))
        if not args.no_plot:
            exp.plot_figure1(out, str(out_dir / "fig1.png"))
            print(f"wrote {out_dir / 'fig1.png'}")
    else:  # noisy
        config = exp.Figure1Config(
            runs=args.runs, seed=args.seed, reward_noise_variance=args.reward_noise
        )
        out = exp.noisy_rewards(config)
        print("noisy rewards:\n" + exp.format_figure1(out["noisy"]))
        print("noiseless rewards:\n" + exp.format_figure1(out["noiseless"]))
        if not args.no_plot:
            exp.plot_figure1(out["noisy"], str(out_dir / "noisy.png"), reference=out["noiseless"])
            print(f"wrote {out_dir / 'noisy.png'}")
    elapsed = time.perf_counter() - start
    out["elapsed_seconds"] = elapsed
    _write_json(out, json_path)
    print(f"{args.experiment}: {elapsed:.1f} s")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bpg", description="Bayesian quadrature and Bayesian policy gradient."
    )
    commands = parser.add_subparsers(dest="command")
    demo = commands.add_parser("demo", help="the main job: BQ vs Monte Carlo on a test integral")
    demo.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=[10, 20, 40, 80],
        help="numbers of function evaluations (default: 10 20 40 80)",
    )
    demo.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    demo.set_defaults(handler=_demo)

    rep = commands.add_parser("reproduce", help="reproduce a table or figure of the journal paper")
    rep.add_argument(
        "experiment",
        choices=["table2", "fig1", "noisy"],
        help="table2: bandit; fig1: LQR gradient errors; noisy: fig1 with noisy "
        "rewards (journal Figure 2)",
    )
    rep.add_argument("--runs", type=int, default=10_000, help="independent runs (default 10000)")
    rep.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    rep.add_argument(
        "--reward-noise",
        type=float,
        default=1.0,
        help="reward noise variance for `noisy` (default: 1)",
    )
    rep.add_argument("--out", default="results", help="folder for figures and JSON (results/)")
    rep.add_argument("--json", default=None, help="path of the JSON of numbers")
    rep.add_argument("--no-plot", action="store_true", help="skip the figure")
    rep.set_defaults(handler=_reproduce)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:  # the main job on built-in defaults
        args = parser.parse_args(["demo"])
    if getattr(args, "runs", 1) < 1:
        parser.error(f"--runs must be at least 1, got {args.runs}")
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
