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


@kernel
def sample_segments(rows, stack, sigma_a, sigma_s, g, emission, t_start, t_end, u, beta0, cum, path, radiance,
                    seg_count, seg_start, seg_sigma_t, seg_sigma_s, seg_cum, t_scatter, scatter_weight, scatter_g):
    """One segment of each ray rows[i] (from t_start to t_end, inf: to the sky), in the medium
    of its stack: records the segment (for lamp_attenuation), adds the segment's volume
    emission at throughput beta0 * cum, and samples a scattering distance.  A ray that
    scatters gets t_scatter (from the ray's origin, else inf), its throughput factor
    cum * sigma_s Tr / pdf in scatter_weight and the phase anisotropy; one that reaches t_end
    has cum multiplied by Tr / P(reach)."""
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
        if s < length:
            pdf = 0.0
            for c in range(3):
                pdf += ss[c] * math.exp(-ss[c] * s)
            pdf /= 3.0
            t_scatter[r] = t_start[r] + s
            scatter_g[r] = gm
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


def warm_up() -> None:
    """Compile (or load) every media kernel on one-element inputs."""
    rows = np.zeros(1, np.int64)
    stack = np.full((1, STACK_DEPTH), -1, np.int32)
    table3, table1 = np.zeros((1, 3)), np.zeros(1)
    one3, one = np.ones((1, 3)), np.ones(1)
    sample_segments(rows, stack, table3, table3, table1, table3, np.zeros(1), one.copy(), np.full((1, 2), 0.5),
                    one3, one3.copy(), rows, np.zeros((1, 3)), np.zeros(1, np.int64), np.zeros((1, 2)),
                    np.zeros((1, 2, 3)), np.zeros((1, 2, 3)), np.zeros((1, 2, 3)), np.full(1, np.inf), np.zeros((1, 3)),
                    np.zeros(1))
    lamp_attenuation(rows, one, np.ones(1, np.int64), np.zeros((1, 2)), np.zeros((1, 2, 3)), np.zeros((1, 2, 3)),
                     np.ones((1, 2, 3)), np.zeros((1, 3)))
    attenuate(rows, stack, table3, table3, table1, table3, one, one3.copy())
    enter_exit(rows, stack, np.zeros(1, np.int32), np.ones(1, np.bool_))
    d = np.array([[0.0, 0.0, 1.0]])
    sample_phase(d, np.full(1, 0.5), np.full((1, 2), 0.5), np.zeros((1, 3)), np.zeros(1))
    eval_phase(d, rows, d, np.full(1, 0.5), np.zeros(1))
