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
lost.  The probe is a sparse camera pass, so a pass can read at points outside the core
cells (a surface seen only between probe pixels): ``CulledPhotonMap`` answers those misses
from a small map of the pass's own photons in the cells around them, kept aside when the
map was culled.  Every lookup thus finds the photons an unculled map gives it, and the cells
stay the probe's: a pass depends on the probe (seeded by the seed alone) and on its own
photons only, never on what earlier passes looked up, so passes rendered in other
processes or on other machines (core.parts) equal this process's (they once grew the cells
with each process's own misses, and a merge of parts differed where photons were culled).
"""
from __future__ import annotations

import numpy as np

from .photons import PhotonMap

_BITS = 21
_OFFSET = 1 << (_BITS - 1)


class VisibleCells:
    """The cells around a probe's points (``add``); fixed once the probe is done."""

    def __init__(self, cell: float, reach: int):
        self.cell = float(cell)
        self.reach = int(reach)
        self.core = np.zeros(0, np.int64)      # sorted unique keys of cells holding probe points
        self.marked = np.zeros(0, np.int64)    # core dilated by ``reach`` cells

    def cells(self, points):
        """Integer cells of the points and which points are finite.  Clipped in floating
        point before the cast: a search radius at the float floor or a far point must not
        overflow the integer (the grid's edge cells take them).  Non-finite points get a
        placeholder cell the caller discards."""
        p = np.asarray(points, np.float64)
        finite = np.all(np.isfinite(p), axis=1)
        if not finite.all():
            p = np.where(finite[:, None], p, 0.0)
        with np.errstate(over="ignore"):         # |p| / cell beyond float range clips to the edge
            c = np.floor(p / self.cell)
        return (np.clip(c, -_OFFSET, _OFFSET - 1) + _OFFSET).astype(np.int64), finite

    @staticmethod
    def key(c):
        return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]

    @staticmethod
    def _has(sorted_keys, keys):
        if len(sorted_keys) == 0:
            return np.zeros(len(keys), bool)
        i = np.minimum(np.searchsorted(sorted_keys, keys), len(sorted_keys) - 1)
        return sorted_keys[i] == keys

    def dilated_keys(self, cells):
        """Sorted unique keys of the cells within ``reach`` cells of ``cells`` (M, 3)."""
        r = np.arange(-self.reach, self.reach + 1)
        offsets = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
        dilated = (cells[:, None, :] + offsets[None, :, :]).reshape(-1, 3)
        return np.unique(self.key(np.clip(dilated, 0, (1 << _BITS) - 1)))

    def add(self, points) -> None:
        if len(points) == 0:
            return
        cells, finite = self.cells(points)
        cells = np.unique(cells[finite], axis=0)
        if len(cells) == 0:
            return
        keys = self.key(cells)
        new = ~self._has(self.core, keys)
        if not np.any(new):
            return
        self.core = np.union1d(self.core, keys[new])
        self.marked = np.union1d(self.marked, self.dilated_keys(cells[new]))

    def contains(self, points) -> np.ndarray:
        """Photons at ``points`` that some lookup from a core cell can find."""
        cells, finite = self.cells(points)
        return self._has(self.marked, self.key(cells)) & finite

    def outside(self, points) -> np.ndarray:
        """Lookups at ``points`` whose search disc may reach beyond the marked cells (finite
        points outside the core cells)."""
        cells, finite = self.cells(points)
        return ~self._has(self.core, self.key(cells)) & finite


class CulledPhotonMap:
    """A photon map that stores only the photons inside ``cells`` (a PhotonMap of them) and
    still answers every lookup as the map of the whole ``batch`` would: a lookup outside the
    core cells (a miss) reads a map built for it from the batch's photons in the cells within
    reach of it, which hold every photon of its search disc (one cell is one search radius).
    The batch's positions stay until the pass ends, but the kd-tree, the records and the
    k-nearest searches are the culled map's."""

    def __init__(self, batch, cells: VisibleCells, poll=None):
        keep = cells.contains(batch.position)
        self.map = PhotonMap(batch.subset(keep), poll=poll)
        self.stored = self.map.count
        self.culled = int(len(batch) - self.stored)
        self.count = len(batch)            # the photons its lookups can find
        self.batch, self.cells = batch, cells
        self._sorted = None                # (sorted cell keys, photon order), built at the first miss
        self.misses = 0                    # lookups answered from the batch (outside the core cells)
        self.non_finite = 0                # lookups at a NaN/Inf point (they find nothing)

    def _photons_near(self, points) -> np.ndarray:
        """Indices into the batch of its photons in the cells within reach of ``points``."""
        if self._sorted is None:
            cells, _ = self.cells.cells(self.batch.position)
            keys = self.cells.key(cells)
            order = np.argsort(keys, kind="stable")
            self._sorted = keys[order], order
        keys, order = self._sorted
        cells, _ = self.cells.cells(points)
        wanted = self.cells.dilated_keys(np.unique(cells, axis=0))
        lo, hi = np.searchsorted(keys, wanted, "left"), np.searchsorted(keys, wanted, "right")
        counts = hi - lo
        first = np.repeat(lo - (np.cumsum(counts) - counts), counts)
        return np.sort(order[first + np.arange(int(counts.sum()))])

    def radiance(self, bsdf, x, k: int, r_max: float, min_photons: int, cone_filter: float = 0.0,
                 lobes: bool = False) -> np.ndarray:
        """PhotonMap.radiance of the whole batch (``lobes``: split by lobe, as there)."""
        if r_max > self.cells.cell * self.cells.reach:
            raise ValueError(f"search radius {r_max:g} beyond the cells' reach ({self.cells.reach} x {self.cells.cell:g})")
        self.non_finite += int(len(x) - np.count_nonzero(np.all(np.isfinite(x), axis=1)))
        miss = np.nonzero(self.cells.outside(x))[0]
        if len(miss) == 0:
            return self.map.radiance(bsdf, x, k, r_max, min_photons, cone_filter=cone_filter, lobes=lobes)
        self.misses += len(miss)
        out = np.zeros((len(x), 3, 3) if lobes else (len(x), 3))
        hit = np.setdiff1d(np.arange(len(x)), miss, assume_unique=True)
        if len(hit):
            out[hit] = self.map.radiance(bsdf.view(hit), x[hit], k, r_max, min_photons, cone_filter=cone_filter,
                                         lobes=lobes)
        near = PhotonMap(self.batch.subset(self._photons_near(x[miss])))
        out[miss] = near.radiance(bsdf.view(miss), x[miss], k, r_max, min_photons, cone_filter=cone_filter,
                                  lobes=lobes)
        return out
