"""Where the gradient posteriors' overconfidence comes from, on the journal's LQR.

Prints three measurements behind ``docs/calibration.md``:

1. the returns' tails and the residuals of Models 1 and 2's function classes on 2e5 paths: how
   their variance grows with the whitened score norm |w|^2 (heteroscedasticity), their kurtosis;
2. per-component coverage of nominal-90 % intervals of the default (homoscedastic) and the
   heteroscedastic estimators: the posterior standard deviation against the actual one;
3. the candidates that were rejected, on the same repetitions: the plug-in scale replaced by a
   Student-t quantile alone; a Student-t likelihood (per-path scales, variational EM); and, as a
   frequentist yardstick, the least-squares estimator with the leverage-corrected sandwich
   variance (HC3);
4. the held-out check of the chosen fixes (heteroscedastic and sandwich): nominal-90 % coverage
   and MSE on LQR policies that played no part in choosing them.

Run: ``python docs/scripts/calibration_diagnosis.py`` (about a minute on two cores).
"""

from __future__ import annotations

import argparse
import itertools

import torch
from scipy.stats import t as student_t

import bq
import policies
import tasks
from bq.kernels.fisher import quadratic_features

Z90 = 1.6448536269514722


def features(scores, fisher, model):
    """Whitened features of Model 1 (quadratic) or Model 2 (c = n) and their mean ``a``."""
    chol = torch.linalg.cholesky(fisher)
    w = torch.linalg.solve_triangular(chol, scores.mT, upper=False).mT
    n = scores.shape[-1]
    if model == 1:
        phi = quadratic_features(w)
        a = torch.zeros(phi.shape[-1], 1, dtype=phi.dtype)
        a[0], a[1 + n : 1 + 2 * n] = 1.0, 1.0
        return w, phi, a
    phi = torch.cat([torch.full_like(w[..., :1], float(n) ** 0.5), w], -1)
    return w, phi, torch.cat([torch.zeros(1, n, dtype=w.dtype), chol.mT], 0)


def residual_structure(task, policy, fisher, generator):
    paths = tasks.rollout(task, policy, 200_000, generator=generator)
    scores, returns = paths.scores.detach(), paths.returns.detach()
    centred = returns - returns.mean()
    kurtosis = (centred**4).mean() / (centred**2).mean() ** 2
    print(f"returns: mean {returns.mean():.1f}, std {returns.std():.1f}, kurtosis {kurtosis:.1f}")
    for model in (2, 1):
        w, phi, _ = features(scores, fisher, model)
        q = w.square().sum(-1)
        edges = torch.quantile(q, torch.tensor([0, 0.25, 0.5, 0.75, 0.9, 0.99, 1.0], dtype=q.dtype))
        ys = [returns] if model == 2 else [returns * scores[:, j] for j in range(2)]
        for j, y in enumerate(ys):
            beta = torch.linalg.lstsq(phi, y[:, None]).solution[:, 0]
            e = y - phi @ beta
            cells = []
            for lo, hi in itertools.pairwise(edges):
                inside = (q >= lo) & (q <= hi)
                cells.append(f"{(e[inside] ** 2).mean().item():.3g}")
            kurt = (e**4).mean() / (e**2).mean() ** 2
            label = "Model 2 (R)" if model == 2 else f"Model 1 (R u_{j + 1})"
            print(
                f"  {label}: residual kurtosis {kurt:.0f}; mean squared residual by |w|^2 "
                f"quantile (0-25-50-75-90-99-100 %): {', '.join(cells)}"
            )


def covered(mean, var, exact, q=Z90):
    return ((mean - exact).abs() <= q * var.sqrt()).double().mean(0)


def student_t_likelihood(phi, y, a, nu=4.0, iterations=30):
    """A Student-t likelihood by variational EM: per-path precisions ``lam``, fitted scale and
    ratio; returns the Gaussian posterior of the integral ``a^T beta``."""
    lam = torch.ones_like(y)
    grid = torch.logspace(-8, 4, 61, dtype=y.dtype)
    m = y.shape[-1]
    for _ in range(iterations):
        p, yw = phi * lam.sqrt()[..., None], y * lam.sqrt()
        ev, vec = torch.linalg.eigh(p.mT @ p)
        ev = ev.clamp_min(0)
        b = (vec.mT @ (p.mT @ yw[..., None]))[..., 0]
        total = yw.square().sum(-1)
        quad = (total - (b * b / (ev + grid[:, None, None])).sum(-1)) / grid[:, None]
        logdet = (ev + grid[:, None, None]).log().sum(-1) + (m - ev.shape[-1]) * grid[:, None].log()
        nll = 0.5 * (m * (quad / m).log() + logdet) - 0.5 * lam.log().sum(-1)
        best = nll.argmin(0)
        rho = grid[best]
        scale = quad.gather(0, best[None])[0] / m
        f = 1.0 / (ev + rho[:, None])
        beta = (vec @ (f * b)[..., None])[..., 0]
        cov = (vec * (f * rho[:, None] * scale[:, None])[..., None, :]) @ vec.mT
        e2 = (y - (phi @ beta[..., None])[..., 0]) ** 2 + ((phi @ cov) * phi).sum(-1)
        lam = (nu + 1) / (nu + e2 / (scale * rho)[:, None])
    return (a.mT @ beta[..., None])[..., 0], (a.mT @ cov @ a).diagonal(dim1=-2, dim2=-1)


