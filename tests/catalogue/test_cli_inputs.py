"""Bad command lines: each is rejected with one line, ``bpg: error: ...``, naming the option.

Exit status 2 for bad input (checked before any work: the fixture below fails the test if an
experiment starts), 1 for a failure while running (a numerical failure, an error while writing).
No case prints a traceback.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from bpg import (
    cli,
    demo,
    gradient_experiments,
    gym_experiments,
    optimization_experiments,
    train_command,
    training,
    tuning,
)

# (command line, the text the one error line must contain); {file}, {dir}, {tmp} and {run} are
# paths to an existing regular file, an existing folder, a fresh folder of the test and a folder
# that holds an earlier run's checkpoint.pt and history.json
BAD = {
    # numbers checked by the parser
    "train-runs-zero": (["train", "--runs", "0"], "argument --runs: expected an integer >= 1"),
    "train-runs-negative": (["train", "--runs", "-3"], "argument --runs: expected an integer"),
    "train-runs-fraction": (["train", "--runs", "2.5"], "argument --runs: expected an integer"),
    "train-sample-size-fraction": (["train", "--sample-size", "2.5"], "argument --sample-size"),
    "train-sample-size-one": (["train", "--sample-size", "1"], "argument --sample-size: expected"),
    "train-updates-zero": (["train", "--updates", "0"], "argument --updates: expected"),
    "train-updates-word": (["train", "--updates", "many"], "argument --updates: expected"),
    "train-seed-negative": (["train", "--seed", "-1"], "argument --seed: expected an integer in"),
    "train-seed-float": (["train", "--seed", "1e3"], "argument --seed"),
    "train-rate-nan": (["train", "--learning-rate", "nan", "0.1"], "argument --learning-rate"),
    "train-rate-inf": (["train", "--learning-rate", "0.1", "inf"], "argument --learning-rate"),
    "train-rate-negative": (["train", "--learning-rate", "-0.1", "0.1"], "--learning-rate"),
    "train-rate-zero": (["train", "--learning-rate", "0", "0.1"], "argument --learning-rate"),
    "train-rate-one-value": (
        ["train", "--learning-rate", "0.1"],
        "argument --learning-rate: expected 2 arguments",
    ),
    "train-checkpoint-every-zero": (["train", "--checkpoint-every", "0"], "--checkpoint-every"),
    "demo-runs-zero": (["demo", "--runs", "0"], "argument --runs: expected an integer >= 2"),
    "demo-runs-one": (["demo", "--runs", "1"], "argument --runs: expected an integer >= 2"),
    "demo-sample-size-negative": (["demo", "--sample-size", "-3"], "argument --sample-size"),
    "demo-updates-fraction": (["demo", "--updates", "0.5"], "argument --updates"),
    "quadrature-size-one": (["quadrature", "--sizes", "1"], "argument --sizes: expected"),
    "quadrature-size-zero": (["quadrature", "--sizes", "10", "0"], "argument --sizes"),
    "quadrature-no-sizes": (["quadrature", "--sizes"], "argument --sizes: expected at least one"),
    "reproduce-runs-one": (["reproduce", "table2", "--runs", "1"], "argument --runs"),
    "reproduce-runs-zero": (["reproduce", "fig1", "--runs", "0"], "argument --runs"),
    "reproduce-noise-zero": (["reproduce", "noisy", "--reward-noise", "0"], "--reward-noise"),
    "reproduce-noise-nan": (["reproduce", "noisy", "--reward-noise", "nan"], "--reward-noise"),
    "reproduce-noise-negative": (["reproduce", "noisy", "--reward-noise", "-1"], "--reward-noise"),
    "tune-runs-per-point-zero": (["tune", "--runs-per-point", "0"], "argument --runs-per-point"),
    "tune-runs-one": (["tune", "--runs", "1"], "argument --runs: expected an integer >= 2"),
    "threads-zero": (["--threads", "0", "demo"], "argument --threads: expected an integer >= 1"),
    "threads-word": (["--threads", "two"], "argument --threads"),
    "threads-after-command": (["demo", "--threads", "-1"], "argument --threads"),
    # choices, unknown commands and options
    "train-unknown-estimator": (["train", "--estimator", "model3"], "argument --estimator"),
    "train-unknown-update": (["train", "--update", "newton"], "argument --update: invalid choice"),
    "train-unknown-fisher": (["train", "--fisher", "magic"], "argument --fisher: invalid choice"),
    "train-unknown-task": (["train", "--task", "cartpole"], "argument --task: invalid choice"),
    "unknown-command": (["frobnicate"], "invalid choice: 'frobnicate'"),
    "unknown-option": (["--bogus"], "unrecognized arguments: --bogus"),
    "train-unknown-option": (["train", "--epochs", "3"], "unrecognized arguments: --epochs"),
    "reproduce-without-experiment": (["reproduce"], "arguments are required: experiment"),
    "reproduce-unknown-experiment": (["reproduce", "fig9"], "argument experiment"),
    # options that do not apply to the combination
    "mc-with-natural": (
        ["train", "--estimator", "mc", "--update", "natural"],
        "argument --update: natural does not apply to --estimator mc",
    ),
    "mc-with-var": (["train", "--estimator", "mc", "--update", "var"], "--estimator mc"),
    "mc-with-fisher": (
        ["train", "--estimator", "mc", "--fisher", "exact"],
        "argument --fisher: does not apply to --estimator mc",
    ),
    "demo-checkpoint-every": (["demo", "--checkpoint-every", "5"], "--checkpoint-every"),
    "demo-resume": (["demo", "--resume"], "unrecognized arguments: --resume"),
    "reproduce-noise-not-noisy": (["reproduce", "fig1", "--reward-noise", "2"], "--reward-noise"),
    "table2-no-plot": (["reproduce", "table2", "--no-plot"], "argument --no-plot"),
    # missing files and checkpoints
    "resume-without-checkpoint": (
        ["train", "--resume", "--out", "{tmp}"],
        "argument --resume: no checkpoint at {tmp}/checkpoint.pt",
    ),
    "resume-missing-checkpoint": (
        ["train", "--resume", "--checkpoint", "{tmp}/missing.pt", "--out", "{tmp}"],
        "argument --resume: no checkpoint at {tmp}/missing.pt",
    ),
    # an earlier run's files, replaced only with --resume or --overwrite
    "train-out-holds-a-run": (
        ["train", "--out", "{run}"],
        "argument --out: {run} already holds a run (checkpoint.pt, history.json); pass --resume "
        "to continue its run or --overwrite to replace it",
    ),
    "train-checkpoint-exists": (
        ["train", "--checkpoint", "{file}", "--out", "{tmp}"],
        "argument --checkpoint: {file} exists; pass --resume to continue its run or --overwrite",
    ),
    "train-gym-out-holds-a-run": (
        ["train", "--task", "CartPole-v1", "--out", "{run}"],
        "argument --out: {run} already holds a run (checkpoint.pt, history.json); pass "
        "--resume to continue its run or --overwrite to replace it",
    ),
    "train-resume-and-overwrite": (
        ["train", "--resume", "--overwrite", "--out", "{run}"],
        "argument --overwrite: not allowed with --resume (--resume continues the run, "
        "--overwrite replaces it)",
    ),
    # output paths that cannot be written
    "out-is-a-file": (["train", "--out", "{file}"], "argument --out: {file} exists and is not"),
    "out-under-a-file": (["train", "--out", "{file}/sub"], "argument --out: cannot write to"),
    "out-in-proc": (["train", "--out", "/proc/x"], "argument --out: cannot write to /proc/x"),
    "demo-out-in-proc": (["demo", "--out", "/proc/x"], "argument --out: cannot write to /proc/x"),
    "checkpoint-is-a-folder": (
        ["train", "--checkpoint", "{dir}", "--out", "{tmp}"],
        "argument --checkpoint: {dir} is a folder",
    ),
    "checkpoint-under-a-file": (
        ["train", "--checkpoint", "{file}/state.pt", "--out", "{tmp}"],
        "argument --checkpoint: {file} exists and is not a folder",
    ),
    "json-is-a-folder": (["reproduce", "fig1", "--json", "{dir}"], "argument --json: {dir} is"),
    "json-in-proc": (["reproduce", "table2", "--json", "/proc/x/t.json"], "argument --json"),
    "reproduce-out-is-a-file": (["reproduce", "fig3", "--out", "{file}"], "argument --out"),
    "tune-json-under-a-file": (["tune", "--json", "{file}/tune.json"], "argument --json"),
    # gymnasium tasks and experiments
    "train-unknown-gym-id": (
        ["train", "--task", "CartPole-v99"],
        "argument --task: invalid choice: 'CartPole-v99' (expected lqr or a registered gymnasium",
    ),
    "train-gym-unsupported-spaces": (
        ["train", "--task", "Blackjack-v1", "--out", "{tmp}"],
        "argument --task: tasks.GymTask supports Box or Discrete observations, got Tuple",
    ),
    "train-hidden-zero": (
        ["train", "--task", "CartPole-v1", "--hidden", "8", "0"],
        "argument --hidden: expected an integer >= 1, got '0'",
    ),
    "train-hidden-word": (["train", "--task", "CartPole-v1", "--hidden", "wide"], "--hidden"),
    "train-hidden-none": (["train", "--task", "CartPole-v1", "--hidden"], "argument --hidden"),
    "train-unknown-policy": (["train", "--policy", "cnn"], "argument --policy: invalid choice"),
    "train-hidden-lqr": (
        ["train", "--hidden", "8"],
        "argument --hidden: does not apply to --task lqr",
    ),
    "train-mlp-lqr": (
        ["train", "--policy", "mlp"],
        "argument --policy: does not apply to --task lqr",
    ),
    "train-linear-gym": (
        ["train", "--task", "CartPole-v1", "--policy", "linear"],
        "argument --policy: does not apply to --task CartPole-v1",
    ),
    "train-workers-negative": (
        ["train", "--task", "CartPole-v1", "--workers", "-1"],
        "argument --workers: expected an integer >= 0",
    ),
    "train-workers-lqr": (
        ["train", "--workers", "2"],
        "argument --workers: does not apply to --task lqr",
    ),
    "train-discount-lqr": (
        ["train", "--discount", "0.9"],
        "argument --discount: does not apply to --task lqr",
    ),
    "train-discount-above-one": (
        ["train", "--task", "CartPole-v1", "--discount", "1.5"],
        "argument --discount: expected a number in (0, 1], got '1.5'",
    ),
    "train-discount-path-estimator": (
        ["train", "--task", "CartPole-v1", "--estimator", "mc", "--discount", "0.9"],
        "argument --discount: does not apply to --estimator mc",
    ),
    "train-surrogate-path-estimator": (
        [
            "train",
            "--task",
            "CartPole-v1",
            "--estimator",
            "model2",
            "--update",
            "clipped-surrogate",
        ],
        "argument --update: clipped-surrogate does not apply to --estimator model2",
    ),
    "train-surrogate-uncertainty-rank": (
        [
            "train",
            "--task",
            "CartPole-v1",
            "--update",
            "clipped-surrogate",
            "--uncertainty-rank",
            "3",
        ],
        "argument --uncertainty-rank: does not apply to --update clipped-surrogate",
    ),
    "train-uncertainty-rank-one": (
        ["train", "--task", "CartPole-v1", "--uncertainty-rank", "1"],
        "argument --uncertainty-rank: expected 0 (off) or an integer >= 2",
    ),
    "train-uncertainty-rank-lqr": (
        ["train", "--uncertainty-rank", "5"],
        "argument --uncertainty-rank: does not apply to --task lqr",
    ),
    "train-env-steps-lqr": (
        ["train", "--env-steps", "1000"],
        "argument --env-steps: does not apply to --task lqr",
    ),
    "train-threshold-lqr": (
        ["train", "--threshold", "-200"],
        "argument --threshold: does not apply to --task lqr",
    ),
    "train-threshold-word": (
        ["train", "--task", "CartPole-v1", "--threshold", "high"],
        "argument --threshold: expected a finite number, got 'high'",
    ),
    "reproduce-env-steps-zero": (
        ["reproduce", "gym-train", "--env", "CartPole-v1", "--env-steps", "0"],
        "argument --env-steps: expected an integer >= 1, got '0'",
    ),
    "reproduce-update-not-gym-train": (
        ["reproduce", "fig3", "--update", "adam"],
        "argument --update: applies to `reproduce gym-train` only, not fig3",
    ),
    "train-async-envs-lqr": (
        ["train", "--async-envs", "2"],
        "argument --async-envs: does not apply to --task lqr",
    ),
    "train-workers-and-async-envs": (
        ["train", "--task", "CartPole-v1", "--workers", "2", "--async-envs", "2"],
        "argument --async-envs: not allowed with --workers",
    ),
    "train-address-without-workers": (
        ["train", "--task", "CartPole-v1", "--address", "auto"],
        "argument --address: applies with --workers N (N > 0) only",
    ),
    "reproduce-workers-not-gym-train": (
        ["reproduce", "gym-gradient", "--env", "CartPole-v1", "--workers", "2"],
        "argument --workers: applies to `reproduce gym-train` only, not gym-gradient",
    ),
    "reproduce-async-envs-not-gym-train": (
        ["reproduce", "fig3", "--async-envs", "2"],
        "argument --async-envs: applies to `reproduce gym-train` only, not fig3",
    ),
    "train-lqr-mc-baseline": (
        ["train", "--estimator", "mc-baseline"],
        "argument --estimator: mc-baseline needs per-step samples of a gym task",
    ),
    "train-lqr-three-rates": (
        ["train", "--learning-rate", "0.1", "0.2", "0.3"],
        "argument --learning-rate: expected 2 arguments (K1 K2) for --task lqr, got 3",
    ),
    "train-gym-two-rates": (
        ["train", "--task", "CartPole-v1", "--learning-rate", "0.1", "0.2"],
        "argument --learning-rate: expected 1 argument (Adam's rate under --update adam) for a gym "
        "task, got 2",
    ),
    "train-gym-fisher": (
        ["train", "--task", "CartPole-v1", "--estimator", "model1", "--fisher", "exact"],
        "argument --fisher: does not apply to --task CartPole-v1",
    ),
    "train-gym-resume": (
        ["train", "--task", "CartPole-v1", "--resume", "--out", "{tmp}"],
        "argument --resume: no checkpoint at {tmp}/checkpoint.pt (run without --resume first, "
        "or name one with --checkpoint)",
    ),
    "train-gym-lqr-update": (
        ["train", "--task", "CartPole-v1", "--update", "natural", "--out", "{tmp}"],
        "argument --update: natural is an update rule of the LQR; gym tasks take normalised, "
        "trust-region, adam or clipped-surrogate",
    ),
    "train-lqr-gym-update": (
        ["train", "--update", "trust-region", "--out", "{tmp}"],
        "argument --update: trust-region is an update rule of gym tasks; the LQR takes "
        "conventional, natural, var or snr",
    ),
    "train-gym-per-run": (
        ["train", "--task", "CartPole-v1", "--per-run", "--out", "{tmp}"],
        "argument --per-run: does not apply to --task CartPole-v1 (gym runs keep the parameters "
        "of every update in the checkpoint, not in history.json)",
    ),
    "train-gym-out-in-proc": (
        ["train", "--task", "CartPole-v1", "--out", "/proc/x"],
        "argument --out: cannot write to /proc/x",
    ),
    "train-eval-episodes-lqr": (
        ["train", "--eval-episodes", "3"],
        "argument --eval-episodes: does not apply to --task lqr (the LQR's expected cost is",
    ),
    "train-eval-episodes-negative": (
        ["train", "--task", "CartPole-v1", "--eval-episodes", "-1"],
        "argument --eval-episodes: expected an integer >= 0, got '-1'",
    ),
    # bpg evaluate
    "evaluate-without-policy": (["evaluate"], "the following arguments are required: --policy"),
    "evaluate-missing-policy": (
        ["evaluate", "--policy", "{tmp}/p.pt"],
        "argument --policy: {tmp}/p.pt: no such file",
    ),
    "evaluate-policy-is-a-folder": (
        ["evaluate", "--policy", "{dir}"],
        "argument --policy: {dir}: a folder, not a file",
    ),
    "evaluate-policy-not-a-policy-file": (
        ["evaluate", "--policy", "{file}"],
        "argument --policy: {file} cannot be read as a policy file",
    ),
    "evaluate-episodes-zero": (
        ["evaluate", "--policy", "{file}", "--episodes", "0"],
        "argument --episodes: expected an integer >= 1, got '0'",
    ),
    "evaluate-seed-negative": (
        ["evaluate", "--policy", "{file}", "--seed", "-2"],
        "argument --seed: expected an integer in",
    ),
    "evaluate-unknown-task": (
        ["evaluate", "--policy", "{file}", "--task", "Nope-v0"],
        "argument --task: expected a registered gymnasium id (e.g. CartPole-v1), got 'Nope-v0'",
    ),
    "evaluate-lqr": (
        ["evaluate", "--policy", "{file}", "--task", "lqr"],
        "argument --task: expected a registered gymnasium id (e.g. CartPole-v1), got 'lqr'",
    ),
    "reproduce-gym-without-env": (
        ["reproduce", "gym-gradient"],
        "argument --env: required by `reproduce gym-gradient`",
    ),
    "reproduce-gym-train-without-env": (["reproduce", "gym-train"], "argument --env: required"),
    "reproduce-unknown-env": (
        ["reproduce", "gym-train", "--env", "Nope-v0"],
        "argument --env: expected a registered gymnasium id (e.g. CartPole-v1), got 'Nope-v0'",
    ),
    "reproduce-env-not-gym": (
        ["reproduce", "fig1", "--env", "CartPole-v1"],
        "argument --env: applies to gym-gradient, gym-train and calibration only, not fig1",
    ),
    "reproduce-calibration-unknown-env": (
        ["reproduce", "calibration", "--env", "Nope-v0"],
        "argument --env: expected a registered gymnasium id (e.g. CartPole-v1), got 'Nope-v0'",
    ),
    "reproduce-calibration-env-no-plot": (
        ["reproduce", "calibration", "--env", "CartPole-v1", "--no-plot"],
        "argument --no-plot: `calibration --env` draws no figure",
    ),
    "reproduce-seeds-not-gym-train": (
        ["reproduce", "gym-gradient", "--env", "CartPole-v1", "--seeds", "3"],
        "argument --seeds: applies to `reproduce gym-train` only, not gym-gradient",
    ),
    "reproduce-seeds-zero": (
        ["reproduce", "gym-train", "--env", "CartPole-v1", "--seeds", "0"],
        "argument --seeds: expected an integer >= 1",
    ),
    "reproduce-estimators-not-gym": (
        ["reproduce", "fig3", "--estimators", "mc"],
        "argument --estimators: applies to gym-gradient and gym-train only, not fig3",
    ),
    "reproduce-unknown-estimator": (
        ["reproduce", "gym-train", "--env", "CartPole-v1", "--estimators", "ppo"],
        "argument --estimators: invalid choice: 'ppo'",
    ),
    "reproduce-updates-not-gym-train": (
        ["reproduce", "gym-gradient", "--env", "CartPole-v1", "--updates", "3"],
        "argument --updates: applies to `reproduce gym-train` only, not gym-gradient",
    ),
    "reproduce-updates-zero": (
        ["reproduce", "gym-train", "--env", "CartPole-v1", "--updates", "0"],
        "argument --updates: expected an integer >= 1",
    ),
    "reproduce-gym-train-runs": (
        ["reproduce", "gym-train", "--env", "CartPole-v1", "--runs", "4"],
        "argument --runs: does not apply to `reproduce gym-train` (use --seeds)",
    ),
    "reproduce-sample-size-not-mountain-car": (
        ["reproduce", "fig1", "--sample-size", "5"],
        "argument --sample-size: applies to `reproduce mountain-car` only, not fig1",
    ),
    "reproduce-mountain-car-sample-size-one": (
        ["reproduce", "mountain-car", "--sample-size", "3"],
        "argument --sample-size: invalid choice: 3 (choose from 5, 10, 20, 40)",
    ),
    "reproduce-calibration-runs-one": (
        ["reproduce", "calibration", "--runs", "1"],
        "argument --runs",
    ),
    "reproduce-mountain-car-env": (
        ["reproduce", "mountain-car", "--env", "CartPole-v1"],
        "argument --env: applies to gym-gradient, gym-train and calibration only, not mountain-car",
    ),
    "reproduce-gym-runs-one": (
        ["reproduce", "gym-gradient", "--env", "CartPole-v1", "--runs", "1"],
        "argument --runs: expected an integer >= 2",
    ),
    "gym-gradient-no-plot": (
        ["reproduce", "gym-gradient", "--env", "CartPole-v1", "--no-plot"],
        "argument --no-plot: does not apply to `reproduce gym-gradient`",
    ),
    "reproduce-gym-unsupported-env": (
        ["reproduce", "gym-gradient", "--env", "Blackjack-v1"],
        "argument --env: tasks.GymTask supports Box or Discrete observations",
    ),
    "reproduce-gym-json-is-a-folder": (
        ["reproduce", "gym-gradient", "--env", "CartPole-v1", "--json", "{dir}"],
        "argument --json: {dir} is a folder",
    ),
}


@pytest.fixture
def paths(tmp_path) -> dict[str, str]:
    file = tmp_path / "a-file"
    file.write_text("x")
    folder = tmp_path / "a-folder"
    folder.mkdir()
    fresh = tmp_path / "fresh"
    run = tmp_path / "a-run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"an earlier run's checkpoint")
    (run / "history.json").write_text("{}")
    return {"file": str(file), "dir": str(folder), "tmp": str(fresh), "run": str(run)}


@pytest.fixture
def no_work(monkeypatch):
    """Every experiment the commands can start fails the test: bad input is caught before."""

    def forbidden(*args, **kwargs):
        raise AssertionError("work started before the input was checked")

    for module, name in [
        (training, "run"),
        (demo, "run"),
        (demo, "run_policy_demo"),
        (gradient_experiments, "table2"),
        (gradient_experiments, "figure1"),
        (gradient_experiments, "noisy_rewards"),
        (optimization_experiments, "run"),
        (tuning, "tune"),
        (gym_experiments, "gym_gradient"),
        (gym_experiments, "gym_train"),
        (gym_experiments, "train_estimator"),
        (gym_experiments, "evaluate_policy"),
    ]:
        monkeypatch.setattr(module, name, forbidden)


def _one_error_line(capsys, status: int, argv: list[str], code: int, after_work=False) -> str:
    """The error line; the only line on stderr, or (``after_work``) the last, after the bars."""
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    lines = captured.err.strip().splitlines()
    assert status == code, (argv, captured.err)
    assert sum("bpg: error:" in line for line in lines) == 1, captured.err
    assert lines[-1].startswith("bpg: error: "), captured.err
    assert after_work or len(lines) == 1, captured.err
    return lines[-1]


@pytest.mark.parametrize(("argv", "expected"), list(BAD.values()), ids=list(BAD))
def test_bad_command_line_is_one_error_line_with_status_2(argv, expected, paths, no_work, capsys):
    argv = [a.format(**paths) for a in argv]
    line = _one_error_line(capsys, cli.main(argv), argv, 2)
    assert expected.format(**paths) in line


@pytest.fixture
def out(tmp_path) -> Path:
    return tmp_path / "out"


def test_foreign_checkpoint(out, capsys):
    out.mkdir()
    torch.save({"weights": torch.zeros(2)}, out / "checkpoint.pt")
    line = _one_error_line(capsys, cli.main(["train", "--resume", "--out", str(out)]), [], 2)
    assert f"{out / 'checkpoint.pt'} is not a checkpoint" in line


def test_garbage_checkpoint(out, capsys):
    out.mkdir()
    (out / "state.pt").write_bytes(b"\x00garbage" * 10)
    argv = ["train", "--resume", "--checkpoint", str(out / "state.pt"), "--out", str(out)]
    line = _one_error_line(capsys, cli.main(argv), argv, 2)
    assert f"Checkpoint {out / 'state.pt'} cannot be read (truncated or corrupted)" in line


def test_evaluate_a_file_that_is_no_policy(out, capsys, no_work):
    out.mkdir()
    torch.save({"weights": torch.zeros(2)}, out / "policy.pt")
    argv = ["evaluate", "--policy", str(out / "policy.pt")]
    line = _one_error_line(capsys, cli.main(argv), argv, 2)
    assert line == (
        f"bpg: error: argument --policy: {out / 'policy.pt'} is not a policy file of bpg train "
        "(no format 'bpg-policy')."
    )


def test_evaluate_on_a_task_of_other_spaces(out, capsys, no_work):
    import policies
    from bpg import policy_files

    out.mkdir()
    policy = policies.CategoricalMLPPolicy(4, 2, (4,), generator=torch.Generator().manual_seed(0))
    policy_files.save_policy(out / "p.pt", policy, "CartPole-v1", {})
    argv = ["evaluate", "--policy", str(out / "p.pt"), "--task", "Pendulum-v1"]
    line = _one_error_line(capsys, cli.main(argv), argv, 2)
    assert line == (
        f"bpg: error: argument --task: the policy of {out / 'p.pt'} (trained on CartPole-v1) "
        "takes 4 observations and 2 discrete actions; Pendulum-v1 has 3 observations and "
        "1-dimensional actions"
    )


def test_numerical_failure_is_status_1(out, capsys):
    argv = ["train", "--runs", "2", "--updates", "3", "--out", str(out)]
    status = cli.main([*argv, "--learning-rate", "1e308", "1e308"])
    line = _one_error_line(capsys, status, argv, 1, after_work=True)
    assert "non-finite parameters; lower the learning rate" in line


def test_error_while_writing_is_status_1(out, capsys, monkeypatch):
    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(train_command, "plot_history", full_disk)
    argv = ["train", "--runs", "2", "--updates", "2", "--out", str(out)]
    line = _one_error_line(capsys, cli.main(argv), argv, 1, after_work=True)
    assert line == "bpg: error: OSError: [Errno 28] No space left on device"


def test_internal_error_is_one_line_or_a_traceback_with_bpg_debug(out, capsys, monkeypatch):
    def broken(*args, **kwargs):
        raise KeyError("a bug")

    monkeypatch.setattr(train_command, "plot_history", broken)
    argv = ["train", "--runs", "2", "--updates", "2", "--out", str(out)]
    line = _one_error_line(capsys, cli.main(argv), argv, 1, after_work=True)
    assert line == "bpg: error: KeyError: 'a bug' (set BPG_DEBUG=1 for the traceback)"
    monkeypatch.setenv("BPG_DEBUG", "1")
    with pytest.raises(KeyError, match="a bug"):
        cli.main([*argv, "--overwrite"])  # the first run's checkpoint and history.json stand


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (
            ["train", "--runs", "0"],
            "bpg: error: argument --runs: expected an integer >= 1, got '0'",
        ),
        (
            ["train", "--estimator", "mc", "--update", "natural"],
            "bpg: error: argument --update: natural does not apply to --estimator mc",
        ),
    ],
    ids=["bad-number", "bad-combination"],
)
def test_real_process(argv, expected):
    done = subprocess.run(
        [sys.executable, "-m", "bpg", *argv], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.startswith(expected) and done.stderr.count("\n") == 1, done.stderr


def test_help_is_not_an_error(capsys):
    assert cli.main(["train", "--help"]) == 0
    assert "--resume" in capsys.readouterr().out
