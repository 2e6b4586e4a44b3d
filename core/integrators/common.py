"""Shared per-render state of the integrators: acceleration, lights, camera, shading."""
from __future__ import annotations

import time

import numpy as np

from ..accel import Accelerator
from ..camera import CameraRays
from ..lights import LightSet
from ..sampling import normalize


class RenderContext:
    """Built once per render: the Embree scene, the emitter table and the camera."""

    def __init__(self, scene, stats):
        t0 = time.perf_counter()
        self.scene = scene
        self.centre, self.radius = scene.bounding_sphere()
        self.accel = Accelerator(scene.geometry, self.radius)
        self.lights = LightSet(scene, self.accel)
        self.camera = CameraRays(scene.camera, scene.camera.filter_width)
        stats.add_time("accel_build", time.perf_counter() - t0)
        if self.lights.empty:
            msg = "the scene has no lights (no lamps, emissive materials or world light): it renders black"
            if msg not in stats.warnings:
                stats.warnings.append(msg)

    def surface(self, prim: np.ndarray, u: np.ndarray, v: np.ndarray):
        """Hit point, geometric normal, interpolated shading normal and material."""
        geo = self.scene.geometry
        p = self.accel.hit_point(prim, u, v)
        ng = self.accel.tri_normal[prim]
        nc = geo.normals[prim].astype(np.float64)
        ns = (1.0 - u - v)[:, None] * nc[:, 0] + u[:, None] * nc[:, 1] + v[:, None] * nc[:, 2]
        length = np.linalg.norm(ns, axis=1)
        ns = np.where((length > 1e-12)[:, None] & np.all(np.isfinite(ns), axis=1)[:, None],
                      ns / np.maximum(length, 1e-12)[:, None], ng)
        return p, ng, ns, geo.material[prim]

    def shadow_rays_visible(self, p, ng, wi, dist):
        """True where the segment from p along wi over dist is unblocked."""
        o = self.accel.spawn(p, ng, wi)
        finite = np.isfinite(dist)
        # Stop short of the light's own surface by the same relative offset.
        tmax = np.where(finite, dist * (1.0 - 1e-5) - self.accel.offset_scale(p), np.inf)
        ok = ~finite | (tmax > 0)
        blocked = self.accel.occluded(o, wi, np.where(ok, tmax, 0.0))
        return ok & ~blocked

    def close(self):
        self.accel.close()
