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
    assert "| r(a) = a^2 | Model 2 (c = n)(100) |" in exp.format_table2(out)
    # r = a^2 = 1 + u_2: the papers' kernel treats the constant 1 as noise and is biased at M = 10
    # (1.04 over 10^4 runs, std 0.84 over runs: 500 runs put the mean within 0.2 of it); the
    # default constant c = n absorbs it and is exact to round-off
    quad = out["results"]["r(a) = a^2"]
    assert quad["Model 2(10)"]["mean"][1] < 1.5
    assert abs(quad["Model 2 (c = n)(10)"]["mean"][1] - 2.0) < 1e-6
    assert quad["Model 2 (c = n)(10)"]["std"][1] < 1e-6


def test_figure1_small():
    out = exp.figure1(exp.Figure1Config(runs=400, sample_sizes=(5, 20, 60), chunk=150))
    for m in ("5", "20", "60"):
        assert out["curves"]["Model 1"][m]["mse"] < out["curves"]["MC"][m]["mse"]
    assert set(out["curves"]) == {"MC", "Model 1", "Model 2", "Model 2 (c = n)"}
    assert "MC / Model 2 (c = n)" in exp.format_figure1(out)


def test_cli_writes_json_and_figure(tmp_path, capsys):
    assert cli.main(["reproduce", "fig1", "--runs", "50", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "fig1.json").read_text())
    assert data["config"]["runs"] == 50 and (tmp_path / "fig1.png").stat().st_size > 10_000
    assert set(data["curves"]) == {"MC", "Model 1", "Model 2", "Model 2 (c = n)"}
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
            # the default Model 2 (c = n): exact for both rewards, to round-off
            default = rows[f"Model 2 (c = n)({m})"]
            pairs = zip(default["mean"], rows["exact"], strict=True)
            assert all(abs(a - b) < 1e-6 for a, b in pairs)
            assert all(s < 1e-6 for s in default["std"])


@pytest.mark.slow
def test_figure1_acceptance():
    out = exp.figure1(exp.Figure1Config(runs=10_000))
    curves = out["curves"]
    for m in map(str, out["config"]["sample_sizes"]):
        assert curves["Model 1"][m]["mse"] < curves["MC"][m]["mse"]
        assert curves["Model 2"][m]["mse"] < curves["MC"][m]["mse"]
        # the default constant c = n: at least 20x below Monte Carlo at every M (26x at M = 5,
        # 43-48x from M = 10 in docs/policy_gradient.md), and below the papers' Model 2
        assert curves["Model 2 (c = n)"][m]["mse"] < curves["MC"][m]["mse"] / 20
        assert curves["Model 2 (c = n)"][m]["mse"] < curves["Model 2"][m]["mse"]
    assert curves["MC"]["100"]["mse"] / curves["Model 1"]["100"]["mse"] >= 30


def test_ctrl_c_on_gym_train_exits_130_like_every_experiment(tmp_path, monkeypatch, capsys):
    """gym_train ends early with a record marked interrupted (bq.pg.optimize keeps the updates
    done); the experiment then writes nothing, as any other interrupted one."""
    from bpg import gym_experiments as gym

    monkeypatch.setattr(gym, "gym_train", lambda config, progress=None: {"interrupted": True})
    argv = ["reproduce", "gym-train", "--env", "CartPole-v1", "--out", str(tmp_path)]
    assert cli.main(argv) == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == "bpg: interrupted"
    assert not (tmp_path / "gym-train.json").exists()
