"""``bpg``: the command line. Arguments are parsed here (and by the subcommands that
:mod:`bpg.reproduce` adds) and nowhere else.

The commands are ``demo``, ``quadrature``, ``train``, ``evaluate``, ``tune`` and ``reproduce
EXPERIMENT``, one subcommand per experiment, built from the registry
:data:`bpg.reproduce.EXPERIMENTS`; the names of the estimators and update rules come from
:mod:`bpg.choices`.

Every failure ends with one line on stderr, ``bpg: error: ...``, and exit status 2 for bad input
(a bad option or value, an option that does not apply, a missing or foreign checkpoint, an
unwritable output path, the library's ``InputDataError``/``UnsupportedError``) or 1 for anything
else (a numerical failure, an error while writing). Ctrl-C exits with status 130; ``bpg train``
then says how to resume (the LQR) or to rerun (a gym task, whose completed updates it writes).
Progress bars go to stderr. Every JSON written is standard JSON (:mod:`bpg.jsonio`).
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

from bpg import choices, evaluate_command, reproduce, train_command
from bpg.console import (
    Parser,
    Progress,
    UsageError,
    integer,
    one_line,
    report_json,
    writable_file,
    writable_folder,
)
from bpg.jsonio import nonfinite_as_null

__all__ = ["DEFAULT_THREADS", "GYM_ESTIMATORS", "UsageError", "build_parser", "main"]

#: torch's intra-op threads for every command (``--threads``). One thread: on the project's
#: 2-core machine ``bpg demo`` took the same wall time with one thread as with two (6.2 s
#: against 6.1 s) and two thirds of the CPU time (6.2 s against 9.4 s), and a second thread
#: only competes with other work when the machine is busy.
DEFAULT_THREADS = 1

#: the estimators of the gym experiments (``bpg.choices.GYM_ESTIMATORS``)
GYM_ESTIMATORS = choices.GYM_ESTIMATORS

_positive = integer(1)
_seed = integer(0, 2**63 - 1)


# --- the commands ------------------------------------------------------------------------------
def _demo(args: argparse.Namespace) -> int:
    from bpg import demo

    config = demo.PolicyDemoConfig(
        sample_size=args.sample_size, num_updates=args.updates, runs=args.runs, seed=args.seed
    )
    with Progress("update") as progress:
        out = demo.run_policy_demo(config, progress=progress)
    print(demo.format_policy_demo(out))
    out_dir = Path(args.out)
    demo.plot_policy_demo(out, str(out_dir / "demo.png"))
    print(f"wrote {out_dir / 'demo.png'}")
    report_json(out, out_dir / "demo.json")
    return 0


def _quadrature(args: argparse.Namespace) -> int:
    from bpg import demo

    config = demo.DemoConfig(sample_sizes=tuple(args.sizes), seed=args.seed)
    with Progress("size") as progress:
        rows = demo.run(config, progress=progress)
    print(demo.format_table(rows))
    return 0


def _tune(args: argparse.Namespace) -> int:
    import time

    from bpg import optimization_experiments as opt
    from bpg import tuning

    start = time.perf_counter()
    config = tuning.TuneConfig(runs_per_point=args.runs_per_point)
    with Progress("update") as progress:
        out = tuning.tune(config, progress=progress)
    for name, by_m in out["best"].items():
        for m, best in by_m.items():
            print(f"  {name} M={m}: rates {best['rates']}, cost {best['final_cost']:.4f}")
    with Progress("update") as progress:
        out["evaluation"] = tuning.evaluate(out["best"], runs=args.runs, progress=progress)
    print(opt.format_summary(out["evaluation"]))
    out["elapsed_seconds"] = time.perf_counter() - start
    # a grid point whose runs diverged has an infinite cost: null in the JSON
    out |= {key: nonfinite_as_null(out[key]) for key in ("best", "table")}
    report_json(out, Path(args.json))
    return 0


# --- checks that need more than one option, before any work ------------------------------------
def _check(args: argparse.Namespace) -> None:
    if args.command == "train":
        train_command.check(args)
    elif args.command == "evaluate":
        evaluate_command.check(args)
    elif args.command == "demo":
        writable_folder(Path(args.out), "--out")
    elif args.command == "reproduce":
        reproduce.check(args)
    elif args.command == "tune":
        writable_file(Path(args.json), "--json")


# --- the parser --------------------------------------------------------------------------------
def _threads_option(parser: argparse.ArgumentParser, default=argparse.SUPPRESS) -> None:
    """``--threads``: on the main parser with the default, on a command's without one (so that
    it is also accepted after the command, and a value given before it stands)."""
    parser.add_argument(
        "--threads",
        type=_positive,
        default=default,
        metavar="N",
        help=f"torch intra-op threads (default {DEFAULT_THREADS}, chosen by measurement)",
    )


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``bpg``: its commands, and one subcommand of ``reproduce`` per experiment."""
    parser = Parser(prog="bpg", description="Bayesian quadrature and Bayesian policy gradient.")
    _threads_option(parser, DEFAULT_THREADS)
    commands = parser.add_subparsers(dest="command", parser_class=Parser)

    def command(name: str, help: str) -> argparse.ArgumentParser:
        sub = commands.add_parser(name, help=help, description=help)
        _threads_option(sub)  # also accepted after the command
        return sub

    _add_demo(command("demo", "the main job: BPG against MCPG on the LQR, same budget"))
    _add_quadrature(command("quadrature", "BQ against Monte Carlo on a test integral"))
    train = command("train", "optimise a policy: the LQR (journal Algorithm 2) or a gymnasium env")
    train_command.add_arguments(train)
    train.set_defaults(handler=train_command.run)
    evaluate = command("evaluate", "the mean return of a policy that bpg train saved (gym tasks)")
    evaluate_command.add_arguments(evaluate)
    evaluate.set_defaults(handler=evaluate_command.run)
    _add_tune(command("tune", "best initial learning rates of each algorithm on one common grid"))
    rep = command("reproduce", "reproduce a table or figure of the journal paper")
    reproduce.add_experiments(rep, reproduce.run, threads=_threads_option)
    return parser


