"""``bpg reproduce EXPERIMENT``: one subcommand per experiment, built from :data:`EXPERIMENTS`.

Each :class:`Experiment` names the function that runs it, the options it takes and its defaults;
the parser of its subcommand has those options and no others, so ``bpg reproduce gym-train
--help`` lists gym-train's options only, and an option of another experiment is refused by the
parser. :func:`unrecognized` words that refusal (``argument --seeds: applies to `reproduce
gym-train` only, not gym-gradient``, or the experiment's own reason). Every experiment takes
``--seed``, ``--out`` and ``--json`` and writes its numbers as JSON (``OUT/NAME.json`` unless
``--json``) and prints its elapsed time.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from bpg.choices import GYM_ESTIMATORS, GYM_MAX_UPDATES, GYM_UPDATES
from bpg.console import (
    Parser,
    Progress,
    UsageError,
    add_sampler_options,
    check_sampler,
    env_id,
    gym_task,
    integer,
    number,
    real,
    report_json,
    writable_file,
    writable_folder,
)

__all__ = [
    "EXPERIMENTS",
    "OPTIONS",
    "Experiment",
    "ExperimentParser",
    "add_experiments",
    "check",
    "json_path",
    "run",
    "unrecognized",
]

#: the options that experiments take, beside ``--seed``, ``--out`` and ``--json``: keywords of
#: ``add_argument`` (the help and the defaults, where not ``None``, come from each
#: :class:`Experiment`; ``--no-plot`` is a flag, ``False`` unless given)
OPTIONS: dict[str, dict] = {
    "--runs": {"type": integer(2)},
    "--env": {"type": env_id, "required": True, "metavar": "ID"},
    "--seeds": {"type": integer(1)},
    "--estimators": {"nargs": "+", "choices": list(GYM_ESTIMATORS), "metavar": "EST"},
    "--updates": {"type": integer(1)},
    "--sample-size": {"type": int, "choices": [5, 10, 20, 40]},
    "--reward-noise": {"type": real()},
    "--update": {"choices": list(GYM_UPDATES)},
    "--env-steps": {"type": integer(1), "metavar": "N"},
    "--threshold": {"type": number, "metavar": "RETURN"},
    "--no-plot": {"action": "store_true", "default": False},
}

#: the options of where the episodes run (:func:`bpg.console.add_sampler_options`)
SAMPLER = ("--workers", "--address", "--async-envs")


@dataclass(frozen=True)
class Experiment:
    """One experiment of ``bpg reproduce``.

    Attributes:
        name: The subcommand (``gym-train``).
        help: One line for ``bpg reproduce --help``.
        run: ``run(args, out_dir) -> record``: runs it, prints its table, draws its figure
            (unless ``--no-plot``) and returns what goes into its JSON.
        options: Its options (keys of :data:`OPTIONS`, or the sampler's ``--workers``) with
            their help.
        defaults: Parser defaults by destination (``{"runs": 10000}``); an option without one
            is ``None`` when not given, and the experiment's configuration decides.
        refused: Options of other experiments that it refuses with a reason of its own
            (``{"--runs": "use --seeds"}``).
        check: Checks before any work that need more than one option, or a made env.
    """

    name: str
    help: str
    run: Callable[[argparse.Namespace, Path], dict]
    options: Mapping[str, str]
    defaults: Mapping[str, object] = field(default_factory=dict)
    refused: Mapping[str, str] = field(default_factory=dict)
    check: Callable[[argparse.Namespace], None] | None = None


# --- the runs ------------------------------------------------------------------------------------
def _figure(args: argparse.Namespace, plot, out: dict, path: Path) -> None:
    """``plot(out, path)`` unless ``--no-plot``, and say so."""
    if not args.no_plot:
        plot(out, str(path))
        print(f"wrote {path}")


def _unique(names: list[str]) -> tuple[str, ...]:
    """``names`` in their order, each once."""
    return tuple(dict.fromkeys(names))


def _table2(args: argparse.Namespace, out_dir: Path) -> dict:
    from bpg import gradient_experiments as exp

    with Progress() as progress:
        out = exp.table2(exp.Table2Config(runs=args.runs, seed=args.seed), progress)
    print(exp.format_table2(out))
    return out


def _fig1(args: argparse.Namespace, out_dir: Path) -> dict:
    from bpg import gradient_experiments as exp

    with Progress() as progress:
        out = exp.figure1(exp.Figure1Config(runs=args.runs, seed=args.seed), progress)
    print(exp.format_figure1(out))
    _figure(args, exp.plot_figure1, out, out_dir / "fig1.png")
    return out


def _noisy(args: argparse.Namespace, out_dir: Path) -> dict:
    from bpg import gradient_experiments as exp

    noise = args.reward_noise
    config = exp.Figure1Config(runs=args.runs, seed=args.seed, reward_noise_variance=noise)
    with Progress() as progress:
        out = exp.noisy_rewards(config, progress)
    print("noisy rewards:\n" + exp.format_figure1(out["noisy"]))
    print("noiseless rewards:\n" + exp.format_figure1(out["noiseless"]))

    def plot(out: dict, path: str) -> None:
        exp.plot_figure1(out["noisy"], path, reference=out["noiseless"])

    _figure(args, plot, out, out_dir / "noisy.png")
    return out


def _optimization(args: argparse.Namespace, out_dir: Path) -> dict:
    from bpg import optimization_experiments as opt

    config = opt.FigureConfig(figure=args.experiment, runs=args.runs, seed=args.seed)
    with Progress() as progress:
        out = opt.run(config, progress=progress)
    print(opt.format_summary(out))
    _figure(args, opt.plot, out, out_dir / f"{args.experiment}.png")
    return out


def _gym_gradient(args: argparse.Namespace, out_dir: Path) -> dict:
    from bpg import gym_experiments as gym

    config = gym.GymGradientConfig(env=args.env, seed=args.seed)
    if args.runs is not None:
        config = dataclasses.replace(config, runs=args.runs)
    if args.estimators is not None:
        config = dataclasses.replace(config, estimators=_unique(args.estimators))
    with Progress("run") as progress:
        out = gym.gym_gradient(config, progress=progress)
    print(gym.format_gym_gradient(out))
    return out


def _gym_train(args: argparse.Namespace, out_dir: Path) -> dict:
    from bpg import gym_experiments as gym

    config = gym.GymTrainConfig(
        env=args.env,
        estimators=("mc", "bac"),
        seed=args.seed,
        workers=args.workers,
        async_envs=args.async_envs,
        address=args.address,
    )
    given = {"seeds": args.seeds, "num_updates": args.updates, "update": args.update}
    given |= {"env_steps": args.env_steps, "threshold": args.threshold}
    if args.env_steps is not None and args.updates is None:  # the budget decides
        given["num_updates"] = GYM_MAX_UPDATES
    given["estimators"] = None if args.estimators is None else _unique(args.estimators)
    config = dataclasses.replace(config, **{k: v for k, v in given.items() if v is not None})
    with Progress("update") as progress:
        out = gym.gym_train(config, progress=progress)
    if out["interrupted"]:  # Ctrl-C: as every experiment, status 130 and no record
        raise KeyboardInterrupt
    print(gym.format_gym_train(out))
    _figure(args, gym.plot_gym_train, out, out_dir / "gym-train.png")
    return out


def _mountain_car(args: argparse.Namespace, out_dir: Path) -> dict:
    from bpg import mountain_car as module

    config = module.MountainCarConfig(sample_size=args.sample_size, seed=args.seed)
    return _run_module(args, module, config, "update", out_dir / "mountain-car.png")


def _calibration(args: argparse.Namespace, out_dir: Path) -> dict:
    if args.env is not None:
        return _gym_calibration(args)
    from bpg import calibration as module

    config = module.CalibrationConfig(seed=args.seed)
    return _run_module(args, module, config, "size", out_dir / "calibration.png")


def _gym_calibration(args: argparse.Namespace) -> dict:
    """``calibration --env ID``: the per-step estimators against a cached reference gradient."""
    from bpg import gym_calibration as module

    config = module.GymCalibrationConfig(env=args.env, seed=args.seed)
    if args.runs is not None:
        config = dataclasses.replace(config, runs=args.runs)
    with Progress("run") as progress:
        out = module.gym_calibration(config, progress=progress)
    print(module.format_gym_calibration(out))
    return out


def _check_calibration(args: argparse.Namespace) -> None:
    if args.env is not None:
        gym_task(args.env, "--env")
        if args.no_plot:
            raise UsageError("argument --no-plot: `calibration --env` draws no figure")


def _run_module(args: argparse.Namespace, module, config, unit: str, figure: Path) -> dict:
    """``module.run(config)`` (with ``--runs`` if given), its table and its figure."""
    if args.runs is not None:
        config = dataclasses.replace(config, runs=args.runs)
    with Progress(unit) as progress:
        out = module.run(config, progress=progress)
    print(module.format_table(out))
    _figure(args, module.plot, out, figure)
    return out


def _check_gym(args: argparse.Namespace) -> None:
    gym_task(args.env, "--env")


def _check_gym_train(args: argparse.Namespace) -> None:
    check_sampler(args)
    gym_task(args.env, "--env")


# --- the registry --------------------------------------------------------------------------------
_RUNS = "independent runs (default 10000)"
_PLOT = "skip the figure"
_JOURNAL = {"--runs": _RUNS, "--no-plot": _PLOT}
_ESTIMATORS = f"among {', '.join(GYM_ESTIMATORS)}"

#: the optimisation figures and what they show (``bpg.optimization_experiments.FIGURES``)
_FIGURES = {
    "fig3": "policy optimisation: MCPG, BPG and BPNG (journal Figure 3)",
    "fig4": "policy optimisation with estimated Fisher information (journal Figure 4)",
    "fig5": "policy optimisation: the covariance-aware rules (journal Figure 5)",
    "fig5-het": "Figure 5's rules on the heteroscedastic Model 1",
    "fig5-sandwich": "Figure 5's rules on the sandwich Model 1",
    "fig3-sandwich": "Figure 3 with the sandwich Model 1 (the default) beside the journal's",
    "fig4-sandwich": "Figure 4 with the sandwich Model 1 (the default) beside the journal's",
}

#: the experiments of ``bpg reproduce``, in the order of its help
EXPERIMENTS: dict[str, Experiment] = {
    e.name: e
    for e in (
        Experiment(
            "table2",
            "bandit gradients, M = 10 and 100 (journal Table 2)",
            _table2,
            {"--runs": _RUNS},
            defaults={"runs": 10_000},
            refused={"--no-plot": "no figure"},
        ),
        Experiment(
            "fig1", "LQR gradient errors (journal Figure 1)", _fig1, _JOURNAL, {"runs": 10_000}
        ),
        Experiment(
            "noisy",
            "fig1 with noisy rewards (journal Figure 2)",
            _noisy,
            {**_JOURNAL, "--reward-noise": "reward noise variance, positive (default: 1)"},
            {"runs": 10_000, "reward_noise": 1.0},
        ),
        *(
            Experiment(name, text, _optimization, _JOURNAL, {"runs": 10_000})
            for name, text in _FIGURES.items()
        ),
        Experiment(
            "gym-gradient",
            "gradient quality of an MLP policy on a gymnasium env",
            _gym_gradient,
            {
                "--env": "gymnasium id, required (e.g. CartPole-v1)",
                "--runs": "independent runs (default 10)",
                "--estimators": f"estimators (default all), {_ESTIMATORS}",
            },
            refused={"--no-plot": "no figure"},
            check=_check_gym,
        ),
        Experiment(
            "gym-train",
            "learning curves of an MLP policy on a gymnasium env",
            _gym_train,
            {
                "--env": "gymnasium id, required (e.g. CartPole-v1)",
                "--seeds": "independent training runs (default 5)",
                "--estimators": f"estimators (default mc bac), {_ESTIMATORS}",
                "--updates": "policy updates of every run (default 200; at most "
                f"{GYM_MAX_UPDATES} with a budget of env steps)",
                "--update": "the update rule of every estimator (default normalised)",
                "--env-steps": "a budget: every estimator trains until each seed has run N "
                "environment steps",
                "--threshold": "the return to reach (default: the env's reward_threshold)",
                **dict.fromkeys(SAMPLER, ""),
                "--no-plot": _PLOT,
            },
            refused={"--runs": "use --seeds"},
            check=_check_gym_train,
        ),
        Experiment(
            "mountain-car",
            "BAC against MCPG on the journal's mountain car (Figure 8, reduced budget)",
            _mountain_car,
            {
                "--runs": "independent runs (default 4)",
                "--sample-size": "episodes per update, a column of the journal's Table 5 (5)",
                "--no-plot": _PLOT,
            },
            {"sample_size": 5},
        ),
        Experiment(
            "calibration",
            "coverage of the gradient posteriors' intervals on the LQR and the bandit, or on a "
            "gymnasium env",
            _calibration,
            {
                "--runs": "independent runs (default 1500; 50 with --env)",
                "--env": "a gymnasium id (e.g. CartPole-v1): the actor-critic and REINFORCE with "
                "a baseline against a reference gradient cached on disk ($BPG_CACHE, else "
                "~/.cache/bpg); default: the LQR and the bandit",
                "--no-plot": _PLOT,
            },
            {"env": None},
            check=_check_calibration,
        ),
    )
}


# --- the parsers ---------------------------------------------------------------------------------
class ExperimentParser(Parser):
    """The parser of one experiment: says ``required by `reproduce NAME``` for its ``--env``.

    Args:
        experiment: The experiment's name.
        *args: Passed to :class:`argparse.ArgumentParser`.
        **kwargs: Passed to :class:`argparse.ArgumentParser`.
    """

    def __init__(self, *args, experiment: str = "", **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.experiment = experiment

    def rephrase(self, message: str) -> str:
        """``argument --env: required by `reproduce gym-train``` for a missing option."""
        required = "the following arguments are required: "
        if self.experiment and message.startswith(required):
            option = message[len(required) :].split(",")[0].strip()
            if option.startswith("--"):
                return f"argument {option}: required by `reproduce {self.experiment}`"
        return message


def add_experiments(reproduce: argparse.ArgumentParser, handler, threads) -> None:
    """One subcommand of ``reproduce`` per experiment of :data:`EXPERIMENTS`.

    Args:
        reproduce: The parser of ``bpg reproduce``.
        handler: What runs a parsed command line (:func:`run`, or a stand-in in tests).
        threads: ``threads(parser)`` adds ``--threads`` (accepted after the experiment too).
    """
    for option in _every_option():  # written before the experiment's name: say where they go
        reproduce.add_argument(
            option, nargs="*", action=_AfterExperiment, default=argparse.SUPPRESS,
            help=argparse.SUPPRESS,
        )  # fmt: skip
    commands = reproduce.add_subparsers(
        dest="experiment", required=True, parser_class=ExperimentParser
    )
    for experiment in EXPERIMENTS.values():
        sub = commands.add_parser(
            experiment.name,
            help=experiment.help,
            description=experiment.help,
            experiment=experiment.name,
        )
        _add_options(sub, experiment)
        threads(sub)
        sub.set_defaults(**experiment.defaults, handler=handler)


class _AfterExperiment(argparse.Action):
    """An experiment's option given before the experiment's name: an error that says where it
    goes (each experiment has its own options, after its name)."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        parser.error(
            f"argument {option_string}: options come after the experiment's name "
            f"(`bpg reproduce EXPERIMENT {option_string} ...`; `bpg reproduce EXPERIMENT --help` "
            "lists them)"
        )


