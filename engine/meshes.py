"""Meshes and their instances: each evaluated mesh's local triangle arrays read once with
foreach_get; a mesh placed once written into the world-space arrays by one compiled loop, a
mesh placed more than once kept once with its instances' transforms."""
from __future__ import annotations

import itertools

import numpy as np

from ..core.scene import Geometry, Instances

def mesh_arrays(me) -> dict:
    """Local-space per-corner triangle arrays of a Mesh, with numpy foreach_get only."""
    nv, nl = len(me.vertices), len(me.loops)
    nt = len(me.loop_triangles)
    co = np.empty(nv * 3, np.float32)
    me.vertices.foreach_get("co", co)
    tri_v = np.empty(nt * 3, np.int32)
    me.loop_triangles.foreach_get("vertices", tri_v)
    tri_l = np.empty(nt * 3, np.int32)
    me.loop_triangles.foreach_get("loops", tri_l)
    mat_idx = np.empty(nt, np.int32)
    me.loop_triangles.foreach_get("material_index", mat_idx)
    normals = np.empty(nl * 3, np.float32)
    if hasattr(me, "corner_normals"):
        me.corner_normals.foreach_get("vector", normals)
    else:  # Blender < 4.1 (not supported by the manifest, kept for robustness)
        me.calc_normals_split()
        me.loops.foreach_get("normal", normals)
    uv_layer = me.uv_layers.active
    if uv_layer is not None and nl:
        uv = np.empty(nl * 2, np.float32)
        uv_layer.uv.foreach_get("vector", uv)
        uvs = uv.reshape(nl, 2)[tri_l].reshape(nt, 3, 2)
    else:
        uvs = np.zeros((nt, 3, 2), np.float32)
    co = co.reshape(nv, 3)
    return {
        "vertices": co[tri_v].reshape(nt, 3, 3).astype(np.float64),
        "normals": normals.reshape(nl, 3)[tri_l].reshape(nt, 3, 3).astype(np.float64),
        "uvs": uvs,
        "material_index": mat_idx,
        "uv_mapped": uv_layer is not None,
    }


def place_instances(entries: list, check_break=lambda: None, share_all: bool = False) -> Geometry:
    """The Geometry of every instance of every mesh: ``entries`` holds per mesh its local
    arrays (mesh_arrays), its triangles' global material ids and its instances as
    [(4x4 matrix, pass_index), ...].  Each mesh was read once.  A mesh placed once is written
    in world space, straight into the flat rows allocated once at their final size, by one
    compiled loop (core.geometry_kernels.place_instances: points by the matrix, normals by
    its inverse transpose, mirrored instances' winding flipped), without float64 or per-mesh
    intermediates to concatenate.  A mesh placed more than once is kept once, in local space,
    with its instances' transforms (core.scene.Instances): the readers place its triangles
    where they read them.  ``share_all``: every mesh is kept once with its transforms, also
    those placed once (the rendered viewport's, so that moving an object moves an Embree
    instance and rebuilds no mesh's BVH)."""
    from ..core import geometry_kernels      # numba: loaded with the first render, not at registration
    single = [] if share_all else [e for e in entries if len(e["instances"]) == 1]
    shared = entries if share_all else [e for e in entries if len(e["instances"]) > 1]
    total = int(sum(len(e["material"]) for e in single))
    geometry = Geometry(vertices=np.empty((total, 3, 3), np.float32), normals=np.empty((total, 3, 3), np.float32),
                        uvs=np.empty((total, 3, 2), np.float32), material=np.empty(total, np.int32),
                        object_index=np.empty(total, np.int32), uv_mapped=np.empty(total, bool))
    at = 0
    for entry in single:
        local, placed = entry["local"], entry["instances"]
        matrices = np.stack([m for m, _ in placed])
        linear = matrices[:, :3, :3]
        count = len(entry["material"])
        rows = slice(at, at + count)
        geometry_kernels.place_instances(local["vertices"], local["normals"], local["uvs"], matrices,
                                         geometry_kernels.inverse_linear_parts(matrices), np.linalg.det(linear) < 0,
                                         geometry.vertices[rows], geometry.normals[rows], geometry.uvs[rows])
        geometry.material[rows] = entry["material"]
        geometry.object_index[rows] = placed[0][1]
        geometry.uv_mapped[rows] = bool(local.get("uv_mapped", True))
        at += count
        check_break()
    if shared:
        geometry.instances = Instances.of_meshes(
            [dict(vertices=e["local"]["vertices"], normals=e["local"]["normals"], uvs=e["local"]["uvs"],
                  material=e["material"], uv_mapped=e["local"].get("uv_mapped", True),
                  token=e["local"].get("token")) for e in shared],
            [e["instances"] for e in shared], first_row=total)
        check_break()
    return geometry


