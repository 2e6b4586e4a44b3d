"""Blender's per-light ray visibility (visible_diffuse / glossy / transmission) on photon
paths (core.photons): a photon keeps its lamp's hidden bits up to its first hit; stored
there, the estimate drops the hidden lobes; scattered on, the lobe it left by decides.
pm and sppm then agree with pt (which honours the toggles on its own paths, see
test_light_visibility.py) in small closed rooms where photons carry most of the light:

  mirror room: an area lamp under the ceiling, the right wall a perfect mirror.  Hidden
      from diffuse rays the lamp lights the room only through the mirror (a glossy bounce);
      hidden from glossy rays, the mirror's caustic and the lamp's image are gone.
  glass room:  a smooth glass slab hangs under the lamp.  Hidden from transmission the lamp
      lights nothing through the slab.

The tolerance is four standard errors of the difference (from the spread of each
estimator's image mean over fixed seeds) plus 2 % of pt for the density estimates' bias.
With every ray type visible these settings measured pm / pt 0.998 and sppm / pt 1.026
(+- 0.009) in the mirror room, 1.037 (+- 0.006) and 1.014 (+- 0.016) in the glass room.  Each case also renders with the photons' bits
dropped (the behaviour before, one seed), which must miss pt by more than the tolerance plus
four of its own standard errors."""
import functools

import numpy as np
import pytest

from kaustika.core import photons as kp
from kaustika.core.bsdf import BSDF, HIDE_DIFFUSE, HIDE_GLOSSY, HIDE_TRANSMISSION, IMPORTANCE, visible_share
from kaustika.core.integrators import photon_mapping, progressive
from kaustika.core.integrators.common import RenderContext
from kaustika.core.render import RenderStats, render
from kaustika.core.scene import Camera, Lights, Materials, Scene
from kaustika.core.settings import RenderSettings

from builders import box, geometry, look_at, quad

WHITE = dict(base_color=(0.7, 0.7, 0.7), specular=0.0)
MIRROR = dict(base_color=(0.9, 0.9, 0.9), metallic=1.0, roughness=0.0)
GLASS = dict(base_color=(1.0, 1.0, 1.0), transmission=1.0, roughness=0.0, ior=1.5)
METAL = dict(base_color=(0.9, 0.9, 0.9), metallic=1.0, roughness=0.4)
LAMP = dict(kind=3, position=(0.5, 0.5, 0.97), direction=(0, 0, -1), axis_u=(0.3, 0, 0), axis_v=(0, 0.3, 0),
            intensity=(1.0,) * 3, name="Lamp")
SEEDS = (0, 1, 2)
PT_SEEDS = (10, 11, 12, 13)
SETTINGS = {
    "pt": dict(passes=8, samples_per_pass=32),
    # Visibility culling off: its camera probe at 10 x 10 pixels misses surfaces between
    # the probe's pixels in the first pass (-7 % in the mirror room hidden from diffuse).
    "pm": dict(passes=1, global_photons=20_000, caustic_photons=40_000, visibility_culling=False),
    "sppm": dict(passes=8, photons_per_pass=20_000),
}
# pm reading the photon map itself at the gather rays' hits (no precomputed radiance, no
# irradiance cache): the direct photons' bits in PhotonMap.radiance.
SETTINGS["pm-raw"] = dict(SETTINGS["pm"], precompute_radiance=False, irradiance_cache=False)
BIAS = 0.02


def room(kind, lamp, size=10):
    """A closed unit room seen from near its front wall; ``kind`` "mirror" (right wall a
    perfect mirror), "metal" (right wall rough metal: photons are stored on it at their
    first hit) or "glass" (a smooth glass slab under the lamp)."""
    parts = [
        (quad((0, 0, 0), (1, 0, 0), (0, 1, 0)), 0),                        # floor
        (quad((0, 0, 1), (0, 1, 0), (1, 0, 0)), 0),                        # ceiling
        (quad((0, 1, 0), (1, 0, 0), (0, 0, 1)), 0),                        # back
        (quad((0, 0, 0), (0, 0, 1), (0, 1, 0)), 0),                        # left
        (quad((1, 0, 0), (0, 1, 0), (0, 0, 1)), 0 if kind == "glass" else 1),   # right
        (quad((0, 0, 0), (0, 0, 1), (1, 0, 0))[::-1], 0),                  # front
    ]
    if kind == "glass":
        parts.append((box((0.25, 0.25, 0.45), (0.75, 0.75, 0.55)), 1))
    cam = Camera(to_world=look_at((0.5, 0.03, 0.5), (0.5, 1.0, 0.4)), frame=(-0.5, -0.5, 0.5, 0.5),
                 width=size, height=size, clip_start=1e-3)
    return Scene(geometry=geometry(parts), materials=Materials.from_rows([WHITE, dict(mirror=MIRROR, metal=METAL, glass=GLASS)[kind]]),
                 lights=Lights.from_rows([lamp]), camera=cam)


