"""Subsurface scattering as a random walk inside the mesh (Cycles' Random Walk; the model
and its sources are in core.subsurface_kernels' docstring).

A material's subsurface (core.scene.Materials ``subsurface``, its weight) takes that share
of the diffuse base: the base's lobe keeps (1 - weight) of its colour and of its share of
the BSDF's lobe choice, and the subsurface lobe gets the rest, the share Cycles' Principled
BSDF gives its subsurface closure.  A path tracer's vertex that picks the subsurface lobe
refracts into the surface, random-walks in the homogeneous medium that the base colour and
the radius define (per channel), and leaves the surface where the walk reaches it, as a
diffuse vertex there (light sampling and the next bounce as at a white Lambert surface).

The walk ends at the first surface of the entry's material it reaches; surfaces of other
materials inside the mesh are passed through (Cycles intersects the entry's object alone;
the core has no object identity, and one material per closed mesh gives the same).

Only the path tracer walks; the other algorithms render the subsurface share as diffuse
(the BSDF kernels ignore the subsurface columns) and core.render names them in a warning.
"""
from __future__ import annotations

import numpy as np

from . import subsurface_kernels as SK
from .bsdf import BSDF
from .scene import Materials

# Surfaces of other materials a walk step may pass through before the step ends there.
MAX_PASS_THROUGH = 8

_WHITE_LAMBERT = Materials.from_rows([dict(name="subsurface exit", base_color=(1.0, 1.0, 1.0), specular=0.0)])


def has_subsurface(materials: Materials, geometry=None) -> bool:
    """Whether some material (of ``geometry``'s triangles, when given) has subsurface."""
    w = getattr(materials, "subsurface", None)
    if w is None or len(w) != materials.count:
        return False
    if geometry is not None:
        used = geometry.used_materials() if geometry.count else np.zeros(0, np.int64)
        w = w[used]
    return bool(np.any(w > 0.0))


def channel_weights(materials: Materials, mat: np.ndarray) -> np.ndarray:
    """(N,3) the subsurface weight per row and channel: 0 where the material has none and in
    channels whose radius is below MIN_RADIUS (Cycles renders those diffuse)."""
    w = np.clip(materials.subsurface[mat].astype(np.float64), 0.0, 1.0)
    return w[:, None] * (walk_radius(materials, mat) >= SK.MIN_RADIUS)


def walk_radius(materials: Materials, mat: np.ndarray) -> np.ndarray:
    """(N,3) the mean free path of the walk's medium: Radius * Scale / (4 pi) (Random Walk)."""
    radius = np.maximum(materials.subsurface_radius[mat].astype(np.float64), 0.0)
    return radius * materials.subsurface_scale[mat].astype(np.float64)[:, None] * SK.RANDOM_WALK_RADIUS_SCALE


def split(bsdf, materials: Materials):
    """The subsurface lobe taken out of ``bsdf``'s diffuse base: (the BSDF of the other
    lobes, the subsurface lobe's probability q per row, its sample weight per row).

    The other lobes' BSDF keeps its lobe choice unnormalised (it sums to 1 - q), so its
    samples, drawn with a first random number u below 1 - q (the rows with u >= 1 - q take
    the subsurface lobe, ``entering``), and its pdfs are those of the whole mixture: light
    sampling's MIS sees the true density of a BSDF-sampled continuation."""
    wc = channel_weights(materials, bsdf.mat)
    share = wc.mean(axis=1)
    p = bsdf.p.copy()
    q = p[:, 0] * share
    p[:, 0] -= q
    rest = bsdf._with(diffuse_color=bsdf.diffuse_color * (1.0 - wc), diffuse_base=bsdf.diffuse_base * (1.0 - wc), p=p)
    weight = wc * bsdf.diffuse_color * bsdf.coat_wo / np.where(q > 0.0, q, 1.0)[:, None]
    return rest, q, weight


def entering(q: np.ndarray, u_choice: np.ndarray) -> np.ndarray:
    """The rows whose lobe choice u_choice picks the subsurface lobe (probability q)."""
    return np.nonzero((q > 0.0) & (u_choice >= 1.0 - q))[0]