# Tokens of the meshes read through a MeshCache: unique in the process, never reused.
_TOKENS = itertools.count(1)


class MeshCache:
    """What one export read of the meshes, for the next export of the same scene (the
    rendered viewport's, after an edit): each mesh's local arrays (mesh_arrays) and the
    Geometry placed from them.

    A mesh is read again only when the depsgraph reports its object's or its data's geometry
    as updated (:meth:`forget_updated`, called with the depsgraph before the export) or when
    its vertex or face count differs from the one read.  An export that places the same
    meshes with the same materials at the same matrices (a lamp, the world or a material
    edited) hands back the previous Geometry object itself, so the Embree scene built over it
    is kept too (core.accel.AcceleratorCache).  Every mesh is placed as an instance, with a
    token per read (core.scene.Instances.mesh_tokens), so an export that moves an object
    builds Embree's top-level scene alone and keeps every mesh's BVH."""

    def __init__(self):
        self._local: dict = {}        # mesh key -> (local arrays, vertex count, face count)
        self._owners: dict = {}       # original object / mesh pointer -> mesh keys read for it
        self._placement = None        # the last Geometry's placement (meshes, materials, matrices)
        self._geometry = None
        self.reads = 0                # meshes read (mesh_arrays) through this cache

    def forget_updated(self, depsgraph) -> None:
        """Drop the meshes whose object or data the depsgraph's updates say changed shape."""
        for update in depsgraph.updates:
            if not update.is_updated_geometry:
                continue
            data = update.id
            original = getattr(data, "original", None) or data
            for key in self._owners.pop(original.as_pointer(), ()):
                self._local.pop(key, None)

    def local(self, key, ob, read) -> dict | None:
        """The local arrays of the mesh ``key`` of evaluated object ``ob``: the ones read
        before if still valid, else ``read()``'s (None: nothing to read)."""
        data = ob.data
        counts = (len(data.vertices), len(data.polygons))
        cached = self._local.get(key)
        if cached is not None and cached[1] == counts:
            return cached[0]
        local = read()
        self.reads += 1
        if local is None:
            return None
        local["token"] = next(_TOKENS)       # names this read's triangles (core.scene.Instances)
        self._local[key] = (local, counts)
        for owner in (ob.original or ob, data.original or data):
            self._owners.setdefault(owner.as_pointer(), set()).add(key)
        return local

    def geometry(self, entries: list, place) -> Geometry:
        """``place(entries)``'s Geometry, or the previous one when ``entries`` (per mesh its
        local arrays, global materials and instances, as place_instances takes them) place
        the same meshes, materials and matrices as last time."""
        # The local arrays are compared as objects (held here, so a re-read mesh is never
        # mistaken for the one before it), the rest by value.
        placement = [(e["local"], e["material"].tobytes(), np.stack([m for m, _ in e["instances"]]).tobytes(),
                      tuple(i for _, i in e["instances"])) for e in entries]
        previous = self._placement
        same = (self._geometry is not None and len(placement) == len(previous)
                and all(a[0] is b[0] and a[1:] == b[1:] for a, b in zip(placement, previous)))
        if not same:
            self._geometry, self._placement = place(entries), placement
        return self._geometry

    def scene_made(self, geometry: Geometry) -> None:
        """The Geometry the export's core Scene holds: what it made of the one placed here
        (core.scene.Scene widens the UVs for materials that need surface attributes and
        writes emissive instances out), returned next time in its place.  Doing that again is
        a no-op, so the Geometry, and the Embree scene over it, stays the same object."""
        self._geometry = geometry
