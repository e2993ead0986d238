"""Scale targets of issue 8: the estimators and low-rank BQ against plain numpy/scipy formulas.

Run from the repository root on a quiet machine::

    python benchmarks/bench_pg_scale.py                          # every section, full sizes
    python benchmarks/bench_pg_scale.py --quick                  # small sizes: a smoke run
    python benchmarks/bench_pg_scale.py --sections paths overhead --threads 2 --json out.json

Each measured case runs in a fresh subprocess of this script (a hidden ``--case`` option) that
builds the inputs, then runs the library once and the reference once, each while watching the
peak resident memory (``/proc/self/clear_refs`` reset, ``VmHWM`` minus ``VmRSS`` before the call:
the "extra" memory), and then times each as the best of k further calls (the measured call is
the warm-up). Everything runs under ``torch.no_grad()`` with ``torch.set_num_threads(--threads)``
(default 1, the shipped ``bpg`` default), and the BLAS threads of numpy are limited the same way
(``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``, ``MKL_NUM_THREADS`` are set before numpy is
imported). A subprocess may not grow its address space by more than ``--max-extra-memory`` GB
(default 6): a case that would swamp a shared machine fails with a memory error instead. A case
that fails prints its error and the others go on; each section can be run on its own.

Sections (full sizes; ``--quick`` shrinks them):

``dense``
    ``bq.pg.Model1(fisher=G, noise=...)`` built and run on ``n = 1000`` parameters and
    ``M = 1000`` paths (``G = A A^T / n + I``, a random SPD matrix with condition number < 5;
    standard normal scores and returns, seeded), with a fixed noise ``1e-2`` and with the default
    fitted noise. Reference: the kernel-space formula in numpy/scipy, ``K = (1 + U G^-1 U^T)^2``
    with ``G^-1`` through ``cho_solve``, ``z = 1 + diag(U G^-1 U^T)``, ``Z0 = 1 + n``,
    ``C = (K + s2 I)^-1`` by Cholesky, ``mean_j = (R u_j)^T C z``, ``var = Z0 - z^T C z``; for the
    fitted noise one eigen-decomposition of ``K`` and the marginal-likelihood grid of
    ``bq.fit_feature_scale_and_noise`` (61 ratios from 1e-8 to 1e4 of the features' mean square
    ``mean(diag K) / r``, ``r = (n + 1)(n + 2) / 2``; ``y`` divided by its root mean square;
    relative zero eigenvalues and near-ties as there). Targets: within 2x of numpy, at most
    1.5 GB extra.
``diag``
    Models 1 and 2 with ``fisher=DiagLinearOperator(d)``, ``n = 20000``, ``M = 400``, fixed and
    fitted noise, mean and variance only. Reference: the same kernel-space formulas with the
    diagonal (Model 2: ``K = U diag(1/d) U^T``, ``mean = U^T C R``,
    ``var = d - sum((L^-1 U)^2)``). Target: at most 1 GB extra, which also shows that no
    ``n x n`` matrix is formed (one is 3.2 GB).
``nystrom``
    ``bq.integrate(NystromKernel(ScaleKernel(RBFKernel(ard_num_dims=2)), Z), N(0, I), x, y,
    noise=1e-4)``, lengthscale 1, ``N = 2e5`` points from ``N(0, I_2)``, ``m = 300`` inducing
    points (a seeded random subset), ``y = sum_d sin(x_d + 1/2)`` (the phase makes the integral
    nonzero, about 0.58, so that a relative difference of the means is meaningful; with
    ``sin(x_d)`` it is exactly 0). Reference: subset of regressors in weight space, in chunks of
    the points, ``phi = L^-1 K_ZX``, ``a = L^-1 z_Z`` (the closed-form Gaussian kernel mean),
    ``mean = a^T (I + phi phi^T / s2)^-1 phi y / s2``, ``var = a^T (I + phi phi^T / s2)^-1 a``.
    ``K_ZZ`` of 300 random points is numerically singular, so its Cholesky factor gets jitter as
    in ``bq._linalg.cholesky`` (1e-10 of the mean diagonal, ten times more per failed try); the
    jitter then makes ``L`` ill-conditioned (about 1e5), and the agreement tolerance is 1e-6.
    Targets: within 2x of numpy, at most 1 GB extra.
``paths``
    ``n = 2``, ``M = 1e5`` and ``1e6`` bandit paths (``a ~ N(0, 1)``, ``u = (a, a^2 - 1)``,
    ``G = diag(1, 2)``, ``R = a + a^2 + 0.1 eps``): ``estimate`` of ``MonteCarlo`` against a bare
    ``R @ U`` in torch, and of Models 1 and 2 (default fitted noise, and ``noise=1e-2``)
    against ``MonteCarlo`` in the same process. Targets: Model 1 at most 3x MonteCarlo,
    MonteCarlo at most 3x the bare pass.
``overhead``
    ``n = 2``, ``M = 10, 100, 1000``: the median time of ``estimate`` (an estimator built once)
    over ``--calls`` calls, for each estimator, minus the median time of a bare numpy version of
    the same formula on the same data (weight space: ``r = 6`` or ``2`` features, the grid fit
    for the fitted noise). The difference is the fixed part of the call (checks, dispatch,
    tensor bookkeeping) beyond the arithmetic. Target: at most 0.5 ms. Both answers agree to
    1e-8.

Every case also checks that the library and the reference agree: the largest absolute
difference over the components divided by the largest magnitude of the reference, on the mean
and on the variance (1e-8; 1e-6 for the Nystrom case). The script prints a table of the cases
and a summary with one row per target (measured, limit, met), and with ``--json PATH`` writes the
numbers as JSON.
"""

