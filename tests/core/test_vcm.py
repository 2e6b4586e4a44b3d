"""Bidirectional path tracing and VCM: the MIS weights of all techniques of one path sum to
one, and every mode agrees with the path tracer and with exact answers."""
import functools

import numpy as np
import pytest

from kaustika.core.bsdf import BSDF
from kaustika.core.photons import EmissionPdfs
from kaustika.core.render import RenderStats, render
from kaustika.core.scene import Camera, Lights, Materials, Scene
from kaustika.core.settings import RenderSettings

import stats as S
from builders import (cornell_scene, geometry, look_at, mirror_caustic_exact, mirror_caustic_scene, mirror_sds_exact,
                      mirror_sds_scene, open_cornell_scene, quad)


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


class PathCheck:
    """Evaluates, with the integrator's own functions, the MIS weight every technique gives
    one fixed path camera -> x_1 -> ... -> x_k -> y (y on an area light)."""

    def __init__(self, heuristic, eye=(0, -2, 3), target=(0.2, 0.3, 0), clip_start=0.1, frame=0.5):
        floor = quad((-5, -5, 0), (10, 0, 0), (0, 10, 0))
        wall = quad((1, -5, 0), (0, 10, 0), (0, 0, 5))
        scene = Scene(geometry=geometry([(floor, 0), (wall, 0)]),
                      materials=Materials.from_rows([dict(base_color=(0.7, 0.6, 0.5), specular=1.0, roughness=0.6)]),
                      lights=Lights.from_rows([dict(kind=3, position=(0, 0, 2), direction=(0, 0, -1),
                                                    axis_u=(0.25, 0, 0), axis_v=(0, 0.25, 0), intensity=(5.0,) * 3)]),
                      camera=Camera(to_world=look_at(eye, target), frame=(-frame, -frame, frame, frame),
                                    width=64, height=64, clip_start=clip_start))
        from kaustika.core.integrators.vcm import VertexMerging
        settings = RenderSettings().replace(algorithm="vcm", mis_heuristic=heuristic, radius_factor=0.01)
        self.vcm = VertexMerging(scene, settings, RenderStats(), lambda: False, mode="vcm")
        self.vcm.begin_pass(3)
        self.scene = scene
        self.cam_pos = scene.camera.to_world[:3, 3]

    def bsdf(self, x, wo, n):
        return BSDF(self.scene.materials, np.zeros(1, np.int64), wo[None], n[None], n[None])

    def pdf(self, x, n, w_from, w_to):
        """Solid-angle pdf of sampling w_to at x when arriving from w_from."""
        return float(self.bsdf(x, w_from, n).eval(w_to[None])[1][0])

    def weights(self, xs, ns, y):
        v = self.vcm
        k = len(xs)
        pts = [self.cam_pos] + list(xs) + [y]
        ny = np.array([0, 0, -1.0])
        # Directions and cosines along the path.
        dirs = [unit(pts[i + 1] - pts[i]) for i in range(k + 1)]   # camera -> ... -> y
        dist = [np.linalg.norm(pts[i + 1] - pts[i]) for i in range(k + 1)]
        cos_at = lambda i, w: abs(np.dot(w, ns[i]))                 # at xs[i]
        arr = lambda a: np.array([a], float)

        # Camera subpath states at x_1..x_k (before scattering there).
        cam = []
        cos_axis = np.dot(dirs[0], self.vcm.ctx.camera.forward)
        # The camera ray starts on the near clip plane, as the integrator's do.
        t_clip = self.scene.camera.clip_start / cos_axis
        assert t_clip < dist[0], "the first vertex lies before the near clip plane"
        o_clip = self.cam_pos + dirs[0] * t_clip
        for i in range(k):
            if i == 0:
                state = v.first_camera_vertex(o_clip[None], dirs[0][None], arr(dist[0] - t_clip),
                                              arr(cos_at(0, dirs[0])))
            else:
                state = v.arrive(*state, arr(dist[i]), arr(cos_at(i, dirs[i])))
            cam.append(state)
            if i + 1 < k:
                pdir = self.pdf(xs[i], ns[i], -dirs[i], dirs[i + 1])
                bs = self.bsdf(xs[i], -dirs[i], ns[i])
                state = v.scatter_update(bs, dirs[i + 1][None], arr(pdir), np.zeros(1, bool), *state)

        # Light subpath states at x_k..x_1 (emitted at y towards x_k).
        emitter = np.zeros(1, np.int64)
        w_emit = -dirs[k]
        direct, epdf, cos_l, _, _ = v.emitter_pdfs(emitter, y[None], w_emit[None], xs[-1][None])
        rec = EmissionPdfs(epdf, cos_l, np.zeros(1, bool), np.ones(1, bool), emitter)
        lstate = v.light_start(rec)
        light = {}
        for j, i in enumerate(range(k - 1, -1, -1)):        # light vertex at xs[i]
            w_in = -dirs[i + 1]                              # travel direction of the light path
            if j == 0:
                lstate = v.light_first_hit(emitter, y[None], w_in[None], xs[i][None], arr(dist[i + 1]), epdf,
                                           np.ones(1, bool), arr(cos_at(i, w_in)), *lstate)
            else:
                lstate = v.arrive(*lstate, arr(dist[i + 1]), arr(cos_at(i, w_in)))
            light[i] = lstate
            if i > 0:
                wo_l = dirs[i + 1]                           # towards where the light came from
                pdir = self.pdf(xs[i], ns[i], wo_l, -dirs[i])
                bs = self.bsdf(xs[i], wo_l, ns[i])
                lstate = v.scatter_update(bs, (-dirs[i])[None], arr(pdir), np.zeros(1, bool), *lstate)

        out = {}
        # (1) the camera path hits the light.
        dvcm, dvc, dvm = cam[-1]
        pdir = self.pdf(xs[-1], ns[-1], -dirs[k - 1], dirs[k])
        bs = self.bsdf(xs[-1], -dirs[k - 1], ns[-1])
        after = v.scatter_update(bs, dirs[k][None], arr(pdir), np.zeros(1, bool), dvcm, dvc, dvm)
        out["emission"] = v.emission_weight(emitter, y[None], w_emit[None], xs[-1][None], arr(dist[k]), after[0], after[1],
                                            np.array([k + 1]), np.zeros(1, bool))[0]
        # (2) light sampling at x_k.
        light_pdf = direct * dist[k] ** 2 / cos_l
        pdf_rev = self.pdf(xs[-1], ns[-1], dirs[k], -dirs[k - 1])
        out["nee"] = v.nee_weight(arr(pdir), arr(pdf_rev), light_pdf, light_pdf, epdf, arr(cos_at(k - 1, dirs[k])),
                                  cos_l, np.zeros(1, bool), dvcm, dvc)[0]
        # (3) connections camera x_i <-> light x_{i+1}.
        for i in range(k - 1):
            w = dirs[i + 1]
            d2 = dist[i + 1] ** 2
            pc = self.pdf(xs[i], ns[i], -dirs[i], w)
            pl = self.pdf(xs[i + 1], ns[i + 1], dirs[i + 2], -w)
            pc_rev = self.pdf(xs[i], ns[i], w, -dirs[i])
            pl_rev = self.pdf(xs[i + 1], ns[i + 1], -w, dirs[i + 2])
            pc_a = pc * cos_at(i + 1, w) / d2
            pl_a = pl * cos_at(i, w) / d2
            l = light[i + 1]
            c = cam[i]
            out[f"connect{i + 1}"] = v.connection_weight(arr(pc_a), arr(pl_a), arr(pc_rev), arr(pl_rev), l[0], l[1],
                                                         c[0], c[1])[0]
        # (4) light tracing: light vertex x_1 seen by the camera.
        l = light[0]
        to_cam = -dirs[0]
        image_to_surface = v.ctx.camera.pdf_solid_angle(arr(cos_axis)) * cos_at(0, to_cam) / dist[0] ** 2
        wo_l = dirs[1]
        pdf_rev = self.pdf(xs[0], ns[0], to_cam, wo_l)
        out["light_tracing"] = v.camera_connection_weight(image_to_surface, l[0], l[1], arr(pdf_rev))[0]
        # (5) merging at every x_i.
        for i in range(k):
            l, c = light[i], cam[i]
            w_l = dirs[i + 1]
            pc = self.pdf(xs[i], ns[i], -dirs[i], w_l)
            pc_rev = self.pdf(xs[i], ns[i], w_l, -dirs[i])
            out[f"merge{i + 1}"] = v.merge_weight(l[0], l[2], arr(pc), c[0], c[2], arr(pc_rev))[0]
        return out


