"""Rendering and checking helpers of the stability suite.

``ALGORITHMS`` is read from core.settings, so a new integrator is tested as soon as it is
listed there.  Settings an algorithm does not know are simply not passed (the table is the
single source of settings).  Photon-based algorithms get small photon counts: the suite
tests stability and agreement within the estimator's noise, not convergence.
"""
from __future__ import annotations

import os

import numpy as np

from kaustika.core.render import RenderStats, render
from kaustika.core.settings import ALGORITHMS, SETTINGS_BY_NAME, RenderSettings

ALGORITHM_NAMES = [a[0] for a in ALGORITHMS if a[0] != "auto"]
# KAUSTIKA_ALGORITHMS=pt,pm restricts the suite (e.g. while an integrator is being written).
if os.environ.get("KAUSTIKA_ALGORITHMS"):
    ALGORITHM_NAMES = [a for a in ALGORITHM_NAMES if a in os.environ["KAUSTIKA_ALGORITHMS"].split(",")]

# Per-algorithm defaults of the suite (only names the settings table knows are used).
PHOTON_DEFAULTS = dict(passes=4, global_photons=8_000, caustic_photons=8_000, photons_per_estimate=16,
                       final_gather_rays=4, photons_per_pass=8_000)
DEFAULTS = {"pt": dict(passes=4)}
# Light tracing and merging see light only through light subpaths: give them enough of
# those (and bpm a merge radius) that a 4 x 4 image is more than a handful of samples.
BIDIRECTIONAL = dict(passes=4, light_paths=4096)
DEFAULTS.update({"lt": BIDIRECTIONAL, "bpt": BIDIRECTIONAL, "vcm": BIDIRECTIONAL,
                 "bpm": dict(BIDIRECTIONAL, radius_factor=0.05)})

# How each algorithm counts depth, so a furnace with D camera bounces sums the same
# sum_{k=0}^{D+1} a^k.  pm: camera path ends at the first diffuse hit (emission + direct
# + final gather of a map whose photons made up to photon_max_depth bounces), so it sums
# photon_max_depth + 3 terms: photon_max_depth = D - 1.  Others (ppm, sppm, bpt, vcm):
# photon_max_depth = D until their authors say otherwise.  ppm / sppm / pppm: measured
# on the white furnace with D = 6 (9.15 +- 0.12 = 9 terms) they count like pm.
PHOTON_DEPTH_OFFSET = {"pm": -1, "ppm": -1, "sppm": -1, "pppm": -1}

# Relative bias a consistent-but-biased estimator may show at the suite's small photon
# counts (kernel blur at edges, k-NN boundary effects); 0 for unbiased ones.
REL_BIAS = {"pt": 0.0, "bpt": 0.0}
DEFAULT_REL_BIAS = 0.05


def is_photon_algorithm(alg: str) -> bool:
    return alg != "pt"


def settings_for(alg: str, overrides: dict | None = None, seed: int = 7) -> RenderSettings:
    values = dict(algorithm=alg, seed=seed, time_limit=0.0)
    values.update(DEFAULTS.get(alg, PHOTON_DEFAULTS if is_photon_algorithm(alg) else {}))
    values.update(overrides or {})
    if "max_depth" in values and "photon_max_depth" not in (overrides or {}):
        values["photon_max_depth"] = max(0, int(values["max_depth"]) + PHOTON_DEPTH_OFFSET.get(alg, 0))
    return RenderSettings().replace(**{k: v for k, v in values.items() if k in SETTINGS_BY_NAME})


def render_passes(scene, settings: RenderSettings):
    """Render; returns (final image (H,W,3) float64, per-pass images (P,H,W,3), stats).

    Each pass of every algorithm is an independent estimate (the film averages them), so
    the spread of the per-pass images gives the estimator's own variance."""
    cumulative = []

    def on_pass(image, progress):
        cumulative.append(np.asarray(image[..., :3], np.float64).copy())

    img, stats = render(scene, settings, on_pass=on_pass, stats=RenderStats())
    passes = []
    for i, c in enumerate(cumulative):
        prev = cumulative[i - 1] * i if i else 0.0
        passes.append(c * (i + 1) - prev)
    return np.asarray(img[..., :3], np.float64), np.asarray(passes), stats


