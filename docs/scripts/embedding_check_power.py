"""Size and power of ``bq.testing.check_embedding`` over many seeds, for every registered pair.

For each example of each registered embedding and each seed, the check runs once; the same draws
then judge the correct closed forms (all must pass) and the forms with ``Z`` or ``Z0`` multiplied
by 1.05 (all must fail). A wrong ``Z`` is what ``check_embedding`` would see if ``kernel_mean``
returned ``1.05 Z``: the Monte Carlo of ``Z0`` through ``Z`` scales with it. Where a form is
identically zero (the Fisher kernel under the score law), scaling changes nothing, and 5 % of its
natural scale is added instead (``0.05 sqrt(k(x, x) E k(s, s))`` for ``Z``, ``0.05 E k(s, s)``
for ``Z0``).

    python docs/scripts/embedding_check_power.py --seeds 200
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch
from linear_operator import to_dense

import bq
from bq.embeddings import registered_embeddings


def variants(check: bq.testing.EmbeddingCheck, kernel, measure, s: torch.Tensor):
    """The correct check and the checks of the two wrong forms, on the same draws."""
    z_zero = bool((check.z == 0).all())
    z0_zero = bool((check.z0 == 0).all())
    if z_zero:
        kxx = to_dense(kernel(check.x, check.x, diag=True)).double()
        kss = to_dense(kernel(s, s, diag=True)).double().mean(-1)
        shift = 0.05 * (kxx * kss.unsqueeze(-1)).sqrt().unsqueeze(-1)
        wrong_z = dataclasses.replace(check, z=check.z + shift.to(check.z))
    else:
        wrong_z = dataclasses.replace(check, z=1.05 * check.z, z0_of_z=1.05 * check.z0_of_z)
    if z0_zero:
        kss = to_dense(kernel(s, s, diag=True)).double().mean(-1)
        wrong_z0 = dataclasses.replace(check, z0=check.z0 + 0.05 * kss[..., None, None])
    else:
        wrong_z0 = dataclasses.replace(check, z0=1.05 * check.z0)
    return check, wrong_z, wrong_z0


def worst(check: bq.testing.EmbeddingCheck) -> float:
    return max(
        float(check.z_error.max()), float(check.z0_error.max()), float(check.z0_of_z_error.max())
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=200)
    parser.add_argument("--num-samples", type=int, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    kwargs = {} if args.num_samples is None else {"num_samples": args.num_samples}
    print(
        f"{'pair':36s} {'correct passed':>15s} {'1.05 Z failed':>14s} {'1.05 Z0 failed':>15s}"
        f" {'max |err| correct':>18s} {'min |err| wrong Z':>18s} {'min |err| wrong Z0':>19s}"
    )
    start = time.perf_counter()
    bad = 0
    for embedding in registered_embeddings():
        for index, (kernel, measure) in enumerate(embedding.examples()):
            name = f"{type(embedding).__name__}-{index}"
            counts = [0, 0, 0]
            worst_correct, least_z, least_z0 = 0.0, float("inf"), float("inf")
            for seed in range(args.seeds):
                gen = torch.Generator().manual_seed(seed)
                check = bq.testing.check_embedding(
                    kernel, measure, generator=gen, raise_on_failure=False, **kwargs
                )
                s = measure.sample(1000, generator=torch.Generator().manual_seed(10_000 + seed))
                correct, wrong_z, wrong_z0 = variants(check, kernel, measure, s)
                counts[0] += correct.passed
                counts[1] += not wrong_z.passed
                counts[2] += not wrong_z0.passed
                worst_correct = max(worst_correct, worst(correct) / correct.num_sigmas)
                least_z = min(least_z, worst(wrong_z) / wrong_z.num_sigmas)
                least_z0 = min(least_z0, worst(wrong_z0) / wrong_z0.num_sigmas)
            n = args.seeds
            bad += (counts[0] < n) + (counts[1] < n) + (counts[2] < n)
            print(
                f"{name:36s} {counts[0]:>9d}/{n:<5d} {counts[1]:>8d}/{n:<5d}"
                f" {counts[2]:>9d}/{n:<5d} {worst_correct:>18.2f} {least_z:>18.2f}"
                f" {least_z0:>19.2f}",
                flush=True,
            )
    print(f"(errors in units of the tolerance; {time.perf_counter() - start:.0f} s)")
    print("all as required" if bad == 0 else f"{bad} rows short of their seeds")


if __name__ == "__main__":
    main()
