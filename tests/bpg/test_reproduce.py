"""The reproductions of the journal's gradient experiments (small runs here; full ones are slow)."""

from __future__ import annotations

import json

import pytest

from bpg import cli
from bpg import gradient_experiments as exp


def test_table2_small(tmp_path):
    out = exp.table2(exp.Table2Config(runs=500))
    rows = out["results"]["r(a) = a"]
    assert rows["exact"] == [1.0, 0.0]
    assert rows["Model 1(10)"]["std"][0] < rows["MC(10)"]["std"][0] / 10
    assert "| r(a) = a^2 | Model 2(100) |" in exp.format_table2(out)


def test_figure1_small():
    out = exp.figure1(exp.Figure1Config(runs=400, sample_sizes=(5, 20, 60), chunk=150))
    for m in ("5", "20", "60"):
        assert out["curves"]["Model 1"][m]["mse"] < out["curves"]["MC"][m]["mse"]
    assert set(out["curves"]) == {"MC", "Model 1", "Model 2"}


def test_cli_writes_json_and_figure(tmp_path, capsys):
    assert cli.main(["reproduce", "fig1", "--runs", "50", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "fig1.json").read_text())
    assert data["config"]["runs"] == 50 and (tmp_path / "fig1.png").stat().st_size > 10_000
    assert "fig1:" in capsys.readouterr().out
    assert cli.main(["reproduce", "fig1", "--runs", "0"]) == 2


# --- the acceptance criteria at full size (python -m pytest -m slow) ---------------------------
@pytest.mark.slow
def test_table2_bq_standard_deviations_are_no_larger_than_the_journals():
    out = exp.table2(exp.Table2Config(runs=10_000))
    for reward, rows in out["results"].items():
        journal = out["journal"][reward]
        for m in (10, 100):
            ours = rows[f"Model 1({m})"]["std"]
            theirs = [s for _, s in journal[f"BQ({m})"]]
            assert all(a <= b for a, b in zip(ours, theirs, strict=True)), (reward, m, ours)
            mc, mc_journal = rows[f"MC({m})"]["std"], [s for _, s in journal[f"MC({m})"]]
            # MC's standard deviation over 10^4 runs is itself uncertain by a few per cent
            assert all(abs(a - b) / b < 0.12 for a, b in zip(mc, mc_journal, strict=True))


@pytest.mark.slow
def test_figure1_acceptance():
    out = exp.figure1(exp.Figure1Config(runs=10_000))
    curves = out["curves"]
    for m in map(str, out["config"]["sample_sizes"]):
        assert curves["Model 1"][m]["mse"] < curves["MC"][m]["mse"]
        assert curves["Model 2"][m]["mse"] < curves["MC"][m]["mse"]
    assert curves["MC"]["100"]["mse"] / curves["Model 1"]["100"]["mse"] >= 30