@pytest.mark.parametrize("heuristic", ["balance", "power"])
@pytest.mark.parametrize("length", [1, 2, 3])
def test_mis_weights_of_all_techniques_sum_to_one(heuristic, length):
    check = PathCheck(heuristic)
    up, left = np.array([0, 0, 1.0]), np.array([-1.0, 0, 0])
    xs = [np.array([0.2, 0.3, 0.0]), np.array([1.0, 0.1, 0.8]), np.array([0.4, -0.2, 0.0])][:length]
    ns = [up, left, up][:length]
    y = np.array([0.1, -0.05, 2.0])
    w = check.weights(xs, ns, y)
    assert all(np.isfinite(x) and 0.0 <= x <= 1.0 for x in w.values()), w
    assert abs(sum(w.values()) - 1.0) < 1e-9, w
    expected = {"emission", "nee", "light_tracing"} | {f"merge{i + 1}" for i in range(length)} | \
        {f"connect{i + 1}" for i in range(length - 1)}
    assert set(w) == expected


def through_pixel(check, fx, fy, plane):
    """The point where the camera ray through the image point (fx, fy) (fractions of the
    frame, 0..1 from the top left) meets the floor z = 0 or the wall x = 1."""
    cam = check.vcm.ctx.camera
    x0, y0, x1, y1 = check.scene.camera.frame
    local = unit([x0 + fx * (x1 - x0), y1 - fy * (y1 - y0), -1.0])
    d = cam.rotation @ local
    o = check.cam_pos
    t = -o[2] / d[2] if plane == "floor" else (1.0 - o[0]) / d[0]
    assert t > 0
    return o + t * d


