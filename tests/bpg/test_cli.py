"""The command line and the quadrature demo."""

from __future__ import annotations

import math

from bpg import cli, demo


def test_true_integral_matches_monte_carlo():
    import torch

    gen = torch.Generator().manual_seed(0)
    x = (
        torch.randn(400_000, 2, dtype=torch.float64, generator=gen)
        * torch.tensor([1.0, 0.5]).sqrt()
    )
    values = demo.integrand(x)
    se = values.std().item() / math.sqrt(len(values))
    assert abs(values.mean().item() - demo.true_integral((1.0, 0.5))) < 4 * se


def test_quadrature_demo_prints_a_table_with_bq_beating_monte_carlo(capsys):
    assert cli.main(["quadrature", "--sizes", "20", "40"]) == 0
    out = capsys.readouterr().out
    assert "Bayes-Hermite quadrature vs Monte Carlo" in out
    rows = demo.run(demo.DemoConfig(sample_sizes=(40,)))
    assert rows[0]["bq_std"] < rows[0]["mc_std"] / 5
    assert abs(rows[0]["bq_mean"] - rows[0]["truth"]) < 3 * rows[0]["bq_std"] + 1e-3


def test_no_command_runs_the_main_job(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # the demo's output folder is created before it starts
    seen = {}
    monkeypatch.setattr(cli, "_demo", lambda args: seen.setdefault("args", args) and 0)
    assert cli.main([]) == 0
    assert seen["args"].command == "demo" and seen["args"].runs == 500


def test_threads_apply_during_the_command_only(monkeypatch, tmp_path):
    import torch

    seen = []
    monkeypatch.setattr(cli, "_quadrature", lambda args: seen.append(torch.get_num_threads()) or 0)
    before = torch.get_num_threads()
    assert cli.main(["quadrature"]) == 0
    assert cli.main(["--threads", "2", "quadrature"]) == 0
    assert cli.main(["quadrature", "--threads", "3"]) == 0
    assert seen == [cli.DEFAULT_THREADS, 2, 3]
    assert torch.get_num_threads() == before


def test_commands_show_progress_on_stderr(capsys):
    assert cli.main(["quadrature", "--sizes", "5", "8"]) == 0
    captured = capsys.readouterr()
    assert "100%" in captured.err and "2/2" in captured.err
    assert "Bayes-Hermite quadrature" in captured.out and "100%" not in captured.out
