"""``bpg train``: its options, the checks before any work, and the runs on the LQR and on gym tasks.

:func:`add_arguments` adds the options to the command's parser, :func:`check` checks a parsed
command line before any work (:class:`~bpg.console.UsageError` naming the option), and
:func:`run` trains: :mod:`bpg.training` on the LQR (batched runs, checkpoints, resume),
:mod:`bpg.gym_experiments` on a gymnasium id.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import shlex
import sys
import time
from pathlib import Path

from bpg import choices
from bpg.console import (
    Progress,
    UsageError,
    add_sampler_options,
    check_sampler,
    gym_task,
    integer,
    number,
    real,
    report_json,
    task_id,
    writable_file,
    writable_folder,
)

__all__ = ["add_arguments", "check", "plot_history", "run"]

_positive = integer(1)


def _discount(text: str) -> float:
    """A parser ``type``: a discount in ``(0, 1]``."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0 < value <= 1:  # also nan
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1], got {text!r}")
    return value


_seed = integer(0, 2**63 - 1)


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


class _UpdateBar:
    """The progress bar of ``bpg train --task lqr``, a ``training.run`` callback.

    It is drawn on the first update, so that a refused resume draws none; ``note``, a line
    printed on stderr before it.
    """

    def __init__(self, name: str, total: int, note: str | None = None) -> None:
        self.name, self.total, self.note, self.bar = name, total, note, None

    def __call__(self, j: int, history) -> None:
        if self.bar is None:
            from tqdm import tqdm

            if self.note is not None:
                print(self.note, file=sys.stderr)

            self.bar = tqdm(total=self.total, initial=j, desc=self.name, unit="update")
        self.bar.n = j + 1
        self.bar.set_postfix(cost=f"{history.expected_return[-1].mean().item():.4f}", refresh=False)
        self.bar.refresh()

    def __enter__(self) -> _UpdateBar:
        return self

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.close()


def run(args: argparse.Namespace) -> int:
    """Run ``bpg train`` (a checked command line); its exit status."""
    remove_previous_outputs(args)
    if args.task != "lqr":
        return _train_gym(args)
    from bpg import training

    algorithm = training.build_algorithm(args.estimator, args.update, args.fisher or "exact")
    rates = tuple(args.learning_rate or training.learning_rate(algorithm, args.sample_size))
    note = _lqr_rates_line(args, algorithm, rates)
    if not args.resume:  # else once the checkpoint is accepted, before the bar
        print(note, file=sys.stderr)
    config = training.RunConfig(
        algorithm=algorithm,
        sample_size=args.sample_size,
        runs=args.runs,
        num_updates=args.updates,
        seed=args.seed,
        learning_rate=rates,
    )
    checkpoint = _checkpoint_path(args)
    fingerprint = _train_fingerprint(args, rates)
    start = time.perf_counter()
    with _UpdateBar(algorithm.name, args.updates, note if args.resume else None) as progress:
        history = training.run(
            config,
            checkpoint=checkpoint,
            checkpoint_every=args.checkpoint_every,
            resume=args.resume,
            callback=progress,
            fingerprint=fingerprint,
        )
    if history.interrupted:
        print(
            f"bpg: interrupted after {history.completed} of {args.updates} updates; checkpoint "
            f"{checkpoint}; resume with: {_resume_command(args)}",
            file=sys.stderr,
        )
        return 130
    seconds = time.perf_counter() - start
    _write_history(args, algorithm.name, fingerprint, checkpoint, history, seconds)
    costs = history.expected_return
    print(
        f"expected cost: {costs[0].mean().item():.4f} -> {costs[-1].mean().item():.4f} "
        f"after {history.completed} updates (optimum {training.OPTIMUM})"
    )
    return 0


def _lqr_rates_line(args: argparse.Namespace, algorithm, rates) -> str:
    """The line that says which learning rates an LQR run uses, and where they come from."""
    from bpg import training

    if args.learning_rate:
        how = "given by --learning-rate"
    else:
        row, size = training.table3_entry(algorithm, args.sample_size)
        how = f"the journal's Table 3, row {row} at M = {size}"
        if size != args.sample_size:
            how += f", the tabulated sample size nearest --sample-size {args.sample_size}"
    return f"bpg: learning rates K1 K2 = {rates[0]:g} {rates[1]:g} ({how})"


