"""Photon mapping (pm) in participating media: volume photons (core.photons, Jensen and
Christensen 1998) against answers known exactly and against the path tracer.

* The volume radiance estimate of a uniform cloud of photons with isotropic directions is
  the cloud's flux density over 4 pi, for any anisotropy (the (4/3) pi r^3 and the k-th
  photon on the rim, core.photons.volume_estimates).
* A white medium in a furnace of black walls emitting 1 keeps radiance 1: the stored
  Phi' / sigma_s convention, the camera's medium vertices (light sample + photons that
  scattered before) and the photons' transport together.
* A fog-filled Cornell box: pm's mean agrees with pt's; a glass box of fog lit from outside
  (all light in the medium arrives through the glass: L S+ V, the volume caustic map).
* sppm and pppm (medium visible points gathering volume photons, core.integrators.progressive)
  agree with pt in the fog-filled Cornell box, and keep the white medium's furnace at 1.
* Volume emission (issue 19): a box of glowing fog emits photons (core.media.VolumeEmitters,
  uniform in the volume, 4 pi L_e V in all); pm and sppm agree with pt over the image, the
  fog seen directly and the walls it lights, beside the lamp and with the fog alone.

pm's photon maps are shared by every pixel of a pass, so its noise is correlated across
pixels: the spread of independent renders (seeds) gives its standard error, not the pixels.
"""
import numpy as np
import pytest

from kaustika.core.integrators.common import RenderContext
from kaustika.core.photons import VolumeBatch, VolumeMap
from kaustika.core.render import RenderStats, render
from kaustika.core.scene import LIGHT_POINT, Camera, Geometry, Lights, Materials, Scene
from kaustika.core.settings import RenderSettings

from builders import box, cornell_scene, geometry, look_at, quad, sphere
from test_media import black_furnace, fog_cornell, with_medium


def run(scene, **kw):
    return render(scene, RenderSettings().replace(**kw))


_PT_MEANS = {}


def pt_mean(make, passes):
    """pt's image mean (3,) and its standard error, from the pixel differences of two seeds
    (pt's pixels are independent estimates; tests/stats.py); kept per (make, passes) for the
    tests that compare with the same one."""
    key = (getattr(make, "__name__", None), passes)
    if key[0] not in (None, "<lambda>") and key in _PT_MEANS:
        return _PT_MEANS[key]
    _PT_MEANS[key] = _pt_mean(make, passes)
    return _PT_MEANS[key]


def _pt_mean(make, passes):
    a, b = (run(make(), algorithm="pt", passes=passes, seed=seed)[0][..., :3].reshape(-1, 3) for seed in (1, 2))
    return (a + b).mean(axis=0) / 2, (a - b).std(axis=0) / (2 * np.sqrt(len(a)))


def seed_means(make, seeds, **kw):
    """(per-seed image means (seeds, 3), the last stats)."""
    out, stats = [], None
    for seed in seeds:
        img, stats = run(make(), seed=seed, **kw)
        assert np.all(np.isfinite(img))
        out.append(img[..., :3].reshape(-1, 3).mean(axis=0))
    return np.array(out), stats


def against_pt(make, pt_passes, **kw):
    """(mean over 4 seeds of the render ``kw`` asks for, pt's mean, the standard error of
    their difference, the last stats), printed."""
    pt, pt_se = pt_mean(make, pt_passes)
    means, stats = seed_means(make, range(4), **kw)
    mean, own_se = means.mean(axis=0), means.std(axis=0, ddof=1) / np.sqrt(len(means))
    print(kw.get("algorithm"), mean, "+-", own_se, "pt", pt, "+-", pt_se)
    return mean, pt, np.sqrt(pt_se ** 2 + own_se ** 2), stats


