"""Primary rays for the pinhole and orthographic cameras, with a sampled pixel filter.

Sub-pixel positions are drawn from the pixel filter itself (filter importance sampling),
so each sample has weight 1 and a pass is a plain average.  The filter is Cycles' default,
a separable Blackman-Harris window; like Cycles (film.cpp doubles the width for this
filter) the window spans 2 x ``filter_width`` pixels (Blender's render.filter_size,
1.5 px by default, so 3 px).  Width <= 0.01 means a box over the pixel.

A thin lens (depth of field, Camera.lens_radius > 0) as Cycles' camera_sample_perspective /
camera_sample_orthographic: the ray through a film point starts at a point sampled on the
aperture (a disk, or a regular polygon of ``aperture_blades`` corners inscribed in the
radius, its x divided by the anamorphic ratio) and passes through the film point's image on
the plane in focus, the plane ``focus_distance`` along the view axis.  For light tracing the
lens is an area: a light vertex connects to a sampled lens point and is projected through it
onto the plane in focus and from there through the lens centre onto the film (pbrt-v4's
PerspectiveCamera::SampleWi).  The directional density of a camera ray is the pinhole's,
1 / (A_pixel cos^3) (the film maps onto the plane in focus by a uniform scale, whichever
lens point the ray starts from), and the lens point's density 1 / A_lens is the same for
the camera subpath and for the connection, so it cancels from the importance and from every
MIS ratio (pbrt-v4's PDF_We: pdfPos = 1 / A_lens for both).
"""
from __future__ import annotations

import numpy as np

from . import camera_kernels as CK
from .scene import Camera


def blackman_harris(x: np.ndarray, width: float) -> np.ndarray:
    v = 2.0 * np.pi * (x / width + 0.5)
    return 0.35875 - 0.48829 * np.cos(v) + 0.14128 * np.cos(2 * v) - 0.01168 * np.cos(3 * v)


class PixelFilter:
    """A 1-D filter's inverse CDF (sampled independently along x and y): the window
    tabulated at ``table_size`` + 1 points, its CDF linear between them, and that CDF's
    inverse tabulated again at 16 times as many evenly spaced uniform numbers, so that a
    sample is one linear lookup (core.camera_kernels.filter_offset; the few steps at the ends
    invert the CDF exactly).  Elsewhere the lookup differs from the exact inverse by under
    1e-5 px."""

    def __init__(self, width: float, table_size: int = 1024):
        self.width = float(width)
        self.box = self.width <= 0.01
        if self.box:
            self.cdf = self.x = self.inverse_cdf = np.array([0.0, 1.0])
            return
        span = 2.0 * self.width
        x = np.linspace(-0.5 * span, 0.5 * span, table_size + 1)
        w = np.maximum(blackman_harris(x, span), 0.0)
        cdf = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]))])
        self.cdf = cdf / cdf[-1]
        self.x = x
        self.inverse_cdf = np.interp(np.linspace(0.0, 1.0, 16 * table_size + 1), self.cdf, x)


def aperture_points(u: np.ndarray, blades: int, rotation: float, ratio: float) -> np.ndarray:
    """Points on the unit aperture for (N,2) uniform numbers, uniform in area
    (core.camera_kernels.aperture_point: the disk, or the regular polygon of ``blades``
    corners, x divided by the anamorphic ``ratio``)."""
    u = np.ascontiguousarray(u, np.float64)
    out = np.empty((len(u), 2))
    CK.aperture_points(u, int(blades), float(rotation), float(ratio), out)
    return out


