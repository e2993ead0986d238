"""The structure of the library packages: no import circle, no private name taken from another
file, no function over 60 lines of code (tools/check_structure.py, run on the source)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _load_checks():
    path = ROOT / "tools" / "check_structure.py"
    spec = importlib.util.spec_from_file_location("check_structure", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


CHECKS = _load_checks()


def test_no_import_circle():
    found = CHECKS.find_cycles(ROOT)
    assert not found, "import circles:\n" + "\n".join(found)


def test_no_private_name_imported_from_another_file():
    found = CHECKS.find_private_imports(ROOT)
    assert not found, "private names across files:\n" + "\n".join(found)


def test_no_function_over_the_line_limit():
    found = CHECKS.find_long_functions(ROOT)
    limit = CHECKS.MAX_FUNCTION_LINES
    assert not found, f"functions over {limit} lines of code:\n" + "\n".join(found)