def _write_history(
    args: argparse.Namespace, name: str, fingerprint: dict, checkpoint: Path, history, seconds
) -> None:
    """``history.json`` (compact), ``run.json`` and ``learning_curve.png`` of an LQR training
    run (``seconds``: the wall time of this command, of its part of a resumed run)."""
    from bpg import training

    config = fingerprint | {
        "updates": args.updates,
        "checkpoint": str(checkpoint),
        "checkpoint_every": args.checkpoint_every,
        "resumed": args.resume,
        "per_run": args.per_run,
    }
    record = {"algorithm": name, "config": config}
    record |= training.summarize(history, per_run=args.per_run)
    out_dir = Path(args.out)
    report_json(record, out_dir / "history.json", compact=True)
    # how it ran, as for gym tasks: the LQR's paths are sampled in process, batched
    sampler = {"workers": 0, "async_envs": 0, "address": None}
    report_json(
        {"argv": args.argv, "sampler": sampler, "seconds": {name: seconds}}, out_dir / "run.json"
    )
    plot_history(history, name, out_dir / "learning_curve.png", args.sample_size)


def _train_gym(args: argparse.Namespace) -> int:
    from bpg import gym_experiments as gym

    config = gym.GymTrainConfig(
        env=args.task,
        estimators=(args.estimator,),
        seeds=args.runs,
        sample_size=args.sample_size,
        num_updates=args.updates,
        hidden_sizes=tuple(args.hidden or (32, 32)),
        learning_rate=args.learning_rate[0] if args.learning_rate else args.preset_rate,
        seed=args.seed,
        update=args.update,
        env_steps=args.env_steps,
        discount=args.discount,
        uncertainty_rank=args.uncertainty_rank,
        decay=args.decay,
        threshold=args.threshold,
        workers=args.workers,
        async_envs=args.async_envs,
        address=args.address,
    )
    note = _Note(_gym_rate_line(args, gym.rate_used(config, args.estimator)))
    if not args.resume:  # else once the checkpoint is accepted
        note()
    trained = {}
    checkpoint = _checkpoint_path(args)
    try:
        with Progress("update") as progress:
            out = gym.gym_train(
                config,
                progress=lambda *state: (note(), progress(*state)),
                on_trained=lambda _, history, records: trained.update(h=history, r=records),
                checkpoints={args.estimator: checkpoint},
                resume=args.resume,
                checkpoint_every=args.checkpoint_every,
            )
    except KeyboardInterrupt:  # before the first update completed
        print(
            f"bpg: interrupted before the first of {args.updates} updates completed; nothing "
            f"written but the checkpoint {checkpoint}; resume with: {_resume_command(args)}",
            file=sys.stderr,
        )
        return 130
    note()  # a resumed run that had completed every update
    out["policies"] = save_policies(args, trained["h"], trained["r"])
    _write_gym_outputs(args, out)
    if out["interrupted"]:
        print(
            f"bpg: {gym.interruption(out)}; wrote {Path(args.out) / 'history.json'} with "
            f'"interrupted": true and the checkpoint {checkpoint}; resume with: '
            f"{_resume_command(args)}",
            file=sys.stderr,
        )
        return 130
    return 0


def _gym_rate_line(args: argparse.Namespace, rate: float) -> str:
    """The line that says which step length, KL radius or rate a gym run uses, and why."""
    if args.learning_rate is not None:
        how = "given by --learning-rate"
    elif args.preset_rate is not None:
        how = f"the preset of {args.task}" if args.task in choices.GYM_PRESETS else "the default"
    else:
        how = f"the default of {args.estimator if args.update == 'normalised' else args.update}"
    return f"bpg: {choices.GYM_UPDATES[args.update].rate} {rate:g} ({how})"


