"""Surface interaction and ray spawning as compiled kernels (core.accel and
core.integrators.common call them between Embree's ray batches)."""
from __future__ import annotations

import math

import numpy as np

from .jit import borrowed, device, kernel


@device
def frame(vertices, t):
    """Triangle t's unit geometric normal (from the winding: (v1 - v0) x (v2 - v0), zero for
    a degenerate one) and its area, in float64 from the float32 corners."""
    # np.float64, not float(): numba's float() of a float32 stays float32.
    x0, y0, z0 = np.float64(vertices[t, 0, 0]), np.float64(vertices[t, 0, 1]), np.float64(vertices[t, 0, 2])
    ax, ay, az = vertices[t, 1, 0] - x0, vertices[t, 1, 1] - y0, vertices[t, 1, 2] - z0
    bx, by, bz = vertices[t, 2, 0] - x0, vertices[t, 2, 1] - y0, vertices[t, 2, 2] - z0
    cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    length = math.sqrt(cx * cx + cy * cy + cz * cz)
    scale = length if length > 0.0 else 1.0
    return cx / scale, cy / scale, cz / scale, 0.5 * length


@device
def instance_row(tables, row):
    """(instance k, prototype row s) of a Geometry row past the flat ones (core.scene.Instances:
    instance k's rows start at first_row[k], ascending): a binary search over first_row."""
    first_row, proto_first = tables[0], tables[1]
    lo, hi = 0, len(first_row) - 1
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if first_row[mid] <= row:
            lo = mid
        else:
            hi = mid - 1
    return lo, proto_first[lo] + (row - first_row[lo])


@device
def placed_corners(tables, k, s, out):
    """Prototype triangle s placed by instance k into out[0] (float32): the arithmetic of
    :func:`place_instances`, so the corners are the flattened row's exactly."""
    M, mirrored, local = tables[2][k], tables[4][k], tables[5]
    for c in range(3):
        src = c if not mirrored or c == 0 else 3 - c
        x, y, z = np.float64(local[s, src, 0]), np.float64(local[s, src, 1]), np.float64(local[s, src, 2])
        for i in range(3):
            out[0, c, i] = M[i, 0] * x + M[i, 1] * y + M[i, 2] * z + M[i, 3]


@device
def placed_normal(N, nx, ny, nz):
    """A local shading normal placed by the normal matrix N (inv(A), applied in row form
    n inv(A)) and normalised; a zero normal stays zero (:func:`place_instances`)."""
    wx = nx * N[0, 0] + ny * N[1, 0] + nz * N[2, 0]
    wy = nx * N[0, 1] + ny * N[1, 1] + nz * N[2, 1]
    wz = nx * N[0, 2] + ny * N[1, 2] + nz * N[2, 2]
    length = math.sqrt(wx * wx + wy * wy + wz * wz)
    if length > 0.0:
        length = max(length, 1e-30)
        return wx / length, wy / length, wz / length
    return 0.0, 0.0, 0.0


@device
def placed_normals(tables, k, s, out):
    """Prototype triangle s's corner normals placed by instance k into out[0] (float32), as
    :func:`place_instances` writes them."""
    N, mirrored, local = tables[3][k], tables[4][k], tables[6]
    for c in range(3):
        src = c if not mirrored or c == 0 else 3 - c
        out[0, c, 0], out[0, c, 1], out[0, c, 2] = placed_normal(
            N, np.float64(local[s, src, 0]), np.float64(local[s, src, 1]), np.float64(local[s, src, 2]))


