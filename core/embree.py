"""Embree instances: one BVH per instanced mesh, traced through an instance BVH over them.

embreex's Python API (4.4.0.post1, the pinned version) builds triangle meshes only: its
rtcore_geometry.pxd declares RTC_GEOMETRY_TYPE_TRIANGLE and nothing of
RTC_GEOMETRY_TYPE_INSTANCE / rtcSetGeometryInstancedScene / rtcSetGeometryTransform, and
EmbreeScene.run traces the scene it built.  The Embree 4 library its wheel bundles
(embreex.libs/libembree4-*.so.4 on Linux, embree4*.dll beside it on Windows, .dylibs on
macOS) exports all of them, so this module calls that library directly through ctypes for
the set-up (device, scenes, buffers, instances: a few calls per instance) and from compiled
kernels for the rays (rtcIntersect1 / rtcOccluded1 per ray, as EmbreeScene.run does, with
the function pointer passed in as an argument so the kernels stay in numba's disk cache).

Hits are reported in core.scene.Geometry's rows: instance k's local triangle t is row
first_row[k] + t (core.scene.Instances), whose corners the readers place from the prototype
with corners 1 and 2 swapped for a mirrored instance, so its barycentrics swap too.  The
flat rows (meshes placed once) go into one triangle geometry of world-space corners, their
primitive ids the rows themselves.
"""
from __future__ import annotations

import ctypes
import glob
import os

import numpy as np

from .jit import device, kernel

# Embree 4's rtcore_common.h / rtcore_geometry.h / rtcore_scene.h.
GEOMETRY_TRIANGLE, GEOMETRY_INSTANCE = 0, 121
BUFFER_INDEX, BUFFER_VERTEX = 0, 1
FORMAT_UINT3, FORMAT_FLOAT3, FORMAT_FLOAT3X4_ROW_MAJOR = 0x5003, 0x9003, 0x9134
DEVICE_PROPERTY_VERSION_MAJOR = 1
SCENE_FLAG_ROBUST = 1 << 2        # as embreex's EmbreeScene(robust=True), the default
INVALID_ID = 0xFFFFFFFF
# RTCRayHit as float32 words: RTCRay (org 0-2, tnear 3, dir 4-6, time 7, tfar 8, mask 9,
# id 10, flags 11) then RTCHit (Ng 12-14, u 15, v 16, primID 17, geomID 18, instID[0] 19,
# instPrimID[0] 20), 16-byte aligned; 24 words leave room for the optional field.
RAYHIT_WORDS = 24

_library = None      # False once looked for and not usable
_why = ""


def library_path() -> str | None:
    """The Embree 4 library embreex's wheel bundles (auditwheel / delvewheel / delocate
    put it beside the package under a mangled name), or None."""
    try:
        import embreex
    except ImportError:
        return None
    package = os.path.dirname(os.path.abspath(embreex.__file__))
    site = os.path.dirname(package)
    # Linux (auditwheel): site-packages/embreex.libs/libembree4-<hash>.so.4; Windows
    # (delvewheel --no-mangle embree4.dll): site-packages/embreex.libs/embree4.dll beside
    # tbb12.dll; macOS (delocate): embreex/.dylibs/libembree4.4.dylib.
    patterns = [os.path.join(site, "embreex.libs", "*embree4*"), os.path.join(package, "*embree4*"),
                os.path.join(package, ".dylibs", "*embree4*")]
    found = sorted(p for pattern in patterns for p in glob.glob(pattern)
                   if p.endswith((".dll", ".dylib")) or ".so" in os.path.basename(p))
    return found[0] if found else None


