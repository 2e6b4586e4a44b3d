"""Blender's Soft Falloff for point and spot lamps with a radius (Light.use_soft_falloff, on
by default), as Cycles draws it (intern/cycles/kernel/light/point.h, spot.h with
``is_sphere`` false): from a receiving point x at distance d from the centre, the lamp is
the disk of radius r through the centre facing x, of radiance L = I / (pi r^2).  That disk
is the cone of half-angle alpha = atan(r / d) about the direction to the centre, at angle
beta from the receiver's normal.  Where the cone lies above the receiver's horizon
(beta + alpha <= pi / 2)

    E = pi L sin^2(alpha) cos(beta) = I cos(beta) / (d^2 + r^2),

where the true sphere (Soft Falloff off) gives I cos(beta) / d^2; cut by the horizon, the
cap's closed form (Lagarde & de Rousiers 2014, "Moving Frostbite to PBR", sphere lights
below the horizon) with x = cot(alpha) = d / r, y = -x cot(beta):

    E / L = sin^2(alpha) (cos(beta) acos(y) - x sin(beta) sqrt(1 - y^2))
            + atan(sin(beta) sqrt(1 - y^2) / x)

(checked against a quadrature over the disk to 1e-5), and 0 for beta >= pi / 2 + alpha.
Measured against Cycles 5.0 with bpy, head-on at h = r = 0.3 m: pi L = 43.95 where
I / (h^2 + r^2) = 44.21; with Soft Falloff off 87.7 (I / h^2 = 88.4).  Light sampling and
BSDF-sampled rays (path tracer), the emitted lines (photons and light subpaths,
core.photons) and the bidirectional MIS pdfs must all follow it."""
import numpy as np
import pytest

from kaustika.core.integrators.common import RenderContext
from kaustika.core.integrators.vcm import VertexMerging
from kaustika.core.photons import emit
from kaustika.core.render import RenderStats, render
from kaustika.core.scene import Camera, Lights, Materials, Scene
from kaustika.core.settings import RenderSettings

import stats as S
from builders import geometry, look_at, quad
from test_vcm import PathCheck

INTENSITY = 2.0
WHITE = dict(base_color=(0.7, 0.7, 0.7), specular=0.0)


def closed_form_irradiance(points, centre, radius, intensity=INTENSITY, normal=(0.0, 0.0, 1.0)):
    """E at ``points`` (..., 3) of a surface with ``normal`` (the module docstring)."""
    to_c = np.asarray(centre, float) - points
    d = np.linalg.norm(to_c, axis=-1)
    cos_b = np.clip(np.sum(to_c * np.asarray(normal, float), axis=-1) / d, -1.0, 1.0)
    sin_b = np.sqrt(1.0 - cos_b * cos_b)
    alpha, beta = np.arctan(radius / d), np.arccos(cos_b)
    sin2, x = radius ** 2 / (d * d + radius ** 2), d / radius
    y = np.clip(-x * cos_b / np.maximum(sin_b, 1e-300), -1.0, 1.0)
    q = sin_b * np.sqrt(1.0 - y * y)
    cut = sin2 * (cos_b * np.arccos(y) - x * q) + np.arctan(q / x)
    share = np.where(beta + alpha <= np.pi / 2, np.pi * sin2 * cos_b, np.where(beta >= np.pi / 2 + alpha, 0.0, cut))
    return intensity / (np.pi * radius ** 2) * share


SPOT_HALF_ANGLE = np.radians(80)


def lamp_row(kind, height, radius, **kw):
    row = dict(kind=0, position=(0.0, 0.0, height), radius=radius, intensity=(INTENSITY,) * 3)
    if kind == "spot":
        row.update(kind=1, direction=(0, 0, -1), spot_half_angle=SPOT_HALF_ANGLE, spot_blend=0.0)
    return dict(row, **kw)


def fully_lit(kind, points, height, radius):
    """Where every ray from the disk reaches the points inside the spot's cone (the closed
    form leaves the cone's edge out): the angle off the axis plus the disk's half-angle."""
    to_x = points - (0.0, 0.0, height)
    d = np.linalg.norm(to_x, axis=-1)
    off_axis = np.arccos(np.clip(-to_x[..., 2] / d, -1, 1))
    return (off_axis + np.arctan(radius / d) <= SPOT_HALF_ANGLE) if kind == "spot" else np.ones(d.shape, bool)


