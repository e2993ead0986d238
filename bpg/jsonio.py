"""Standard JSON for every file that ``bpg`` writes (``jq`` and browsers read it).

JSON has no ``NaN`` or infinity. Where a number is undefined (the standard error of a single
run), the experiments write ``None``, which becomes ``null``; :func:`dumps` refuses any other
non-finite number (``allow_nan=False``) and names where it is, so that a stray ``NaN`` fails
loudly instead of writing a file that standard parsers reject.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator
from pathlib import Path

__all__ = ["dumps", "nonfinite_as_null", "nonfinite_paths", "write_json"]


def dumps(obj: object, *, compact: bool = False) -> str:
    """``obj`` as standard JSON text: indented, or ``compact`` (no spaces).

    Args:
        obj: Plain data: dicts with string keys, lists, strings, numbers, booleans, ``None``.
        compact: Whether to leave out indentation and spaces.

    Returns:
        The JSON text.

    Raises:
        ValueError: If ``obj`` holds a ``NaN`` or an infinity (the message names the first
            place, e.g. ``summary.stderr[3]``).
    """
    try:
        if compact:
            return json.dumps(obj, separators=(",", ":"), allow_nan=False)
        return json.dumps(obj, indent=2, allow_nan=False)
    except ValueError:
        where = next(nonfinite_paths(obj), None)
        if where is None:
            raise
        raise ValueError(
            f"Expected finite numbers (or None where a number is undefined) in the JSON "
            f"record, got {where[1]!r} at {where[0] or 'the top'}."
        ) from None


def nonfinite_as_null(obj: object) -> object:
    """A copy of ``obj`` with every non-finite float made ``None``: for a record whose infinite
    values mean "undefined" by construction (the cost of a diverged grid point of ``bpg tune``),
    not for hiding a stray ``NaN``.

    Args:
        obj: Plain data as for :func:`dumps`.

    Returns:
        The same structure (tuples become lists), ``None`` where ``obj`` held a ``NaN`` or an
        infinity.
    """
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {key: nonfinite_as_null(value) for key, value in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [nonfinite_as_null(value) for value in obj]
    return obj


def nonfinite_paths(obj: object, prefix: str = "") -> Iterator[tuple[str, float]]:
    """Where ``obj`` holds a non-finite float: ``(path, value)`` pairs, in document order.

    Args:
        obj: Plain data as for :func:`dumps`.
        prefix: The path of ``obj`` itself.

    Yields:
        Paths such as ``curves.MC.grid.stderr[0]`` and the value found there.
    """
    if isinstance(obj, float) and not math.isfinite(obj):
        yield prefix, obj
    elif isinstance(obj, dict):
        for key, value in obj.items():
            yield from nonfinite_paths(value, f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(obj, (list, tuple)):
        for i, value in enumerate(obj):
            yield from nonfinite_paths(value, f"{prefix}[{i}]")


def write_json(obj: object, path: Path, *, compact: bool = False) -> int:
    """Write ``obj`` to ``path`` as :func:`dumps` text, atomically (a temporary file beside it,
    then ``os.replace``), so that an interrupted write leaves no half file.

    Args:
        obj: Plain data as for :func:`dumps`.
        path: The file to write.
        compact: Whether to leave out indentation and spaces.

    Returns:
        The size of the written file in bytes.
    """
    text = dumps(obj, compact=compact)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path.stat().st_size