from __future__ import annotations

import argparse
import os
import sys


def _threads_from_argv(argv: list[str]) -> int:
    """``--threads`` from the command line, read before numpy and torch are imported."""
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--threads", type=int, default=1)
    known, _ = parser.parse_known_args(argv)
    return max(known.threads, 1)


THREADS = _threads_from_argv(sys.argv[1:])
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = str(THREADS)

import gc  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402
import scipy  # noqa: E402
import scipy.linalg as sla  # noqa: E402
import torch  # noqa: E402
from scipy.spatial.distance import cdist  # noqa: E402

import bq  # noqa: E402

SECTIONS = ("dense", "diag", "nystrom", "paths", "overhead")
RESULT_MARK = "@@bench_pg_scale result@@ "
GB = 1e9
RTOL = 1e-8
NYSTROM_RTOL = 1e-6
FLOOR_NOISE = 1e-8  # the estimators' smallest fitted noise (``floor_noise``)
EPS = float(np.finfo(np.float64).eps)
RCOND_FACTOR = 10.0  # bq.validation.RCOND_FACTOR
TIE_RTOL = 1e-9  # bq.fitting.TIE_RTOL


# --------------------------------------------------------------------------------------------
# cases


def case_list(sections: list[str], quick: bool) -> list[dict]:
    """The measured cases of ``sections``: ``section``, ``label``, ``params`` and ``targets``
    (``(kind, limit)`` pairs: ``ratio``, ``library_extra_gb``, ``agree``, ``overhead_ms``)."""
    cases = []
    if "dense" in sections:
        n, m = (40, 200) if quick else (1000, 1000)
        for noise in (1e-2, None):
            cases.append(
                {
                    "section": "dense",
                    "label": f"Model1 n={n} M={m} {_noise_label(noise)}",
                    "params": {"n": n, "M": m, "noise": noise},
                    "targets": [("ratio", 2.0), ("library_extra_gb", 1.5), ("agree", RTOL)],
                }
            )
    if "diag" in sections:
        n, m = (2000, 100) if quick else (20000, 400)
        for model in (1, 2):
            for noise in (1e-2, None):
                cases.append(
                    {
                        "section": "diag",
                        "label": f"Model{model} n={n} M={m} {_noise_label(noise)}",
                        "params": {"n": n, "M": m, "model": model, "noise": noise},
                        "targets": [("library_extra_gb", 1.0), ("agree", RTOL)],
                    }
                )
    if "nystrom" in sections:
        big_n, m = (20000, 50) if quick else (200000, 300)
        cases.append(
            {
                "section": "nystrom",
                "label": f"integrate N={big_n} m={m}",
                "params": {"N": big_n, "m": m, "noise": 1e-4},
                "targets": [("ratio", 2.0), ("library_extra_gb", 1.0), ("agree", NYSTROM_RTOL)],
            }
        )
    if "paths" in sections:
        for m in (10**4, 10**5) if quick else (10**5, 10**6):
            cases.append(
                {
                    "section": "paths",
                    "label": f"MonteCarlo M={m} vs R @ U",
                    "params": {"M": m, "estimator": "MonteCarlo"},
                    "targets": [("ratio", 3.0), ("agree", RTOL)],
                }
            )
            for model in ("Model1", "Model2"):
                for noise in (None, 1e-2):
                    cases.append(
                        {
                            "section": "paths",
                            "label": f"{model} M={m} {_noise_label(noise)} vs MonteCarlo",
                            "params": {"M": m, "estimator": model, "noise": noise},
                            "targets": [("ratio", 3.0)] if model == "Model1" else [],
                        }
                    )
    if "overhead" in sections:
        for m in (10, 100, 1000):
            cases.append(
                {
                    "section": "overhead",
                    "label": f"M={m}",
                    "params": {"M": m},
                    "targets": [("overhead_ms", 0.5), ("agree", RTOL)],
                }
            )
    return cases


def _noise_label(noise: float | None) -> str:
    return "fitted noise" if noise is None else f"noise={noise:g}"


# --------------------------------------------------------------------------------------------
# measurement (in the subprocess)


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise OSError(f"no {field} in /proc/self/status")


