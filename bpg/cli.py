"""``bpg``: the command line. Arguments are parsed here and nowhere else.

Every failure ends with one line on stderr, ``bpg: error: ...``, and exit status 2 for bad input
(a bad option or value, an option that does not apply, a missing or foreign checkpoint, an
unwritable output path, the library's ``InputDataError``/``UnsupportedError``) or 1 for anything
else (a numerical failure, an error while writing). Ctrl-C exits with status 130; ``bpg train``
then says how to resume. Progress bars go to stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shlex
import sys
import tempfile
import time
import warnings
from pathlib import Path

#: torch's intra-op threads for every command (``--threads``). One thread: on the project's
#: 2-core machine ``bpg demo`` took the same wall time with one thread as with two (6.2 s
#: against 6.1 s) and two thirds of the CPU time (6.2 s against 9.4 s), and a second thread
#: only competes with other work when the machine is busy.
DEFAULT_THREADS = 1


class UsageError(Exception):
    """A command line that cannot run: exit status 2, one line naming the option."""


class _Parser(argparse.ArgumentParser):
    """``argparse`` with one-line errors: ``bpg: error: ...`` and exit status 2."""

    def error(self, message: str):
        self.exit(2, f"bpg: error: {_one_line(message)}\n")


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


# --- values checked by the parser ----------------------------------------------------------------
def _integer(minimum: int, maximum: int | None = None):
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


def _real(minimum: float = 0.0, strict: bool = True):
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


_positive = _integer(1)
_seed = _integer(0, 2**63 - 1)


def _task(text: str) -> str:
    """``lqr`` or a registered gymnasium id (checked in the registry: no env is made)."""
    if text == "lqr":
        return text
    import gymnasium

    if text not in gymnasium.envs.registry:
        raise argparse.ArgumentTypeError(
            f"invalid choice: {text!r} (expected lqr or a registered gymnasium id, e.g. "
            "CartPole-v1)"
        )
    return text


def _env(text: str) -> str:
    """A registered gymnasium id."""
    import gymnasium

    if text not in gymnasium.envs.registry:
        raise argparse.ArgumentTypeError(
            f"expected a registered gymnasium id (e.g. CartPole-v1), got {text!r}"
        )
    return text


# --- output paths, checked before any work --------------------------------------------------------
def _writable_folder(path: Path, option: str) -> Path:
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


def _writable_file(path: Path, option: str) -> Path:
    if path.is_dir():
        raise UsageError(f"argument {option}: {path} is a folder, not a file")
    _writable_folder(path.parent, option)
    return path


def _write_json(out: dict, path: Path, compact: bool = False) -> None:
    """Write atomically (a temporary file, then ``os.replace``) and say what was written."""
    text = json.dumps(out, separators=(",", ":")) if compact else json.dumps(out, indent=2)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    print(f"wrote {path} ({_size(path.stat().st_size)})")


def _size(n: int) -> str:
    if n < 1000:
        return f"{n} bytes"
    return f"{n / 1e3:.1f} kB" if n < 1e6 else f"{n / 1e6:.1f} MB"


class _Progress:
    """A tqdm bar on stderr, fed by ``progress(done, total, label)`` callbacks."""

    def __init__(self, unit: str = "step") -> None:
        self.unit, self.bar = unit, None

    def __call__(self, done: int, total: int, label: str = "") -> None:
        from tqdm import tqdm

        if self.bar is None:
            self.bar = tqdm(total=total, unit=self.unit, file=sys.stderr, dynamic_ncols=True)
        self.bar.total = total
        if label:
            self.bar.set_description(label, refresh=False)
        self.bar.update(done - self.bar.n)

    def __enter__(self) -> _Progress:
        return self

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.close()


# --- the commands ------------------------------------------------------------------------------
def _demo(args: argparse.Namespace) -> int:
    from bpg import demo

    config = demo.PolicyDemoConfig(
        sample_size=args.sample_size, num_updates=args.updates, runs=args.runs, seed=args.seed
    )
    with _Progress("update") as progress:
        out = demo.run_policy_demo(config, progress=progress)
    print(demo.format_policy_demo(out))
    out_dir = Path(args.out)
    demo.plot_policy_demo(out, str(out_dir / "demo.png"))
    print(f"wrote {out_dir / 'demo.png'}")
    _write_json(out, out_dir / "demo.json")
    return 0


def _quadrature(args: argparse.Namespace) -> int:
    from bpg import demo

    config = demo.DemoConfig(sample_sizes=tuple(args.sizes), seed=args.seed)
    with _Progress("size") as progress:
        rows = demo.run(config, progress=progress)
    print(demo.format_table(rows))
    return 0


def _train_fingerprint(args: argparse.Namespace, rates) -> dict:
    """The options that decide what a training run computes (stored in its checkpoint)."""
    return {
        "task": args.task,
        "estimator": args.estimator,
        "update": args.update,
        "fisher": None if args.estimator == "mc" else (args.fisher or "exact"),
        "sample_size": args.sample_size,
        "runs": args.runs,
        "seed": args.seed,
        "learning_rate": list(rates),
    }


def _train(args: argparse.Namespace) -> int:
    if args.task != "lqr":
        return _train_gym(args)
    from bpg import training

    algorithm = training.build_algorithm(args.estimator, args.update, args.fisher or "exact")
    rates = tuple(args.learning_rate or training.learning_rate(algorithm, args.sample_size))
    config = training.RunConfig(
        algorithm=algorithm,
        sample_size=args.sample_size,
        runs=args.runs,
        num_updates=args.updates,
        seed=args.seed,
        learning_rate=rates,
    )
    out_dir = Path(args.out)
    checkpoint = _checkpoint_path(args)
    fingerprint = _train_fingerprint(args, rates)
    bar = None

    def progress(j, history):
        nonlocal bar
        if bar is None:  # created on the first update: a refused resume draws no bar
            from tqdm import tqdm

            bar = tqdm(total=args.updates, initial=j, desc=algorithm.name, unit="update")
        bar.n = j + 1
        bar.set_postfix(cost=f"{history.expected_return[-1].mean().item():.4f}", refresh=False)
        bar.refresh()

    try:
        history = training.run(
            config,
            checkpoint=checkpoint,
            checkpoint_every=args.checkpoint_every,
            resume=args.resume,
            callback=progress,
            fingerprint=fingerprint,
        )
    finally:
        if bar is not None:
            bar.close()
    if history.interrupted:
        command = shlex.join(["bpg", *args.argv, *([] if args.resume else ["--resume"])])
        print(
            f"bpg: interrupted after {history.completed} of {args.updates} updates; checkpoint "
            f"{checkpoint}; resume with: {command}",
            file=sys.stderr,
        )
        return 130
    record = {
        "algorithm": algorithm.name,
        "config": fingerprint
        | {
            "updates": args.updates,
            "checkpoint": str(checkpoint),
            "checkpoint_every": args.checkpoint_every,
            "resumed": args.resume,
            "per_run": args.per_run,
        },
    } | training.summarize(history, per_run=args.per_run)
    _write_json(record, out_dir / "history.json", compact=True)
    _plot_history(history, algorithm.name, out_dir / "learning_curve.png")
    costs = history.expected_return
    print(
        f"expected cost: {costs[0].mean().item():.4f} -> {costs[-1].mean().item():.4f} "
        f"after {history.completed} updates (optimum {training.OPTIMUM})"
    )
    return 0


def _train_gym(args: argparse.Namespace) -> int:
    from bpg import gym_experiments as gym

    config = gym.GymTrainConfig(
        env=args.task,
        estimators=(args.estimator,),
        seeds=args.runs,
        sample_size=args.sample_size,
        num_updates=args.updates,
        hidden_sizes=tuple(args.hidden or (32, 32)),
        learning_rate=args.learning_rate[0] if args.learning_rate else None,
        seed=args.seed,
        workers=args.workers,
        async_envs=args.async_envs,
        address=args.address,
    )
    with _Progress("update") as progress:
        out = gym.gym_train(config, progress=progress)
    out_dir = Path(args.out)
    # history.json holds what the run computed, the same for any sampler; run.json how it ran
    run = {"argv": args.argv, "sampler": out.pop("sampler"), "seconds": out.pop("seconds")}
    out["config"] |= {"task": args.task, "policy": "mlp"}
    _write_json(out, out_dir / "history.json", compact=True)
    _write_json(run, out_dir / "run.json")
    gym.plot_gym_train(out, str(out_dir / "learning_curve.png"))
    print(f"wrote {out_dir / 'learning_curve.png'}")
    print(gym.format_gym_train(out))
    return 0


def _checkpoint_path(args: argparse.Namespace) -> Path:
    return Path(args.checkpoint) if args.checkpoint else Path(args.out) / "checkpoint.pt"


def _plot_history(history, name: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from bpg.training import OPTIMUM

    costs = torch.stack(history.expected_return)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(costs.mean(-1), label=name)
    ax.axhline(OPTIMUM, color="black", linestyle=":", label="optimum")
    ax.set_yscale("log")
    ax.set_xlabel("number of updates")
    ax.set_ylabel("expected cost (mean over runs)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    print(f"wrote {path}")


def _reproduce(args: argparse.Namespace) -> int:
    out_dir = Path(args.out)
    json_path = _json_path(args)
    start = time.perf_counter()
    if args.experiment in GYM_EXPERIMENTS:
        return _reproduce_gym(args, out_dir, json_path, start)
    if args.experiment == "mountain-car":
        return _reproduce_mountain_car(args, out_dir, json_path, start)
    if args.experiment == "calibration":
        return _reproduce_calibration(args, out_dir, json_path, start)
    with _Progress() as progress:
        if args.experiment in OPTIMIZATION_FIGURES:
            from bpg import optimization_experiments as opt

            config = opt.FigureConfig(figure=args.experiment, runs=_runs(args), seed=args.seed)
            out = opt.run(config, progress=progress)
        else:
            out = _reproduce_gradient(args, progress)
    if args.experiment in OPTIMIZATION_FIGURES:
        print(opt.format_summary(out))
        if not args.no_plot:
            opt.plot(out, str(out_dir / f"{args.experiment}.png"))
            print(f"wrote {out_dir / (args.experiment + '.png')}")
    else:
        _report_gradient(args, out, out_dir)
    return _finish(args, out, json_path, start)


#: the policy-optimisation figures (``bpg.optimization_experiments.FIGURES``)
OPTIMIZATION_FIGURES = ("fig3", "fig4", "fig5", "fig5-het", "fig5-sandwich")

#: the experiments on gymnasium environments (``--env`` required)
GYM_EXPERIMENTS = ("gym-gradient", "gym-train")

#: the estimators of the gym experiments (``bpg.gym_experiments.ESTIMATORS``' names)
GYM_ESTIMATORS = ("mc", "mc-baseline", "model1", "model2", "bac")


def _reproduce_gym(args: argparse.Namespace, out_dir: Path, json_path: Path, start: float) -> int:
    from bpg import gym_experiments as gym

    if args.experiment == "gym-gradient":
        config = gym.GymGradientConfig(env=args.env, seed=args.seed)
        if args.runs is not None:
            config = dataclasses.replace(config, runs=args.runs)
        if args.estimators is not None:
            config = dataclasses.replace(config, estimators=_unique(args.estimators))
        with _Progress("run") as progress:
            out = gym.gym_gradient(config, progress=progress)
        print(gym.format_gym_gradient(out))
    else:
        config = gym.GymTrainConfig(
            env=args.env,
            estimators=("mc", "bac"),
            seed=args.seed,
            workers=args.workers,
            async_envs=args.async_envs,
            address=args.address,
        )
        if args.seeds is not None:
            config = dataclasses.replace(config, seeds=args.seeds)
        if args.estimators is not None:
            config = dataclasses.replace(config, estimators=_unique(args.estimators))
        if args.updates is not None:
            config = dataclasses.replace(config, num_updates=args.updates)
        with _Progress("update") as progress:
            out = gym.gym_train(config, progress=progress)
        print(gym.format_gym_train(out))
        _figure(args, gym.plot_gym_train, out, out_dir / "gym-train.png")
    return _finish(args, out, json_path, start)


def _reproduce_mountain_car(args, out_dir: Path, json_path: Path, start: float) -> int:
    from bpg import mountain_car as module

    config = module.MountainCarConfig(sample_size=args.sample_size or 5, seed=args.seed)
    return _run_config(args, module, config, "update", out_dir / "mountain-car.png", start)


def _reproduce_calibration(args, out_dir: Path, json_path: Path, start: float) -> int:
    from bpg import calibration as module

    config = module.CalibrationConfig(seed=args.seed)
    return _run_config(args, module, config, "size", out_dir / "calibration.png", start)


def _run_config(args, module, config, unit: str, figure: Path, start: float) -> int:
    """``module.run(config)`` (with ``--runs``), its table, its figure and its JSON."""
    if args.runs is not None:
        config = dataclasses.replace(config, runs=args.runs)
    with _Progress(unit) as progress:
        out = module.run(config, progress=progress)
    print(module.format_table(out))
    _figure(args, module.plot, out, figure)
    return _finish(args, out, _json_path(args), start)


def _unique(names: list[str]) -> tuple[str, ...]:
    """``names`` in their order, each once."""
    return tuple(dict.fromkeys(names))


def _figure(args: argparse.Namespace, plot, out: dict, path: Path) -> None:
    """``plot(out, path)`` unless ``--no-plot``."""
    if not args.no_plot:
        plot(out, str(path))
        print(f"wrote {path}")


def _finish(args: argparse.Namespace, out: dict, json_path: Path, start: float) -> int:
    """Record the elapsed time in ``out``, write it as JSON and say how long it took."""
    elapsed = time.perf_counter() - start
    out["elapsed_seconds"] = elapsed
    _write_json(out, json_path)
    print(f"{args.experiment}: {elapsed:.1f} s")
    return 0


def _json_path(args: argparse.Namespace) -> Path:
    return Path(args.json) if args.json else Path(args.out) / f"{args.experiment}.json"


def _reproduce_gradient(args: argparse.Namespace, progress) -> dict:
    from bpg import gradient_experiments as exp

    if args.experiment == "table2":
        return exp.table2(exp.Table2Config(runs=_runs(args), seed=args.seed), progress)
    if args.experiment == "fig1":
        return exp.figure1(exp.Figure1Config(runs=_runs(args), seed=args.seed), progress)
    noise = 1.0 if args.reward_noise is None else args.reward_noise
    config = exp.Figure1Config(runs=_runs(args), seed=args.seed, reward_noise_variance=noise)
    return exp.noisy_rewards(config, progress)


def _runs(args: argparse.Namespace) -> int:
    """``--runs`` of the journal's experiments (10000 unless given)."""
    return 10_000 if args.runs is None else args.runs


