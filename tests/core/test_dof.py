"""Depth of field: the thin-lens camera (core.camera) against thin-lens optics, and every
algorithm through it (the bidirectional family connects light vertices to the lens)."""
import functools
from dataclasses import replace

import numpy as np
import pytest

from kaustika.core.camera import CameraRays, aperture_points
from kaustika.core.render import RenderStats, render
from kaustika.core.settings import RenderSettings

import stats as S
from builders import cornell_scene, look_at
from test_vcm import PathCheck, border_path
from kaustika.core.scene import Camera


def lens_camera(**kw):
    base = dict(to_world=look_at((0.0, -3.0, 0.5), (0.0, 0.0, 0.5)), frame=(-0.4, -0.3, 0.4, 0.3),
                width=40, height=30, clip_start=0.01, filter_width=0.0, lens_radius=0.2, focus_distance=3.0)
    base.update(kw)
    return CameraRays(Camera(**base), filter_width=base["filter_width"])


def rays_through_one_film_point(cam, n=20000, seed=0):
    """Rays through the centre of pixel 517, over the whole lens."""
    rng = np.random.default_rng(seed)
    u = np.concatenate([np.full((n, 2), 0.5), rng.random((n, 2))], axis=1)
    o, d, _, _ = cam.generate(np.full(n, 517), u)
    return o, d


def hits_at_depth(cam, o, d, depth):
    """Camera-space (x, y) where rays cross the plane ``depth`` ahead of the lens."""
    t = (depth - (o - cam.position) @ cam.forward) / (d @ cam.forward)
    return ((o + d * t[:, None] - cam.position) @ cam.rotation)[:, :2]


@pytest.mark.parametrize("blades", [0, 5])
def test_the_plane_in_focus_is_sharp_and_the_blur_circle_follows_thin_lens_optics(blades):
    """Rays through one film point meet in one point at the focus distance; at depth z they
    cover the aperture scaled by |1 - z / f| (similar triangles between the lens and the
    point in focus): radius R |1 - z/f| and, with blades, the polygon's inner radius too."""
    R, f = 0.2, 3.0
    cam = lens_camera(lens_radius=R, focus_distance=f, aperture_blades=blades, aperture_rotation=0.3)
    o, d = rays_through_one_film_point(cam)
    spread = np.linalg.norm(o - cam.position, axis=1)
    assert spread.max() > 0.95 * R and spread.max() <= R * (1 + 1e-12)     # the lens is used
    focus = hits_at_depth(cam, o, d, f)
    assert np.ptp(focus, axis=0).max() < 1e-9
    for z in (1.5, 6.0):
        xy = hits_at_depth(cam, o, d, z)
        r = np.linalg.norm(xy - focus.mean(axis=0) * z / f, axis=1)
        blur = R * abs(1 - z / f)
        assert 0.99 * blur < r.max() <= blur * (1 + 1e-9), (z, r.max(), blur)
        inner = blur * (np.cos(np.pi / blades) if blades else 1.0)
        # Area-uniform on the aperture: the share inside the inscribed circle is its area
        # over the polygon's (n/2 sin(2 pi / n) R^2) or 1 for the disk.
        share = np.mean(r < inner * (1 - 1e-9))
        area = 0.5 * blades * np.sin(2 * np.pi / blades) if blades else np.pi
        expected = np.pi * (inner / blur) ** 2 / area
        if blades:
            assert abs(share - expected) < 4 * np.sqrt(expected * (1 - expected) / len(r)), (share, expected)


def test_anamorphic_ratio_narrows_the_aperture_along_x():
    """Cycles' aperture_ratio divides the aperture's x (kernel camera_sample_aperture)."""
    pts = aperture_points(np.random.default_rng(1).random((20000, 2)), 0, 0.0, 2.0)
    assert abs(np.abs(pts[:, 0]).max() - 0.5) < 0.01 and abs(np.abs(pts[:, 1]).max() - 1.0) < 0.01


def test_polygon_aperture_is_oriented_as_cycles():
    """Cycles' regular_polygon_sample: a side's middle lies in the direction of the rotation
    (reach cos(pi / n) there), a corner half a side further (reach 1)."""
    n, rotation = 5, 0.4
    pts = aperture_points(np.random.default_rng(2).random((200000, 2)), n, rotation, 1.0)
    reach = lambda angle: (pts @ np.array([np.cos(angle), np.sin(angle)])).max()
    assert abs(reach(rotation) - np.cos(np.pi / n)) < 2e-3
    assert abs(reach(rotation + np.pi / n) - 1.0) < 2e-3


def test_orthographic_lens_as_cycles():
    """Cycles' camera_sample_orthographic: from the film point moved by the lens offset
    towards the film point's image at the focus distance straight ahead."""
    cam = lens_camera(kind="ORTHO", frame=(-2.0, -1.5, 2.0, 1.5))
    o, d = rays_through_one_film_point(cam, n=2000)
    focus = hits_at_depth(cam, o, d, 3.0)
    assert np.ptp(focus, axis=0).max() < 1e-9
    assert np.ptp(hits_at_depth(cam, o, d, 0.0), axis=0).min() > 0.3            # the lens's spread


