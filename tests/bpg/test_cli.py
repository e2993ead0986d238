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


def test_no_command_runs_the_main_job(monkeypatch):
    seen = {}
    monkeypatch.setattr(cli, "_demo", lambda args: seen.setdefault("args", args) and 0)
    assert cli.main([]) == 0
    assert seen["args"].command == "demo" and seen["args"].runs == 500
