"""Participating media as compiled kernels (core.media calls them between Embree's batches).

Homogeneous media with RGB coefficients.  A path's medium is the sum of the entries of its
medium stack (Cycles' volume stack: overlapping volumes add their coefficients; the phase
function's anisotropy is the scattering-weighted mean of theirs).  Distance sampling picks
one colour channel uniformly and samples the distance to the next *scattering*,
t ~ sigma_s,c exp(-sigma_s,c t), absorption being a weight (exact in a homogeneous medium:
a pure absorber attenuates deterministically, with no path lost to it); the estimator uses
the pdf averaged over the three channels (the one-sample "spectral MIS" of Cycles and
pbrt-v4), so a chromatic medium stays unbiased.  With S_c(t) = exp(-sigma_s,c t):
    scatter at t < t_end:  weight sigma_s Tr(t) / mean_c(sigma_s,c S_c(t))
    reach the surface:     weight Tr(t_end) / mean_c(S_c(t_end))
Volume emission is integrated in closed form over the whole segment (it does not depend on
where the path scatters): Le (1 - Tr(t_end)) / sigma_t per channel (Le t_end where sigma_t = 0).
Light sampling at medium vertices meets the 1/d^2 of a lamp inside a medium: distance
sampling puts few vertices near it, each with a large contribution (fireflies).  So each
propagation also draws one *equiangular* distance (Kulla and Fajardo 2012, "Importance
sampling techniques for path tracing in participating media") on the first scattering
segment: an emitter j is chosen as light sampling chooses it, and where j is a lamp with a
position c, with Delta the ray distance of the point closest to c and D its distance to c,
t = Delta + D tan(theta), theta uniform between the segment ends' angles, pdf
D / ((theta_b - theta_a) (D^2 + (t - Delta)^2)).  The equiangular point takes a light sample
of j only.  Both strategies estimate sum_j of the integral over t of Tr sigma_s L_j(t), with
joint pdfs P(j) p_dist(t) and P(j) p_eq(t | j); P(j) cancels in the power heuristic, so the
light sample of emitter j at the distance-sampled point weighs p_dist^2 / (p_dist^2 +
p_eq(t | j)^2) (p_eq 0 for emitters without a position and beyond the first scattering
segment), the equiangular one the complement.  The path continues from the
distance-sampled point only.

The phase function is Henyey-Greenstein in the propagation directions' cosine mu:
p(mu) = (1 - g^2) / (4 pi (1 + g^2 - 2 g mu)^(3/2)), sampled exactly (f / pdf = 1).
"""
from __future__ import annotations

import math

import numpy as np

from .jit import device, kernel
from .warp_kernels import orthonormal_basis

STACK_DEPTH = 4          # media a path can be inside at once
ISOTROPIC_G = 1.0e-3     # |g| below this is sampled as isotropic (the closed form is 0/0 at g = 0)
INV_4PI = 1.0 / (4.0 * math.pi)


@device
def hg_pdf(g, mu):
    if abs(g) < ISOTROPIC_G:
        return INV_4PI
    denom = max(1.0 + g * g - 2.0 * g * mu, 1e-12)
    return (1.0 - g * g) * INV_4PI / (denom * math.sqrt(denom))


@device
def hg_sample_mu(g, u):
    """The cosine between the incoming and the scattered propagation direction."""
    if abs(g) < ISOTROPIC_G:
        return 1.0 - 2.0 * u
    q = (1.0 - g * g) / (1.0 - g + 2.0 * g * u)
    return min(1.0, max(-1.0, (1.0 + g * g - q * q) / (2.0 * g)))


