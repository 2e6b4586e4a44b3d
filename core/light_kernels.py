"""Light sampling as compiled kernels, one receiving point at a time.

core.lights packs every lamp into one row of parameters (the columns below) and hands
these kernels its emitter table (selection cdf, kind, index), the emissive triangles and
the world colour; the model and its references are in core.lights' docstring.  An
environment map is importance-sampled from the tables core.lights.EnvironmentMap builds
(sample_environment, after the emitter choice).
"""
from __future__ import annotations

import math

import numpy as np

from .bsdf_kernels import vdot, vec
from .jit import borrowed, device, kernel, row_layout
from .texture_kernels import texture_rgb
from .warp_kernels import (concentric_disk, frame, orthonormal_basis, uniform_cone, uniform_sphere,
                           uniform_triangle)
from .scene import AREA_ELLIPSE, LIGHT_AREA, LIGHT_POINT, LIGHT_SPOT, LIGHT_SUN

KIND_LAMP, KIND_TRIANGLE, KIND_WORLD = 0, 1, 2          # the emitter kinds of core.lights' table

_NAMES = [("KIND", 1), ("POSITION", 3), ("DIRECTION", 3), ("RADIUS", 1), ("SPOT_HALF_ANGLE", 1), ("SPOT_BLEND", 1),
          ("INTENSITY", 3), ("RADIANCE", 3), ("SPHERE", 1), ("DISK", 1), ("DELTA", 1), ("SUN_COS", 1), ("SHAPE", 1),
          ("AXIS_U", 3), ("AXIS_V", 3), ("AREA", 1), ("AREA_NORMAL", 3)]
COLUMNS, WIDTH = row_layout(_NAMES)
(KIND, POSITION, DIRECTION, RADIUS, SPOT_HALF_ANGLE, SPOT_BLEND, INTENSITY, RADIANCE, SPHERE, DISK, DELTA, SUN_COS,
 SHAPE, AXIS_U, AXIS_V, AREA, AREA_NORMAL) = (COLUMNS[n][0] for n, _ in _NAMES)


