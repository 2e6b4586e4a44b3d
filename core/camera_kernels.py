"""Camera rays as one kernel: the pixel filter's sample, the film point, the lens and the
world-space ray (core.camera has the model and its sources)."""
from __future__ import annotations

import math

import numpy as np

from .bsdf_kernels import vnormalize
from .jit import borrowed, device, kernel
from .warp_kernels import concentric_disk


# Table steps at either end of the inverse CDF looked up exactly (binary search): there the
# window is nearly flat at zero, the inverse steep, and one evenly spaced step would spread
# its samples over a span the window hardly weights.
EXACT_TAIL_STEPS = 8


@device
def filter_offset(u, inverse_cdf, cdf, xs):
    """Offset from the pixel centre for a uniform u: the filter's inverse CDF, tabulated at
    evenly spaced u (core.camera.PixelFilter) and linear between the entries; in the tails
    the inverse of the piecewise linear CDF (cdf, xs) itself (np.interp's rule)."""
    steps = len(inverse_cdf) - 1
    f = min(max(u, 0.0), 1.0) * steps
    j = min(int(f), steps - 1)
    if EXACT_TAIL_STEPS <= j < steps - EXACT_TAIL_STEPS:
        return inverse_cdf[j] + (f - j) * (inverse_cdf[j + 1] - inverse_cdf[j])
    lo, hi = 0, len(cdf) - 1
    if u <= cdf[lo]:
        return xs[lo]
    if u >= cdf[hi]:
        return xs[hi]
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if cdf[mid] <= u:
            lo = mid
        else:
            hi = mid
    span = cdf[hi] - cdf[lo]
    return xs[lo] if span <= 0.0 else xs[lo] + (u - cdf[lo]) * (xs[hi] - xs[lo]) / span


@device
def aperture_point(u1, u2, blades, rotation, ratio):
    """A point on the unit aperture, uniform in area: the disk, or with 3 or more blades the
    regular polygon inscribed in it (Cycles' regular_polygon_sample: a side's triangle with
    the centre picked by u1, then a uniform point in it), one side's middle in the direction
    ``rotation``; x divided by the anamorphic ratio (Cycles' inv_aperture_ratio)."""
    if blades < 3:
        x, y = concentric_disk(u1, u2)
    else:
        scaled = u1 * blades
        corner = min(math.floor(scaled), blades - 1.0)
        root = math.sqrt(scaled - corner)
        a = 1.0 - root                 # barycentrics of the triangle (centre, two corners)
        b = u2 * root
        half = math.pi / blades
        px, py = (a + b) * math.cos(half), (a - b) * math.sin(half)
        angle = rotation + corner * 2.0 * half
        c, s = math.cos(angle), math.sin(angle)
        x, y = c * px - s * py, s * px + c * py
    return x / (ratio if ratio > 0.0 else 1.0), y


@kernel
def aperture_points(u, blades, rotation, ratio, out):
    for i in range(len(u)):
        out[i, 0], out[i, 1] = aperture_point(u[i, 0], u[i, 1], blades, rotation, ratio)


@kernel
def camera_rays(pixel, u, inverse_cdf, cdf, xs, box, region, frame, size, ortho, lens, rotation, position, clip,
                origins, dirs, tmin, tmax):
    """Rays for film pixels (flat indices into the region) and their uniform numbers (two for
    the filter, two more for the lens where ``lens[0]`` > 0 and u has them).  ``region`` =
    (x0, y0, width), ``frame`` = (fx0, fy0, fx1, fy1), ``size`` = (width, height), ``lens`` =
    (radius, blades, rotation, ratio, focus distance), ``clip`` = (start, end) along the view
    axis; ``rotation`` maps camera to world space."""
    inverse_cdf, cdf, xs = borrowed(inverse_cdf), borrowed(cdf), borrowed(xs)
    x0, y0, width = region[0], region[1], region[2]
    fx0, fy0, fx1, fy1 = frame[0], frame[1], frame[2], frame[3]
    radius, focus = lens[0], lens[4]
    with_lens = radius > 0.0 and u.shape[1] >= 4
    for i in range(len(pixel)):
        if box:
            ox, oy = u[i, 0] - 0.5, u[i, 1] - 0.5
        else:
            ox, oy = filter_offset(u[i, 0], inverse_cdf, cdf, xs), filter_offset(u[i, 1], inverse_cdf, cdf, xs)
        px = pixel[i] % width + x0 + 0.5 + ox
        py = pixel[i] // width + y0 + 0.5 + oy
        sx = fx0 + (px / size[0]) * (fx1 - fx0)
        sy = fy1 - (py / size[1]) * (fy1 - fy0)
        lx, ly = 0.0, 0.0
        if with_lens:
            lx, ly = aperture_point(u[i, 2], u[i, 3], int(lens[1]), lens[2], lens[3])
            lx, ly = lx * radius, ly * radius
        if ortho:
            # Cycles: from the film point moved by the lens offset towards the film point's
            # image on the plane in focus, straight ahead of it.
            lo = (sx + lx, sy + ly, 0.0)
            ld = vnormalize((-lx, -ly, -focus)) if with_lens else (0.0, 0.0, -1.0)
        else:
            # The film point's image on the plane in focus (z = -focus), seen from the lens point.
            lo = (lx, ly, 0.0)
            ld = vnormalize((sx * focus - lx, sy * focus - ly, -focus)) if with_lens else vnormalize((sx, sy, -1.0))
        cos_axis = -ld[2]
        w = vnormalize((rotation[0, 0] * ld[0] + rotation[0, 1] * ld[1] + rotation[0, 2] * ld[2],
                        rotation[1, 0] * ld[0] + rotation[1, 1] * ld[1] + rotation[1, 2] * ld[2],
                        rotation[2, 0] * ld[0] + rotation[2, 1] * ld[1] + rotation[2, 2] * ld[2]))
        for k in range(3):
            origins[i, k] = rotation[k, 0] * lo[0] + rotation[k, 1] * lo[1] + rotation[k, 2] * lo[2] + position[k]
            dirs[i, k] = w[k]
        # Clipping distances are along the view axis (as Blender's clip planes).
        tmin[i] = clip[0] / cos_axis
        tmax[i] = clip[1] / cos_axis


def warm_up() -> None:
    """Compile (or load) the kernels on one-element calls."""
    table = np.array([0.0, 1.0])
    for box in (True, False):
        camera_rays(np.zeros(1, np.int64), np.full((1, 4), 0.5), table, table, table, box, np.array([0, 0, 1], np.int64),
                    np.array([-1.0, -1.0, 1.0, 1.0]), np.ones(2), False, np.array([0.1, 0, 0.0, 1.0, 1.0]),
                    np.eye(3), np.zeros(3), np.array([0.1, 100.0]), np.empty((1, 3)), np.empty((1, 3)),
                    np.empty(1), np.empty(1))
    aperture_points(np.full((1, 2), 0.5), 0, 0.0, 1.0, np.empty((1, 2)))
