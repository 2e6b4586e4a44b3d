"""Embree (embreex) ray queries over the scene's triangles, built once per render.

embreex traces in float32 and releases the GIL, so a batch is split across threads.
Hit points are recomputed in float64 from barycentrics (more accurate than o + t d), and
ray origins are offset along the geometric normal by a distance relative to the point's
magnitude and the scene size, which keeps self-intersection away at scene scales 1e-3..1e4.

A Geometry with ``instances`` (meshes placed more than once, held once as prototypes and
a transform per instance) is traced through Embree instances instead (core.embree: one BVH
per mesh, the rays through its instances' transforms), which builds in a fraction of the
time; a hit on instance k's triangle t is the row first_row[k] + t, and every per-hit
reader here (surface, frames_of) places that prototype triangle through the instance's
transform where it reads it (core.geometry_kernels), so nothing of the instances is held in
world space.  Without an Embree 4 library of embreex's own the instances are written out
as world-space triangles for embreex (the same rows, in the same order), with a warning.
"""
from __future__ import annotations

import copy
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from . import embree
from . import geometry_kernels as GK
from .scene import Geometry, no_instance_tables

# Offset = REL_OFFSET * (|p|_inf + scene_radius * SCENE_FLOOR): ~170 float32 ulps of |p|.
REL_OFFSET = 1.0e-5
SCENE_FLOOR = 1.0e-2


@dataclass
class Hits:
    prim: np.ndarray   # (N,) int64, -1 = miss
    t: np.ndarray      # (N,) float64, inf on miss
    u: np.ndarray      # (N,) barycentric of vertex 1
    v: np.ndarray      # (N,) barycentric of vertex 2

    @property
    def hit(self) -> np.ndarray:
        return self.prim >= 0


def warm_up() -> None:
    """Compile (or load) the surface, spawn and instance-placing kernels on a one-hit call
    (float32 corner data, as core.scene.Geometry holds it)."""
    one = np.zeros((1, 3))
    corners = np.zeros((1, 3, 3), np.float32)
    tables = no_instance_tables()
    GK.triangle_frames(corners, np.zeros(1, np.int64), tables, one.copy(), np.zeros(1))
    for width in (0, 2):
        GK.surface(np.zeros(1, np.int64), np.zeros(1), np.zeros(1), corners, corners,
                   np.zeros(1, np.int32), np.zeros((1, 3, width), np.float32), tables, one.copy(), one.copy(),
                   one.copy(), np.zeros(1, np.int64), np.zeros((1, width)))
    # engine.meshes' instance placement (float64 local corners, float32 UVs and output).
    GK.place_instances(np.zeros((1, 3, 3)), np.zeros((1, 3, 3)), np.zeros((1, 3, 2), np.float32), np.eye(4)[None],
                       np.eye(3)[None], np.zeros(1, np.bool_), corners.copy(), corners.copy(),
                       np.zeros((1, 3, 2), np.float32))
    # core.scene.Geometry's instanced rows: world corners and bounds (the same dtypes).
    GK.corners_of_rows(np.zeros(1, np.int64), corners, tables, corners.copy())
    GK.instance_bounds(np.zeros((1, 3), np.float32), np.array([0, 1], np.int64), np.zeros(1, np.int32),
                       np.eye(4)[None], np.full(3, np.inf), np.full(3, -np.inf))
    GK.inverse_linear_parts(np.eye(4)[None])
    embree.warm_up()           # the instanced scenes' ray kernels
    GK.offset_scale(one, REL_OFFSET, 1.0, np.zeros(1))
    GK.spawn(one, one, one, REL_OFFSET, 1.0, one.copy())
    rows = np.zeros(1, np.int64)
    GK.shadow_rays(one, one, rows, one, np.ones(1), one, one, np.zeros(1, np.bool_), rows, REL_OFFSET, 1.0,
                   np.zeros((1, 3), np.float32), np.zeros((1, 3), np.float32), np.zeros(1, np.float32),
                   np.zeros(1, np.bool_))