class _Note:
    """A line for stderr, printed at the first call only."""

    def __init__(self, line: str) -> None:
        self.line = line

    def __call__(self) -> None:
        if self.line is not None:
            print(self.line, file=sys.stderr)
            self.line = None


def _resume_command(args: argparse.Namespace) -> str:
    """The command line that resumes this run: its own, with ``--resume`` and without
    ``--overwrite`` (which a resume refuses)."""
    argv = [a for a in args.argv if a != "--overwrite"]
    return shlex.join(["bpg", *argv, *([] if args.resume else ["--resume"])])


def _write_gym_outputs(args: argparse.Namespace, out: dict) -> None:
    """``history.json``, ``run.json``, ``learning_curve.png`` and the tables of a gym run."""
    from bpg import gym_experiments as gym

    out_dir = Path(args.out)
    # history.json holds what the run computed, the same for any sampler; run.json how it ran
    run = {"argv": args.argv, "sampler": out.pop("sampler"), "seconds": out.pop("seconds")}
    out["config"] |= {"task": args.task, "policy": "mlp"}
    (curve,) = out["curves"].values()
    out["completed"] = curve["completed"]
    report_json(out, out_dir / "history.json", compact=True)
    report_json(run, out_dir / "run.json")
    gym.plot_gym_train(out, str(out_dir / "learning_curve.png"))
    print(f"wrote {out_dir / 'learning_curve.png'}")
    print(gym.format_gym_train(out))
    print(format_policies(args, out["policies"], out["interrupted"]))


def save_policies(args: argparse.Namespace, history, records) -> list[dict]:
    """Save the final and the best parameters of every run of a gym training
    (``OUT/policies/seed-S-final.pt`` and ``-best.pt``, :mod:`bpg.policy_files`), each evaluated
    on ``--eval-episodes`` episodes of seed ``--seed`` first (not after Ctrl-C: the command
    then ends promptly); what ``history.json`` says of them (the files relative to ``--out``)."""
    from bpg import gym_experiments as gym
    from bpg import policy_files

    task = gym.make_task(args.task)
    folder = Path(args.out) / POLICIES
    folder.mkdir(exist_ok=True)
    saved = []
    episodes = 0 if history.interrupted else args.eval_episodes
    runs = gym.final_and_best(history, records)
    with Progress("policy") as progress:
        for r, kept in enumerate(runs):
            seed = args.seed + r
            policy = gym.mlp_policy(task, tuple(args.hidden or (32, 32)), seed=seed)
            for which, entry in kept.items():
                policy.theta = entry.pop("theta")
                info = {"file": f"{POLICIES}/seed-{seed}-{which}.pt", "seed": seed}
                info |= {"which": which} | entry
                if episodes:
                    evaluation = gym.evaluate_policy(task, policy, episodes, args.seed)
                    info["evaluation"] = {k: v for k, v in evaluation.items() if k != "returns"}
                policy_files.save_policy(Path(args.out) / info["file"], policy, args.task, info)
                saved.append(info)
                progress(len(saved), 2 * len(runs), "evaluating the saved policies")
    print(f"wrote {folder} ({len(saved)} policy files)")
    return saved


def format_policies(args: argparse.Namespace, saved: list[dict], interrupted: bool) -> str:
    """A table of the saved policies, and the command that evaluates one (again)."""
    evaluated = bool(saved) and "evaluation" in saved[0]
    if evaluated:
        how = (
            f"the evaluation: the mean return of {args.eval_episodes} episodes of seed {args.seed}"
        )
    elif interrupted:
        how = "not evaluated after Ctrl-C"
    else:
        how = "not evaluated: --eval-episodes 0"
    lines = [
        f"saved policies (in {Path(args.out)}; {how})",
        "",
        "| file | after updates | return of its training episodes | evaluation |",
        "|---|---|---|---|",
    ]
    for info in saved:
        trained = info["training_return"]
        ev = info.get("evaluation")
        cell = "not evaluated" if ev is None else _mean_cell(ev["mean"], ev["stderr"])
        lines.append(
            f"| {info['file']} | {info['update']} | "
            f"{'none run' if trained is None else f'{trained:.1f}'} | {cell} |"
        )
    if saved:
        path = Path(args.out) / saved[-1]["file"]
        episodes = args.eval_episodes or 10
        lines += [
            "",
            ("the same number again: " if evaluated else "evaluate one: ")
            + shlex.join(
                [
                    *("bpg", "evaluate", "--task", args.task, "--policy", str(path)),
                    *("--episodes", str(episodes), "--seed", str(args.seed)),
                ]
            ),
        ]
    return "\n".join(lines)


