"""core.scene bounds: Geometry.corner_bounds reduces the float32 corners without a float64
copy and gives the bounds of every finite point, as the float64 reduction over all points
did (Scene.bounds adds lamps and camera, vcm.geometry_radius reads it alone); points with a
NaN or infinite coordinate are left out."""
from __future__ import annotations

import dataclasses

import numpy as np

from kaustika.core.integrators.vcm import geometry_radius
from kaustika.core.scene import LIGHT_SUN

from builders import cornell_scene


def _reference(scene):
    """The float64 reduction over every finite point (geometry, non-sun lamps, camera)."""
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


def test_vcm_geometry_radius_is_the_corners_sphere():
    """vcm's merge-radius scale reads the same corner bounds (no camera, no lamps): the
    float64 formula it had, on finite corners, with a NaN corner left out."""
    scene = cornell_scene(size=8)
    rng = np.random.default_rng(5)
    vertices = rng.normal(scale=2.0, size=(400_000, 3, 3)).astype(np.float32)
    vertices[7, 2, 0] = np.nan
    scene = _with_vertices(scene, vertices)
    v = vertices.reshape(-1, 3).astype(np.float64)
    v = v[np.all(np.isfinite(v), axis=1)]
    assert geometry_radius(scene, 1.0) == 0.5 * float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    assert geometry_radius(_with_vertices(scene, np.full((2, 3, 3), np.nan, np.float32)), 1.0) == 1.0
