"""Run every ```python block of the documentation pages, page by page, to check they still work.

Run from the repository root::

    python docs/scripts/run_snippets.py                 # every docs/*.md
    python docs/scripts/run_snippets.py docs/tutorial.md

The blocks of one page run in order in one namespace, as a reader would paste them; each page
runs in its own process (a page may register embeddings). Blocks fenced as ```text or ```console
are not run. A block whose first line is ``# requires: name, ...`` runs only where those optional
packages are installed (an extra such as BoTorch), and is reported as skipped elsewhere.
"""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
import textwrap
import time
import traceback
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"^( *)```python\n(.*?)^\1```", re.DOTALL | re.MULTILINE)
REQUIRES = re.compile(r"\A# requires: *(.+)\n")


def missing(block: str) -> list[str]:
    """The optional packages that ``block`` declares and this environment lacks."""
    found = REQUIRES.match(block)
    names = [n.strip() for n in found.group(1).split(",")] if found else []
    return [n for n in names if importlib.util.find_spec(n) is None]


def run_page(path: Path) -> bool:
    source = path.read_text()
    namespace: dict = {"__name__": f"docs_{path.stem}"}
    blocks = [textwrap.dedent(body) for _, body in BLOCK.findall(source)]
    start = time.perf_counter()
    for i, block in enumerate(blocks, 1):
        if lacking := missing(block):
            print(f"skip {path.name}, block {i}: needs {', '.join(lacking)}")
            continue
        try:
            exec(compile(block, f"{path.name}[block {i}]", "exec"), namespace)
        except Exception:
            print(f"FAIL {path.name}, block {i}:\n{block}")
            traceback.print_exc()
            return False
    print(f"ok   {path.name}: {len(blocks)} blocks in {time.perf_counter() - start:.1f} s")
    return True


def main(argv: list[str]) -> int:
    pages = [Path(p) for p in argv] or sorted(DOCS.glob("*.md"))
    if len(pages) == 1:
        return 0 if run_page(pages[0]) else 1
    codes = [subprocess.call([sys.executable, __file__, str(p)]) for p in pages]
    return max(codes)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
