"""A grid of cells over an image, for spreading points (KLT corner caps, slot bucketing)."""

from __future__ import annotations

import numpy as np


def grid_cells(points: np.ndarray, image_size: tuple[int, int], grid: tuple[int, int]) -> np.ndarray:
    """Cell index ``column · rows + row`` of each pixel ``points (N, 2)`` ``(u, v)`` on a
    ``grid = (columns, rows)`` over an image of ``image_size = (width, height)`` px; points
    outside the image go to the nearest border cell.  ``(N,)`` int64."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    cols, rows = grid
    w, h = image_size
    cx = np.clip((pts[:, 0] * cols / w).astype(np.int64), 0, cols - 1)
    cy = np.clip((pts[:, 1] * rows / h).astype(np.int64), 0, rows - 1)
    return cx * rows + cy


def rank_in_cell(cell: np.ndarray) -> np.ndarray:
    """``(N,)`` int64: how many earlier entries share each entry's cell (0 for the first of a
    cell, 1 for the second, ...), in the input order."""
    cell = np.asarray(cell)
    order = np.argsort(cell, kind="stable")
    first = np.searchsorted(cell[order], cell[order])
    rank = np.empty(len(cell), np.int64)
    rank[order] = np.arange(len(cell)) - first
    return rank


__all__ = ["grid_cells", "rank_in_cell"]
