"""core.rangesearch: the one-radius path (bounded k-nearest queries, VCM's merging) finds
exactly the pairs of the per-query-radius path (ball queries), also where a query has many
more neighbours than the first k."""
import numpy as np
from scipy.spatial import cKDTree

from kaustika.core.rangesearch import pairs_within


def _pair_set(qi, pj):
    return set(zip(qi.tolist(), pj.tolist()))


def test_one_radius_equals_ball_queries_incl_dense_clusters():
    rng = np.random.default_rng(7)
    sparse = rng.random((20000, 3))
    cluster = 0.5 + 0.002 * rng.random((3000, 3))            # > 16 and > 64 neighbours in range
    points = np.concatenate([sparse, cluster])
    points[:, 2] = np.where(rng.random(len(points)) < 0.5, 0.0, points[:, 2])   # half on a plane
    queries = np.concatenate([rng.random((5000, 3)), 0.5 + 0.002 * rng.random((50, 3))])
    tree = cKDTree(points)
    r = 0.02
    qi, pj, d = pairs_within(queries, r, points, tree)
    qb, pb, db = pairs_within(queries, np.full(len(queries), r), points, tree)
    assert _pair_set(qi, pj) == _pair_set(qb, pb)
    assert len(qi) == len(_pair_set(qi, pj))                    # no pair twice
    assert np.bincount(qi, minlength=len(queries)).max() > 1000   # the k-growth path ran
    np.testing.assert_allclose(d, np.linalg.norm(queries[qi] - points[pj], axis=1))
    assert np.all(d < r)


def test_one_radius_degenerate_inputs():
    points = np.random.default_rng(1).random((10, 3))
    for r in (0.0, np.inf, np.nan):
        assert len(pairs_within(points, r, points)[0]) == 0
    qi, pj, _ = pairs_within(points, 10.0, points)                # every pair, k > n
    assert len(qi) == 100