def hc3(phi, y, a):
    """Least squares with the leverage-corrected sandwich variance."""
    gram = phi.mT @ phi
    coef = torch.linalg.solve(gram, a.expand(*gram.shape[:-2], *a.shape))  # batch x r x k
    influence = phi @ coef  # batch x M x k
    beta = torch.linalg.solve(gram, phi.mT @ y[..., None])[..., 0]
    e = y - (phi @ beta[..., None])[..., 0]
    leverage = (phi * torch.linalg.solve(gram, phi.mT).mT).sum(-1)
    e_loo = e / (1 - leverage).clamp_min(1e-6)
    return (a.mT @ beta[..., None])[..., 0], (influence.square() * e_loo.square()[..., None]).sum(
        -2
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=1500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    task, policy = tasks.LQR(), policies.LinearGaussianPolicy(gain=-0.2, std=1.0)
    fisher = task.fisher_information(policy).detach()
    exact = task.gradient(policy).detach()
    print("1. Tails and heteroscedasticity (2e5 paths)")
    residual_structure(task, policy, fisher, torch.Generator().manual_seed(args.seed + 1))
    generator = torch.Generator().manual_seed(args.seed)
    print(f"\n2.-3. Nominal-90 % coverage per component (gain, std), {args.runs} repetitions")
    for m in (10, 20, 50, 100):
        paths = tasks.rollout(task, policy, m, generator=generator, batch_shape=(args.runs,))
        scores, returns = paths.scores.detach(), paths.returns.detach()
        rows = {}
        for name, est in {
            "Model 1": bq.pg.Model1(fisher, noise_model="homoscedastic"),
            "Model 1 heteroscedastic": bq.pg.Model1(fisher, noise_model="heteroscedastic"),
            "Model 2": bq.pg.Model2(fisher, noise_model="homoscedastic"),
            "Model 2 heteroscedastic": bq.pg.Model2(fisher, noise_model="heteroscedastic"),
        }.items():
            post = est.estimate(scores, returns)
            lower, upper = post.interval(0.9)
            inside = ((lower <= exact) & (exact <= upper)).double().mean(0)
            ratio = (post.mean - exact).std(0) / post.variance.mean(0).sqrt()
            rows[name] = (
                f"{inside[0]:.0%}/{inside[1]:.0%} "
                f"(actual/posterior sd {ratio[0]:.2f}/{ratio[1]:.2f})"
            )
            if name == "Model 2":  # the plug-in scale replaced by a t quantile alone
                q = student_t.ppf(0.95, m)  # the t_M quantile on the plug-in variance
                rows["Model 2 + t quantile only"] = (
                    f"{covered(post.mean, post.variance, exact, q).mean():.0%}"
                )
        _, phi, a = features(scores, fisher, 2)
        t_mean = torch.stack(
            [student_t_likelihood(phi, returns, a[:, j : j + 1])[0][..., 0] for j in range(2)], -1
        )
        t_var = torch.stack(
            [student_t_likelihood(phi, returns, a[:, j : j + 1])[1][..., 0] for j in range(2)], -1
        )
        rows["Model 2, Student-t likelihood (nu = 4)"] = (
            f"{covered(t_mean, t_var, exact).mean():.0%}"
        )
        h_mean, h_var = hc3(phi, returns, a)
        rows["least squares + HC3 (Model 2's features)"] = (
            f"{covered(h_mean, h_var, exact).mean():.0%}"
        )
        _, phi1, a1 = features(scores, fisher, 1)
        parts = [hc3(phi1, returns * scores[..., j], a1) for j in range(2)]
        h_mean = torch.stack([p[0][..., 0] for p in parts], -1)
        h_var = torch.stack([p[1][..., 0] for p in parts], -1)
        rows["least squares + HC3 (Model 1's features)"] = (
            f"{covered(h_mean, h_var, exact).mean():.0%}"
        )
        print(f"M = {m}:")
        for name, cell in rows.items():
            print(f"  {name}: {cell}")
    held_out(task, args.seed + 1)


def held_out(task, seed, runs=600):
    print(f"\n4. Held-out LQR policies: nominal-90 % coverage (MSE), {runs} repetitions")
    for gain, std in ((-0.5, 0.5), (-1.0, 0.3), (-0.1, 2.0)):
        policy = policies.LinearGaussianPolicy(gain=gain, std=std)
        fisher = task.fisher_information(policy).detach()
        exact = task.gradient(policy).detach()
        generator = torch.Generator().manual_seed(seed)
        estimators = {
            "Model 1": bq.pg.Model1(fisher, noise_model="homoscedastic"),
            "Model 1 het.": bq.pg.Model1(fisher, noise_model="heteroscedastic"),
            "Model 2": bq.pg.Model2(fisher, noise_model="homoscedastic"),
            "Model 2 het.": bq.pg.Model2(fisher, noise_model="heteroscedastic"),
            "Model 1 sandwich": bq.pg.Model1(fisher, noise_model="sandwich"),
            "Model 2 sandwich": bq.pg.Model2(fisher, noise_model="sandwich"),
            "Monte Carlo": bq.pg.MonteCarlo(fisher),
        }
        print(f"gain {gain}, std {std}:")
        for m in (10, 20, 50, 100):
            paths = tasks.rollout(task, policy, m, generator=generator, batch_shape=(runs,))
            cells = []
            for name, est in estimators.items():
                post = est.estimate(paths.scores.detach(), paths.returns.detach())
                lower, upper = post.interval(0.9)
                rate = ((lower <= exact) & (exact <= upper)).double().mean().item()
                mse = (post.mean - exact).square().sum(-1).mean().item()
                cells.append(f"{name} {rate:.0%} ({mse:.3g})")
            print(f"  M = {m}: " + " | ".join(cells))


if __name__ == "__main__":
    main()