def _mean_cell(mean: float, stderr: float | None) -> str:
    """``mean +- stderr``, or the mean alone where no standard error exists."""
    return f"{mean:.1f}" if stderr is None else f"{mean:.1f} +- {stderr:.1f}"


def _checkpoint_path(args: argparse.Namespace) -> Path:
    return Path(args.checkpoint) if args.checkpoint else Path(args.out) / "checkpoint.pt"


def history_figure(history, name: str, sample_size: int):
    """The learning curve of an LQR run: the mean expected cost over the runs after each update
    (a marker per update), +- one standard error across the runs as a band (with two runs or
    more); the legend and the title say how many runs."""
    import matplotlib

    matplotlib.use("Agg")
    import torch
    from matplotlib.figure import Figure

    from bpg.training import OPTIMUM

    costs = torch.stack(history.expected_return)  # (updates + 1) x runs
    runs = costs.shape[-1]
    mean = costs.mean(-1)
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    what = "1 run" if runs == 1 else f"mean of {runs} runs"
    (line,) = ax.plot(mean, marker="o", markersize=3, label=f"{name}, {what}")
    if runs > 1:
        se = costs.std(-1) / runs**0.5
        steps = range(len(mean))
        ax.fill_between(
            steps, mean - se, mean + se, alpha=0.25, color=line.get_color(),
            label="+- 1 standard error",
        )  # fmt: skip
    ax.axhline(OPTIMUM, color="black", linestyle=":", label="optimum")
    ax.set_yscale("log")
    ax.set_xlabel("number of updates")
    ax.set_ylabel("expected cost")
    ax.set_title(f"LQR, {'1 run' if runs == 1 else f'{runs} runs'}, {sample_size} paths per update")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_history(history, name: str, path: Path, sample_size: int) -> None:
    """:func:`history_figure`, saved to ``path``, and a line that says so."""
    history_figure(history, name, sample_size).savefig(path, dpi=100)
    print(f"wrote {path}")


_LQR_PATHS = "the LQR's paths are sampled in process, batched"
_PER_RUN = "gym runs keep the parameters of every update in the checkpoint, not in history.json"

#: the options of ``bpg train`` that the LQR does not take, and why
_NOT_ON_LQR = {
    "--hidden": "the LQR's policy is linear, with no hidden layers",
    "--eval-episodes": "the LQR's expected cost is exact, no episodes needed",
    "--workers": _LQR_PATHS,
    "--async-envs": "the LQR is not a gymnasium env",
    "--address": _LQR_PATHS,
    "--env-steps": "the LQR's paths have a fixed length; use --updates",
    "--threshold": "the LQR's training reports its expected cost, not a return to reach",
    "--discount": "the LQR's cost is undiscounted",
    "--uncertainty-rank": "the LQR's rules are --update var and snr",
    "--decay": "the LQR's rate follows the journal's harmonic schedule",
}

#: the paths per update of an LQR run without ``--sample-size``
LQR_SAMPLE_SIZE = 10


#: the options of ``bpg train`` that gym tasks do not take, and why
_NOT_ON_GYM = {
    "--fisher": "gym tasks use the damped empirical Fisher information of the steps",
    "--per-run": _PER_RUN,
}


def _refuse_given(args: argparse.Namespace, refused: dict[str, str]) -> None:
    """:class:`UsageError` for the first option of ``refused`` that was given."""
    for option, why in refused.items():
        if getattr(args, option[2:].replace("-", "_")) not in (None, False):
            raise UsageError(f"argument {option}: does not apply to --task {args.task} ({why})")