class _Library:
    """ctypes bindings of the calls used; every handle and pointer passes as a size_t."""

    def __init__(self, path: str):
        lib = ctypes.CDLL(path)
        P, U, I = ctypes.c_size_t, ctypes.c_uint, ctypes.c_int

        def bind(name, result, *args):
            fn = getattr(lib, name)
            fn.restype, fn.argtypes = result, list(args)
            return fn

        self.new_device = bind("rtcNewDevice", P, ctypes.c_char_p)
        self.device_property = bind("rtcGetDeviceProperty", ctypes.c_ssize_t, P, I)
        self.release_device = bind("rtcReleaseDevice", None, P)
        self.retain_device = bind("rtcRetainDevice", None, P)
        self.device_error = bind("rtcGetDeviceError", I, P)
        self.new_scene = bind("rtcNewScene", P, P)
        self.set_scene_flags = bind("rtcSetSceneFlags", None, P, I)
        self.commit_scene = bind("rtcCommitScene", None, P)
        self.release_scene = bind("rtcReleaseScene", None, P)
        self.retain_scene = bind("rtcRetainScene", None, P)
        self.new_geometry = bind("rtcNewGeometry", P, P, I)
        self.new_buffer = bind("rtcSetNewGeometryBuffer", P, P, I, U, I, P, P)
        self.set_instanced_scene = bind("rtcSetGeometryInstancedScene", None, P, P)
        self.set_transform = bind("rtcSetGeometryTransform", None, P, U, I, P)
        self.commit_geometry = bind("rtcCommitGeometry", None, P)
        self.attach_geometry_by_id = bind("rtcAttachGeometryByID", None, P, P, U)
        self.release_geometry = bind("rtcReleaseGeometry", None, P)
        self.intersect1 = bind("rtcIntersect1", None, P, P, P)
        self.occluded1 = bind("rtcOccluded1", None, P, P, P)


def library() -> _Library | None:
    """The bound library (loaded once), or None where it cannot be found or loaded
    (:func:`unavailable` says why)."""
    global _library, _why
    if _library is None:
        path = library_path()
        _library, _why = False, "embreex's wheel holds no Embree 4 library"
        if path:
            try:
                lib = _Library(path)
                device = lib.new_device(None)
                major = lib.device_property(device, DEVICE_PROPERTY_VERSION_MAJOR) if device else 0
                if device:
                    lib.release_device(device)
                if major == 4:
                    _library, _why = lib, ""
                else:
                    _why = f"{os.path.basename(path)} is not Embree 4 (version {major})"
            except (OSError, AttributeError) as ex:
                _why = f"{os.path.basename(path)} cannot be loaded ({ex})"
    return _library or None


def unavailable() -> str:
    """Why :func:`library` is None ('' where it loaded)."""
    library()
    return _why


class EmbreeError(RuntimeError):
    pass


class _DeviceScenes:
    """Embree scenes on one device (made here, or retained from another): made, filled and
    committed here, released together with the device by close() (or when collected)."""

    def _new_scene(self):
        scene = self.lib.new_scene(self.device)
        self.lib.set_scene_flags(scene, SCENE_FLAG_ROBUST)
        return scene

    def _add_triangles(self, scene, corners: np.ndarray, geom_id: int) -> None:
        """A triangle geometry of (T,3,3) corners, unshared (as embreex's TriangleMesh); the
        vertex buffer has one spare vertex (Embree reads vertices 16 bytes at a time)."""
        lib, n = self.lib, len(corners)
        g = lib.new_geometry(self.device, GEOMETRY_TRIANGLE)
        vertices = lib.new_buffer(g, BUFFER_VERTEX, 0, FORMAT_FLOAT3, 12, 3 * n + 1)
        indices = lib.new_buffer(g, BUFFER_INDEX, 0, FORMAT_UINT3, 12, n)
        if not vertices or not indices:
            lib.release_geometry(g)
            raise EmbreeError(f"Embree could not allocate the buffers of {n:,} triangles")
        # Both sources held by a name while they are copied: the address of a temporary
        # (np.arange(...).ctypes.data) outlives the array, whose freed memory the allocator
        # reuses at once (it corrupted the first triangles' indices).
        points = np.ascontiguousarray(corners, np.float32)
        corner_ids = np.arange(3 * n, dtype=np.uint32)
        ctypes.memmove(vertices, points.ctypes.data, 36 * n)
        ctypes.memmove(indices, corner_ids.ctypes.data, 12 * n)
        lib.commit_geometry(g)
        lib.attach_geometry_by_id(scene, g, geom_id)
        lib.release_geometry(g)

    def _commit(self, scene) -> None:
        self.lib.commit_scene(scene)
        error = self.lib.device_error(self.device)
        if error:
            raise EmbreeError(f"Embree error {error} while building the scene")

    def _held_scenes(self) -> list:
        """The scene handles this object holds a reference to (released by close)."""
        raise NotImplementedError

    def _forget_scenes(self) -> None:
        raise NotImplementedError

    def __del__(self):
        try:
            self.close()
        except Exception:      # interpreter shutdown: the library may be gone already
            pass

    def close(self) -> None:
        for scene in self._held_scenes():
            self.lib.release_scene(scene)
        self._forget_scenes()
        if self.device:
            self.lib.release_device(self.device)
            self.device = None


