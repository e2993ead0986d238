"""``bpg``: the command line. Arguments are parsed here and nowhere else."""

from __future__ import annotations

import argparse
import sys


def _demo(args: argparse.Namespace) -> int:
    from bpg import demo

    config = demo.DemoConfig(sample_sizes=tuple(args.sizes), seed=args.seed)
    print(demo.format_table(demo.run(config)))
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
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:  # the main job on built-in defaults
        args = parser.parse_args(["demo"])
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
