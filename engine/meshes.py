"""Meshes and their instances: each evaluated mesh's local triangle arrays read once with
foreach_get, and every instance written into the world-space arrays by one compiled loop."""
from __future__ import annotations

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


def place_instances(entries: list, check_break=lambda: None) -> Geometry:
    """World-space Geometry of every instance of every mesh: ``entries`` holds per mesh its
    local arrays (mesh_arrays), its triangles' global material ids and its instances as
    [(4x4 matrix, pass_index), ...].  Each mesh was read once; the world-space arrays are
    allocated once at their final size and its instances are written straight into them by
    one compiled loop (core.geometry_kernels.place_instances: points by the matrix, normals
    by its inverse transpose, mirrored instances' winding flipped), without float64 or
    per-mesh intermediates to concatenate."""
    from ..core import geometry_kernels      # numba: loaded with the first render, not at registration
    counts = [len(e["material"]) * len(e["instances"]) for e in entries]
    total = int(sum(counts))
    geometry = Geometry(vertices=np.empty((total, 3, 3), np.float32), normals=np.empty((total, 3, 3), np.float32),
                        uvs=np.empty((total, 3, 2), np.float32), material=np.empty(total, np.int32),
                        object_index=np.empty(total, np.int32), uv_mapped=np.empty(total, bool))
    at = 0
    shared: list = []              # the meshes placed more than once, for core.embree
    for entry, count in zip(entries, counts):
        local, placed = entry["local"], entry["instances"]
        matrices = np.stack([m for m, _ in placed])
        linear = matrices[:, :3, :3]
        mirrored = np.linalg.det(linear) < 0
        rows = slice(at, at + count)
        geometry_kernels.place_instances(local["vertices"], local["normals"], local["uvs"], matrices,
                                         np.linalg.inv(linear), mirrored,
                                         geometry.vertices[rows], geometry.normals[rows], geometry.uvs[rows])
        triangles = len(entry["material"])
        if len(placed) > 1:
            shared.append((local["vertices"].astype(np.float32),          # float32 positions, exactly
                           at + triangles * np.arange(len(placed), dtype=np.int64), matrices, mirrored))
        geometry.material[rows].reshape(len(placed), triangles)[:] = entry["material"]
        geometry.object_index[rows].reshape(len(placed), triangles)[:] = \
            np.array([index for _, index in placed], np.int32)[:, None]
        geometry.uv_mapped[rows] = bool(local.get("uv_mapped", True))
        at += count
        check_break()
    if shared:
        geometry.instances = Instances(
            local=[corners for corners, _, _, _ in shared],
            mesh=np.concatenate([np.full(len(first), m, np.int32) for m, (_, first, _, _) in enumerate(shared)]),
            first_row=np.concatenate([first for _, first, _, _ in shared]),
            to_world=np.concatenate([matrices for _, _, matrices, _ in shared]),
            mirrored=np.concatenate([mirrored for _, _, _, mirrored in shared]))
    return geometry
