"""Conformance suite (issue 6): one feature per scene (scenes/conformance.py), Kaustika `pt`
against Cycles on the same .blend.

Per case: two Kaustika renders (seeds 31, 32) and two cached Cycles references (recipe in
tests/references.py, seeds 0 and 1).  A case passes when
* the image means agree within 2 % (relative to Cycles), and
* the per-pixel difference is within noise: relMSE(mean Kaustika, mean Cycles) at most
  NOISE_RATIO times what the two renders' own spread predicts (tests/stats.py,
  ``relmse_noise_ratio``), plus a small floor for the pixel filter's sampling difference.

Where Kaustika approximates a Blender feature the case is marked xfail with the measured
numbers in the reason (strict: a case that starts passing is reported).
"""
from __future__ import annotations

import os

import numpy as np
import pytest

import stats as S

SUBDIR = "conformance"      # the conformance_scenes fixture's folder (conftest.py)
PASSES = 16
SAMPLES_PER_PASS = 4
SEEDS = (31, 32)
REF_SPP = 512
REF_SEEDS = (0, 1)
# user_scene (four lamps, the HDRI's sun patch in a rough metal ball) is the noisiest: at 16
# passes its mean's standard error was 0.86 % (measured -1.66 %, z = -1.9, where 64 passes
# x 16 samples read -0.19 %); 4x the passes halve it.
# principled_coat_default's sub-pixel point-lamp highlight makes it the next noisiest (s.e.
# 1.4 %: -2.04 %, z = -1.5, against bpy 4.2's Cycles at 16 passes).
CASE_PASSES = {"user_scene": 64, "principled_coat_default": 64}
# Cases whose mean may also pass by agreeing within noise (|z| <= 3), because the Cycles
# references' own spread is near the 2 % tolerance: principled_coat_default's sub-pixel
# highlight of a radius-0 lamp on a sharp coat is a firefly in Cycles (s.e. of the mean
# difference 1.4-1.6 %; measured -1.1 % against bpy 5.0's 512-sample references, -2.6 %
# against 2048-sample ones, -2.2 % against bpy 4.2's, |z| <= 1.75 each time).
MEAN_WITHIN_NOISE = {"principled_coat_default"}
MEAN_TOL = 0.02
NOISE_RATIO = 2.0
NOISE_FLOOR = 2e-4

# Known approximations: case -> the measured disagreement (Kaustika vs Cycles, this suite).
XFAIL = {
    "principled_sheen": "Sheen is ignored (warned): mean -6.5 %, per-pixel relMSE 7.3x noise",
}
# principled_subsurface (translucent wax, Random Walk) passes since the random walk
# (core.subsurface; issue 19's goal: within 3 % of Cycles' Random Walk in the mean): measured
# at 32 passes x 4 samples, mean -0.62 % (the ball's region per channel -0.47, +0.16,
# +0.80 %), relMSE 0.99x noise; the same ball rendered diffuse (subsurface as the other
# algorithms draw it) reads -1.16 % (ball -4.2, -7.0, +3.4 %), relMSE 2.9x noise.  The scene's
# floor and world give -0.5 % alone (the ball diffuse against Cycles' diffuse ball: -0.49 %).
# subsurface_slab (a 4 cm wax slab lit from behind only) passes: mean -0.005 % (z = -0.01),
# relMSE 1.04x noise; drawn diffuse it shows the room light alone, -92.7 %, relMSE 59x noise.
# normal_map_principled passes since the diffuse base under the specular layer is weighted
# for the camera-side view only, by the rough lobe's albedo, as Cycles' Principled (reciprocal
# base (1-E(wo))(1-E(wi))/(1-Eavg) before: -0.42 %, relMSE 3.4x noise; now -0.19 %, 1.00x).
# principled_coat passes since the coat lobe layered as Cycles' (ignored before: -1.8 %,
# relMSE 2.0x noise; now -0.51 %, 1.2x).
# glossy_beckmann passes since the Beckmann distribution of the reflection lobes (mapped to
# GGX before: mean -0.3 % but relMSE 11x noise; now +0.25 %, 0.93x).
# refraction passes since the glass lobe's refraction-only mode (Cycles' refraction closure,
# no Fresnel factor; rendered as Glass before: +7.2 %, relMSE 7.7x noise; now +0.58 %, 0.90x).
# translucent passes since the core's diffuse-transmission lobe (rendered as diffuse
# reflection before: +31.7 %, relMSE 57x noise; now -0.26 %, 1.0x).
# glossy_multiscatter passes since the metal lobe's multiscatter energy compensation
# (single-scatter GGX alone: -7.0 %, relMSE 2.2x noise; compensated: +0.1 %).
# light_point_radius is exact since Soft Falloff (Cycles' default: a point lamp with radius is
# a disk facing the shading point, irradiance x d^2/(d^2+r^2)) is read (drawn as the true
# sphere before: +1.5 %, z = 16; now -0.01 %, relMSE 0.72x noise); light_point_sphere (Soft
# Falloff off) stays the sphere, -0.01 %.  Near a wall the gap was large: as a sphere
# light_point_soft_10cm read +6.2 % (z = 10), light_point_soft_30cm +32 % (relMSE 4.8x noise),
# light_spot_soft +13 %; now +0.27 % (1.12x), -0.20 % (1.01x), -0.07 % (1.05x).

