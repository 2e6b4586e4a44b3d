"""core.aovs against exact values: an orthographic camera looking straight down at flat
surfaces, where every ray of a pixel sees the same thing, so each pass is exact."""
from dataclasses import replace

import numpy as np
import pytest

from builders import geometry, look_at, quad
from kaustika.core.aovs import BACKGROUND_DEPTH, CHANNELS, Mist, data_passes
from kaustika.core.scene import Camera, Materials, Scene

SIZE = 8


def top_down(parts, rows, world=(0.0, 0.0, 0.0), height=1.0):
    """An orthographic camera at z = height looking down -z over x, y in [-1, 1]."""
    cam = Camera(kind="ORTHO", to_world=look_at((0.0, 0.0, height), (0.0, 0.0, 0.0), up=(0, 1, 0)),
                 frame=(-1.0, -1.0, 1.0, 1.0), width=SIZE, height=SIZE, clip_start=1e-3)
    geo = geometry(parts) if parts else geometry([])
    return Scene(geometry=geo, materials=Materials.from_rows(rows), camera=cam, world_radiance=np.array(world))


FLOOR = quad((-5.0, -5.0, 0.0), (10.0, 0.0, 0.0), (0.0, 10.0, 0.0))       # faces +z


def test_diffuse_floor():
    scene = top_down([(FLOOR, 0)], [dict(name="floor", base_color=(0.6, 0.3, 0.2), specular=0.0)])
    out = data_passes(scene, list(CHANNELS), object_index=np.full(2, 7), material_index=np.array([3.0]),
                      mist=Mist(start=0.5, depth=2.0, falloff=1.0))
    assert all(np.all(np.isfinite(v)) for v in out.values())
    np.testing.assert_allclose(out["Depth"], 1.0, atol=1e-5)
    np.testing.assert_allclose(out["Position"][..., 2], 0.0, atol=1e-5)
    np.testing.assert_allclose(out["Normal"], np.broadcast_to([0, 0, 1], out["Normal"].shape), atol=1e-6)
    # Cycles' camera space looks down +z: a surface facing the camera has normal z = -1.
    np.testing.assert_allclose(out["Denoising Normal"], np.broadcast_to([0, 0, -1], out["Normal"].shape), atol=1e-6)
    np.testing.assert_allclose(out["Denoising Albedo"], np.broadcast_to([0.6, 0.3, 0.2], out["Normal"].shape),
                               atol=1e-6)
    # Ray lengths from the near clip plane (where camera rays start), as Cycles' ray_length - tmin.
    np.testing.assert_allclose(out["Denoising Depth"], 1.0 - 1e-3, atol=1e-5)
    np.testing.assert_allclose(out["Mist"], 0.25, atol=1e-5)            # (1 - 0.5) / 2
    assert np.all(out["Object Index"] == 7) and np.all(out["Material Index"] == 3)


def test_albedo_through_a_mirror_is_the_product():
    """A smooth metal floor (F0 0.9) reflects the view up to a diffuse ceiling (0.5) at
    z = 2: the features are the ceiling's, the albedo 0.9 x 0.5."""
    ceiling = quad((-5.0, -5.0, 2.0), (0.0, 10.0, 0.0), (10.0, 0.0, 0.0))   # faces -z
    scene = top_down([(FLOOR, 0), (ceiling, 1)],
                     [dict(name="mirror", base_color=(0.9, 0.9, 0.9), metallic=1.0, roughness=0.0),
                      dict(name="ceiling", base_color=(0.5, 0.5, 0.5), specular=0.0)])
    out = data_passes(scene, ["Denoising Albedo", "Denoising Normal", "Denoising Depth", "Normal"])
    np.testing.assert_allclose(out["Denoising Albedo"], 0.45, atol=1e-5)
    # The ceiling faces down, the way the camera looks: +z in Cycles' camera space.
    np.testing.assert_allclose(out["Denoising Normal"], np.broadcast_to([0, 0, 1], out["Normal"].shape), atol=1e-6)
    # Denoising Depth adds each segment's length while the features are pending, times the
    # mean throughput so far (Cycles: average(denoising_feature_throughput) * depth).
    np.testing.assert_allclose(out["Denoising Depth"], 1.0 - 1e-3 + 0.9 * 2.0, atol=1e-4)
    np.testing.assert_allclose(out["Normal"][..., 2], 1.0, atol=1e-6)   # the data pass: the mirror's