def plane(lamp, size=16, half=1.0):
    """A large diffuse plane z = 0 under ``lamp``, seen straight down over [-half, half]^2."""
    big = 50.0
    m = np.eye(4)
    m[2, 3] = 5.0
    cam = Camera(kind="ORTHO", to_world=m, frame=(-half, -half, half, half), width=size, height=size,
                 filter_width=0.0)
    return Scene(geometry=geometry([(quad((-big, -big, 0), (2 * big, 0, 0), (0, 2 * big, 0)), 0)]),
                 materials=Materials.from_rows([dict(base_color=(0.8, 0.8, 0.8), specular=0.0)]),
                 lights=Lights.from_rows([lamp]), camera=cam)


def pixel_points(size, half, ss):
    """(size, size, ss*ss, 3) points on z = 0 inside each pixel (row 0 at the top)."""
    c = ((np.arange(size * ss) + 0.5) / (size * ss) * 2 - 1) * half
    X, Y = np.meshgrid(c, -c)
    pts = np.stack([X, Y, np.zeros_like(X)], axis=-1)
    return pts.reshape(size, ss, size, ss, 3).transpose(0, 2, 1, 3, 4).reshape(size, size, ss * ss, 3)


# (kind, height, radius): well above the plane, and the plane cutting the lamp's sphere
# (every receiver near the centre is inside it).
CASES = [("point", 0.3, 0.2), ("point", 0.1, 0.3), ("spot", 0.25, 0.15)]


@pytest.mark.parametrize("kind, height, radius", CASES)
def test_path_tracer_matches_the_closed_form(kind, height, radius):
    size, half = 16, 1.0
    scene = plane(lamp_row(kind, height, radius), size, half)
    img, _ = render(scene, RenderSettings().replace(algorithm="pt", passes=64, max_depth=0, seed=1))
    pts = pixel_points(size, half, 8)
    ref = np.repeat((0.8 / np.pi * closed_form_irradiance(pts, (0, 0, height), radius).mean(axis=-1))[..., None], 3, -1)
    lit = fully_lit(kind, pts, height, radius).all(axis=-1)
    m = S.mean_test(img[..., :3], ref, mask=lit, r_exact=True)
    again, _ = render(scene, RenderSettings().replace(algorithm="pt", passes=64, max_depth=0, seed=2))
    noise = S.relmse_noise_ratio([img[..., :3][lit], again[..., :3][lit]], [ref[lit]])
    print(kind, height, radius, m, noise)
    assert lit.sum() >= 32 and m.ok(0.02), m
    assert noise.ratio < 1.5, noise
    # Soft Falloff off (a true sphere, as before) is far off there: the test tells them apart.
    sphere, _ = render(plane(lamp_row(kind, height, radius, soft_falloff=False), size, half),
                       RenderSettings().replace(algorithm="pt", passes=8, max_depth=0, seed=1))
    assert sphere[..., :3][lit].mean() > 1.05 * ref[lit].mean()


@pytest.mark.parametrize("kind, height, radius", CASES)
def test_emitted_lines_light_the_plane_as_light_sampling_sees_it(kind, height, radius):
    """Photons from the lamp, first hits on the plane z = 0 from above, flux per cell over
    its area: the irradiance of the closed form, per cell within 4.5 standard errors (the
    cells' sums of independent photons), and their total within 4 (a few per mille)."""
    scene = plane(lamp_row(kind, height, radius))
    ctx = RenderContext(scene, RenderStats())
    n, cells, half = 400_000, 8, 0.8
    rng = np.random.default_rng(7)
    o, d, flux = emit(ctx.lights, n, rng)
    hits = ctx.accel.intersect(o, d)
    p = o + d * np.where(hits.hit, hits.t, 0.0)[:, None]
    down = hits.hit & (d[:, 2] < 0) & np.all(np.abs(p[:, :2]) < half, axis=1)
    cell = np.floor((p[down, :2] + half) / (2 * half) * cells).astype(int)
    idx = cell[:, 1] * cells + cell[:, 0]
    f = flux[down, 0]
    total = np.bincount(idx, f, cells * cells)
    var = np.maximum(np.bincount(idx, f * f, cells * cells) - total ** 2 / n, 0.0)
    area = (2 * half / cells) ** 2
    c = (np.arange(cells * 8) + 0.5) / (cells * 8) * 2 * half - half
    X, Y = np.meshgrid(c, c)
    pts = np.stack([X, Y, np.zeros_like(X)], -1)
    E = closed_form_irradiance(pts, (0, 0, height), radius).reshape(cells, 8, cells, 8).mean(axis=(1, 3)).reshape(-1)
    lit = fully_lit(kind, pts, height, radius).reshape(cells, 8, cells, 8).all(axis=(1, 3)).reshape(-1)
    assert lit.sum() >= 16 and np.all(np.isfinite(flux))
    total, var, E = total[lit], var[lit], E[lit]
    z = (total / area - E) / np.sqrt(var / area ** 2 + 1e-30)
    print(kind, height, radius, "worst z", np.abs(z).max(), "total ratio", total.sum() / area / E.sum())
    assert np.all(np.abs(z) < 4.5), z
    z_total = (total.sum() / area - E.sum()) / np.sqrt(var.sum() / area ** 2)
    assert abs(z_total) < 4.0, z_total