def walk(accel, geometry, materials: Materials, bsdf, p, beta, rng):
    """Random walks of the rows of ``bsdf`` (surface points p, throughput beta including the
    entry's weight): entry, walk, exit.  Returns (the rows that left the surface, their exit
    hits (prim, u, v), the direction they left along, their throughput)."""
    n = bsdf.n
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros((0, 3)),
             np.zeros((0, 3)))
    if n == 0:
        return empty
    params, prow = bsdf.parameter_rows()
    direction = np.empty((n, 3))
    ok = np.empty(n, np.bool_)
    SK.enter(params, prow, rng.random((n, 2)), direction, ok)
    mat = bsdf.mat
    albedo = np.clip(bsdf.base, 0.0, 1.0)
    g = np.clip(materials.subsurface_anisotropy[mat].astype(np.float64), 0.0, 0.9)
    throughput = np.ascontiguousarray(beta, np.float64).copy()
    sigma_t, alpha = np.empty((n, 3)), np.empty((n, 3))
    SK.coefficients(albedo, walk_radius(materials, mat), g, throughput, sigma_t, alpha)
    position = accel.spawn(p, bsdf.ng, direction)
    # Dwivedi guiding (core.subsurface_kernels): about the entry's shading normal, from its point.
    entry_p, entry_n = np.ascontiguousarray(p, np.float64), np.ascontiguousarray(bsdf.ns, np.float64)
    v, phase_log, fraction = np.empty(n), np.empty(n), np.empty(n)
    SK.guiding(alpha, g, v, phase_log, fraction)
    have_opposite, opposite = np.zeros(n, np.bool_), np.zeros(n)
    bounce = np.zeros(n, np.int64)
    exit_prim = np.full(n, -1, np.int64)
    exit_u, exit_v = np.zeros(n), np.zeros(n)
    rows = np.nonzero(ok & (v > 1.0 + 1e-12))[0].astype(np.int64)
    for step in range(SK.MAX_BOUNCES + 1):
        if len(rows) == 0:
            break
        m = len(rows)
        t, trace, factors = np.empty(m), np.empty(m), np.empty((m, 6))
        SK.sample_steps(rows, bounce, sigma_t, alpha, g, throughput, position, direction, entry_p, entry_n, v,
                        phase_log, fraction, have_opposite, opposite, rng.random((m, 6)), t, trace, factors)
        hit, t_hit, prim, u, vv = _first_own_surface(accel, geometry, mat[rows], position[rows], direction[rows],
                                                     trace)
        if step == 0:
            # The first step looked further: the opposite surface, if found, guides the walk
            # away from the entry; the step itself ends there only within its own distance.
            found = np.nonzero(hit)[0]
            r = rows[found]
            have_opposite[r] = True
            far = position[r] + t_hit[found, None] * direction[r] - entry_p[r]
            opposite[r] = np.einsum("ij,ij->i", far, -entry_n[r])
            hit &= t_hit < t
        status = np.empty(m, np.int64)
        SK.advance(rows, bounce, sigma_t, alpha, g, throughput, position, direction, have_opposite,
                   np.where(hit, t_hit, t), hit, factors, status)
        out = status == SK.EXITED
        exit_prim[rows[out]], exit_u[rows[out]], exit_v[rows[out]] = prim[out], u[out], vv[out]
        rows = rows[status == SK.WALKING]
    left = np.nonzero(exit_prim >= 0)[0]
    if len(left) == 0:
        return empty
    return left, exit_prim[left], exit_u[left], exit_v[left], direction[left], throughput[left]


def _first_own_surface(accel, geometry, mat, o, d, t):
    """The first surface of material ``mat`` (per ray) within t along (o, d), passing
    through surfaces of other materials: (hit, distance, prim, u, v)."""
    m = len(o)
    hit = np.zeros(m, bool)
    dist = np.zeros(m)
    prim, u, v = np.full(m, -1, np.int64), np.zeros(m), np.zeros(m)
    rows = np.arange(m)
    origin = o
    travelled = np.zeros(m)
    for crossing in range(MAX_PASS_THROUGH + 1):
        h = accel.intersect(origin, d[rows], t[rows] - travelled[rows])
        found = h.hit & (h.t < t[rows] - travelled[rows])
        r = rows[found]
        prim[r], u[r], v[r] = h.prim[found], h.u[found], h.v[found]
        dist[r] = travelled[r] + h.t[found]
        own = geometry.material_of(h.prim[found]) == mat[r]
        hit[r[own]] = True
        other = np.nonzero(found)[0][~own]
        if len(other) == 0 or crossing == MAX_PASS_THROUGH:
            # Still inside a foreign surface after MAX_PASS_THROUGH: the walk leaves there.
            hit[rows[other]] = True
            break
        rr = rows[other]
        q = accel.surface(h.prim[other], h.u[other], h.v[other])[0]
        travelled[rr] = dist[rr]
        origin = accel.spawn(q, accel.normal_of(h.prim[other]), d[rr])
        rows = rr
    return hit, dist, prim, u, v


def exit_bsdf(d_out, ng, ns):
    """The diffuse vertex where a walk left the surface along d_out: a white Lambert BSDF on
    the outside (as if the path arrived from outside, Cycles' subsurface_shader_data_setup)."""
    return BSDF(_WHITE_LAMBERT, np.zeros(len(d_out), np.int64), d_out, ng, ns)


def warm_up() -> None:
    """Compile (or load) the walk's kernels on one-element inputs."""
    z = np.tile([0.0, 0.0, 1.0], (1, 1))
    b = BSDF(_WHITE_LAMBERT, np.zeros(1, np.int64), z, z, z)
    params, rows = b.parameter_rows()
    wi, ok = np.empty((1, 3)), np.empty(1, np.bool_)
    SK.enter(params, rows, np.full((1, 2), 0.5), wi, ok)
    one3, g = np.full((1, 3), 0.5), np.zeros(1)
    sigma_t, alpha, throughput = np.empty((1, 3)), np.empty((1, 3)), np.ones((1, 3))
    SK.coefficients(one3, one3.copy(), g, throughput, sigma_t, alpha)
    rows = np.zeros(1, np.int64)
    v, lg, fr = np.empty(1), np.empty(1), np.empty(1)
    SK.guiding(alpha, g, v, lg, fr)
    bounce, t, trace, factors = np.ones(1, np.int64), np.empty(1), np.empty(1), np.empty((1, 6))
    yes = np.ones(1, np.bool_)
    SK.sample_steps(rows, bounce, sigma_t, alpha, g, throughput, np.zeros((1, 3)), z.copy(), np.zeros((1, 3)),
                    z.copy(), v, lg, fr, yes, np.ones(1), np.full((1, 6), 0.5), t, trace, factors)
    SK.advance(rows, bounce, sigma_t, alpha, g, throughput, np.zeros((1, 3)), z.copy(), yes, t,
               np.zeros(1, np.bool_), factors, np.empty(1, np.int64))