def _add_demo(demo: argparse.ArgumentParser) -> None:
    demo.add_argument("--sample-size", type=integer(2), default=10, help="paths per update (10)")
    demo.add_argument("--updates", type=_positive, default=100, help="policy updates (100)")
    demo.add_argument("--runs", type=integer(2), default=500, help="independent runs (500)")
    demo.add_argument("--seed", type=_seed, default=0, help="random seed (0)")
    demo.add_argument("--out", default="results", help="folder for the plot and JSON (results)")
    demo.set_defaults(handler=_demo)


def _add_quadrature(quad: argparse.ArgumentParser) -> None:
    quad.add_argument(
        "--sizes",
        type=integer(2),
        nargs="+",
        default=[10, 20, 40, 80],
        help="numbers of function evaluations, each at least 2 (default: 10 20 40 80)",
    )
    quad.add_argument("--seed", type=_seed, default=0, help="random seed (default: 0)")
    quad.set_defaults(handler=_quadrature)


def _add_tune(tune: argparse.ArgumentParser) -> None:
    tune.add_argument(
        "--runs-per-point",
        type=integer(2),
        default=160,
        help="runs per grid point (160; 49 points)",
    )
    tune.add_argument(
        "--runs",
        type=integer(2),
        default=10_000,
        help="runs of the evaluation at the chosen rates (10000)",
    )
    tune.add_argument("--json", default="results/tune.json", help="output (results/tune.json)")
    tune.set_defaults(handler=_tune)


def _parse(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace:
    """``parser.parse_args(argv)``, with an option of another experiment named as such."""
    args, extras = parser.parse_known_args(argv)
    if extras:
        parser.error(reproduce.unrecognized(args, extras))
    return args


def _fail(message: object, status: int) -> int:
    print(f"bpg: error: {one_line(message) or 'unknown error'}", file=sys.stderr)
    return status


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"bpg: warning: {one_line(message)}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Run ``bpg`` with ``argv`` (default ``sys.argv[1:]``) and return its exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = _parse(parser, argv)
        if args.command is None:  # the main job on built-in defaults
            args = _parse(parser, [*argv, "demo"])
    except SystemExit as exit_:  # --help, or a parser error already printed
        return exit_.code if isinstance(exit_.code, int) else 0
    args.argv = argv
    try:
        _check(args)
    except UsageError as exc:
        return _fail(exc, 2)
    return _run(args)


def _run(args: argparse.Namespace) -> int:
    """The command's handler, with ``--threads`` set for its duration and errors as one line."""
    import torch

    from bq.exceptions import BQError, InputDataError, UnsupportedError

    threads = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            return args.handler(args)
    except KeyboardInterrupt:
        print("bpg: interrupted", file=sys.stderr)
        return 130
    except (UsageError, InputDataError, UnsupportedError) as exc:
        return _fail(exc, 2)
    except (BQError, FloatingPointError) as exc:
        return _fail(exc, 1)
    except OSError as exc:  # writing results, reading files
        return _fail(f"{type(exc).__name__}: {exc}", 1)
    except Exception as exc:  # an internal error: one line, or the traceback with BPG_DEBUG=1
        if os.environ.get("BPG_DEBUG"):
            raise
        return _fail(f"{type(exc).__name__}: {exc} (set BPG_DEBUG=1 for the traceback)", 1)
    finally:
        torch.set_num_threads(threads)


if __name__ == "__main__":
    sys.exit(main())
