"""All (query, point) pairs closer than a radius: one for all queries, or one per query.

Progressive photon mapping asks, every pass, which photons fall inside each visible point's
own radius, and VCM which light vertices fall inside the merge radius.  Both are answered
with scipy's bounded k-nearest queries (``cKDTree.query(k, distance_upper_bound)``), which
fill arrays in compiled code; ball queries (``query_ball_point``) would build a Python list
per query.  k starts at 16 and grows 4x for the queries that found k neighbours in range.
Per-query radii are grouped by size (within RADIUS_GROUP_RATIO), each group searched at its
largest radius and each pair kept where it lies inside its own query's radius.
"""
from __future__ import annotations

import numpy as np

from .kdtree import cKDTree


# Queries whose radii lie within this factor of each other share one bounded k-nearest
# search (at the group's largest radius; the pairs beyond a query's own are dropped).
RADIUS_GROUP_RATIO = 1.25


def pairs_within(queries: np.ndarray, radius: np.ndarray, points: np.ndarray, points_tree: cKDTree | None = None,
                 poll=None):
    """Indices (qi, pi) and distances of all pairs with |q - p| < radius[q] (or one radius
    for all; with per-query radii the pairs come ordered by query).  ``poll`` (a stop check that raises to cancel) runs before
    every chunk of queries."""
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if len(queries) == 0 or len(points) == 0:
        return empty
    # A tree made for this one call: sliding-midpoint splits, nodes not compacted, which build
    # ~2.5x faster than the balanced, compacted default (600k points: 0.13 against 0.33 s) and
    # answer these bounded queries as fast; sppm builds one per photon batch (two in media).
    tree = points_tree if points_tree is not None else cKDTree(points, balanced_tree=False, compact_nodes=False)
    if np.ndim(radius) == 0:
        return _pairs_within_one_radius(queries, np.arange(len(queries)), float(radius), tree, poll)
    radius = np.asarray(radius, np.float64)
    valid = np.nonzero(np.isfinite(radius) & (radius > 0))[0]
    if len(valid) == 0:
        return empty
    # Groups of queries of similar radius, each one bounded k-nearest search.
    group = np.floor(np.log(radius[valid]) / np.log(RADIUS_GROUP_RATIO)).astype(np.int64)
    order = np.argsort(group, kind="stable")
    rows, group = valid[order], group[order]
    starts = np.flatnonzero(np.r_[True, group[1:] != group[:-1], True])
    out_q, out_p, out_d = [], [], []
    for lo, hi in zip(starts[:-1], starts[1:]):
        members = rows[lo:hi]
        qi, pj, dist = _pairs_within_one_radius(queries, members, float(radius[members].max()), tree, poll)
        keep = dist < radius[qi]
        out_q.append(qi[keep])
        out_p.append(pj[keep])
        out_d.append(dist[keep])
    qi, pj, dist = np.concatenate(out_q), np.concatenate(out_p), np.concatenate(out_d)
    by_query = np.argsort(qi, kind="stable")
    return qi[by_query], pj[by_query], dist[by_query]


def _pairs_within_one_radius(queries, rows, radius, tree, poll=None, k=16, chunk=1 << 15):
    """pairs_within of the queries ``rows`` for one radius: bounded k-nearest queries, k
    growing 4x for the queries that found k neighbours in range (their first answer is
    discarded, not merged)."""
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if not (np.isfinite(radius) and radius > 0) or len(rows) == 0:
        return empty
    out_q, out_p, out_d = [], [], []
    for lo in range(0, len(rows), chunk):
        if poll is not None:
            poll()
        todo = rows[lo:lo + chunk]
        kk = min(k, tree.n)
        while len(todo):
            dist, idx = tree.query(queries[todo], k=kk, distance_upper_bound=radius)
            dist, idx = dist.reshape(len(todo), kk), idx.reshape(len(todo), kk)
            found = dist < radius
            full = found[:, -1] & (kk < tree.n)
            found &= ~full[:, None]
            qi, col = np.nonzero(found)
            out_q.append(todo[qi])
            out_p.append(idx[qi, col].astype(np.int64))
            out_d.append(dist[qi, col])
            todo = todo[full]
            kk = min(4 * kk, tree.n)
    if not out_q:
        return empty
    return np.concatenate(out_q), np.concatenate(out_p), np.concatenate(out_d)
