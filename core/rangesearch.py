"""All (query, point) pairs closer than a per-query radius, vectorised.

Progressive photon mapping asks, every pass, which photons fall inside each visible point's
own radius, and VCM which light vertices fall inside the merge radius.  Measured here on
65 536 queries against 400 000 surface points (radii log-normal around ~20 neighbours,
1.4 M pairs): scipy's ``cKDTree.query_ball_point`` with a per-query radius array and two
workers, flattened with one concatenate, takes 0.35 s; ``sparse_distance_matrix`` (single
threaded, queries bucketed by radius) 0.62 s.  So the ball queries it is.

One radius for all queries (VCM's merge radius) goes another way: the ball queries build a
Python list per query, and on the 512^2 Cornell box pass (693 663 queries, 723 668 light
vertices, 4.45 M pairs) took 5.0 s; k-nearest queries bounded by the radius
(``cKDTree.query(k, distance_upper_bound)``) fill arrays and took 1.5 s with k = 16 (the
few queries with k neighbours in range are asked again with 4k).  Two workers were slower
on these 8k-query chunks (2.7 s), so one.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def pairs_within(queries: np.ndarray, radius: np.ndarray, points: np.ndarray, points_tree: cKDTree | None = None,
                 chunk: int = 1 << 15, workers: int = 2, poll=None):
    """Indices (qi, pi) and distances of all pairs with |q - p| < radius[q].  ``poll`` (a
    stop check that raises to cancel) runs before every chunk of queries."""
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if len(queries) == 0 or len(points) == 0:
        return empty
    tree = points_tree if points_tree is not None else cKDTree(points)
    if np.ndim(radius) == 0:
        return _pairs_within_one_radius(queries, float(radius), tree, poll)
    radius = np.asarray(radius, np.float64)
    valid = np.isfinite(radius) & (radius > 0)
    out_q, out_p = [], []
    for lo in range(0, len(queries), chunk):      # chunks bound the Python lists' memory
        if poll is not None:
            poll()
        rows = np.arange(lo, min(lo + chunk, len(queries)))
        rows = rows[valid[rows]]
        if len(rows) == 0:
            continue
        lists = tree.query_ball_point(queries[rows], radius[rows], workers=workers, return_sorted=False)
        counts = np.fromiter((len(x) for x in lists), np.int64, len(lists))
        if counts.sum() == 0:
            continue
        out_q.append(np.repeat(rows, counts))
        out_p.append(np.concatenate([np.asarray(x, np.int64) for x in lists if len(x)]))
    if not out_q:
        return empty
    qi, pj = np.concatenate(out_q), np.concatenate(out_p)
    dist = np.linalg.norm(queries[qi] - points[pj], axis=1)
    keep = dist < radius[qi]           # query_ball_point includes the rim; the estimate does not
    return qi[keep], pj[keep], dist[keep]


def _pairs_within_one_radius(queries, radius, tree, poll=None, k=16, chunk=1 << 15):
    """pairs_within for one radius: bounded k-nearest queries, k growing 4x for the queries
    that found k neighbours in range (their first answer is discarded, not merged)."""
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if not (np.isfinite(radius) and radius > 0):
        return empty
    out_q, out_p, out_d = [], [], []
    for lo in range(0, len(queries), chunk):
        if poll is not None:
            poll()
        rows = np.arange(lo, min(lo + chunk, len(queries)))
        kk = min(k, tree.n)
        while len(rows):
            dist, idx = tree.query(queries[rows], k=kk, distance_upper_bound=radius)
            dist, idx = dist.reshape(len(rows), kk), idx.reshape(len(rows), kk)
            found = dist < radius
            full = found[:, -1] & (kk < tree.n)
            found &= ~full[:, None]
            qi, col = np.nonzero(found)
            out_q.append(rows[qi])
            out_p.append(idx[qi, col].astype(np.int64))
            out_d.append(dist[qi, col])
            rows = rows[full]
            kk = min(4 * kk, tree.n)
    if not out_q:
        return empty
    return np.concatenate(out_q), np.concatenate(out_p), np.concatenate(out_d)