def _report_gradient(args: argparse.Namespace, out: dict, out_dir: Path) -> None:
    from bpg import gradient_experiments as exp

    if args.experiment == "table2":
        print(exp.format_table2(out))
    elif args.experiment == "fig1":
        print(exp.format_figure1(out))
        if not args.no_plot:
            exp.plot_figure1(out, str(out_dir / "fig1.png"))
            print(f"wrote {out_dir / 'fig1.png'}")
    else:
        print("noisy rewards:\n" + exp.format_figure1(out["noisy"]))
        print("noiseless rewards:\n" + exp.format_figure1(out["noiseless"]))
        if not args.no_plot:
            exp.plot_figure1(out["noisy"], str(out_dir / "noisy.png"), reference=out["noiseless"])
            print(f"wrote {out_dir / 'noisy.png'}")


def _tune(args: argparse.Namespace) -> int:
    from bpg import optimization_experiments as opt
    from bpg import tuning

    start = time.perf_counter()
    config = tuning.TuneConfig(runs_per_point=args.runs_per_point)
    with _Progress("update") as progress:
        out = tuning.tune(config, progress=progress)
    for name, by_m in out["best"].items():
        for m, best in by_m.items():
            print(f"  {name} M={m}: rates {best['rates']}, cost {best['final_cost']:.4f}")
    with _Progress("update") as progress:
        out["evaluation"] = tuning.evaluate(out["best"], runs=args.runs, progress=progress)
    print(opt.format_summary(out["evaluation"]))
    out["elapsed_seconds"] = time.perf_counter() - start
    _write_json(out, Path(args.json))
    return 0


