"""Participating media (core.media) in the path tracer (and, where marked, in pm: more in
test_media_photons.py), against answers known exactly.

* A furnace of black walls emitting 1, filled with a white (non-absorbing) medium: radiance
  is 1 everywhere whatever the medium does (grey or chromatic, any anisotropy).
* Transmittance: a camera looking through a slab of pure absorber at an emitter sees
  exp(-sigma_a d) of it.
* Density 0 gives the image without the medium; the medium scaled with the scene (density
  scaled inversely) gives the same image; thick media and anisotropy +-0.99 stay finite.
"""
import numpy as np
import pytest

from kaustika.core.render import render
from kaustika.core.scene import LIGHT_POINT, Camera, Lights, Materials, Media, Scene
from kaustika.core.settings import RenderSettings

from builders import box, cornell_scene, furnace_scene, geometry, look_at, quad


def run(scene, **kw):
    kw.setdefault("algorithm", "pt")
    return render(scene, RenderSettings().replace(**kw))


def with_medium(scene, material, row, null=False):
    """The scene with medium ``row`` inside ``material`` (its boundary only, with ``null``)."""
    mats = scene.materials
    mats.medium = np.full(mats.count, -1, np.int32)
    mats.medium[material] = 0
    mats.null_surface = np.zeros(mats.count, bool)
    if null:
        mats.null_surface[material] = True
        mats.transmission[material], mats.ior[material], mats.roughness[material] = 1.0, 1.0, 0.0
        mats.base_color[material] = 0.0
        mats.glass_color[material] = 1.0
    scene.media = Media.from_rows([row])
    return scene


def black_furnace(row, scale=1.0, size=12):
    scene = furnace_scene(albedo=0.0, emission=1.0, size=size, scale=scale)
    return with_medium(scene, 0, row)


@pytest.mark.parametrize("sigma_s,g", [((2.0,) * 3, 0.0), ((2.0,) * 3, 0.9), ((2.0,) * 3, -0.99),
                                       ((1.0, 2.0, 3.0), 0.5)])
def test_white_medium_in_a_furnace_keeps_its_radiance(sigma_s, g):
    # The chromatic medium's blue, whose one-channel distance samples are weighted up to 3x
    # per event, is heavy-tailed: at 16 passes its standard error read 0.019-0.077 over
    # seeds 1-6 with independent numbers, 0.018-0.026 with pt's scrambled Sobol points
    # (core.qmc); at 32 passes 0.015-0.018 (seeds 0-3).
    chromatic = len(set(sigma_s)) > 1
    img, stats = run(black_furnace(dict(sigma_s=sigma_s, g=g), size=24), passes=32 if chromatic else 16,
                     max_depth=512)
    rgb = img[..., :3].reshape(-1, 3)
    assert np.all(np.isfinite(rgb))
    assert stats.effects["enabled"].count("media") == 1
    # Pixels are independent estimates: the standard error of their mean, per channel.
    err = rgb.std(axis=0) / np.sqrt(len(rgb))
    assert np.all(np.abs(rgb.mean(axis=0) - 1.0) < 5 * err + 1e-3), (rgb.mean(axis=0), err)
    # Precise enough for the mean to tell.
    assert np.all(err < 0.025), err


def slab_scene(sigma_a, thickness=0.5, null=True, size=8):
    """An emitting wall (radiance 1) at y = 2 seen along +y through an absorbing box slab."""
    parts = [(quad((-5, 2, -5), (0, 0, 10), (10, 0, 0)), 0),                 # emitter facing -y
             (box((-5, 1.0, -5), (5, 1.0 + thickness, 5)), 1)]
    mats = Materials.from_rows([dict(name="emitter", base_color=(0, 0, 0), emission=(1.0, 1.0, 1.0)),
                                dict(name="slab")])
    cam = Camera(to_world=look_at((0, 0, 0), (0, 1, 0)), frame=(-0.05, -0.05, 0.05, 0.05), width=size,
                 height=size, clip_start=1e-3)
    scene = Scene(geometry=geometry(parts), materials=mats, camera=cam)
    return with_medium(scene, 1, dict(sigma_a=sigma_a), null=null)


def test_absorbing_slab_transmits_beer_lambert():
    sigma = np.array([0.5, 2.0, 4.0])
    img, stats = run(slab_scene(tuple(sigma)), passes=1, max_depth=4)
    expect = np.exp(-sigma * 0.5)
    got = img[..., :3].reshape(-1, 3).mean(axis=0)
    # The pinhole's rays cross the slab at up to 3 degrees: path length 0.5 / cos <= 0.5007.
    assert np.allclose(got, expect, rtol=3e-3), (got, expect)
    assert not stats.warnings, stats.warnings


