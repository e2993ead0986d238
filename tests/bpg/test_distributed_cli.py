"""``bpg train --workers N`` on a local 2-CPU Ray: the same history.json for any N."""

from __future__ import annotations

import json

import pytest

from bpg import cli


@pytest.fixture(scope="module", autouse=True)
def _ray(local_ray):
    return local_ray


def test_bpg_train_writes_the_same_history_for_any_number_of_workers(tmp_path, capsys):
    texts = []
    for flags in (["--workers", "0"], ["--workers", "2"], ["--async-envs", "3"]):
        out = tmp_path / "".join(flags).strip("-")
        argv = ["train", "--task", "CartPole-v1", "--estimator", "mc-baseline", "--updates", "3"]
        argv += ["--sample-size", "4", "--hidden", "8", *flags]
        assert cli.main([*argv, "--out", str(out)]) == 0
        texts.append((out / "history.json").read_text())
        run = json.loads((out / "run.json").read_text())
        assert run["argv"] == [*argv, "--out", str(out)]
    assert texts[0] == texts[1] == texts[2]
    history = json.loads(texts[0])
    assert history["config"]["num_updates"] == 3 and "workers" not in history["config"]
    assert len(history["curves"]["MC-baseline"]["return"]) == 3
    capsys.readouterr()