@device
def stack_coefficients(stack, r, sigma_a, sigma_s, g, emission):
    """(sigma_t, sigma_s, g, emission) of the media on row r of the stack: sums, with g
    weighted by the media's mean scattering coefficient."""
    st0 = st1 = st2 = 0.0
    ss0 = ss1 = ss2 = 0.0
    le0 = le1 = le2 = 0.0
    gw = 0.0
    w = 0.0
    for e in range(stack.shape[1]):
        m = stack[r, e]
        if m < 0:
            continue
        a0, a1, a2 = sigma_a[m, 0], sigma_a[m, 1], sigma_a[m, 2]
        s0, s1, s2 = sigma_s[m, 0], sigma_s[m, 1], sigma_s[m, 2]
        ss0 += s0
        ss1 += s1
        ss2 += s2
        st0 += a0 + s0
        st1 += a1 + s1
        st2 += a2 + s2
        le0 += emission[m, 0]
        le1 += emission[m, 1]
        le2 += emission[m, 2]
        ws = (s0 + s1 + s2) / 3.0
        gw += ws * g[m]
        w += ws
    return (st0, st1, st2), (ss0, ss1, ss2), (gw / w if w > 0.0 else 0.0), (le0, le1, le2)


@device
def equiangular_frame(origin, direction, r, c0, c1, c2, t0, t1):
    """Kulla and Fajardo's parameters of the segment t0..t1 of ray r towards the point c:
    Delta, D, theta_a, theta_b (module docstring)."""
    e0, e1, e2 = c0 - origin[r, 0], c1 - origin[r, 1], c2 - origin[r, 2]
    delta = e0 * direction[r, 0] + e1 * direction[r, 1] + e2 * direction[r, 2]
    e0, e1, e2 = e0 - delta * direction[r, 0], e1 - delta * direction[r, 1], e2 - delta * direction[r, 2]
    dist = max(math.sqrt(e0 * e0 + e1 * e1 + e2 * e2), 1e-9 * (1.0 + abs(delta)))
    theta_a = math.atan2(t0 - delta, dist)
    theta_b = math.atan2(t1 - delta, dist) if math.isfinite(t1) else 0.5 * math.pi
    return delta, dist, theta_a, theta_b


@device
def equiangular_pdf(t, delta, dist, theta_a, theta_b):
    return dist / ((theta_b - theta_a) * (dist * dist + (t - delta) * (t - delta)))


@device
def scatter_pdf(ss, tau):
    """The density of the distance-sampling strategy at tau into a segment (module docstring)."""
    return (ss[0] * math.exp(-ss[0] * tau) + ss[1] * math.exp(-ss[1] * tau) + ss[2] * math.exp(-ss[2] * tau)) / 3.0