def _every_option() -> list[str]:
    """The options of every experiment, and the ones they all take."""
    options = {o for e in EXPERIMENTS.values() for o in e.options}
    return sorted(options | set(SAMPLER) | {"--seed", "--out", "--json"})


def _add_options(parser: argparse.ArgumentParser, experiment: Experiment) -> None:
    for option, text in experiment.options.items():
        if option in OPTIONS:
            spec = {"default": None} | OPTIONS[option]
            if option[2:].replace("-", "_") in experiment.defaults:  # a default: not required
                spec["required"] = False
            parser.add_argument(option, **spec, help=text)
        elif option == SAMPLER[0]:  # the three, with their own help
            add_sampler_options(parser)
    parser.add_argument("--seed", type=integer(0, 2**63 - 1), default=0, help="random seed (0)")
    parser.add_argument("--out", default="results", help="folder for figures and JSON (results/)")
    parser.add_argument("--json", default=None, help="path of the JSON (OUT/EXPERIMENT.json)")


def unrecognized(args: argparse.Namespace, extras: list[str]) -> str:
    """The error for options the parser left over: for an option of another experiment, which
    experiments take it (or why this one does not); otherwise argparse's own message."""
    experiment = EXPERIMENTS.get(getattr(args, "experiment", None) or "")
    options = [extra.split("=")[0] for extra in extras if extra.startswith("--")]
    for option in options if experiment is not None else ():
        if option in experiment.refused:
            reason = experiment.refused[option]
            return f"argument {option}: does not apply to `reproduce {experiment.name}` ({reason})"
        takers = [e.name for e in EXPERIMENTS.values() if option in e.options]
        if takers:
            return f"argument {option}: applies to {_names(takers)} only, not {experiment.name}"
    return f"unrecognized arguments: {' '.join(extras)}"


def _names(names: list[str]) -> str:
    if len(names) == 1:
        return f"`reproduce {names[0]}`"
    return f"{', '.join(names[:-1])} and {names[-1]}"


# --- running one ---------------------------------------------------------------------------------
def json_path(args: argparse.Namespace) -> Path:
    """``--json``, or ``OUT/EXPERIMENT.json``."""
    return Path(args.json) if args.json else Path(args.out) / f"{args.experiment}.json"


def check(args: argparse.Namespace) -> None:
    """The checks before any work: the experiment's own, then the output paths."""
    experiment = EXPERIMENTS[args.experiment]
    if experiment.check is not None:
        experiment.check(args)
    writable_folder(Path(args.out), "--out")
    writable_file(json_path(args), "--json" if args.json else "--out")


def run(args: argparse.Namespace) -> int:
    """Run the experiment, write its JSON (with ``elapsed_seconds``) and print its time."""
    start = time.perf_counter()
    out = EXPERIMENTS[args.experiment].run(args, Path(args.out))
    elapsed = time.perf_counter() - start
    out["elapsed_seconds"] = elapsed
    report_json(out, json_path(args))
    print(f"{args.experiment}: {elapsed:.1f} s")
    return 0
