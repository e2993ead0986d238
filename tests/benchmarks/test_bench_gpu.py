"""benchmarks/bench_gpu.py runs every case at a small size (on the CPU, and on CUDA where one is
present) and prints one row per case."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]


def test_every_case_runs_and_prints_its_row(capsys):
    spec = importlib.util.spec_from_file_location("bench_gpu", ROOT / "benchmarks" / "bench_gpu.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    threads = torch.get_num_threads()
    try:
        bench.main(["--size", "200", "--repeats", "1"])
    finally:
        torch.set_num_threads(threads)
    rows = [line.split() for line in capsys.readouterr().out.splitlines()]
    timed = {row[0]: row[1:] for row in rows if row and row[0] in bench.CASES}
    assert set(timed) == set(bench.CASES)
    assert all(float(t.rstrip("s")) > 0 for times in timed.values() for t in times)
