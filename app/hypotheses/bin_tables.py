"""Bins of PPF's angles by table lookup, equal bit for bit to the formula's bins.

Why: the scene side quantises three angles (`arccos`) and alpha (`arctan2`) of every pair,
millions per frame, and numpy's `arccos` / `arctan2` cost 15-25 ns an element on our CPU against
about 1 ns for a multiply (profile in docs/notes/speed.md). Only the bins are used, and each bin
is a monotone function of one cheap value (the cosine; the ratio of alpha's two coordinates
within an octant). So a table over that value gives the bin wherever a cell's two ends, widened
by a small pad, fall in one bin; values in the few cells that straddle a bin edge, and those
the table cannot place (a zero coordinate), are computed by the formula itself. The pad (1e-3
of a cell) is many orders above the rounding of the cell index and of the functions, so no value
can lie outside its cell's bracket.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Callable

import numpy as np

TWO_PI = 2.0 * np.pi
COSINE_CELLS = 1 << 14
"""Cells of the cosine table over [-1, 1] (128 KiB of int64; about 0.2 % of cells straddle)."""
RATIO_CELLS = 1 << 12
"""Cells per octant of alpha's table over the ratio in [0, 1] (8 octants: 256 KiB)."""
_PAD = 1e-3


def angle_bins_exact(c: np.ndarray, n_angle: int) -> np.ndarray:
    """The bin of arccos(c) in [0, pi] as the quantiser computes it: via a float32 value, floored."""
    f = (np.arccos(np.clip(c, -1, 1)) / (np.pi / n_angle)).astype(np.float32)
    return np.clip(np.floor(f).astype(np.int64), 0, n_angle - 1)


def alpha_bin_of_angle(alpha: np.ndarray, n_alpha: int) -> np.ndarray:
    """The bin of an angle in [0, 2 pi) (any angle, wrapped): the quantiser's alpha bin."""
    a = np.mod(alpha, TWO_PI)
    return np.minimum((a / (TWO_PI / n_alpha)).astype(np.int64), n_alpha - 1)


def alpha_bins_exact(y: np.ndarray, x: np.ndarray, n_alpha: int) -> np.ndarray:
    """The bin of arctan2(y, x) as the quantiser computes it."""
    return alpha_bin_of_angle(np.arctan2(y, x), n_alpha)


def _straddle_table(exact: Callable[[np.ndarray], np.ndarray], lo: float, hi: float, cells: int) -> np.ndarray:
    """(cells,) int64: the bin of every value in the cell, or -1 where the padded cell straddles."""
    width = (hi - lo) / cells
    edges = lo + width * np.arange(cells + 1)
    below, above = exact(edges[:-1] - _PAD * width), exact(edges[1:] + _PAD * width)
    return np.where(below == above, below, -1).astype(np.int64)


@lru_cache(maxsize=8)
def _cosine_table(n_angle: int) -> np.ndarray:
    return _straddle_table(lambda c: angle_bins_exact(c, n_angle), -1.0, 1.0, COSINE_CELLS)


@lru_cache(maxsize=8)
def _ratio_table(n_alpha: int) -> np.ndarray:
    """(8 * RATIO_CELLS,): octant o = 4 [x < 0] + 2 [y < 0] + [|y| > |x|], then the ratio
    min / max of |x|, |y|; each octant's cells placed by the formula at points of that octant."""
    tables = []
    for o in range(8):
        sx, sy, steep = (-1.0 if o & 4 else 1.0), (-1.0 if o & 2 else 1.0), bool(o & 1)

        def exact(r, sx=sx, sy=sy, steep=steep):
            one = np.ones_like(r)
            x, y = (sx * r, sy * one) if steep else (sx * one, sy * r)
            return alpha_bins_exact(y, x, n_alpha)

        tables.append(_straddle_table(exact, 0.0, 1.0, RATIO_CELLS))
    return np.concatenate(tables)


def angle_bins(c: np.ndarray, n_angle: int) -> np.ndarray:
    """`angle_bins_exact(c, n_angle)`, by the table (c: float64, any shape flattened to 1-D)."""
    table = _cosine_table(n_angle)
    i = ((c + 1.0) * (COSINE_CELLS / 2.0)).astype(np.int64)
    np.clip(i, 0, COSINE_CELLS - 1, out=i)
    b = table[i]
    straddle = np.flatnonzero(b < 0)
    if len(straddle):
        b[straddle] = angle_bins_exact(c[straddle], n_angle)
    return b


def alpha_bins(y: np.ndarray, x: np.ndarray, n_alpha: int) -> np.ndarray:
    """`alpha_bins_exact(y, x, n_alpha)`, by the octant tables (y, x: float64 1-D)."""
    table = _ratio_table(n_alpha)
    ax, ay = np.abs(x), np.abs(y)
    mn, mx = np.minimum(ax, ay), np.maximum(ax, ay)
    # + 1e-300 leaves any mx above 1e-280 as it is and turns 0 / 0 into 0 (sent to the formula)
    i = (mn / (mx + 1e-300) * RATIO_CELLS).astype(np.int64)
    np.clip(i, 0, RATIO_CELLS - 1, out=i)
    octant = (ay > ax).astype(np.int64)
    octant += 2 * (y < 0)
    octant += 4 * (x < 0)
    i += octant * RATIO_CELLS
    b = table[i]
    # a zero coordinate (either sign) decides the octant by its sign bit, and below 1e-280 the
    # ratio is not exact: the formula's cases
    odd = np.flatnonzero((b < 0) | (mn < 1e-280))
    if len(odd):
        b[odd] = alpha_bins_exact(y[odd], x[odd], n_alpha)
    return b
