"""Spatial helpers of the world's sensors, pure and vectorised: neighbour pairs by a
uniform grid hash, ranges expansion, rotations about z."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def pairs_within(xyz: NDArray[np.float64], radius: float
                 ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """All ordered pairs (i, j), i != j, with ``|xyz[j] - xyz[i]| <= radius``.

    A uniform grid hash in x, y with cells of ``radius`` (each point looks at its 3 x 3
    cells), so the cost is linear in N at constant density. Returns (i, j) sorted by i,
    then j."""
    n = len(xyz)
    if n < 2 or radius <= 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    cell = np.floor(xyz[:, :2] / radius).astype(np.int64)
    cell -= cell.min(axis=0) - 1  # >= 1, so the -1 neighbour is still >= 0
    width = int(cell[:, 1].max()) + 2
    key = cell[:, 0] * width + cell[:, 1]
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    firsts, lasts, idx_i = [], [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            nk = key + dx * width + dy
            firsts.append(np.searchsorted(sorted_key, nk, side="left"))
            lasts.append(np.searchsorted(sorted_key, nk, side="right"))
            idx_i.append(np.arange(n))
    first = np.concatenate(firsts)
    count = np.concatenate(lasts) - first
    owner = np.concatenate(idx_i)
    total = int(count.sum())
    i = np.repeat(owner, count)
    offset = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
    j = order[np.repeat(first, count) + offset]
    d2 = np.einsum("ij,ij->i", xyz[j] - xyz[i], xyz[j] - xyz[i])
    keep = (i != j) & (d2 <= radius * radius)
    i, j = i[keep], j[keep]
    sort = np.argsort(i * n + j, kind="stable")
    return i[sort], j[sort]


def expand(starts: NDArray[np.int64], counts: NDArray[np.int64]
            ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """For rows r with ranges [starts[r], starts[r] + counts[r]): (row of each element,
    element index), concatenated in row order."""
    total = int(counts.sum())
    row = np.repeat(np.arange(len(counts)), counts)
    offset = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    return row, np.repeat(starts, counts) + offset


def rotate_z(v: NDArray[np.float64], yaw: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotate vectors v (k, 3) about z by yaw (k,) (counter-clockwise)."""
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.empty_like(v)
    out[:, 0] = c * v[:, 0] - s * v[:, 1]
    out[:, 1] = s * v[:, 0] + c * v[:, 1]
    out[:, 2] = v[:, 2]
    return out
