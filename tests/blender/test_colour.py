"""Image textures in colour spaces of Blender's OCIO config (issue 20, item 3): the pixels
reach the core converted to scene linear as Cycles converts them.

* Unit level: engine.colour converts a known colour as the config defines it -- ACEScg by
  the published AP1 -> Rec.709 matrix (Bradford adaptation from the ACES white to D65),
  AgX Log by its own transform read from config.ocio (lg2 allocation, inset matrix,
  Rec.2020 -> Rec.709).
* Render level: a diffuse plane textured with a 2 x 2 float EXR tagged ACEScg, and one
  tagged AgX Log, seen from straight above under a uniform white world of strength 1: an
  unoccluded diffuse surface under a uniform sky reflects radiance = albedo, so every
  texel's interior is its scene-linear colour.  Kaustika `pt` against Cycles on the same
  .blend (per channel means within 2 % and z <= 4, per-pixel relMSE within noise as in
  test_conformance.py), and the interiors against the converted colours.  Read as linear
  (the behaviour before the conversion) the ACEScg plane's red texel is 0.50 where Cycles
  shows 0.72, the AgX Log plane's grey 0.42 where Cycles shows 0.25: both render tests
  fail for both planes; without the clamp of out-of-gamut components the green texels
  render black (the core discards negative samples) and both fail again.
"""
from __future__ import annotations

import os
import re

import numpy as np
import pytest

import references
import stats as S
from scene_building import empty_file_with_camera

SIZE = 32
TEXELS = 2            # the texture is TEXELS x TEXELS; each texel covers SIZE / TEXELS pixels
PASSES = 8
SAMPLES_PER_PASS = 4
SEEDS = (41, 42)
REF_SPP = 64
REF_SEEDS = (0, 1)
NOISE_RATIO = 2.0
NOISE_FLOOR = 2e-4    # as test_conformance.py: the pixel filter's sampling difference

# File values (top-down rows) per colour space: saturated enough that reading them as
# linear is far off.  The ACEScg green (0.15, 0.45, 0.20) is outside Rec.709's gamut
# (-0.041, 0.492, 0.169): Cycles shades the negative red as 0, so must Kaustika.
FILE_VALUES = {
    "ACEScg": [[(0.50, 0.20, 0.10), (0.15, 0.45, 0.20)],
               [(0.12, 0.15, 0.55), (0.40, 0.40, 0.40)]],
    "AgX Log": [[(0.45, 0.40, 0.37), (0.37, 0.44, 0.38)],
                [(0.37, 0.39, 0.45), (0.42, 0.42, 0.42)]],
}
# Published AP1 (ACEScg) -> linear Rec.709 / sRGB primaries, D60 -> D65 Bradford
# (e.g. colour-science's RGB_to_RGB; OCIO's ACES builtins).
AP1_TO_REC709 = np.array([[1.70505, -0.62179, -0.08326],
                          [-0.13026, 1.14080, -0.01055],
                          [-0.02400, -0.12897, 1.15297]])
# ITU-R BT.2087: linear Rec.2020 -> linear Rec.709 (same D65 white).
REC2020_TO_REC709 = np.array([[1.66049, -0.58764, -0.07285],
                              [-0.12455, 1.13290, -0.00835],
                              [-0.01815, -0.10058, 1.11873]])


def _config_text():
    from kaustika.engine import colour
    path = colour.blender_ocio_config()
    assert path is not None and os.path.isfile(path), "Blender's config.ocio not found through bpy"
    with open(path, encoding="utf-8") as f:
        return f.read()


def _agx_log_to_rec709(x):
    """AgX Log -> linear Rec.709 from the config's own definition of AgX Log:
    to_scene_reference = inverse lg2 allocation, inverse inset matrix, Rec.2020."""
    text = _config_text()
    block = text[text.index("name: AgX Log"):]
    block = block[block.index("to_scene_reference"):]
    lo, hi = (float(v) for v in re.search(r"allocation: lg2, vars: \[([-\d.]+), ([-\d.]+)\]", block).groups())
    m = [float(v) for v in re.search(r"matrix: \[([^\]]+)\]", block).group(1).split(",")]
    inset = np.array(m).reshape(4, 4)[:3, :3]
    lin2020 = np.linalg.solve(inset, 2.0 ** (lo + np.asarray(x, float) * (hi - lo)))
    return REC2020_TO_REC709 @ lin2020


def test_acescg_converts_by_the_ap1_matrix(bpy_session):
    from kaustika.engine import colour
    rgb = np.array(FILE_VALUES["ACEScg"], np.float32).reshape(-1, 3)
    got = colour.convert(rgb, "ACEScg")
    assert np.allclose(got, rgb @ AP1_TO_REC709.T, atol=2e-4), got


def test_agx_log_converts_as_the_config_defines_it(bpy_session):
    from kaustika.engine import colour
    rgb = np.array(FILE_VALUES["AgX Log"], np.float32).reshape(-1, 3)
    got = colour.convert(rgb, "AgX Log")
    want = np.array([_agx_log_to_rec709(c) for c in rgb])
    assert np.allclose(got, want, rtol=2e-3, atol=1e-5), (got, want)