class InstancedScene(_DeviceScenes):
    """The Embree scene of a Geometry with ``instances`` (core.scene.Instances).

    ``reuse``: an earlier InstancedScene whose mesh BVHs are taken over (retained: Embree
    counts references) for the meshes of equal token (Instances.mesh_tokens), on its
    device; only the other meshes and the top-level scene of instances are built (the
    rendered viewport after an object moved)."""

    def __init__(self, geometry, lib: _Library, reuse: "InstancedScene | None" = None):
        inst = geometry.instances
        self.lib = lib
        self.scene = None
        kept = reuse.by_token if reuse is not None and reuse.device else {}
        if kept:
            self.device = reuse.device
            lib.retain_device(self.device)
        else:
            self.device = lib.new_device(None)
        if not self.device:
            raise EmbreeError("rtcNewDevice failed")
        self.meshes = []
        self.by_token: dict = {}
        self.meshes_built = 0
        tokens = inst.mesh_tokens if len(inst.mesh_tokens) == inst.meshes else (None,) * inst.meshes
        try:
            self.scene = self._new_scene()
            for local, token in zip(inst.local, tokens):
                mesh = kept.get(token) if token is not None else None
                if mesh is not None:
                    lib.retain_scene(mesh)
                else:
                    mesh = self._new_scene()
                    self._add_triangles(mesh, local, 0)
                    self._commit(mesh)
                    self.meshes_built += 1
                self.meshes.append(mesh)
                if token is not None:
                    self.by_token[token] = mesh
            # The flat rows (meshes placed once), as world-space triangles.
            self.flat_id = len(inst.mesh)      # geomID of the world-space triangles
            if geometry.flat_count:
                self._add_triangles(self.scene, geometry.vertices, self.flat_id)
            transforms = np.ascontiguousarray(inst.to_world[:, :3, :4], np.float32)
            # Five foreign calls per instance, 10k instances: the functions and addresses are
            # looked up once (a numpy row's .ctypes costs more than the calls themselves).
            new_geometry, set_instanced_scene = lib.new_geometry, lib.set_instanced_scene
            set_transform, commit_geometry = lib.set_transform, lib.commit_geometry
            attach, release = lib.attach_geometry_by_id, lib.release_geometry
            device, top, meshes = self.device, self.scene, self.meshes
            base, stride = transforms.ctypes.data, transforms.strides[0]
            for k, m in enumerate(inst.mesh.tolist()):
                g = new_geometry(device, GEOMETRY_INSTANCE)
                set_instanced_scene(g, meshes[m])
                set_transform(g, 0, FORMAT_FLOAT3X4_ROW_MAJOR, base + stride * k)
                commit_geometry(g)
                attach(top, g, k)
                release(g)
            self._commit(self.scene)
        except BaseException:
            self.close()
            raise
        self.first_row = np.ascontiguousarray(inst.first_row, np.int64)
        self.mirrored = np.ascontiguousarray(inst.mirrored, np.bool_)

    def intersect(self, origins, dirs, tfar, prim, t, u, v) -> None:
        intersect_rays(self.lib.intersect1, self.scene, origins, dirs, tfar, self.first_row, self.mirrored,
                       prim, t, u, v)

    def occluded(self, origins, dirs, tfar, blocked) -> None:
        occluded_rays(self.lib.occluded1, self.scene, origins, dirs, tfar, blocked)

    def _held_scenes(self) -> list:
        return self.meshes + ([self.scene] if self.scene else [])

    def _forget_scenes(self) -> None:
        self.meshes, self.by_token, self.scene = [], {}, None