def standard_error(passes: np.ndarray) -> np.ndarray:
    """Per-pixel standard error of the mean over passes.  With a handful of passes one
    pixel's sample deviation is itself noisy (chi-square with P - 1 dof: 10x too small
    about 1% of the time), so it is floored by the deviation pooled over the image."""
    p = len(passes)
    if p < 2:
        return np.full(passes.shape[1:], np.inf)
    se = passes.std(axis=0, ddof=1) / np.sqrt(p)
    return np.maximum(se, np.sqrt(np.mean(se ** 2)))


def assert_sane(img, stats, label=""):
    """No NaN / Inf, no negative radiance, nothing dropped by the film."""
    bad = ~np.isfinite(img)
    assert not bad.any(), f"{label}: {int(bad.sum())} non-finite pixel values"
    assert img.min() >= 0.0, f"{label}: negative radiance {img.min()}"
    assert stats.dropped_samples == 0, f"{label}: the film dropped {stats.dropped_samples} samples ({stats.warnings})"


def assert_agrees(img, passes, exact, alg, label="", z=5.0, floor=1e-6):
    """Pixels (and the image mean) agree with ``exact`` within z standard errors plus the
    algorithm's bias allowance.  ``exact`` is a scalar or an (H, W) array, NaN = skip."""
    exact = np.broadcast_to(np.asarray(exact, np.float64), img.shape[:2])
    mask = np.isfinite(exact)
    if not mask.any():
        return
    se = standard_error(passes)
    bias = REL_BIAS.get(alg, DEFAULT_REL_BIAS)
    ref = exact[mask][:, None]
    got = img[mask]
    # The image mean: its error is much smaller than a pixel's; pixels are independent for
    # unbiased per-pixel estimators, correlated through a shared photon map otherwise, so
    # the mean's standard error is taken conservatively as the mean pixel error.
    se_mean = se[mask].mean() if is_photon_algorithm(alg) else np.sqrt((se[mask] ** 2).sum()) / se[mask].size
    diff = got.mean() - ref.mean()
    tol = z * se_mean + bias * abs(ref.mean()) + floor * max(1.0, abs(ref.mean()))
    assert abs(diff) <= tol, f"{label}: mean {got.mean():.6g} vs exact {ref.mean():.6g} (tol {tol:.3g})"
    if not is_photon_algorithm(alg):
        # Unbiased: every pixel within z standard errors (z = 5 keeps the false-alarm rate
        # ~1e-6 per pixel); zero-variance pixels must be exact to rounding.
        tol_px = z * se[mask] + floor * np.maximum(1.0, np.abs(ref))
        worst = np.argmax(np.abs(got - ref) - tol_px)
        assert np.all(np.abs(got - ref) <= tol_px), \
            f"{label}: pixel {np.abs(got - ref).ravel()[worst]:.3g} off (tol {tol_px.ravel()[worst]:.3g})"


def assert_bounded(img, passes, bound, label="", z=5.0, rel=1e-6):
    """No pixel above the energy bound by more than z of its own standard errors (a pixel
    is a Monte Carlo mean: only its expectation is bounded)."""
    if bound is None:
        return
    se = standard_error(passes)
    se = np.where(np.isfinite(se), se, 0.0)
    excess = img - (bound * (1 + rel) + 1e-12 + z * se)
    i = np.unravel_index(np.argmax(excess), excess.shape)
    assert excess[i] <= 0.0, f"{label}: pixel {img[i]:.6g} above the energy bound {bound:.6g} (se {se[i]:.3g})"
