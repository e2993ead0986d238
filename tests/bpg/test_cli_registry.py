"""The command line built from its tables: one subcommand per experiment, one table of names,
standard JSON."""

from __future__ import annotations

import json
import math
import re

import pytest

import bq
from bpg import choices, cli, console, gym_experiments, jsonio, reproduce, training, tuning

#: the options every experiment takes
COMMON = {"--help", "--seed", "--out", "--json", "--threads"}


def _refuse_nan(constant: str) -> float:
    raise ValueError(f"not standard JSON: {constant}")


def _strict(text: str):
    """``json.loads`` that refuses ``NaN`` and ``Infinity`` (as ``jq`` and browsers do)."""
    return json.loads(text, parse_constant=_refuse_nan)


def _help(capsys, argv: list[str]) -> str:
    assert cli.main([*argv, "--help"]) == 0
    return capsys.readouterr().out


def test_strict_parser_refuses_nan():
    with pytest.raises(ValueError, match="NaN"):
        _strict('{"stderr": [NaN]}')


def test_one_run_lqr_train_writes_standard_json(tmp_path, capsys):
    argv = ["train", "--runs", "1", "--updates", "3", "--out", str(tmp_path)]
    assert cli.main(argv) == 0
    record = _strict((tmp_path / "history.json").read_text())
    assert record["runs"] == 1 and record["completed"] == 3
    capsys.readouterr()


def test_one_run_gym_train_writes_null_for_the_undefined_standard_error(tmp_path, capsys):
    argv = ["train", "--task", "CartPole-v1", "--hidden", "8", "--estimator", "mc"]
    argv += ["--updates", "2", "--sample-size", "2", "--out", str(tmp_path)]
    assert cli.main(argv) == 0
    text = (tmp_path / "history.json").read_text()
    record = _strict(text)
    grid = record["curves"]["MC"]["grid"]
    assert grid["stderr"] == [None] * len(grid["env_steps"])  # one seed: no standard error
    assert all(math.isfinite(x) for x in grid["return"])
    _strict((tmp_path / "run.json").read_text())
    assert (tmp_path / "learning_curve.png").stat().st_size > 0
    capsys.readouterr()


def test_tune_writes_null_for_a_diverged_grid_point(monkeypatch, tmp_path, capsys):
    best = {"MCPG": {"5": {"rates": [0.01, 0.1], "final_cost": 0.5, "stderr": 0.01}}}
    table = {"MCPG": {"5": {"0.01,0.1": 0.5, "1,1": math.inf}}}
    monkeypatch.setattr(tuning, "tune", lambda config, progress: {"best": best, "table": table})
    curves = {"figure": "tuned", "sample_sizes": [5], "optimum": 0.3067, "runs": 2}
    curves |= {"curves": {"MCPG": {"5": [0.5] * 101}}, "stderr": {"MCPG": {"5": [0.1] * 101}}}
    curves |= {"paths_per_update": {"MCPG": {"5": 5.0}}}
    monkeypatch.setattr(tuning, "evaluate", lambda best, runs, progress: curves)
    path = tmp_path / "tune.json"
    assert cli.main(["tune", "--runs", "2", "--json", str(path)]) == 0
    record = _strict(path.read_text())
    assert record["table"]["MCPG"]["5"] == {"0.01,0.1": 0.5, "1,1": None}
    assert "MCPG M=5: rates [0.01, 0.1], cost 0.5000" in capsys.readouterr().out


def test_gym_train_help_lists_only_its_own_options(capsys):
    text = _help(capsys, ["reproduce", "gym-train"])
    options = set(re.findall(r"(--[a-z-]+)", text))
    assert options == COMMON | set(reproduce.EXPERIMENTS["gym-train"].options)
    for other in ("--runs", "--sample-size", "--reward-noise"):
        assert other not in options


@pytest.mark.parametrize("name", list(reproduce.EXPERIMENTS))
def test_every_experiment_help_lists_exactly_its_options(name, capsys):
    text = _help(capsys, ["reproduce", name])
    assert set(re.findall(r"(--[a-z-]+)", text)) == COMMON | set(
        reproduce.EXPERIMENTS[name].options
    )


