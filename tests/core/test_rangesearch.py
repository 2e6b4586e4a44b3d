"""core.rangesearch: the one-radius path (VCM's merging) and the per-query-radius path
(progressive photon mapping, radii grouped by size) find exactly the pairs scipy's ball
queries find, also where a query has many more neighbours than the first k."""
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


def test_per_query_radii_equal_ball_queries():
    """Log-normal radii over two orders of magnitude (many radius groups), a dense cluster
    (k growth) and a zero / non-finite radius: the pairs are exactly those strictly inside
    each query's own radius (what query_ball_point finds, rim excluded), ordered by query."""
    rng = np.random.default_rng(11)
    points = np.concatenate([rng.random((30000, 3)), 0.3 + 0.003 * rng.random((4000, 3))])
    queries = np.concatenate([rng.random((6000, 3)), 0.3 + 0.003 * rng.random((40, 3))])
    radius = np.exp(rng.normal(np.log(0.01), 1.0, len(queries)))
    radius[:3] = (0.0, np.inf, np.nan)
    tree = cKDTree(points)
    qi, pj, d = pairs_within(queries, radius, points, tree)
    expected = set()
    for q, lst in enumerate(tree.query_ball_point(queries[3:], radius[3:])):
        for j in lst:
            if np.linalg.norm(queries[q + 3] - points[j]) < radius[q + 3]:
                expected.add((q + 3, j))
    assert _pair_set(qi, pj) == expected
    assert len(qi) == len(expected)                               # no pair twice
    assert np.all(np.diff(qi) >= 0)                               # ordered by query
    assert np.bincount(qi, minlength=len(queries)).max() > 64     # the k-growth path ran
    np.testing.assert_allclose(d, np.linalg.norm(queries[qi] - points[pj], axis=1))