def test_short_paths_and_unknown_names(bpy_session):
    from kaustika.core.textures import srgb_to_linear
    from kaustika.engine import colour
    px = np.array([[[0.5, 0.25, 0.125, 0.5]]], np.float32)
    for space in ("Non-Color", "Linear Rec.709"):
        out, warning = colour.to_scene_linear(px, space, True, "img")
        assert out is px and warning is None
    out, warning = colour.to_scene_linear(px, "sRGB", True, "img")
    assert warning is None and np.array_equal(out, srgb_to_linear(px[..., :3]))
    out, warning = colour.to_scene_linear(px, "No Such Space", False, "img")
    assert out is px and "'img'" in warning and "'No Such Space'" in warning


def _write_exr(path, rows):
    import OpenImageIO as oiio
    px = np.ascontiguousarray(np.array(rows, np.float32))
    h, w, c = px.shape
    out = oiio.ImageOutput.create(path)
    out.open(path, oiio.ImageSpec(w, h, c, "float"))
    out.write_image(px)
    out.close()


def _textured_plane_file(bpy, directory, space):
    """A .blend: the 2 m plane filling an orthographic camera's frame, Diffuse BSDF on an
    image texture (Closest) of FILE_VALUES[space] tagged ``space``, white world of strength 1."""
    stem = os.path.join(directory, space.replace(" ", "_").replace(".", ""))
    _write_exr(stem + ".exr", FILE_VALUES[space])
    scene = empty_file_with_camera(bpy, location=(0.0, 0.0, 3.0))
    cam = scene.camera.data
    cam.type, cam.ortho_scale = "ORTHO", 2.0
    scene.render.resolution_x = scene.render.resolution_y = SIZE
    scene.render.resolution_percentage = 100
    world = bpy.data.worlds.new("World")
    world.use_nodes = True
    bg = world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    bg.inputs["Strength"].default_value = 1.0
    scene.world = world
    mat = bpy.data.materials.new("Textured")
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    diffuse = nt.nodes.new("ShaderNodeBsdfDiffuse")
    tex = nt.nodes.new("ShaderNodeTexImage")
    tex.interpolation = "Closest"
    tex.image = bpy.data.images.load(stem + ".exr", check_existing=False)
    tex.image.colorspace_settings.name = space
    nt.links.new(tex.outputs["Color"], diffuse.inputs["Color"])
    nt.links.new(diffuse.outputs[0], out.inputs["Surface"])
    me = bpy.data.meshes.new("Plane")
    me.from_pydata([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], [], [(0, 1, 2, 3)])
    uv = me.uv_layers.new(name="UVMap")
    for loop, corner in zip(me.loops, ((0, 0), (1, 0), (1, 1), (0, 1))):
        uv.data[loop.index].uv = corner
    me.materials.append(mat)
    ob = bpy.data.objects.new("Plane", me)
    scene.collection.objects.link(ob)
    bpy.ops.wm.save_as_mainfile(filepath=stem + ".blend")
    # The fixtures take a scene name relative to the scenes directory; an absolute path
    # (without .blend) names this file instead, and its Cycles references sit beside it.
    return stem


def _texel_interiors(img):
    """Mean RGB of each texel's interior (top-down rows), away from the pixel filter's
    reach across texel edges."""
    step = SIZE // TEXELS
    px = S.rgb(img)
    return np.array([[px[i * step + 3:(i + 1) * step - 3, j * step + 3:(j + 1) * step - 3].reshape(-1, 3).mean(axis=0)
                      for j in range(TEXELS)] for i in range(TEXELS)])


@pytest.fixture(scope="module", params=["ACEScg", "AgX Log"])
def textured_plane(request, bpy_session, tmp_path_factory, kaustika_render, cycles_reference):
    space = request.param
    stem = _textured_plane_file(bpy_session, str(tmp_path_factory.mktemp("colour")), space)
    runs = [kaustika_render(stem, seed=s, passes=PASSES, samples_per_pass=SAMPLES_PER_PASS) for s in SEEDS]
    refs = [cycles_reference(stem, REF_SPP, s) for s in REF_SEEDS]
    return space, [r[0] for r in runs], refs, runs[0][1]


def test_textured_plane_matches_cycles(textured_plane):
    space, xs, refs, stats = textured_plane
    assert not any(space in w for w in stats.get("warnings", [])), stats.get("warnings")
    x, r = np.mean(xs, axis=0), np.mean(refs, axis=0)
    for c in range(3):
        t = S.mean_test(x[..., c], r[..., c])
        assert t.ok(rel_tol=0.02, z_max=4.0), f"{space} channel {'RGB'[c]}: {t}"
    noise = S.relmse_noise_ratio(xs, refs)
    assert noise.observed <= NOISE_RATIO * noise.expected + NOISE_FLOOR, f"{space}: {noise}"


def test_texel_interiors_are_the_converted_colours(textured_plane):
    from kaustika.engine import colour
    space, xs, _, _ = textured_plane
    want = np.maximum(colour.convert(np.array(FILE_VALUES[space], np.float32), space), 0.0)
    got = _texel_interiors(np.mean(xs, axis=0))
    assert np.allclose(got, want, rtol=0.02, atol=2e-3), f"{space}: {got.tolist()} vs {want.tolist()}"
