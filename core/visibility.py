"""Where the camera can use photons: visibility cells (after LuxCore's visibility particles).

A photon map is only ever read near the points the camera's paths reach: the caustic map at
the camera walk's terminal vertices (within r_caustic), the global map at final-gather hits
(within r_global, and twice that through precomputed radiance).  Only the caustic map is
culled: its lookups sit where the camera looks, which a sparse probe covers, while gather
hits land anywhere a diffuse bounce reaches -- a probe of them missed enough cells in a
closed furnace to darken it by 1.8% (pass 1, without precomputed radiance), so the global
map keeps every photon.  ``VisibleCells`` is a sparse uniform grid of cells of one
search radius h marked around such points; photons stored outside the marked cells can never
be found by a lookup, so they are dropped before the kd-tree is built (the photon tracing
itself is unchanged: a photon outside the cells may still bounce into them).

A point in a *core* cell (a cell that holds a point of the probe) has its whole search disc
inside the cells dilated by ``reach`` (the lookup's radius in cells), so for it nothing is
lost.  The probe is a sparse camera pass, so later passes can read at points outside the
core cells (a surface seen only between probe pixels): such lookups are counted as misses,
and their cells join the set for the next pass, so the set converges to what the camera
reads and the stats say how many lookups were affected.
"""
from __future__ import annotations

import numpy as np

_BITS = 21
_OFFSET = 1 << (_BITS - 1)


class VisibleCells:
    def __init__(self, cell: float, reach: int):
        self.cell = float(cell)
        self.reach = int(reach)
        self.core = np.zeros(0, np.int64)      # sorted unique keys of cells holding probe points
        self.marked = np.zeros(0, np.int64)    # core dilated by ``reach`` cells
        self.misses = 0
        self.non_finite = 0    # points with a NaN/Inf coordinate seen (never marked, never kept)

    def _cells(self, points):
        """Integer cells of the points and which points are finite.  Clipped in floating
        point before the cast: a search radius at the float floor or a far point must not
        overflow the integer (the grid's edge cells take them).  Non-finite points are
        counted in ``non_finite`` and get a placeholder cell the caller discards."""
        p = np.asarray(points, np.float64)
        finite = np.all(np.isfinite(p), axis=1)
        bad = int(len(p) - np.count_nonzero(finite))
        if bad:
            self.non_finite += bad
            p = np.where(finite[:, None], p, 0.0)
        with np.errstate(over="ignore"):         # |p| / cell beyond float range clips to the edge
            c = np.floor(p / self.cell)
        return (np.clip(c, -_OFFSET, _OFFSET - 1) + _OFFSET).astype(np.int64), finite

    @staticmethod
    def _key(c):
        return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]

    @staticmethod
    def _has(sorted_keys, keys):
        if len(sorted_keys) == 0:
            return np.zeros(len(keys), bool)
        i = np.minimum(np.searchsorted(sorted_keys, keys), len(sorted_keys) - 1)
        return sorted_keys[i] == keys

    def add(self, points) -> None:
        if len(points) == 0:
            return
        cells, finite = self._cells(points)
        cells = np.unique(cells[finite], axis=0)
        if len(cells) == 0:
            return
        keys = self._key(cells)
        new = ~self._has(self.core, keys)
        if not np.any(new):
            return
        cells = cells[new]
        self.core = np.union1d(self.core, keys[new])
        r = np.arange(-self.reach, self.reach + 1)
        offsets = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
        dilated = (cells[:, None, :] + offsets[None, :, :]).reshape(-1, 3)
        self.marked = np.union1d(self.marked, self._key(np.clip(dilated, 0, (1 << _BITS) - 1)))

    def contains(self, points) -> np.ndarray:
        """Photons at ``points`` that some lookup from a core cell can find."""
        cells, finite = self._cells(points)
        return self._has(self.marked, self._key(cells)) & finite

    def note_lookups(self, points) -> None:
        """Lookups at ``points``: those outside the core cells are misses; their cells join."""
        if len(points) == 0:
            return
        cells, finite = self._cells(points)
        outside = ~self._has(self.core, self._key(cells)) & finite
        if np.any(outside):
            self.misses += int(np.count_nonzero(outside))
            self.add(np.asarray(points)[outside])