# Cameras close to the geometry with a large near clip, vertices at the image border and on
# the wall: where Blender's Cornell box put them when bpt measured the first camera segment
# from the clip plane (issue 15).
BORDER_CASES = {
    "far": dict(eye=(0, -2, 3), target=(0.2, 0.3, 0), clip_start=0.1, frame=0.5, pixel=(0.5, 0.5, "floor")),
    "corner": dict(eye=(0, -2, 3), target=(0.2, 0.3, 0), clip_start=0.1, frame=0.5, pixel=(0.01, 0.99, "floor")),
    "close_wide": dict(eye=(0.3, -0.4, 0.6), target=(0.6, 0.3, 0.1), clip_start=0.3, frame=0.9,
                       pixel=(0.98, 0.4, "wall")),
    "close_edge": dict(eye=(0.3, -0.4, 0.6), target=(0.6, 0.3, 0.1), clip_start=0.25, frame=0.9,
                       pixel=(0.02, 0.97, "floor")),
}


def border_path(case, heuristic, length):
    c = dict(BORDER_CASES[case])
    fx, fy, plane = c.pop("pixel")
    check = PathCheck(heuristic, **c)
    first = through_pixel(check, fx, fy, plane)
    up, left = np.array([0, 0, 1.0]), np.array([-1.0, 0, 0])
    n_first = up if plane == "floor" else left
    if plane == "floor":     # floor -> wall -> floor
        rest = [(np.array([1.0, 0.4, 0.7]), left), (np.array([0.3, 0.9, 0.0]), up)]
    else:                    # wall -> floor -> wall
        rest = [(np.array([0.5, 0.6, 0.0]), up), (np.array([1.0, 0.9, 1.1]), left)]
    xs = [first] + [x for x, _ in rest][:length - 1]
    ns = [n_first] + [n for _, n in rest][:length - 1]
    return check, xs, ns, np.array([0.3, 0.2, 2.0])


