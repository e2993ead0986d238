"""Independent numpy/scipy references for the closed forms (written from the textbook identities,
not from the library's code).

RBF under a Gaussian measure uses the Gaussian convolution identity
``exp(-|x - t|^2_L / 2) = (2 pi)^(D/2) |L|^(1/2) N(x; t, L)``, so
``Z(x) = s^2 (2 pi)^(D/2) |L|^(1/2) N(x; mu, L + S)`` and ``Z0 = s^2 (2 pi)^(D/2) |L|^(1/2)
N(0; 0, L + 2 S)``. Boxes use scipy quadrature.
"""

from __future__ import annotations

import numpy as np
from scipy import integrate as spi
from scipy import stats


def rbf(x1: np.ndarray, x2: np.ndarray, lengthscales, outputscale: float = 1.0) -> np.ndarray:
    ell = np.broadcast_to(np.asarray(lengthscales, float), (x1.shape[-1],))
    diff = (x1[:, None, :] - x2[None, :, :]) / ell
    return outputscale * np.exp(-0.5 * (diff**2).sum(-1))


def gaussian_embedding(x, mean, cov, lengthscales, outputscale=1.0):
    """Z at x (M,), Z0 for RBF under N(mean, cov) (cov full)."""
    d = len(mean)
    lam = np.diag(np.broadcast_to(np.asarray(lengthscales, float), (d,)) ** 2)
    const = outputscale * (2 * np.pi) ** (d / 2) * np.sqrt(np.linalg.det(lam))
    z = const * stats.multivariate_normal(mean, lam + cov).pdf(x).reshape(-1)
    z0 = const * stats.multivariate_normal(np.zeros(d), lam + 2 * cov).pdf(np.zeros(d))
    return z, float(z0)


def box_embedding_quad(x, lower, upper, lengthscales, outputscale=1.0):
    """Z at x and Z0 for RBF under Lebesgue measure on a 1-D or 2-D box, by scipy quadrature."""
    d = len(lower)
    ell = np.broadcast_to(np.asarray(lengthscales, float), (d,))

    def k(a, b):
        return outputscale * np.exp(-0.5 * (((np.asarray(a) - np.asarray(b)) / ell) ** 2).sum())

    if d == 1:
        z = [spi.quad(lambda t, p=p: k(p, [t]), lower[0], upper[0], epsabs=1e-13)[0] for p in x]
        z0 = spi.dblquad(
            lambda s, t: k([s], [t]), lower[0], upper[0], lower[0], upper[0], epsabs=1e-12
        )[0]
    elif d == 2:
        z = [
            spi.dblquad(
                lambda t2, t1, p=p: k(p, [t1, t2]),
                lower[0],
                upper[0],
                lower[1],
                upper[1],
                epsabs=1e-12,
            )[0]
            for p in x
        ]
        # Z0 factorises per coordinate for the RBF kernel; each factor by 2-D quadrature.
        z0 = outputscale
        for j in range(2):
            z0 *= spi.dblquad(
                lambda s, t, j=j: np.exp(-0.5 * ((s - t) / ell[j]) ** 2),
                lower[j],
                upper[j],
                lower[j],
                upper[j],
                epsabs=1e-12,
            )[0]
    else:
        raise ValueError("quadrature reference supports D = 1, 2")
    return np.asarray(z), float(z0)


def posterior(gram, noise, z, z0, y):
    """Dense posterior mean and variance of a scalar integral."""
    a = gram + noise
    c_z = np.linalg.solve(a, z)
    return float(y @ c_z), float(z0 - z @ c_z)