def check(args: argparse.Namespace) -> None:
    """The checks of ``bpg train`` that need more than one option, before any work."""
    if args.task == "lqr":
        args.estimator = args.estimator or choices.DEFAULT_ESTIMATOR["lqr"]
        args.sample_size = args.sample_size or LQR_SAMPLE_SIZE
    if args.updates is None:
        budget = args.task != "lqr" and args.env_steps is not None
        args.updates = choices.GYM_MAX_UPDATES if budget else 100
    if args.task != "lqr":
        _check_train_gym(args)
        return
    if args.policy == "mlp":
        _refuse_given(args, {"--policy": "the LQR's policy is linear"})
    _refuse_given(args, _NOT_ON_LQR)
    estimator = choices.ESTIMATORS[args.estimator]
    if estimator.needs_steps:
        lqr = ", ".join(choices.LQR_ESTIMATORS[:-1]) + f" or {choices.LQR_ESTIMATORS[-1]}"
        raise UsageError(
            f"argument --estimator: {args.estimator} needs per-step samples of a gym task, "
            f"not --task lqr (choose {lqr})"
        )
    if args.learning_rate is not None and len(args.learning_rate) != 2:
        raise UsageError(
            f"argument --learning-rate: expected 2 arguments (K1 K2) for --task lqr, got "
            f"{len(args.learning_rate)}"
        )
    if args.update is not None and args.update not in choices.UPDATES:
        raise UsageError(
            f"argument --update: {args.update} is an update rule of gym tasks; the LQR takes "
            f"{', '.join(list(choices.UPDATES)[:-1])} or {list(choices.UPDATES)[-1]}"
        )
    args.update = args.update or "conventional"
    _check_estimator_options(args, estimator)
    _check_checkpoint(args, every=10)
    _check_fresh(args)


def _check_checkpoint(args: argparse.Namespace, every: int) -> None:
    """``--checkpoint-every`` (default ``every``), ``--resume`` with a checkpoint to resume
    from, and writable ``--out`` and checkpoint paths."""
    args.checkpoint_every = args.checkpoint_every or every
    checkpoint = _checkpoint_path(args)
    if args.resume and not checkpoint.is_file():
        raise UsageError(
            f"argument --resume: no checkpoint at {checkpoint} (run without --resume first"
            + ("" if args.checkpoint else ", or name one with --checkpoint")
            + ")"
        )
    writable_folder(Path(args.out), "--out")
    writable_file(checkpoint, "--checkpoint" if args.checkpoint else "--out")


def _check_estimator_options(args: argparse.Namespace, estimator: choices.Estimator) -> None:
    """``--update`` and ``--fisher`` against what the LQR estimator takes."""
    if estimator.updates is not None and args.update not in estimator.updates:
        raise UsageError(
            f"argument --update: {args.update} does not apply to --estimator {estimator.name} "
            f"({estimator.description} takes {' or '.join(estimator.updates)} steps)"
        )
    if not estimator.needs_fisher and args.fisher is not None:
        raise UsageError(
            f"argument --fisher: does not apply to --estimator {estimator.name} "
            f"({estimator.description} uses no Fisher information)"
        )


#: the gym update rules that read the posterior's step weights (bac and mc-baseline give them)
STEP_WEIGHT_RULES = ("clipped-surrogate",)


def _apply_preset(args: argparse.Namespace, preset: choices.GymPreset) -> None:
    """The options not given take the task's preset (:func:`bpg.choices.gym_preset`): its
    estimator, update rule, episodes per update and discount, and its learning rate under its
    own update rule (``args.preset_rate``; ``None`` under another, whose default applies)."""
    args.estimator = args.estimator or preset.estimator
    steps = choices.ESTIMATORS[args.estimator].needs_steps
    if args.update is None and preset.update in STEP_WEIGHT_RULES and not steps:
        preset = dataclasses.replace(preset, update=choices.GYM_FALLBACK.update, learning_rate=None)
    args.update = args.update or preset.update
    args.sample_size = args.sample_size or preset.sample_size
    if args.discount is None:
        args.discount = preset.discount if steps else 1.0
    if args.decay is None:
        args.decay = preset.decay
    args.uncertainty_rank = args.uncertainty_rank or 0
    same = args.update == preset.update and args.learning_rate is None
    args.preset_rate = preset.learning_rate if same else None


