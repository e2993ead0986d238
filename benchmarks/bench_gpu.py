"""Time the main computations on the CPU and, where one is present, on a CUDA device.

Run from the repository root on a quiet machine::

    python benchmarks/bench_gpu.py                  # full sizes: N = 10^4 everywhere
    python benchmarks/bench_gpu.py --quick          # small sizes: a smoke run
    python benchmarks/bench_gpu.py --size 5000 --threads 2 --repeats 3

Cases (each the best of ``--repeats`` calls after one warm-up, float64, under
``torch.no_grad()``, ``torch.set_num_threads(--threads)`` on the CPU):

``integrate``
    ``bq.integrate`` of an RBF GP under a standard Gaussian in 2-D at ``N`` points (the dense
    ``N x N`` Cholesky).
``model1``
    ``bq.pg.Model1`` with a diagonal Fisher on ``n = N`` parameters from 200 paths: the kernel
    space solve (``M x M``) with ``n``-long scores.
``bac``
    One ``bq.pg.BayesianActorCritic`` posterior from ``N`` steps (50 episodes of ``N / 50``
    steps, 4-D states, 64 parameters), with its default sparsification and hyperparameter fit.

On the CUDA device the inputs are made on the CPU with the same seeds and moved, so the cases
compute the same numbers; the time includes a ``torch.cuda.synchronize()``.
"""

from __future__ import annotations

import argparse
import time

import gpytorch
import torch
from linear_operator.operators import DiagLinearOperator

import bq

F64 = torch.float64


def integrate_case(size: int, device: torch.device):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(size, 2, dtype=F64, generator=g)
    y = torch.exp(-0.5 * x[:, 0] ** 2) * torch.cos(2 * x[:, 1])
    kernel = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=2)).double()
    measure = bq.measures.GaussianMeasure(torch.zeros(2, dtype=F64), 1.0).to(device=device)
    kernel, x, y = kernel.to(device), x.to(device), y.to(device)
    return lambda: bq.integrate(kernel, measure, x, y, noise=1e-4).mean


def model1_case(size: int, device: torch.device):
    g = torch.Generator().manual_seed(1)
    scores = torch.randn(200, size, dtype=F64, generator=g).to(device)
    returns = torch.randn(200, dtype=F64, generator=g).to(device)
    fisher = DiagLinearOperator(torch.ones(size, dtype=F64, device=device))
    model = bq.pg.Model1(fisher=fisher, noise=1e-2)
    return lambda: model.estimate(scores, returns).mean


def bac_case(size: int, device: torch.device):
    g = torch.Generator().manual_seed(2)
    episodes, steps = 50, max(size // 50, 2)
    scores = torch.randn(episodes, steps, 64, dtype=F64, generator=g)
    rewards = torch.randn(episodes, steps, dtype=F64, generator=g) + scores[..., 0]
    states = torch.randn(episodes, steps, 4, dtype=F64, generator=g)
    batch = bq.pg.StepBatch(scores.to(device), rewards.to(device), states.to(device))
    estimator = bq.pg.BayesianActorCritic()
    return lambda: estimator.estimate_steps(batch).mean


CASES = {"integrate": integrate_case, "model1": model1_case, "bac": bac_case}


def timed(call, device: torch.device, repeats: int) -> float:
    def once() -> float:
        start = time.perf_counter()
        call()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return time.perf_counter() - start

    once()  # warm-up
    return min(once() for _ in range(repeats))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", type=int, default=10_000, help="N of every case")
    parser.add_argument("--cases", nargs="+", choices=sorted(CASES), default=list(CASES))
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--quick", action="store_true", help="N = 1000, one repeat")
    args = parser.parse_args(argv)
    size, repeats = (1000, 1) if args.quick else (args.size, args.repeats)
    torch.set_num_threads(args.threads)
    devices = [torch.device("cpu")]
    if torch.cuda.is_available():
        devices.append(torch.device("cuda"))
    else:
        print("no CUDA device: CPU only")
    print(f"N = {size}, best of {repeats}, {args.threads} CPU thread(s)")
    print(f"{'case':>10} " + " ".join(f"{d.type:>10}" for d in devices))
    with torch.no_grad():
        for name in args.cases:
            times = [timed(CASES[name](size, d), d, repeats) for d in devices]
            print(f"{name:>10} " + " ".join(f"{t:>9.3f}s" for t in times))


if __name__ == "__main__":
    main()