def lamp(toggle):
    return dict(LAMP) if toggle is None else dict(LAMP, **{toggle: False})


def image_mean(scene, algorithm, seed):
    settings = RenderSettings().replace(algorithm=algorithm.split("-")[0], seed=seed, **SETTINGS[algorithm])
    img, stats = render(scene, settings)
    assert np.all(np.isfinite(img))
    return float(img[..., :3].mean()), stats


def mean_and_error(scene, algorithm, seeds):
    """Image mean over the seeds and its standard error (the seeds are independent renders)."""
    m = np.array([image_mean(scene, algorithm, s)[0] for s in seeds])
    print(f"    {algorithm} per seed: {np.round(m, 5)}")
    return m.mean(), m.std(ddof=1) / np.sqrt(len(m))


@functools.lru_cache(maxsize=None)
def pt_reference(kind, toggle, seeds=PT_SEEDS):
    return mean_and_error(room(kind, lamp(toggle)), "pt", seeds)


def emit_ignoring_visibility(*args, with_hidden=False, **kw):
    """core.photons.emit as the photon mappers called it before: no hidden bits."""
    out = kp.emit(*args, **kw)
    return out + (None,) if with_hidden else out


CASES = [("mirror", "visible_diffuse", "pm"), ("mirror", "visible_diffuse", "sppm"),
         ("mirror", "visible_diffuse", "pm-raw"),
         ("mirror", "visible_glossy", "pm"), ("mirror", "visible_glossy", "sppm"),
         ("metal", "visible_glossy", "pm-raw"),
         ("glass", "visible_transmission", "pm"), ("glass", "visible_transmission", "sppm")]


@pytest.mark.parametrize("kind, toggle, algorithm", CASES, ids=["-".join(c) for c in CASES])
def test_photon_mappers_agree_with_path_tracer(kind, toggle, algorithm, monkeypatch):
    scene = room(kind, lamp(toggle))
    ref, ref_err = pt_reference(kind, toggle)
    full, _ = pt_reference(kind, None, PT_SEEDS[:2])
    m, err = mean_and_error(scene, algorithm, SEEDS)
    tol = 4.0 * np.hypot(err, ref_err) + BIAS * ref
    print(f"{kind} {toggle} {algorithm}: {m:.5f} +- {err:.5f}, pt {ref:.5f} +- {ref_err:.5f} "
          f"(ratio {m / ref:.4f}), pt with the lamp fully visible {full:.5f}, tolerance {tol:.5f}")
    assert abs(m - ref) <= tol, (m, ref, tol)
    assert abs(full - ref) > 3 * tol, (full, ref, tol)          # the toggle matters in this room
    # With the photons' bits dropped (camera side alone honouring the toggle) the answer is
    # far off: the test can fail.
    monkeypatch.setattr(photon_mapping, "emit", emit_ignoring_visibility)
    monkeypatch.setattr(progressive, "emit", emit_ignoring_visibility)
    ignored, _ = image_mean(scene, algorithm, SEEDS[0])
    print(f"    photons ignoring the toggle: {ignored:.5f} (ratio {ignored / ref:.4f})")
    # (one seed: its own standard error is sqrt(3) times that of the mean over three)
    assert abs(ignored - ref) > tol + 4.0 * np.sqrt(len(SEEDS)) * err, (ignored, ref, tol)


def test_no_warning_for_the_photon_mappers():
    scene = room("mirror", dict(lamp("visible_glossy"), name="Shy"), size=4)
    for algorithm in ("pm", "ppm", "sppm", "pppm"):
        _, stats = render(scene, RenderSettings().replace(algorithm=algorithm, passes=1, global_photons=2000,
                                                          caustic_photons=2000, photons_per_pass=2000))
        assert not any("Shy" in w for w in stats.warnings), (algorithm, stats.warnings)


def test_emit_carries_the_lamp_bits_only_when_some_lamp_hides():
    rng = np.random.default_rng(1)
    ctx = RenderContext(room("mirror", LAMP), RenderStats())
    assert kp.emit(ctx.lights, 100, rng, with_hidden=True)[-1] is None
    assert len(kp.emit(ctx.lights, 100, rng)) == 3
    ctx = RenderContext(room("mirror", lamp("visible_diffuse")), RenderStats())
    hidden = kp.emit(ctx.lights, 100, rng, with_hidden=True)[-1]
    assert hidden.dtype == np.uint8 and np.all(hidden == HIDE_DIFFUSE)


# A Lambertian base under a rough specular layer, and the same without its diffuse part.
LAYERED = dict(base_color=(0.6, 0.6, 0.6), specular=1.0, roughness=0.5, ior=1.5)
GLOSSY_ONLY = dict(LAYERED, base_color=(0.0, 0.0, 0.0))