@pytest.mark.parametrize("heuristic", ["balance", "power"])
@pytest.mark.parametrize("length", [1, 2, 3])
@pytest.mark.parametrize("case", sorted(BORDER_CASES))
def test_mis_weights_sum_to_one_near_the_camera_and_the_border(case, heuristic, length):
    check, xs, ns, y = border_path(case, heuristic, length)
    w = check.weights(xs, ns, y)
    assert all(np.isfinite(x) and 0.0 <= x <= 1.0 for x in w.values()), w
    assert abs(sum(w.values()) - 1.0) < 1e-9, w


def test_weight_sum_detects_a_camera_segment_from_the_clip_plane(monkeypatch):
    """The check can fail: the first camera segment measured from the near clip plane (the
    fault behind issue 15's +3.5 % in bpt and vcm) breaks the sum."""
    from kaustika.core.integrators import vcm as mod

    def from_clip_plane(self, o, d, t, cos_in):
        n = len(d)
        cam = self.ctx.camera
        dvcm = self.mis(self.n_light / cam.pdf_solid_angle(d @ cam.forward))
        return self.arrive(dvcm, np.zeros(n), np.zeros(n), t, cos_in)
    monkeypatch.setattr(mod.VertexMerging, "first_camera_vertex", from_clip_plane)
    check, xs, ns, y = border_path("close_wide", "balance", 2)
    w = check.weights(xs, ns, y)
    assert abs(sum(w.values()) - 1.0) > 1e-3, w


def test_weight_sum_detects_a_wrong_recursion(monkeypatch):
    """The check can fail: drop the +1 of eq. 36 and the weights no longer sum to one."""
    from kaustika.core.integrators import vcm as mod
    check = PathCheck("balance")
    orig = mod.VertexMerging.merge_weight

    def wrong(self, l_dvcm, l_dvm, pdf_c, c_dvcm, c_dvm, pdf_c_rev):
        return orig(self, l_dvcm, l_dvm * 0.5, pdf_c, c_dvcm, c_dvm, pdf_c_rev)
    monkeypatch.setattr(mod.VertexMerging, "merge_weight", wrong)
    xs = [np.array([0.2, 0.3, 0.0]), np.array([1.0, 0.1, 0.8])]
    w = check.weights(xs, [np.array([0, 0, 1.0]), np.array([-1.0, 0, 0])], np.array([0.1, -0.05, 2.0]))
    assert abs(sum(w.values()) - 1.0) > 1e-3


@pytest.mark.parametrize("algorithm", ["lt", "bpt", "bpm", "vcm"])
def test_modes_agree_with_path_tracer_on_cornell(algorithm):
    scene = cornell_scene(size=16)
    ref, _ = render(scene, RenderSettings().replace(algorithm="pt", passes=256, seed=1))
    kw = dict(light_paths=4096)
    if algorithm == "bpm":
        kw["radius_factor"] = 0.03
    img, st = render(scene, RenderSettings().replace(algorithm=algorithm, passes=16, seed=2, **kw))
    ratio = img[..., :3].mean() / ref[..., :3].mean()
    assert abs(ratio - 1) < (0.02 if algorithm in ("lt", "bpm") else 0.01), ratio
    assert st.dropped_samples == 0