@kernel
def sample_segments(rows, stack, sigma_a, sigma_s, g, emission, t_start, t_end, u, beta0, cum, path, radiance,
                    seg_count, seg_start, seg_sigma_t, seg_sigma_s, seg_cum, t_scatter, scatter_weight, scatter_g,
                    origin, direction, centre, eq_draw, eq_pending, eq_segment, t_eq, eq_weight, eq_g,
                    scatter_first, scatter_density):
    """One segment of each ray rows[i] (from t_start to t_end, inf: to the sky), in the medium
    of its stack: records the segment (for lamp_attenuation), adds the segment's volume
    emission at throughput beta0 * cum, and samples a scattering distance.  A ray that
    scatters gets t_scatter (from the ray's origin, else inf), its throughput factor
    cum * sigma_s Tr / pdf in scatter_weight, the phase anisotropy and the pdf
    (scatter_density); one that reaches t_end has cum multiplied by Tr / P(reach).
    The first segment that scatters (rows with eq_pending) is kept in eq_segment and, where
    eq_draw, gets the equiangular distance towards ``centre`` (module docstring): t_eq (inf:
    none), its throughput factor cum sigma_s Tr / pdf times its MIS weight, its anisotropy;
    scatter_first says the distance-sampled vertex lies in that segment."""
    for i in range(len(rows)):
        r = rows[i]
        st, ss, gm, le = stack_coefficients(stack, r, sigma_a, sigma_s, g, emission)
        length = t_end[r] - t_start[r]
        k = seg_count[r]
        if k < seg_start.shape[1]:
            seg_start[r, k] = t_start[r]
            seg_sigma_t[r, k, 0], seg_sigma_t[r, k, 1], seg_sigma_t[r, k, 2] = st[0], st[1], st[2]
            seg_sigma_s[r, k, 0], seg_sigma_s[r, k, 1], seg_sigma_s[r, k, 2] = ss[0], ss[1], ss[2]
            for c in range(3):
                seg_cum[r, k, c] = cum[r, c]
            seg_count[r] = k + 1
        if le[0] > 0.0 or le[1] > 0.0 or le[2] > 0.0:
            for c in range(3):
                if st[c] > 0.0:
                    integral = le[c] * -math.expm1(-st[c] * length) / st[c]
                else:
                    integral = le[c] * length if math.isfinite(length) else 0.0
                radiance[path[r], c] += beta0[r, c] * cum[r, c] * integral
        if st[0] <= 0.0 and st[1] <= 0.0 and st[2] <= 0.0:
            continue                       # no medium: the ray reaches t_end unchanged
        channel = min(int(u[r, 0] * 3.0), 2)
        s = -math.log1p(-u[r, 1]) / ss[channel] if ss[channel] > 0.0 else math.inf
        first = eq_pending[r] and (ss[0] > 0.0 or ss[1] > 0.0 or ss[2] > 0.0)
        if first:
            eq_pending[r] = False
            eq_segment[r, 0], eq_segment[r, 1] = t_start[r], t_end[r]
            if eq_draw[r]:
                delta, dist, theta_a, theta_b = equiangular_frame(origin, direction, r, centre[r, 0], centre[r, 1],
                                                                  centre[r, 2], t_start[r], t_end[r])
                if theta_b - theta_a > 1e-9:
                    t = delta + dist * math.tan(theta_a + u[r, 2] * (theta_b - theta_a))
                    t = min(max(t, t_start[r]), t_end[r])
                    tau = t - t_start[r]
                    p_eq = equiangular_pdf(t, delta, dist, theta_a, theta_b)
                    p_ds = scatter_pdf(ss, tau)
                    w = p_eq * p_eq / (p_eq * p_eq + p_ds * p_ds)
                    t_eq[r] = t
                    eq_g[r] = gm
                    for c in range(3):
                        eq_weight[r, c] = cum[r, c] * ss[c] * math.exp(-st[c] * tau) / p_eq * w
        if s < length:
            pdf = scatter_pdf(ss, s)
            t_scatter[r] = t_start[r] + s
            scatter_g[r] = gm
            scatter_density[r] = pdf
            scatter_first[r] = first
            for c in range(3):
                scatter_weight[r, c] = cum[r, c] * ss[c] * math.exp(-st[c] * s) / pdf if pdf > 0.0 else 0.0
        else:
            reach = 0.0
            for c in range(3):
                reach += math.exp(-ss[c] * length) if ss[c] > 0.0 else 1.0
            reach /= 3.0
            for c in range(3):
                tr = math.exp(-st[c] * length) if st[c] > 0.0 else 1.0
                cum[r, c] *= tr / reach if reach > 0.0 else 0.0


@kernel
def scattering_light_weights(rows, origin, direction, t, eq_segment, scatter_first, scatter_density, centre, has_centre,
                             emitter, out):
    """The power-heuristic weight of the light sample of emitter[i] taken at the
    distance-sampled vertex t[rows[i]] of its ray against the equiangular strategy towards
    that emitter (module docstring): 1 where the emitter has no centre or the vertex lies
    beyond the first scattering segment, which equiangular sampling does not reach."""
    for i in range(len(rows)):
        r = rows[i]
        e = emitter[i]
        out[i] = 1.0
        if not scatter_first[r] or not has_centre[e]:
            continue
        delta, dist, theta_a, theta_b = equiangular_frame(origin, direction, r, centre[e, 0], centre[e, 1],
                                                          centre[e, 2], eq_segment[r, 0], eq_segment[r, 1])
        if theta_b - theta_a > 1e-9:
            p_eq = equiangular_pdf(t[r], delta, dist, theta_a, theta_b)
            p_ds = scatter_density[r]
            out[i] = p_ds * p_ds / (p_ds * p_ds + p_eq * p_eq)