def _check_train_gym(args: argparse.Namespace) -> None:
    if args.policy == "linear":
        _refuse_given(args, {"--policy": "gym tasks take an mlp policy"})
    _refuse_given(args, _NOT_ON_GYM)
    _apply_preset(args, choices.gym_preset(args.task))
    if args.update in STEP_WEIGHT_RULES and args.uncertainty_rank:
        raise UsageError(
            f"argument --uncertainty-rank: does not apply to --update {args.update} (it "
            "re-weights the estimate's steps, which a shrunk mean no longer sums)"
        )
    if args.update in STEP_WEIGHT_RULES and not choices.ESTIMATORS[args.estimator].needs_steps:
        raise UsageError(
            f"argument --update: clipped-surrogate does not apply to --estimator {args.estimator} "
            "(it re-weights the steps that the mean of bac or mc-baseline weighs)"
        )
    if args.uncertainty_rank == 1:
        raise UsageError(
            "argument --uncertainty-rank: expected 0 (off) or an integer >= 2 (along one "
            "direction the rule changes nothing), got 1"
        )
    if args.discount != 1.0 and not choices.ESTIMATORS[args.estimator].needs_steps:
        raise UsageError(
            f"argument --discount: does not apply to --estimator {args.estimator} (it sees whole "
            "episodes' returns; a discount applies to bac and mc-baseline)"
        )
    if args.update not in choices.GYM_UPDATES:
        raise UsageError(
            f"argument --update: {args.update} is an update rule of the LQR; gym tasks take "
            f"{', '.join(list(choices.GYM_UPDATES)[:-1])} or {list(choices.GYM_UPDATES)[-1]}"
        )
    if args.learning_rate is not None and len(args.learning_rate) != 1:
        rate = choices.GYM_UPDATES[args.update].rate
        raise UsageError(
            f"argument --learning-rate: expected 1 argument ({rate} under --update "
            f"{args.update}) for a gym task, got "
            f"{len(args.learning_rate)}"
        )
    check_sampler(args)
    gym_task(args.task, "--task")
    _check_checkpoint(args, every=1)
    _check_fresh(args)
    args.eval_episodes = 10 if args.eval_episodes is None else args.eval_episodes


# --- the outputs of an earlier run ---------------------------------------------------------------
#: what ``bpg train`` writes into ``--out``, besides the LQR's checkpoint and the gym policies
OUTPUTS = ("history.json", "run.json", "learning_curve.png")

#: the folder under ``--out`` of the policies a gym run saves (``seed-S-final.pt``, ``-best.pt``)
POLICIES = "policies"


def previous_outputs(args: argparse.Namespace) -> list[Path]:
    """The files of an earlier run that this one would replace: the checkpoint, the
    :data:`OUTPUTS` and the saved policies, those that exist."""
    out = Path(args.out)
    found = [_checkpoint_path(args), *(out / name for name in OUTPUTS)]
    found = [path for path in found if path.exists()]
    if (out / POLICIES).is_dir():
        found += sorted((out / POLICIES).glob("seed-*.pt"))
    return found


def _check_fresh(args: argparse.Namespace) -> None:
    """Refuse to replace an earlier run's files unless ``--resume`` or ``--overwrite``."""
    if args.resume and args.overwrite:
        raise UsageError(
            "argument --overwrite: not allowed with --resume (--resume continues the run, "
            "--overwrite replaces it)"
        )
    found = [] if args.resume or args.overwrite else previous_outputs(args)
    if not found:
        return
    out = Path(args.out)
    names = [str(p.relative_to(out)) if p.is_relative_to(out) else str(p) for p in found]
    shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
    how = "pass --resume to continue its run or --overwrite to replace it"
    if args.checkpoint and found[0] == Path(args.checkpoint):
        raise UsageError(f"argument --checkpoint: {found[0]} exists; {how}")
    raise UsageError(f"argument --out: {out} already holds a run ({shown}); {how}")