@pytest.mark.parametrize("algorithm", ["pt", "pm", "sppm", "pppm"])
def test_density_zero_is_the_scene_without_medium(algorithm):
    kw = dict(passes=2, algorithm=algorithm, global_photons=20000, photons_per_pass=20000)
    plain, _ = run(cornell_scene(size=12), **kw)
    scene = with_medium(cornell_scene(size=12), 0, dict(sigma_s=(0.0,) * 3, sigma_a=(0.0,) * 3))
    scene.world_medium = 0            # the world's fog, of density 0
    img, stats = run(scene, **kw)
    assert "media" in stats.effects["skipped"]
    assert np.array_equal(img, plain)


def fog_cornell(scale, size=12):
    scene = cornell_scene(scale=scale, size=size)
    scene.media = Media.from_rows([dict(sigma_s=(0.6 / scale, 0.8 / scale, 1.0 / scale),
                                        sigma_a=(0.3 / scale,) * 3, g=0.4)])
    scene.world_medium = 0
    return scene


@pytest.mark.parametrize("algorithm", ["pt", "pm", "sppm"])
def test_medium_scaled_with_the_scene_gives_the_same_image(algorithm):
    kw = dict(seed=3, algorithm=algorithm, passes=4 if algorithm == "pt" else 2, global_photons=20000,
              photons_per_pass=20000)
    ref, _ = run(fog_cornell(1.0), **kw)
    for scale in (1e-3, 1e4):
        img, _ = run(fog_cornell(scale), **kw)
        mean_ref, mean = ref[..., :3].mean(), img[..., :3].mean()
        assert abs(mean - mean_ref) < 0.03 * mean_ref, (scale, mean, mean_ref)


@pytest.mark.parametrize("algorithm", ["pt", "pm", "sppm"])
@pytest.mark.parametrize("row", [dict(sigma_s=(1e4,) * 3, sigma_a=(1e2,) * 3, g=0.99),
                                 dict(sigma_s=(1e4, 1.0, 0.0), g=-0.99),
                                 dict(sigma_s=(2.0, 1.0, 0.5), g=0.99),
                                 dict(sigma_a=(1e4,) * 3, emission=(5.0, 0.0, 1.0))])
def test_extreme_media_stay_finite(row, algorithm):
    scene = cornell_scene(size=10)
    scene.media = Media.from_rows([row])
    scene.world_medium = 0
    img, stats = run(scene, passes=2 if algorithm == "sppm" else 1, max_depth=8, algorithm=algorithm,
                     global_photons=20000, photons_per_pass=20000)
    assert np.all(np.isfinite(img)) and np.all(img >= 0.0)
    assert stats.dropped_samples == 0


def test_photon_algorithms_fall_back_to_pt_with_a_warning():
    """pm and the progressive photon mappers carry light through media
    (tests/core/test_media_photons.py), also media inside meshes that emit; the bidirectional
    algorithms, the photon methods in world fog that emits (no photons from the world's volume
    emission) and pm without final gathering beside an emitting medium render with pt."""
    scene = fog_cornell(1.0, size=8)
    img, stats = run(scene, passes=1, algorithm="vcm")
    assert stats.algorithm == "pt"
    assert any("participating media" in w and "vcm" in w for w in stats.warnings), stats.warnings
    _, stats = run(fog_cornell(1.0, size=8), passes=1, algorithm="pm", global_photons=5000, caustic_photons=5000)
    assert stats.algorithm == "pm" and not stats.warnings, stats.warnings
    for algorithm in ("sppm", "pppm", "ppm"):
        _, stats = run(fog_cornell(1.0, size=8), passes=1, algorithm=algorithm, photons_per_pass=5000)
        assert stats.algorithm == algorithm and not stats.warnings, (algorithm, stats.warnings)
    for algorithm in ("pm", "sppm"):
        glowing = fog_cornell(1.0, size=8)
        glowing.media = Media.from_rows([dict(sigma_s=(0.5,) * 3, emission=(0.2, 0.1, 0.0))])
        _, stats = run(glowing, passes=1, algorithm=algorithm)
        assert stats.algorithm == "pt"
        assert any("world's volume emission" in w and algorithm in w for w in stats.warnings), stats.warnings
    from test_media_photons import glowing_fog_box
    for algorithm in ("pm", "ppm", "sppm", "pppm"):
        _, stats = run(glowing_fog_box(size=8), passes=1, algorithm=algorithm, global_photons=5000,
                       caustic_photons=5000, photons_per_pass=5000)
        assert stats.algorithm == algorithm and not stats.warnings, (algorithm, stats.warnings)
    _, stats = run(glowing_fog_box(size=8), passes=1, algorithm="pm", final_gather_rays=0)
    assert stats.algorithm == "pt" and any("final_gather_rays = 0" in w for w in stats.warnings), stats.warnings


