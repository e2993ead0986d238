"""Checkpoints of Algorithm 2 that cannot lie: exact resume after an interruption anywhere, and a
clear error for a missing, truncated, corrupted or foreign checkpoint."""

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

import bq
from bpg import cli, training
from bq.exceptions import InputDataError


class _InterruptingSampler(training.LQRSampler):
    """Raises ``KeyboardInterrupt`` on its ``calls``-th call (never with 0), after drawing its
    paths: the generator has moved on, as when Ctrl-C lands in the middle of an update."""

    def __init__(self, calls: int = 0) -> None:
        super().__init__()
        self.calls = calls

    def __call__(self, theta, num_paths, generator):
        batch = super().__call__(theta, num_paths, generator)
        self.calls -= 1
        if self.calls == 0:
            raise KeyboardInterrupt
        return batch


def _optimize(sampler, checkpoint=None, resume=False, num_updates=9, **kwargs):
    generator = torch.Generator().manual_seed(5)
    theta0 = training.initial_parameters(16, generator)
    return bq.pg.optimize(
        sampler,
        bq.pg.Model1(),
        theta0,
        num_updates=num_updates,
        sample_size=kwargs.pop("sample_size", 6),
        learning_rate=torch.tensor([0.07, 0.1], dtype=torch.float64),
        fisher=sampler.exact_fisher,
        maximize=False,
        evaluate=sampler.expected_cost,
        generator=generator,
        checkpoint=checkpoint,
        checkpoint_every=4,
        resume=resume,
        **kwargs,
    )


def _assert_identical(a: bq.pg.History, b: bq.pg.History) -> None:
    sa, sb = a.stacked(), b.stacked()
    assert sa.keys() == sb.keys()
    for name in sa:
        assert torch.equal(sa[name], sb[name]), name


@pytest.mark.parametrize("calls", [2, 6, 7], ids=["update-1", "update-5", "update-6"])
def test_interrupted_mid_update_resumes_bit_identically(tmp_path, calls):
    full = _optimize(_InterruptingSampler())
    checkpoint = tmp_path / "state.pt"
    partial = _optimize(_InterruptingSampler(calls), checkpoint)
    assert partial.interrupted and partial.completed == calls - 1
    assert len(partial.theta) == len(partial.expected_return) == calls
    resumed = _optimize(_InterruptingSampler(), checkpoint, resume=True)
    assert resumed.completed == 9 and not resumed.interrupted
    _assert_identical(resumed, full)


def test_adaptive_sample_size_resumes_bit_identically(tmp_path):
    rule = bq.pg.AdaptiveSampleSize(initial=4, increment=4, max_paths=12)
    full = _optimize(_InterruptingSampler(), sample_size=rule)
    checkpoint = tmp_path / "state.pt"
    partial = _optimize(_InterruptingSampler(5), checkpoint, sample_size=rule)
    assert partial.interrupted
    resumed = _optimize(_InterruptingSampler(), checkpoint, resume=True, sample_size=rule)
    _assert_identical(resumed, full)


def test_a_longer_resumed_run_equals_the_longer_run(tmp_path):
    checkpoint = tmp_path / "state.pt"
    _optimize(_InterruptingSampler(), checkpoint, num_updates=6)  # saved after 4 and at the end
    longer = _optimize(_InterruptingSampler(), checkpoint, resume=True, num_updates=9)
    _assert_identical(longer, _optimize(_InterruptingSampler()))


def test_checkpoint_is_written_atomically(tmp_path):
    checkpoint = tmp_path / "state.pt"
    _optimize(_InterruptingSampler(), checkpoint)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.pt"]  # no temporary left


# --- what a resume refuses ------------------------------------------------------------------------
def _run(config: training.RunConfig, checkpoint, resume=False, **kwargs):
    return training.run(config, checkpoint=checkpoint, checkpoint_every=2, resume=resume, **kwargs)


_BASE = training.RunConfig(algorithm="BPG", sample_size=5, runs=4, num_updates=4, seed=1)


@pytest.fixture
def written(tmp_path) -> Path:
    checkpoint = tmp_path / "run.pt"
    _run(_BASE, checkpoint)
    return checkpoint


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"runs": 5}, "runs=4, not 5"),
        ({"sample_size": 6}, "sample_size=5, not 6"),
        ({"seed": 2}, "seed=1, not 2"),
        ({"algorithm": "MCPG"}, "algorithm=BPG, not MCPG"),
        ({"algorithm": "BPNG"}, "algorithm=BPG, not BPNG"),
        ({"algorithm": "BPG-MC"}, "algorithm=BPG, not BPG-MC"),
        ({"learning_rate": (0.5, 0.5)}, r"learning_rate=\[0.01, 0.05\], not \[0.5, 0.5\]"),
    ],
    ids=["runs", "sample-size", "seed", "estimator", "update", "fisher", "learning-rate"],
)
def test_resume_from_another_configuration_names_the_file_and_the_difference(
    written, change, match
):
    config = training.RunConfig(**(vars(_BASE) | change))
    pattern = rf"{written.name} was written by a run with .*{match}"
    with pytest.raises(InputDataError, match=pattern):
        _run(config, written, resume=True)