# -- every algorithm agrees with pt -------------------------------------------------------------

# A closed unit room, a Soft Falloff point lamp of radius 0.15 m 0.2 m under the ceiling and
# 0.3 m from the back wall the camera looks at: Soft Falloff moves the image mean by -13 %
# (pt 1.68 vs 1.93 as a true sphere, 10 x 10 px).
ROOM_LAMP = dict(kind=0, position=(0.5, 0.7, 0.8), radius=0.15, intensity=(1.0,) * 3)
SEEDS = (0, 1, 2)
PT_SEEDS = (10, 11, 12, 13)
ROOM_SETTINGS = {
    "pt": dict(passes=8, samples_per_pass=16),
    "pm": dict(passes=1, global_photons=20_000),
    "sppm": dict(passes=8, photons_per_pass=20_000),
    "ppm": dict(passes=8, photons_per_pass=20_000),
    "pppm": dict(passes=16, photons_per_pass=20_000),
    "lt": dict(passes=8, light_paths=4096),
    "bpt": dict(passes=8, light_paths=4096),
    "bpm": dict(passes=16, light_paths=4096),
    "vcm": dict(passes=8, light_paths=4096),
}
# (vcm connects only here: without SDS paths the scene analysis turns merging off; bpm
# merges, and the weights test below covers vcm's merging with a Soft Falloff lamp.)
# Density estimation's bias allowance (as tests/core/test_light_visibility_photons.py).
UNBIASED = {"lt", "bpt"}
BIAS = 0.02


def room(lamp, size=10):
    parts = [
        (quad((0, 0, 0), (1, 0, 0), (0, 1, 0)), 0),                        # floor
        (quad((0, 0, 1), (0, 1, 0), (1, 0, 0)), 0),                        # ceiling
        (quad((0, 1, 0), (1, 0, 0), (0, 0, 1)), 0),                        # back
        (quad((0, 0, 0), (0, 0, 1), (0, 1, 0)), 0),                        # left
        (quad((1, 0, 0), (0, 1, 0), (0, 0, 1)), 0),                        # right
        (quad((0, 0, 0), (0, 0, 1), (1, 0, 0))[::-1], 0),                  # front
    ]
    cam = Camera(to_world=look_at((0.5, 0.03, 0.5), (0.5, 1.0, 0.6)), frame=(-0.5, -0.5, 0.5, 0.5),
                 width=size, height=size, clip_start=1e-3)
    return Scene(geometry=geometry(parts), materials=Materials.from_rows([WHITE]), lights=Lights.from_rows([lamp]),
                 camera=cam)


def room_mean(algorithm, seeds, lamp=ROOM_LAMP):
    """Image mean over independent seeds and its standard error."""
    m = []
    for seed in seeds:
        img, _ = render(room(lamp), RenderSettings().replace(algorithm=algorithm, seed=seed,
                                                              **ROOM_SETTINGS[algorithm]))
        assert np.all(np.isfinite(img))
        m.append(float(img[..., :3].mean()))
    m = np.array(m)
    return m.mean(), m.std(ddof=1) / np.sqrt(len(m))


_PT = {}


def pt_room(soft=True):
    if soft not in _PT:
        _PT[soft] = room_mean("pt", PT_SEEDS, dict(ROOM_LAMP, soft_falloff=soft))
    return _PT[soft]


