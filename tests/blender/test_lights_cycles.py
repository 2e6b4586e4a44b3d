"""Each lamp type over a diffuse plane: Kaustika `pt` vs Cycles vs the analytic image.

Kaustika and Cycles render the same .blend; the analytic image (tests/analytic.py, from
scenes/params.py) is the exact filtered pixel value.  Criteria, per light type:
* image mean within 2 % of Cycles and of the analytic value, and statistically consistent
  (|z| <= 4 on the difference of means; against the analytic image a 0.2 % floor allows
  for its quadrature);
* per pixel: relMSE against the analytic image at most 3x what the render's own noise
  (from two seeds) predicts, plus 1e-4 (1 % RMS) for quadrature and float32.
"""
import numpy as np
import pytest

import analytic as A
import stats as S

LIGHTS = ["light_point", "light_spot", "light_sun", "light_area"]
PASSES = 32
SEEDS = (21, 22)
REF_SPP = 256


@pytest.fixture(scope="module", params=LIGHTS)
def light_case(request, kaustika_render, cycles_reference):
    scene = request.param
    xs = [kaustika_render(scene, seed=s, passes=PASSES)[0] for s in SEEDS]
    ref = cycles_reference(scene, REF_SPP, 0)
    exact = A.expected_image(scene, ss=8)
    return scene, xs, ref, exact


def test_mean_matches_cycles(light_case):
    scene, xs, ref, _ = light_case
    t = S.mean_test(np.mean(xs, axis=0), ref)
    assert t.ok(rel_tol=0.02, z_max=4.0, rel_floor=0.002), f"{scene}: {t}"


def test_mean_matches_analytic(light_case):
    scene, xs, _, exact = light_case
    t = S.mean_test(np.mean(xs, axis=0), np.repeat(exact[..., None], 3, axis=-1), r_exact=True)
    assert t.ok(rel_tol=0.02, z_max=4.0, rel_floor=0.002), f"{scene}: {t}"


def test_pixels_match_analytic(light_case):
    scene, xs, _, exact = light_case
    x = np.mean(xs, axis=0)
    exact3 = np.repeat(exact[..., None], 3, axis=-1)
    observed = S.relmse(x, exact3)
    noise = float(np.mean(S.pair_variance(xs[0], xs[1]) / 2 / (exact3 ** 2 + S.EPS)))
    assert observed <= 3 * noise + 1e-4, f"{scene}: relMSE {observed:.3g} vs noise {noise:.3g}"


def test_cycles_recipe_matches_analytic(light_case):
    """The reference pipeline itself agrees with the closed form (guards the recipe)."""
    scene, _, ref, exact = light_case
    t = S.mean_test(ref, np.repeat(exact[..., None], 3, axis=-1), r_exact=True)
    assert abs(t.relative) < 0.01, f"{scene}: {t}"


def test_image_border_pixel_filter_matches_cycles(kaustika_render, cycles_reference):
    """The pixel filter at the image border: on mirror_caustic the lit floor fills the
    frame exactly, so the outer pixels' filter reaches past the floor into black.  `pt`
    cannot sample the mirror caustic (point light), so Kaustika and Cycles both render the
    direct light only, and the border ring must agree with Cycles and the analytic image
    (Cycles' Blackman-Harris of width w spans 2 w pixels)."""
    xs = [kaustika_render("mirror_caustic", seed=s, passes=PASSES)[0] for s in SEEDS]
    ref = cycles_reference("mirror_caustic", REF_SPP, 0)
    exact, _ = A.mirror_caustic_image(ss=8, include_mirror=False)
    ring = np.ones(exact.shape, bool)
    ring[2:-2, 2:-2] = False
    x = np.mean(xs, axis=0)
    t = S.mean_test(x, ref, mask=ring)
    assert t.ok(rel_tol=0.02, z_max=4.0), f"border vs Cycles: {t}"
    t = S.mean_test(x, np.repeat(exact[..., None], 3, axis=-1), mask=ring, r_exact=True)
    assert t.ok(rel_tol=0.02, z_max=4.0, rel_floor=0.002), f"border vs analytic: {t}"