def remove_previous_outputs(args: argparse.Namespace) -> None:
    """With ``--overwrite``: delete the files of the earlier run (:func:`previous_outputs`)."""
    if not args.overwrite:
        return
    for path in previous_outputs(args):
        path.unlink()
    policies = Path(args.out) / POLICIES
    if policies.is_dir() and not any(policies.iterdir()):
        policies.rmdir()


def _add_train_method(train: argparse.ArgumentParser) -> None:
    """What ``bpg train`` optimises, and with what: task, policy, estimator, update, Fisher."""
    gym_only = [n for n, e in choices.ESTIMATORS.items() if e.needs_steps]
    train.add_argument(
        "--task",
        type=task_id,
        default="lqr",
        metavar="TASK",
        help="lqr, or a registered gymnasium id such as CartPole-v1 (lqr); on a gym task the "
        f"options not given take its preset: {_presets_help()}",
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
        choices=list(choices.ESTIMATORS),
        default=None,
        help=f"gradient estimator (default: {choices.DEFAULT_ESTIMATOR['lqr']} on lqr, "
        f"{choices.DEFAULT_ESTIMATOR['gym']} on gym tasks); {' and '.join(gym_only)} for gym "
        "tasks only",
    )
    train.add_argument(
        "--update",
        choices=list(dict.fromkeys([*choices.UPDATES, *choices.GYM_UPDATES])),
        default=None,
        help=f"update rule: on the LQR {', '.join(choices.UPDATES)} (conventional; Monte Carlo "
        f"takes conventional steps only); on gym tasks {_gym_update_help()}",
    )
    train.add_argument(
        "--fisher",
        choices=list(choices.FISHER_SOURCES),
        default=None,
        help="Fisher information of Models 1 and 2 on the LQR: exact, Monte Carlo or "
        "model-based (exact); gym tasks use the damped empirical one of the steps",
    )


def _add_train_gym_method(train: argparse.ArgumentParser) -> None:
    """What a gym run's estimate and step take beside the estimator and the rule."""
    train.add_argument(
        "--discount",
        type=_discount,
        default=None,
        metavar="GAMMA",
        help="gym tasks: the discount in (0, 1] of the returns to go of bac and mc-baseline "
        "(the preset's; 1 for the other estimators, which refuse another)",
    )
    train.add_argument(
        "--decay",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="gym tasks: lower the rate linearly to zero over the run (--env-steps, else "
        "--updates), as PPO's zoo schedules do (default: the preset's)",
    )
    train.add_argument(
        "--uncertainty-rank",
        type=integer(0),
        default=None,
        metavar="K",
        help="gym tasks: shrink the posterior mean along its K most uncertain directions to the "
        "uncertainty of the K-th before the update (UAPG's rule, bq.pg.UncertaintyAware; 0: "
        "off, the default)",
    )