@device
def spot_mask(r, to_x):
    """Blender's spot cone with smoothstep blend for the unit direction lamp -> x; 1 for
    other lamps."""
    if r[KIND] != LIGHT_SPOT:
        return 1.0
    cos_a = vdot(to_x, vec(r, DIRECTION))
    cos_half = math.cos(r[SPOT_HALF_ANGLE])
    width = (1.0 - cos_half) * r[SPOT_BLEND]
    if width > 0.0:
        t = (cos_a - cos_half) / width
    else:
        t = 1.0 if cos_a > cos_half else 0.0
    t = min(max(t, 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


@device
def disk_pdf(r, x, w):
    """Solid-angle pdf (without selection) of the direction w on the Soft Falloff disk seen
    from x: d^2 / (pi r^2 cos^3) (core.lights.LightSet.disk_pdf)."""
    to_c = (r[POSITION] - x[0], r[POSITION + 1] - x[1], r[POSITION + 2] - x[2])
    d2 = vdot(to_c, to_c)
    d = math.sqrt(d2)
    cos = vdot(w, to_c) / (d if d > 0.0 else 1.0)
    r2 = r[RADIUS] * r[RADIUS]
    if not (cos > 0.0 and r2 > 0.0 and d > 0.0):
        return 0.0
    return d2 / max(math.pi * r2 * cos ** 3, 1e-300)


@kernel
def spot_masks(lamps, lamp, to_x, out):
    for i in range(len(lamp)):
        out[i] = spot_mask(lamps[lamp[i]], (to_x[i, 0], to_x[i, 1], to_x[i, 2]))


@kernel
def disk_pdfs(lamps, lamp, x, w, out):
    for i in range(len(lamp)):
        out[i] = disk_pdf(lamps[lamp[i]], (x[i, 0], x[i, 1], x[i, 2]), (w[i, 0], w[i, 1], w[i, 2]))


@device
def sample_lamp(r, x, u1, u2):
    """Direction, distance, radiance (3), solid-angle pdf (delta: 1) of a lamp sample from x."""
    kind = r[KIND]
    w = (0.0, 0.0, 1.0)
    dist = math.inf
    l0 = l1 = l2 = 0.0
    pdf = 0.0
    if kind == LIGHT_POINT or kind == LIGHT_SPOT:
        to_c = (r[POSITION] - x[0], r[POSITION + 1] - x[1], r[POSITION + 2] - x[2])
        dc = math.sqrt(vdot(to_c, to_c))
        sd = dc if dc > 0.0 else 1.0
        axis = (to_c[0] / sd, to_c[1] / sd, to_c[2] / sd)
        rad = r[RADIUS]
        sphere = r[SPHERE] > 0.0
        disk = r[DISK] > 0.0
        t, s = orthonormal_basis(axis)
        if sphere:
            # Uniform over the cone the sphere subtends from x.
            inside = dc <= rad
            if inside:
                cos_max = -1.0
            else:
                cos_max = math.sqrt(max(0.0, 1.0 - (rad / sd) ** 2))
            w = frame(uniform_cone(u1, u2, cos_max), t, s, axis)
            # Distance along w to the sphere's near surface.
            b = vdot(w, to_c)
            disc = math.sqrt(max(b * b - (dc * dc - rad * rad), 0.0))
            dist = max(b + disc if inside else b - disc, 0.0)
            pdf = 1.0 / (2.0 * math.pi * max(1.0 - cos_max, 1e-12))
        elif disk:
            # Soft Falloff: uniform on the disk through the centre facing x (Cycles' point.h).
            px, py = concentric_disk(u1, u2)
            to_y = (to_c[0] + rad * (px * t[0] + py * s[0]), to_c[1] + rad * (px * t[1] + py * s[1]),
                    to_c[2] + rad * (px * t[2] + py * s[2]))
            ty = math.sqrt(vdot(to_y, to_y))
            st = ty if ty > 0.0 else 1.0
            w = (to_y[0] / st, to_y[1] / st, to_y[2] / st)
            dist = ty
            pdf = disk_pdf(r, x, w)
        else:
            w = axis
            dist = dc
            pdf = 1.0
        # As Cycles: the cone is tested along the sampled ray (for a sized spot too).
        mask = spot_mask(r, (-w[0], -w[1], -w[2]))
        if dc > 0.0:
            if sphere or disk:
                l0, l1, l2 = r[RADIANCE] * mask, r[RADIANCE + 1] * mask, r[RADIANCE + 2] * mask
            else:
                k = mask / max(dc * dc, 1e-300)
                l0, l1, l2 = r[INTENSITY] * k, r[INTENSITY + 1] * k, r[INTENSITY + 2] * k
    elif kind == LIGHT_SUN:
        dn = vec(r, DIRECTION)
        ln = math.sqrt(vdot(dn, dn))
        ln = ln if ln > 0.0 else 1.0
        to_sun = (-dn[0] / ln, -dn[1] / ln, -dn[2] / ln)
        cos_max = r[SUN_COS]
        if r[DELTA] > 0.0:
            w = to_sun
            pdf = 1.0
        else:
            t, s = orthonormal_basis(to_sun)
            w = frame(uniform_cone(u1, u2, cos_max), t, s, to_sun)
            pdf = 1.0 / (2.0 * math.pi * max(1.0 - cos_max, 1e-12))
        l0, l1, l2 = r[RADIANCE], r[RADIANCE + 1], r[RADIANCE + 2]
    elif kind == LIGHT_AREA:
        if r[SHAPE] == AREA_ELLIPSE:
            a0, a1 = concentric_disk(u1, u2)
        else:
            a0, a1 = 2.0 * u1 - 1.0, 2.0 * u2 - 1.0
        d = (r[POSITION] + a0 * r[AXIS_U] + a1 * r[AXIS_V] - x[0],
             r[POSITION + 1] + a0 * r[AXIS_U + 1] + a1 * r[AXIS_V + 1] - x[1],
             r[POSITION + 2] + a0 * r[AXIS_U + 2] + a1 * r[AXIS_V + 2] - x[2])
        d2 = vdot(d, d)
        dist = math.sqrt(d2)
        sd = dist if dist > 0.0 else 1.0
        w = (d[0] / sd, d[1] / sd, d[2] / sd)
        cos_l = -vdot(w, vec(r, AREA_NORMAL))
        if cos_l > 1e-8 and r[AREA] > 0.0:
            l0, l1, l2 = r[RADIANCE], r[RADIANCE + 1], r[RADIANCE + 2]
            pdf = d2 / max(r[AREA] * cos_l, 1e-300)
    return w, dist, l0, l1, l2, pdf


@kernel
def sample_lights(x, u, cdf, prob, kind, index, lamps, tri_v, emitter_normal, emitter_area, emitter_emission, world,
                  has_env, env_rows, wi, dist, radiance, pdf, delta, emitter):
    """One emitter sample per point x with u (N,3): emitter chosen by power (u0), then a
    point or direction on it (u1, u2); a triangle emitter's normal, area and radiance are
    its rows of ``emitter_normal``, ``emitter_area`` and ``emitter_emission``.  Outputs filled; pdf includes the selection.  Rows
    that pick the world while an environment map is set are only marked (env_rows) and
    keep pdf 0, for core.lights to sample the map."""
    lamps, tri_v, cdf = borrowed(lamps), borrowed(tri_v), borrowed(cdf)
    world_uniform = 1.0 / (4.0 * math.pi)
    for i in range(len(x)):
        e = min(np.searchsorted(cdf, u[i, 0], side="right"), len(cdf) - 1)
        emitter[i] = e
        xi = (x[i, 0], x[i, 1], x[i, 2])
        u1, u2 = u[i, 1], u[i, 2]
        k = kind[e]
        w = (0.0, 0.0, 1.0)
        d = math.inf
        l0 = l1 = l2 = 0.0
        p = 0.0
        is_delta = False
        env_rows[i] = False
        if k == KIND_LAMP:
            lamp = lamps[index[e]]
            w, d, l0, l1, l2, p = sample_lamp(lamp, xi, u1, u2)
            is_delta = lamp[DELTA] > 0.0
        elif k == KIND_TRIANGLE:
            tri = index[e]
            b1, b2 = uniform_triangle(u1, u2)
            b0 = 1.0 - b1 - b2
            dv = (b0 * tri_v[tri, 0, 0] + b1 * tri_v[tri, 1, 0] + b2 * tri_v[tri, 2, 0] - xi[0],
                  b0 * tri_v[tri, 0, 1] + b1 * tri_v[tri, 1, 1] + b2 * tri_v[tri, 2, 1] - xi[1],
                  b0 * tri_v[tri, 0, 2] + b1 * tri_v[tri, 1, 2] + b2 * tri_v[tri, 2, 2] - xi[2])
            d2 = vdot(dv, dv)
            d = math.sqrt(d2)
            sd = d if d > 0.0 else 1.0
            w = (dv[0] / sd, dv[1] / sd, dv[2] / sd)
            cos_l = abs(w[0] * emitter_normal[e, 0] + w[1] * emitter_normal[e, 1] + w[2] * emitter_normal[e, 2])
            if cos_l > 1e-8 and d > 0.0:
                l0, l1, l2 = emitter_emission[e, 0], emitter_emission[e, 1], emitter_emission[e, 2]
                p = d2 / max(emitter_area[e] * cos_l, 1e-300)
        elif not has_env:
            w = uniform_sphere(u1, u2)
            l0, l1, l2 = world[0], world[1], world[2]
            p = world_uniform
        else:
            env_rows[i] = True
        wi[i, 0], wi[i, 1], wi[i, 2] = w[0], w[1], w[2]
        dist[i] = d
        radiance[i, 0], radiance[i, 1], radiance[i, 2] = l0, l1, l2
        pdf[i] = p * prob[e]
        delta[i] = is_delta


@device
def lamp_hit_distance(r, o, d, t_best):
    """Distance along the unit ray (o, d) to lamp row r's emitting surface when it is nearer
    than t_best, else -1: an area lamp's rectangle or ellipse from its emitting side, a
    sized lamp's sphere (the far side when o is inside), or its Soft Falloff disk through
    the centre facing o (Cycles' point.h: ray_disk_intersect with the disk normal towards
    the ray's origin, so |hit - centre|^2 = t^2 - d^2 at t = d^2 / (d cos)).  Point lamps
    without a radius and suns have no surface here."""
    kind = r[KIND]
    if kind == LIGHT_AREA and r[AREA] > 0.0:
        nrm = vec(r, AREA_NORMAL)
        den = vdot(d, nrm)
        if not den < -1e-12:
            return -1.0
        to_c = (r[POSITION] - o[0], r[POSITION + 1] - o[1], r[POSITION + 2] - o[2])
        t = vdot(to_c, nrm) / den
        if not (t > 0.0 and t < t_best):
            return -1.0
        q = (o[0] + d[0] * t - r[POSITION], o[1] + d[1] * t - r[POSITION + 1], o[2] + d[2] * t - r[POSITION + 2])
        au, av = vec(r, AXIS_U), vec(r, AXIS_V)
        a = vdot(q, au) / vdot(au, au)
        b = vdot(q, av) / vdot(av, av)
        if r[SHAPE] == AREA_ELLIPSE:
            inside = a * a + b * b <= 1.0
        else:
            inside = abs(a) <= 1.0 and abs(b) <= 1.0
        return t if inside else -1.0
    if r[SPHERE] > 0.0:
        oc = (o[0] - r[POSITION], o[1] - r[POSITION + 1], o[2] - r[POSITION + 2])
        b = vdot(d, oc)
        disc = b * b - (vdot(oc, oc) - r[RADIUS] * r[RADIUS])
        if not disc > 0.0:
            return -1.0
        sq = math.sqrt(disc)
        t = -b - sq
        if not t > 0.0:
            t = -b + sq
        return t if (t > 0.0 and t < t_best) else -1.0
    if r[DISK] > 0.0:
        to_c = (r[POSITION] - o[0], r[POSITION + 1] - o[1], r[POSITION + 2] - o[2])
        d2 = vdot(to_c, to_c)
        along = vdot(d, to_c)
        if not along > 0.0:
            return -1.0
        t = d2 / along
        return t if (t * t - d2 <= r[RADIUS] * r[RADIUS] and t < t_best) else -1.0
    return -1.0


@kernel
def intersect_lamps(lamps, lamp_prob, o, d, tmax, best, best_t, radiance, pdf):
    """Nearest lamp surface along each ray closer than tmax (lamp_hit_distance), its
    radiance towards the ray (a spot's cone tested along the ray, as light sampling does)
    and the solid-angle pdf, with the lamp's selection probability, with which light
    sampling from o picks that direction: t^2 / (A cos) on an area lamp, the cone's
    1 / (2 pi (1 - cos_max)) on a sphere, disk_pdf on a Soft Falloff disk.  Rays without a
    lamp get best -1, best_t tmax, radiance and pdf 0."""
    lamps = borrowed(lamps)
    for i in range(len(o)):
        oi = (o[i, 0], o[i, 1], o[i, 2])
        di = (d[i, 0], d[i, 1], d[i, 2])
        b = -1
        t_best = tmax[i]
        for li in range(len(lamps)):
            t = lamp_hit_distance(lamps[li], oi, di, t_best)
            if t >= 0.0:
                b, t_best = li, t
        best[i] = b
        best_t[i] = t_best
        radiance[i, 0] = radiance[i, 1] = radiance[i, 2] = 0.0
        pdf[i] = 0.0
        if b < 0:
            continue
        r = lamps[b]
        if r[KIND] == LIGHT_AREA:
            mask = 1.0
            cos_l = abs(vdot(di, vec(r, AREA_NORMAL)))
            p = t_best * t_best / max(r[AREA] * cos_l, 1e-300)
        else:
            mask = spot_mask(r, (-di[0], -di[1], -di[2]))
            if r[DISK] > 0.0:
                p = disk_pdf(r, oi, di)
            else:
                to_c = (r[POSITION] - oi[0], r[POSITION + 1] - oi[1], r[POSITION + 2] - oi[2])
                dc = math.sqrt(vdot(to_c, to_c))
                rad = r[RADIUS]
                if dc <= rad:
                    cos_max = -1.0
                else:
                    cos_max = math.sqrt(max(0.0, 1.0 - (rad / max(dc, 1e-300)) ** 2))
                p = 1.0 / (2.0 * math.pi * max(1.0 - cos_max, 1e-12))
        for k in range(3):
            radiance[i, k] = r[RADIANCE + k] * mask
        pdf[i] = lamp_prob[b] * p


# -- the world's environment map (core.lights.EnvironmentMap) -----------------------------------
@device
def equirect_uv(dx, dy, dz):
    """Cycles' equirectangular mapping of a direction: u = 0.5 - atan2(y, x) / (2 pi) in
    [0, 1), v = 1 - acos(z) / pi (1 at the zenith); also z of the unit direction."""
    n = math.sqrt(dx * dx + dy * dy + dz * dz)
    if n > 0.0:
        dx, dy, dz = dx / n, dy / n, dz / n
    u = (0.5 - math.atan2(dy, dx) / (2.0 * math.pi)) % 1.0
    v = 1.0 - math.acos(min(max(dz, -1.0), 1.0)) / math.pi
    return u, min(max(v, 0.0), 1.0), dz


@device
def upper_bound(cdf, x):
    """The number of entries of the non-decreasing ``cdf`` that are <= x (numpy's
    searchsorted(cdf, x, side="right")), by bisection."""
    lo, hi = 0, len(cdf)
    while lo < hi:
        mid = (lo + hi) // 2
        if cdf[mid] <= x:
            lo = mid + 1
        else:
            hi = mid
    return lo


@device
def texel_pdf(texel_p, j, i, sin_t):
    """Solid-angle pdf of directions in texel (i, j) sampled uniformly in (u, v):
    p_texel W H / (2 pi^2 sin(theta)); 0 at the poles."""
    if sin_t <= 1e-12:
        return 0.0
    h, w = texel_p.shape[0], texel_p.shape[1]
    return texel_p[j, i] * w * h / (2.0 * math.pi * math.pi * sin_t)


@kernel
def environment_radiance(pixels, wrap, closest, d, out):
    """out[i] = the environment's radiance towards -d[i] (d leaving the scene): the texture
    at the direction's (u, v), v kept half a texel from the poles (no wrap across them)."""
    pixels = borrowed(pixels)
    half = 0.5 / pixels.shape[0]
    for i in range(len(d)):
        u, v, _ = equirect_uv(d[i, 0], d[i, 1], d[i, 2])
        v = min(max(v, half), 1.0 - half)
        out[i, 0], out[i, 1], out[i, 2] = texture_rgb(pixels, u, v, wrap, closest)


@kernel
def environment_pdf(texel_p, d, out):
    """out[i] = the solid-angle pdf with which sample_environment picks direction d[i]."""
    texel_p = borrowed(texel_p)
    h, w = texel_p.shape[0], texel_p.shape[1]
    for i in range(len(d)):
        u, v, z = equirect_uv(d[i, 0], d[i, 1], d[i, 2])
        col = min(int(u * w), w - 1)
        row = min(int(v * h), h - 1)
        out[i] = texel_pdf(texel_p, row, col, math.sqrt(max(0.0, 1.0 - z * z)))


@kernel
def sample_environment(row_cdf, row_p, col_cdf, texel_p, u2, d_out, pdf_out):
    """Directions d_out (N,3) and their solid-angle pdfs from uniform numbers u2 (N,2): a
    texel row by its marginal cdf (u2[:, 0]), a texel in it by the row's conditional cdf
    (u2[:, 1]), then uniform in (u, v) within the texel (the numbers reused)."""
    row_cdf, row_p, col_cdf, texel_p = borrowed(row_cdf), borrowed(row_p), borrowed(col_cdf), borrowed(texel_p)
    h, w = col_cdf.shape[0], col_cdf.shape[1]
    for k in range(len(u2)):
        x, y = u2[k, 0], u2[k, 1]
        j = min(upper_bound(row_cdf, x), h - 1)
        lo = row_cdf[j - 1] if j > 0 else 0.0
        fv = min(max((x - lo) / max(row_p[j], 1e-300), 0.0), 1.0 - 1e-9)
        cdf = col_cdf[j]
        i = min(upper_bound(cdf, y), w - 1)
        clo = cdf[i - 1] if i > 0 else 0.0
        fu = min(max((y - clo) / max(cdf[i] - clo, 1e-300), 0.0), 1.0 - 1e-9)
        phi = math.pi - 2.0 * math.pi * (i + fu) / w
        theta = math.pi * (1.0 - (j + fv) / h)
        st = math.sin(theta)
        d_out[k, 0] = st * math.cos(phi)
        d_out[k, 1] = st * math.sin(phi)
        d_out[k, 2] = math.cos(theta)
        pdf_out[k] = texel_pdf(texel_p, j, i, st)