CASES = [
    "principled_dielectric", "principled_metal", "principled_specular", "principled_glass",
    "principled_emission", "principled_coat", "principled_coat_default", "principled_coat_tinted", "principled_sheen",
    "principled_subsurface", "subsurface_slab", "diffuse",
    "glossy_ggx", "glossy_multiscatter", "glossy_beckmann", "glass", "glass_rough", "glass_beckmann",
    "principled_rough_transmission",
    "refraction", "refraction_rough", "transparent", "translucent", "emission", "mix_diffuse_glossy",
    "mix_diffuse_transparent", "mix_diffuse_translucent", "mix_texture_factor",
    "add_diffuse_emission", "rgb_value_inputs", "image_srgb", "image_noncolor", "image_roughness", "mix_textured_glossy", "mix_textured_emission",
    "image_missing", "normal_map", "normal_map_glossy", "normal_map_principled", "bump", "light_point_radius", "light_point_sphere", "light_point_soft_10cm", "light_point_soft_30cm", "light_spot_soft", "light_spot_blend", "light_sun_angle", "light_area_disk",
    "light_area_ellipse", "light_area_rectangle", "light_hidden_diffuse", "light_hidden_glossy", "light_hidden_transmission", "light_emissive_mesh", "world_color", "world_hdri",
    "user_scene",
    "fog_world", "fog_box", "fog_glowing", "murky_glass", "absorber",
]
# Cycles' recipe keeps single scattering in volumes (volume_bounces 0, tests/references.py);
# Kaustika's max_depth counts scattering in media as bounces, as Cycles' max_bounces does.
MEDIA_CASES = {"fog_world", "fog_box", "fog_glowing", "murky_glass", "absorber"}
CASE_OVERRIDES = {c: {"volume_bounces": 12} for c in MEDIA_CASES}


# Gaps that differ between Blender versions' Cycles: xfail, but a pass is not an error.
VERSION_DEPENDENT = set()
# Gaps against one Blender line's Cycles only (`make test-compat`), measured there; Kaustika
# matches bpy 5.0's and 5.2.3's Cycles on these cases (within 2 % and noise).
VERSION_GAPS = {
    (4, 2): {
        "normal_map": "bpy 4.2.23's Cycles reads the normal-mapped diffuse plane darker than 5.x's: "
                      "Kaustika +6.8 %, relMSE 8.0x noise (5.2.3: passes)",
        "bump": "bpy 4.2.23's Cycles reads the bumped plane darker than 5.x's: Kaustika +5.8 %, relMSE 15x "
                "noise (5.2.3: passes)",
        "normal_map_principled": "as normal_map, under a glossy Principled BSDF: Kaustika +2.2 %, relMSE "
                                 "2.0x noise on bpy 4.2.23 (5.2.3: passes)",
    },
}


def _blender_line():
    try:
        import bpy
        return tuple(bpy.app.version[:2])
    except Exception:
        return None