def _add_train_run(train: argparse.ArgumentParser) -> None:
    """How long ``bpg train`` runs, where, and what it writes."""
    train.add_argument(
        "--sample-size",
        type=integer(2),
        default=None,
        help=f"paths (episodes on gym tasks) per update (lqr {LQR_SAMPLE_SIZE}, its default "
        "learning rates depend on it; gym tasks: the preset's)",
    )
    train.add_argument("--runs", type=_positive, default=1, help="independent runs, batched (1)")
    train.add_argument("--seed", type=_seed, default=0, help="random seed (0)")
    train.add_argument(
        "--learning-rate",
        type=real(),
        nargs="+",
        default=None,
        metavar="RATE",
        help="positive: K1 K2, the initial rates of the LQR (default: the journal's Table 3, "
        "the row of --update and --estimator at the tabulated sample size nearest --sample-size: "
        f"5, 10, 20 or 40); {_gym_step_help()}. Every run prints the rates it uses on stderr",
    )
    add_sampler_options(train)
    train.add_argument(
        "--eval-episodes",
        type=integer(0),
        default=None,
        metavar="N",
        help="gym tasks: evaluate the saved final and best policies of every run on N episodes "
        "of seed --seed, as bpg evaluate does (10; 0: save them unevaluated)",
    )
    train.add_argument("--out", default="results/train", help="output folder (results/train)")
    train.add_argument("--checkpoint", default=None, help="checkpoint file (OUT/checkpoint.pt)")
    train.add_argument(
        "--checkpoint-every",
        type=_positive,
        default=None,
        help="updates between checkpoints (lqr 10, gym tasks 1); one is also written at the end "
        "and at Ctrl-C",
    )
    train.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the files of an earlier run in --out (its checkpoint, history.json, "
        "run.json, learning_curve.png, policies/); without it, or --resume, such a folder is "
        "refused",
    )
    train.add_argument(
        "--resume",
        action="store_true",
        help="continue from the checkpoint (written by a run with the same options) to the "
        "result of an uninterrupted run",
    )
    train.add_argument(
        "--per-run",
        action="store_true",
        help="lqr only: also store every run's parameters and gradients in history.json (large)",
    )


def _add_train_budget(train: argparse.ArgumentParser) -> None:
    """How long a run trains (updates, or a gym run's environment steps), and the return its
    summary looks for."""
    train.add_argument(
        "--updates",
        type=_positive,
        default=None,
        help=f"policy updates (100; with --env-steps at most {choices.GYM_MAX_UPDATES})",
    )
    train.add_argument(
        "--env-steps",
        type=_positive,
        default=None,
        metavar="N",
        help="gym tasks: a budget, train until every run has taken N environment steps",
    )
    train.add_argument(
        "--threshold",
        type=number,
        default=None,
        metavar="RETURN",
        help="gym tasks: the return to reach; the summary reports the environment steps until "
        "an update's episodes first average it (default: the env's reward_threshold)",
    )


def _presets_help() -> str:
    """The presets of :data:`bpg.choices.GYM_PRESETS`, and the configuration of the others."""

    def one(p: choices.GymPreset) -> str:
        value = p.learning_rate
        if value is None:
            value = choices.gym_default_rate(p.update, p.estimator)
        rate = f"{choices.GYM_UPDATES[p.update].rate} {value:g}"
        discount = "" if p.discount == 1.0 else f", discount {p.discount:g}"
        decay = ", decaying" if p.decay else ""
        return (
            f"{p.estimator}, {p.update} ({rate}{decay}), {p.sample_size} episodes per update"
            f"{discount}"
        )

    named = [f"{env} {one(p)}" for env, p in choices.GYM_PRESETS.items()]
    return "; ".join([*named, f"other envs {one(choices.GYM_FALLBACK)}"])


def _gym_update_help() -> str:
    """The help of the gym update rules, from :data:`bpg.choices.GYM_UPDATES`."""
    parts = [
        f"{u.name} ({'the default: ' if k == 0 else ''}{u.description})"
        for k, u in enumerate(choices.GYM_UPDATES.values())
    ]
    return ", ".join(parts[:-1]) + f" or {parts[-1]}"


def _gym_step_help() -> str:
    """The help of the gym default step length, in values."""
    lengths = choices.GYM_STEP_LENGTHS
    others = [u for u in choices.GYM_UPDATES.values() if u.default_rate is not None]
    radius = "or, " + ", ".join(
        f"with --update {u.name}, {'its ' if k == 0 else ''}{u.rate} (default {u.default_rate:g})"
        for k, u in enumerate(others)
    )
    if len(set(lengths.values())) == 1:
        (value,) = set(lengths.values())
        return f"one step length for gym tasks (default {value:g} for every estimator) {radius}"
    return (
        "one step length for gym tasks (default "
        + ", ".join(f"{v:g} for {k}" for k, v in lengths.items())
        + f") {radius}"
    )


def add_arguments(train: argparse.ArgumentParser) -> None:
    """The options of ``bpg train``."""
    _add_train_method(train)
    _add_train_gym_method(train)
    _add_train_run(train)
    _add_train_budget(train)