def plane_photons(n, hidden, seed=3):
    rng = np.random.default_rng(seed)
    pos = np.zeros((n, 3), np.float32)
    pos[:, :2] = rng.uniform(-1, 1, (n, 2))
    w = rng.normal(size=(n, 3))
    w[:, 2] = np.abs(w[:, 2]) + 0.2
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    up = np.tile(np.float32([0, 0, 1]), (n, 1))
    return kp.PhotonBatch(pos, w.astype(np.float32), np.full((n, 3), 1e-3, np.float32), up,
                          np.zeros(n, np.int32), None, hidden)


def test_stored_direct_photons_light_only_the_visible_lobes():
    """The k-NN estimate over photons from a lamp hidden from diffuse rays reads as the
    glossy-only material's over the same photons; photons without bits are unaffected."""
    n = 4000
    x = np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.0]])
    z = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    wo = np.tile([0.3, 0.0, 0.95], (len(x), 1))
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)

    def estimate(material, hidden):
        bsdf = BSDF(Materials.from_rows([material]), np.zeros(len(x), np.int64), wo, z, z)
        return kp.PhotonMap(plane_photons(n, hidden)).radiance(bsdf, x, 100, 0.5, min_photons=4)

    full = estimate(LAYERED, None)
    glossy_only = estimate(GLOSSY_ONLY, None)
    assert np.all(glossy_only > 0.02 * full) and np.all(glossy_only < 0.5 * full)
    np.testing.assert_allclose(estimate(LAYERED, np.full(n, HIDE_DIFFUSE, np.uint8)), glossy_only, rtol=1e-6)
    np.testing.assert_allclose(estimate(LAYERED, np.zeros(n, np.uint8)), full, rtol=1e-12)
    half = np.where(np.arange(n) % 2 == 0, HIDE_DIFFUSE | HIDE_GLOSSY, 0).astype(np.uint8)
    assert np.all(estimate(LAYERED, half) < 0.7 * full)


def test_precomputed_radiance_drops_the_hidden_part():
    """Diffuse over a metal share: photons hidden from diffuse light only the metal part,
    hidden from glossy only the diffuse part; the two add up to the full value."""
    mats = Materials.from_rows([dict(base_color=(0.8, 0.6, 0.4), metallic=0.4, roughness=0.5, specular=0.0)])
    n = 4000

    def values(bits):
        batch = plane_photons(n, None if bits is None else np.full(n, bits, np.uint8))
        pmap = kp.PhotonMap(batch)
        return kp.PrecomputedRadiance(pmap, batch, mats, k=50, r_max=0.5).radiance.astype(np.float64)

    full = values(None)
    diffuse, metal = kp.PrecomputedRadiance._albedo_parts(mats, np.zeros(1, np.int64))
    no_diffuse, no_glossy = values(HIDE_DIFFUSE), values(HIDE_GLOSSY)
    np.testing.assert_allclose(no_diffuse + no_glossy, full, rtol=1e-5)
    np.testing.assert_allclose(no_diffuse, full * metal / (diffuse + metal), rtol=1e-5)
    assert np.all(values(HIDE_DIFFUSE | HIDE_GLOSSY) == 0.0)


def test_first_scatter_classifies_delta_bounces_by_side():
    """Smooth glass: a photon from a lamp hidden from transmission goes on where it
    reflects and dies where it refracts; hidden from glossy, the other way round."""
    n = 2000
    rng = np.random.default_rng(7)
    z = np.tile([0.0, 0.0, 1.0], (n, 1))
    wo = np.tile([0.6, 0.0, 0.8], (n, 1))
    bsdf = BSDF(Materials.from_rows([GLASS]), np.zeros(n, np.int64), wo, z, z)
    wi, weight, _, delta = bsdf.sample(rng.random((n, 3)), IMPORTANCE)
    assert np.all(delta)
    reflected = wi[:, 2] > 0
    assert 0 < reflected.sum() < n
    no_transmission = visible_share(bsdf, wi, delta, np.full(n, HIDE_TRANSMISSION, np.uint8))
    no_glossy = visible_share(bsdf, wi, delta, np.full(n, HIDE_GLOSSY, np.uint8))
    np.testing.assert_array_equal(no_transmission[:, 0], reflected.astype(float))
    np.testing.assert_array_equal(no_glossy[:, 0], (~reflected).astype(float))
    np.testing.assert_array_equal(visible_share(bsdf, wi, delta, np.full(n, HIDE_DIFFUSE, np.uint8)),
                                  np.ones((n, 3)))


def test_bits_without_any_hidden_type_change_nothing():
    """Photons whose bits are all 0 trace exactly as without bits, and store none."""
    ctx = RenderContext(room("glass", LAMP), RenderStats())
    o, d, flux = kp.emit(ctx.lights, 3000, np.random.default_rng(2))
    plain, _ = kp.trace_photons(ctx, o, d, flux, np.random.default_rng(3), 6)
    zeros, _ = kp.trace_photons(ctx, o, d, flux, np.random.default_rng(3), 6, hidden=np.zeros(len(o), np.uint8))
    assert plain.hidden is None and zeros.hidden is None
    for f in ("position", "incoming", "flux"):
        np.testing.assert_array_equal(getattr(plain, f), getattr(zeros, f))
