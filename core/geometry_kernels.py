"""Surface interaction and ray spawning as compiled kernels (core.accel and
core.integrators.common call them between Embree's ray batches)."""
from __future__ import annotations

import math

from .jit import kernel


@kernel
def surface(prim, u, v, verts, tri_normal, corner_normals, material, corner_attrs, p, ng, ns, mat, attrs):
    """Per hit (triangle prim, barycentrics u, v): the point p, the geometric normal ng,
    the shading normal ns interpolated from the corners (ng where that is degenerate or not
    finite), the material and the corner attributes (UVs, or core.scene's surface
    attributes) interpolated into ``attrs`` (width 0: none)."""
    width = attrs.shape[1]
    for i in range(len(prim)):
        t = prim[i]
        b1, b2 = u[i], v[i]
        b0 = 1.0 - b1 - b2
        for k in range(3):
            p[i, k] = b0 * verts[t, 0, k] + b1 * verts[t, 1, k] + b2 * verts[t, 2, k]
            ng[i, k] = tri_normal[t, k]
        n0 = b0 * corner_normals[t, 0, 0] + b1 * corner_normals[t, 1, 0] + b2 * corner_normals[t, 2, 0]
        n1 = b0 * corner_normals[t, 0, 1] + b1 * corner_normals[t, 1, 1] + b2 * corner_normals[t, 2, 1]
        n2 = b0 * corner_normals[t, 0, 2] + b1 * corner_normals[t, 1, 2] + b2 * corner_normals[t, 2, 2]
        length = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        if length > 1e-12 and math.isfinite(n0) and math.isfinite(n1) and math.isfinite(n2):
            ns[i, 0], ns[i, 1], ns[i, 2] = n0 / length, n1 / length, n2 / length
        else:
            ns[i, 0], ns[i, 1], ns[i, 2] = tri_normal[t, 0], tri_normal[t, 1], tri_normal[t, 2]
        mat[i] = material[t]
        for k in range(width):
            attrs[i, k] = b0 * corner_attrs[t, 0, k] + b1 * corner_attrs[t, 1, k] + b2 * corner_attrs[t, 2, k]


@kernel
def offset_scale(p, rel_offset, floor, out):
    """Distance to push a ray off a surface at p: rel_offset (|p|_inf + floor)."""
    for i in range(len(p)):
        out[i] = rel_offset * (max(abs(p[i, 0]), max(abs(p[i, 1]), abs(p[i, 2]))) + floor)


@kernel
def spawn(p, ng, d, rel_offset, floor, out):
    """Origins for rays leaving p along d, offset to the side of ng that d goes."""
    for i in range(len(p)):
        side = 1.0 if d[i, 0] * ng[i, 0] + d[i, 1] * ng[i, 1] + d[i, 2] * ng[i, 2] >= 0.0 else -1.0
        s = side * rel_offset * (max(abs(p[i, 0]), max(abs(p[i, 1]), abs(p[i, 2]))) + floor)
        for k in range(3):
            out[i, k] = p[i, k] + s * ng[i, k]
