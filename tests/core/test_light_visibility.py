"""Blender's per-light ray visibility (visible_diffuse / glossy / transmission) on camera
paths, the way Cycles honours it: a lamp hidden from a category lights nothing through
that category's lobes, by light sampling (f without those lobes) and by BSDF-sampled rays
that hit it (Cycles' light_visibility_correction)."""
import numpy as np
import pytest

from kaustika.core.bsdf import BSDF, HIDE_DIFFUSE, HIDE_GLOSSY, HIDE_TRANSMISSION, RADIANCE
from kaustika.core.integrators.common import RenderContext, collect_emission, next_event
from kaustika.core.render import RenderStats, render
from kaustika.core.sampling import normalize
from kaustika.core.scene import Camera, Lights, Materials, Scene
from kaustika.core.settings import RenderSettings

from builders import geometry, quad

# A Lambertian base under a rough specular layer: both lobes light the plane visibly.
PLANE = dict(base_color=(0.6, 0.6, 0.6), specular=1.0, roughness=0.5, ior=1.5)
# The same material without its diffuse part (the glossy layer stays as it is).
GLOSSY_ONLY = dict(PLANE, base_color=(0.0, 0.0, 0.0))
POINT = dict(kind=0, position=(0.3, 0.0, 1.0), intensity=(6.0,) * 3)
# Large and close: BSDF-sampled rays carry most of its MIS-weighted light.
AREA = dict(kind=3, position=(0.3, 0.0, 0.6), direction=(0, 0, -1), axis_u=(1.5, 0, 0), axis_v=(0, 1.5, 0),
            intensity=(2.0,) * 3)


def plane_scene(material, lamp, size=16):
    big = 50.0
    geo = geometry([(quad((-big, -big, 0), (2 * big, 0, 0), (0, 2 * big, 0)), 0)])
    m = np.eye(4)
    m[2, 3] = 5.0
    cam = Camera(kind="ORTHO", to_world=m, frame=(-1, -1, 1, 1), width=size, height=size, filter_width=0.0)
    return Scene(geometry=geo, materials=Materials.from_rows([material]), lights=Lights.from_rows([lamp]),
                 camera=cam)


def pt(scene, passes, seed=1):
    img, _ = render(scene, RenderSettings().replace(algorithm="pt", passes=passes, max_depth=0, seed=seed))
    return img[..., :3]


def mean_and_error(img):
    """Image mean and its standard error, from the red channel (the scenes are grey: the
    channels are one estimate; the pixels are independent ones)."""
    red = img[..., 0]
    return red.mean(), red.std() / np.sqrt(red.size)


ROWS = [dict(base_color=(0.7, 0.5, 0.3), specular=0.5, roughness=0.4, coat=0.5, coat_roughness=0.3),
        dict(base_color=(0.9, 0.9, 0.9), transmission=1.0, roughness=0.3),
        dict(base_color=(0.9, 0.8, 0.7), metallic=1.0, roughness=0.3),
        dict(base_color=(0.6, 0.7, 0.8), translucent=1.0),
        dict(base_color=(0.9, 0.9, 0.9), transmission=1.0, roughness=0.3, refraction_only=1.0)]
EVERYTHING = HIDE_DIFFUSE | HIDE_GLOSSY | HIDE_TRANSMISSION


