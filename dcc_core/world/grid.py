"""Grid constants and shortest-path distances shared by the world, the expert and the policies.

A cell is ``(x, y)`` = (row, column); ``grid[x, y]`` is 0 for free and 1 for obstacle.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

# Action order of the authors' implementation: up, down, left, right, stay.
ACTIONS: np.ndarray = np.array([[-1, 0], [1, 0], [0, -1], [0, 1], [0, 0]], dtype=np.int64)
STAY = 4
NUM_ACTIONS = 5
FOV_RADIUS = 4
FOV_SIZE = 2 * FOV_RADIUS + 1
OBS_CHANNELS = 6
OBS_SHAPE = (OBS_CHANNELS, FOV_SIZE, FOV_SIZE)
UNREACHABLE = np.iinfo(np.int32).max


def grid_graph(grid: np.ndarray) -> csr_matrix:
    """Sparse adjacency (4-connected) over all cells, edges only between free cells."""
    m0, m1 = grid.shape
    free = grid == 0
    idx = np.arange(m0 * m1).reshape(m0, m1)
    rows, cols = [], []
    for a, b in (((slice(None, -1), slice(None)), (slice(1, None), slice(None))),
                 ((slice(None), slice(None, -1)), (slice(None), slice(1, None)))):
        ok = free[a] & free[b]
        rows.append(idx[a][ok])
        cols.append(idx[b][ok])
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    data = np.ones(2 * len(r), dtype=np.float32)
    return csr_matrix((data, (np.concatenate([r, c]), np.concatenate([c, r]))), shape=(m0 * m1, m0 * m1))


def distance_maps(grid: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """BFS distance from each source cell to every cell: int32 array (k, m0, m1).

    Obstacles and cells not connected to the source hold ``UNREACHABLE``.
    """
    sources = np.asarray(sources, dtype=np.int64).reshape(-1, 2)
    m0, m1 = grid.shape
    if len(sources) == 0:
        return np.zeros((0, m0, m1), dtype=np.int32)
    flat = sources[:, 0] * m1 + sources[:, 1]
    d = shortest_path(grid_graph(grid), method="D", unweighted=True, indices=flat)
    d = d.reshape(len(sources), m0, m1)
    out = np.full(d.shape, UNREACHABLE, dtype=np.int32)
    finite = np.isfinite(d)
    out[finite] = d[finite].astype(np.int32)
    return out