# --- checks that need more than one option, before any work ------------------------------------
def _check(args: argparse.Namespace) -> None:
    if args.command == "train":
        _check_train(args)
    elif args.command == "demo":
        _writable_folder(Path(args.out), "--out")
    elif args.command == "reproduce":
        _check_reproduce(args)
    elif args.command == "tune":
        _writable_file(Path(args.json), "--json")


def _check_train(args: argparse.Namespace) -> None:
    if args.task != "lqr":
        _check_train_gym(args)
        return
    for option, value, why in (
        (
            "--policy",
            args.policy if args.policy != "linear" else None,
            "the LQR's policy is linear",
        ),
        ("--hidden", args.hidden, "the LQR's policy is linear, with no hidden layers"),
        ("--workers", args.workers or None, "the LQR's paths are sampled in process, batched"),
        ("--async-envs", args.async_envs or None, "the LQR is not a gymnasium env"),
        ("--address", args.address, "the LQR's paths are sampled in process, batched"),
    ):
        if value is not None:
            raise UsageError(f"argument {option}: does not apply to --task lqr ({why})")
    if args.estimator in ("mc-baseline", "bac"):
        raise UsageError(
            f"argument --estimator: {args.estimator} needs per-step samples of a gym task, "
            "not --task lqr (choose model1, model2 or mc)"
        )
    if args.learning_rate is not None and len(args.learning_rate) != 2:
        raise UsageError(
            f"argument --learning-rate: expected 2 arguments (K1 K2) for --task lqr, got "
            f"{len(args.learning_rate)}"
        )
    args.update = args.update or "conventional"
    args.checkpoint_every = args.checkpoint_every or 10
    if args.estimator == "mc":
        if args.update != "conventional":
            raise UsageError(
                f"argument --update: {args.update} does not apply to --estimator mc "
                "(Monte Carlo policy gradient takes conventional steps)"
            )
        if args.fisher is not None:
            raise UsageError(
                "argument --fisher: does not apply to --estimator mc "
                "(Monte Carlo policy gradient uses no Fisher information)"
            )
    checkpoint = _checkpoint_path(args)
    if args.resume and not checkpoint.is_file():
        raise UsageError(
            f"argument --resume: no checkpoint at {checkpoint} (run without --resume first"
            + ("" if args.checkpoint else ", or name one with --checkpoint")
            + ")"
        )
    _writable_folder(Path(args.out), "--out")
    _writable_file(checkpoint, "--checkpoint" if args.checkpoint else "--out")


