"""Render passes through Blender's pipeline: the view layer's enabled data passes land in
the RenderResult (read back from a multilayer EXR), agree with Cycles' passes on the same
.blend, and every enabled pass Kaustika cannot produce is named in one warning.

Tolerances.  The data passes are geometry, not light transport: away from edges both
renderers see one surface under the whole pixel filter, so Depth / Position (one ray
through the pixel's centre in Kaustika, Cycles' sample 0) and the averaged Normal /
Denoising Albedo / Denoising Normal agree to float32 ray-hit precision (measured: Depth
within 2.5e-4 at 3-5 m, albedo to 1e-7).  Where the filter support (3 x 3 pixels for
Blender's 1.5 px Blackman-Harris) spans an edge, each renderer's average is a different
16-sample estimate of a mix of the surfaces there: the two may differ by what sampling
allows (beyond_sampling_bound), in at most 1 % of the pixels.  Passes that vary within a
pixel even on one surface (Mist, Denoising Depth) get the sampling bound alone.
"""
from __future__ import annotations

import os

import numpy as np
import pytest

from layers import render_layers

DATA_PASSES = {"Depth", "Mist", "Position", "Normal", "UV", "Object Index", "Material Index",
               "Denoising Normal", "Denoising Albedo", "Denoising Depth"}


def number_objects(scene) -> dict:
    """Object pass_index 1, 2, ... and material pass_index 10, 11, ... (name order)."""
    numbers = {}
    for i, ob in enumerate(sorted((o for o in scene.objects if o.type == "MESH"), key=lambda o: o.name)):
        ob.pass_index = i + 1
        numbers[ob.name] = i + 1
    materials = {m for o in scene.objects if o.type == "MESH" for m in o.data.materials if m is not None}
    for i, mat in enumerate(sorted(materials, key=lambda m: m.name)):
        mat.pass_index = 10 + i
    return numbers


@pytest.fixture(scope="module")
def cornell_layers(scenes, tmp_path_factory):
    out = tmp_path_factory.mktemp("passes")
    blend = os.path.join(scenes, "cornell.blend")
    k, stats = render_layers(blend, str(out / "k.exr"), "KAUSTIKA", prepare=number_objects)
    c, _ = render_layers(blend, str(out / "c.exr"), "CYCLES", prepare=number_objects)
    return k, c, stats


def support_range(img: np.ndarray, radius: int = 1):
    """Per pixel and channel, the min and max over its (2 radius + 1)^2 neighbourhood
    (radius 1: the pixel filter's support), edges clamped."""
    r = radius
    p = np.pad(img, ((r, r), (r, r), (0, 0)), mode="edge")
    h, w = img.shape[:2]
    stack = np.stack([p[dy:dy + h, dx:dx + w] for dy in range(2 * r + 1) for dx in range(2 * r + 1)])
    return stack.min(axis=0), stack.max(axis=0)


def interior(*images, tol: float) -> np.ndarray:
    """Pixels whose 3 x 3 support holds one value (within tol) in every given image."""
    mask = np.ones(images[0].shape[:2], bool)
    for img in images:
        lo, hi = support_range(img)
        mask &= np.all(hi - lo <= tol, axis=2)
    return mask