# Scenes unlike the closed box the integrator grew up on (issue 15): Cornell's measured box
# seen from outside through Blender's 0.1 m near clip, a close camera with a larger lamp,
# and the whole scene (clip included) scaled by 3.6 with a point lamp.  With the first
# camera segment measured from the clip plane, bpt and vcm were +4.1 % (z = 7.2) and
# +4.3 % (z = 8.2) on the first two.
OPEN_CORNELL = {
    "measured": dict(),
    "close_big_lamp": dict(camera_distance=0.3, lamp=(0.25, 0.25)),
    "scaled_point_lamp": dict(scale=3.6, lamp="point", camera_distance=0.5, clip_start=0.36),
}


@functools.lru_cache(maxsize=None)
def open_cornell_pt(case):
    scene = open_cornell_scene(size=24, **OPEN_CORNELL[case])
    return scene, render(scene, RenderSettings().replace(algorithm="pt", passes=128, seed=1, processes=1))[0]


@pytest.mark.parametrize("algorithm", ["lt", "bpt", "bpm", "vcm"])
@pytest.mark.parametrize("case", sorted(OPEN_CORNELL))
def test_modes_agree_with_path_tracer_on_an_open_cornell_box(case, algorithm):
    scene, ref = open_cornell_pt(case)
    img, st = render(scene, RenderSettings().replace(algorithm=algorithm, passes=32, seed=2, processes=1))
    t = S.mean_test(img, ref)
    assert t.ok(rel_tol=0.03, z_max=4.0), f"{case} {algorithm}: {t}"
    assert st.dropped_samples == 0


@pytest.mark.parametrize("algorithm", ["bpt", "bpm", "vcm"])
def test_mirror_caustic_exact_where_pt_fails(algorithm):
    """Point light beside a mirror, pinhole camera: light tracing / merging find the
    mirrored light that a path tracer cannot."""
    scene = mirror_caustic_scene(16, pinhole=True)
    exact = mirror_caustic_exact(scene)
    kw = dict(light_paths=4096, radius_factor=0.01)
    img, _ = render(scene, RenderSettings().replace(algorithm=algorithm, passes=24, seed=1, **kw))
    assert abs(img[..., 0].mean() / exact.mean() - 1) < 0.03
    pt, _ = render(scene, RenderSettings().replace(algorithm="pt", passes=24, seed=1))
    assert pt[..., 0].mean() / exact.mean() < 0.9


def test_reverse_pdf_equals_a_bsdf_built_from_the_other_side():
    """BSDF.eval(reverse=True), which VCM uses at every vertex, against the pdf of a second
    BSDF built at the same hit with wo and wi swapped: diffuse under a specular layer, metal,
    smooth and rough glass, a mixture; random directions on both sides."""
    rng = np.random.default_rng(3)
    n = 20000
    materials = Materials.from_rows([
        dict(base_color=(0.8, 0.5, 0.2), specular=1.0, roughness=0.5, ior=1.45),
        dict(base_color=(0.9, 0.9, 0.9), metallic=1.0, roughness=0.3),
        dict(base_color=(1, 1, 1), transmission=1.0, roughness=0.4, ior=1.5),
        dict(base_color=(1, 1, 1), transmission=1.0, roughness=0.2, ior=1.33),
        dict(base_color=(0.3, 0.6, 0.9), metallic=0.3, transmission=0.5, roughness=0.6, ior=1.6, specular=0.5)])
    mat = rng.integers(0, 5, n)
    ng = np.array([unit(v) for v in rng.normal(size=(n, 3))])
    wo = np.array([unit(v) for v in rng.normal(size=(n, 3))])
    wi = np.array([unit(v) for v in rng.normal(size=(n, 3))])
    _, pdf, pdf_rev = BSDF(materials, mat, wo, ng, ng.copy()).eval(wi, reverse=True)
    _, rebuilt = BSDF(materials, mat, wi, ng, ng.copy()).eval(wo)
    assert np.count_nonzero(rebuilt) > n // 3                  # both sides and every lobe occur
    np.testing.assert_allclose(pdf_rev, rebuilt, rtol=1e-9, atol=1e-12)
    _, forward = BSDF(materials, mat, wo, ng, ng.copy()).eval(wi)
    np.testing.assert_array_equal(pdf, forward)