def test_project_through_the_lens_inverts_the_camera_ray():
    """A point on a camera ray, projected through the ray's own lens point, lands in the
    ray's pixel, with the direction back along the ray and the distance to the lens."""
    cam = lens_camera(width=64, height=48)
    rng = np.random.default_rng(4)
    n = 5000
    pixel = rng.integers(0, 64 * 48, n)
    u = rng.random((n, 4))
    o, d, tmin, _ = cam.generate(pixel, u)
    t = rng.uniform(0.5, 9.0, n)
    p = o + d * t[:, None]
    got, w, dist, cos_axis = cam.project(p, u[:, 2:4])
    assert np.array_equal(got, pixel)
    np.testing.assert_allclose(w, -d, atol=1e-9)
    np.testing.assert_allclose(dist, t, rtol=1e-9)
    np.testing.assert_allclose(cos_axis, d @ cam.forward, rtol=1e-9)
    # The start of the ray at the near clip plane is its lens point plus tmin along it.
    np.testing.assert_allclose(cam.lens_plane_distance(o + d * tmin[:, None], d), tmin, rtol=1e-9)


class LensPathCheck(PathCheck):
    """PathCheck's path from a point on a thin lens: the camera vertex is the lens point."""

    def __init__(self, heuristic, lens_u, **kw):
        super().__init__(heuristic, **kw)
        from kaustika.core.integrators.vcm import VertexMerging
        camera = replace(self.scene.camera, lens_radius=0.15, focus_distance=2.0, aperture_blades=6)
        self.scene = replace(self.scene, camera=camera)
        settings = RenderSettings().replace(algorithm="vcm", mis_heuristic=heuristic, radius_factor=0.01)
        self.vcm = VertexMerging(self.scene, settings, RenderStats(), lambda: False, mode="vcm")
        self.vcm.begin_pass(3)
        cam = self.vcm.ctx.camera
        self.cam_pos = cam.position + cam.rotation @ cam.lens_points(np.array([lens_u]))[0]


@pytest.mark.parametrize("heuristic", ["balance", "power"])
@pytest.mark.parametrize("length", [1, 2, 3])
@pytest.mark.parametrize("case", ["far", "close_wide"])
def test_mis_weights_sum_to_one_through_a_lens(case, heuristic, length):
    plain, xs, ns, y = border_path(case, heuristic, length)
    kw = {k: v for k, v in __import__("test_vcm").BORDER_CASES[case].items() if k != "pixel"}
    check = LensPathCheck(heuristic, (0.9, 0.35), **kw)
    assert np.linalg.norm(check.cam_pos - plain.cam_pos) > 0.05       # off the lens centre
    w = check.weights(xs, ns, y)
    assert all(np.isfinite(x) and 0.0 <= x <= 1.0 for x in w.values()), w
    assert abs(sum(w.values()) - 1.0) < 1e-9, w


def test_mis_weight_sum_detects_a_segment_from_the_lens_centre(monkeypatch):
    """The check can fail: the first camera segment measured from the lens centre (as a
    pinhole's) instead of the ray's lens point breaks the sum."""
    from kaustika.core.integrators import vcm as mod

    def from_centre(self, o, d, t, cos_in):
        n = len(d)
        cam = self.ctx.camera
        dvcm = self.mis(self.n_light / cam.pdf_solid_angle(d @ cam.forward))
        return self.arrive(dvcm, np.zeros(n), np.zeros(n), t + np.linalg.norm(o - cam.position, axis=1), cos_in)
    monkeypatch.setattr(mod.VertexMerging, "first_camera_vertex", from_centre)
    kw = {k: v for k, v in __import__("test_vcm").BORDER_CASES["close_wide"].items() if k != "pixel"}
    _, xs, ns, y = border_path("close_wide", "balance", 2)
    w = LensPathCheck("balance", (0.9, 0.35), **kw).weights(xs, ns, y)
    assert abs(sum(w.values()) - 1.0) > 1e-5, w        # 4e-4 here; the sum holds to 1e-9


def defocused_cornell(size=16):
    """The Cornell box with a wide aperture focused 0.3 ahead: the block's front edge (0.48
    away) is blurred over ~2 pixels, the back wall's corners over ~7."""
    scene = cornell_scene(size=size)
    return replace(scene, camera=replace(scene.camera, lens_radius=0.12, focus_distance=0.3,
                                         aperture_blades=6, aperture_rotation=0.2))


@functools.lru_cache(maxsize=None)
def defocused_pt():
    scene = defocused_cornell()
    return [render(scene, RenderSettings().replace(algorithm="pt", passes=128, seed=s, processes=1))[0]
            for s in (1, 2)]


@pytest.mark.parametrize("algorithm", ["lt", "bpt", "vcm", "sppm", "pm"])
def test_every_algorithm_agrees_with_the_path_tracer_through_a_lens(algorithm):
    """Image means (z-test) and per-pixel relMSE at the noise level: a camera connection that
    ignored the lens (a sharp splat) or a lens ignored by the camera walk fails the relMSE."""
    scene = defocused_cornell()
    refs = defocused_pt()
    kw = dict(passes=16, light_paths=4096, processes=1)
    if algorithm in ("sppm", "pm"):
        kw = dict(passes=8 if algorithm == "sppm" else 3, processes=1)
    imgs = [render(scene, RenderSettings().replace(algorithm=algorithm, seed=s, **kw))[0] for s in (3, 4)]
    t = S.mean_test(0.5 * (imgs[0] + imgs[1]), 0.5 * (refs[0] + refs[1]))
    assert t.ok(rel_tol=0.02, z_max=4.0), f"{algorithm}: {t}"
    r = S.relmse_noise_ratio(imgs, refs)
    assert r.ratio < 1.5, f"{algorithm}: {r}"


def test_the_lens_blurs_the_image():
    """The defocused render differs from the pinhole one by far more than the noise."""
    scene = defocused_cornell()
    pinhole = replace(scene, camera=replace(scene.camera, lens_radius=0.0))
    sharp = [render(pinhole, RenderSettings().replace(algorithm="pt", passes=128, seed=s, processes=1))[0]
             for s in (1, 2)]
    assert S.relmse_noise_ratio(defocused_pt(), sharp).ratio > 5