@kernel
def lamp_attenuation(rows, t, seg_count, seg_start, seg_sigma_t, seg_sigma_s, seg_cum, out):
    """The throughput factor of a lamp hit at distance t[i] of ray rows[i] (a lamp counts
    where the sampled scattering distance lies beyond it): the factor at the start of the
    segment holding t times Tr(tau) / mean_c S_c(tau), tau the distance into it."""
    for i in range(len(rows)):
        r = rows[i]
        k = 0
        for j in range(seg_count[r]):
            if seg_start[r, j] <= t[i]:
                k = j
        tau = max(t[i] - seg_start[r, k], 0.0)
        mean = 0.0
        for c in range(3):
            mean += math.exp(-seg_sigma_s[r, k, c] * tau)
        mean /= 3.0
        for c in range(3):
            tr = math.exp(-seg_sigma_t[r, k, c] * tau)
            out[i, c] = seg_cum[r, k, c] * tr / mean if mean > 0.0 else 0.0


@kernel
def attenuate(rows, stack, sigma_a, sigma_s, g, emission, length, tr):
    """tr[r] *= the transmittance over ``length`` through the medium of each row r's stack."""
    for i in range(len(rows)):
        r = rows[i]
        st, _, _, _ = stack_coefficients(stack, r, sigma_a, sigma_s, g, emission)
        for c in range(3):
            if st[c] > 0.0:
                tr[r, c] *= math.exp(-st[c] * length[i]) if math.isfinite(length[i]) else 0.0


@kernel
def enter_exit(rows, stack, medium, entering):
    """Crossing a surface bounding ``medium[i]``: push it onto row rows[i]'s stack (when there
    is room) or take one entry of it off."""
    depth = stack.shape[1]
    for i in range(len(rows)):
        r, m = rows[i], medium[i]
        if m < 0:
            continue
        if entering[i]:
            for e in range(depth):
                if stack[r, e] < 0:
                    stack[r, e] = m
                    break
        else:
            for e in range(depth - 1, -1, -1):
                if stack[r, e] == m:
                    stack[r, e] = -1
                    break


@kernel
def sample_phase(d, g, u, wi, pdf):
    """Henyey-Greenstein scattering of propagation directions d: new directions and their pdf."""
    for i in range(len(d)):
        mu = hg_sample_mu(g[i], u[i, 0])
        sin_t = math.sqrt(max(0.0, 1.0 - mu * mu))
        phi = 2.0 * math.pi * u[i, 1]
        n = (d[i, 0], d[i, 1], d[i, 2])
        t, s = orthonormal_basis(n)
        cx, cy = sin_t * math.cos(phi), sin_t * math.sin(phi)
        for c in range(3):
            wi[i, c] = cx * t[c] + cy * s[c] + mu * n[c]
        pdf[i] = hg_pdf(g[i], mu)


@kernel
def eval_phase(d, rows, wi, g, f):
    """The phase function value (= its pdf) for light samples wi[j] from medium vertex rows[j]."""
    for j in range(len(rows)):
        a = rows[j]
        mu = d[a, 0] * wi[j, 0] + d[a, 1] * wi[j, 1] + d[a, 2] * wi[j, 2]
        f[j] = hg_pdf(g[a], mu)


@kernel
def fluence_flux(rows, stack, sigma_a, sigma_s, g, emission, flux, out):
    """out[i] = flux[rows[i]] / sigma_s per channel of row rows[i]'s medium (0 where a channel
    does not scatter): what a volume photon stores (core.photons, VolumeMap).  A photon's flux
    after a distance-sampled scattering carries sigma_s Tr / pdf, so the sum of stored flux
    over a volume estimates the phase-weighted fluence integral of L, not sigma_s times it."""
    for i in range(len(rows)):
        r = rows[i]
        _, ss, _, _ = stack_coefficients(stack, r, sigma_a, sigma_s, g, emission)
        for c in range(3):
            out[i, c] = flux[r, c] / ss[c] if ss[c] > 0.0 else 0.0


