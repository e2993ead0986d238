"""The log-evidence of a Bayesian logistic regression: BQ, WSABI, Monte Carlo and Sobol QMC.

Run from the repository root on a quiet machine (needs scikit-learn for the data set:
``pip install -e ".[benchmarks]"``)::

    python benchmarks/bench_evidence.py                    # D = 2, 4, 6; 50 repetitions
    python benchmarks/bench_evidence.py --dims 2 --reps 10 # one dimension, fewer repetitions
    python benchmarks/bench_evidence.py --quick            # a smoke run

The model: logistic regression on ``ROWS`` rows (drawn once, seeded) of scikit-learn's breast
cancer data, standardised, with an intercept and ``D - 1`` of its weaker features (the strong
ones separate the classes, and the posterior would collapse onto a ridge), and a standard normal
prior on the ``D`` weights. The evidence is :math:`Z = \\int L(w) \\, N(w; 0, I) \\, dw`.

The reference is importance sampling with a multivariate Student-t proposal (5 degrees of
freedom) at the MAP with 1.5 times the Laplace covariance, ``--reference-samples`` draws; its
standard error (delta method) is printed with it.

Every method sees the likelihood scaled by a constant, ``L(w) / L(w_MAP)``, so that it is of
order one (every method below is equivariant to that scale). At each number ``n`` of evaluations
(a power of two) and for each repetition ``r``:

* ``MC``: the mean of ``L`` at ``n`` draws from the prior (seed ``r``), with a CLT interval;
* ``Sobol``: the mean at ``n`` scrambled Sobol points (``scipy.stats.qmc``, seed ``r``) mapped
  through the normal quantile; no error bar from one scrambling;
* ``BQ RBF``: ``bq.integrate_fitted`` with ``ScaleKernel(RBFKernel(ard_num_dims=D))`` at the same
  Sobol points;
* ``BQ Matern``: the same with a product of one-dimensional Matern-5/2 kernels;
* ``WSABI-L`` and ``WSABI-M``: ``bq.wsabi_integrate`` at the same points (one fit of the warped
  GP serves both);
* ``WSABI-L active``: ``bq.wsabi_adaptive`` chooses the points: 8 draws of the prior, then
  batches of 8 points of largest variance of the warped GP times the squared prior density, a
  refit after each batch; its time is that of the whole run up to ``n``.

It prints, per dimension and ``n``: the median over repetitions of ``|log Z_hat - log Z|``
(a method whose mean is not positive has an infinite error), how often the nominal-90 % interval
of ``Z`` holds the reference, and the median wall time of one estimate (the fit included).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import statistics
import time
import warnings

import gpytorch
import numpy as np
import torch
from scipy import optimize, special, stats
from scipy.stats import qmc
from tqdm import tqdm

import bq
from bq.exceptions import NumericalError, NumericalWarning

F64 = torch.float64
ROWS = 30
#: the intercept and then the weaker features, in this order
FEATURES = (
    "mean texture",
    "mean smoothness",
    "mean symmetry",
    "mean fractal dimension",
    "texture error",
)
PASSIVE = ("MC", "Sobol", "BQ RBF", "BQ Matern", "WSABI-L", "WSABI-M")
ACTIVE = ("WSABI-L active",)
METHODS = PASSIVE + ACTIVE
Z90 = stats.norm.ppf(0.95)


# --- the model ----------------------------------------------------------------------------------
def dataset(dim: int, rows: int = ROWS, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``rows x dim`` design (intercept first) and labels in {-1, +1}."""
    from sklearn.datasets import load_breast_cancer

    data = load_breast_cancer()
    columns = [list(data.feature_names).index(name) for name in FEATURES[: dim - 1]]
    features = data.data[:, columns]
    features = (features - features.mean(0)) / features.std(0)
    pick = np.random.default_rng(seed).choice(len(features), rows, replace=False)
    design = np.concatenate([np.ones((rows, 1)), features[pick]], axis=1)
    return design, 2.0 * data.target[pick] - 1.0