def random_bsdf(n=5000, seed=4):
    rng = np.random.default_rng(seed)
    mat = np.repeat(np.arange(len(ROWS)), n // len(ROWS))
    n = len(mat)
    z = np.tile([0.0, 0.0, 1.0], (n, 1))
    wo = normalize(rng.normal(size=(n, 3)) * [1, 1, 0.5] + [0, 0, 0.8])
    wo[:, 2] = np.abs(wo[:, 2])
    wi = normalize(rng.normal(size=(n, 3)))
    return BSDF(Materials.from_rows(ROWS), mat, wo, z, z), wi, mat


def test_eval_by_bounce_splits_the_bsdf():
    """Classified by bounce, each category alone visible gives a part of f, pdfs unchanged;
    the parts add up to f except translucency (a diffuse transmission bounce, hidden by
    either toggle); glass reflection is glossy, its refraction transmission."""
    bsdf, wi, mat = random_bsdf()
    n = len(mat)
    f_all, pdf_all = bsdf.eval(wi)
    parts = {}
    for bit in (HIDE_DIFFUSE, HIDE_GLOSSY, HIDE_TRANSMISSION):
        parts[bit], pdf = bsdf.eval(wi, RADIANCE.hiding(np.full(n, EVERYTHING & ~bit)))
        np.testing.assert_array_equal(pdf, pdf_all)
    translucent = mat == 3
    np.testing.assert_allclose(sum(parts.values())[~translucent], f_all[~translucent], rtol=1e-12, atol=1e-15)
    assert np.all(sum(parts.values())[translucent] == 0) and np.any(f_all[translucent] > 0)
    translucent_seen, _ = bsdf.eval(wi, RADIANCE.hiding(np.full(n, HIDE_GLOSSY)))
    np.testing.assert_array_equal(translucent_seen[translucent], f_all[translucent])
    assert np.all(bsdf.eval(wi, RADIANCE.hiding(np.full(n, EVERYTHING)))[0] == 0.0)
    below = wi[:, 2] < 0
    glass = (mat == 1) | (mat == 4)
    assert np.all(parts[HIDE_TRANSMISSION][~below] == 0) and np.any(parts[HIDE_TRANSMISSION][glass & below] > 0)
    assert np.any(parts[HIDE_GLOSSY][(mat == 1) & ~below] > 0) and np.all(parts[HIDE_GLOSSY][below] == 0)
    assert np.all(parts[HIDE_DIFFUSE][(mat == 2) | glass] == 0)          # metal and glass are not diffuse


def test_eval_by_closure_keeps_glass_unless_glossy_and_transmission_are_hidden():
    """Cycles' light-sampling rule (_surface_shader_exclude): Glass goes only with both of
    glossy and transmission hidden, Refraction with transmission, Translucent with diffuse."""
    bsdf, wi, mat = random_bsdf()
    n = len(mat)
    f_all, _ = bsdf.eval(wi)

    def seen(bits):
        return bsdf.eval(wi, RADIANCE.hiding(np.full(n, bits), by_bounce=False))[0]

    glass, refraction, translucent, metal = mat == 1, mat == 4, mat == 3, mat == 2
    for bits in (HIDE_GLOSSY, HIDE_TRANSMISSION, HIDE_DIFFUSE):
        np.testing.assert_array_equal(seen(bits)[glass], f_all[glass])
    assert np.all(seen(HIDE_GLOSSY | HIDE_TRANSMISSION)[glass] == 0)
    assert np.all(seen(HIDE_TRANSMISSION)[refraction] == 0)
    np.testing.assert_array_equal(seen(HIDE_GLOSSY)[refraction], f_all[refraction])
    assert np.all(seen(HIDE_DIFFUSE)[translucent] == 0)
    np.testing.assert_array_equal(seen(HIDE_TRANSMISSION)[translucent], f_all[translucent])
    assert np.all(seen(HIDE_GLOSSY)[metal] == 0)
    np.testing.assert_array_equal(seen(HIDE_DIFFUSE)[metal], f_all[metal])


def test_point_lamp_hidden_from_diffuse_lights_only_the_glossy_layer():
    """Light sampling alone (a point lamp): with visible_diffuse off the plane looks as the
    material without its diffuse base; diffuse-hidden plus glossy-hidden is the full image.
    Same seed and one light: the renders see the same samples, so they agree to rounding."""
    glossy_only = pt(plane_scene(GLOSSY_ONLY, POINT), passes=4)
    hidden_diffuse = pt(plane_scene(PLANE, dict(POINT, visible_diffuse=False)), passes=4)
    hidden_glossy = pt(plane_scene(PLANE, dict(POINT, visible_glossy=False)), passes=4)
    full = pt(plane_scene(PLANE, POINT), passes=4)
    assert glossy_only.mean() > 0.05 * full.mean()          # the test can tell the lobes apart
    np.testing.assert_allclose(hidden_diffuse, glossy_only, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(hidden_diffuse + hidden_glossy, full, rtol=1e-4, atol=1e-6)
    hidden_transmission = pt(plane_scene(PLANE, dict(POINT, visible_transmission=False)), passes=4)
    np.testing.assert_allclose(hidden_transmission, full, rtol=1e-4, atol=1e-6)


def direct_light(scene, passes, visibility_corrected, seed=2):
    """A one-bounce camera walk over the shared next_event / collect_emission with MIS: what
    core.integrators.camera_walk does, here with the previous vertex's BSDF handed to
    collect_emission (``visibility_corrected``) or without it (the lamp left to light
    sampling).  Returns the image (H, W, 3)."""
    ctx = RenderContext(scene, RenderStats())
    cam = ctx.camera
    npix = cam.region_width * cam.region_height
    rng = np.random.default_rng(seed)
    pixels = np.repeat(np.arange(npix), passes)
    n = len(pixels)
    radiance = np.zeros((n, 3))
    path = np.arange(n)
    o, d, tmax = cam.primary(pixels, rng.random((n, 2)))
    hits = ctx.accel.intersect(o, d, tmax)
    beta = np.ones((n, 3))
    surf = np.nonzero(collect_emission(ctx, 0, o, d, hits, path, beta, np.zeros(n), np.ones(n, bool), o,
                                       radiance))[0]
    p, ng, ns, mat = ctx.surface(hits.prim[surf], hits.u[surf], hits.v[surf])
    bsdf = BSDF(scene.materials, mat, -d[surf], ng, ns)
    next_event(ctx, bsdf, p, ng, beta[surf], path[surf], radiance, rng, visibility_corrected=visibility_corrected)
    wi, weight, pdf, delta = bsdf.sample(rng.random((len(surf), 3)))
    o2 = ctx.accel.spawn(p, ng, wi)
    hits2 = ctx.accel.intersect(o2, wi, np.full(len(surf), np.inf))
    collect_emission(ctx, 1, o2, wi, hits2, path[surf], weight, pdf, delta, p, radiance,
                     prev_bsdf=bsdf if visibility_corrected else None)
    ctx.close()
    img = np.zeros((npix, 3))
    np.add.at(img, pixels, radiance / passes)
    return img.reshape(cam.region_height, cam.region_width, 3)


@pytest.mark.parametrize("corrected", [True, False], ids=["cycles_correction", "light_sampling_only"])
def test_area_lamp_hidden_from_diffuse_seen_by_bsdf_rays(corrected):
    """An area lamp (hit by BSDF-sampled rays too) hidden from diffuse lights the plane as it
    lights the glossy-only material; hidden from glossy, as the full minus that.  Means agree
    within 4 standard errors (independent samples); the full image is far outside."""
    glossy_only = direct_light(plane_scene(GLOSSY_ONLY, AREA), 128, corrected, seed=5)
    full = direct_light(plane_scene(PLANE, AREA), 128, corrected, seed=6)
    hidden_diffuse = direct_light(plane_scene(PLANE, dict(AREA, visible_diffuse=False)), 128, corrected, seed=7)
    hidden_glossy = direct_light(plane_scene(PLANE, dict(AREA, visible_glossy=False)), 128, corrected, seed=8)
    m_ref, e_ref = mean_and_error(glossy_only)
    m, e = mean_and_error(hidden_diffuse)
    assert abs(m - m_ref) < 4 * np.hypot(e, e_ref), (m, m_ref, e, e_ref)
    assert abs(full.mean() - m_ref) > 20 * np.hypot(e, e_ref)
    m_full, e_full = mean_and_error(full)
    m_g, e_g = mean_and_error(hidden_glossy)
    assert abs(m_g + m - m_full) < 4 * np.sqrt(e_g ** 2 + e ** 2 + e_full ** 2), (m_g, m, m_full)


def test_path_tracer_area_lamp_hidden_from_diffuse():
    """The same through pt's own walk (whichever of the two ways it takes)."""
    glossy_only = pt(plane_scene(GLOSSY_ONLY, AREA), passes=64, seed=3)
    hidden_diffuse = pt(plane_scene(PLANE, dict(AREA, visible_diffuse=False)), passes=64, seed=4)
    m_ref, e_ref = mean_and_error(glossy_only)
    m, e = mean_and_error(hidden_diffuse)
    assert abs(m - m_ref) < 4 * np.hypot(e, e_ref), (m, m_ref, e, e_ref)


def test_no_algorithm_warns_about_the_toggles():
    """Every algorithm honours them: pt here, the photon mappers in
    test_light_visibility_photons, the bidirectional family in test_vcm."""
    scene = plane_scene(PLANE, dict(POINT, name="Shy", visible_glossy=False), size=4)
    for algorithm in ("pt", "sppm", "bpt"):
        _, stats = render(scene, RenderSettings().replace(algorithm=algorithm, passes=1))
        assert not any("Shy" in w for w in stats.warnings), (algorithm, stats.warnings)


MIRROR = dict(base_color=(0.9, 0.9, 0.9), metallic=1.0, roughness=0.0)
SMOOTH_GLASS = dict(base_color=(1.0, 1.0, 1.0), transmission=1.0, roughness=0.0, ior=1.5)
LAMP_BELOW = dict(AREA, position=(0.3, 0.0, -0.6), direction=(0, 0, 1))


@pytest.mark.parametrize("material, lamp, toggle, seen", [
    (MIRROR, AREA, "visible_glossy", False), (MIRROR, AREA, "visible_diffuse", True),
    (MIRROR, AREA, "visible_transmission", True),
    (SMOOTH_GLASS, LAMP_BELOW, "visible_transmission", False), (SMOOTH_GLASS, LAMP_BELOW, "visible_glossy", True),
    (SMOOTH_GLASS, LAMP_BELOW, "visible_diffuse", True)],
    ids=["mirror-glossy", "mirror-diffuse", "mirror-transmission", "glass-transmission", "glass-glossy",
         "glass-diffuse"])
def test_delta_bounce_is_classified_by_its_side(material, lamp, toggle, seen):
    """A delta bounce's lobe is classified by its side: a perfect mirror's reflection of the
    lamp is glossy, a lamp under a smooth glass plane seen through it is transmission
    (gone with that toggle off, kept with the others off)."""
    full = direct_light(plane_scene(material, lamp), 4, True)
    hidden = direct_light(plane_scene(material, dict(lamp, **{toggle: False})), 4, True)
    assert full.mean() > 0.1
    if seen:
        np.testing.assert_allclose(hidden, full, rtol=1e-12)
    else:
        assert np.all(hidden == 0.0)
