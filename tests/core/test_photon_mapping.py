"""Photon mapping (pm) against exact answers and against the path tracer."""
import numpy as np
import pytest

from kaustika.core.photons import (PhotonBatch, PhotonMap, decode_direction, decode_rgbe, emit,
                                   encode_direction, encode_rgbe)
from kaustika.core.render import RenderStats, render
from kaustika.core.sampling import normalize, uniform_sphere
from kaustika.core.settings import RenderSettings

from builders import cornell_scene, furnace_scene, mirror_caustic_exact, mirror_caustic_scene
from stats import relmse


def run(scene, **kw):
    return render(scene, RenderSettings().replace(**kw))


def test_mirror_caustic_matches_exact_answer():
    """Point light over a floor beside a mirror: direct light plus its mirror image.  The
    path tracer cannot sample the mirrored part (a point light seen through a mirror)."""
    scene = mirror_caustic_scene(32)
    exact = mirror_caustic_exact(scene)
    img, stats = run(scene, algorithm="pm", passes=4, seed=1)
    assert stats.counters["photons_stored_caustic"] > 0
    err = relmse(img[..., 0], exact)
    assert err <= 1e-3, err
    pt, _ = run(scene, algorithm="pt", passes=16, seed=1)
    assert relmse(pt[..., 0], exact) > 10 * err    # pt misses the mirror image entirely


def test_caustic_map_skipped_without_specular_surfaces():
    img, stats = run(cornell_scene(size=16), algorithm="pm", passes=1, global_photons=20_000)
    assert stats.counters["photons_stored_caustic"] == 0
    assert "caustics" in stats.effects["skipped"]


def test_cornell_agrees_with_path_tracer():
    scene = cornell_scene(size=24)
    ref, _ = run(scene, algorithm="pt", passes=64, seed=2)
    img, stats = run(scene, algorithm="pm", passes=2, seed=2)
    ratio = img[..., :3].mean() / ref[..., :3].mean()
    assert abs(ratio - 1) < 0.02, ratio
    assert stats.dropped_samples == 0


def test_bias_shrinks_with_more_photons():
    """The k-NN estimate under a point light blurs the irradiance peak: averaged over a disc
    of radius R it reads E0 (1 - 0.75 R^2 / h^2).  R^2 ~ k / N, so 16x the photons cut the
    bias ~16x (from about -12% at 5k photons and k = 200 to under 1%)."""
    from kaustika.core.bsdf import BSDF
    from kaustika.core.integrators.common import RenderContext
    from kaustika.core.photons import emit, trace_photons
    from test_path_tracer import plane_scene
    h, intensity = 0.2, 1.0
    scene = plane_scene(dict(kind=0, position=(0, 0, h), intensity=(intensity,) * 3))
    ctx = RenderContext(scene, RenderStats())
    z = np.array([[0, 0, 1.0]])
    bsdf = BSDF(scene.materials, np.zeros(1, np.int64), z, z, z)
    exact = 0.8 / np.pi * intensity / h ** 2
    errors = {}
    for n in (5_000, 80_000):
        est = []
        for rep in range(16):
            rng = np.random.default_rng(rep)
            o, d, flux = emit(ctx.lights, n, rng)
            photons, _ = trace_photons(ctx, o, d, flux, rng, max_depth=0)
            est.append(PhotonMap(photons).radiance(bsdf, np.zeros((1, 3)), 200, 10.0, 4)[0, 0])
        errors[n] = np.mean(est) / exact - 1
    assert errors[5_000] < -0.06, errors          # the blur is visible at few photons
    assert abs(errors[80_000]) < 0.04, errors     # and mostly gone at 16x (noise ~2%)
    assert abs(errors[80_000]) < abs(errors[5_000]) / 3, errors


def test_furnace_conserves_energy():
    img, _ = run(furnace_scene(0.5, size=16), algorithm="pm", passes=4, seed=3, final_gather_rays=32)
    rgb = img[..., :3]
    err = rgb.std() / np.sqrt(rgb[..., 0].size)
    assert abs(rgb.mean() - 2.0) < max(4 * err, 0.02), (rgb.mean(), err)


def test_emitted_photons_carry_the_total_power():
    """Sum of photon flux = total emitted power, for every emitter kind at once."""
    from kaustika.core.integrators.common import RenderContext
    scene = cornell_scene()
    scene.world_radiance = np.array([0.1, 0.2, 0.3])
    ctx = RenderContext(scene, RenderStats())
    rng = np.random.default_rng(0)
    n = 400_000
    _, d, flux = emit(ctx.lights, n, rng)
    lamp_power = 20.0 * (scene.lights.intensity[0] / scene.lights.intensity[0, 0])   # P = pi A L = 20 W
    world_power = 4 * np.pi ** 2 * ctx.radius ** 2 * scene.world_radiance
    total = flux.sum(axis=0)
    np.testing.assert_allclose(total, lamp_power + world_power, rtol=0.02)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)