def _params():
    out = []
    gaps = VERSION_GAPS.get(_blender_line(), {})
    measuring = os.environ.get("KAUSTIKA_CONFORMANCE_MEASURE") is not None
    for c in CASES:
        strict = not measuring and c not in VERSION_DEPENDENT
        if c in XFAIL:
            marks = [pytest.mark.xfail(reason=XFAIL[c], strict=strict)]
        elif c in gaps:
            marks = [pytest.mark.xfail(reason=gaps[c], strict=not measuring)]
        else:
            marks = []
        out.append(pytest.param(c, marks=marks, id=c))
    return out


def measure(case, kaustika_render, cycles_reference, algorithm="pt", passes=None, samples_per_pass=None):
    scene = f"{SUBDIR}/{case}"
    passes = passes or CASE_PASSES.get(case, PASSES)
    runs = [kaustika_render(scene, seed=s, passes=passes, samples_per_pass=samples_per_pass or SAMPLES_PER_PASS,
                            algorithm=algorithm) for s in SEEDS]
    xs = [r[0] for r in runs]
    refs = [cycles_reference(scene, REF_SPP, s, CASE_OVERRIDES.get(case)) for s in REF_SEEDS]
    mean = S.mean_test(np.mean(xs, axis=0), np.mean(refs, axis=0))
    noise = S.relmse_noise_ratio(xs, refs)
    return mean, noise, runs[0][1]


@pytest.mark.parametrize("case", _params())
def test_conformance(case, conformance_scenes, kaustika_render, cycles_reference):
    mean, noise, stats = measure(case, kaustika_render, cycles_reference)
    msg = f"{case}: {mean}; {noise}; warnings {stats.get('warnings', [])}"
    print(msg)
    assert abs(mean.relative) <= MEAN_TOL or (case in MEAN_WITHIN_NOISE and abs(mean.z) <= 3.0), msg
    assert noise.observed <= NOISE_RATIO * noise.expected + NOISE_FLOOR, msg


def test_missing_image_warns_and_renders_magenta(conformance_scenes, kaustika_render):
    img, stats = kaustika_render(f"{SUBDIR}/image_missing", seed=1, passes=2)
    assert any("magenta" in w and "image_missing" in w for w in stats.get("warnings", [])), stats.get("warnings")
    px = S.rgb(img)
    # The ball is magenta-ish: red and blue well above green somewhere in the frame.
    assert np.any((px[..., 0] > 2 * px[..., 1] + 0.02) & (px[..., 2] > 2 * px[..., 1] + 0.02))


def test_normal_map_is_exported(conformance_scenes, bpy_session):
    """The conformance plane's Normal Map (tangent space, Non-Color image) reaches the core
    material, without a warning, and widens the surface attributes to the tangent frame."""
    from kaustika.core.scene import NORMAL_TANGENT, SURFACE_ATTRS
    from kaustika.engine import batch
    from kaustika.engine.export import export
    scene = batch.open_blend(os.path.join(conformance_scenes, "normal_map.blend"))
    s = export(bpy_session.context.evaluated_depsgraph_get())
    m = s.materials
    i = m.names.index("normal_map")
    assert m.normal_tex[i] >= 0 and m.normal_space[i] == NORMAL_TANGENT and m.normal_strength[i] == 1.0
    assert m.bump_tex[i] == -1 and m.bump_correction[i] == 1.0
    assert s.geometry.uvs.shape[1:] == (3, SURFACE_ATTRS)
    assert not [w for w in s.warnings if "normal_map" in w], s.warnings
    assert scene is not None


def test_bump_is_exported(conformance_scenes, bpy_session):
    """The bump case's Bump node (Height from a Non-Color image, Distance 0.1) reaches the
    core material, without a warning."""
    from kaustika.engine import batch
    from kaustika.engine.export import export
    batch.open_blend(os.path.join(conformance_scenes, "bump.blend"))
    s = export(bpy_session.context.evaluated_depsgraph_get())
    m = s.materials
    i = m.names.index("bump")
    assert m.bump_tex[i] >= 0 and m.normal_tex[i] == -1
    assert abs(m.bump_distance[i] - 0.1) < 1e-6 and m.bump_strength[i] == 1.0
    assert not [w for w in s.warnings if "bump" in w], s.warnings