@pytest.mark.parametrize("algorithm", ["pm", "sppm"])
def test_photon_methods_leave_the_lighting_passes_out_in_media_with_a_warning(algorithm):
    """pt splits its light in media (test_light_passes); pm's and sppm's walks, which end at
    medium vertices, do not yet."""
    img, stats = render(fog_cornell(1.0, size=8), RenderSettings().replace(
        algorithm=algorithm, passes=1, global_photons=2000, caustic_photons=2000, photons_per_pass=2000),
        light_passes=("Diffuse Direct",))
    assert stats.algorithm == algorithm and np.all(np.isfinite(img))
    assert any("participating media" in w and "Diffuse Direct" in w and algorithm in w for w in stats.warnings), \
        stats.warnings


def lamps_in_fog(size=16):
    """Two point lamps of different power inside world fog, just outside the view of a camera
    whose rays pass 0.06-0.1 from them (closer, a pixel's variance grows without bound: L ~
    1/D for a ray passing at D) and end on a black backdrop at y = 3 (nothing but the fog
    scatters)."""
    parts = [(quad((-20, 3, -20), (0, 0, 40), (40, 0, 0)), 0)]
    mats = Materials.from_rows([dict(name="backdrop", base_color=(0, 0, 0))])
    lights = Lights.from_rows([dict(kind=LIGHT_POINT, position=(0.36, 1.1, 0.05), intensity=(1.0, 1.0, 1.0)),
                               dict(kind=LIGHT_POINT, position=(-0.68, 2.2, -0.2), intensity=(6.0, 4.0, 2.0))])
    cam = Camera(to_world=look_at((0, 0, 0), (0, 1, 0)), frame=(-0.25, -0.25, 0.25, 0.25), width=size, height=size)
    scene = Scene(geometry=geometry(parts), materials=mats, lights=lights, camera=cam)
    scene.materials.medium = np.full(1, -1, np.int32)
    scene.materials.null_surface = np.zeros(1, bool)
    scene.media = Media.from_rows([dict(sigma_a=(0.2, 0.4, 0.1), sigma_s=(0.8, 0.5, 1.2), g=0.4)])
    scene.world_medium = 0
    return scene


def single_scattering(scene, o, d, t_end, nodes=96):
    """The radiance single scattering sends along rays (o, d) ending at t_end: for each lamp
    j, the integral over t of sigma_s Tr(t) p(d . w_j) I_j Tr(d_j) / d_j^2, by Gauss-Legendre
    in the equiangular angle (t = Delta + D tan theta: the 1/d_j^2 peak becomes smooth)."""
    medium = scene.media
    sigma_s, sigma_t = medium.sigma_s[0], medium.sigma_a[0] + medium.sigma_s[0]
    g = float(medium.g[0])
    x, w = np.polynomial.legendre.leggauss(nodes)
    out = np.zeros((len(o), 3))
    for c, intensity in zip(scene.lights.position, scene.lights.intensity):
        delta = np.einsum("ij,ij->i", c - o, d)
        dist = np.linalg.norm(c - o - delta[:, None] * d, axis=1)
        ta, tb = np.arctan2(-delta, dist), np.arctan2(t_end - delta, dist)
        theta = 0.5 * (ta + tb)[:, None] + 0.5 * (tb - ta)[:, None] * x
        t = delta[:, None] + dist[:, None] * np.tan(theta)
        to_lamp = c - (o[:, None, :] + t[..., None] * d[:, None, :])
        d_lamp = np.linalg.norm(to_lamp, axis=2)
        mu = np.einsum("nkj,nj->nk", to_lamp, d) / d_lamp
        phase = (1 - g * g) / (4 * np.pi * (1 + g * g - 2 * g * mu) ** 1.5)
        # dt / d_lamp^2 = dtheta / D
        f = phase[..., None] * np.exp(-sigma_t * (t + d_lamp)[..., None]) * (sigma_s * intensity)
        out += np.einsum("nkc,k->nc", f, w) * (0.5 * (tb - ta) / dist)[:, None]
    return out