def test_every_experiment_is_a_subcommand(capsys):
    text = _help(capsys, ["reproduce"])
    for name, experiment in reproduce.EXPERIMENTS.items():
        assert re.search(rf"^\s+{re.escape(name)}\s", text, flags=re.M), name
        assert experiment.help.split()[0] in text


@pytest.fixture
def no_work(monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError("work started before the command line was checked")

    monkeypatch.setattr(gym_experiments, "gym_train", forbidden)
    monkeypatch.setattr(gym_experiments, "gym_gradient", forbidden)


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (
            ["--reward-noise", "2"],
            "bpg: error: argument --reward-noise: applies to `reproduce noisy` only, not gym-train",
        ),
        (
            ["--sample-size", "5"],
            "bpg: error: argument --sample-size: applies to `reproduce mountain-car` only, not "
            "gym-train",
        ),
        (
            ["--runs", "4"],
            "bpg: error: argument --runs: does not apply to `reproduce gym-train` (use --seeds)",
        ),
        (["--epochs", "3"], "bpg: error: unrecognized arguments: --epochs 3"),
    ],
    ids=["noisy-only", "mountain-car-only", "own-reason", "of-no-experiment"],
)
def test_an_option_of_another_experiment_is_refused_with_status_2(argv, expected, no_work, capsys):
    status = cli.main(["reproduce", "gym-train", "--env", "CartPole-v1", *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and err == [expected]


@pytest.mark.parametrize("argv", [["--out", "x"], ["--runs", "50"], ["--no-plot"], ["--seed", "1"]])
def test_an_option_before_the_experiment_says_where_it_goes(argv, no_work, capsys):
    assert cli.main(["reproduce", *argv, "table2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"bpg: error: argument {argv[0]}: options come after the experiment's name "
        f"(`bpg reproduce EXPERIMENT {argv[0]} ...`; `bpg reproduce EXPERIMENT --help` lists them)"
    ]


def test_options_taken_by_several_experiments_name_them_all(no_work, capsys):
    assert cli.main(["reproduce", "calibration", "--estimators", "mc"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        "bpg: error: argument --estimators: applies to gym-gradient and gym-train only, not "
        "calibration"
    )


def test_threads_before_and_after_the_experiment(monkeypatch, tmp_path):
    seen = []

    def handler(args):
        seen.append((args.experiment, args.threads))
        return 0

    monkeypatch.setattr(reproduce, "run", handler)
    out = ["--out", str(tmp_path)]
    assert cli.main(["--threads", "2", "reproduce", "table2", *out]) == 0
    assert cli.main(["reproduce", "--threads", "3", "fig1", *out]) == 0
    assert cli.main(["reproduce", "noisy", "--threads", "4", *out]) == 0
    assert seen == [("table2", 2), ("fig1", 3), ("noisy", 4)]


def test_experiment_defaults_come_from_the_registry(monkeypatch, tmp_path):
    seen = {}
    monkeypatch.setattr(reproduce, "run", lambda args: seen.setdefault(args.experiment, args) and 0)
    for name in ("table2", "noisy", "mountain-car", "calibration"):
        assert cli.main(["reproduce", name, "--out", str(tmp_path)]) == 0
    assert seen["table2"].runs == 10_000 and not hasattr(seen["table2"], "no_plot")
    assert seen["noisy"].reward_noise == 1.0 and seen["noisy"].no_plot is False
    assert seen["mountain-car"].sample_size == 5 and seen["mountain-car"].runs is None
    assert seen["calibration"].runs is None  # the configuration's own default


# --- one table of names ------------------------------------------------------------------------
def test_the_experiments_and_the_parser_read_one_table_of_names():
    assert tuple(gym_experiments.ESTIMATORS) == tuple(choices.ESTIMATORS) == cli.GYM_ESTIMATORS
    labels = {name: e.label for name, e in choices.ESTIMATORS.items()}
    assert labels == gym_experiments.ESTIMATORS
    assert set(gym_experiments.LEARNING_RATES) == set(choices.ESTIMATORS)
    for name, estimator in choices.ESTIMATORS.items():
        assert isinstance(gym_experiments.make_estimator(name), getattr(bq.pg, estimator.cls))
    assert set(training.ESTIMATORS) == set(choices.LQR_ESTIMATORS) == {"mc", "model1", "model2"}
    assert training.FISHER_SOURCES == choices.FISHER_SOURCES
    for name, update in choices.UPDATES.items():
        assert update.algorithm in training.ALGORITHMS
        assert (
            training.build_algorithm("model1", name).update
            == training.ALGORITHMS[update.algorithm].update
        )


def test_train_offers_the_names_of_the_table(capsys):
    text = " ".join(_help(capsys, ["train"]).split())
    assert "{" + ",".join(choices.ESTIMATORS) + "}" in text
    assert "{" + ",".join([*choices.UPDATES, *choices.GYM_UPDATES]) + "}" in text
    assert "{" + ",".join(choices.FISHER_SOURCES) + "}" in text
    assert "mc-baseline and bac for gym tasks only" in text


# --- standard JSON -------------------------------------------------------------------------------
def test_dumps_refuses_a_stray_nan_and_names_where_it_is():
    assert jsonio.dumps({"a": [1.0, None]}, compact=True) == '{"a":[1.0,null]}'
    with pytest.raises(ValueError, match=r"got nan at curves\.MC\.stderr\[1\]"):
        jsonio.dumps({"curves": {"MC": {"stderr": [0.5, float("nan")]}}})
    with pytest.raises(ValueError, match="got inf at the top"):
        jsonio.dumps(math.inf)


def test_nonfinite_as_null_is_for_records_undefined_by_construction():
    record = {"table": {"0.1,1": math.inf, "0.1,0.1": 0.5}, "rates": (0.1, math.nan), "n": 3}
    assert jsonio.nonfinite_as_null(record) == {
        "table": {"0.1,1": None, "0.1,0.1": 0.5},
        "rates": [0.1, None],
        "n": 3,
    }


def test_write_json_is_atomic_and_returns_the_size(tmp_path):
    path = tmp_path / "out.json"
    assert jsonio.write_json({"x": 1}, path) == path.stat().st_size
    with pytest.raises(ValueError):
        jsonio.write_json({"x": math.nan}, path)
    assert json.loads(path.read_text()) == {"x": 1}  # the earlier file stands
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_a_record_with_non_finite_numbers_is_written_with_null(tmp_path, capsys):
    """A run's results are not lost after the work: NaN and infinity become null, with a note."""
    path = tmp_path / "run.json"
    console.report_json({"cost": [1.0, math.inf], "stderr": math.nan}, path)
    assert json.loads(path.read_text()) == {"cost": [1.0, None], "stderr": None}
    err = capsys.readouterr().err
    assert "non-finite numbers in run.json written as null" in err and "cost[1]" in err


def test_the_table_of_estimators_agrees_with_what_the_classes_declare():
    """bpg.choices names the estimators without importing torch (a fast --help); what it says of
    each must be what the class itself declares (bq.pg.interface)."""
    import bq.pg
    from bq.pg.interface import FisherUse

    for estimator in choices.ESTIMATORS.values():
        cls = getattr(bq.pg, estimator.cls)
        assert estimator.needs_steps == cls.needs_steps, estimator.name
        assert estimator.needs_fisher == (cls.fisher_use is FisherUse.PATHS), estimator.name


def test_every_optimisation_figure_is_an_experiment():
    """bpg reproduce's figures (their help in bpg.reproduce) are bpg's figures, no more."""
    from bpg import optimization_experiments

    assert set(reproduce._FIGURES) == set(optimization_experiments.FIGURES)
    assert set(optimization_experiments.FIGURES) <= set(reproduce.EXPERIMENTS)