@device
def placed_attributes(tables, k, s, corners, normals, out):
    """The corner attributes of prototype triangle s placed by instance k (its corners and
    normals already placed) into out[0] (float32): the UV, and where out is wide enough
    core.scene's tangent frame (Geometry.surface_attributes' arithmetic, on these corners)."""
    mirrored, uvs = tables[4][k], tables[7]
    width = out.shape[2]
    for c in range(3):
        src = c if not mirrored or c == 0 else 3 - c
        out[0, c, 0], out[0, c, 1] = uvs[s, src, 0], uvs[s, src, 1]
    if width < 11:
        return
    d1x, d1y = np.float64(out[0, 1, 0]) - np.float64(out[0, 0, 0]), np.float64(out[0, 1, 1]) - np.float64(out[0, 0, 1])
    d2x, d2y = np.float64(out[0, 2, 0]) - np.float64(out[0, 0, 0]), np.float64(out[0, 2, 1]) - np.float64(out[0, 0, 1])
    det = d1x * d2y - d2x * d1y
    scale = max(abs(d1x), abs(d1y)) * max(abs(d2x), abs(d2y))
    ok = math.isfinite(det) and abs(det) > 1e-9 * max(scale, 1e-30) and scale > 0
    inv = 1.0 / det if ok else 0.0
    for i in range(3):
        e1 = np.float64(corners[0, 1, i]) - np.float64(corners[0, 0, i])
        e2 = np.float64(corners[0, 2, i]) - np.float64(corners[0, 0, i])
        dpdu = (d2y * e1 - d1y * e2) * inv
        dpdv = (d1x * e2 - d2x * e1) * inv
        for c in range(3):
            out[0, c, 2 + i] = dpdu
            out[0, c, 5 + i] = dpdv
            out[0, c, 8 + i] = normals[0, c, i]


@device
def shade(i, b0, b1, b2, verts, corner_normals, t, p, ng, ns):
    """Hit i on triangle t of ``verts``: point, geometric and interpolated shading normal."""
    g0, g1, g2, _ = frame(verts, t)
    ng[i, 0], ng[i, 1], ng[i, 2] = g0, g1, g2
    for k in range(3):
        p[i, k] = b0 * verts[t, 0, k] + b1 * verts[t, 1, k] + b2 * verts[t, 2, k]
    n0 = b0 * corner_normals[t, 0, 0] + b1 * corner_normals[t, 1, 0] + b2 * corner_normals[t, 2, 0]
    n1 = b0 * corner_normals[t, 0, 1] + b1 * corner_normals[t, 1, 1] + b2 * corner_normals[t, 2, 1]
    n2 = b0 * corner_normals[t, 0, 2] + b1 * corner_normals[t, 1, 2] + b2 * corner_normals[t, 2, 2]
    length = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    if length > 1e-12 and math.isfinite(n0) and math.isfinite(n1) and math.isfinite(n2):
        ns[i, 0], ns[i, 1], ns[i, 2] = n0 / length, n1 / length, n2 / length
    else:
        ns[i, 0], ns[i, 1], ns[i, 2] = g0, g1, g2


@device
def interpolate(i, b0, b1, b2, corner_attrs, t, attrs):
    for k in range(attrs.shape[1]):
        attrs[i, k] = b0 * corner_attrs[t, 0, k] + b1 * corner_attrs[t, 1, k] + b2 * corner_attrs[t, 2, k]