def _check_train_gym(args: argparse.Namespace) -> None:
    not_here = {
        "--policy": args.policy if args.policy != "mlp" else None,
        "--update": args.update,
        "--fisher": args.fisher,
        "--checkpoint": args.checkpoint,
        "--checkpoint-every": args.checkpoint_every,
        "--resume": args.resume or None,
        "--per-run": args.per_run or None,
    }
    why = {
        "--policy": "gym tasks take an mlp policy",
        "--update": "gym tasks take steps of fixed length along the estimate",
        "--fisher": "gym tasks use the damped empirical Fisher information of the steps",
    }
    for option, value in not_here.items():
        if value is not None:
            reason = why.get(option, "checkpoints and resuming are for --task lqr only")
            raise UsageError(f"argument {option}: does not apply to --task {args.task} ({reason})")
    if args.learning_rate is not None and len(args.learning_rate) != 1:
        raise UsageError(
            f"argument --learning-rate: expected 1 argument (the step length) for a gym task, "
            f"got {len(args.learning_rate)}"
        )
    _check_sampler(args)
    _check_gym_task(args.task, "--task")
    _writable_folder(Path(args.out), "--out")


def _sampler_arguments(parser: argparse.ArgumentParser) -> None:
    """Where the episodes of a gym task run: --workers, --address, --async-envs."""
    parser.add_argument(
        "--workers",
        type=_integer(0),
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
        type=_integer(0),
        default=0,
        metavar="N",
        help="gym tasks: run the episodes on N subprocesses of gymnasium's AsyncVectorEnv "
        "(0: in process); the results are the same for any N",
    )


