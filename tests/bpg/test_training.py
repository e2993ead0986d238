"""The LQR training layer, `bpg train` (with a kill and a resume) and the demo."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace

import pytest
import torch

import bq
from bpg import cli, demo, optimization_experiments, training


def test_algorithms_run_batched_and_improve():
    for name in ("MCPG", "BPG", "BPNG", "BPG-var", "BPG-snr", "BPG-ML", "BPG-MC", "BPG-adaptive"):
        history = training.run(
            training.RunConfig(algorithm=name, sample_size=10, runs=40, num_updates=15, seed=1)
        )
        costs = torch.stack(history.expected_return)
        assert costs.shape == (16, 40)
        assert costs[-1].mean() < costs[0].mean() / 3, name


def test_heteroscedastic_and_model2_algorithms():
    for name in ("BPG-var-het", "BPG-adaptive-het", "BPG-M2", "BPG-var-M2-het", "BPG-var-M2-sw"):
        algorithm = training.ALGORITHMS[name]
        estimator = algorithm.make_estimator()
        model = bq.pg.Model2 if "M2" in name else bq.pg.Model1
        assert type(estimator) is model
        noise_model = {"het": "heteroscedastic", "sw": "sandwich"}.get(name.split("-")[-1])
        assert estimator.noise_model == (noise_model or "homoscedastic")
        history = training.run(
            training.RunConfig(algorithm=name, sample_size=10, runs=30, num_updates=10, seed=1)
        )
        costs = torch.stack(history.expected_return)
        assert costs[-1].mean() < costs[0].mean() / 3, name
    for figure, algorithms in optimization_experiments.FIGURES.items():
        assert set(algorithms) <= set(training.ALGORITHMS), figure


def test_sandwich_figures_pair_each_journal_algorithm_with_the_default():
    """Figures 3 and 4 with the default (sandwich) Model 1: every Bayesian algorithm of the
    journal's figure beside its ``-sw`` twin, which differs only in its noise model."""
    for journal, figure in (("fig3", "fig3-sandwich"), ("fig4", "fig4-sandwich")):
        shown = optimization_experiments.FIGURES[figure]
        for name in optimization_experiments.FIGURES[journal]:
            assert name in shown, (figure, name)
            if name == "MCPG":
                continue
            twin = training.ALGORITHMS[f"{name}-sw"]
            assert twin.name in shown, (figure, twin.name)
            assert twin.make_estimator().noise_model == "sandwich"
            assert (
                replace(twin, name=name, noise_model="homoscedastic") == training.ALGORITHMS[name]
            )


def test_fisher_sources_agree_roughly():
    sampler = training.LQRSampler()
    theta = torch.zeros(1, 2, dtype=torch.float64)
    batch = sampler(theta, 4000, torch.Generator().manual_seed(0))
    exact = sampler.exact_fisher(theta, batch)
    scale = exact.diagonal(dim1=-2, dim2=-1).sqrt()
    for estimate in (sampler.monte_carlo_fisher(theta, batch), sampler.model_fisher(theta, batch)):
        relative = (estimate - exact) / (scale.unsqueeze(-1) * scale.unsqueeze(-2))
        assert relative.abs().max() < 0.1


def test_figure_json_layout():
    out = optimization_experiments.run(
        optimization_experiments.FigureConfig(
            figure="fig3", runs=20, num_updates=4, sample_sizes=(5, 10)
        )
    )
    assert out["sample_sizes"] == [5, 10] and out["optimum"] == 0.3067
    assert set(out["curves"]) == {"MCPG", "BPG", "BPNG"}
    assert len(out["curves"]["BPG"]["10"]) == 5  # before update 0 and after updates 1..4
    assert "| BPNG | 10 |" in optimization_experiments.format_summary(out, updates=(1, 4))