class TriangleScenes(_DeviceScenes):
    """Separate Embree scenes of world-space triangles, one per corner set (None or an empty
    set gives no scene, handle 0): for queries that must see some triangles alone
    (core.subsurface's walks see only the surfaces of their own material).  ``handles`` are
    the scenes as uint64, for kernels that call rtcIntersect1 themselves."""

    def __init__(self, corner_sets, lib: _Library):
        self.lib = lib
        self.device = lib.new_device(None)
        if not self.device:
            raise EmbreeError("rtcNewDevice failed")
        self.scenes = []
        self.handles = np.zeros(len(corner_sets), np.uint64)
        try:
            for k, corners in enumerate(corner_sets):
                if corners is None or len(corners) == 0:
                    continue
                scene = self._new_scene()
                self.scenes.append(scene)
                self._add_triangles(scene, corners, 0)
                self._commit(scene)
                self.handles[k] = scene
        except BaseException:
            self.close()
            raise

    def _held_scenes(self) -> list:
        return list(self.scenes)

    def _forget_scenes(self) -> None:
        self.scenes = []
        self.handles[:] = 0


def warm_up() -> None:
    """Compile (or load) the ray kernels on no rays, with or without the library: a function
    pointer of their type that is never called stands in for rtcIntersect1 / rtcOccluded1
    (so the disk cache holds them and core.jit.cache_is_warm is right either way)."""
    never_called = ctypes.CFUNCTYPE(None, ctypes.c_size_t, ctypes.c_size_t, ctypes.c_size_t)(lambda *_: None)
    none3, none1 = np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
    ids = np.zeros(0, np.int64)
    intersect_rays(never_called, 0, none3, none3, none1, ids, np.zeros(0, np.bool_), ids.copy(),
                   none1.copy(), none1.copy(), none1.copy())
    occluded_rays(never_called, 0, none3, none3, none1, np.zeros(0, np.bool_))


@device
def set_ray(ray, ids, origins, dirs, tfar, i):
    """RTCRay i of the batch in ``ray`` (float32 words, ``ids`` their uint32 view): origin,
    tnear 0, direction, time 0, tfar, mask all, id 0, flags 0."""
    ray[0], ray[1], ray[2], ray[3] = origins[i, 0], origins[i, 1], origins[i, 2], 0.0
    ray[4], ray[5], ray[6], ray[7] = dirs[i, 0], dirs[i, 1], dirs[i, 2], 0.0
    ray[8] = tfar[i]
    ids[9], ids[10], ids[11] = INVALID_ID, 0, 0


@kernel
def intersect_rays(fn, scene, origins, dirs, tfar, first_row, mirrored, prim, t, u, v):
    """Closest hits (rtcIntersect1 per ray) as Geometry rows: prim -1 on a miss."""
    words = np.zeros(RAYHIT_WORDS + 4, np.float32)
    skip = ((16 - words.ctypes.data % 16) % 16) // 4
    ray = words[skip:skip + RAYHIT_WORDS]
    ids = ray.view(np.uint32)
    address = ray.ctypes.data
    for i in range(len(origins)):
        set_ray(ray, ids, origins, dirs, tfar, i)
        ids[17], ids[18], ids[19] = INVALID_ID, INVALID_ID, INVALID_ID
        fn(scene, address, 0)
        if ids[18] == INVALID_ID:
            prim[i], t[i], u[i], v[i] = -1, np.inf, 0.0, 0.0
            continue
        t[i] = ray[8]
        if ids[19] == INVALID_ID:                       # a flat row
            prim[i], u[i], v[i] = ids[17], ray[15], ray[16]
        else:
            k = ids[19]
            prim[i] = first_row[k] + ids[17]
            if mirrored[k]:                             # its corners 1 and 2 were swapped
                u[i], v[i] = ray[16], ray[15]
            else:
                u[i], v[i] = ray[15], ray[16]


@kernel
def occluded_rays(fn, scene, origins, dirs, tfar, blocked):
    """Whether anything lies on each ray short of tfar (rtcOccluded1: tfar turns -inf)."""
    words = np.zeros(16, np.float32)
    skip = ((16 - words.ctypes.data % 16) % 16) // 4
    ray = words[skip:skip + 12]
    ids = ray.view(np.uint32)
    address = ray.ctypes.data
    for i in range(len(origins)):
        set_ray(ray, ids, origins, dirs, tfar, i)
        fn(scene, address, 0)
        blocked[i] = ray[8] < 0.0
