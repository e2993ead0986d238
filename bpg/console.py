"""What every ``bpg`` command shares: one-line errors, checked values, output paths, progress.

* :class:`UsageError` and :class:`Parser`: a command line that cannot run ends with one line,
  ``bpg: error: ...``, and exit status 2;
* :func:`integer`, :func:`real`, :func:`task_id`, :func:`env_id`: values checked by the parser,
  whose errors name the option;
* :func:`writable_folder`, :func:`writable_file`: output paths checked before any work;
* :func:`report_json`: standard JSON written atomically (:mod:`bpg.jsonio`), and a line that
  says so; :class:`Progress`: a tqdm bar on stderr.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

from bpg.jsonio import nonfinite_as_null, nonfinite_paths, write_json

__all__ = [
    "Parser",
    "Progress",
    "UsageError",
    "add_sampler_options",
    "check_sampler",
    "env_id",
    "gym_task",
    "integer",
    "number",
    "one_line",
    "real",
    "report_json",
    "task_id",
    "writable_file",
    "writable_folder",
]


class UsageError(Exception):
    """A command line that cannot run: exit status 2, one line naming the option."""


def one_line(text: object) -> str:
    """``text`` with every run of white space, newlines included, made one space."""
    return " ".join(str(text).split())


class Parser(argparse.ArgumentParser):
    """``argparse`` with one-line errors: ``bpg: error: ...`` and exit status 2.

    :meth:`rephrase` is the hook that words an error of argparse's in the project's terms (the
    parser of a ``bpg reproduce`` experiment overrides it); by default it keeps the message.
    """

    def error(self, message: str):
        """Print ``bpg: error: MESSAGE`` (one line) and exit with status 2."""
        self.exit(2, f"bpg: error: {one_line(self.rephrase(message))}\n")

    def rephrase(self, message: str) -> str:
        """The message to print for argparse's ``message``."""
        return message


# --- values checked by the parser ----------------------------------------------------------------
def integer(minimum: int, maximum: int | None = None) -> Callable[[str], int]:
    """A parser ``type``: an integer at least ``minimum`` (and at most ``maximum``)."""

    def parse(text: str) -> int:
        bound = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer {bound}, got {text!r}") from None
        if value < minimum or (maximum is not None and value > maximum):
            raise argparse.ArgumentTypeError(f"expected an integer {bound}, got {text!r}")
        return value

    return parse


def real(minimum: float = 0.0, strict: bool = True) -> Callable[[str], float]:
    """A parser ``type``: a finite number above ``minimum`` (or at least it, not ``strict``)."""

    def parse(text: str) -> float:
        bound = f"{'>' if strict else '>='} {minimum:g}"
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number {bound}, got {text!r}") from None
        if not math.isfinite(value) or value < minimum or (strict and value == minimum):
            raise argparse.ArgumentTypeError(f"expected a finite number {bound}, got {text!r}")
        return value

    return parse