def test_policy_demo_is_the_main_job(tmp_path, capsys):
    assert cli.main(["demo", "--runs", "20", "--updates", "5", "--out", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "LQR policy optimisation" in text and "BPG" in text
    assert (tmp_path / "demo.png").exists() and (tmp_path / "demo.json").exists()
    assert demo.PolicyDemoConfig().algorithms == ("MCPG", "BPG", "BPNG")


def _train_args(out, *extra):
    return [
        "train", "--runs", "400", "--updates", "30", "--sample-size", "10",
        "--checkpoint-every", "5", "--seed", "3", "--per-run", "--out", str(out), *extra,
    ]  # fmt: skip


@pytest.mark.skipif(sys.platform == "win32", reason="uses SIGKILL")
def test_killed_train_resumes_to_the_same_result(tmp_path, capsys):
    assert cli.main(_train_args(tmp_path / "ref")) == 0
    run_dir = tmp_path / "killed"
    process = subprocess.Popen(
        [sys.executable, "-m", "bpg", *_train_args(run_dir)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    checkpoint = run_dir / "checkpoint.pt"
    deadline = time.monotonic() + 300
    while not checkpoint.exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert process.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    assert not (run_dir / "history.json").exists()
    assert cli.main(_train_args(run_dir, "--resume")) == 0
    ref = json.loads((tmp_path / "ref" / "history.json").read_text())
    got = json.loads((run_dir / "history.json").read_text())
    assert got["completed"] == ref["completed"] == 30
    assert got["per_run"] == ref["per_run"] and got["summary"] == ref["summary"]


def test_train_writes_a_compact_history_and_says_so(tmp_path, capsys):
    args = ["train", "--runs", "50", "--updates", "6", "--out", str(tmp_path)]
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    path = tmp_path / "history.json"
    assert f"wrote {path} (" in out and "kB)" in out
    record = json.loads(path.read_text())
    assert "per_run" not in record and record["runs"] == 50 and record["completed"] == 6
    costs = record["summary"]["expected_return"]
    assert len(costs["mean"]) == 7 and len(costs["quantiles"][0]) == len(record["quantiles"])
    theta = record["summary"]["theta"]
    assert len(theta["mean"]) == 7 and len(theta["mean"][0]) == 2
    assert record["config"] | {"learning_rate": None} == {
        "task": "lqr",
        "estimator": "model1",
        "update": "conventional",
        "fisher": "exact",
        "sample_size": 10,
        "runs": 50,
        "seed": 0,
        "learning_rate": None,
        "updates": 6,
        "checkpoint": str(tmp_path / "checkpoint.pt"),
        "checkpoint_every": 10,
        "resumed": False,
        "per_run": False,
    }
    assert path.stat().st_size < 20_000


def test_summary_statistics_are_those_of_the_runs():
    history = training.run(training.RunConfig(runs=30, num_updates=3, seed=2))
    summary = training.summarize(history, per_run=True)
    costs = torch.stack(history.expected_return)
    assert summary["summary"]["expected_return"]["mean"] == costs.mean(-1).tolist()
    median = summary["summary"]["expected_return"]["quantiles"][1][2]
    assert median == torch.quantile(costs[1], 0.5).item()
    assert summary["per_run"]["theta"] == torch.stack(history.theta).tolist()


def test_tuning_picks_a_grid_point_and_evaluates_it():
    from bpg import tuning

    out = tuning.tune(
        tuning.TuneConfig(
            algorithms=("MCPG", "BPG"),
            sample_sizes=(5,),
            grid=(0.001, 0.05),
            runs_per_point=20,
            num_updates=10,
        )
    )
    best = out["best"]["BPG"]["5"]
    assert best["rates"] in ([0.001, 0.001], [0.001, 0.05], [0.05, 0.001], [0.05, 0.05])
    assert best["final_cost"] == min(out["table"]["BPG"]["5"].values())
    evaluation = tuning.evaluate(out["best"], runs=20, num_updates=10)
    assert (
        set(evaluation["curves"]) == {"MCPG", "BPG"} and len(evaluation["curves"]["BPG"]["5"]) == 11
    )