def test_single_scattering_from_lamps_in_fog_matches_the_integral():
    """Equiangular and distance sampling together (core.media_kernels) against quadrature,
    with two lamps of different power the camera's rays pass close by (max_depth 0: one
    scattering).  The expectation of each pixel is the mean of the integral over the
    camera's own rays for it."""
    from kaustika.core.camera import CameraRays
    scene = lamps_in_fog()
    img, stats = run(scene, passes=32, samples_per_pass=32, max_depth=0, seed=9)
    got = img[..., :3].reshape(-1, 3)
    cam = CameraRays(scene.camera, scene.camera.filter_width)
    rng = np.random.default_rng(4)
    npix, rays = got.shape[0], 256
    pixels = np.repeat(np.arange(npix), rays)
    o, d, tmax = cam.primary(pixels, rng.random((len(pixels), cam.sample_dimensions)))
    t_backdrop = (3.0 - o[:, 1]) / d[:, 1]          # every ray ends on the backdrop's plane y = 3
    assert np.all((t_backdrop > 0) & (t_backdrop < tmax))
    expect = single_scattering(scene, o, d, t_backdrop).reshape(npix, rays, 3)
    expect_mean = expect.mean(axis=1)
    # Pixels are independent: the residuals' spread is the render's noise per pixel (plus the
    # expectation's own, from 256 rays per pixel).
    residual = got - expect_mean
    se = residual.std(axis=0) / np.sqrt(npix)
    print("render", got.mean(axis=0), "integral", expect_mean.mean(axis=0), "s.e.", se)
    assert np.all(np.abs(residual.mean(axis=0)) < 4 * se), (got.mean(axis=0), expect_mean.mean(axis=0), se)
    # Precise enough to see a bias of a few per cent (the pixels the lamps project into are the
    # noisiest: L ~ 1/D of a ray passing a lamp at distance D).  The standard error itself is
    # heavy-tailed: over seeds 9-12 it read 0.40-0.45 % of the mean with one order of the
    # walk's random numbers, 0.47-0.57 % with another (the camera's from core.qmc); the
    # per-pixel variance over 4 x 4 seeds spread 1.30-2.09e-4 either way.
    assert np.all(se < 0.006 * expect_mean.mean(axis=0)), se
    assert np.all(np.isfinite(got)) and not stats.warnings, stats.warnings


def cube_of_fog(surface, camera_inside=False, lamp_inside=False, null=False):
    """A cube (material 1: ``surface``) holding a scattering medium on a grey floor, a point
    lamp above it (or inside), the camera outside looking at it (or inside)."""
    parts = [(quad((-4, -4, 0), (8, 0, 0), (0, 8, 0)), 0), (box((-0.5, -0.5, 0.01), (0.5, 0.5, 1.01)), 1)]
    mats = Materials.from_rows([dict(name="floor"), dict(name="cube", **surface)])
    lamp = (0.0, 0.0, 0.6) if lamp_inside else (1.0, -1.0, 3.0)
    lights = Lights.from_rows([dict(kind=LIGHT_POINT, position=lamp, intensity=(20.0,) * 3)])
    eye = (0.1, 0.1, 0.5) if camera_inside else (0.0, -4.0, 1.5)
    cam = Camera(to_world=look_at(eye, (0, 0, 0.5) if not camera_inside else (0.1, 1.0, 0.5)), width=8, height=8)
    scene = Scene(geometry=geometry(parts), materials=mats, lights=lights, camera=cam)
    return with_medium(scene, 1, dict(sigma_s=(2.0,) * 3, sigma_a=(0.5,) * 3), null=null)


def unreachable_warnings(stats):
    return [w for w in stats.warnings if "unreachable" in w]


def test_a_medium_inside_an_opaque_surface_is_reported_unreachable():
    for surface in (dict(base_color=(0.7, 0.7, 0.7)), dict(metallic=0.5), dict(metallic=1.0, transmission=1.0)):
        _, stats = run(cube_of_fog(surface), passes=1)
        [msg] = unreachable_warnings(stats)
        assert "'cube'" in msg and "no light in" in msg, msg
    # Light gets in, or the camera or a lamp is inside: nothing to report.
    for surface, how in ((dict(transmission=1.0, ior=1.33, roughness=0.0), {}), (dict(transmission=1.0, ior=1.0), {}),
                         (dict(translucent=0.5), {}), (dict(), dict(null=True)),
                         (dict(), dict(camera_inside=True)), (dict(), dict(lamp_inside=True))):
        _, stats = run(cube_of_fog(surface, **how), passes=1)
        assert not unreachable_warnings(stats), (surface, how, stats.warnings)