def _check_sampler(args: argparse.Namespace) -> None:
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


def _check_gym_task(env_id: str, option: str) -> None:
    """The env's spaces must be ones :class:`tasks.GymTask` supports (one env is made)."""
    import tasks
    from bq.exceptions import InputDataError, UnsupportedError

    try:
        tasks.GymTask(env_id, check=False)
    except (InputDataError, UnsupportedError) as exc:
        raise UsageError(f"argument {option}: {exc}") from exc
    except Exception as exc:  # gymnasium's own (a missing optional dependency, ...)
        raise UsageError(f"argument {option}: cannot make {env_id}: {exc}") from exc


def _check_reproduce(args: argparse.Namespace) -> None:
    gym = args.experiment in GYM_EXPERIMENTS
    if gym and args.env is None:
        raise UsageError(f"argument --env: required by `reproduce {args.experiment}`")
    if not gym and args.env is not None:
        raise UsageError(
            f"argument --env: applies to gym-gradient and gym-train only, not {args.experiment}"
        )
    if args.seeds is not None and args.experiment != "gym-train":
        raise UsageError(
            f"argument --seeds: applies to `reproduce gym-train` only, not {args.experiment}"
        )
    if args.sample_size is not None and args.experiment != "mountain-car":
        raise UsageError(
            f"argument --sample-size: applies to `reproduce mountain-car` only, not "
            f"{args.experiment}"
        )
    if args.estimators is not None and not gym:
        raise UsageError(
            f"argument --estimators: applies to gym-gradient and gym-train only, not "
            f"{args.experiment}"
        )
    if args.updates is not None and args.experiment != "gym-train":
        raise UsageError(
            f"argument --updates: applies to `reproduce gym-train` only, not {args.experiment}"
        )
    sampler = {"--workers": args.workers, "--async-envs": args.async_envs}
    sampler["--address"] = args.address
    for option, value in sampler.items():
        if value and args.experiment != "gym-train":
            raise UsageError(
                f"argument {option}: applies to `reproduce gym-train` only, not {args.experiment}"
            )
    _check_sampler(args)
    if args.runs is not None and args.experiment == "gym-train":
        raise UsageError("argument --runs: does not apply to `reproduce gym-train` (use --seeds)")
    if args.no_plot and args.experiment == "gym-gradient":
        raise UsageError(
            "argument --no-plot: does not apply to `reproduce gym-gradient` (no figure)"
        )
    if gym:
        _check_gym_task(args.env, "--env")
    if args.reward_noise is not None and args.experiment != "noisy":
        raise UsageError(
            f"argument --reward-noise: applies to `reproduce noisy` only, not {args.experiment}"
        )
    if args.no_plot and args.experiment == "table2":
        raise UsageError("argument --no-plot: does not apply to `reproduce table2` (no figure)")
    _writable_folder(Path(args.out), "--out")
    _writable_file(_json_path(args), "--json" if args.json else "--out")