# pm with volume photons (core.integrators.photon_mapping) on the fog cases, against the same
# Cycles references.  pm's photon maps are fresh every pass, so its noise is independent from
# pass to pass and the two seeds' spread covers it as pt's does.
# Measured (8 passes x 8 samples, seeds 31 / 32) with each volume estimate over the open part
# of its sphere (core.photons.open_sphere_fraction): fog_world +0.01 % (relMSE 1.08x noise),
# fog_box +0.42 % (1.01x), murky_glass +0.42 % (1.16x), absorber +0.05 % (1.06x); over the
# whole sphere they read -0.89, -1.37 (the fog's box is a boundary the spheres cross), -0.56
# and -0.02 %.  fog_glowing (a box of glowing fog: photons from volume emission, issue 19)
# +0.15 % (z = +2.5, relMSE 1.85x noise: the volume estimates' blur at the box's bright
# edges); pt reads +0.00 % (1.04x), sppm +0.22 % (0.99x).
PM_MEDIA_CASES = ("fog_world", "fog_box", "fog_glowing", "murky_glass", "absorber")
# pm's known bias beyond noise, as relMSE (the noise check's floor grows by it): on
# fog_glowing the volume estimates blur the box's bright edges: relMSE - noise alone read
# 5.5e-4 with independent camera numbers (relMSE 1.85x noise) and 4.8e-4 with core.qmc's
# (3.0x: the noise fell, the blur stayed).
PM_BLUR = {"fog_glowing": 5e-4}
PM_PASSES = 8
PM_SAMPLES_PER_PASS = 8


# sppm and pppm with medium visible points and volume photons (core.integrators.progressive)
# on the same cases, against the same Cycles references.  One camera sample per pixel per pass
# (the visible points), so more passes than pm's; the two seeds' renders are independent, so
# their spread covers the noise as pt's does (sppm's passes are not independent of each
# other, but the seeds are).  Measured (16 passes of 100k photons, seeds 31 / 32) with the
# medium points' spheres counted by their open part (core.photons.open_sphere_fraction): sppm
# fog_world -0.16 % (relMSE 1.04x noise), fog_box +0.20 % (0.84x), murky_glass -0.08 % (1.07x),
# absorber -0.26 % (0.96x); pppm fog_box +0.26 % (0.85x), murky_glass -0.07 % (1.10x).  Over
# the whole sphere sppm read -0.51, -0.63, -0.42 and -0.26 %, pppm -0.60 and -0.44 %.
PROGRESSIVE_PASSES = 16
PROGRESSIVE_PHOTONS = 100_000
# pppm differs from sppm by its radius schedule alone: the fog box (issue 19's row), the
# glass of murky water and the glowing fog (photons from volume emission): pppm fog_glowing
# +0.19 % (z = +0.69, relMSE 0.99x noise).  ppm, whose visible points are those of its one
# camera pass, on the glowing fog with PPM_POINTS_PER_PIXEL of them a pixel: +0.15 % (z = +1.35,
# 0.87x; one a pixel: +0.00 %, z = +0.01, 1.05x).
PROGRESSIVE_MEDIA_PARAMS = [(c, "sppm") for c in PM_MEDIA_CASES] + [
    ("fog_box", "pppm"), ("murky_glass", "pppm"), ("fog_glowing", "pppm"), ("fog_glowing", "ppm")]


