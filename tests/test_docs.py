"""Every ```python block of README.md and docs/*.md runs (a process per page, blocks in order)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_documentation_examples_run(page):
    script = ROOT / "docs" / "scripts" / "run_snippets.py"
    done = subprocess.run(
        [sys.executable, str(script), str(page)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