@pytest.mark.parametrize("g", [0.0, 0.5, -0.5])
def test_volume_estimate_of_a_uniform_cloud(g):
    rng = np.random.default_rng(1)
    n = 100_000
    w = rng.normal(size=(n, 3))
    w /= np.linalg.norm(w, axis=1)[:, None]
    flux = np.full((n, 3), 2.0 / n, np.float32)               # 2 per unit volume
    vmap = VolumeMap(VolumeBatch(rng.random((n, 3)).astype(np.float32), w.astype(np.float32), flux,
                                 np.ones(n, np.uint8), np.zeros(n, bool)))
    q = 4000
    x = 0.3 + 0.4 * rng.random((q, 3))                          # spheres inside the cloud
    d = rng.normal(size=(q, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    L = vmap.radiance(x, d, np.full(q, g), k=50, r_max=0.2)
    got = L.mean(axis=0) * 4.0 * np.pi / 2.0
    # Neighbouring queries share photons: 3 % is far outside their spread (0.3-0.6 % measured).
    assert np.allclose(got, 1.0, atol=0.03), got
    # Fewer than min_photons within r_max: 0, not a huge estimate from a tiny sphere.
    assert np.all(vmap.radiance(np.full((2, 3), 5.0), d[:2], np.zeros(2), k=50, r_max=0.2) == 0.0)


@pytest.mark.parametrize("sigma_s,g", [((2.0,) * 3, 0.0), ((2.0,) * 3, 0.4), ((1.0, 2.0, 3.0), 0.3)])
def test_white_medium_in_a_black_furnace_keeps_its_radiance_with_pm(sigma_s, g):
    # 12 seeds: the seeds' spread is heavy-tailed (a photon weighted up in one image), and
    # 6 seeds' standard error of the grey g = 0.4 case read 0.030 / 0.075 / 0.033 over seed
    # sets 0-5 / 6-11 / 12-17 (0.065 / 0.048 / 0.032 with pm's camera numbers from core.qmc).
    means, stats = seed_means(lambda: black_furnace(dict(sigma_s=sigma_s, g=g), size=8), range(12),
                              algorithm="pm", passes=2, max_depth=256, photon_max_depth=256, global_photons=40_000)
    assert stats.algorithm == "pm" and not stats.warnings, stats.warnings
    assert "volume_photons" in stats.effects["enabled"]
    mean, se = means.mean(axis=0), means.std(axis=0, ddof=1) / np.sqrt(len(means))
    print("mean", mean, "s.e.", se)
    assert np.all(np.abs(mean - 1.0) < 4 * se + 0.01), (mean, se)
    # Precise enough for the mean to tell (the chromatic red, sampled by one channel in three
    # with weights up to 3x, is the noisiest: 0.043 measured).
    assert np.all(se < 0.06), se


def fog_cornell_12():
    return fog_cornell(1.0, size=12)


def test_pm_matches_pt_in_a_fog_box():
    """World fog (absorbing, chromatic, g 0.4) in the lamp-lit Cornell box: surface vertices
    (light samples through fog, final gather rays scattering in it), medium vertices."""
    pm_mean, pt, se, stats = against_pt(fog_cornell_12, 512, algorithm="pm", passes=4, global_photons=40_000)
    assert stats.algorithm == "pm" and stats.counters["photons_stored_volume"] > 0
    # Density estimation's blur is allowed 1.5 %.  Spheres cut by the walls read low there
    # (boundary bias) unless the estimate's volume is the open part of its sphere
    # (core.photons.open_sphere_fraction): measured here -1.5 / -1.3 / -1.2 % per channel with
    # the whole sphere, -0.65 / -0.40 / -0.36 % with the open part.
    assert np.all(np.abs(pm_mean - pt) < 4 * se + 0.015 * pt), (pm_mean, pt, se)


@pytest.mark.parametrize("algorithm", ["sppm", "pppm"])
def test_progressive_photon_mapping_matches_pt_in_a_fog_box(algorithm):
    """The same fog box with sppm and pppm: medium visible points (the camera paths' first
    medium vertices, a light sample each) gathering the volume photons in their spheres, the
    radius shrinking in 3D; surface visible points behind the fog."""
    mean, pt, se, stats = against_pt(fog_cornell_12, 512, algorithm=algorithm, passes=8, photons_per_pass=50_000)
    assert stats.algorithm == algorithm and not stats.warnings, stats.warnings
    assert "volume_photons" in stats.effects["enabled"]
    assert stats.counters["photons_stored_volume"] > 0 and stats.counters["medium_visible_points"] > 0
    # Measured (4 seeds x 8 passes of 50k photons): sppm +0.1 / -0.6 / -0.4 %, pppm -0.1 / -0.7 /
    # -0.5 % per channel (s.e. ~0.5-1 %) with each sphere's open part (core.photons
    # open_sphere_fraction); over the whole sphere (boundary bias at the walls) sppm -0.1 / -0.8
    # / -0.6 %, pppm -0.3 / -0.9 / -0.7 %.  Allowed as pm's: 1.5 %.
    assert np.all(np.abs(mean - pt) < 4 * se + 0.015 * pt), (mean, pt, se)


def test_white_medium_in_a_black_furnace_keeps_its_radiance_with_sppm():
    """Multiple scattering carried by the volume photons alone (every medium visible point's
    light sample sees the black walls' emission 1 through the fog; the rest is photons)."""
    means, stats = seed_means(lambda: black_furnace(dict(sigma_s=(2.0,) * 3, g=0.4), size=8), range(4),
                              algorithm="sppm", passes=8, max_depth=256, photon_max_depth=256,
                              photons_per_pass=40_000)
    assert stats.algorithm == "sppm" and not stats.warnings, stats.warnings
    mean, se = means.mean(axis=0), means.std(axis=0, ddof=1) / np.sqrt(len(means))
    print("mean", mean, "s.e.", se)
    # Measured 0.974 +- 0.018.
    assert np.all(np.abs(mean - 1.0) < 4 * se + 0.01), (mean, se)
    assert np.all(se < 0.05), se


def glass_box_of_fog(size=8):
    """A glass box (IOR 1.33) of fog on a grey floor under a large emitting quad: every bit of
    light in the medium came through the glass (L S+ V), which light samples cannot reach (the
    glass blocks shadow rays); the caustic photons' volume map carries it in pm, refracted
    phase-sampled rays finding the quad in pt."""
    parts = [(quad((-4, -4, 0), (8, 0, 0), (0, 8, 0)), 0), (box((-0.5, -0.5, 0.01), (0.5, 0.5, 1.01)), 1),
             (quad((-3, -3, 2.5), (0, 6, 0), (6, 0, 0)), 2)]
    mats = Materials.from_rows([dict(name="floor"), dict(name="glass", transmission=1.0, ior=1.33, roughness=0.0),
                                dict(name="sky", base_color=(0, 0, 0), emission=(1.0, 1.0, 1.0))])
    cam = Camera(to_world=look_at((0.0, -4.0, 1.2), (0, 0, 0.5)), width=size, height=size,
                 frame=(-0.16, -0.16, 0.16, 0.16))
    scene = Scene(geometry=geometry(parts), materials=mats, camera=cam)
    return with_medium(scene, 1, dict(sigma_s=(1.5,) * 3, sigma_a=(0.2,) * 3, g=0.3))


def test_pm_matches_pt_in_a_glass_box_of_fog():
    pm_mean, pt, se, stats = against_pt(glass_box_of_fog, 1024, algorithm="pm", passes=2, global_photons=50_000,
                                        caustic_photons=100_000, photons_per_estimate=20)
    assert stats.counters["photons_stored_volume_caustic"] > 0
    # The box is small beside the volume estimate's spheres (k-th photon at ~0.1 here): near the
    # glass they reach out of the medium, where no photon is.  Over the whole sphere the
    # estimate read low (boundary bias, shrinking with the radius; with k = 50 photons -14 % at
    # 40k caustic photons, -7 % at 400k and k = 15; here, 100k and 8 per volume estimate,
    # -6.5 %); over the open part of each sphere (core.photons.open_sphere_fraction) -4.0 %
    # (s.e. 3.2 %); allowed 7 %.  Without the L S+ V photons the medium would be dark.
    assert np.all(np.abs(pm_mean - pt) < 4 * se + 0.07 * pt), (pm_mean, pt, se)


def test_sppm_matches_pt_in_a_glass_box_of_fog():
    """All light in the medium came through the glass (L S+ V): the medium visible points' light
    samples are blocked by it, so the volume photons carry it all."""
    mean, pt, se, stats = against_pt(glass_box_of_fog, 1024, algorithm="sppm", passes=16, photons_per_pass=50_000)
    assert stats.algorithm == "sppm" and stats.counters["medium_visible_points"] > 0
    # The spheres (~0.1 at first in a box 1 wide) reach out of the medium near the glass: over
    # the whole sphere the estimate read -7.7 % at 16 passes, -5.7 % at 64 (pppm -7.9 % at 16),
    # shrinking slowly with the radius (R^3 ~ i^(alpha - 1) in 3D); over its open part
    # (core.photons.open_sphere_fraction) -0.1 % at 16 (s.e. 1.2 %); allowed 3 %.  Without the
    # photons the medium would be dark.
    assert np.all(np.abs(mean - pt) < 4 * se + 0.03 * pt), (mean, pt, se)


def glass_ball_in_fog(size=8):
    """A glass ball under a point lamp in world fog: light focused into open fog (the
    volumetric caustic of scenes/fog_caustic.blend, issue 19)."""
    parts = [(quad((-4, -4, 0), (8, 0, 0), (0, 8, 0)), 0), (sphere((0, 0, 1.0), 0.5), 1)]
    mats = Materials.from_rows([dict(name="floor"), dict(name="glass", transmission=1.0, ior=1.5, roughness=0.0)])
    lights = Lights.from_rows([dict(kind=LIGHT_POINT, position=(0.0, 0.0, 3.0), intensity=(50.0,) * 3)])
    cam = Camera(to_world=look_at((0.0, -5.0, 1.0), (0, 0, 0.8)), width=size, height=size)
    scene = Scene(geometry=geometry(parts), materials=mats, lights=lights, camera=cam)
    scene.materials.medium = np.full(2, -1, np.int32)
    scene.materials.null_surface = np.zeros(2, bool)
    from kaustika.core.scene import Media
    scene.media = Media.from_rows([dict(sigma_s=(0.15,) * 3, g=0.3)])
    scene.world_medium = 0
    return scene


def test_auto_picks_pm_for_light_focused_into_the_worlds_fog():
    img, stats = run(glass_ball_in_fog(), algorithm="auto", passes=1, global_photons=5000, caustic_photons=5000)
    assert stats.algorithm == "pm", stats.auto_choice
    assert "volume_caustics" in stats.effects["enabled"] and "volume" in stats.auto_choice["reason"]
    assert np.all(np.isfinite(img))
    # Focused into a bounded medium (fog in a glass box) or no specular surface: pt.
    _, stats = run(glass_box_of_fog(), algorithm="auto", passes=1)
    assert stats.algorithm == "pt" and "volume_caustics" in stats.effects["skipped"], stats.effects
    _, stats = run(fog_cornell(1.0, size=8), algorithm="auto", passes=1)
    assert stats.algorithm == "pt"


# -- volume emission (issue 19) -------------------------------------------------------------------

GLOWING_FOG = dict(sigma_s=(1.0, 1.5, 2.0), sigma_a=(0.5,) * 3, g=0.3, emission=(6.0, 3.0, 1.5))


def glowing_fog_box(lamp=0.25, size=12, shape=None, walls=None):
    """The Cornell box with a box of glowing fog (Principled Volume emission, a boundary-only
    material) standing on the floor beside the tall box, its lamp at ``lamp`` times its power
    (0: none, the fog its only light).  ``shape``: other closed triangles for the fog;
    ``walls``: a base colour for the walls and boxes."""
    scene = cornell_scene(size=size)
    fog = geometry([(shape if shape is not None else box((0.12, 0.3, 0.0), (0.45, 0.6, 0.5)), 3)])
    g = scene.geometry
    scene.geometry = Geometry(vertices=np.concatenate([g.vertices, fog.vertices]),
                              normals=np.concatenate([g.normals, fog.normals]),
                              uvs=np.concatenate([g.uvs, fog.uvs]), material=np.concatenate([g.material, fog.material]))
    colours = [(0.73, 0.73, 0.73), (0.65, 0.05, 0.05), (0.12, 0.45, 0.15)] if walls is None else [walls] * 3
    scene.materials = Materials.from_rows([dict(name=n, base_color=c, specular=0.0)
                                           for n, c in zip(("white", "red", "green"), colours)]
                                          + [dict(name="glowing fog")])
    scene.lights = Lights.from_rows([]) if lamp == 0 else scene.lights
    scene.lights.intensity = scene.lights.intensity * lamp
    return with_medium(scene, 3, GLOWING_FOG, null=True)


def test_volume_emitters_start_photons_inside_with_the_mediums_power():
    """A ball of glowing fog: photons start inside it (rejection sampling in its bounding box),
    each with flux 4 pi L_e V / N, V the mesh's volume (the divergence theorem)."""
    centre, radius = np.array([0.3, 0.45, 0.25]), 0.2
    scene = glowing_fog_box(shape=sphere(centre, radius))
    ctx = RenderContext(scene, RenderStats())
    emitters = ctx.volume_emitters
    assert emitters is not None and emitters.count == 1
    v = emitters.volume[0]
    assert 0.97 * (4 / 3) * np.pi * radius ** 3 < v < (4 / 3) * np.pi * radius ** 3     # the inscribed polyhedron
    n = 20_000
    o, d, flux = emitters.sample(n, np.random.default_rng(3), share=1.0, n_total=n)
    assert np.all(np.linalg.norm(o - centre, axis=1) < radius)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0) and np.all(np.abs(d.mean(axis=0)) < 0.03)
    assert np.allclose(flux.sum(axis=0), 4 * np.pi * v * np.array(GLOWING_FOG["emission"]))
    # Uniform in the volume: the mean squared distance from the centre is 3/5 r^2 (s.e. 0.6 %).
    assert abs(np.mean(np.sum((o - centre) ** 2, axis=1)) / (0.6 * radius ** 2) - 1.0) < 0.03


def fog_seen_directly():
    """The pixels whose camera ray passes through the glowing fog (its emission alone, the
    walls black, no bounce)."""
    img, _ = run(glowing_fog_box(lamp=0, walls=(0.0, 0.0, 0.0)), algorithm="pt", passes=1, max_depth=0)
    return img[..., :3].reshape(-1, 3).sum(axis=1) > 0.0


def lit_glowing_fog_box():
    return glowing_fog_box(lamp=0.25)


def dark_glowing_fog_box():
    return glowing_fog_box(lamp=0.0)


_PT_IMAGES = {}


def pt_images(make):
    """pt's pixels (two seeds of 512 passes) of scene ``make``, kept for the next test."""
    if make.__name__ not in _PT_IMAGES:
        _PT_IMAGES[make.__name__] = [run(make(), algorithm="pt", passes=512, seed=s)[0][..., :3].reshape(-1, 3)
                                     for s in (1, 2)]
    return _PT_IMAGES[make.__name__]


@pytest.mark.parametrize("make,algorithm,kw", [
    (lit_glowing_fog_box, "pm", dict(passes=4, global_photons=40_000)),
    (lit_glowing_fog_box, "sppm", dict(passes=8, photons_per_pass=50_000)),
    (dark_glowing_fog_box, "pm", dict(passes=2, global_photons=40_000))])
def test_photon_methods_match_pt_with_a_box_of_glowing_fog(make, algorithm, kw):
    """Photons emitted from the glowing fog (core.media.VolumeEmitters), chosen by power with
    the lamp (or alone, the lamp off), against pt over the image, the fog seen directly (its
    emission along the camera rays plus its in-scattered light) and the walls it lights (pm:
    the gather rays' first segments and the global map; sppm: photons from their first hit)."""
    seen = fog_seen_directly()
    assert 10 < seen.sum() < len(seen) - 10
    regions = dict(image=np.ones(len(seen), bool), fog=seen, walls=~seen)
    pt = pt_images(make)
    own, stats = [], None
    for seed in range(4):
        img, stats = run(make(), algorithm=algorithm, seed=seed, **kw)
        own.append(img[..., :3].reshape(-1, 3))
    assert stats.algorithm == algorithm and not stats.warnings, stats.warnings
    assert "volume_emission_photons" in stats.effects["enabled"]
    for name, r in regions.items():
        pt_mean = (pt[0][r] + pt[1][r]).mean(axis=0) / 2
        pt_se = (pt[0][r] - pt[1][r]).std(axis=0) / (2 * np.sqrt(r.sum()))
        means = np.array([o[r].mean(axis=0) for o in own])
        mean, se = means.mean(axis=0), np.sqrt(means.var(axis=0, ddof=1) / len(means) + pt_se ** 2)
        print(algorithm, name, mean, "pt", pt_mean, "rel", (mean - pt_mean) / pt_mean, "z", (mean - pt_mean) / se)
        # Measured (4 seeds, per channel, image / fog / walls): lit, pm +0.2 -0.2 -0.2 / +0.4 +0.2
        # +0.6 / +0.0 -0.3 -0.5 %, sppm -0.1 -0.6 -1.0 / +1.0 -0.3 -1.7 (z -2.2) / -0.8 -0.7 -0.7 %;
        # dark (pm, 2 passes), fog -1.3 -1.4 -1.3 / walls +2.1 +2.0 +1.9 % (z < 1.1; at 4 passes
        # image -0.3 -0.8 -0.8 / -0.8 -1.1 -1.0 / +0.5 -0.2 -0.4 %); |z| < 1.4 elsewhere.  With
        # the emission left out of the gather rays the walls of the dark box read -23 -29 -30 %
        # (pm, one seed).
        # Allowed as the fog box's: 1.5 %.
        assert np.all(np.abs(mean - pt_mean) < 4 * se + 0.015 * pt_mean), (name, mean, pt_mean, se)
