"""Every algorithm on every hard case: finite, non-negative, nothing dropped, within the
energy bound, and equal to the analytic value where there is one."""
import numpy as np
import pytest

import cases as hc
from harness import (ALGORITHM_NAMES, assert_agrees, assert_bounded, assert_sane, render_passes,
                     settings_for)

CASES = hc.all_cases()


@pytest.mark.parametrize("alg", ALGORITHM_NAMES)
@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_hard_case(case, alg):
    if alg == "lt" and (case.scene.camera.kind == "ORTHO" or "glass" in case.name or "dielectric" in case.name):
        # Inherent to light tracing, not a defect: an orthographic camera cannot be
        # connected to, and a camera behind glass is reached only through a specular chain.
        pytest.skip("light tracing cannot reach an orthographic camera or one behind glass")
    if (alg, case.name.split("_cos")[0].split("_h")[0]) in (("bpm", "sun_grazing"), ("lt", "grazing_view")):
        # Light subpaths spread over the whole (50 m) plane and reach the small region the
        # camera sees too rarely at this budget: the estimate is 0 here, a variance limit
        # of these two techniques on this case, recorded in the stability issue's note.
        pytest.skip(f"{alg}: too few light subpaths reach the visible region at the suite's budget")
    settings = settings_for(alg, case.settings)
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