def test_compact_records_roundtrip():
    rng = np.random.default_rng(1)
    w = uniform_sphere(rng.random((10_000, 2)))
    back = decode_direction(encode_direction(w))
    assert np.degrees(np.arccos(np.clip(np.sum(w * back, axis=1), -1, 1))).max() < 1.0
    rgb = rng.random((10_000, 3)) * 10.0 ** rng.uniform(-8, 4, (10_000, 1))
    dec = decode_rgbe(encode_rgbe(rgb))
    assert np.all(np.abs(dec - rgb) <= 0.01 * rgb.max(axis=1, keepdims=True))
    batch = PhotonBatch(rng.random((100, 3)).astype(np.float32), w[:100].astype(np.float32),
                        rgb[:100].astype(np.float32), w[:100].astype(np.float32), np.zeros(100, np.int32))
    # Held per photon: the 6-byte record, the kd-tree's float64 position and its index.
    pmap = PhotonMap(batch)
    assert pmap.records.itemsize == 6 and pmap.bytes_per_photon == 6 + 24 + 8
    np.testing.assert_array_equal(pmap.incoming_at(np.arange(100)), decode_direction(encode_direction(w[:100])))


def test_density_estimate_is_unbiased_for_uniform_photons():
    """Photons uniform on a plane with density rho: the estimate returns rho * f * flux."""
    from kaustika.core.bsdf import BSDF
    from kaustika.core.scene import Materials
    rng = np.random.default_rng(2)
    n = 400_000
    pos = np.zeros((n, 3), np.float32)
    pos[:, :2] = rng.random((n, 2))
    inc = np.tile([0, 0, 1.0], (n, 1)).astype(np.float32)
    flux = np.full((n, 3), 1e-3, np.float32)
    pmap = PhotonMap(PhotonBatch(pos, inc, flux, inc, np.zeros(n, np.int32)))
    q = 2000
    x = np.zeros((q, 3))
    x[:, :2] = 0.25 + 0.5 * rng.random((q, 2))
    z = np.tile([0, 0, 1.0], (q, 1))
    bsdf = BSDF(Materials.from_rows([dict(base_color=(1, 1, 1), specular=0.0)]), np.zeros(q, np.int64), z, z, z)
    L = pmap.radiance(bsdf, x, k=50, r_max=1.0, min_photons=4)
    # E = total (decoded) flux / area 1, L = E / pi.  The queries overlap, so the noise of
    # their mean is far above the 1/sqrt(q k) of independent ones; 1.5% is ~4 sigma here.
    expect = pmap.flux_at(np.arange(n))[:, 0].astype(np.float64).sum() / np.pi
    assert abs(L[:, 0].mean() / expect - 1) < 0.015


def rough_pool_scene(size=16, roughness=0.4):
    """pool_scene with a rough water slab and an area light: the floor is lit and seen only
    through rough glass (pt can sample it: BSDF rays through the slab reach the area light)."""
    from builders import pool_scene
    from kaustika.core.scene import Lights, Materials
    s = pool_scene(size)
    s.materials = Materials.from_rows([
        dict(name="floor", base_color=(0.7, 0.7, 0.7), specular=0.0),
        dict(name="water", base_color=(1, 1, 1), transmission=1.0, roughness=roughness, ior=1.33)])
    s.lights = Lights.from_rows([dict(kind=3, position=(0.2, 0.1, 1.5), direction=(0, 0, -1),
                                      axis_u=(0.3, 0, 0), axis_v=(0, 0.3, 0), intensity=(20.0,) * 3)])
    return s


@pytest.mark.parametrize("alg", ["pm", "sppm"])
def test_light_through_rough_glass_matches_the_path_tracer(alg):
    """Camera paths, gather rays and caustic photons pass through rough glass (before, the
    walk stopped on the slab and both read ~8% of pt's image)."""
    scene = rough_pool_scene()
    passes = []
    pt, _ = render(scene, RenderSettings.from_mapping({"algorithm": "pt", "passes": 96, "samples_per_pass": 4,
                                                       "seed": 5}),
                   on_pass=lambda im, pr: passes.append(im[..., :3].mean()))
    # pt's error from its passes' spread (each pass an independent estimate).
    per_pass = np.diff(np.asarray(passes) * np.arange(1, len(passes) + 1), prepend=0.0)
    err = per_pass.std(ddof=1) / np.sqrt(len(per_pass))
    settings = {"algorithm": alg, "passes": 4 if alg == "pm" else 8, "seed": 5}
    img, _ = render(scene, RenderSettings.from_mapping(settings))
    ref = pt[..., :3].mean()
    # Photon methods: a 3% bias allowance (density-estimation blur at the slab's shadow edge).
    assert abs(img[..., :3].mean() - ref) < 0.03 * ref + 4 * err, (img[..., :3].mean(), ref, err)