class Accelerator:
    CHUNK = 1 << 15
    SPLIT = 1 << 13

    def __init__(self, geometry: Geometry, scene_radius: float, threads: int | None = None,
                 reuse: "Accelerator | None" = None):
        """``reuse``: an earlier accelerator whose per-mesh Embree BVHs serve this geometry's
        instanced meshes of equal token (core.embree.InstancedScene)."""
        self.geometry = geometry
        self.scene_radius = float(scene_radius)
        # A spawned ray's origin moves rel_offset (|p|_inf + offset_floor) off the surface.
        self.rel_offset = REL_OFFSET
        self.offset_floor = self.scene_radius * SCENE_FLOOR
        self.rays_traced = 0
        self._count_lock = threading.Lock()
        self._shared = False        # with_scene_radius's views leave the Embree scene to its owner
        self.threads = threads or min(2, os.cpu_count() or 1)
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        # Threads a batch of SPLIT rays or more is split over (share_cores).
        self.split_threads = self.threads
        # The float32 corners themselves (the kernels read them as float64): no float64 copy.
        # Triangles' normals and areas are computed where they are read (frames_of, and the
        # surface kernel), not held per row (32 B a row: 299 MiB for 9.8 M rows).
        # The flat rows' corners; the instances' rows are placed from these tables (a
        # Geometry without instances passes empty ones: one compiled signature for both).
        self.vertices = np.ascontiguousarray(geometry.vertices, np.float32)
        self.tables = geometry.instances.kernel_tables() if geometry.instances is not None else no_instance_tables()
        self.rows = geometry.count   # flat and instances' (Instances sums its meshes' rows: not per query)
        self._embree = None
        self._instanced = None
        self.instanced = False      # traced through Embree instances (core.embree)
        self.instances_traced = 0   # how many
        self.warnings: list[str] = []
        if geometry.count and geometry.instances is not None:
            lib = embree.library()
            why = embree.unavailable()
            if lib is not None:
                try:
                    self._instanced = embree.InstancedScene(
                        geometry, lib, reuse=reuse._instanced if reuse is not None else None)
                    self.instanced = True
                    self.instances_traced = geometry.instances.count
                except embree.EmbreeError as ex:
                    why = str(ex)
            if self._instanced is None:
                self.warnings.append(
                    f"Embree instances unavailable ({why}): the {geometry.instances.count:,} instances are "
                    f"traced as {geometry.count:,} world-space triangles through embreex (slower to build)")
        if geometry.count and self._instanced is None:
            # Every triangle in one mesh (no instances, or no Embree library of our own).
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh
            self._embree = rtcore_scene.EmbreeScene()
            corners = self.vertices if geometry.instances is None else geometry.world_corners(np.arange(geometry.count))
            TriangleMesh(self._embree, corners)

    @property
    def meshes_built(self) -> int:
        """BVHs of instanced meshes this accelerator built (not taken over from ``reuse``)."""
        return self._instanced.meshes_built if self._instanced is not None else 0

    def with_scene_radius(self, scene_radius: float) -> "Accelerator":
        """This accelerator's Embree scene for another render of the same geometry in a scene
        of another size (the rendered viewport's view moved: the scene's bounds hold the
        camera), with its own offset floor and ray count.  Closing it leaves the shared
        Embree scene and thread pool to this one."""
        view = copy.copy(self)
        view.scene_radius = float(scene_radius)
        view.offset_floor = view.scene_radius * SCENE_FLOOR
        view.rays_traced = 0
        view._count_lock = threading.Lock()
        view._shared = True
        return view

    def close(self) -> None:
        if self._shared:
            return
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None
        if self._instanced is not None:
            self._instanced.close()
            self._instanced = None

    # -- queries -------------------------------------------------------------------------
    def _run(self, origins, dirs, tmax, query):
        n = len(origins)
        o32 = np.ascontiguousarray(origins, np.float32)
        d32 = np.ascontiguousarray(dirs, np.float32)
        far = np.ascontiguousarray(np.minimum(tmax, 3.0e38), np.float32)
        with self._count_lock:     # callers may trace from several threads
            self.rays_traced += n
        if query == "OCCLUDED":
            out = np.empty(n, np.bool_)
        else:
            out = {"primID": np.empty(n, np.int64), "tfar": np.empty(n, np.float32),
                   "u": np.empty(n, np.float32), "v": np.empty(n, np.float32)}
        instanced = self._instanced

        def work(lo, hi):
            if instanced is not None and query == "OCCLUDED":
                instanced.occluded(o32[lo:hi], d32[lo:hi], far[lo:hi], out[lo:hi])
            elif instanced is not None:
                instanced.intersect(o32[lo:hi], d32[lo:hi], far[lo:hi], out["primID"][lo:hi], out["tfar"][lo:hi],
                                    out["u"][lo:hi], out["v"][lo:hi])
            elif query == "OCCLUDED":
                out[lo:hi] = self._embree.run(o32[lo:hi], d32[lo:hi], dists=far[lo:hi].copy(), query="OCCLUDED") == 0
            else:
                r = self._embree.run(o32[lo:hi], d32[lo:hi], dists=far[lo:hi].copy(), output=1)
                for key in out:
                    out[key][lo:hi] = r[key]

        # At most CHUNK rays a call, and a batch of SPLIT rays or more over split_threads.
        pieces = max(-(-n // self.CHUNK), self.split_threads if n >= self.SPLIT else 1)
        step = -(-n // pieces) if n else 1
        bounds = [(lo, min(lo + step, n)) for lo in range(0, n, step)]
        if self._pool is not None and len(bounds) > 1:
            list(self._pool.map(lambda b: work(*b), bounds))
        else:
            for b in bounds:
                work(*b)
        return out

    def share_cores(self, processes: int) -> None:
        """Render processes tracing side by side (core.processes' workers): a batch below
        CHUNK rays stays on one thread when every core has a process of its own, so threads
        are not handed work the other processes' threads compete for (measured: pt at 128^2
        on 2 processes, 8 % fewer passes with the batches split over 2 threads each)."""
        self.split_threads = max(1, self.threads // max(1, int(processes)))

    def count_rays(self, n: int) -> None:
        """Adds n rays traced outside these queries (core.subsurface's walks call Embree
        from their kernel) to rays_traced."""
        with self._count_lock:
            self.rays_traced += int(n)

    def intersect(self, origins: np.ndarray, dirs: np.ndarray, tmax: np.ndarray | float = np.inf) -> Hits:
        n = len(origins)
        tmax = np.broadcast_to(np.asarray(tmax, np.float64), (n,))
        if not self.rows or n == 0:
            return Hits(np.full(n, -1, np.int64), np.full(n, np.inf), np.zeros(n), np.zeros(n))
        r = self._run(origins, dirs, tmax, "INTERSECT")
        prim = r["primID"]
        hit = prim >= 0
        t = np.where(hit, r["tfar"].astype(np.float64), np.inf)
        return Hits(prim, t, r["u"].astype(np.float64), r["v"].astype(np.float64))

    def occluded(self, origins: np.ndarray, dirs: np.ndarray, tmax: np.ndarray) -> np.ndarray:
        n = len(origins)
        if not self.rows or n == 0:
            return np.zeros(n, bool)
        return self._run(origins, dirs, np.asarray(tmax), "OCCLUDED")

    def segments_visible(self, p, ng, point_rows, w, dist, end, end_ng, to_surface, sample_rows) -> np.ndarray:
        """True where the shadow segment from point point_rows[i] of p (normal ng) to sample
        sample_rows[i] is unblocked: towards ``end`` on a surface of normal end_ng where
        ``to_surface``, else along w short of ``dist`` (core.geometry_kernels.shadow_rays)."""
        n = len(point_rows)
        origin, direction = np.empty((n, 3), np.float32), np.empty((n, 3), np.float32)
        tmax, ok = np.empty(n, np.float32), np.empty(n, np.bool_)
        GK.shadow_rays(np.ascontiguousarray(p, np.float64), np.ascontiguousarray(ng, np.float64),
                       np.asarray(point_rows, np.int64), np.ascontiguousarray(w, np.float64),
                       np.ascontiguousarray(dist, np.float64), np.ascontiguousarray(end, np.float64),
                       np.ascontiguousarray(end_ng, np.float64), np.asarray(to_surface, np.bool_),
                       np.asarray(sample_rows, np.int64), self.rel_offset, self.offset_floor, origin,
                       direction, tmax, ok)
        return ok & ~self.occluded(origin, direction, tmax)

    # -- geometry at hits -----------------------------------------------------------------
    def surface(self, prim: np.ndarray, u: np.ndarray, v: np.ndarray, with_attrs: bool = False):
        """Hit point, geometric normal, interpolated shading normal, material and, with
        ``with_attrs``, the interpolated corner attributes (UVs or core.scene's surface
        attributes; None where the geometry has none) of hits on Geometry rows prim, flat or
        instances' (core.geometry_kernels.surface)."""
        geo = self.geometry
        n = len(prim)
        corner_attrs = geo.uvs if with_attrs and geo.uvs.ndim == 3 and len(geo.uvs) == geo.flat_count else None
        width = 0 if corner_attrs is None else corner_attrs.shape[2]
        p, ng, ns = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
        mat = np.empty(n, np.int64)
        attrs = np.empty((n, width))
        GK.surface(np.asarray(prim, np.int64), np.asarray(u, np.float64), np.asarray(v, np.float64), self.vertices,
                   geo.normals, geo.material, corner_attrs if width else np.zeros((1, 3, 0), np.float32),
                   self.tables, p, ng, ns, mat, attrs)
        return p, ng, ns, mat, (attrs if width else None)

    def frames_of(self, rows) -> tuple[np.ndarray, np.ndarray]:
        """Unit geometric normals (N,3) and areas (N,) of Geometry rows ``rows``, flat or
        instances' (core.geometry_kernels.frame: what the surface kernel computes at a hit)."""
        rows = np.atleast_1d(np.asarray(rows, np.int64))
        normal, area = np.empty((len(rows), 3)), np.empty(len(rows))
        GK.triangle_frames(self.vertices, rows, self.tables, normal, area)
        return normal, area

    def normal_of(self, rows) -> np.ndarray:
        return self.frames_of(rows)[0]

    def area_of(self, rows) -> np.ndarray:
        return self.frames_of(rows)[1]

    def offset_scale(self, p: np.ndarray) -> np.ndarray:
        """Distance to push a spawned ray off a surface at p (float32-safe, scale-relative)."""
        out = np.empty(len(p))
        GK.offset_scale(np.ascontiguousarray(p, np.float64), self.rel_offset, self.offset_floor, out)
        return out

    def spawn(self, p: np.ndarray, ng: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Origin for a ray leaving p in direction d: offset to the side of ng that d goes."""
        out = np.empty((len(p), 3))
        GK.spawn(np.ascontiguousarray(p, np.float64), np.ascontiguousarray(ng, np.float64),
                 np.ascontiguousarray(d, np.float64), self.rel_offset, self.offset_floor, out)
        return out


class AcceleratorCache:
    """The Embree scene of the last Geometry rendered, kept for the next render of the same
    Geometry object: the rendered viewport restarts for a moved view and for each of its
    stages without exporting again, and building Embree over 1.3 M triangles took 1.1-2.0 s
    a restart.  Renders ask for it one after another (a restart's render starts when the one
    before it has ended), so the accelerator it replaces is no longer traced."""

    def __init__(self):
        self._lock = threading.Lock()
        self._geometry = None
        self._accel: Accelerator | None = None
        self.builds = 0           # Embree scenes built
        self.mesh_builds = 0      # BVHs of instanced meshes among them (the others were kept)

    def get(self, geometry: Geometry, scene_radius: float) -> Accelerator:
        with self._lock:
            if self._geometry is not geometry:
                # The meshes of equal token keep their BVHs (the viewport's object moves).
                accel = Accelerator(geometry, scene_radius, reuse=self._accel)
                self._close()
                self._accel, self._geometry = accel, geometry
                self.builds += 1
                self.mesh_builds += accel.meshes_built
            return self._accel.with_scene_radius(scene_radius)

    def close(self) -> None:
        with self._lock:
            self._close()

    def _close(self) -> None:
        if self._accel is not None:
            self._accel.close()
        self._accel, self._geometry = None, None