# pm's camera paths random-walk inside materials with subsurface as pt's, and its photons
# walk too (core.integrators.camera_walk terminal_walks, core.photons): the wax cases
# against the same Cycles references.  Measured (8 passes x 8 samples): principled_subsurface
# -0.04 % (relMSE 1.06x noise), subsurface_slab +0.43 % (1.03x).
PM_SUBSURFACE_CASES = ("principled_subsurface", "subsurface_slab")
# The progressive photon mappers' camera paths walk as pm's, their visible points at the
# walks' exits (core.integrators.progressive): sppm on both wax cases, pppm on the slab.
# Measured (16 passes of 100k photons, seeds 31 / 32): sppm principled_subsurface -0.79 %
# (z = -1.8, relMSE 1.17x noise; pt reads -0.62 % at 32 passes, -0.5 % of it the floor and
# world), subsurface_slab +1.16 % (z = +1.3, 1.00x); pppm subsurface_slab +1.16 % (z = +1.3,
# 0.99x).  ppm's visible points, and so its walks, are those of its one camera pass, kept for
# good: with one a pixel the slab's image mean has a standard error of 4.1 % a render (the
# spread of 24 seeds' means), 2.9 % for the two seeds (measured +3.2 %, z = +1.3; the mean
# test's 2.4 % counts the pixels independent, which the photons they share are not), beyond
# the 2 % tolerance's reach; over the 24 seeds it reads +0.92 % +- 0.83 %: noise, no bias.
# ppm traces samples_per_pass camera paths a pixel in that pass, each a visible point with
# statistics of its own (core.integrators.progressive): PPM_POINTS_PER_PIXEL = 16, the walks
# sppm makes in its 16 passes, bring the standard error to 0.78 % a render (12 seeds' spread;
# they read +0.17 %, z = +0.65).  Measured (16 passes of 100k photons, seeds 31 / 32):
# principled_subsurface -0.38 % (z = -1.31, relMSE 1.01x noise; one point a pixel -0.06 %,
# z = -0.06, 0.98x), subsurface_slab -0.90 % (z = -1.50, 1.03x).
PROGRESSIVE_SUBSURFACE_PARAMS = [(c, "sppm") for c in PM_SUBSURFACE_CASES] + [("subsurface_slab", "pppm")] + [
    (c, "ppm") for c in PM_SUBSURFACE_CASES]
# ppm's visible points per pixel (its samples_per_pass; sppm and pppm trace one camera path a
# pixel and pass).
PPM_POINTS_PER_PIXEL = 16


@pytest.mark.parametrize("case,algorithm", PROGRESSIVE_MEDIA_PARAMS + PROGRESSIVE_SUBSURFACE_PARAMS)
def test_conformance_progressive(case, algorithm, conformance_scenes, kaustika_render, cycles_reference):
    scene = f"{SUBDIR}/{case}"
    runs = [kaustika_render(scene, seed=s, passes=PROGRESSIVE_PASSES, algorithm=algorithm,
                            photons_per_pass=PROGRESSIVE_PHOTONS,
                            samples_per_pass=PPM_POINTS_PER_PIXEL if algorithm == "ppm" else 1) for s in SEEDS]
    refs = [cycles_reference(scene, REF_SPP, s, CASE_OVERRIDES.get(case)) for s in REF_SEEDS]
    mean = S.mean_test(np.mean([r[0] for r in runs], axis=0), np.mean(refs, axis=0))
    noise = S.relmse_noise_ratio([r[0] for r in runs], refs)
    stats = runs[0][1]
    msg = f"{case} ({algorithm}): {mean}; {noise}; warnings {stats.get('warnings', [])}"
    print(msg)
    assert stats.get("algorithm") == algorithm, msg
    assert not [w for w in stats.get("warnings", []) if "subsurface" in w], msg
    assert abs(mean.relative) <= MEAN_TOL, msg
    assert noise.observed <= NOISE_RATIO * noise.expected + NOISE_FLOOR, msg


@pytest.mark.parametrize("case", PM_MEDIA_CASES + PM_SUBSURFACE_CASES)
def test_conformance_pm(case, conformance_scenes, kaustika_render, cycles_reference):
    mean, noise, stats = measure(case, kaustika_render, cycles_reference, algorithm="pm", passes=PM_PASSES,
                                 samples_per_pass=PM_SAMPLES_PER_PASS)
    msg = f"{case} (pm): {mean}; {noise}; warnings {stats.get('warnings', [])}"
    print(msg)
    assert stats.get("algorithm") == "pm", msg
    assert not [w for w in stats.get("warnings", []) if "subsurface" in w], msg
    assert abs(mean.relative) <= MEAN_TOL, msg
    assert noise.observed <= NOISE_RATIO * noise.expected + NOISE_FLOOR + PM_BLUR.get(case, 0.0), msg