# --- the parser --------------------------------------------------------------------------------
def _threads_option(parser: argparse.ArgumentParser, default) -> None:
    parser.add_argument(
        "--threads",
        type=_positive,
        default=default,
        metavar="N",
        help=f"torch intra-op threads (default {DEFAULT_THREADS}, chosen by measurement)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="bpg", description="Bayesian quadrature and Bayesian policy gradient.")
    _threads_option(parser, DEFAULT_THREADS)
    commands = parser.add_subparsers(dest="command", parser_class=_Parser)

    def command(name: str, help: str) -> argparse.ArgumentParser:
        sub = commands.add_parser(name, help=help)
        _threads_option(sub, argparse.SUPPRESS)  # also accepted after the command
        return sub

    demo = command("demo", "the main job: BPG against MCPG on the LQR, same budget")
    demo.add_argument("--sample-size", type=_integer(2), default=10, help="paths per update (10)")
    demo.add_argument("--updates", type=_positive, default=100, help="policy updates (100)")
    demo.add_argument("--runs", type=_integer(2), default=500, help="independent runs (500)")
    demo.add_argument("--seed", type=_seed, default=0, help="random seed (0)")
    demo.add_argument("--out", default="results", help="folder for the plot and JSON (results)")
    demo.set_defaults(handler=_demo)

    quad = command("quadrature", "BQ against Monte Carlo on a test integral")
    quad.add_argument(
        "--sizes",
        type=_integer(2),
        nargs="+",
        default=[10, 20, 40, 80],
        help="numbers of function evaluations, each at least 2 (default: 10 20 40 80)",
    )
    quad.add_argument("--seed", type=_seed, default=0, help="random seed (default: 0)")
    quad.set_defaults(handler=_quadrature)

    train = command("train", "optimise a policy: the LQR (journal Algorithm 2) or a gymnasium env")
    train.add_argument(
        "--task",
        type=_task,
        default="lqr",
        metavar="TASK",
        help="lqr, or a registered gymnasium id such as CartPole-v1 (lqr)",
    )
    train.add_argument(
        "--policy",
        choices=["linear", "mlp"],
        default=None,
        help="policy family: linear (lqr, the default there) or mlp (gym tasks, the default)",
    )
    train.add_argument(
        "--hidden",
        type=_positive,
        nargs="+",
        default=None,
        metavar="H",
        help="hidden layer widths of the mlp policy, each >= 1 (default: 32 32)",
    )
    train.add_argument(
        "--estimator",
        choices=["model1", "model2", "mc", "mc-baseline", "bac"],
        default="model1",
        help="gradient estimator (model1); mc-baseline and bac for gym tasks only",
    )
    train.add_argument(
        "--update",
        choices=["conventional", "natural", "var", "snr"],
        default=None,
        help="update rule of the LQR (conventional; Monte Carlo takes conventional steps only); "
        "gym tasks take normalised steps",
    )
    train.add_argument(
        "--fisher",
        choices=["exact", "mc", "ml"],
        default=None,
        help="Fisher information of Models 1 and 2 on the LQR: exact, Monte Carlo or "
        "model-based (exact); gym tasks use the damped empirical one of the steps",
    )
    train.add_argument("--sample-size", type=_integer(2), default=10, help="paths per update (10)")
    train.add_argument("--updates", type=_positive, default=100, help="policy updates (100)")
    train.add_argument("--runs", type=_positive, default=1, help="independent runs, batched (1)")
    train.add_argument("--seed", type=_seed, default=0, help="random seed (0)")
    train.add_argument(
        "--learning-rate",
        type=_real(),
        nargs="+",
        default=None,
        metavar="RATE",
        help="positive: K1 K2, the initial rates of the LQR (default: the journal's Table 3); "
        "one step length for gym tasks (default: bpg.gym_experiments.LEARNING_RATES)",
    )
    _sampler_arguments(train)
    train.add_argument("--out", default="results/train", help="output folder (results/train)")
    train.add_argument("--checkpoint", default=None, help="checkpoint file (OUT/checkpoint.pt)")
    train.add_argument(
        "--checkpoint-every",
        type=_positive,
        default=None,
        help="updates between checkpoints (10; lqr only)",
    )
    train.add_argument(
        "--resume",
        action="store_true",
        help="continue from the checkpoint (written by a run with the same options; lqr only)",
    )
    train.add_argument(
        "--per-run",
        action="store_true",
        help="also store every run's parameters and gradients in history.json (large; lqr only)",
    )
    train.set_defaults(handler=_train)

    tune = command("tune", "best initial learning rates of each algorithm on one common grid")
    tune.add_argument(
        "--runs-per-point",
        type=_integer(2),
        default=160,
        help="runs per grid point (160; 49 points)",
    )
    tune.add_argument(
        "--runs",
        type=_integer(2),
        default=10_000,
        help="runs of the evaluation at the chosen rates (10000)",
    )
    tune.add_argument("--json", default="results/tune.json", help="output (results/tune.json)")
    tune.set_defaults(handler=_tune)

    rep = command("reproduce", "reproduce a table or figure of the journal paper")
    rep.add_argument(
        "experiment",
        choices=[
            "table2",
            "fig1",
            "noisy",
            "fig3",
            "fig4",
            "fig5",
            "fig5-het",
            "fig5-sandwich",
            *GYM_EXPERIMENTS,
            "mountain-car",
            "calibration",
        ],
        help="table2: bandit; fig1: LQR gradient errors; noisy: fig1 with noisy "
        "rewards (journal Figure 2); fig3-5: policy optimisation; fig5-het: Figure 5's rules "
        "on the heteroscedastic Model 1; fig5-sandwich: on the sandwich Model 1; gym-gradient: "
        "gradient quality of an MLP policy on a gymnasium env; gym-train: learning curves there; "
        "mountain-car: BAC against MCPG on the journal's mountain car (Figure 8, reduced "
        "budget); calibration: coverage of the gradient posteriors' intervals on the LQR and "
        "the bandit",
    )
    rep.add_argument(
        "--runs",
        type=_integer(2),
        default=None,
        help="independent runs (default 10000; gym-gradient: 10; calibration: 1500)",
    )
    rep.add_argument(
        "--env",
        type=_env,
        default=None,
        metavar="ID",
        help="gymnasium id, required by gym-gradient and gym-train (e.g. CartPole-v1)",
    )
    rep.add_argument(
        "--seeds",
        type=_positive,
        default=None,
        help="independent training runs of gym-train (default 5)",
    )
    rep.add_argument(
        "--estimators",
        nargs="+",
        choices=list(GYM_ESTIMATORS),
        default=None,
        metavar="EST",
        help="estimators of gym-gradient (default all) and gym-train (default mc bac), among "
        f"{', '.join(GYM_ESTIMATORS)}",
    )
    rep.add_argument(
        "--updates",
        type=_positive,
        default=None,
        help="policy updates of every gym-train run (default 200)",
    )
    _sampler_arguments(rep)
    rep.add_argument(
        "--sample-size",
        type=int,
        choices=[5, 10, 20, 40],
        default=None,
        help="episodes per update of `mountain-car`, a column of the journal's Table 5 (5)",
    )
    rep.add_argument("--seed", type=_seed, default=0, help="random seed (default: 0)")
    rep.add_argument(
        "--reward-noise",
        type=_real(),
        default=None,
        help="reward noise variance, positive, for `noisy` only (default: 1)",
    )
    rep.add_argument("--out", default="results", help="folder for figures and JSON (results/)")
    rep.add_argument("--json", default=None, help="path of the JSON of numbers")
    rep.add_argument("--no-plot", action="store_true", help="skip the figure")
    rep.set_defaults(handler=_reproduce)
    return parser


def _fail(message: object, status: int) -> int:
    print(f"bpg: error: {_one_line(message) or 'unknown error'}", file=sys.stderr)
    return status


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"bpg: warning: {_one_line(message)}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Run ``bpg`` with ``argv`` (default ``sys.argv[1:]``) and return its exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:  # the main job on built-in defaults
            args = parser.parse_args([*argv, "demo"])
    except SystemExit as exit_:  # --help, or a parser error already printed
        return exit_.code if isinstance(exit_.code, int) else 0
    args.argv = argv
    try:
        _check(args)
    except UsageError as exc:
        return _fail(exc, 2)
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
