"""Small aligned text tables for the terminal."""

from __future__ import annotations

__all__ = ["format_table"]


def format_table(rows: list[list], header: list | None = None) -> str:
    """Format ``rows`` as columns aligned with spaces; cells are converted with ``str``.

    With a ``header``, a line of dashes separates it from the rows. Short rows are padded with
    empty cells. Returns the text without a trailing newline::

        >>> print(format_table([["a", "1.0"], ["bcd", "2"]], header=["name", "value"]))
        name  value
        ----  -----
        a     1.0
        bcd   2
    """
    lines = [[str(cell) for cell in row] for row in rows]
    if header is not None:
        lines.insert(0, [str(cell) for cell in header])
    if not lines:
        return ""
    n_columns = max(len(line) for line in lines)
    lines = [line + [""] * (n_columns - len(line)) for line in lines]
    widths = [max(len(line[column]) for line in lines) for column in range(n_columns)]
    if header is not None:
        lines.insert(1, ["-" * width for width in widths])
    text_lines = ["  ".join(cell.ljust(width) for cell, width in zip(line, widths)).rstrip() for line in lines]
    return "\n".join(text_lines)