def test_density_estimate_uses_the_shading_normal():
    """Photons of one direction l spread uniformly over a normal-mapped diffuse plane: their
    density is irradiance about the geometric normal, E_g; the surface reflects
    f(wo, l) E_g |n'.l| / |ng.l| (Veach's shading-normal correction).  The k-NN estimate
    must read that (without the ratio it read 0.68 of it here: n' tilted 27 degrees)."""
    from kaustika.core.bsdf import BSDF
    from test_textures import _attrs, _mapped_scene, _normal_colour
    n = normalize(np.array([[0.5, 0.0, 1.0]]))[0]
    scene = _mapped_scene([dict(normal_tex=0, base_color=(0.8,) * 3, specular=0.0)], [_normal_colour(n)])
    rng = np.random.default_rng(4)
    m, area, E_g = 200_000, 4.0, 2.0
    l = normalize(np.array([[-0.3, 0.2, 1.0]]))               # towards where the photons come from
    pos = np.column_stack([rng.uniform(-1, 1, m), rng.uniform(-1, 1, m), np.zeros(m)]).astype(np.float32)
    batch = PhotonBatch(pos, np.repeat(l, m, 0).astype(np.float32), np.full((m, 3), E_g * area / m, np.float32),
                        np.tile([0, 0, 1], (m, 1)).astype(np.float32), np.zeros(m, np.int32))
    pmap = PhotonMap(batch)
    q = 400
    x = np.column_stack([rng.uniform(-0.5, 0.5, q), rng.uniform(-0.5, 0.5, q), np.zeros(q)])
    z = np.tile([0.0, 0.0, 1.0], (q, 1))
    wo = np.tile(normalize(np.array([[0.1, -0.2, 1.0]])), (q, 1))
    bsdf = BSDF(scene.materials, np.zeros(q, np.int64), wo, z, z, np.repeat(_attrs(scene), q, 0))
    L = pmap.radiance(bsdf, x, 100, 0.5, min_photons=4)
    f, _ = bsdf.eval(np.repeat(l, q, 0))
    expect = f[:, 0] * E_g * float(abs(bsdf.ns[0] @ l[0]) / abs(l[0, 2]))
    # Each estimate averages ~99 photons (relative std ~0.1); 400 of them: ~0.5 %.
    assert abs(L[:, 0].mean() / expect.mean() - 1) < 0.02, L[:, 0].mean() / expect.mean()


def test_translucent_sheet_lit_by_indirect_light_from_behind():
    """A Translucent sheet seen from below, lit only by a ceiling that a spot lamp lights
    from above it: all its light is photons arriving from behind.  pt 0.1509; measured pm
    0.1545, sppm 0.1481.  Before: sppm ignored photons from behind (0) and pm's precomputed
    radiance lent the ceiling's bright spot to its dark parts (2.02x)."""
    from builders import geometry, look_at, quad
    from kaustika.core.scene import Camera, Lights, Materials, Scene
    sheet = quad((-2, -2, 1.0), (4, 0, 0), (0, 4, 0))
    ceiling = quad((-5, -5, 3.0), (0, 10, 0), (10, 0, 0))
    mats = Materials.from_rows([dict(name="sheet", base_color=(0.8,) * 3, specular=0.0, translucent=1.0),
                                dict(name="ceiling", base_color=(0.5,) * 3, specular=0.0)])
    lights = Lights.from_rows([dict(kind=1, position=(0.3, 0.2, 2.0), direction=(0, 0, 1), spot_half_angle=0.6,
                                    intensity=(20.0,) * 3)])
    cam = Camera(to_world=look_at((0.0, -0.5, 0.2), (0.0, 0.3, 1.0)), frame=(-0.6, -0.6, 0.6, 0.6), width=24, height=24)
    scene = Scene(geometry=geometry([(sheet, 0), (ceiling, 1)]), materials=mats, lights=lights, camera=cam)
    ref, _ = render(scene, RenderSettings().replace(algorithm="pt", passes=64, seed=2))
    for alg, passes in (("pm", 4), ("sppm", 8)):
        img, _ = render(scene, RenderSettings().replace(algorithm=alg, passes=passes, seed=2))
        assert abs(img[..., 0].mean() / ref[..., 0].mean() - 1) < 0.06, alg
