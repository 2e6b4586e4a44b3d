"""Meshes and their instances: each evaluated mesh's local triangle arrays read once with
foreach_get; a mesh placed once written into the world-space arrays by one compiled loop, a
mesh placed more than once kept once with its instances' transforms."""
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
    """The Geometry of every instance of every mesh: ``entries`` holds per mesh its local
    arrays (mesh_arrays), its triangles' global material ids and its instances as
    [(4x4 matrix, pass_index), ...].  Each mesh was read once.  A mesh placed once is written
    in world space, straight into the flat rows allocated once at their final size, by one
    compiled loop (core.geometry_kernels.place_instances: points by the matrix, normals by
    its inverse transpose, mirrored instances' winding flipped), without float64 or per-mesh
    intermediates to concatenate.  A mesh placed more than once is kept once, in local space,
    with its instances' transforms (core.scene.Instances): the readers place its triangles
    where they read them."""
    from ..core import geometry_kernels      # numba: loaded with the first render, not at registration
    single = [e for e in entries if len(e["instances"]) == 1]
    shared = [e for e in entries if len(e["instances"]) > 1]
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
                  material=e["material"], uv_mapped=e["local"].get("uv_mapped", True)) for e in shared],
            [e["instances"] for e in shared], first_row=total)
        check_break()
    return geometry
