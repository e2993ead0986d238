"""The calibration reproduction: coverage against the nominal level, small runs."""

from __future__ import annotations

import json

from bpg import calibration, cli


def test_coverage_layout_and_monotone_in_the_level():
    config = calibration.CalibrationConfig(
        runs=200, sample_sizes=(10, 40), levels=(0.5, 0.9, 0.99), setups=("lqr", "bandit")
    )
    out = calibration.run(config)
    assert set(out["coverage"]) == {"lqr", "bandit"}
    for setup, rows in out["coverage"].items():
        assert set(rows) == set(calibration.ESTIMATORS)
        for name, by_m in rows.items():
            for m in ("10", "40"):
                rates = by_m[m]
                assert len(rates) == 3 and rates == sorted(rates), (setup, name, m)
                assert rates[0] >= 0.0 and rates[-1] <= 1.0
    # the span of the default Model 2's features holds the bandit's integrand: exact, covered
    assert out["coverage"]["bandit"]["Model 2"]["10"] == [1.0, 1.0, 1.0]
    lqr = out["coverage"]["lqr"]
    assert lqr["Model 2 (heteroscedastic)"]["40"][1] > lqr["Model 2 (journal's)"]["40"][1]
    assert lqr["Model 2"]["40"][1] > lqr["Model 2 (journal's)"]["40"][1]  # the sandwich default
    table = calibration.format_table(out)
    assert "| Model 2 (heteroscedastic) |" in table and "nominal 90%" in table


def test_cli_writes_json_and_figure(tmp_path, capsys):
    assert cli.main(["reproduce", "calibration", "--runs", "20", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "calibration.json").read_text())
    assert data["runs"] == 20 and data["levels"][0] == 0.5 and data["levels"][-1] == 0.99
    assert (tmp_path / "calibration.png").stat().st_size > 10_000
    assert "calibration:" in capsys.readouterr().out
