"""Every algorithm on every hard case: finite, non-negative, nothing dropped, within the
energy bound, and equal to the analytic value where there is one."""
import numpy as np
import pytest

import cases as hc
from kaustika.core.settings import SettingsError
from harness import (ALGORITHM_NAMES, DEFAULT_REL_BIAS, assert_agrees, assert_bounded, assert_sane,
                     render_passes, settings_for)

CASES = hc.all_cases()


# Light-subpath budgets for cases whose light reaches the visible region rarely: the sun's
# photons start on a disc covering the scene's bounding sphere (radius ~70 m) and a plane
# lit at cos 0.01 intercepts 0.64 % of them -- 26 light vertices per pass at the suite's
# 4096 paths, ~0.2 of them within bpm's merge radius of the 2 m square the camera sees.  At
# 2^18 paths (1.2 s for the 4 passes) ~11 merge per pass and the estimate agrees within its
# own variance (6 seeds: within 1.3 of its standard errors).
LIGHT_BUDGET = {("bpm", "sun_grazing_cos0.01"): dict(light_paths=1 << 18)}
# What no affordable budget reaches (a variance limit of the technique on the case, not a
# defect: the expected value is right, the probability of a sample is ~0).
OUT_OF_REACH = {
    ("bpm", "sun_grazing_cos0.0001"): "bpm: at cos 1e-4 the plane intercepts 6.4e-5 of the sun's light subpaths and "
                                     "~1 per pass lands within merge radius of the visible square at 2^20 paths; "
                                     "an estimate like cos 0.01's needs ~2.6e7 paths per pass (~2 min)",
    ("lt", "grazing_view_h0.001"): "lt: the asserted pixels see ~1e-4 m^2 of ground within 3 cm of the camera "
                                   "(1 mm above a 4e6 m^2 plane); a light subpath ends there with probability ~2e-11",
}


@pytest.mark.parametrize("alg", ALGORITHM_NAMES)
@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_hard_case(case, alg):
    if alg == "lt" and case.scene.camera.kind == "ORTHO":
        # Inherent to light tracing: an orthographic camera has a delta aperture, a light
        # vertex connects to it with probability 0.  Refused with the reason, not rendered black.
        with pytest.raises(SettingsError, match="orthographic camera"):
            render_passes(case.scene, settings_for(alg, case.settings))
        return
    if alg == "lt" and ("glass" in case.name or "dielectric" in case.name):
        pytest.skip("lt: the camera sees the emitters through glass (paths L S+ E): a connection to the "
                    "camera cannot cross a specular surface and lt's camera rays only take emitters seen directly")
    if (alg, case.name) in OUT_OF_REACH:
        pytest.skip(OUT_OF_REACH[(alg, case.name)])
    settings = settings_for(alg, dict(case.settings, **LIGHT_BUDGET.get((alg, case.name), {})))
    img, passes, stats = render_passes(case.scene, settings)
    label = f"{alg}/{case.name}"
    assert_sane(img, stats, label)
    assert_bounded(img, passes, case.bound, label)
    if case.exact is not None:
        assert_agrees(img, passes, case.exact, alg, label)
    if case.lossless:
        # Every sample is exactly 1 or 0 (cut at max_depth / trapped): no pixel above 1,
        # and a pixel meant to be 1 loses at most a few percent to the depth cut.
        exact = np.broadcast_to(np.asarray(case.exact, float), img.shape[:2])
        full = exact == 1.0
        assert img[full].min() >= 0.9, f"{label}: a glass-furnace pixel reads {img[full].min():.4f}"
        if alg == "pt":
            # Each camera sample is 0 or 1: the pixel mean is a multiple of 1/samples.
            n = settings.passes * settings.samples_per_pass
            assert np.allclose(img * n, np.round(img * n), atol=1e-4), f"{label}: a sample was neither 0 nor 1"


# Measured spread between scales with the same seed (float32 Embree hits and photon
# positions round differently at each scale): pt ~3e-7 relative per pixel; photon
# methods move a rare photon across a search radius: per-pixel 1e-2, image mean 1e-3.
SCALE_TOL = {"pt": (1e-5, 1e-6)}
SCALE_TOL_DEFAULT = (5e-2, 2e-3)


@pytest.mark.parametrize("alg", ALGORITHM_NAMES)
def test_scale_invariance(alg):
    """The same Cornell box at scales 1e-3, 1, 1e3, 1e4 (scale-free light radiance) renders
    the same image with the same seed: ray offsets, clip distances and automatic photon
    radii must all scale with the scene."""
    images, se_mean = {}, {}
    for scale in hc.SCALES:
        case = hc.cornell(scale)
        img, passes, stats = render_passes(case.scene, settings_for(alg, dict(passes=4)))
        assert_sane(img, stats, f"{alg}/scale {scale:g}")
        assert_bounded(img, passes, case.bound, f"{alg}/scale {scale:g}")
        images[scale] = img
        means = passes.mean(axis=(1, 2, 3))
        se_mean[scale] = means.std(ddof=1) / np.sqrt(len(means)) / means.mean()
    ref = images[1.0]
    px_tol, mean_tol = SCALE_TOL.get(alg, SCALE_TOL_DEFAULT)
    for scale, img in images.items():
        rel = np.abs(img - ref) / np.maximum(ref, 1e-3 * ref.max())
        assert np.median(rel) <= px_tol, f"{alg}: scale {scale:g} differs per pixel by {np.median(rel):.3g} (median)"
        dm = abs(img.mean() / ref.mean() - 1)
        # A photon path that rounds differently diverges (the rest of its batch draws other
        # numbers): beyond rounding, the images may differ by their own noise.
        noise = 0.0 if alg == "pt" else 5 * np.hypot(se_mean[scale], se_mean[1.0])
        assert dm <= max(mean_tol, noise), f"{alg}: scale {scale:g} image mean differs by {dm:.3g}"


@pytest.mark.slow
def test_photons_1e7():
    """1e7 photons in one pass of pm: finite, non-negative, nothing dropped, and the furnace
    value.  One pass gives no spread over passes, but the exact value is the same in every
    pixel and the pixels' camera samples are independent, so the pixels are the replicates
    (the shared photon map correlates them a little; the photon methods' bias allowance,
    harness.DEFAULT_REL_BIAS, dominates the tolerance anyway)."""
    case = hc.photons_1e7()
    settings = settings_for("pm", case.settings)
    img, _, stats = render_passes(case.scene, settings)
    assert_sane(img, stats, "pm/photons_1e7")
    assert stats.counters["photons_emitted_global"] == 10 ** 7
    assert stats.counters["photons_stored_global"] > 10 ** 6
    px = img.mean(axis=-1).ravel()
    se = px.std(ddof=1) / np.sqrt(px.size)
    tol = 5 * se + DEFAULT_REL_BIAS * case.exact
    assert abs(px.mean() - case.exact) <= tol, f"pm/photons_1e7: mean {px.mean():.5f} vs exact {case.exact} (tol {tol:.3g})"
    assert px.max() <= case.bound + 5 * px.std(ddof=1), f"pm/photons_1e7: pixel {px.max():.4f} above the bound"
