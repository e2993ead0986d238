"""Wall and CPU time of the ``bpg`` commands, each run as a fresh subprocess.

Run from the repository root on a quiet machine::

    python benchmarks/bench_commands.py                    # the shipped thread default
    python benchmarks/bench_commands.py --threads 1 2      # side by side
    python benchmarks/bench_commands.py --commands demo --repeat 3
    python benchmarks/bench_commands.py --commands fig3 fig4 fig5   # the long ones, minutes each

Each command runs as ``python -m bpg --threads N COMMAND ...`` with its outputs in a temporary
folder; its wall time is measured around the subprocess, its CPU time (user + system, the
process and its children) with ``resource.getrusage(RUSAGE_CHILDREN)``. With ``--repeat k`` the
table shows the best wall time of k runs and the CPU time of that run. The times include Python's
and torch's start-up (about 1-2 s). The script prints a markdown table, the machine's core count
and load average before and after, and the versions of Python and torch.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time

COMMANDS = {
    "demo": ["demo"],
    "table2": ["reproduce", "table2"],
    "fig1": ["reproduce", "fig1"],
    "noisy": ["reproduce", "noisy"],
    # the policy-optimisation figures: minutes each, timed only when asked for
    "fig3": ["reproduce", "fig3"],
    "fig4": ["reproduce", "fig4"],
    "fig5": ["reproduce", "fig5"],
}
QUICK = ["demo", "table2", "fig1", "noisy"]


def _time(argv: list[str], log: str | None = None) -> tuple[float, float]:
    """Wall and CPU seconds of one ``python -m bpg`` subprocess (outputs to a temporary folder)."""
    with tempfile.TemporaryDirectory() as out:
        command = [sys.executable, "-m", "bpg", *argv, "--out", out]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        done = subprocess.run(command, capture_output=True, text=True)
        wall = time.perf_counter() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if log is not None:
        os.makedirs(os.path.dirname(log) or ".", exist_ok=True)
        with open(log, "w") as handle:
            handle.write(done.stdout)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed:\n{done.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main(argv: list[str] | None = None) -> None:
    from bpg.cli import DEFAULT_THREADS

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--commands",
        nargs="+",
        choices=list(COMMANDS),
        default=QUICK,
        metavar="NAME",
        help=f"commands to time, of {', '.join(COMMANDS)} (default: {' '.join(QUICK)})",
    )
    parser.add_argument(
        "--threads",
        type=int,
        nargs="+",
        default=[DEFAULT_THREADS],
        help=f"torch threads to time (default: the shipped {DEFAULT_THREADS})",
    )
    parser.add_argument("--repeat", type=int, default=1, help="runs per cell; best wall time")
    parser.add_argument(
        "--extra",
        nargs=argparse.REMAINDER,
        default=[],
        help="arguments appended to every command (e.g. --runs 500 for a smoke test)",
    )
    parser.add_argument(
        "--log",
        metavar="DIR",
        help="keep what each command printed, as DIR/NAME-threadsN.txt (default: not kept)",
    )
    args = parser.parse_args(argv)

    import torch

    load = os.getloadavg()
    print(
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, torch {torch.__version__}; "
        f"load average {load[0]:.2f} before"
    )
    print()
    print("| command | threads | wall (s) | CPU (s) | CPU / wall |")
    print("|---|---|---|---|---|")
    for name in args.commands:
        for threads in args.threads:
            runs = [
                _time(
                    ["--threads", str(threads), *COMMANDS[name], *args.extra],
                    None if args.log is None else f"{args.log}/{name}-threads{threads}.txt",
                )
                for _ in range(args.repeat)
            ]
            wall, cpu = min(runs)
            label = f"`bpg {' '.join(COMMANDS[name] + args.extra)}`"
            print(
                f"| {label} | {threads} | {wall:.1f} | {cpu:.1f} | {cpu / wall:.2f} |", flush=True
            )
    print()
    print(f"load average {os.getloadavg()[0]:.2f} after")


if __name__ == "__main__":
    main()
