"""``bpg train`` as a user meets it: Ctrl-C on a gym run, an existing output folder, the help, the
line of learning rates, and what the tables, plots and records say."""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from bpg import cli, train_command
from bpg.console import Progress

#: updates asked of an interrupted gym run: far more than it reaches before the signal
GYM_UPDATES = 2000


def _gym_args(out: Path, estimator: str, *extra: str) -> list[str]:
    return [
        "--threads", "1", "train", "--task", "CartPole-v1", "--estimator", estimator,
        "--hidden", "8", "--sample-size", "2", "--updates", str(GYM_UPDATES), "--out", str(out),
        *extra,
    ]  # fmt: skip


def _default_sigint() -> None:
    """In the child: SIGINT back to its default, so that Python raises KeyboardInterrupt even
    when the tests run in a background job (whose SIGINT is ignored, and inherited so)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _interrupt_after_one_update(command: list[str]) -> tuple[int, str, str]:
    """Start ``command``, send SIGINT once its progress bar on stderr shows an update done;
    return code, stdout and stderr."""
    process = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=_default_sigint
    )
    os.set_blocking(process.stderr.fileno(), False)
    seen, deadline = b"", time.monotonic() + 120
    pattern = rb"\| *(\d+)/" + str(GYM_UPDATES).encode()
    while time.monotonic() < deadline and process.poll() is None:
        seen += process.stderr.read() or b""
        if any(int(n) >= 1 for n in re.findall(pattern, seen)):
            break
        time.sleep(0.01)
    process.send_signal(signal.SIGINT)
    os.set_blocking(process.stderr.fileno(), True)
    out, err = process.communicate(timeout=120)
    return process.returncode, out.decode(), (seen + err).decode(errors="replace")


@pytest.mark.skipif(sys.platform == "win32", reason="sends SIGINT")
@pytest.mark.parametrize("estimator", ["mc", "bac"])
def test_ctrl_c_on_a_gym_run_exits_130_with_an_interrupted_history(tmp_path, estimator):
    out = tmp_path / "run"
    argv = _gym_args(out, estimator)
    code, stdout, stderr = _interrupt_after_one_update([sys.executable, "-m", "bpg", *argv])
    assert code == 130, stderr[-2000:]
    assert "Traceback" not in stderr
    record = json.loads((out / "history.json").read_text())
    done = record["completed"]
    assert record["interrupted"] is True and 1 <= done < GYM_UPDATES
    assert record["config"]["num_updates"] == GYM_UPDATES
    (curve,) = record["curves"].values()
    assert len(curve["return"]) == curve["completed"] == done
    # what was done, the checkpoint and the command that resumes the run
    last = stderr.strip().splitlines()[-1]
    assert last.startswith(f"bpg: interrupted after {done} of {GYM_UPDATES} updates; "), last
    assert f"the checkpoint {out / 'checkpoint.pt'}" in last
    again = shlex.split(last.split("resume with: ", 1)[1])
    assert again == ["bpg", *argv, "--resume"]
    assert (out / "checkpoint.pt").is_file()
    assert f"interrupted after {done} of {GYM_UPDATES} updates" in stdout
    # the policies reached are saved, unevaluated so that the command ends promptly
    assert [p["file"] for p in record["policies"]] == [
        "policies/seed-0-final.pt",
        "policies/seed-0-best.pt",
    ]
    assert all((out / p["file"]).is_file() and "evaluation" not in p for p in record["policies"])
    assert record["policies"][0]["update"] == done and "not evaluated after Ctrl-C" in stdout


# --- resuming a gym run ---------------------------------------------------------------------------
class _StopAfter(Progress):
    """The progress bar of ``bpg train``, with a Ctrl-C once ``STOP`` updates are done (between
    updates, as a signal during one ends it: the loop keeps the updates completed)."""

    STOP = 2

    def __call__(self, done: int, total: int, label: str = "") -> None:
        super().__call__(done, total, label)
        if self.unit == "update" and done == self.STOP:
            raise KeyboardInterrupt


def _small_gym_run(estimator: str) -> list[str]:
    return [
        "train", "--task", "CartPole-v1", "--estimator", estimator, "--hidden", "8",
        "--sample-size", "3", "--updates", "5", "--runs", "2", "--eval-episodes", "2",
        "--no-decay",  # a constant rate: a resume may go further
    ]  # fmt: skip


@pytest.mark.parametrize("estimator", ["mc-baseline", "bac"])
def test_a_resumed_gym_run_writes_the_uninterrupted_history_byte_for_byte(
    tmp_path, monkeypatch, capsys, estimator
):
    argv = _small_gym_run(estimator)
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert cli.main([*argv, "--out", str(whole)]) == 0
    with monkeypatch.context() as patch:
        patch.setattr(train_command, "Progress", _StopAfter)
        capsys.readouterr()
        assert cli.main([*argv, "--out", str(cut)]) == 130
    record = json.loads((cut / "history.json").read_text())
    assert record["interrupted"] is True and record["completed"] == _StopAfter.STOP
    last = capsys.readouterr().err.strip().splitlines()[-1]
    command = shlex.split(last.split("resume with: ", 1)[1])
    assert command == ["bpg", *argv, "--out", str(cut), "--resume"]
    assert cli.main(command[1:]) == 0  # the printed command, as it is
    assert (cut / "history.json").read_bytes() == (whole / "history.json").read_bytes()
    for name in ("seed-0-final.pt", "seed-1-best.pt"):
        saved = [torch.load(d / "policies" / name, weights_only=True) for d in (whole, cut)]
        assert saved[0]["info"] == saved[1]["info"]
        for key, value in saved[0]["state_dict"].items():
            assert torch.equal(value, saved[1]["state_dict"][key]), (name, key)
    capsys.readouterr()


def test_a_gym_resume_with_other_options_is_refused_naming_them(tmp_path, monkeypatch, capsys):
    argv = [*_small_gym_run("mc-baseline"), "--out", str(tmp_path)]
    with monkeypatch.context() as patch:
        patch.setattr(train_command, "Progress", _StopAfter)
        assert cli.main(argv) == 130
    before = _files(tmp_path)
    capsys.readouterr()
    assert cli.main([*argv, "--seed", "3", "--resume"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"bpg: error: Checkpoint {tmp_path / 'checkpoint.pt'} was written by a ")
    assert "seed=0, not 3" in line
    assert _files(tmp_path) == before
    assert cli.main([*argv, "--estimator", "bac", "--resume"]) == 2  # another stateful estimator
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "estimators=['mc-baseline'], not ['bac']" in line, line
    # a longer run continues it
    assert cli.main([*argv, "--updates", "6", "--resume"]) == 0
    assert json.loads((tmp_path / "history.json").read_text())["completed"] == 6
    capsys.readouterr()


def test_a_run_whose_rate_decays_resumes_to_its_own_length_only(tmp_path, monkeypatch, capsys):
    argv = [*_small_gym_run("mc-baseline")[:-1], "--decay", "--out", str(tmp_path)]
    with monkeypatch.context() as patch:
        patch.setattr(train_command, "Progress", _StopAfter)
        assert cli.main(argv) == 130
    capsys.readouterr()
    assert cli.main([*argv, "--updates", "6", "--resume"]) == 2  # its steps depend on 5
    assert "num_updates=5, not 6" in capsys.readouterr().err
    assert cli.main([*argv, "--resume"]) == 0


# --- an output folder that holds a run ------------------------------------------------------------
def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_an_existing_checkpoint_is_never_replaced_without_resume_or_overwrite(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", "--runs", "3", "--updates", "4", "--sample-size", "5", "--out", str(out)]
    assert cli.main(argv) == 0
    before = _files(out)
    assert {"checkpoint.pt", "history.json", "learning_curve.png"} <= set(before)
    capsys.readouterr()
    for extra in ([], ["--seed", "1"], ["--estimator", "model2", "--updates", "9"]):
        assert cli.main([*argv, *extra]) == 2
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert line.startswith(f"bpg: error: argument --out: {out} already holds a run ("), line
        assert line.endswith("pass --resume to continue its run or --overwrite to replace it")
        assert "checkpoint.pt" in line
        assert _files(out) == before
    assert cli.main([*argv, "--seed", "1", "--overwrite"]) == 0
    after = _files(out)
    assert after["checkpoint.pt"] != before["checkpoint.pt"]
    assert json.loads(after["history.json"])["config"]["seed"] == 1


def test_a_named_checkpoint_that_exists_is_refused_too(tmp_path, capsys):
    checkpoint = tmp_path / "state.pt"
    argv = ["train", "--runs", "2", "--updates", "2", "--checkpoint", str(checkpoint)]
    assert cli.main([*argv, "--out", str(tmp_path / "a")]) == 0
    before = checkpoint.read_bytes()
    capsys.readouterr()
    assert cli.main([*argv, "--out", str(tmp_path / "b"), "--seed", "4"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line == (
        f"bpg: error: argument --checkpoint: {checkpoint} exists; pass --resume to continue its "
        "run or --overwrite to replace it"
    )
    assert checkpoint.read_bytes() == before and not (tmp_path / "b" / "history.json").exists()


def test_a_gym_run_is_replaced_only_with_overwrite(tmp_path, capsys):
    out = tmp_path / "gym"
    argv = ["train", "--task", "CartPole-v1", "--estimator", "mc", "--hidden", "8"]
    argv += ["--updates", "2", "--sample-size", "2", "--out", str(out)]
    assert cli.main(argv) == 0
    before = _files(out)
    capsys.readouterr()
    assert cli.main([*argv, "--seed", "1"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(
        f"bpg: error: argument --out: {out} already holds a run (checkpoint.pt, history.json"
    )
    assert line.endswith("pass --resume to continue its run or --overwrite to replace it")
    assert _files(out) == before
    assert cli.main([*argv, "--seed", "1", "--overwrite"]) == 0
    assert json.loads((out / "history.json").read_text())["config"]["seed"] == 1
    capsys.readouterr()


def test_overwrite_removes_the_earlier_runs_files(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "checkpoint.pt").write_bytes(b"an earlier run's")
    (out / "notes.txt").write_text("the user's own")
    argv = ["train", "--runs", "2", "--updates", "2", "--checkpoint-every", "5"]
    assert cli.main([*argv, "--overwrite", "--out", str(out)]) == 0
    assert (out / "checkpoint.pt").read_bytes() != b"an earlier run's"
    assert (out / "notes.txt").read_text() == "the user's own"
    capsys.readouterr()


# --- the help, the default estimator and the learning rates in use -------------------------------
def _help(capsys) -> str:
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["train", "--help"])
    return " ".join(capsys.readouterr().out.split())


def test_train_help_speaks_of_values_not_of_the_source(capsys):
    text = _help(capsys)
    assert "bpg.gym_experiments" not in text and "LEARNING_RATES" not in text
    assert "one step length for gym tasks (default 0.1 for every estimator)" in text
    assert "default: model1 on lqr, bac on gym tasks" in text
    assert "(lqr 10, its default learning rates depend on it" in text  # --sample-size
    assert "CartPole-v1 bac, adam (Adam's rate 0.01, decaying), 5 episodes per update" in text
    assert "at the tabulated sample size nearest --sample-size" in text  # --learning-rate
    options = text.split("options:", 1)[1]

    def help_of(option: str) -> str:
        return options.split(f" {option} ", 1)[1].split(" --", 1)[0]

    assert "updates between checkpoints (lqr 10, gym tasks 1)" in help_of("--checkpoint-every")
    assert "to the result of an uninterrupted run" in help_of("--resume")
    assert help_of("--per-run").startswith("lqr only:")


def test_the_default_estimator_follows_the_task(tmp_path, monkeypatch, capsys):
    from bpg import gym_experiments

    seen = {}

    def stop(config, **kwargs):
        seen["estimators"] = config.estimators
        raise KeyboardInterrupt

    monkeypatch.setattr(gym_experiments, "gym_train", stop)
    assert cli.main(["train", "--task", "CartPole-v1", "--out", str(tmp_path / "gym")]) == 130
    assert seen["estimators"] == ("bac",)
    assert cli.main(["train", "--runs", "2", "--updates", "1", "--out", str(tmp_path / "lqr")]) == 0
    record = json.loads((tmp_path / "lqr" / "history.json").read_text())
    assert record["config"]["estimator"] == "model1"
    capsys.readouterr()


@pytest.mark.parametrize(
    ("extra", "line"),
    [
        ([], "bpg: learning rates K1 K2 = 0.07 0.1 (the journal's Table 3, row BPG at M = 10)"),
        (
            ["--sample-size", "30"],
            "bpg: learning rates K1 K2 = 0.15 0.15 (the journal's Table 3, row BPG at M = 20, "
            "the tabulated sample size nearest --sample-size 30)",
        ),
        (
            ["--estimator", "mc", "--sample-size", "5"],
            "bpg: learning rates K1 K2 = 0.01 0.05 (the journal's Table 3, row MCPG at M = 5)",
        ),
        (
            ["--learning-rate", "0.2", "0.3"],
            "bpg: learning rates K1 K2 = 0.2 0.3 (given by --learning-rate)",
        ),
    ],
    ids=["default", "untabulated-size", "mc", "given"],
)
def test_every_lqr_run_says_its_learning_rates_first(tmp_path, capsys, extra, line):
    argv = ["train", "--runs", "2", "--updates", "1", "--out", str(tmp_path), *extra]
    assert cli.main(argv) == 0
    err = capsys.readouterr().err
    assert err.startswith(line + "\n"), err


def test_a_resumed_run_says_its_learning_rates_once_the_checkpoint_is_accepted(tmp_path, capsys):
    argv = ["train", "--runs", "2", "--updates", "2", "--out", str(tmp_path)]
    assert cli.main(argv) == 0
    capsys.readouterr()
    assert cli.main([*argv[:-2], "--updates", "3", "--out", str(tmp_path), "--resume"]) == 0
    err = capsys.readouterr().err
    line = "bpg: learning rates K1 K2 = 0.07 0.1 (the journal's Table 3, row BPG at M = 10)"
    assert err.startswith(line + "\n") and err.count("bpg: learning rates") == 1, err


@pytest.mark.parametrize(
    ("extra", "line"),
    [
        ([], "bpg: step length 0.1 (the default of mc)"),
        (["--learning-rate", "0.05"], "bpg: step length 0.05 (given by --learning-rate)"),
    ],
    ids=["default", "given"],
)
def test_every_gym_run_says_its_step_length_first(tmp_path, capsys, extra, line):
    argv = ["train", "--task", "CartPole-v1", "--estimator", "mc", "--hidden", "4"]
    argv += ["--update", "normalised"]  # not the preset's
    argv += ["--updates", "1", "--sample-size", "2", "--eval-episodes", "0"]
    assert cli.main([*argv, "--out", str(tmp_path), *extra]) == 0
    err = capsys.readouterr().err
    assert err.startswith(line + "\n"), err


# --- what the tables, the figures and the records say --------------------------------------------
def _gym_record(tmp_path, *extra) -> dict:
    argv = ["train", "--task", "CartPole-v1", "--estimator", "mc", "--hidden", "4"]
    argv += ["--update", "normalised"]  # not the preset's
    argv += ["--updates", "3", "--sample-size", "2", "--eval-episodes", "0", *extra]
    assert cli.main([*argv, "--out", str(tmp_path)]) == 0
    return json.loads((tmp_path / "history.json").read_text())


def test_one_seed_has_no_standard_error_and_is_one_seed(tmp_path, capsys):
    from bpg import gym_experiments as gym

    record = _gym_record(tmp_path)
    text = capsys.readouterr().out
    curve = record["curves"]["MC"]
    assert curve["stderr"] == [None] * 3
    row = next(line for line in text.splitlines() if line.startswith("| MC |"))
    assert "+-" not in row and f"| {curve['return'][0]:.1f} | {curve['return'][-1]:.1f} |" in row
    assert "CartPole-v1: 1 seed, 2 episodes per update" in text and "1 seeds" not in text
    two = _gym_record(tmp_path / "two", "--runs", "2")
    assert all(s is not None for s in two["curves"]["MC"]["stderr"])
    assert "+-" in gym.format_gym_train(two) and "2 seeds," in gym.format_gym_train(two)
    capsys.readouterr()


def test_the_config_records_the_values_used(tmp_path, capsys):
    record = _gym_record(tmp_path)
    assert record["config"]["learning_rate"] == record["learning_rate"]["MC"] == 0.1
    assert record["config"]["threshold"] == record["threshold"] == 475.0
    given = _gym_record(tmp_path / "given", "--learning-rate", "0.05")
    assert given["config"]["learning_rate"] == given["learning_rate"]["MC"] == 0.05
    capsys.readouterr()


def test_a_gym_task_with_a_preset_runs_it_for_the_options_not_given(tmp_path, capsys):
    from bpg import choices

    preset = choices.GYM_PRESETS["CartPole-v1"]
    argv = ["train", "--task", "CartPole-v1", "--hidden", "4", "--updates", "1"]
    assert cli.main([*argv, "--eval-episodes", "0", "--out", str(tmp_path)]) == 0
    record = json.loads((tmp_path / "history.json").read_text())
    assert record["config"]["estimators"] == [preset.estimator]
    assert record["config"]["update"] == choices.GYM_UPDATES[preset.update].record
    assert record["config"]["learning_rate"] == preset.learning_rate
    assert record["sample_size"] == preset.sample_size
    assert record["config"]["decay"] is preset.decay is True
    assert capsys.readouterr().err.startswith("bpg: Adam's rate 0.01 (the preset of CartPole-v1)")
    # an option given replaces the preset's; another rule takes that rule's own default
    argv += ["--update", "trust-region", "--sample-size", "3", "--discount", "0.99", "--no-decay"]
    assert cli.main([*argv, "--eval-episodes", "0", "--out", str(tmp_path / "tr")]) == 0
    record = json.loads((tmp_path / "tr" / "history.json").read_text())
    assert record["config"]["learning_rate"] == choices.GYM_KL_RADIUS
    assert record["sample_size"] == 3 and record["config"]["discount"] == 0.99
    assert record["config"]["decay"] is False
    assert "(the default of trust-region)" in capsys.readouterr().err
    assert choices.gym_preset("MountainCar-v0") is choices.GYM_FALLBACK
    # a preset's rule that the estimator given cannot take gives way to the fallback's rule
    mc = ["train", "--task", "Pendulum-v1", "--hidden", "4", "--updates", "1", "--estimator"]
    assert cli.main([*mc, "mc", "--eval-episodes", "0", "--out", str(tmp_path / "mc")]) == 0
    record = json.loads((tmp_path / "mc" / "history.json").read_text())
    assert record["config"]["update"] == choices.GYM_UPDATES["normalised"].record
    assert "bpg: step length 0.1 (the default of mc)" in capsys.readouterr().err
    argv += ["--uncertainty-rank", "4"]
    assert cli.main([*argv, "--eval-episodes", "0", "--out", str(tmp_path / "ua")]) == 0
    record = json.loads((tmp_path / "ua" / "history.json").read_text())
    assert record["config"]["uncertainty_rank"] == 4


def test_a_budget_of_env_steps_and_a_threshold_of_ones_own(tmp_path, capsys):
    record = _gym_record(tmp_path, "--env-steps", "60", "--threshold", "12", "--updates", "40")
    steps = record["curves"]["MC"]["per_seed"]["env_steps"][0]
    assert steps[-1] >= 60 and (len(steps) == 1 or steps[-2] < 60)  # stops once spent
    assert record["threshold"] == record["config"]["threshold"] == 12.0
    assert record["config"]["env_steps"] == 60
    returns = record["curves"]["MC"]["per_seed"]["return"][0]
    hit = next((n for n, r in zip(steps, returns, strict=True) if r >= 12), None)
    assert record["steps_to_threshold"]["MC"] == [hit]
    capsys.readouterr()


def test_the_gym_figure_marks_every_update_and_says_when_it_was_interrupted(tmp_path, capsys):
    from bpg import gym_experiments as gym

    record = _gym_record(tmp_path)
    curve = record["curves"]["MC"]
    fig = gym.gym_train_figure(record)
    (ax,) = fig.axes
    marked = [line for line in ax.get_lines() if line.get_marker() not in (None, "None", "")]
    assert len(marked) == 1
    assert list(marked[0].get_xdata()) == curve["env_steps"]
    assert list(marked[0].get_ydata()) == curve["return"]
    assert "1 seed," in ax.get_title() and "interrupted" not in ax.get_title()
    stopped = record | {"interrupted": True}
    stopped["curves"] = {"MC": curve | {"completed": 3}}
    stopped["config"] = record["config"] | {"num_updates": 8}
    assert ax.get_title().split("\n")[0] in gym.gym_train_figure(stopped).axes[0].get_title()
    assert (
        gym.gym_train_figure(stopped)
        .axes[0]
        .get_title()
        .endswith("\ninterrupted after 3 of 8 updates")
    )
    capsys.readouterr()


def test_the_lqr_figure_shows_the_runs_and_a_band_of_one_standard_error(tmp_path, capsys):
    import torch
    from matplotlib.collections import PolyCollection

    from bpg import train_command, training

    history = training.run(training.RunConfig(runs=30, num_updates=4, seed=2))
    fig = train_command.history_figure(history, "BPG", sample_size=10)
    (ax,) = fig.axes
    labels = ax.get_legend_handles_labels()[1]
    assert "BPG, mean of 30 runs" in labels and "+- 1 standard error" in labels
    assert "30 runs" in ax.get_title() and "10 paths per update" in ax.get_title()
    (band,) = [c for c in ax.collections if isinstance(c, PolyCollection)]
    costs = torch.stack(history.expected_return)
    mean, se = costs.mean(-1), costs.std(-1) / 30**0.5
    ys = band.get_paths()[0].vertices[:, 1]
    assert abs(ys.max() - (mean + se).max().item()) < 1e-12
    assert abs(ys.min() - (mean - se).min().item()) < 1e-12
    one = train_command.history_figure(
        training.run(training.RunConfig(runs=1, num_updates=2)), "BPG", sample_size=10
    )
    assert not [c for c in one.axes[0].collections if isinstance(c, PolyCollection)]
    assert "BPG, 1 run" in one.axes[0].get_legend_handles_labels()[1]
    assert "1 run," in one.axes[0].get_title()


def test_lqr_runs_write_run_json_as_gym_runs_do(tmp_path, capsys):
    argv = ["train", "--runs", "2", "--updates", "2", "--out", str(tmp_path / "lqr")]
    assert cli.main(argv) == 0
    run = json.loads((tmp_path / "lqr" / "run.json").read_text())
    gym_argv = ["train", "--task", "CartPole-v1", "--estimator", "mc", "--hidden", "4"]
    gym_argv += ["--updates", "1", "--sample-size", "2", "--out", str(tmp_path / "gym")]
    assert cli.main(gym_argv) == 0
    gym_run = json.loads((tmp_path / "gym" / "run.json").read_text())
    assert set(run) == set(gym_run) == {"argv", "sampler", "seconds"}
    assert run["argv"] == argv and run["sampler"] == gym_run["sampler"]
    ((name, seconds),) = run["seconds"].items()
    assert name.startswith("BPG") and seconds > 0
    capsys.readouterr()
