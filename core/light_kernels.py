"""Light sampling as compiled kernels, one receiving point at a time.

core.lights packs every lamp into one row of parameters (the columns below) and hands
these kernels its emitter table (selection cdf, kind, index), the emissive triangles and
the world colour; the model and its references are in core.lights' docstring.  An
environment map (importance-sampled from its table) is left to core.lights.
"""
from __future__ import annotations

import math

import numpy as np

from .bsdf_kernels import vdot, vec
from .jit import device, kernel, row_layout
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
