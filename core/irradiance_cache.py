"""Irradiance caching for final gathering (Ward, Rubinstein & Clear 1988; Jensen 2001,
section 9.3; the lecture's "Irradiance caching" under "Možnosti urychlení final gatheringu").

Indirect diffuse light changes slowly over a surface, so the final gather for the diffuse
lobe is computed at a sparse set of *records* and interpolated in between.  A record i at
x_i with shading normal n_i stores

    E_i = 1/pi * integral L(x_i, w) cos dw

(the diffuse lobe's incident-light integral: the Principled BSDF's layered diffuse is
base (1 - E_spec(wo)) / pi, as Cycles', which depends on the viewing direction only, so
BSDF.diffuse_color(x) = base (1 - E_spec(wo)) times E_i is exactly what it reflects) and R_i, the harmonic mean distance
of its gather rays' hits.  A point x with normal n uses the records of its own material
whose weight (Ward's error metric)

    w_i(x) = 1 / ( |x - x_i| / R_i + sqrt(1 - n . n_i) )

exceeds 1 / a (a = the accuracy setting), and E(x) = sum w_i E_i / sum w_i.

Vectorised placement (the records of one pass, fresh each pass so the interpolation's
blotches average out over passes like the rest of the image's noise): the points a chunk
of camera paths delivers are looked up; a random fraction of the uncovered ones become
records (each gathered with many rays), and the lookup repeats; after a few rounds the
points still uncovered become records themselves.  R_i is clamped to [r_min, r_max] so
records neither crowd into corners nor stretch over a whole room.
"""
from __future__ import annotations

import numpy as np

from .kdtree import cKDTree

NEIGHBOURS = 8


class IrradianceCache:
    def __init__(self, accuracy: float, r_min: float, r_max: float):
        self.accuracy = float(accuracy)
        self.r_min, self.r_max = float(r_min), float(r_max)
        self._tree = None
        self._arrays = None     # (position, normal, material, value, radius) of all records

    @property
    def count(self) -> int:
        return 0 if self._arrays is None else len(self._arrays[0])

    def add(self, position, normal, material, value, harmonic_distance):
        radius = np.clip(harmonic_distance, self.r_min, self.r_max)
        new = (np.asarray(position, np.float64), np.asarray(normal, np.float64),
               np.asarray(material), np.asarray(value, np.float64), radius)
        self._arrays = new if self._arrays is None else \
            tuple(np.concatenate([old, add]) for old, add in zip(self._arrays, new))
        self._tree = cKDTree(self._arrays[0]) if self.count else None

    def lookup(self, x, n, material):
        """Interpolated record values at points x (N,3) with normals n: (value (N,3), covered)."""
        value = np.zeros((len(x), 3))
        covered = np.zeros(len(x), bool)
        if self._tree is None or len(x) == 0:
            return value, covered
        pos, nrm, mat, val, rad = self._arrays
        k = min(NEIGHBOURS, self.count)
        # A record can only count within a * R_i <= a * r_max of x.
        dist, idx = self._tree.query(x, k=k, distance_upper_bound=self.accuracy * self.r_max, workers=2)
        if k == 1:
            dist, idx = dist[:, None], idx[:, None]
        found = np.isfinite(dist)
        safe = np.where(found, idx, 0)
        cos = np.einsum("qkc,qc->qk", nrm[safe], n)
        err = dist / rad[safe] + np.sqrt(np.clip(1.0 - cos, 0.0, 1.0))
        w = np.where(found & (mat[safe] == material[:, None]) & (cos > 0.0),
                     1.0 / np.maximum(err, 1e-12), 0.0)
        w = np.where(w > 1.0 / self.accuracy, w, 0.0)
        total = w.sum(axis=1)
        covered = total > 0.0
        value = np.einsum("qk,qkc->qc", w, val[safe]) / np.where(covered, total, 1.0)[:, None]
        return value, covered


def place_records(cache: IrradianceCache, x, n, material, gather, rng, rounds: int = 3, fraction: float = 0.1):
    """Cover the points x (with normals n, materials) by records: ``gather(rows)`` returns
    (E, harmonic distance) for the given point indices.  Returns the interpolated values."""
    value, covered = cache.lookup(x, n, material)
    for round_ in range(rounds + 1):
        todo = np.nonzero(~covered)[0]
        if len(todo) == 0:
            break
        if round_ < rounds:
            pick = todo[rng.random(len(todo)) < fraction]
            if len(pick) == 0:
                pick = todo[:1]
        else:
            pick = todo          # the last round: every point still uncovered is a record
        e, r = gather(pick)
        cache.add(x[pick], n[pick], material[pick], e, r)
        v, c = cache.lookup(x[todo], n[todo], material[todo])
        value[todo], covered[todo] = v, c
        # A record always covers its own point (weight infinite at distance 0).
        value[pick], covered[pick] = e, True
    return value
