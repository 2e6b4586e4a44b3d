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
        # einsum, not @: numpy's matmul hands (N,3) products to multithreaded OpenBLAS,
        # whose idle threads then spin (measured: +50 % process CPU time on a VCM pass).
        origins = np.einsum("ij,kj->ik", local_o, self.rotation) + self.position
        dirs = normalize(np.einsum("ij,kj->ik", local_d, self.rotation))
        # Clipping distances are along the view axis (as Blender's clip planes).
        tmin = cam.clip_start / cos_axis
        tmax = cam.clip_end / cos_axis
        return origins, dirs, tmin, tmax

    def primary(self, pixel: np.ndarray, u: np.ndarray):
        """Camera rays already moved to the near clip plane: origins, directions, tmax."""
        o, d, tmin, tmax = self.generate(pixel, u)
        return o + d * tmin[:, None], d, tmax - tmin

    # -- the camera as the end of a light path (light tracing, VCM) ----------------------------
    @property
    def is_pinhole(self) -> bool:
        return self.camera.kind != "ORTHO"

    @property
    def pixel_area(self) -> float:
        """Area of one pixel on the z = -1 image plane (camera-space units)."""
        fx0, fy0, fx1, fy1 = self.camera.frame
        return abs((fx1 - fx0) * (fy1 - fy0)) / (self.camera.width * self.camera.height)

    def pdf_solid_angle(self, cos_axis: np.ndarray) -> np.ndarray:
        """Density per solid angle of a camera ray through a uniformly sampled point of its
        pixel: 1 / (A_pixel cos^3) on the plane at distance 1 (SmallVCM's imagePlaneDist^2 /
        cos^3 in pixel units)."""
        c = np.maximum(cos_axis, 1e-12)
        return 1.0 / (self.pixel_area * c * c * c)

    def project(self, p: np.ndarray):
        """Film pixel (flat index into the region, -1 outside) of world points p for a
        pinhole camera, the unit direction from p to the camera, the distance and the
        cosine at the camera (between the view axis and the ray)."""
        cam = self.camera
        to_cam = self.position - p
        dist = np.linalg.norm(to_cam, axis=1)
        w = to_cam / np.maximum(dist, 1e-300)[:, None]
        local = (p - self.position) @ self.rotation          # camera-space coordinates
        depth = -local[:, 2]
        front = depth > 0.0
        safe = np.where(front, depth, 1.0)
        sx, sy = local[:, 0] / safe, local[:, 1] / safe
        fx0, fy0, fx1, fy1 = cam.frame
        px = (sx - fx0) / (fx1 - fx0) * cam.width
        py = (fy1 - sy) / (fy1 - fy0) * cam.height
        x0, y0, x1, y1 = self.region
        inside = front & (px >= x0) & (px < x1) & (py >= y0) & (py < y1) & (depth >= cam.clip_start)
        ix = np.clip(np.floor(px).astype(np.int64), x0, x1 - 1) - x0
        iy = np.clip(np.floor(py).astype(np.int64), y0, y1 - 1) - y0
        pixel = np.where(inside, iy * self.region_width + ix, -1)
        cos_axis = np.where(front, depth / np.maximum(dist, 1e-300), 0.0)
        return pixel, w, dist, cos_axis
