"""Shared output of the benchmarks: a fixed-width table for people, JSON for tools."""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping, Sequence
from typing import Any


def format_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str] | None = None) -> str:
    """Render ``rows`` (dicts) as an aligned text table; floats get 4 significant digits."""
    if not rows:
        return "(no rows)"
    cols = list(columns or rows[0].keys())

    def cell(value: Any) -> str:
        if isinstance(value, float):
            return f"{value:.4g}"
        return str(value)

    body = [[cell(r.get(c, "")) for c in cols] for r in rows]
    widths = [max(len(c), *(len(b[i]) for b in body)) for i, c in enumerate(cols)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(cols, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(v.rjust(w) for v, w in zip(b, widths, strict=True)) for b in body]
    return "\n".join(lines)


def emit(result: Mapping[str, Any], table: str, as_json: bool) -> None:
    """Print ``result`` as one JSON document (``--json``) or ``table`` for a person."""
    if as_json:
        json.dump(result, sys.stdout, indent=2, allow_nan=False, default=float)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(table.rstrip() + "\n")