@kernel
def stacks_from_balance(balance, world, stack):
    """Medium stacks of points from how often a probe ray left (+1) or entered (-1) each
    medium's boundary (core.media.MediumTracer.stacks_at): the world's medium, then every
    medium left more often than entered, in medium order (MediumTracer.stack_at's rule)."""
    depth = stack.shape[1]
    for i in range(balance.shape[0]):
        e = 0
        for j in range(depth):
            stack[i, j] = -1
        if world >= 0:
            stack[i, 0] = world
            e = 1
        for m in range(balance.shape[1]):
            for _ in range(balance[i, m]):
                if e < depth:
                    stack[i, e] = m
                    e += 1


@kernel
def accept_inside(pending, emitter, emitter_medium, candidates, stack, origin, placed):
    """Rejection sampling's test (core.media.VolumeEmitters.sample): photon pending[i] takes
    candidate i as its origin where the candidate's medium stack holds its emitter's medium.
    Returns how many were placed."""
    count = 0
    for i in range(len(pending)):
        m = emitter_medium[emitter[pending[i]]]
        for j in range(stack.shape[1]):
            if stack[i, j] == m:
                p = pending[i]
                origin[p, 0], origin[p, 1], origin[p, 2] = candidates[i, 0], candidates[i, 1], candidates[i, 2]
                placed[p] = True
                count += 1
                break
    return count


def warm_up() -> None:
    """Compile (or load) every media kernel on one-element inputs."""
    rows = np.zeros(1, np.int64)
    stack = np.full((1, STACK_DEPTH), -1, np.int32)
    table3, table1 = np.zeros((1, 3)), np.zeros(1)
    one3, one = np.ones((1, 3)), np.ones(1)
    sample_segments(rows, stack, table3, table3, table1, table3, np.zeros(1), one.copy(), np.full((1, 3), 0.5),
                    one3, one3.copy(), rows, np.zeros((1, 3)), np.zeros(1, np.int64), np.zeros((1, 2)),
                    np.zeros((1, 2, 3)), np.zeros((1, 2, 3)), np.zeros((1, 2, 3)), np.full(1, np.inf), np.zeros((1, 3)),
                    np.zeros(1), np.zeros((1, 3)), one3.copy(), one3.copy(), np.ones(1, np.bool_), np.ones(1, np.bool_),
                    np.zeros((1, 2)), np.full(1, np.inf), np.zeros((1, 3)), np.zeros(1), np.zeros(1, np.bool_),
                    np.zeros(1))
    scattering_light_weights(rows, np.zeros((1, 3)), one3.copy(), one.copy(), np.array([[0.0, 2.0]]),
                             np.ones(1, np.bool_), one.copy(), one3.copy(), np.ones(1, np.bool_), rows, np.zeros(1))
    lamp_attenuation(rows, one, np.ones(1, np.int64), np.zeros((1, 2)), np.zeros((1, 2, 3)), np.zeros((1, 2, 3)),
                     np.ones((1, 2, 3)), np.zeros((1, 3)))
    attenuate(rows, stack, table3, table3, table1, table3, one, one3.copy())
    enter_exit(rows, stack, np.zeros(1, np.int32), np.ones(1, np.bool_))
    d = np.array([[0.0, 0.0, 1.0]])
    sample_phase(d, np.full(1, 0.5), np.full((1, 2), 0.5), np.zeros((1, 3)), np.zeros(1))
    eval_phase(d, rows, d, np.full(1, 0.5), np.zeros(1))
    fluence_flux(rows, stack, table3, table3, table1, table3, one3, np.zeros((1, 3)))
    stacks_from_balance(np.zeros((1, 1), np.int32), 0, stack.copy())
    accept_inside(rows, rows, np.zeros(1, np.int64), np.zeros((1, 3)), stack, np.zeros((1, 3)), np.zeros(1, np.bool_))