@kernel
def surface(prim, u, v, verts, corner_normals, material, corner_attrs, tables, p, ng, ns, mat, attrs):
    """Per hit (Geometry row prim, barycentrics u, v): the point p, the geometric normal ng
    (the triangle's frame), the shading normal ns interpolated from the corners (ng where
    that is degenerate or not finite), the material and the corner attributes (UVs, or
    core.scene's surface attributes) interpolated into ``attrs`` (width 0: none).  Rows past
    the flat ones (``verts`` .. ``corner_attrs``) are instances' (``tables``:
    core.scene.Instances.kernel_tables), placed here from their prototype."""
    verts, corner_normals, corner_attrs = borrowed(verts), borrowed(corner_normals), borrowed(corner_attrs)
    tables = borrowed(tables)
    p, ng, ns, attrs = borrowed(p), borrowed(ng), borrowed(ns), borrowed(attrs)
    width = attrs.shape[1]
    flat = verts.shape[0]
    placed_v = np.empty((1, 3, 3), np.float32)
    placed_n = np.empty((1, 3, 3), np.float32)
    placed_a = np.empty((1, 3, max(width, 2)), np.float32)
    for i in range(len(prim)):
        t = prim[i]
        b1, b2 = u[i], v[i]
        b0 = 1.0 - b1 - b2
        if t < flat:
            shade(i, b0, b1, b2, verts, corner_normals, t, p, ng, ns)
            mat[i] = material[t]
            interpolate(i, b0, b1, b2, corner_attrs, t, attrs)
        else:
            k, s = instance_row(tables, t)
            placed_corners(tables, k, s, placed_v)
            placed_normals(tables, k, s, placed_n)
            shade(i, b0, b1, b2, placed_v, placed_n, 0, p, ng, ns)
            mat[i] = tables[8][s]
            if width:
                placed_attributes(tables, k, s, placed_v, placed_n, placed_a)
                interpolate(i, b0, b1, b2, placed_a, 0, attrs)


@kernel
def triangle_frames(vertices, rows, tables, normal, area):
    """Per row r of ``rows`` (flat, or an instance's: ``tables`` as :func:`surface`'s):
    triangle r's unit geometric normal and area (:func:`frame`)."""
    placed = np.empty((1, 3, 3), np.float32)
    for i in range(len(rows)):
        r = rows[i]
        if r < vertices.shape[0]:
            normal[i, 0], normal[i, 1], normal[i, 2], area[i] = frame(vertices, r)
        else:
            k, s = instance_row(tables, r)
            placed_corners(tables, k, s, placed)
            normal[i, 0], normal[i, 1], normal[i, 2], area[i] = frame(placed, 0)


@kernel
def corners_of_rows(rows, vertices, tables, out):
    """World-space corners of Geometry rows (flat, or placed from an instance's prototype)."""
    placed = np.empty((1, 3, 3), np.float32)
    for i in range(len(rows)):
        r = rows[i]
        if r < vertices.shape[0]:
            out[i] = vertices[r]
        else:
            k, s = instance_row(tables, r)
            placed_corners(tables, k, s, placed)
            out[i] = placed[0]


@kernel
def instance_bounds(points, point_first, mesh, to_world, lo, hi):
    """Widen (lo, hi) by every placed corner with finite coordinates of every instance k,
    without writing the rows out: its mesh's distinct local corner points (``points`` rows
    point_first[m] .. point_first[m + 1] - 1, float32) through to_world[k], rounded to
    float32 as :func:`placed_corners` places them."""
    for k in range(len(mesh)):
        M = to_world[k]
        for q in range(point_first[mesh[k]], point_first[mesh[k] + 1]):
            x, y, z = np.float64(points[q, 0]), np.float64(points[q, 1]), np.float64(points[q, 2])
            wx = np.float32(M[0, 0] * x + M[0, 1] * y + M[0, 2] * z + M[0, 3])
            wy = np.float32(M[1, 0] * x + M[1, 1] * y + M[1, 2] * z + M[1, 3])
            wz = np.float32(M[2, 0] * x + M[2, 1] * y + M[2, 2] * z + M[2, 3])
            if math.isfinite(wx) and math.isfinite(wy) and math.isfinite(wz):
                lo[0], lo[1], lo[2] = min(lo[0], wx), min(lo[1], wy), min(lo[2], wz)
                hi[0], hi[1], hi[2] = max(hi[0], wx), max(hi[1], wy), max(hi[2], wz)


@kernel
def offset_scale(p, rel_offset, floor, out):
    """Distance to push a ray off a surface at p: rel_offset (|p|_inf + floor)."""
    for i in range(len(p)):
        out[i] = rel_offset * (max(abs(p[i, 0]), max(abs(p[i, 1]), abs(p[i, 2]))) + floor)


