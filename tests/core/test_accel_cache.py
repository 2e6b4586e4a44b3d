"""core.accel.AcceleratorCache: renders of the same Geometry object share one Embree scene
(the rendered viewport's restarts), and each gives exactly the image of a render that builds
its own, also when the camera moved far enough to change the scene's size (the offset floor
follows the scene radius, core.accel)."""
from __future__ import annotations

import dataclasses

import numpy as np

from builders import cornell_scene
from kaustika.core.accel import AcceleratorCache
from kaustika.core.render import render
from kaustika.core.settings import RenderSettings


def test_renders_through_the_cache_share_embree_and_match_their_own_builds():
    scene = cornell_scene(size=16)
    settings = RenderSettings().replace(algorithm="pt", passes=2, processes=1, seed=3, max_depth=3)
    to_world = np.array(scene.camera.to_world, np.float64)
    to_world[:3, 3] += to_world[:3, :3] @ np.array([0.0, 0.0, 6.0])     # backwards, out of the box
    moved = dataclasses.replace(scene, camera=dataclasses.replace(scene.camera, to_world=to_world))
    assert moved.bounding_sphere()[1] > 2.0 * scene.bounding_sphere()[1]
    cache = AcceleratorCache()
    near, _ = render(scene, settings, accelerators=cache)
    far, _ = render(moved, settings, accelerators=cache)
    assert cache.builds == 1
    np.testing.assert_array_equal(near, render(scene, settings)[0])
    np.testing.assert_array_equal(far, render(moved, settings)[0])
    assert not np.array_equal(near, far)
    # Another Geometry object (a new export) gets an Embree scene of its own.
    edited = dataclasses.replace(scene, geometry=dataclasses.replace(scene.geometry))
    render(edited, settings, accelerators=cache)
    assert cache.builds == 2
    cache.close()
