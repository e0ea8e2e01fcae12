"""The bench reports' table: one column per measured case, one line per figure."""

from __future__ import annotations

from collections.abc import Callable

Row = tuple[str, Callable[[dict], object]]


def format_columns(rows: list[Row], results: list[dict]) -> list[str]:
    """Each row's label, then its cell for every result, right-aligned in columns of 10."""
    width = max(len(label) for label, _ in rows)
    return [f"{label:{width}}  " + "  ".join(f"{cell(r)!s:>10}" for r in results) for label, cell in rows]