@device
def spawn_offset(p, ng, d, rel_offset, floor):
    """The signed distance along ng that moves a ray's origin off the surface at p, to the
    side d goes: rel_offset (|p|_inf + floor), float32-safe relative to the scene's scale."""
    side = 1.0 if d[0] * ng[0] + d[1] * ng[1] + d[2] * ng[2] >= 0.0 else -1.0
    return side * rel_offset * (max(abs(p[0]), max(abs(p[1]), abs(p[2]))) + floor)


@kernel
def spawn(p, ng, d, rel_offset, floor, out):
    """Origins for rays leaving p along d, offset to the side of ng that d goes."""
    for i in range(len(p)):
        s = spawn_offset((p[i, 0], p[i, 1], p[i, 2]), (ng[i, 0], ng[i, 1], ng[i, 2]), (d[i, 0], d[i, 1], d[i, 2]),
                         rel_offset, floor)
        for k in range(3):
            out[i, k] = p[i, k] + s * ng[i, k]


@kernel
def shadow_rays(p, ng, point_rows, w, dist, end, end_ng, to_surface, sample_rows, rel_offset, floor, origin,
                direction, tmax, ok):
    """The shadow rays of segments from surface points p (geometric normal ng), written as
    Embree's float32 batches.  Rows with ``to_surface`` end on another surface, at ``end``
    (normal end_ng): both ends are pushed off their surfaces towards each other, as spawned
    origins are, so a ray aimed at a surface point is not blocked by that surface where the
    two face each other at a grazing angle (its end would otherwise lie beyond the plane).
    The other rows leave along the unit w and stop short of distance ``dist`` (a lamp's
    surface, inf for the sun and the world) by the origin's own offset; ``ok`` is False
    where that leaves no segment (the light sample lies within the offset).  Ray i joins
    point point_rows[i] (of p, ng) to sample sample_rows[i] (of w, dist, end, end_ng,
    to_surface)."""
    for i in range(len(point_rows)):
        a = point_rows[i]
        j = sample_rows[i]
        pi = (p[a, 0], p[a, 1], p[a, 2])
        ni = (ng[a, 0], ng[a, 1], ng[a, 2])
        if to_surface[j]:
            to_q = (end[j, 0] - pi[0], end[j, 1] - pi[1], end[j, 2] - pi[2])
            length = math.sqrt(to_q[0] * to_q[0] + to_q[1] * to_q[1] + to_q[2] * to_q[2])
            div = max(length, 1e-300)
            wq = (to_q[0] / div, to_q[1] / div, to_q[2] / div)
            s = spawn_offset(pi, ni, wq, rel_offset, floor)
            o = (pi[0] + s * ni[0], pi[1] + s * ni[1], pi[2] + s * ni[2])
            qi = (end[j, 0], end[j, 1], end[j, 2])
            qn = (end_ng[j, 0], end_ng[j, 1], end_ng[j, 2])
            sq = spawn_offset(qi, qn, (-wq[0], -wq[1], -wq[2]), rel_offset, floor)
            e = (qi[0] + sq * qn[0], qi[1] + sq * qn[1], qi[2] + sq * qn[2])
            seg = (e[0] - o[0], e[1] - o[1], e[2] - o[2])
            seg_len = math.sqrt(seg[0] * seg[0] + seg[1] * seg[1] + seg[2] * seg[2])
            seg_div = seg_len if seg_len > 0.0 else 1.0
            for k in range(3):
                origin[i, k] = o[k]
                direction[i, k] = seg[k] / seg_div
            tmax[i] = seg_len if seg_len > 0.0 else 0.0
            ok[i] = True
        else:
            wj = (w[j, 0], w[j, 1], w[j, 2])
            s = spawn_offset(pi, ni, wj, rel_offset, floor)
            for k in range(3):
                origin[i, k] = pi[k] + s * ni[k]
                direction[i, k] = wj[k]
            d = dist[j]
            if math.isfinite(d):
                t = d * (1.0 - 1e-5) - abs(s)
                ok[i] = t > 0.0
                tmax[i] = min(t, 3.0e38) if t > 0.0 else 0.0
            else:
                ok[i] = True
                tmax[i] = 3.0e38


