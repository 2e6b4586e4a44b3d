"""All (query, point) pairs closer than a per-query radius, vectorised.

Progressive photon mapping asks, every pass, which photons fall inside each visible point's
own radius.  scipy's ``cKDTree.sparse_distance_matrix(..., output_type="ndarray")`` returns
every pair within one distance entirely in C (no per-point Python lists, unlike
``query_ball_point``).  Radii differ per query, so queries are bucketed by radius in
factors of two and each bucket is searched with its own largest radius: the candidate
pairs stay within 2^3 = 8x of the true ones, however much the radii spread.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def pairs_within(queries: np.ndarray, radius: np.ndarray, points: np.ndarray, points_tree: cKDTree | None = None,
                 max_pairs: int = 1 << 23):
    """Indices (qi, pi) and distances of all pairs with |q - p| < radius[q]."""
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if len(queries) == 0 or len(points) == 0:
        return empty
    tree = points_tree if points_tree is not None else cKDTree(points, balanced_tree=False, compact_nodes=False)
    radius = np.asarray(radius, np.float64)
    valid = np.isfinite(radius) & (radius > 0)
    bucket = np.full(len(radius), -10**6, np.int64)
    bucket[valid] = np.floor(np.log2(radius[valid])).astype(np.int64)
    out_q, out_p, out_d = [], [], []
    for b in np.unique(bucket[valid]):
        members = np.nonzero(bucket == b)[0]
        r_max = float(radius[members].max())
        # Chunk the queries so one sparse matrix cannot exhaust memory.
        step = max(1, int(max_pairs // max(1, _expected_pairs_per_query(tree, r_max, points))))
        for lo in range(0, len(members), step):
            m = members[lo:lo + step]
            qtree = cKDTree(queries[m], balanced_tree=False, compact_nodes=False)
            pairs = qtree.sparse_distance_matrix(tree, r_max, output_type="ndarray")
            if len(pairs) == 0:
                continue
            qi = m[pairs["i"]]
            keep = pairs["v"] < radius[qi]
            out_q.append(qi[keep])
            out_p.append(pairs["j"][keep].astype(np.int64))
            out_d.append(pairs["v"][keep])
    if not out_q:
        return empty
    return np.concatenate(out_q), np.concatenate(out_p), np.concatenate(out_d)


def _expected_pairs_per_query(tree: cKDTree, r: float, points: np.ndarray) -> float:
    """Rough pairs-per-query from the points' density on their bounding box surface."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    ext = np.maximum(hi - lo, 1e-30)
    area = 2.0 * (ext[0] * ext[1] + ext[1] * ext[2] + ext[0] * ext[2])
    return 1.0 + len(points) * np.pi * r * r / area * 4.0
