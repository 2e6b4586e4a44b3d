"""Kaustika `pt` against Cycles on the Cornell box (lamp and emissive-quad variants).

Both render the same .blend through Blender's pipeline.  Two independent Kaustika renders
(fixed seeds) and two Cycles references (cached, fixed seeds, much longer) are compared:
* the image means agree within 1 % and within 4 standard errors of their difference;
* the per-pixel relMSE is what the estimated noise of both alone predicts (no per-pixel
  bias bigger than the noise), see tests/stats.py.
"""
import numpy as np
import pytest

import stats as S

REF_SPP = 1024
REF_SEEDS = (1, 2)
PASSES = 64            # 1 sample per pixel per pass
SEEDS = (11, 12)


@pytest.fixture(scope="module", params=["cornell", "cornell_emissive"])
def renders(request, kaustika_render, cycles_reference):
    scene = request.param
    refs = [cycles_reference(scene, REF_SPP, s) for s in REF_SEEDS]
    xs, all_stats = [], []
    for seed in SEEDS:
        img, st = kaustika_render(scene, seed=seed, passes=PASSES)
        xs.append(img)
        all_stats.append(st)
    return scene, xs, refs, all_stats


def test_renders_are_finite_and_complete(renders):
    scene, xs, refs, all_stats = renders
    for img, st in zip(xs, all_stats):
        assert img.shape == refs[0].shape
        assert np.all(np.isfinite(img))
        assert st.get("passes") == PASSES
        assert not st.get("cancelled")
        assert st.get("dropped_samples", 0) == 0, st.get("warnings")


def test_mean_matches_cycles(renders):
    scene, xs, refs, _ = renders
    t = S.mean_test(np.mean(xs, axis=0), np.mean(refs, axis=0))
    assert t.ok(rel_tol=0.01, z_max=4.0), f"{scene}: {t}"


def test_channel_means_match_cycles(renders):
    """The red and green walls must bleed the same colour: each channel within 1.5 %."""
    scene, xs, refs, _ = renders
    x, r = S.rgb(np.mean(xs, axis=0)), S.rgb(np.mean(refs, axis=0))
    for c in range(3):
        t = S.mean_test(x[..., c], r[..., c])
        assert t.ok(rel_tol=0.015, z_max=4.0), f"{scene} channel {'RGB'[c]}: {t}"


def test_relmse_is_noise_alone(renders):
    scene, xs, refs, _ = renders
    t = S.relmse_noise_ratio(xs, refs)
    assert 0.7 < t.ratio < 1.3, f"{scene}: {t}"


def test_independent_seeds_differ(renders):
    """The two seeds must give different noise (else the z-tests above mean nothing)."""
    scene, xs, _, _ = renders
    assert S.rmse(xs[0], xs[1]) > 0.0
