"""The irradiance cache (core.irradiance_cache): Ward's weights, coverage, and that pm with
the cache renders what pm with a gather at every point renders."""
import numpy as np

from kaustika.core.irradiance_cache import IrradianceCache, place_records
from kaustika.core.render import render
from kaustika.core.settings import RenderSettings

from builders import cornell_scene


def _plane(n, rng):
    x = np.column_stack([rng.uniform(0, 1, n), rng.uniform(0, 1, n), np.zeros(n)])
    return x, np.tile([0.0, 0.0, 1.0], (n, 1)), np.zeros(n, np.int64)


def test_records_cover_every_point_and_interpolate_smooth_values():
    rng = np.random.default_rng(1)
    x, n, mat = _plane(5000, rng)
    field = lambda p: np.column_stack([1 + p[:, 0], 2 + p[:, 1], np.full(len(p), 3.0)])
    calls = []

    def gather(rows):
        calls.append(len(rows))
        return field(x[rows]), np.full(len(rows), 0.2)

    cache = IrradianceCache(accuracy=0.3, r_min=0.01, r_max=1.0)
    value = place_records(cache, x, n, mat, gather, rng)
    assert cache.count == sum(calls) and cache.count < len(x) / 4, cache.count
    # A weighted mean of nearby records of a linear field: within the records' reach.
    err = np.abs(value - field(x)).max()
    assert err < 0.3 * 0.2 * 1.5, err
    assert np.all(value > 0)


def test_records_do_not_cross_materials_or_sides():
    rng = np.random.default_rng(2)
    x, n, mat = _plane(200, rng)
    cache = IrradianceCache(accuracy=0.5, r_min=0.01, r_max=10.0)
    cache.add(x, n, mat, np.ones((len(x), 3)), np.full(len(x), 10.0))
    q = x[:50] + 1e-3
    _, same = cache.lookup(q, n[:50], mat[:50])
    _, other_material = cache.lookup(q, n[:50], mat[:50] + 1)
    _, back_side = cache.lookup(q, -n[:50], mat[:50])
    assert same.all() and not other_material.any() and not back_side.any()


def test_pm_with_cache_matches_pm_without():
    """Same photon maps (same seed), gathering cached or at every point: the images agree
    in the mean of every wall region within the gather noise."""
    scene = cornell_scene(size=32)
    base = {"algorithm": "pm", "passes": 4, "seed": 3, "global_photons": 100_000, "scene_analysis": False,
            "caustic_photons": 0}
    on, st_on = render(scene, RenderSettings.from_mapping({**base, "irradiance_cache": True}))
    off, _ = render(scene, RenderSettings.from_mapping({**base, "irradiance_cache": False}))
    assert st_on.counters["irradiance_cache_records"] > 0
    a, b = on[..., :3], off[..., :3]
    assert abs(a.mean() / b.mean() - 1) < 0.01, (a.mean(), b.mean())
    # 4 x 4 blocks of 8 x 8 pixels: each within 5% (gather noise at 64 rays per pixel).
    blocks = lambda im: im.reshape(4, 8, 4, 8, 3).mean(axis=(1, 3))
    ratio = blocks(a) / np.maximum(blocks(b), 1e-6)
    lit = blocks(b) > 0.02
    assert np.all(np.abs(ratio[lit] - 1) < 0.05), ratio[..., 0]
