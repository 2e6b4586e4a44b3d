"""Image texture lookups as compiled kernels, one coordinate at a time.

core.textures holds the images (float32 RGB, row 0 at the bottom) and their conventions
(texel centres at ((i + 0.5) / W, (j + 0.5) / H), Cycles' bilinear filter; the wrap modes
below); these are the lookups every caller shares: material textures, normal and bump maps
and the world's environment map (core.lights).
"""
from __future__ import annotations

import math

from .jit import borrowed, device, kernel

# Wrap modes, in the order of core.textures.WRAP_MODES.
WRAP_REPEAT, WRAP_EXTEND, WRAP_CLIP, WRAP_MIRROR = 0, 1, 2, 3


@device
def wrapped(i, n, wrap):
    """Texel index i wrapped into [0, n), and whether it lies inside the image (CLIP
    leaves texels outside it black)."""
    if wrap == WRAP_REPEAT:
        return i % n, True        # Python's modulo: non-negative for n > 0, as np.mod
    if wrap == WRAP_MIRROR:
        m = i % (2 * n)
        return (m if m < n else 2 * n - 1 - m), True
    inside = 0 <= i < n
    if wrap == WRAP_CLIP:
        return min(max(i, 0), n - 1), inside
    return min(max(i, 0), n - 1), True


@device
def texel_rgb(pixels, xi, yi, weight):
    """weight times texel (xi, yi), already wrapped; weight 0 reads nothing (CLIP)."""
    if weight == 0.0:
        return 0.0, 0.0, 0.0
    return (weight * float(pixels[yi, xi, 0]), weight * float(pixels[yi, xi, 1]),
            weight * float(pixels[yi, xi, 2]))


@device
def texture_rgb(pixels, u, v, wrap, closest):
    """RGB at texture coordinates (u, v): the nearest texel or bilinear between the four
    around it; black at non-finite coordinates and, with CLIP, outside [0, 1]^2."""
    if not (math.isfinite(u) and math.isfinite(v)):
        return 0.0, 0.0, 0.0
    if wrap == WRAP_CLIP and not (0.0 <= u <= 1.0 and 0.0 <= v <= 1.0):
        return 0.0, 0.0, 0.0
    h, w = pixels.shape[0], pixels.shape[1]
    x = u * w
    y = v * h
    if closest:
        # CLIP keeps the edge texels at u or v = 1 (Cycles clamps once inside [0, 1]^2).
        nearest = WRAP_EXTEND if wrap == WRAP_CLIP else wrap
        xi, _ = wrapped(int(math.floor(x)), w, nearest)
        yi, _ = wrapped(int(math.floor(y)), h, nearest)
        return texel_rgb(pixels, xi, yi, 1.0)
    x -= 0.5
    y -= 0.5
    x0f, y0f = math.floor(x), math.floor(y)
    fx, fy = x - x0f, y - y0f
    xa, a_in = wrapped(int(x0f), w, wrap)
    xb, b_in = wrapped(int(x0f) + 1, w, wrap)
    ya, c_in = wrapped(int(y0f), h, wrap)
    yb, d_in = wrapped(int(y0f) + 1, h, wrap)
    t00 = texel_rgb(pixels, xa, ya, (1.0 - fx) * (1.0 - fy) if a_in and c_in else 0.0)
    t10 = texel_rgb(pixels, xb, ya, fx * (1.0 - fy) if b_in and c_in else 0.0)
    t01 = texel_rgb(pixels, xa, yb, (1.0 - fx) * fy if a_in and d_in else 0.0)
    t11 = texel_rgb(pixels, xb, yb, fx * fy if b_in and d_in else 0.0)
    return (t00[0] + t10[0] + t01[0] + t11[0], t00[1] + t10[1] + t01[1] + t11[1],
            t00[2] + t10[2] + t01[2] + t11[2])


@device
def srgb_decode(c):
    """sRGB's decoding (core.textures.srgb_to_linear) of one channel."""
    if c <= 0.04045:
        return c / 12.92
    return ((c + 0.055) / 1.055) ** 2.4


@kernel
def lookup(pixels, wrap, closest, srgb, uv, out):
    """out[i] = RGB of the texture at uv[i] (N,2) (filled, float64); with ``srgb`` the
    pixels are sRGB-encoded and the filtered value is decoded (core.textures)."""
    pixels = borrowed(pixels)
    for i in range(len(uv)):
        r, g, b = texture_rgb(pixels, uv[i, 0], uv[i, 1], wrap, closest)
        if srgb:
            r, g, b = srgb_decode(r), srgb_decode(g), srgb_decode(b)
        out[i, 0], out[i, 1], out[i, 2] = r, g, b