def peak_memory(fn: Callable[[], object]) -> tuple[float | None, object, float]:
    """``fn()``'s extra peak resident memory in bytes (``None``: the peak cannot be reset), its
    result and its wall time."""
    gc.collect()
    try:
        with open("/proc/self/clear_refs", "w") as handle:
            handle.write("5")
        before = _status_kb("VmRSS")
    except OSError:
        before = None
    start = time.perf_counter()
    out = fn()
    seconds = time.perf_counter() - start
    extra = None if before is None else float(_status_kb("VmHWM") - before) * 1024
    return extra, out, seconds


def best_of(fn: Callable[[], object], repeats: int) -> float:
    """Best wall time of ``repeats`` calls (the caller has warmed ``fn`` up)."""
    times = []
    for _ in range(max(repeats, 1)):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def median_of(fn: Callable[[], object], calls: int) -> float:
    """Median wall time of ``calls`` calls after a few warm-up calls."""
    for _ in range(3):
        fn()
    times = []
    for _ in range(max(calls, 1)):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _error(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}".replace("\n", " ")[:400]


def rel_diff(a, b) -> float:
    """``max |a - b| / max |b|`` over the components (``inf`` on a shape mismatch)."""
    a, b = np.asarray(a, dtype=np.float64).reshape(-1), np.asarray(b, dtype=np.float64)
    b = np.broadcast_to(b.reshape(-1), a.shape) if b.size == 1 else b.reshape(-1)
    if a.shape != b.shape:
        return math.inf
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def compare_posteriors(lib, ref, tol: float) -> dict:
    """Agreement of ``(mean, variance)`` pairs."""
    diff_mean, diff_var = rel_diff(lib[0], ref[0]), rel_diff(lib[1], ref[1])
    return {
        "diff_mean": diff_mean,
        "diff_variance": diff_var,
        "tolerance": tol,
        "agree": bool(max(diff_mean, diff_var) <= tol),
    }


def measure_pair(
    library: Callable[[], object],
    reference: Callable[[], object],
    compare: Callable[[object, object], dict] | None,
    repeats: int,
) -> dict:
    """Extra peak memory and best time of the library and the reference, and their agreement.

    Each runs once as a warm-up (its warnings are kept), once under the memory watch (timed
    too) and ``repeats - 1`` more times; the time is the best of the last ``repeats`` calls.
    """
    row: dict = {}
    outs = {}
    for key, fn in (("library", library), ("reference", reference)):
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                fn()
            if caught:
                row[f"{key}_warnings"] = sorted({str(w.message) for w in caught})[:3]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                row[f"{key}_extra_bytes"], outs[key], first = peak_memory(fn)
                row[f"{key}_s"] = min(first, best_of(fn, repeats - 1)) if repeats > 1 else first
        except Exception as exc:  # a failing part is reported, the others go on
            row[f"{key}_error"] = _error(exc)
            outs.pop(key, None)
        gc.collect()
    if compare is not None and len(outs) == 2:
        try:
            row.update(compare(outs["library"], outs["reference"]))
        except Exception as exc:
            row["compare_error"] = _error(exc)
    return row


