"""Grid cells <-> metric poses (the OccupancyGrid's convention)."""

from __future__ import annotations

import numpy as np


def cell_center(cell: tuple[int, int] | np.ndarray, resolution: float, origin: tuple[float, float] = (0.0, 0.0)
                ) -> tuple[float, float]:
    """Cell (x, y) = (row, column) -> metric (X, Y) of its centre: X runs along columns, Y along rows."""
    return (origin[0] + (float(cell[1]) + 0.5) * resolution, origin[1] + (float(cell[0]) + 0.5) * resolution)


def point_to_cell(px: float, py: float, resolution: float, origin: tuple[float, float] = (0.0, 0.0)
                  ) -> tuple[int, int]:
    """Metric (X, Y) -> the cell (row, column) that contains it."""
    return (int(np.floor((py - origin[1]) / resolution)), int(np.floor((px - origin[0]) / resolution)))