def test_the_loop_fingerprint_catches_what_the_caller_does_not_describe(written):
    # same description, but another update rule behind the same name
    with pytest.raises(InputDataError, match="update=Conventional"):
        _run(
            training.RunConfig(**(vars(_BASE) | {"algorithm": training.ALGORITHMS["BPG-var"]})),
            written,
            resume=True,
            fingerprint=training.fingerprint_of(
                _BASE, torch.tensor([0.01, 0.05], dtype=torch.float64)
            ),
        )


def test_resume_past_the_end_is_refused(written):
    with pytest.raises(InputDataError, match="holds 4 completed updates, more than `num_updates`"):
        _run(training.RunConfig(**(vars(_BASE) | {"num_updates": 3})), written, resume=True)


def test_missing_checkpoint(tmp_path):
    missing = tmp_path / "missing.pt"
    with pytest.raises(InputDataError, match=f"No checkpoint to resume from at {missing}"):
        _run(_BASE, missing, resume=True)
    with pytest.raises(FileNotFoundError, match="needs a `checkpoint` path"):
        _run(_BASE, None, resume=True)


def test_truncated_checkpoint(written):
    data = written.read_bytes()
    written.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputDataError, match=f"{written.name} cannot be read .truncated"):
        _run(_BASE, written, resume=True)


def test_corrupted_checkpoint(written):
    data = bytearray(written.read_bytes())
    data[100:400] = bytes(300)
    written.write_bytes(bytes(data))
    with pytest.raises(InputDataError, match=f"{written.name} cannot be read"):
        _run(_BASE, written, resume=True)


def test_a_file_that_is_no_checkpoint(tmp_path):
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(InputDataError, match=r"is not a checkpoint written by `bq\.pg\.optimize`"):
        _run(_BASE, other, resume=True)
    other.write_text("not a torch file")
    with pytest.raises(InputDataError, match="cannot be read"):
        _run(_BASE, other, resume=True)


def test_cli_resume_mismatch_is_one_error_line(written, tmp_path, capsys):
    out = tmp_path / "out"
    args = ["train", "--runs", "3", "--updates", "4", "--sample-size", "5", "--out", str(out)]
    assert cli.main([*args, "--checkpoint-every", "2"]) == 0
    capsys.readouterr()
    assert cli.main([*args, "--estimator", "model2", "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"bpg: error: Checkpoint {out / 'checkpoint.pt'} was written by a run with "
        "estimator=model1, not model2."
    ]


# --- Ctrl-C on the real command line --------------------------------------------------------------
#: updates of the interrupted run (about 50 ms each)
UPDATES = 40


def _train_args(out: Path, *extra: str) -> list[str]:
    return [
        "train", "--runs", "400", "--updates", str(UPDATES), "--sample-size", "10", "--seed", "3",
        "--checkpoint-every", "1000", "--per-run", "--out", str(out), *extra,
    ]  # fmt: skip


def _default_sigint() -> None:
    """In the child: SIGINT back to its default, so that Python raises KeyboardInterrupt even
    when the tests run in a background job (whose SIGINT is ignored, and inherited so)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _interrupt_after(command: list[str], updates: int) -> tuple[int, str]:
    """Start ``command``, send SIGINT once its bar shows ``updates`` done (or more); return
    code, stderr."""
    process = subprocess.Popen(
        command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, preexec_fn=_default_sigint
    )
    os.set_blocking(process.stderr.fileno(), False)
    seen, deadline = b"", time.monotonic() + 120

    def done() -> int:
        counts = re.findall(rb"\| (\d+)/" + str(UPDATES).encode(), seen)
        return max((int(c) for c in counts), default=0)

    while done() < updates and time.monotonic() < deadline:
        if process.poll() is not None:
            break
        seen += process.stderr.read() or b""
        time.sleep(0.01)
    process.send_signal(signal.SIGINT)
    os.set_blocking(process.stderr.fileno(), True)
    seen += process.stderr.read()
    process.wait(timeout=120)
    return process.returncode, seen.decode(errors="replace")


@pytest.mark.skipif(sys.platform == "win32", reason="sends SIGINT")
def test_ctrl_c_then_resume_gives_the_uninterrupted_history(tmp_path, capsys):
    assert cli.main(_train_args(tmp_path / "ref")) == 0
    run_dir = tmp_path / "stopped"
    command = [sys.executable, "-m", "bpg", *_train_args(run_dir)]
    code, err = _interrupt_after(command, updates=3)
    assert code == 130, err[-2000:]
    last = err.strip().splitlines()[-1]
    assert "Traceback" not in err
    assert last.startswith("bpg: interrupted after ") and last.endswith("--resume"), last
    stopped_at = torch.load(run_dir / "checkpoint.pt", weights_only=True)["update"]
    assert 3 <= stopped_at < UPDATES  # written by the interruption: no periodic or final checkpoint
    assert not (run_dir / "history.json").exists()
    resume = shlex.split(last.split("resume with: ", 1)[1])
    assert resume == ["bpg", *_train_args(run_dir), "--resume"]
    assert cli.main(resume[1:]) == 0
    ref = json.loads((tmp_path / "ref" / "history.json").read_text())
    got = json.loads((run_dir / "history.json").read_text())
    assert got["completed"] == ref["completed"] == UPDATES
    assert got["per_run"] == ref["per_run"] and got["summary"] == ref["summary"]
    assert got["config"]["resumed"] and not ref["config"]["resumed"]