@pytest.mark.parametrize("algorithm", [a for a in ROOM_SETTINGS if a != "pt"])
def test_every_algorithm_agrees_with_the_path_tracer(algorithm):
    ref, ref_err = pt_room()
    sphere, _ = pt_room(soft=False)
    m, err = room_mean(algorithm, SEEDS)
    tol = 4.0 * np.hypot(err, ref_err) + (0.0 if algorithm in UNBIASED else BIAS * ref)
    print(f"{algorithm}: {m:.5f} +- {err:.5f}, pt {ref:.5f} +- {ref_err:.5f} (ratio {m / ref:.4f}), "
          f"true sphere {sphere:.5f}, tolerance {tol:.5f}")
    assert abs(m - ref) <= tol, (m, ref, tol)
    assert abs(sphere - ref) > 2 * tol, (sphere, ref, tol)      # Soft Falloff matters here


def test_emission_ignoring_where_lines_start_to_light_is_caught(monkeypatch):
    """The check can fail: photons kept along their whole line (no s0, no occlusion up to the
    receiver's disk point) make pm +9 % brighter than pt in the room."""
    from kaustika.core.lights import LightSet
    monkeypatch.setattr(LightSet, "soft_falloff_lines_visible", lambda self, q, w, b2, r2: np.ones(len(q), bool))
    ref, ref_err = pt_room()
    m, err = room_mean("pm", SEEDS[:2])
    assert m > ref * (1 + BIAS) + 4.0 * np.hypot(err, ref_err), (m, ref)


# -- bidirectional MIS ---------------------------------------------------------------------------

def soft_lamp_path_check(heuristic, lamp):
    """tests/core/test_vcm.py's PathCheck with ``lamp`` instead of its area light."""
    check = PathCheck(heuristic)
    check.scene.lights = Lights.from_rows([lamp])
    settings = RenderSettings().replace(algorithm="vcm", mis_heuristic=heuristic, radius_factor=0.01)
    check.vcm = VertexMerging(check.scene, settings, RenderStats(), lambda: False, mode="vcm")
    check.vcm.begin_pass(3)
    return check


def disk_point(lamp, x, u=(0.3, -0.5)):
    """A point of the Soft Falloff disk that faces x (light sampling's y from x)."""
    c = np.asarray(lamp["position"], float)
    n = (x - c) / np.linalg.norm(x - c)
    t = np.cross(n, [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0])
    t /= np.linalg.norm(t)
    s = np.cross(n, t)
    return c + lamp["radius"] * (u[0] * t + u[1] * s)


SOFT_LAMPS = {
    "point": dict(kind=0, position=(0.1, -0.05, 1.6), radius=0.3, intensity=(5.0,) * 3),
    "spot": dict(kind=1, position=(0.1, -0.05, 1.6), direction=(0, 0, -1), spot_half_angle=1.2, spot_blend=0.3,
                 radius=0.3, intensity=(5.0,) * 3),
}


@pytest.mark.parametrize("lamp", sorted(SOFT_LAMPS))
@pytest.mark.parametrize("heuristic", ["balance", "power"])
@pytest.mark.parametrize("length", [1, 2, 3])
def test_mis_weights_sum_to_one_with_a_soft_falloff_lamp(lamp, heuristic, length):
    """Every technique of a fixed path camera -> x_1 .. x_k -> y, y on the disk facing x_k:
    the emitter pdfs of the disk (vcm's emitter_pdfs) keep the weights summing to one."""
    row = SOFT_LAMPS[lamp]
    check = soft_lamp_path_check(heuristic, row)
    up, left = np.array([0, 0, 1.0]), np.array([-1.0, 0, 0])
    xs = [np.array([0.2, 0.3, 0.0]), np.array([1.0, 0.1, 0.8]), np.array([0.4, -0.2, 0.0])][:length]
    ns = [up, left, up][:length]
    w = check.weights(xs, ns, disk_point(row, xs[-1]))
    assert all(np.isfinite(x) and 0.0 <= x <= 1.0 for x in w.values()), w
    assert abs(sum(w.values()) - 1.0) < 1e-9, w


