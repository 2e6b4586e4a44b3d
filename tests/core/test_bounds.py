"""core.scene.Scene.bounds: the corners reduced in float32 without a float64 copy give the
bounds of every finite point, as the float64 reduction over all points did; points with a
NaN or infinite coordinate are left out."""
from __future__ import annotations

import dataclasses

import numpy as np

from builders import cornell_scene


def _reference(scene):
    """The float64 reduction over every finite point (geometry, non-sun lamps, camera)."""
    from kaustika.core.scene import LIGHT_SUN
    pts = [scene.geometry.vertices.reshape(-1, 3).astype(np.float64),
           scene.lights.position[scene.lights.kind != LIGHT_SUN], scene.camera.to_world[:3, 3][None]]
    allp = np.concatenate([p for p in pts if len(p)])
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    return allp.min(axis=0), allp.max(axis=0)


def _with_vertices(scene, vertices):
    return dataclasses.replace(scene, geometry=dataclasses.replace(scene.geometry, vertices=vertices))


def test_bounds_of_finite_corners_match_the_float64_reduction():
    scene = cornell_scene(size=8)
    rng = np.random.default_rng(4)
    vertices = rng.normal(scale=3.0, size=(3_000_000 // 9 + 7, 3, 3)).astype(np.float32)  # > one 2^20 chunk
    scene = _with_vertices(scene, vertices)
    lo, hi = scene.bounds()
    ref_lo, ref_hi = _reference(scene)
    np.testing.assert_array_equal(lo, ref_lo)
    np.testing.assert_array_equal(hi, ref_hi)
    # Points with a non-finite coordinate are left out, whole (the others' extremes stay).
    spoiled = vertices.copy()
    spoiled[5, 1, 2] = np.nan
    spoiled[len(spoiled) - 3, 0, 0] = np.inf
    spoiled[len(spoiled) // 2, 2, 1] = -1e30      # finite and far: it counts
    scene = _with_vertices(scene, spoiled)
    lo, hi = scene.bounds()
    ref_lo, ref_hi = _reference(scene)
    assert np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and lo[1] == np.float32(-1e30)
    np.testing.assert_array_equal(lo, ref_lo)
    np.testing.assert_array_equal(hi, ref_hi)
    # No geometry at all: the lamps and the camera bound it.
    scene = _with_vertices(scene, np.zeros((0, 3, 3), np.float32))
    np.testing.assert_array_equal(scene.bounds()[0], _reference(scene)[0])
