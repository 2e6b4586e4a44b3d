"""Image error metrics of SPEC.md "How we measure" (numpy only, no bpy).

Images are float arrays (H, W[, C]) of linear radiance; an alpha channel (4th) is dropped;
metrics average over pixels and channels.  Used by ``kaustika report`` (engine/report.py);
``tests/stats.py`` keeps its own copy on purpose, so a test never checks the report's
metric against itself -- ``tests/blender/test_report.py`` compares the two.
"""
from __future__ import annotations

import math

import numpy as np

EPS = 0.01  # relMSE's epsilon: mean((x - r)^2 / (r^2 + EPS))


def rgb(img) -> np.ndarray:
    a = np.asarray(img, np.float64)
    if a.ndim == 3 and a.shape[-1] == 4:
        a = a[..., :3]
    return a


def _check(x: np.ndarray, r: np.ndarray) -> None:
    if x.shape != r.shape:
        raise ValueError(f"image shapes differ: {x.shape} vs reference {r.shape}")


def relmse_map(x, r, eps: float = EPS) -> np.ndarray:
    """Per-pixel relative squared error (x - r)^2 / (r^2 + eps), averaged over channels."""
    x, r = rgb(x), rgb(r)
    _check(x, r)
    e = (x - r) ** 2 / (r * r + eps)
    return e.mean(axis=-1) if e.ndim == 3 else e


def relmse(x, r, eps: float = EPS) -> float:
    """mean((x - r)^2 / (r^2 + eps)) over pixels and channels."""
    x, r = rgb(x), rgb(r)
    _check(x, r)
    return float(np.mean((x - r) ** 2 / (r * r + eps)))


def rmse(x, r) -> float:
    x, r = rgb(x), rgb(r)
    _check(x, r)
    return float(np.sqrt(np.mean((x - r) ** 2)))


def mean_difference(x, r) -> float:
    """mean(x) - mean(r) over pixels and channels."""
    x, r = rgb(x), rgb(r)
    _check(x, r)
    return float(x.mean() - r.mean())


def split_finite(img) -> tuple[np.ndarray, int]:
    """The image with non-finite values set to 0, and how many there were.  The report calls
    this once where an image enters it and reports the count; every metric below then gets
    finite input (nothing downstream masks anything)."""
    a = np.asarray(img, np.float32)
    bad = ~np.isfinite(a)
    count = int(bad.sum())
    return (np.where(bad, 0.0, a).astype(np.float32) if count else a), count


def flip_available() -> bool:
    try:
        import flip_evaluator  # noqa: F401
    except Exception:
        return False
    return True


def flip(x, r) -> float | None:
    """Mean HDR-FLIP error (NVIDIA's ``flip-evaluator``) of linear RGB images, or None when
    the package is missing.  Inputs are finite (see split_finite); negative values are
    clipped to 0, as FLIP's HDR mode requires non-negative input."""
    try:
        import flip_evaluator
    except Exception:
        return None
    x, r = rgb(x), rgb(r)
    _check(x, r)
    clean = lambda a: np.ascontiguousarray(np.maximum(a, 0.0), np.float32)
    _, mean, _ = flip_evaluator.evaluate(clean(r), clean(x), "HDR", applyMagma=False)
    return float(mean)


def loglog_slope(seconds, errors) -> float | None:
    """Least-squares slope of log(error) against log(seconds) (None for < 2 usable points).
    Unbiased methods fall with slope -1, progressive photon mapping at best -2/3."""
    pts = [(math.log(t), math.log(e)) for t, e in zip(seconds, errors)
           if t is not None and e is not None and t > 0 and e > 0
           and math.isfinite(t) and math.isfinite(e)]
    if len(pts) < 2 or len({p[0] for p in pts}) < 2:
        return None
    a = np.asarray(pts)
    return float(np.polyfit(a[:, 0], a[:, 1], 1)[0])


def efficiency(relmse_value: float, seconds: float) -> float | None:
    """1 / (relMSE * seconds) (SPEC.md); None when undefined."""
    if not relmse_value or not seconds or relmse_value <= 0 or seconds <= 0:
        return None
    return 1.0 / (relmse_value * seconds)


def to_display(img, exposure: float = 0.0) -> np.ndarray:
    """Linear RGB (finite, see split_finite) -> 8-bit-ready sRGB in [0, 1] (clipped; the
    Standard view transform)."""
    a = np.clip(rgb(img) * (2.0 ** exposure), 0.0, 1.0)
    return np.where(a <= 0.0031308, 12.92 * a, 1.055 * np.power(a, 1 / 2.4) - 0.055)