def beyond_sampling_bound(k: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Pixels where two 16-sample means differ by more than sampling allows.  Each is a
    mean of values spread over a range R (taken over the 5 x 5 pixels whose values come
    from the surfaces under this pixel's support): its standard deviation is at most
    R / (2 sqrt(16)), the difference's sqrt(2) times that; 4 of those are allowed, plus
    float32 noise.  The frame's outer ring is left out: its filter reaches beyond the
    frame, where no pixel shows the range."""
    lo, hi = support_range(c, radius=2)
    bound = 4.0 * np.sqrt(2.0) * (hi - lo) / (2.0 * np.sqrt(16)) + 1e-3
    return np.any(np.abs(k - c) > bound, axis=2)[1:-1, 1:-1]


def test_result_holds_the_enabled_passes(cornell_layers):
    k, c, stats = cornell_layers
    assert set(k) == {"Combined"} | DATA_PASSES
    assert set(k) <= set(c)            # the same names and channels as Cycles writes
    for name in DATA_PASSES:
        assert k[name].shape == c[name].shape, name
        assert np.all(np.isfinite(k[name])), name
    assert not [w for w in stats["warnings"] if "render pass" in w]


def test_no_pass_enabled_gives_combined_alone(scenes, tmp_path):
    k, stats = render_layers(os.path.join(scenes, "cornell.blend"), str(tmp_path / "k.exr"), "KAUSTIKA",
                             flags=(), denoising_data=False, passes=1)
    assert set(k) == {"Combined"}


def test_depth_and_position_match_cycles(cornell_layers):
    k, c, _ = cornell_layers
    depth_k, depth_c = k["Depth"][..., 0], c["Depth"][..., 0]
    assert depth_c.max() < 100            # the box fills the frame: no background here
    assert np.max(np.abs(depth_k - depth_c) / depth_c) < 1e-3
    assert np.max(np.abs(k["Position"] - c["Position"])) < 5e-3


def test_normal_and_denoising_features_match_cycles(cornell_layers):
    k, c, _ = cornell_layers
    inside = interior(c["Normal"], c["Denoising Albedo"], tol=1e-4)
    assert inside.mean() > 0.3            # much of the image is away from edges (45 % at 48^2)
    for name in ("Normal", "Denoising Normal", "Denoising Albedo", "Denoising Depth"):
        d = np.abs(k[name] - c[name])
        # Denoising Depth is the mean ray length, which varies over the pixel even on one
        # surface: only the bound below applies to it.
        if name != "Denoising Depth":
            assert d[inside].max() < 1e-3, f"{name}: {d[inside].max():.3g} away from edges"
        outside = beyond_sampling_bound(k[name], c[name])
        assert outside.mean() < 0.01, f"{name}: {outside.sum()} pixels beyond their bound"


def test_mist_matches_cycles(scenes, tmp_path):
    def near_mist(scene):
        mist = scene.world.mist_settings
        mist.start, mist.depth, mist.falloff = 3.0, 2.0, "LINEAR"
    blend = os.path.join(scenes, "cornell.blend")
    k, _ = render_layers(blend, str(tmp_path / "k.exr"), "KAUSTIKA", flags=("use_pass_mist", "use_pass_normal"),
                         denoising_data=False, prepare=near_mist, passes=1)
    c, _ = render_layers(blend, str(tmp_path / "c.exr"), "CYCLES", flags=("use_pass_mist", "use_pass_normal"),
                         denoising_data=False, prepare=near_mist)
    assert 0.1 < c["Mist"].mean() < 0.9          # the settings put the box inside the mist ramp
    # The distance varies over a pixel even on one surface: the sampling bound applies.
    assert beyond_sampling_bound(k["Mist"], c["Mist"]).mean() < 0.01
    assert abs(float(k["Mist"].mean() - c["Mist"].mean())) < 2e-3


def test_object_and_material_index(cornell_layers):
    k, c, _ = cornell_layers
    ob, mat = k["Object Index"][..., 0], k["Material Index"][..., 0]
    # Whole numbers (never an average across an edge), those assigned, and Cycles' wherever
    # the pixel's support sees one object.
    assert set(np.unique(ob)) <= set(range(1, 8)) and len(np.unique(ob)) >= 5
    assert set(np.unique(mat)) <= set(range(10, 20)) and len(np.unique(mat)) >= 2
    one = interior(c["Object Index"], c["Material Index"], tol=0.0)
    assert np.array_equal(ob[one], c["Object Index"][..., 0][one])
    assert np.array_equal(mat[one], c["Material Index"][..., 0][one])


def test_one_warning_per_pass_kaustika_cannot_produce(scenes, tmp_path):
    def extra(scene):
        layer = scene.view_layers[0]
        layer.use_pass_ambient_occlusion = True
        layer.use_pass_subsurface_direct = True
        layer.use_pass_cryptomatte_object = True
        layer.aovs.add().name = "dirt"
    k, stats = render_layers(os.path.join(scenes, "cornell.blend"), str(tmp_path / "k.exr"), "KAUSTIKA",
                             flags=("use_pass_z",), denoising_data=False, prepare=extra, passes=1)
    warned = [w for w in stats["warnings"] if "render pass" in w]
    expected = ["Ambient Occlusion", "Subsurface Direct", "Cryptomatte Object", "AOV 'dirt'"]
    assert len(warned) == len(expected), warned
    for name in expected:
        assert sum(f"'{name}'" in w or name in w for w in warned) == 1, (name, warned)
    assert "Depth" in k and "Ambient Occlusion" not in k


def test_denoising_features_through_glass_match_cycles(scenes, tmp_path):
    """Seen through the smooth glass ball, the albedo and normal are those of the surface
    behind it (reflected or refracted: each sample picks one), as Cycles'.  Per pixel both
    are 16-sample estimates; their means over the ball agree within 4 standard errors of
    the per-pixel differences."""
    def number(scene):
        scene.objects["GlassBall"].pass_index = 1
    blend = os.path.join(scenes, "glass_caustic.blend")
    flags = ("use_pass_object_index",)
    k, _ = render_layers(blend, str(tmp_path / "k.exr"), "KAUSTIKA", flags=flags, prepare=number, passes=1)
    c, _ = render_layers(blend, str(tmp_path / "c.exr"), "CYCLES", flags=flags, prepare=number)
    ball = (k["Object Index"][..., 0] == 1) & (c["Object Index"][..., 0] == 1)
    assert ball.sum() > 50
    for name in ("Denoising Albedo", "Denoising Normal"):
        d = (k[name] - c[name])[ball]
        bound = 4.0 * np.sqrt(np.mean(d ** 2, axis=0) / len(d)) + 1e-4
        assert np.all(np.abs(d.mean(axis=0)) <= bound), (name, d.mean(axis=0), bound)
    # Not the glass's own colour: the floor seen through it is darker than white glass.
    assert k["Denoising Albedo"][ball].mean() < 0.8


def test_data_passes_are_timed(cornell_layers, scenes, tmp_path):
    _, _, stats = cornell_layers
    assert stats["phases"]["data_passes"] > 0 and "data passes" in stats["status"]
    _, plain = render_layers(os.path.join(scenes, "cornell.blend"), str(tmp_path / "k.exr"), "KAUSTIKA",
                             flags=(), denoising_data=False, passes=1)
    assert "data_passes" not in plain["phases"] and "data passes" not in plain["status"]


def test_uv_matches_cycles(conformance_scenes, tmp_path):
    """A UV-mapped ball on a floor without a UV map: (u, v, 1) on the ball, 0 on the floor."""
    blend = os.path.join(conformance_scenes, "image_srgb.blend")
    flags = ("use_pass_uv", "use_pass_normal")
    k, _ = render_layers(blend, str(tmp_path / "k.exr"), "KAUSTIKA", flags=flags, denoising_data=False, passes=1)
    c, _ = render_layers(blend, str(tmp_path / "c.exr"), "CYCLES", flags=flags, denoising_data=False)
    assert 0.05 < c["UV"][..., 2].mean() < 0.95           # both kinds of mesh in view
    inside = interior(c["Normal"], c["UV"], tol=1e-2)
    assert np.abs(k["UV"] - c["UV"])[inside].max() < 2e-3
    assert beyond_sampling_bound(k["UV"], c["UV"]).mean() < 0.01


def test_view_layer_panel_offers_the_passes_kaustika_writes(bpy_session):
    """Blender's Passes panels list EEVEE and Workbench only: Kaustika's own panel shows a
    toggle for every data and lighting pass it writes (and Cycles' Denoising Data, and
    Kaustika's Caustics setting), each a real property; the world's Mist settings panel is
    shown too."""
    import types
    bpy = bpy_session
    from kaustika.core.light_passes import LIGHT_PASSES, VOLUME_PASSES
    from kaustika.engine.passes import DATA_PASSES
    from kaustika.ui.panels import VIEWLAYER_PT_kaustika_passes, pass_toggles
    scene = bpy.context.scene
    scene.render.engine = "KAUSTIKA"
    layer = scene.view_layers[0]
    toggles = pass_toggles(layer, scene)
    props = {prop for _, prop, _ in toggles}
    assert props == {"use_pass_combined", "denoising_store_passes", "caustics_pass"} \
        | {p for p, _, _, _ in DATA_PASSES} | {p for _, p in LIGHT_PASSES + VOLUME_PASSES}
    assert all(hasattr(owner, prop) for owner, prop, _ in toggles)
    assert VIEWLAYER_PT_kaustika_passes.poll(types.SimpleNamespace(engine="KAUSTIKA", scene=scene))
    assert not VIEWLAYER_PT_kaustika_passes.poll(types.SimpleNamespace(engine="CYCLES", scene=scene))
    assert "KAUSTIKA" in bpy.types.EEVEE_WORLD_PT_mist.COMPAT_ENGINES