def test_sds_seen_in_a_mirror_exact_with_vcm_not_bpt():
    """Caustics seen in a mirror (L S D S E, point light): merging finds them, connections
    cannot.  Over the pixels that see the floor via the mirror, 8 seeds of this vcm setting
    gave 0.9957 +- 0.0029 (the larger radius factor's bias and 1 sd) and bpt 0.80."""
    scene = mirror_sds_scene(32)
    exact, via_mirror = mirror_sds_exact(scene, with_mirror_share=True)
    m = via_mirror == 1
    assert m.sum() > 200
    kw = dict(passes=32, light_paths=16384, radius_factor=0.01, seed=3)
    vcm, _ = render(scene, RenderSettings().replace(algorithm="vcm", **kw))
    assert abs(vcm[..., 0][m].mean() / exact[m].mean() - 1) < 0.02
    bpt, _ = render(scene, RenderSettings().replace(algorithm="bpt", passes=8, light_paths=4096, seed=3))
    assert bpt[..., 0][m].mean() / exact[m].mean() < 0.85


def test_probed_merge_radius_follows_the_light_vertex_density():
    """radius_factor = 0: r0 is the median distance to the 3rd-nearest light vertex of a
    seeded probe pass, so it is the same on every run and, on surfaces, falls as
    1 / sqrt(light paths per pass); a fixed factor gives that fraction of the scene."""
    from kaustika.core.integrators.vcm import VertexMerging
    scene = cornell_scene(size=32)

    def r0(**kw):
        it = VertexMerging(scene, RenderSettings().replace(algorithm="vcm", seed=5, **kw), RenderStats(),
                           lambda: False, mode="vcm")
        it.begin_pass(0)
        return it.r0, it

    a, _ = r0(light_paths=4096)
    b, _ = r0(light_paths=4096)
    c, _ = r0(light_paths=16384)
    assert a == b
    assert 0.4 < c / a < 0.6, c / a
    fixed, it = r0(light_paths=4096, radius_factor=0.003)
    assert fixed == pytest.approx(0.003 * it.geometry_radius)


def lamp_toggle_scene(lamp_kw, size=16):
    """A floor with a diffuse base under a rough specular layer, a diffuse back wall, an
    area lamp over them; pinhole camera (lt can connect to it)."""
    floor = quad((-2, -2, 0), (4, 0, 0), (0, 4, 0))
    wall = quad((-2, 1, 0), (4, 0, 0), (0, 0, 2))
    mats = Materials.from_rows([dict(base_color=(0.6, 0.6, 0.6), specular=1.0, roughness=0.4, ior=1.5),
                                dict(base_color=(0.8, 0.8, 0.8), specular=0.0)])
    lamp = dict(kind=3, position=(0.0, 0.0, 1.2), direction=(0, 0, -1), axis_u=(0.6, 0, 0), axis_v=(0, 0.6, 0),
                intensity=(3.0,) * 3, **lamp_kw)
    cam = Camera(to_world=look_at((0, -2.5, 1.2), (0, 0.3, 0.3)), frame=(-0.4, -0.4, 0.4, 0.4), width=size,
                 height=size)
    return Scene(geometry=geometry([(floor, 0), (wall, 1)]), materials=mats, lights=Lights.from_rows([lamp]),
                 camera=cam)


@functools.lru_cache(maxsize=None)
def pt_lamp_toggle_mean(toggle, passes, seed):
    img, _ = render(lamp_toggle_scene({toggle: False} if toggle else {}),
                    RenderSettings().replace(algorithm="pt", passes=passes, seed=seed))
    return float(img[..., :3].mean())


@pytest.mark.parametrize("algorithm, toggle, tol", [
    ("lt", "visible_diffuse", 0.08), ("bpt", "visible_diffuse", 0.08), ("bpm", "visible_diffuse", 0.08),
    ("vcm", "visible_diffuse", 0.08), ("vcm", "visible_glossy", 0.015)])