@kernel
def place_instances(vertices, normals, uvs, to_world, normal_matrix, mirrored, out_vertices, out_normals, out_uvs):
    """World-space copies of one mesh's triangles (local per-corner ``vertices``, shading
    ``normals``, ``uvs``) for every instance k, written into out_*[k * T + t]: points by
    the affine 4x4 ``to_world[k]``, normals by its inverse transpose (``normal_matrix[k]`` =
    inv(A), applied in row form n inv(A), then normalised; a zero normal stays zero).  A
    ``mirrored`` instance (negative determinant) has its winding flipped: corners 1 and 2
    swap, so the geometric normal (from the winding) keeps agreeing with the shading
    normals.  Arithmetic in float64 as the corners are read, rounded to out_*'s float32."""
    triangles = vertices.shape[0]
    for k in range(to_world.shape[0]):
        M, N = to_world[k], normal_matrix[k]
        for t in range(triangles):
            row = k * triangles + t
            for c in range(3):
                src = c if not mirrored[k] or c == 0 else 3 - c
                x, y, z = vertices[t, src, 0], vertices[t, src, 1], vertices[t, src, 2]
                for i in range(3):
                    out_vertices[row, c, i] = M[i, 0] * x + M[i, 1] * y + M[i, 2] * z + M[i, 3]
                out_normals[row, c, 0], out_normals[row, c, 1], out_normals[row, c, 2] = placed_normal(
                    N, normals[t, src, 0], normals[t, src, 1], normals[t, src, 2])
                out_uvs[row, c, 0], out_uvs[row, c, 1] = uvs[t, src, 0], uvs[t, src, 1]


@kernel
def linear_inverses(to_world, out):
    """out[k] = inverse of the linear part (upper-left 3x3) of the affine to_world[k], by the
    adjugate over the determinant (numpy's batched LAPACK inverse took 5 us per 3x3 matrix,
    50 ms for 10k instances at render start).  A singular matrix (an instance scaled to zero:
    its triangles have no area and are never hit) gets zeros rather than inf."""
    for k in range(to_world.shape[0]):
        M = to_world[k]
        c00 = M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1]
        c01 = M[1, 2] * M[2, 0] - M[1, 0] * M[2, 2]
        c02 = M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]
        det = M[0, 0] * c00 + M[0, 1] * c01 + M[0, 2] * c02
        if det == 0.0 or not math.isfinite(det):
            for i in range(3):
                for j in range(3):
                    out[k, i, j] = 0.0
            continue
        r = 1.0 / det
        out[k, 0, 0] = c00 * r
        out[k, 1, 0] = c01 * r
        out[k, 2, 0] = c02 * r
        out[k, 0, 1] = (M[0, 2] * M[2, 1] - M[0, 1] * M[2, 2]) * r
        out[k, 1, 1] = (M[0, 0] * M[2, 2] - M[0, 2] * M[2, 0]) * r
        out[k, 2, 1] = (M[0, 1] * M[2, 0] - M[0, 0] * M[2, 1]) * r
        out[k, 0, 2] = (M[0, 1] * M[1, 2] - M[0, 2] * M[1, 1]) * r
        out[k, 1, 2] = (M[0, 2] * M[1, 0] - M[0, 0] * M[1, 2]) * r
        out[k, 2, 2] = (M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]) * r


def inverse_linear_parts(to_world) -> np.ndarray:
    """(K,3,3) inverses of the linear parts of (K,4,4) (or (K,3,3)) matrices
    (:func:`linear_inverses`)."""
    to_world = np.ascontiguousarray(to_world, np.float64)
    out = np.empty((len(to_world), 3, 3))
    linear_inverses(to_world, out)
    return out
