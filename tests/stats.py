"""Image error metrics and statistical comparisons for render tests (numpy only, no bpy).

Conventions (SPEC.md, "How we measure"): images are float arrays (H, W[, C]); only RGB is
compared (an alpha channel, if present, is dropped); metrics average over pixels and
channels.

The comparisons are statistical, never timed.  They rest on one fact: every pixel of a
Monte Carlo render is an independent estimate (each camera sample lands in one pixel), so
for two renders ``x`` and ``r`` of the same scene whose per-pixel expectations agree,
``d_i = x_i - r_i`` are independent with mean 0, and
    z = sum(d_i) / sqrt(sum(d_i^2))
is approximately standard normal (the self-normalised sum; E[d_i^2] = Var(d_i) under the
hypothesis).  A per-pixel bias inflates sum(d_i^2) -- so this test is about the *mean*;
:func:`relmse_noise_ratio` covers the per-pixel agreement.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

EPS = 0.01  # relMSE's epsilon: mean((x - r)^2 / (r^2 + EPS))


def rgb(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img, np.float64)
    if a.ndim == 3 and a.shape[-1] == 4:
        a = a[..., :3]
    return a


def relmse(x: np.ndarray, r: np.ndarray, eps: float = EPS) -> float:
    x, r = rgb(x), rgb(r)
    return float(np.mean((x - r) ** 2 / (r * r + eps)))


def rmse(x: np.ndarray, r: np.ndarray) -> float:
    x, r = rgb(x), rgb(r)
    return float(np.sqrt(np.mean((x - r) ** 2)))


def mean_difference(x: np.ndarray, r: np.ndarray) -> float:
    """mean(x) - mean(r) over pixels and channels."""
    return float(rgb(x).mean() - rgb(r).mean())


def relative_mean_difference(x: np.ndarray, r: np.ndarray) -> float:
    """(mean(x) - mean(r)) / mean(r)."""
    return mean_difference(x, r) / float(rgb(r).mean())


def _flat(img, mask=None) -> np.ndarray:
    """Per-pixel channel means (H*W,), optionally restricted to ``mask`` (H, W)."""
    a = rgb(img)
    if a.ndim == 3:
        a = a.mean(axis=-1)
    if mask is not None:
        a = a[np.asarray(mask, bool)]
    return a.reshape(-1)


@dataclass
class MeanTest:
    mean_x: float           # mean over pixels of the channel-averaged image
    mean_r: float
    difference: float       # mean_x - mean_r
    relative: float         # difference / mean_r
    standard_error: float   # of the difference of means
    z: float

    def ok(self, rel_tol: float, z_max: float = 4.0, rel_floor: float = 0.0) -> bool:
        """Within ``rel_tol`` AND statistically consistent: |z| <= z_max, or the difference
        is below ``rel_floor`` (a stated systematic allowance, e.g. quadrature error)."""
        return abs(self.relative) <= rel_tol and (abs(self.z) <= z_max or abs(self.relative) <= rel_floor)

    def __str__(self) -> str:
        return (f"mean {self.mean_x:.6g} vs {self.mean_r:.6g}: diff {self.difference:+.4g} "
                f"({100 * self.relative:+.3f} %), s.e. {self.standard_error:.3g}, z = {self.z:+.2f}")


def mean_test(x: np.ndarray, r: np.ndarray, mask=None, r_exact: bool = False) -> MeanTest:
    """z-test on the difference of the image means of two independent renders.

    ``r_exact``: ``r`` is noise-free (analytic); then the standard error comes from the
    spread of ``x`` alone, estimated as for the paired case (sum of squared differences),
    which is conservative when the analytic image and the render differ pixel-wise."""
    xs, rs = _flat(x, mask), _flat(r, mask)
    n = xs.size
    d = xs - rs
    diff = float(d.mean())
    se = float(np.sqrt(np.sum(d * d))) / n
    mr = float(rs.mean())
    z = diff / se if se > 0 else (0.0 if diff == 0 else math.copysign(math.inf, diff))
    return MeanTest(float(xs.mean()), mr, diff, diff / mr if mr else math.inf, se, z)


def constant_test(x: np.ndarray, expected: float, mask=None) -> MeanTest:
    """z-test of an image whose every pixel has the same expectation (a furnace): the
    standard error is the pixels' standard deviation / sqrt(N)."""
    xs = _flat(x, mask)
    n = xs.size
    diff = float(xs.mean() - expected)
    se = float(xs.std(ddof=1)) / math.sqrt(n) if n > 1 else math.inf
    z = diff / se if se > 0 else (0.0 if diff == 0 else math.copysign(math.inf, diff))
    return MeanTest(float(xs.mean()), float(expected), diff, diff / expected, se, z)


@dataclass
class RelMSETest:
    observed: float    # relMSE(mean of renders, reference)
    expected: float    # the part of it that the estimated noise alone explains
    ratio: float

    def __str__(self) -> str:
        return f"relMSE {self.observed:.4g}, noise alone {self.expected:.4g}, ratio {self.ratio:.3f}"


def pair_variance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-pixel variance of one render, estimated from two independent renders a, b."""
    return 0.5 * (rgb(a) - rgb(b)) ** 2


def relmse_noise_ratio(xs: list, rs: list, eps: float = EPS) -> RelMSETest:
    """Is relMSE(mean(xs), mean(rs)) what the noise of both alone predicts?

    ``xs``: >= 2 independent renders of the tested engine; ``rs``: >= 1 reference renders
    (>= 2 to estimate the reference's noise too; one counts as exact).  The predicted
    relMSE is mean((Var_x/nx + Var_r/nr) / (r^2 + eps)) with per-pixel variances estimated
    from the spread of the renders.  A ratio near 1 means no visible per-pixel bias; a
    per-pixel bias b adds mean(b^2 / (r^2 + eps)) to the observed value.
    """
    X = np.stack([rgb(a) for a in xs])
    R = np.stack([rgb(a) for a in rs])
    xm, rm = X.mean(axis=0), R.mean(axis=0)
    var_x = X.var(axis=0, ddof=1) / len(xs)
    var_r = R.var(axis=0, ddof=1) / len(rs) if len(rs) > 1 else 0.0
    den = rm * rm + eps
    observed = float(np.mean((xm - rm) ** 2 / den))
    expected = float(np.mean((var_x + var_r) / den))
    return RelMSETest(observed, expected, observed / expected if expected > 0 else math.inf)


def block_means(img: np.ndarray, block: int = 8) -> np.ndarray:
    """Means of ``block`` x ``block`` pixel tiles (RGB averaged), shape (H/block, W/block)."""
    a = rgb(img).mean(axis=-1) if rgb(img).ndim == 3 else rgb(img)
    h, w = (a.shape[0] // block) * block, (a.shape[1] // block) * block
    return a[:h, :w].reshape(h // block, block, w // block, block).mean(axis=(1, 3))
