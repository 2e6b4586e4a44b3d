"""Chi-square tests (Mitsuba's protocol) of light sampling and light emission: the
directions each routine draws against the pdf it reports."""
import numpy as np
import pytest

from kaustika.core.integrators.common import RenderContext
from kaustika.core.lights import KIND_TRIANGLE
from kaustika.core.photons import emit
from kaustika.core.render import RenderStats
from kaustika.core.scene import Camera, Lights, Materials, Scene

from builders import geometry, quad
from chi2 import chi2_directions

N = 200_000
X = np.array([[0.1, -0.2, 0.0]])        # the receiving point of light sampling

LAMPS = {
    "area_square": dict(kind=3, position=(0.3, 0.2, 1.0), direction=(0, 0, -1), axis_u=(0.6, 0, 0),
                        axis_v=(0, 0.4, 0), intensity=(1.0,) * 3),
    "area_disk_tilted": dict(kind=3, position=(-0.5, 0.0, 0.8), direction=(0.6, 0, -0.8), axis_u=(0, 0.5, 0),
                             axis_v=(0.4, 0, 0.3), shape=1, intensity=(1.0,) * 3),
    "sphere": dict(kind=0, position=(0.2, 0.4, 0.9), radius=0.3, intensity=(1.0,) * 3, soft_falloff=False),
    # Blender's Soft Falloff (its default): a disk facing the receiving point.
    "soft_point": dict(kind=0, position=(0.2, 0.4, 0.9), radius=0.3, intensity=(1.0,) * 3),
    "soft_spot_close": dict(kind=1, position=(0.3, -0.1, 0.15), direction=(0, 0.2, -1), spot_half_angle=0.9,
                            spot_blend=0.2, radius=0.25, intensity=(1.0,) * 3),
    "sun_disk": dict(kind=2, direction=(0.3, 0.2, -0.93), sun_angle=0.6, intensity=(1.0,) * 3),
}


def context(lamps=(), world=(0, 0, 0), geo=None):
    scene = Scene(geometry=geo if geo is not None else geometry([]), materials=Materials.from_rows([{}]),
                  lights=Lights.from_rows(list(lamps)), camera=Camera(), world_radiance=np.asarray(world, float))
    return RenderContext(scene, RenderStats())


def nee_pdf(ctx, dirs):
    """The pdf NEE reports for a direction: lamps by intersection, suns/world on escape."""
    o = np.repeat(X, len(dirs), axis=0)
    lamp, _, _, pdf = ctx.lights.intersect_lamps(o, dirs, np.full(len(dirs), np.inf))
    _, world_pdf, suns = ctx.lights.escaped(dirs)
    pdf = np.where(lamp >= 0, pdf, 0.0) + world_pdf
    for inside, _, p in suns:
        pdf = pdf + np.where(inside, p, 0.0)
    return pdf


@pytest.mark.parametrize("name", sorted(LAMPS))
def test_light_sampling_matches_its_pdf(name):
    ctx = context([LAMPS[name]])
    ls = ctx.lights.sample(np.repeat(X, N, axis=0), np.random.default_rng(2).random((N, 3)))
    ok = ls.pdf > 0
    p = chi2_directions(ls.wi[ok], lambda d: nee_pdf(ctx, d), N, ires=16, sharp_edges=True)
    assert p > 0.01 / len(LAMPS), p


def test_world_sampling_matches_its_pdf():
    ctx = context(world=(0.2, 0.3, 0.4))
    ls = ctx.lights.sample(np.repeat(X, N, axis=0), np.random.default_rng(3).random((N, 3)))
    assert chi2_directions(ls.wi, lambda d: nee_pdf(ctx, d), N) > 0.01


def test_emissive_triangle_sampling_matches_its_pdf():
    tri = quad((-0.4, -0.3, 0.7), (0.8, 0.0, 0.1), (0.0, 0.6, 0.0))
    mats = Materials.from_rows([dict(emission=(1.0, 1.0, 1.0))])
    scene = Scene(geometry=geometry([(tri, 0)]), materials=mats, lights=Lights(), camera=Camera())
    ctx = RenderContext(scene, RenderStats())
    ls = ctx.lights.sample(np.repeat(X, N, axis=0), np.random.default_rng(4).random((N, 3)))

    def pdf(d):
        hits = ctx.accel.intersect(np.repeat(X, len(d), axis=0), d)
        out = np.zeros(len(d))
        h = hits.hit
        pts = ctx.surface(hits.prim[h], hits.u[h], hits.v[h])[0]
        out[h] = ctx.lights.triangle_pdf(hits.prim[h], np.repeat(X, h.sum(), axis=0), pts)
        return out
    ok = ls.pdf > 0
    assert chi2_directions(ls.wi[ok], pdf, N, ires=16, sharp_edges=True) > 0.01


