"""Block-matrix assembly for the QPs' CasADi expressions."""

from __future__ import annotations

import casadi as ca

__all__ = ["block_row"]


def block_row(blocks, n_rows: int, start: int, end: int, n_cols: int):
    """A block row: zeros, ``blocks`` side by side over columns [start, end), zeros."""
    parts = [ca.MX(n_rows, start)] if start else []
    parts += blocks
    if n_cols > end:
        parts.append(ca.MX(n_rows, n_cols - end))
    return ca.horzcat(*parts)
