"""Primary rays for the pinhole and orthographic cameras, with a sampled pixel filter.

Sub-pixel positions are drawn from the pixel filter itself (filter importance sampling),
so each sample has weight 1 and a pass is a plain average.  The filter is Cycles' default,
a separable Blackman-Harris window; like Cycles (film.cpp doubles the width for this
filter) the window spans 2 x ``filter_width`` pixels (Blender's render.filter_size,
1.5 px by default, so 3 px).  Width <= 0.01 means a box over the pixel.
"""
from __future__ import annotations

import numpy as np

from .sampling import normalize
from .scene import Camera


def blackman_harris(x: np.ndarray, width: float) -> np.ndarray:
    v = 2.0 * np.pi * (x / width + 0.5)
    return 0.35875 - 0.48829 * np.cos(v) + 0.14128 * np.cos(2 * v) - 0.01168 * np.cos(3 * v)


class PixelFilter:
    """Inverse-CDF table of a 1-D filter, sampled independently along x and y."""

    def __init__(self, width: float, table_size: int = 1024):
        self.width = float(width)
        if self.width <= 0.01:
            return
        span = 2.0 * self.width
        x = np.linspace(-0.5 * span, 0.5 * span, table_size + 1)
        w = np.maximum(blackman_harris(x, span), 0.0)
        cdf = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]))])
        self.cdf = cdf / cdf[-1]
        self.x = x

    def sample(self, u: np.ndarray) -> np.ndarray:
        """Offsets from the pixel centre, in pixels."""
        if self.width <= 0.01:
            return u - 0.5
        return np.interp(u, self.cdf, self.x)


class CameraRays:
    def __init__(self, camera: Camera, filter_width: float = 1.5):
        self.camera = camera
        self.filter = PixelFilter(filter_width)
        m = np.asarray(camera.to_world, np.float64)
        self.rotation = m[:3, :3]
        self.position = m[:3, 3]
        x0, y0, x1, y1 = camera.render_region
        self.region = (x0, y0, x1, y1)
        self.region_width = x1 - x0
        self.region_height = y1 - y0
        self.forward = -self.rotation[:, 2]

    def generate(self, pixel: np.ndarray, u: np.ndarray):
        """Rays for film pixels (flat indices into the region, row 0 on top) and (N,2)
        uniform numbers.  Returns origins, unit directions, tmin, tmax (distances)."""
        cam = self.camera
        x0, y0, _, _ = self.region
        px = pixel % self.region_width + x0 + 0.5 + self.filter.sample(u[:, 0])
        py = pixel // self.region_width + y0 + 0.5 + self.filter.sample(u[:, 1])
        fx0, fy0, fx1, fy1 = cam.frame
        sx = fx0 + (px / cam.width) * (fx1 - fx0)
        sy = fy1 - (py / cam.height) * (fy1 - fy0)
        n = len(pixel)
        if cam.kind == "ORTHO":
            local_o = np.stack([sx, sy, np.zeros(n)], axis=1)
            local_d = np.tile([0.0, 0.0, -1.0], (n, 1))
            cos_axis = np.ones(n)
        else:
            local_o = np.zeros((n, 3))
            local_d = normalize(np.stack([sx, sy, -np.ones(n)], axis=1))
            cos_axis = -local_d[:, 2]
        origins = local_o @ self.rotation.T + self.position
        dirs = normalize(local_d @ self.rotation.T)
        # Clipping distances are along the view axis (as Blender's clip planes).
        tmin = cam.clip_start / cos_axis
        tmax = cam.clip_end / cos_axis
        return origins, dirs, tmin, tmax