class CameraRays:
    def __init__(self, camera: Camera, filter_width: float = 1.5):
        self.camera = camera
        self.filter = PixelFilter(filter_width)
        m = np.asarray(camera.to_world, np.float64)
        self.rotation = np.ascontiguousarray(m[:3, :3])
        self.position = np.ascontiguousarray(m[:3, 3])
        x0, y0, x1, y1 = camera.render_region
        self.region = (x0, y0, x1, y1)
        self.region_width = x1 - x0
        self.region_height = y1 - y0
        self.forward = -self.rotation[:, 2]
        self.has_lens = float(camera.lens_radius) > 0.0
        self.focus_distance = max(float(camera.focus_distance), 1e-5)   # as Cycles clamps it
        # The kernel's arguments (core.camera_kernels.camera_rays).
        self._region = np.array([x0, y0, self.region_width], np.int64)
        self._frame = np.array(camera.frame, np.float64)
        self._size = np.array([camera.width, camera.height], np.float64)
        self._lens = np.array([float(camera.lens_radius), int(camera.aperture_blades),
                               float(camera.aperture_rotation), float(camera.aperture_ratio), self.focus_distance])
        self._clip = np.array([camera.clip_start, camera.clip_end], np.float64)

    @property
    def sample_dimensions(self) -> int:
        """Uniform numbers a camera ray takes: the pixel filter's two, and two for the lens."""
        return 4 if self.has_lens else 2

    def lens_points(self, u: np.ndarray) -> np.ndarray:
        """Camera-space points (N,3) on the lens (the plane z = 0) for (N,2) uniform numbers."""
        cam = self.camera
        xy = aperture_points(u, int(cam.aperture_blades), float(cam.aperture_rotation),
                             float(cam.aperture_ratio)) * float(cam.lens_radius)
        return np.concatenate([xy, np.zeros((len(u), 1))], axis=1)

    def generate(self, pixel: np.ndarray, u: np.ndarray):
        """Rays for film pixels (flat indices into the region, row 0 on top) and (N,2)
        uniform numbers for the pixel filter, or (N,4) with the lens's two after them (see
        sample_dimensions; with a lens and two columns the rays start at the lens centre).
        Returns origins, unit directions, tmin, tmax (distances)."""
        cam = self.camera
        n = len(pixel)
        origins, dirs = np.empty((n, 3)), np.empty((n, 3))
        tmin, tmax = np.empty(n), np.empty(n)
        CK.camera_rays(np.ascontiguousarray(pixel, np.int64), np.ascontiguousarray(u, np.float64),
                       self.filter.inverse_cdf, self.filter.cdf, self.filter.x, self.filter.box, self._region, self._frame, self._size,
                       cam.kind == "ORTHO", self._lens, self.rotation, self.position, self._clip,
                       origins, dirs, tmin, tmax)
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

    def project(self, p: np.ndarray, u: np.ndarray | None = None):
        """Film pixel (flat index into the region, -1 outside) of world points p for a
        perspective camera, the unit direction from p to the camera, the distance and the
        cosine at the camera (between the view axis and the ray).  With a lens, (N,2)
        uniform numbers ``u`` pick the lens point each p connects to; p is seen through it
        where the line from the lens point meets the plane in focus, and that point through
        the lens centre gives the film position (direction and distance are to the lens
        point)."""
        cam = self.camera
        local = (p - self.position) @ self.rotation          # camera-space coordinates
        depth = -local[:, 2]
        front = depth > 0.0
        safe = np.where(front, depth, 1.0)
        if self.has_lens and u is not None:
            lens = self.lens_points(u)
            # The point in focus F = L + (q - L) fd / depth, on the film at F / fd.
            sx = lens[:, 0] / self.focus_distance + (local[:, 0] - lens[:, 0]) / safe
            sy = lens[:, 1] / self.focus_distance + (local[:, 1] - lens[:, 1]) / safe
            to_cam = self.position + np.einsum("ij,kj->ik", lens, self.rotation) - p
        else:
            sx, sy = local[:, 0] / safe, local[:, 1] / safe
            to_cam = self.position - p
        dist = np.linalg.norm(to_cam, axis=1)
        w = to_cam / np.maximum(dist, 1e-300)[:, None]
        fx0, fy0, fx1, fy1 = cam.frame
        px = (sx - fx0) / (fx1 - fx0) * cam.width
        py = (fy1 - sy) / (fy1 - fy0) * cam.height
        x0, y0, x1, y1 = self.region
        # The lens lies in the plane z = 0, so the near clip plane is at depth clip_start
        # from every lens point as from the pinhole.
        inside = front & (px >= x0) & (px < x1) & (py >= y0) & (py < y1) & (depth >= cam.clip_start)
        ix = np.clip(np.floor(np.where(inside, px, x0)).astype(np.int64), x0, x1 - 1) - x0
        iy = np.clip(np.floor(np.where(inside, py, y0)).astype(np.int64), y0, y1 - 1) - y0
        pixel = np.where(inside, iy * self.region_width + ix, -1)
        cos_axis = np.where(front, depth / np.maximum(dist, 1e-300), 0.0)
        return pixel, w, dist, cos_axis

    def lens_plane_distance(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Distance back along the unit directions d from points o to the lens plane (z = 0
        in camera space): how far a camera ray's origin on the near clip plane is from the
        lens point it left (for a pinhole, from the camera's position)."""
        return np.einsum("ij,j->i", o - self.position, self.forward) / np.maximum(
            np.einsum("ij,j->i", d, self.forward), 1e-300)