def _posterior(post) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance of a posterior as numpy copies (forces lazy ones to evaluate)."""
    mean = post.mean.detach().cpu().numpy().copy()
    variance = post.variance.detach().cpu().numpy().copy()
    return mean, variance


# --------------------------------------------------------------------------------------------
# numpy references


def grid_fit(lam, kept, proj2, rest, m: int, d: int) -> tuple[float, float]:
    """The grid search of ``bq.fit_feature_scale_and_noise`` on standardised quantities:
    eigenvalues ``lam`` (those ``kept``), squared projections ``proj2`` of ``y`` on their
    eigenvectors (summed over outputs, already divided by ``lam`` in weight space), the squared
    residual ``rest`` outside their span. Returns the standardised ``(rho, scale)``."""
    grid = np.logspace(-8, 4, 61)
    lam_k, proj2_k = lam[kept], proj2[kept]
    missing = max(m - int(kept.sum()), 0)
    denom = lam_k[None, :] + grid[:, None]
    quad = (proj2_k[None, :] / denom).sum(1) + rest / grid
    scale = quad / (m * d)
    log_det = d * (np.log(denom).sum(1) + missing * np.log(grid))
    neg_log_lik = 0.5 * (m * d * np.log(scale) + log_det)
    tol = TIE_RTOL * (m * d + np.abs(neg_log_lik).max())
    best = int(np.argmax(neg_log_lik <= neg_log_lik.min() + tol))
    return float(grid[best]), float(scale[best])


def fit_kernel_space(lam, vecs, y, unit_phi2: float, r: int) -> tuple[float, float]:
    """``(rho, scale)`` in the data's units from the eigen-decomposition ``lam, vecs`` of the
    ``M x M`` Gram matrix ``K``, ``y`` (``M x d``), the features' mean square
    ``unit_phi2 = mean(diag K) / r`` and the feature dimension ``r``."""
    m, d = y.shape
    unit_y2 = float(np.mean(y**2))
    lam_s = lam / unit_phi2
    ys = y / math.sqrt(unit_y2)
    kept = lam_s / np.abs(lam_s).max() > RCOND_FACTOR * max(m, r) * EPS
    b = vecs.T @ ys  # M x d
    proj2 = (b**2).sum(1)
    total = float((ys**2).sum())
    if kept.all():
        rest = 0.0  # the eigenvectors span R^M: the residual is round-off
    else:
        resid = ys - vecs[:, kept] @ b[kept]
        rest = float((resid**2).sum())
        rest = 0.0 if rest <= RCOND_FACTOR * max(m, r) * EPS * total else rest
    rho, scale = grid_fit(lam_s, kept, proj2, rest, m, d)
    return max(rho * unit_phi2, FLOOR_NOISE), scale * unit_y2 / unit_phi2


def fit_weight_space(phi, y) -> tuple[float, float, np.ndarray, np.ndarray]:
    """``(rho, scale, lam, vecs)`` for explicit ``M x r`` features (eigen-decomposition of the
    ``r x r`` matrix ``phi^T phi``, returned in the data's units)."""
    m, r = phi.shape
    d = y.shape[1]
    unit_phi2 = float(np.mean(phi**2))
    unit_y2 = float(np.mean(y**2))
    lam, vecs = np.linalg.eigh(phi.T @ phi)
    lam_s = lam / unit_phi2
    ys = y / math.sqrt(unit_y2)
    kept = lam_s / np.abs(lam_s).max() > RCOND_FACTOR * max(m, r) * EPS
    safe = np.where(kept, lam_s, 1.0)
    b = vecs.T @ (phi.T @ ys) / math.sqrt(unit_phi2)  # r x d
    coef = np.where(kept[:, None], b / safe[:, None], 0.0)
    resid = ys - phi @ (vecs @ coef) / math.sqrt(unit_phi2)
    total = float((ys**2).sum())
    rest = float((resid**2).sum())
    rest = 0.0 if rest <= RCOND_FACTOR * max(m, r) * EPS * total else rest
    proj2 = np.where(kept, (b**2).sum(1) / safe, 0.0)
    rho, scale = grid_fit(lam_s, kept, proj2, rest, m, d)
    return max(rho * unit_phi2, FLOOR_NOISE), scale * unit_y2 / unit_phi2, lam, vecs


def np_model1_kernel_space(gram, z, scores, returns, noise, r: int):
    """Model 1 from its ``M x M`` Gram matrix ``gram`` (overwritten) and ``z``: (mean, variance)."""
    n = scores.shape[1]
    z0 = 1.0 + n
    if noise is not None:
        gram[np.diag_indices_from(gram)] += noise
        factor = sla.cho_factor(gram, lower=True, overwrite_a=True, check_finite=False)
        w = sla.cho_solve(factor, z, check_finite=False)
        return scores.T @ (returns * w), np.full(n, z0 - z @ w)
    unit_phi2 = float(np.trace(gram)) / gram.shape[0] / r
    lam, vecs = sla.eigh(gram, overwrite_a=True, check_finite=False)
    rho, scale = fit_kernel_space(lam, vecs, returns[:, None] * scores, unit_phi2, r)
    w = vecs @ ((vecs.T @ z) / (lam + rho))
    return scores.T @ (returns * w), np.full(n, scale * (z0 - z @ w))


def np_model1_dense(fisher, scores, returns, noise):
    """Model 1 with a dense Fisher matrix, in kernel space (numpy/scipy)."""
    n = scores.shape[1]
    factor = sla.cho_factor(fisher, lower=True, check_finite=False)
    gram = scores @ sla.cho_solve(factor, scores.T, check_finite=False)  # U G^-1 U^T
    z = 1.0 + np.diag(gram).copy()
    gram += 1.0
    gram *= gram
    return np_model1_kernel_space(gram, z, scores, returns, noise, (n + 1) * (n + 2) // 2)


def np_model1_diag(diag, scores, returns, noise):
    """Model 1 with a diagonal Fisher matrix ``diag(d)``, in kernel space."""
    n = scores.shape[1]
    gram = (scores / diag) @ scores.T
    z = 1.0 + np.diag(gram).copy()
    gram += 1.0
    gram *= gram
    return np_model1_kernel_space(gram, z, scores, returns, noise, (n + 1) * (n + 2) // 2)


def np_model2_diag(diag, scores, returns, noise):
    """Model 2 with a diagonal Fisher matrix ``diag(d)``, in kernel space."""
    m, n = scores.shape
    gram = (scores / diag) @ scores.T
    if noise is not None:
        gram[np.diag_indices_from(gram)] += noise
        chol = sla.cholesky(gram, lower=True, overwrite_a=True, check_finite=False)
        mean = scores.T @ sla.cho_solve((chol, True), returns, check_finite=False)
        half = sla.solve_triangular(chol, scores, lower=True, check_finite=False)  # L^-1 U
        return mean, diag - (half**2).sum(0)
    unit_phi2 = float(np.trace(gram)) / m / n
    lam, vecs = sla.eigh(gram, overwrite_a=True, check_finite=False)
    rho, scale = fit_kernel_space(lam, vecs, returns[:, None], unit_phi2, n)
    proj = vecs.T @ scores  # M x n
    mean = proj.T @ ((vecs.T @ returns) / (lam + rho))
    return mean, scale * (diag - ((proj**2) / (lam + rho)[:, None]).sum(0))


def quadratic_features(w):
    """``(1, sqrt2 w_i, w_i^2, sqrt2 w_i w_j (i < j))``, as ``QuadraticFisherKernel``'s."""
    n = w.shape[1]
    rows, cols = np.triu_indices(n, 1)
    return np.hstack(
        [
            np.ones((w.shape[0], 1)),
            math.sqrt(2.0) * w,
            w**2,
            math.sqrt(2.0) * w[:, rows] * w[:, cols],
        ]
    )


def np_weight_posterior(phi, y, feature_mean, noise, prior_var_scale=1.0, eig=None):
    """Weight-space posterior of the integral for features ``phi`` (``M x r``), outputs ``y``
    (``M x d``) and feature means ``feature_mean`` (``r x c``): mean (``c x d``) and variance
    (``c``): ``A^T (phi^T phi + s2 I)^-1 phi^T y`` and ``s2 diag(A^T (phi^T phi + s2 I)^-1 A)``."""
    if eig is None:
        precision = phi.T @ phi
        precision[np.diag_indices_from(precision)] += noise
        factor = sla.cho_factor(precision, lower=True, check_finite=False)
        sol = sla.cho_solve(factor, np.hstack([phi.T @ y, feature_mean]), check_finite=False)
    else:
        lam, vecs = eig
        rhs = vecs.T @ np.hstack([phi.T @ y, feature_mean])
        sol = vecs @ (rhs / (lam + noise)[:, None])
    d = y.shape[1]
    mean = feature_mean.T @ sol[:, :d]
    var = noise * (feature_mean * sol[:, d:]).sum(0)
    return mean, prior_var_scale * var


def np_small(estimator: str, noise, fisher_diag, scores, returns):
    """Bare numpy versions of the estimators for small ``n`` (weight space): (mean, variance)."""
    m, n = scores.shape
    if estimator == "MonteCarlo":
        terms = returns[:, None] * scores
        mean = terms.mean(0)
        centred = terms - mean
        return mean, (centred**2).sum(0) / ((m - 1) * m)
    root = np.sqrt(fisher_diag)
    w = scores / root
    if estimator == "Model1":
        phi = quadratic_features(w)
        a = np.zeros((phi.shape[1], 1))
        a[0, 0] = 1.0
        a[1 + n : 1 + 2 * n, 0] = 1.0  # E[1] = 1, E[w_i^2] = 1, the rest 0
        y = returns[:, None] * scores
    else:
        phi, a, y = w, np.diag(root), returns[:, None]
    if noise is not None:
        mean, var = np_weight_posterior(phi, y, a, noise)
    else:
        rho, scale, lam, vecs = fit_weight_space(phi, y)
        mean, var = np_weight_posterior(phi, y, a, rho, scale, eig=(lam, vecs))
    if estimator == "Model1":
        return mean.reshape(-1), np.full(n, var[0])
    return mean.reshape(-1), var


def _jittered_cholesky(matrix):
    """Lower Cholesky factor with the jitter escalation of ``bq._linalg.cholesky``."""
    try:
        return np.linalg.cholesky(matrix)
    except np.linalg.LinAlgError:
        pass
    scale = float(np.abs(np.diag(matrix)).mean())
    eye = np.eye(matrix.shape[0])
    for tries in range(6):
        try:
            return np.linalg.cholesky(matrix + 1e-10 * scale * 10**tries * eye)
        except np.linalg.LinAlgError:
            continue
    raise np.linalg.LinAlgError("K_ZZ is not positive definite even with jitter")


def np_nystrom(x, inducing, y, noise, chunk: int = 20000):
    """Subset-of-regressors posterior of ``int f dN(0, I)`` with a unit RBF kernel (lengthscale
    1) on ``inducing`` points, in weight space, in chunks of the points: (mean, variance)."""
    m, dim = inducing.shape
    chol = _jittered_cholesky(np.exp(-0.5 * cdist(inducing, inducing, "sqeuclidean")))
    # kernel mean of the RBF under N(0, I): prod_d (l^2 / (l^2 + 1))^(1/2) exp(-z^2 / (2 (l^2+1)))
    z_ind = 0.5 ** (dim / 2) * np.exp(-0.25 * (inducing**2).sum(1))
    a = sla.solve_triangular(chol, z_ind, lower=True, check_finite=False)
    gram = np.zeros((m, m))
    rhs = np.zeros(m)
    for start in range(0, x.shape[0], chunk):
        k_zx = np.exp(-0.5 * cdist(inducing, x[start : start + chunk], "sqeuclidean"))
        phi = sla.solve_triangular(chol, k_zx, lower=True, overwrite_b=True, check_finite=False)
        gram += phi @ phi.T
        rhs += phi @ y[start : start + chunk]
    gram /= noise
    gram[np.diag_indices_from(gram)] += 1.0
    factor = sla.cho_factor(gram, lower=True, overwrite_a=True, check_finite=False)
    sol = sla.cho_solve(factor, np.column_stack([rhs / noise, a]), check_finite=False)
    return np.array([a @ sol[:, 0]]), np.array([a @ sol[:, 1]])


# --------------------------------------------------------------------------------------------
# sections (in the subprocess)


def _make_estimator(name: str, fisher, noise):
    if name == "MonteCarlo":
        return bq.pg.MonteCarlo()
    if name == "Model2":  # the references are the papers' kernel (no constant): bias=0
        return bq.pg.Model2(fisher=fisher, noise=noise, bias=0.0, noise_model="homoscedastic")
    return getattr(bq.pg, name)(fisher=fisher, noise=noise)


def run_dense(case: dict, repeats: int, calls: int) -> list[dict]:
    p = case["params"]
    n, m, noise = p["n"], p["M"], p["noise"]
    rng = np.random.default_rng(0)
    mat = rng.standard_normal((n, n))
    fisher = mat @ mat.T / n + np.eye(n)
    scores = rng.standard_normal((m, n))
    returns = rng.standard_normal(m)
    del mat
    fisher_t, scores_t, returns_t = map(torch.from_numpy, (fisher, scores, returns))

    def library():
        est = bq.pg.Model1(fisher=fisher_t, noise=noise, noise_model="homoscedastic")
        return _posterior(est.estimate(scores_t, returns_t))

    def reference():
        return np_model1_dense(fisher, scores, returns, noise)

    tol = case["targets"][-1][1]
    return [measure_pair(library, reference, lambda a, b: compare_posteriors(a, b, tol), repeats)]


def run_diag(case: dict, repeats: int, calls: int) -> list[dict]:
    from linear_operator.operators import DiagLinearOperator

    p = case["params"]
    n, m, noise, model = p["n"], p["M"], p["noise"], p["model"]
    rng = np.random.default_rng(1)
    diag = rng.uniform(0.5, 2.0, n)
    scores = rng.standard_normal((m, n))
    returns = rng.standard_normal(m)
    diag_t, scores_t, returns_t = map(torch.from_numpy, (diag, scores, returns))
    estimator = bq.pg.Model1 if model == 1 else bq.pg.Model2
    reference_fn = np_model1_diag if model == 1 else np_model2_diag

    extra = {} if model == 1 else {"bias": 0.0}  # the reference is the papers' kernel

    def library():
        est = estimator(fisher=DiagLinearOperator(diag_t), noise=noise, **extra)
        return _posterior(est.estimate(scores_t, returns_t))

    def reference():
        return reference_fn(diag, scores, returns, noise)

    tol = case["targets"][-1][1]
    return [measure_pair(library, reference, lambda a, b: compare_posteriors(a, b, tol), repeats)]


def run_nystrom(case: dict, repeats: int, calls: int) -> list[dict]:
    import gpytorch

    p = case["params"]
    big_n, m, noise = p["N"], p["m"], p["noise"]
    generator = torch.Generator().manual_seed(0)
    x_t = torch.randn(big_n, 2, dtype=torch.float64, generator=generator)
    inducing_t = x_t[torch.randperm(big_n, generator=generator)[:m]].clone()
    y_t = torch.sin(x_t + 0.5).sum(-1)
    x, inducing, y = x_t.numpy(), inducing_t.numpy(), y_t.numpy()
    base = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=2)).double()
    base.base_kernel.lengthscale = torch.ones(2, dtype=torch.float64)
    base.outputscale = 1.0
    base.requires_grad_(False)
    measure = bq.measures.GaussianMeasure(
        torch.zeros(2, dtype=torch.float64), torch.ones(2, dtype=torch.float64)
    )

    def library():
        kernel = bq.kernels.NystromKernel(base, inducing_t)
        return _posterior(bq.integrate(kernel, measure, x_t, y_t, noise=noise))

    def reference():
        return np_nystrom(x, inducing, y, noise)

    tol = case["targets"][-1][1]
    return [measure_pair(library, reference, lambda a, b: compare_posteriors(a, b, tol), repeats)]


def bandit_paths(m: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Scores ``(a, a^2 - 1)``, returns ``a + a^2 + 0.1 eps`` of ``m`` bandit paths and ``G``."""
    generator = torch.Generator().manual_seed(0)
    a = torch.randn(m, dtype=torch.float64, generator=generator)
    eps = torch.randn(m, dtype=torch.float64, generator=generator)
    scores = torch.stack([a, a.square() - 1], -1)
    returns = a + a.square() + 0.1 * eps
    return scores, returns, torch.diag(torch.tensor([1.0, 2.0], dtype=torch.float64))


def run_paths(case: dict, repeats: int, calls: int) -> list[dict]:
    p = case["params"]
    scores, returns, fisher = bandit_paths(p["M"])
    name = p["estimator"]
    mc = bq.pg.MonteCarlo()
    est = _make_estimator(name, fisher, p.get("noise"))

    def library():
        return _posterior(est.estimate(scores, returns))

    if name == "MonteCarlo":

        def reference():
            return returns @ scores

        def compare(lib, ref):
            diff = rel_diff(lib[0], ref.numpy() / p["M"])
            return {"diff_mean": diff, "tolerance": RTOL, "agree": bool(diff <= RTOL)}

        return [measure_pair(library, reference, compare, repeats)]

    def reference():
        return _posterior(mc.estimate(scores, returns))

    return [measure_pair(library, reference, None, repeats)]


def run_overhead(case: dict, repeats: int, calls: int) -> list[dict]:
    m = case["params"]["M"]
    scores_t, returns_t, fisher_t = bandit_paths(m)
    scores, returns = scores_t.numpy(), returns_t.numpy()
    fisher_diag = np.array([1.0, 2.0])
    rows = []
    for name, noise in (
        ("MonteCarlo", None),
        ("Model1", None),
        ("Model1", 1e-2),
        ("Model2", None),
        ("Model2", 1e-2),
    ):
        label = name if name == "MonteCarlo" else f"{name} {_noise_label(noise)}"
        row: dict = {"label": f"{label} M={m}"}
        try:
            est = _make_estimator(name, fisher_t, noise)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                lib = _posterior(est.estimate(scores_t, returns_t))
                row["library_s"] = median_of(
                    lambda est=est: est.estimate(scores_t, returns_t), calls
                )
        except Exception as exc:
            row["library_error"] = _error(exc)
            lib = None
        ref = np_small(name, noise, fisher_diag, scores, returns)
        row["reference_s"] = median_of(
            lambda name=name, noise=noise: np_small(name, noise, fisher_diag, scores, returns),
            calls,
        )
        if lib is not None:
            row.update(compare_posteriors(lib, ref, RTOL))
            row["overhead_ms"] = 1e3 * (row["library_s"] - row["reference_s"])
        rows.append(row)
    return rows


RUNNERS = {
    "dense": run_dense,
    "diag": run_diag,
    "nystrom": run_nystrom,
    "paths": run_paths,
    "overhead": run_overhead,
}


def child(case: dict, repeats: int, calls: int, max_extra_gb: float) -> None:
    """Run one case in this (fresh) process and print its rows as one JSON line."""
    torch.set_num_threads(THREADS)
    if max_extra_gb > 0:
        limit = _status_kb("VmSize") * 1024 + int(max_extra_gb * GB)
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    try:
        with torch.no_grad():
            rows = RUNNERS[case["section"]](case, repeats, calls)
    except Exception as exc:  # inputs that cannot be built: the case fails as a whole
        rows = [{"error": _error(exc)}]
    print(RESULT_MARK + json.dumps(rows), flush=True)


# --------------------------------------------------------------------------------------------
# the parent: run the cases, print the tables


def run_in_subprocess(case: dict, args: argparse.Namespace) -> list[dict]:
    repeats = args.repeats if args.repeats is not None else (5 if case["section"] == "paths" else 3)
    command = [
        sys.executable,
        os.path.abspath(__file__),
        "--threads",
        str(THREADS),
        "--case",
        json.dumps(case),
        "--repeats",
        str(repeats),
        "--calls",
        str(args.calls if args.calls is not None else (50 if args.quick else 200)),
        "--max-extra-memory",
        str(args.max_extra_memory),
    ]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=args.timeout)
    except subprocess.TimeoutExpired:
        return [{"error": f"timed out after {args.timeout} s"}]
    for line in done.stdout.splitlines():
        if line.startswith(RESULT_MARK):
            return json.loads(line[len(RESULT_MARK) :])
    tail = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
    hint = " (over the --max-extra-memory guard?)" if args.max_extra_memory > 0 else ""
    return [{"error": f"subprocess exited with {done.returncode}{hint}: {tail}"[:400]}]


def _fmt(value, spec: str, missing: str = "-") -> str:
    return missing if value is None else format(value, spec)


def _mb(value) -> str:
    return "n/a" if value is None else f"{max(value, 0.0) / 1e6:.0f}"


def measured(row: dict, kind: str):
    """The value a target of ``kind`` is judged on, or ``None`` when it is missing."""
    if kind == "ratio":
        if "library_s" in row and "reference_s" in row:
            return row["library_s"] / row["reference_s"]
        return None
    if kind == "library_extra_gb":
        value = row.get("library_extra_bytes")
        return None if value is None else value / GB
    if kind == "agree":
        diffs = [row[k] for k in ("diff_mean", "diff_variance") if k in row]
        return max(diffs) if diffs else None
    if kind == "overhead_ms":
        return row.get("overhead_ms")
    raise ValueError(kind)


TARGET_NAMES = {
    "ratio": "time / reference",
    "library_extra_gb": "extra peak memory (GB)",
    "agree": "max relative difference",
    "overhead_ms": "fixed overhead (ms)",
}


def print_environment() -> dict:
    load = os.getloadavg()
    env = {
        "machine": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "threads": THREADS,
        "load_before": load[0],
    }
    print(
        f"{env['machine']}, {env['cores']} cores, Python {env['python']}, torch {env['torch']}, "
        f"numpy {env['numpy']}, scipy {env['scipy']}; {THREADS} thread(s); "
        f"load average {load[0]:.2f}"
    )
    return env


def error_text(row: dict) -> str:
    parts = [
        f"{key.split('_')[0]}: {row[key]}" for key in row if key.endswith("error") and row[key]
    ]
    parts += [f"warning: {w}" for w in row.get("library_warnings", [])[:1]]
    return "; ".join(parts)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--sections",
        nargs="+",
        choices=SECTIONS,
        default=list(SECTIONS),
        metavar="NAME",
        help=f"sections to run, of {', '.join(SECTIONS)} (default: all)",
    )
    parser.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    parser.add_argument(
        "--threads", type=int, default=1, help="torch and BLAS threads (default: 1)"
    )
    parser.add_argument(
        "--repeats", type=int, help="timed calls per case, best taken (default 3; paths 5)"
    )
    parser.add_argument(
        "--calls", type=int, help="calls per overhead median (default 200; 50 with --quick)"
    )
    parser.add_argument(
        "--max-extra-memory",
        type=float,
        default=6.0,
        metavar="GB",
        help="address space a case may add before it fails (default 6; 0: no limit)",
    )
    parser.add_argument(
        "--timeout", type=float, default=1800.0, help="seconds per case (default 1800)"
    )
    parser.add_argument("--json", metavar="PATH", help="write the numbers as JSON to PATH")
    parser.add_argument("--case", help=argparse.SUPPRESS)  # internal: run one case
    args = parser.parse_args(argv)

    if args.case is not None:
        child(json.loads(args.case), args.repeats or 3, args.calls or 200, args.max_extra_memory)
        return

    env = print_environment()
    if args.quick:
        print("--quick: smaller sizes than the targets are set for; a smoke run, not a measurement")
    rows = []
    print()
    print(
        "| section | case | library (s) | reference (s) | ratio | library extra (MB) "
        "| reference extra (MB) | rel diff mean | rel diff variance | notes |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for case in case_list(args.sections, args.quick):
        for sub in run_in_subprocess(case, args):
            row = {
                "section": case["section"],
                "label": sub.pop("label", case["label"]),
                "params": case["params"],
                "targets": case["targets"],
                **sub,
            }
            rows.append(row)
            ratio = measured(row, "ratio")
            lib_s, ref_s = row.get("library_s"), row.get("reference_s")
            if case["section"] == "overhead":
                lib_s = None if lib_s is None else lib_s * 1e3
                ref_s = None if ref_s is None else ref_s * 1e3
                times = f"{_fmt(lib_s, '.3f')} ms | {_fmt(ref_s, '.3f')} ms"
                notes = f"overhead {_fmt(row.get('overhead_ms'), '.3f')} ms"
            else:
                times = f"{_fmt(lib_s, '.4g')} | {_fmt(ref_s, '.4g')}"
                notes = ""
            notes = "; ".join(filter(None, [notes, error_text(row)]))
            print(
                f"| {row['section']} | {row['label']} | {times} | {_fmt(ratio, '.2f')} "
                f"| {_mb(row.get('library_extra_bytes'))} "
                f"| {_mb(row.get('reference_extra_bytes'))} "
                f"| {_fmt(row.get('diff_mean'), '.1e')} | {_fmt(row.get('diff_variance'), '.1e')} "
                f"| {notes} |",
                flush=True,
            )

    summary = []
    for row in rows:
        for kind, limit in row["targets"]:
            value = measured(row, kind)
            summary.append(
                {
                    "target": f"{row['section']} {row['label']}: {TARGET_NAMES[kind]}",
                    "measured": value,
                    "limit": limit,
                    "met": value is not None and value <= limit,
                }
            )
    print("\nTargets:\n")
    print("| target | measured | limit | met |")
    print("|---|---|---|---|")
    for item in summary:
        spec = ".1e" if "relative" in item["target"] else ".3g"
        print(
            f"| {item['target']} | {_fmt(item['measured'], spec, 'failed')} "
            f"| <= {item['limit']:g} | {'yes' if item['met'] else 'no'} |"
        )
    met = sum(item["met"] for item in summary)
    env["load_after"] = os.getloadavg()[0]
    print(f"\n{met} of {len(summary)} targets met; load average {env['load_after']:.2f} after")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump({"environment": env, "rows": rows, "targets": summary}, handle, indent=1)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