def number(text: str) -> float:
    """A parser ``type``: any finite number (a return threshold may be negative)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def task_id(text: str) -> str:
    """A parser ``type``: ``lqr`` or a registered gymnasium id (no env is made)."""
    if text == "lqr":
        return text
    import gymnasium

    if text not in gymnasium.envs.registry:
        raise argparse.ArgumentTypeError(
            f"invalid choice: {text!r} (expected lqr or a registered gymnasium id, e.g. "
            "CartPole-v1)"
        )
    return text


def env_id(text: str) -> str:
    """A parser ``type``: a registered gymnasium id (no env is made)."""
    import gymnasium

    if text not in gymnasium.envs.registry:
        raise argparse.ArgumentTypeError(
            f"expected a registered gymnasium id (e.g. CartPole-v1), got {text!r}"
        )
    return text


def gym_task(env: str, option: str) -> None:
    """Raise :class:`UsageError` unless :class:`tasks.GymTask` supports the spaces of ``env``
    (one env is made)."""
    import tasks
    from bq.exceptions import InputDataError, UnsupportedError

    try:
        tasks.GymTask(env, check=False)
    except (InputDataError, UnsupportedError) as exc:
        raise UsageError(f"argument {option}: {exc}") from exc
    except Exception as exc:  # gymnasium's own (a missing optional dependency, ...)
        raise UsageError(f"argument {option}: cannot make {env}: {exc}") from exc


# --- where the episodes of a gym task run ---------------------------------------------------------
def add_sampler_options(parser: argparse.ArgumentParser) -> None:
    """``--workers``, ``--address`` and ``--async-envs``: where the episodes of a gym task run."""
    parser.add_argument(
        "--workers",
        type=integer(0),
        default=0,
        metavar="N",
        help="gym tasks: run the episodes on N Ray actors (0: in process; needs the "
        "distributed extra); the results are the same for any N",
    )
    parser.add_argument(
        "--address",
        default=None,
        help="with --workers: the Ray cluster to join ('auto', or ray://HOST:10001); "
        "default: start a local Ray",
    )
    parser.add_argument(
        "--async-envs",
        type=integer(0),
        default=0,
        metavar="N",
        help="gym tasks: run the episodes on N subprocesses of gymnasium's AsyncVectorEnv "
        "(0: in process); the results are the same for any N",
    )


def check_sampler(args: argparse.Namespace) -> None:
    """The options of :func:`add_sampler_options` together (and Ray installed for workers)."""
    if args.workers and args.async_envs:
        raise UsageError("argument --async-envs: not allowed with --workers (choose one)")
    if args.address is not None and not args.workers:
        raise UsageError("argument --address: applies with --workers N (N > 0) only")
    if args.workers:
        try:
            import ray  # noqa: F401
        except ImportError:
            raise UsageError(
                'argument --workers: needs Ray; install it with pip install -e ".[distributed]"'
            ) from None


# --- output paths, checked before any work --------------------------------------------------------
def writable_folder(path: Path, option: str) -> Path:
    """Create ``path`` if needed and test-write it; :class:`UsageError` naming ``option``."""
    if path.exists() and not path.is_dir():
        raise UsageError(f"argument {option}: {path} exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        reason = exc.strerror or exc
        raise UsageError(f"argument {option}: cannot write to {path}: {reason}") from exc
    return path


def writable_file(path: Path, option: str) -> Path:
    """:func:`writable_folder` for the folder of ``path``, which must not be a folder itself."""
    if path.is_dir():
        raise UsageError(f"argument {option}: {path} is a folder, not a file")
    writable_folder(path.parent, option)
    return path


def report_json(out: object, path: Path, compact: bool = False) -> None:
    """Write ``out`` as standard JSON (:func:`bpg.jsonio.write_json`) and say what was written.

    A run's record with non-finite numbers (a diverged cost, say) is not lost after the work:
    they are written as ``null``, and a line on stderr says where.
    """
    bad = [where for where, _ in itertools.islice(nonfinite_paths(out), 4)]
    if bad:
        more = ", ..." if len(bad) > 3 else ""
        print(
            f"bpg: note: non-finite numbers in {path.name} written as null (at "
            f"{', '.join(bad[:3])}{more})",
            file=sys.stderr,
        )
        out = nonfinite_as_null(out)
    size = write_json(out, path, compact=compact)
    print(f"wrote {path} ({_size(size)})")


def _size(n: int) -> str:
    if n < 1000:
        return f"{n} bytes"
    return f"{n / 1e3:.1f} kB" if n < 1e6 else f"{n / 1e6:.1f} MB"


class Progress:
    """A tqdm bar on stderr, fed by ``progress(done, total, label)`` callbacks.

    Args:
        unit: What one step of the bar counts (``update``, ``run``, ...).
    """

    def __init__(self, unit: str = "step") -> None:
        self.unit, self.bar = unit, None

    def __call__(self, done: int, total: int, label: str = "") -> None:
        from tqdm import tqdm

        if self.bar is None:  # a resumed run starts from where it was, not from zero
            self.bar = tqdm(
                total=total,
                initial=max(done - 1, 0),
                unit=self.unit,
                file=sys.stderr,
                dynamic_ncols=True,
            )
        self.bar.total = total
        if label:
            self.bar.set_description(label, refresh=False)
        self.bar.update(done - self.bar.n)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.close()