def log_likelihood(w: np.ndarray, design: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """``sum_n log sigmoid(y_n x_n^T w)`` for ``... x D`` weights."""
    margins = labels * (w @ design.T)
    return -np.logaddexp(0.0, -margins).sum(-1)


def laplace(design, labels):
    """MAP and the inverse Hessian of the negative log-posterior there."""
    dim = design.shape[1]

    def objective(w):
        return -log_likelihood(w, design, labels) + 0.5 * w @ w

    def gradient(w):
        p = special.expit(-labels * (design @ w))
        return -(design.T @ (labels * p)) + w

    w = optimize.minimize(objective, np.zeros(dim), jac=gradient, method="BFGS", tol=1e-12).x
    s = special.expit(design @ w)
    hessian = design.T @ (design * (s * (1 - s))[:, None]) + np.eye(dim)
    return w, np.linalg.inv(hessian)


def reference(design, labels, samples: int, seed: int = 2024):
    """``(log Z, standard error)`` by importance sampling with a Student-t proposal."""
    mode, cov = laplace(design, labels)
    proposal = stats.multivariate_t(loc=mode, shape=1.5 * cov, df=5)
    rng = np.random.default_rng(seed)
    log_w = []
    for _ in range(max(1, samples // 200_000)):  # in chunks, to bound memory
        w = proposal.rvs(size=min(samples, 200_000), random_state=rng).reshape(-1, len(mode))
        log_prior = stats.multivariate_normal(np.zeros(len(mode))).logpdf(w)
        log_w.append(log_likelihood(w, design, labels) + log_prior - proposal.logpdf(w))
    log_w = np.concatenate(log_w)
    shift = log_w.max()
    ratios = np.exp(log_w - shift)
    mean = ratios.mean()
    se = ratios.std(ddof=1) / math.sqrt(len(ratios))
    return shift + math.log(mean), se / mean, mode


# --- the estimators -----------------------------------------------------------------------------
def rbf_kernel(dim):
    return gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=dim)).double()


def matern_kernel(dim):
    parts = [gpytorch.kernels.MaternKernel(nu=2.5, active_dims=[d]) for d in range(dim)]
    return gpytorch.kernels.ScaleKernel(gpytorch.kernels.ProductKernel(*parts)).double()


def estimates(f, measure, points, mc_points, methods):
    """``{method: (mean, sd or None, seconds)}`` at one design, for the passive methods."""
    out = {}
    start = time.perf_counter()
    values = f(mc_points)
    sd = float(values.std(ddof=1) / math.sqrt(len(values)))
    out["MC"] = (float(values.mean()), sd, time.perf_counter() - start)
    start = time.perf_counter()
    y = f(points)
    out["Sobol"] = (float(y.mean()), None, time.perf_counter() - start)
    x, yt = torch.as_tensor(points, dtype=F64), torch.as_tensor(y, dtype=F64)
    for name, make in (("BQ RBF", rbf_kernel), ("BQ Matern", matern_kernel)):
        start = time.perf_counter()
        try:
            post = bq.integrate_fitted(make(x.shape[1]), measure, x, yt)
            out[name] = (post.mean.item(), post.stddev.item(), time.perf_counter() - start)
        except NumericalError:
            out[name] = (math.nan, math.nan, time.perf_counter() - start)
    start = time.perf_counter()
    try:
        lin = bq.wsabi_integrate(rbf_kernel(x.shape[1]), measure, x, yt, method="L")
        seconds = time.perf_counter() - start
        out["WSABI-L"] = (lin.mean.item(), lin.stddev.item(), seconds)
        start = time.perf_counter()
        mom = bq.wsabi_integrate(
            lin.kernel, measure, x, yt, method="M", alpha=lin.alpha, fit=False, noise=lin.noise
        )
        out["WSABI-M"] = (mom.mean.item(), mom.stddev.item(), seconds + time.perf_counter() - start)
    except NumericalError:
        out["WSABI-L"] = out["WSABI-M"] = (math.nan, math.nan, time.perf_counter() - start)
    return {name: value for name, value in out.items() if name in methods}


def active_runs(f, measure, sizes, rep):
    """``{n: (mean, sd, seconds)}`` along one run of ``bq.wsabi_adaptive`` (WSABI-L)."""
    record, start = {}, time.perf_counter()

    def callback(n, post):
        if n in sizes:
            record[n] = (post.mean.item(), post.stddev.item(), time.perf_counter() - start)

    def f_torch(w):
        return torch.as_tensor(f(w.numpy()), dtype=F64)

    with contextlib.suppress(NumericalError):  # a failed run: infinite error, not covered
        bq.wsabi_adaptive(
            f_torch,
            rbf_kernel(measure.dim),
            measure,
            num_initial=8,
            budget=max(sizes),
            batch_size=8,
            generator=torch.Generator().manual_seed(rep),
            callback=callback,
        )
    return {n: record.get(n, (math.nan, math.nan, time.perf_counter() - start)) for n in sizes}


def log_error(mean: float, exact_scaled: float) -> float:
    if not mean > 0:  # a non-positive (or failed) estimate of a positive integral
        return math.inf
    return abs(math.log(mean) - math.log(exact_scaled))


def run_dimension(dim, sizes, reps, reference_samples, methods):
    design, labels = dataset(dim)
    log_z, se, mode = reference(design, labels, reference_samples)
    log_scale = float(log_likelihood(mode, design, labels))
    exact_scaled = math.exp(log_z - log_scale)

    def f(w):
        return np.exp(log_likelihood(np.asarray(w), design, labels) - log_scale)

    measure = bq.measures.GaussianMeasure(torch.zeros(dim, dtype=F64), 1.0)
    table = {n: {m: [] for m in methods} for n in sizes}

    def record(n, method, mean, sd, seconds):
        covered = None
        if sd is not None:
            covered = bool(abs(mean - exact_scaled) <= Z90 * sd) if sd == sd else False
        table[n][method].append((log_error(mean, exact_scaled), covered, seconds))

    passive = [m for m in methods if m in PASSIVE]
    for rep in tqdm(range(reps), desc=f"D = {dim}", leave=False):
        sobol = qmc.Sobol(d=dim, scramble=True, seed=rep)
        for n in sizes if passive else ():
            sobol.reset()
            u = sobol.random_base2(int(math.log2(n)))
            points = stats.norm.ppf(u)
            mc_points = np.random.default_rng(10_000 + rep).standard_normal((n, dim))
            for method, value in estimates(f, measure, points, mc_points, passive).items():
                record(n, method, *value)
        if "WSABI-L active" in methods:
            for n, value in active_runs(f, measure, sizes, rep).items():
                record(n, "WSABI-L active", *value)
    return {"log_z": log_z, "se": se, "table": table}


def summary(result, dim, reps, methods):
    lines = [
        f"D = {dim}: log Z = {result['log_z']:.5f} (importance-sampling s.e. {result['se']:.1e}); "
        f"{reps} repetitions",
        "| n | " + " | ".join(methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    rows = {}
    for n, by_method in result["table"].items():
        cells, rows[n] = [], {}
        for method in methods:
            runs = by_method[method]
            error = statistics.median(r[0] for r in runs)
            flags = [r[1] for r in runs if r[1] is not None]
            cover = sum(flags) / len(flags) if flags else None
            seconds = statistics.median(r[2] for r in runs)
            text = f"{error:.2g}" if math.isfinite(error) else "inf"
            if cover is not None:
                text += f" ({100 * cover:.0f} %)"
            cells.append(f"{text}, {seconds * 1e3:.0f} ms" if seconds > 5e-3 else text)
            rows[n][method] = {"median_log_error": error, "coverage_90": cover, "seconds": seconds}
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines), rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dims", type=int, nargs="+", default=[2, 4, 6])
    parser.add_argument("--sizes", type=int, nargs="+", default=[16, 32, 64, 128])
    parser.add_argument("--reps", type=int, default=50)
    parser.add_argument("--reference-samples", type=int, default=10_000_000)
    parser.add_argument(
        "--methods",
        nargs="+",
        default=list(METHODS),
        choices=METHODS,
        metavar="METHOD",
        help=f"a subset of: {', '.join(METHODS)}",
    )
    parser.add_argument("--out", help="write the summary as JSON to this file")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    if args.quick:
        args.dims, args.sizes, args.reps, args.reference_samples = [2], [16, 32], 2, 200_000
    for n in args.sizes:
        if n < 4 or n & (n - 1):
            parser.error(f"--sizes must be powers of two (Sobol points), got {n}")
    torch.set_num_threads(1)
    warnings.simplefilter("ignore", NumericalWarning)  # jitter on near-duplicate fits
    report = {}
    print(
        "median |log Z_hat - log Z| (coverage of the nominal-90 % interval), median time per "
        f"estimate; breast cancer, {ROWS} rows, one torch thread"
    )
    for dim in args.dims:
        methods = [m for m in METHODS if m in args.methods]
        result = run_dimension(dim, args.sizes, args.reps, args.reference_samples, methods)
        text, rows = summary(result, dim, args.reps, methods)
        print(text, flush=True)
        report[dim] = {"log_z": result["log_z"], "se": result["se"], "rows": rows}
    if args.out:
        with open(args.out, "w") as handle:
            json.dump(report, handle, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
