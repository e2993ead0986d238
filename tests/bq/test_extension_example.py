"""The worked extension of docs/extending.md: the ``KnownRatio`` noise model.

The page's ``python`` block and ``docs/examples/noise_model_example.py`` hold the same code (checked
here), so the code a reader copies is the code tested against its closed form.
"""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

import pytest
import scipy.stats
import torch

import bq

ROOT = Path(__file__).resolve().parents[2]
MODULE = ROOT / "docs" / "examples" / "noise_model_example.py"
PAGE = ROOT / "docs" / "extending.md"
MARKER = "# --- the block of docs/extending.md starts here ---\n"


def _load():
    spec = importlib.util.spec_from_file_location("noise_model_example", MODULE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look the module up
    spec.loader.exec_module(module)
    return module


example = _load()


def _problem(num: int = 30, outputs: int | None = None):
    nu = bq.measures.GaussianMeasure([0.0, 0.0], [1.0, 0.5])
    x = nu.sample(num, generator=torch.Generator().manual_seed(0))
    y = torch.exp(-0.5 * x[:, 0] ** 2) * torch.cos(2 * x[:, 1])
    if outputs is not None:
        y = torch.stack([y * (j + 1) + j for j in range(outputs)], -1)  # M x d
    kernel = bq.kernels.BayesHermiteKernel(dim=2).double().requires_grad_(False)
    kernel.base_kernel.lengthscale = torch.tensor([[0.8, 0.6]], dtype=torch.float64)
    return kernel, nu, x, y


def test_page_shows_the_tested_code():
    blocks = re.findall(r"^```python\n(.*?)^```", PAGE.read_text(), re.DOTALL | re.MULTILINE)
    code = MODULE.read_text().split(MARKER, 1)[1]
    assert code in blocks


def test_matches_the_closed_form():
    kernel, nu, x, y = _problem()
    ratio, num = 1e-4, x.shape[0]
    post = bq.integrate(kernel, nu, x, y, noise=example.KnownRatio(ratio))
    fixed = bq.integrate(kernel, nu, x, y, noise=ratio)  # the unit-scale posterior
    gram = kernel(x).to_dense() + ratio * torch.eye(num, dtype=torch.float64)
    s2 = y @ torch.linalg.solve(gram, y) / (num - 2)  # the t's covariance is s2 (Z0 - Z^T C Z)
    torch.testing.assert_close(post.mean, fixed.mean, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(post.variance, s2 * fixed.variance, rtol=1e-10, atol=1e-12)
    assert post.df == num


def test_intervals_are_student_t():
    kernel, nu, x, y = _problem()
    post = bq.integrate(kernel, nu, x, y, noise=example.KnownRatio(1e-4))
    num = x.shape[0]
    scale = (post.variance * (num - 2) / num).sqrt()  # the t's scale from its covariance
    half = scipy.stats.t.ppf(0.975, num) * scale
    lower, upper = post.interval(0.95)
    torch.testing.assert_close(lower, post.mean - half, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(upper, post.mean + half, rtol=1e-8, atol=1e-10)


def test_each_output_has_its_own_scale():
    kernel, nu, x, y = _problem(outputs=2)
    ratio = 1e-3
    post = bq.integrate(kernel, nu, x, y, noise=example.KnownRatio(ratio))
    assert post.mean.shape == (2,)
    for j in range(2):
        alone = bq.integrate(kernel, nu, x, y[:, j], noise=example.KnownRatio(ratio))
        torch.testing.assert_close(post.mean[j], alone.mean, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(post.variance[j], alone.variance, rtol=1e-10, atol=1e-12)


def test_refuses_too_few_points():
    kernel, nu, x, y = _problem(num=2)
    with pytest.raises(bq.exceptions.InputDataError, match="M > 2"):
        bq.integrate(kernel, nu, x, y, noise=example.KnownRatio())