def test_modes_honour_lamp_ray_visibility_as_the_path_tracer(algorithm, toggle, tol):
    """A lamp hidden from one ray type lights every technique's paths as pt's (which
    matches Cycles, conformance light_hidden_*): light subpaths take the type of their
    first bounce, connections and merges of first light vertices leave the hidden lobes out,
    camera rays that hit the lamp are corrected by their last bounce.  Tolerances are 4x
    the standard error of the mean measured over three seeds (hidden diffuse, lt: 2.2 %;
    hidden glossy, vcm: 0.2 %, bpm 0.5 %); the toggle moves the image by 27x and 3.7 %."""
    ref = pt_lamp_toggle_mean(toggle, 64, 1)
    img, st = render(lamp_toggle_scene({toggle: False}),
                     RenderSettings().replace(algorithm=algorithm, passes=16, seed=2, light_paths=4096))
    ratio = img[..., :3].mean() / ref
    assert abs(ratio - 1) < tol, ratio
    # The toggle's own effect, by pt with the same seed (its samples in common: 3.85-3.92 %
    # for the glossy toggle over seeds 1-3, where two seeds' renders differ by up to 1 %).
    assert abs(pt_lamp_toggle_mean(None, 64, 1) / ref - 1) > 2 * tol
    assert not any("ray visibility" in w for w in st.warnings), st.warnings


def facing_planes_context(with_occluder=False):
    """Two parallel planes 0.2 apart facing each other (as a block's side faces a wall),
    optionally a third between them."""
    from kaustika.core.integrators.common import RenderContext
    a = quad((0, -2, 0), (0, 4, 0), (0, 0, 1))          # x = 0, normal +x
    b = quad((0.2, -2, 0), (0, 0, 1), (0, 4, 0))        # x = 0.2, normal -x
    parts = [(a, 0), (b, 0)]
    if with_occluder:
        parts.append((quad((0.1, -0.5, -1), (0, 0, 3), (0, 1, 0)), 0))
    scene = Scene(geometry=geometry(parts), materials=Materials.from_rows([dict(base_color=(0.5,) * 3)]),
                  lights=Lights.from_rows([dict(kind=0, position=(0.1, 0, 2), intensity=(1.0,) * 3)]),
                  camera=Camera(width=4, height=4))
    return RenderContext(scene, RenderStats())


def test_connections_between_surfaces_at_grazing_angles_are_visible():
    """Connections end on the light vertex's surface: tested as a segment between the two
    surfaces, both ends pushed off them, they are not blocked by that surface at grazing
    angles.  The shadow test of light samples, which starts off the first surface but ends
    on the second, blocks every one of these (the fault behind bpt and vcm reading 0.2-0.5 %
    dark in boxes with a block: -0.22 %, z = -4.8, before)."""
    rng = np.random.default_rng(1)
    n = 4000
    p = np.stack([np.zeros(n), rng.uniform(-1.9, -0.6, n), rng.uniform(0.1, 0.9, n)], 1)
    q = np.stack([np.full(n, 0.2), rng.uniform(0.6, 1.9, n), rng.uniform(0.1, 0.9, n)], 1)
    ng_p, ng_q = np.tile([1.0, 0, 0], (n, 1)), np.tile([-1.0, 0, 0], (n, 1))
    ctx = facing_planes_context()
    assert np.all(ctx.segments_visible(p, ng_p, q, ng_q))
    d = q - p
    dist = np.linalg.norm(d, axis=1)
    assert not np.any(ctx.shadow_rays_visible(p, ng_p, d / dist[:, None], dist))
    # A plane between them still blocks every segment that crosses it.
    visible = facing_planes_context(with_occluder=True).segments_visible(p, ng_p, q, ng_q)
    crosses = np.abs(0.5 * (p[:, 1] + q[:, 1])) < 0.5     # the segment's midpoint lies at x = 0.1
    assert np.any(crosses) and not np.any(visible[crosses]) and np.all(visible[~crosses])