@pytest.mark.parametrize("lamp", sorted(SOFT_LAMPS))
def test_bidirectional_pdfs_are_those_of_light_sampling_and_emission(lamp):
    """The weights above sum to one whatever pdfs emitter_pdfs reports, so check that they
    are the samplers' own: NEE's solid-angle pdf (direct |y - x|^2 / cos_l) is what light
    sampling and a BSDF-sampled ray hitting the disk report, and the emission pdf per cosine
    is that of the photons emitted along the same line, from any point of it."""
    row = SOFT_LAMPS[lamp]
    check = soft_lamp_path_check("balance", row)
    v, L = check.vcm, check.vcm.ctx.lights
    rng = np.random.default_rng(5)
    x = np.array([[0.2, 0.3, 0.0], [1.0, 0.1, 0.8], [0.4, -0.2, 0.0]])
    ls = L.sample(x, rng.random((3, 3)))
    assert np.all(ls.pdf > 0)
    y = x + ls.wi * ls.dist[:, None]
    emitter = np.zeros(3, np.int64)
    direct, epdf, cos_l, delta, finite = v.emitter_pdfs(emitter, y, -ls.wi, x)
    assert not delta.any() and finite.all()
    np.testing.assert_allclose(direct * ls.dist ** 2 / cos_l, ls.pdf, rtol=1e-9)
    _, t, _, pdf_hit = L.intersect_lamps(x, ls.wi, np.full(3, np.inf))
    np.testing.assert_allclose(t, ls.dist, rtol=1e-9)
    np.testing.assert_allclose(pdf_hit, ls.pdf, rtol=1e-9)
    # Emitted lines: the same emission pdf at the photon's origin and at the disk point
    # the first receiver's light sampling would find on the same line.
    o, d, _, rec = emit(L, 64, rng, with_pdfs=True)
    far = o + d * 3.0
    at_origin = v.emitter_pdfs(rec.emitter, o, d, far)
    t_disk = np.sum((far - L.lights.position[0]) ** 2, axis=1) / np.sum(d * (far - L.lights.position[0]), axis=1)
    at_disk = v.emitter_pdfs(rec.emitter, far - d * t_disk[:, None], d, far)
    np.testing.assert_allclose(at_origin[1] / at_origin[2], rec.pdf / rec.cos, rtol=1e-9)
    np.testing.assert_allclose(at_disk[1] / at_disk[2], rec.pdf / rec.cos, rtol=1e-9)
    # NEE's pdf from the receiver, whichever point of the line stands for the lamp.
    np.testing.assert_allclose(at_origin[0] * np.sum((far - o) ** 2, axis=1),
                               at_disk[0] * t_disk ** 2, rtol=1e-9)


# -- numbers at every distance -------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["point", "spot"])
def test_finite_at_every_distance(kind):
    """Receivers at the centre, inside, on the radius, just outside and very far; radii from
    1e-9 to 1e3: light sampling, lamp hits, disk pdfs and emission stay finite and >= 0."""
    for radius in (1e-9, 0.25, 1e3):
        row = lamp_row(kind, 0.0, radius, position=(0.2, -0.1, 0.3))
        ctx = RenderContext(plane(row), RenderStats())
        L = ctx.lights
        c = np.asarray(row["position"])
        rng = np.random.default_rng(3)
        dirs = rng.normal(size=(64, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        for dist in (0.0, 1e-12, 0.5 * radius, radius, radius * (1 + 1e-9), 10 * radius, 1e6):
            x = c + dirs * dist
            ls = L.sample(x, rng.random((64, 3)))
            for a in (ls.wi, ls.dist, ls.radiance, ls.pdf):
                assert np.all(np.isfinite(a) | np.isposinf(a)) and np.all(np.nan_to_num(a, posinf=0) >= -1)
            assert np.all(np.isfinite(ls.radiance)) and np.all(ls.radiance >= 0) and np.all(ls.pdf >= 0)
            lamp, t, rad, pdf = L.intersect_lamps(x, -dirs, np.full(64, np.inf))
            assert np.all(np.isfinite(rad)) and np.all(rad >= 0) and np.all(np.isfinite(pdf)) and np.all(pdf >= 0)
            contrib = np.where(ls.pdf > 0, ls.radiance[:, 0] / np.where(ls.pdf > 0, ls.pdf, 1.0), 0.0)
            assert np.all(np.isfinite(contrib))
        o, d, flux = emit(L, 4096, rng)
        assert np.all(np.isfinite(o)) and np.all(np.isfinite(d)) and np.all(np.isfinite(flux)) and np.all(flux >= 0)