def test_rough_metal_is_its_own_albedo():
    """Above Cycles' roughness threshold (alpha > 0.075) a glossy lobe counts as diffuse-like."""
    scene = top_down([(FLOOR, 0)], [dict(name="rough", base_color=(0.9, 0.5, 0.1), metallic=1.0, roughness=0.5)])
    out = data_passes(scene, ["Denoising Albedo"])
    np.testing.assert_allclose(out["Denoising Albedo"], np.broadcast_to([0.9, 0.5, 0.1], out["Denoising Albedo"].shape),
                               atol=1e-6)


def test_background():
    scene = top_down([], [dict(name="none")], world=(0.2, 0.3, 0.4))
    out = data_passes(scene, ["Depth", "Normal", "Mist", "Denoising Albedo", "Denoising Normal", "Object Index"])
    assert np.all(out["Depth"] == np.float32(BACKGROUND_DEPTH))
    assert np.all(out["Normal"] == 0) and np.all(out["Denoising Normal"] == 0) and np.all(out["Object Index"] == 0)
    np.testing.assert_allclose(out["Mist"], 1.0)
    # Cycles adds the world seen by a feature ray to the albedo.
    np.testing.assert_allclose(out["Denoising Albedo"], np.broadcast_to([0.2, 0.3, 0.4], out["Normal"].shape), atol=1e-6)


def test_stops_when_asked_and_refuses_unknown_passes():
    scene = top_down([(FLOOR, 0)], [dict(name="floor")])
    assert data_passes(scene, ["Depth"], should_stop=lambda: True) is None
    with pytest.raises(ValueError, match="Glossy Direct"):
        data_passes(scene, ["Glossy Direct"])


def test_thin_lens_blurs_the_averaged_passes_not_the_centre_ones():
    """Out of focus, the albedo of a floor split into two colours is as blurred as the
    image (its samples go through the lens); Depth, from the centre ray, stays exact."""
    left = quad((-5.0, -5.0, 0.0), (5.0, 0.0, 0.0), (0.0, 10.0, 0.0))
    right = quad((0.0, -5.0, 0.0), (5.0, 0.0, 0.0), (0.0, 10.0, 0.0))
    rows = [dict(name="dark", base_color=(0.2,) * 3, specular=0.0), dict(name="light", base_color=(0.8,) * 3,
                                                                        specular=0.0)]

    def blurred_columns(lens_radius):
        scene = top_down([(left, 0), (right, 1)], rows)
        scene.camera = replace(scene.camera, width=16, height=16, lens_radius=lens_radius, focus_distance=10.0)
        out = data_passes(scene, ["Denoising Albedo", "Depth"])
        np.testing.assert_allclose(out["Depth"], 1.0, atol=1e-5)
        a = out["Denoising Albedo"][..., 0].mean(axis=0)
        return int(np.sum((a > 0.25) & (a < 0.75)))
    # Blur radius on the floor 0.3 |1 - 1/10| = 0.27 = 2.2 pixels of 0.125.
    assert blurred_columns(0.0) <= 2 < 4 <= blurred_columns(0.3)


def test_non_finite_values_are_written_as_zero_and_reported():
    """A bad input (here a NaN material pass index) gives 0 in the pass and one warning that
    names the pass and counts the values, instead of a silent NaN or a silent 0."""
    scene = top_down([(FLOOR, 0)], [dict(name="floor", base_color=(0.6, 0.3, 0.2), specular=0.0)])
    said = []
    out = data_passes(scene, ["Material Index", "Depth"], material_index=np.array([np.nan]), warn=said.append)
    assert np.all(out["Material Index"] == 0) and np.all(np.isfinite(out["Depth"]))
    assert said == [f"the Material Index pass had {SIZE * SIZE} non-finite values; they were written as 0"]