@pytest.mark.parametrize("name", ["area_square", "area_disk_tilted", "sphere"])
def test_photon_emission_directions_are_cosine_distributed(name):
    """Emitted directions about the emitter's normal at the origin: cos / pi (area lamps and
    sphere lamps emit as Lambertian surfaces)."""
    row = LAMPS[name]
    ctx = context([row])
    o, d, _ = emit(ctx.lights, N, np.random.default_rng(5))
    if row["kind"] == 3:
        n = np.tile(np.asarray(row["direction"], float) / np.linalg.norm(row["direction"]), (N, 1))
    else:
        n = (o - np.asarray(row["position"])) / row["radius"]
    # Rotate each direction into its origin's normal frame: local z = cos.
    from kaustika.core.sampling import orthonormal_basis, to_local
    t, s = orthonormal_basis(n)
    local = to_local(d, t, s, n)
    assert chi2_directions(local, lambda w: np.maximum(w[:, 2], 0.0) / np.pi, N) > 0.01 / 3


def test_chi2_detects_a_skewed_light_pdf():
    """The check can fail: the area lamp's pdf tilted by 30% across the sphere is caught."""
    ctx = context([LAMPS["area_square"]])
    ls = ctx.lights.sample(np.repeat(X, N, axis=0), np.random.default_rng(2).random((N, 3)))
    ok = ls.pdf > 0
    skewed = lambda d: nee_pdf(ctx, d) * (1 + 0.3 * d[:, 0]) * 0.8
    assert chi2_directions(ls.wi[ok], skewed, N, ires=16, sharp_edges=True) < 1e-6


def test_shadow_samples_are_latin_hypercube_stratified():
    """next_event's samples of one point fall in distinct strata of every dimension, and
    the set is still uniform over all points (each dimension's mean 1/2, variance 1/12)."""
    from kaustika.core.integrators.common import latin_hypercube
    rng = np.random.default_rng(3)
    points, samples = 2000, 4
    u = latin_hypercube(points, samples, rng)
    assert u.shape == (points * samples, 3) and np.all((u >= 0) & (u < 1))
    strata = np.floor(u * samples).astype(int).reshape(points, samples, 3)
    assert np.all(np.sort(strata, axis=1) == np.arange(samples)[None, :, None])
    se = np.sqrt(1 / 12 / len(u))
    assert np.all(np.abs(u.mean(axis=0) - 0.5) < 5 * se)


def test_emission_and_selection_of_rows_come_from_their_materials():
    """Emission is looked up through each row's material and the selection probability of
    the emissive rows by search (no per-row copies): rows of a dark material have neither,
    two emissive materials keep their own radiance in the samples too."""
    dim, bright = quad((-1, -1, 0), (2, 0, 0), (0, 2, 0)), quad((-0.4, -0.3, 0.7), (0.8, 0.0, 0.1), (0.0, 0.6, 0.0))
    dimmer = quad((0.5, 0.5, 0.4), (0.3, 0, 0), (0, 0.3, 0.1))
    mats = Materials.from_rows([dict(base_color=(0.5, 0.5, 0.5)), dict(emission=(4.0, 2.0, 1.0)),
                                dict(emission=(0.5, 0.5, 0.5))])
    geo = geometry([(dim, 0), (bright, 1), (dimmer, 2)])
    scene = Scene(geometry=geo, materials=mats, lights=Lights(), camera=Camera())
    ctx = RenderContext(scene, RenderStats())
    lights = ctx.lights
    rows = np.arange(geo.count)
    np.testing.assert_array_equal(lights.emission_of(rows), np.asarray(mats.emission, np.float64)[geo.material])
    np.testing.assert_array_equal(lights.tri_ids, [2, 3, 4, 5])
    prob = lights.triangle_prob(rows)
    assert np.all(prob[:2] == 0.0) and np.all(prob[2:] > 0.0)
    assert prob.sum() == pytest.approx(1.0)          # no lamps, no world: the triangles are all
    # Power-proportional: area x luminance (each quad's two triangles have equal area).
    area = ctx.accel.area_of(rows)
    lum = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    lum[2:4] = lights.emission_of(np.array([2]))[0] @ [0.2126, 0.7152, 0.0722]
    lum[4:6] = 0.5
    np.testing.assert_allclose(prob, area * lum / np.sum(area * lum), rtol=1e-3)
    ls = lights.sample(np.repeat(X, 20_000, axis=0), np.random.default_rng(6).random((20_000, 3)))
    picked = lights.index[ls.emitter]
    hit = ls.pdf > 0
    np.testing.assert_array_equal(ls.radiance[hit], lights.emission_of(picked[hit]))
    assert set(picked[hit]) == {2, 3, 4, 5}
    # The frames are computed where read: the surface kernel's ng at a hit is the row's
    # normal_of, and areas are the triangles' (the floor quad's halves: 2 each).
    normal, area = ctx.accel.frames_of(rows)
    np.testing.assert_allclose(area[:2], 2.0, rtol=1e-7)
    np.testing.assert_allclose(normal[:2], [[0.0, 0.0, 1.0]] * 2, atol=1e-12)
    ng = ctx.accel.surface(rows, np.full(len(rows), 0.2), np.full(len(rows), 0.3))[1]
    np.testing.assert_array_equal(ng, normal)
    np.testing.assert_array_equal(lights.emitter_normal[lights.kind == KIND_TRIANGLE], normal[2:])
