"""Subsurface scattering as a random walk, compiled kernels (core.subsurface prepares the
walks; walk_rows runs them whole, calling Embree per step itself).

The model is Cycles' Random Walk as Blender 5.0 ships it (the v5.0.0 tag of Cycles:
kernel/closure/bssrdf.h, kernel/integrator/subsurface.h and subsurface_random_walk.h;
later Cycles changed the albedo remapping, these follow the released one):

* the Principled BSDF's subsurface closure has weight base_color * Subsurface Weight times
  the layering above it (what the diffuse base would get); its radius is Radius * Scale,
  scaled by 1 / (4 pi) for Random Walk (bssrdf_setup_radius), its anisotropy clamped to
  [0, 0.9] and its IOR (the material's, clamped to [1.01, 3.8]);
* entry: the path refracts into the surface through a GGX microfacet interface of the
  material's roughness and IOR (subsurface_entry_bounce: a visible normal, Heitz 2018, and
  Snell's law; no Fresnel or shadowing weight), and is dropped when that leaves above the
  geometric surface;
* inside: a homogeneous medium per colour channel from the surface albedo A (the base
  colour) and the mean free path d (the radius), by the fit of Chiang, Kutz and Burley 2016
  ("Practical and controllable subsurface scattering for production path tracing"),
  extended to anisotropy (Wrenninge, Villemin and Hery 2017): single-scattering albedo
  alpha(A, g), sigma_t = 1 / (d (1 - g)), sigma_s = alpha sigma_t.  The path's weight is
  divided by A (the walk puts it back), and alpha is raised to at least 0.2 with the weight
  scaled by alpha / 0.2 (Cycles' min_alpha);
* the walk: per step a colour channel is chosen in proportion to throughput * alpha, a
  distance from sigma_t of that channel, and the step is weighted by the one-sample MIS
  (balance heuristic) over the three channels: sigma_s T / sum_c P(c) sigma_t,c T_c at a
  scattering, T / sum_c P(c) T_c where the ray reaches the surface.  Scattering follows
  Henyey-Greenstein (core.media_kernels).  After SIMILARITY_LEVEL bounces the medium is
  replaced by its isotropic similar one (sigma_s* = sigma_s (1 - g), g = 0), as Cycles;
  the walk ends at the surface, after MAX_BOUNCES steps (lost), or when its throughput
  falls below THROUGHPUT_EPSILON (lost);
* exit: a diffuse (Lambert) vertex of weight 1 on the outside of the surface where the
  walk left it.
As Cycles, the walk's directions after the first are guided (Dwivedi sampling: Krivanek and
d'Eon 2014, "A zero-variance-based sampling scheme for Monte Carlo subsurface scattering";
Meng, Hanika and Dachsbacher 2016; d'Eon and Krivanek 2020) for a share of the steps, towards
the entry plane or, where the first step's ray found the opposite surface, away from it, and
every step is weighted by the MIS of all its strategies and channels (sample_step, advance_step).
"""
from __future__ import annotations

import math

import numpy as np

from .bsdf_kernels import ggx_sample_visible, to_world, vec, WOL, NG, A2, IOR, P, DIFFUSE_COLOR, DIFFUSE_BASE, COAT_WO
from .embree import INVALID_ID, RAYHIT_WORDS
from .jit import borrowed, device, kernel
from .media_kernels import hg_pdf, hg_sample_mu
from .warp_kernels import orthonormal_basis

MAX_BOUNCES = 256           # Cycles' BSSRDF_MAX_BOUNCES
SIMILARITY_LEVEL = 9        # Cycles' SUBSURFACE_RANDOM_WALK_SIMILARITY_LEVEL
THROUGHPUT_EPSILON = 1e-6   # Cycles' VOLUME_THROUGHPUT_EPSILON
MIN_RADIUS = 1e-8           # Cycles' BSSRDF_MIN_RADIUS: a channel below it is diffuse
MIN_ALPHA = 0.2
RANDOM_WALK_RADIUS_SCALE = 0.25 / math.pi
# Status of a walking row after a step.
WALKING, EXITED, LOST = 0, 1, 2


@device
def remap_fit(g):
    """The coefficients (A .. F) of the single-scattering albedo fit at anisotropy g (Chiang
    et al. 2016 eq. 6 extended to anisotropy; Cycles' subsurface_random_walk_remap,
    coefficients from there): the same for a row's three channels."""
    g2 = g * g
    g3 = g2 * g
    g4 = g3 * g
    g5 = g4 * g
    g6 = g5 * g
    g7 = g6 * g
    A = (1.8260523782 - 1.28451056436 * g - 1.79904629312 * g2 + 9.19393289202 * g3 - 22.8215585862 * g4
         + 32.0234874259 * g5 - 23.6264803333 * g6 + 7.21067002658 * g7)
    B = 4.98511194385 + 0.127355959438 * math.exp(
        31.1491581433 * g - 201.847017512 * g2 + 841.576016723 * g3 - 2018.09288505 * g4 + 2731.71560286 * g5
        - 1935.41424244 * g6 + 559.009054474 * g7)
    C = (1.09686102424 - 0.394704063468 * g + 1.05258115941 * g2 - 8.83963712726 * g3 + 28.8643230661 * g4
         - 46.8802913581 * g5 + 38.5402837518 * g6 - 12.7181042538 * g7)
    D = (0.496310210422 + 0.360146581622 * g - 2.15139309747 * g2 + 17.8896899217 * g3 - 55.2984010333 * g4
         + 82.065982243 * g5 - 58.5106008578 * g6 + 15.8478295021 * g7)
    E = 4.23190299701 + 0.00310603949088 * math.exp(
        76.7316253952 * g - 594.356773233 * g2 + 2448.8834203 * g3 - 5576.68528998 * g4 + 7116.60171912 * g5
        - 4763.54467887 * g6 + 1303.5318055 * g7)
    F = (2.40602999408 - 2.51814844609 * g + 9.18494908356 * g2 - 79.2191708682 * g3 + 259.082868209 * g4
         - 403.613804597 * g5 + 302.85712436 * g6 - 87.4370473567 * g7)
    return A, B, C, D, E, F


@device
def remap_channel(albedo, d, g, fit):
    """(sigma_t, single-scattering albedo) of one channel from the surface albedo and the
    mean free path d, with ``fit`` = remap_fit(g)."""
    A, B, C, D, E, F = fit
    a = max(albedo, 0.0)
    blend = a ** 0.25
    alpha = (1.0 - blend) * A * math.atan(B * a) ** C + blend * D * math.atan(E * a) ** F
    alpha = min(max(alpha, 0.0), 0.999999)
    return 1.0 / (max(d, 1e-16) * (1.0 - g)), alpha


@kernel
def enter(params, rows, u, wi_out, ok):
    """The entry bounce of rows ``rows`` of BSDF parameter rows (core.bsdf_kernels): a GGX
    visible normal of the material's roughness, Snell's law at the subsurface IOR (clamped
    to [1.01, 3.8], so never total internal reflection), as Cycles' subsurface_entry_bounce;
    ``ok`` false where the refracted direction does not go below the geometric surface."""
    params = borrowed(params)
    for i in range(len(rows)):
        r = params[rows[i]]
        wol = vec(r, WOL)
        alpha = math.sqrt(r[A2])
        m = ggx_sample_visible(wol, alpha, u[i, 0], u[i, 1])
        neta = 1.0 / min(max(r[IOR], 1.01), 3.8)
        cos_hi = wol[0] * m[0] + wol[1] * m[1] + wol[2] * m[2]
        arg = 1.0 - neta * neta * (1.0 - cos_hi * cos_hi)
        nk = neta * cos_hi - max(math.sqrt(max(arg, 0.0)), 1e-7)
        local = (-neta * wol[0] + nk * m[0], -neta * wol[1] + nk * m[1], -neta * wol[2] + nk * m[2])
        w = to_world(r, local)
        norm = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
        ng = vec(r, NG)
        for c in range(3):
            wi_out[i, c] = w[c] / norm if norm > 0.0 else 0.0
        ok[i] = norm > 0.0 and (wi_out[i, 0] * ng[0] + wi_out[i, 1] * ng[1] + wi_out[i, 2] * ng[2]) < 0.0


@kernel
def split_rows(params, rows, mat, channel_weight, q_out, weight_out):
    """The subsurface lobe taken out of the diffuse base of parameter rows ``rows`` of
    ``params`` (core.bsdf_kernels' columns; core.subsurface.split): with w the row's
    material's channel_weight, the diffuse colour and base keep (1 - w), the diffuse lobe's
    choice probability gives q = p_diffuse * mean(w) to the subsurface lobe, whose sample
    weight is w * diffuse colour * coat transmission / q (0 rows where q is 0)."""
    for j in range(len(rows)):
        r = rows[j]
        m = mat[j]
        w0, w1, w2 = channel_weight[m, 0], channel_weight[m, 1], channel_weight[m, 2]
        q = params[r, P] * (w0 + w1 + w2) / 3.0
        params[r, P] -= q
        q_out[j] = q
        den = q if q > 0.0 else 1.0
        for c in range(3):
            w = w0 if c == 0 else (w1 if c == 1 else w2)
            dc = params[r, DIFFUSE_COLOR + c]
            weight_out[j, c] = w * dc * params[r, COAT_WO + c] / den
            params[r, DIFFUSE_COLOR + c] = dc * (1.0 - w)
            params[r, DIFFUSE_BASE + c] *= 1.0 - w


@kernel
def coefficients(albedo, radius, g, throughput, sigma_t, alpha):
    """The walk's medium per row and channel (module docstring): sigma_t and the
    single-scattering albedo from the surface albedo and the (already scaled) radius; the
    throughput is divided by the albedo (0 where it is 0) and scaled where alpha is raised
    to MIN_ALPHA."""
    for i in range(len(albedo)):
        fit = remap_fit(g[i])
        for c in range(3):
            st, a = remap_channel(albedo[i, c], radius[i, c], g[i], fit)
            sigma_t[i, c] = st
            throughput[i, c] = throughput[i, c] / albedo[i, c] if albedo[i, c] > 0.0 else 0.0
            if a < MIN_ALPHA:
                throughput[i, c] *= a / MIN_ALPHA
                a = MIN_ALPHA
            alpha[i, c] = a


@device
def step_medium(sigma_t, alpha, g, i, bounce):
    """(sigma_t, sigma_s, g) of row i's walk at this bounce: the medium itself, or after
    SIMILARITY_LEVEL bounces its isotropic similar one (Wrenninge et al. 2017)."""
    st = (sigma_t[i, 0], sigma_t[i, 1], sigma_t[i, 2])
    ss = (st[0] * alpha[i, 0], st[1] * alpha[i, 1], st[2] * alpha[i, 2])
    if bounce <= SIMILARITY_LEVEL:
        return st, ss, g[i]
    k = 1.0 - g[i]
    ss2 = (ss[0] * k, ss[1] * k, ss[2] * k)
    return (st[0] - ss[0] + ss2[0], st[1] - ss[1] + ss2[1], st[2] - ss[2] + ss2[2]), ss2, 0.0


@device
def channel_pdf(throughput, alpha, i):
    """Cycles' volume_sample_channel: probabilities in proportion to |throughput * alpha|."""
    w0 = abs(throughput[i, 0] * alpha[i, 0])
    w1 = abs(throughput[i, 1] * alpha[i, 1])
    w2 = abs(throughput[i, 2] * alpha[i, 2])
    total = w0 + w1 + w2
    if not total > 0.0:
        return 1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0
    return w0 / total, w1 / total, w2 / total


@device
def dwivedi_phase(v, phase_log, cos_theta):
    """The Dwivedi direction density in cos_theta to the entry normal (Meng, Hanika and
    Dachsbacher 2016, eq. 9)."""
    return 1.0 / ((v - cos_theta) * phase_log)


@kernel
def guiding(alpha, g, v_out, phase_log_out, fraction_out):
    """Per row the Dwivedi guiding's diffusion length (d'Eon and Krivanek 2020, eq. 67, of the
    largest channel albedo), its log term, and the share of guided steps (Cycles' heuristic
    1 - max(0.5, |g|^(1/8))); v <= 1 marks a walk Cycles does not start."""
    for i in range(len(alpha)):
        a = max(alpha[i, 0], max(alpha[i, 1], alpha[i, 2]))
        v = 1.0 / math.sqrt(max(1.0 - a ** (2.44294 - 0.0215813 * a + 0.578637 / a), 1e-300))
        v_out[i] = v
        phase_log_out[i] = math.log((v + 1.0) / (v - 1.0)) if v > 1.0 + 1e-12 else 0.0
        fraction_out[i] = 1.0 - max(0.5, abs(g[i]) ** 0.125)


@device
def uniform(state, i):
    """The next number in [0, 1) of row i's stream (SplitMix64, Steele, Lea and Flood 2014:
    a 64-bit counter through a bijective mix, equidistributed over its 2^64 period; 53 bits
    kept).  Each walk draws from its own stream, so its numbers do not depend on how many
    steps the other walks of the batch take."""
    s = state[i] + np.uint64(0x9E3779B97F4A7C15)
    state[i] = s
    z = (s ^ (s >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@device
def sample_step(i, b, st, gi, p0, p1, position, direction, entry_p, entry_n, v, phase_log, fraction, have_opposite,
                opposite, u0, u1, u2, u3, u4, u5):
    """The next step of row i (Cycles' subsurface_random_walk): after the first, a new
    direction -- Henyey-Greenstein about the last one, or with the guided share Dwivedi's
    distribution about the entry normal N (towards the entry plane, or, where an opposite
    surface was found, with probability 1 / (1 + exp((D - 2x) / v)) away from it, x the
    depth below the entry plane, D the opposite surface's) -- then the distance, exponential
    in the chosen channel's sigma_t, stretched by (1 -+ cos / v) on guided steps; st, gi
    and p0, p1 are the step's medium (step_medium) and channel probabilities (channel_pdf),
    u0 .. u5 its random numbers.  Returns
    (distance, distance to trace, forward and backward pdf factors and stretchings, the
    backward share, the guided share) for advance_step's MIS.  The first step traces at
    least 10 / min(sigma_t) to look for the opposite surface."""
    gf = fraction[i] if b <= SIMILARITY_LEVEL else 0.75
    c = 0 if u0 < p0 else (1 if u0 < p0 + p1 else 2)
    sst = st[c]
    ff = bf = back = 0.0
    fs = bs = 1.0
    if b > 0:
        vi, lg = v[i], phase_log[i]
        n = (entry_n[i, 0], entry_n[i, 1], entry_n[i, 2])
        d = (direction[i, 0], direction[i, 1], direction[i, 2])
        guided = u2 < gf
        backward = False
        if have_opposite[i]:
            x = ((position[i, 0] - entry_p[i, 0]) * -n[0] + (position[i, 1] - entry_p[i, 1]) * -n[1]
                 + (position[i, 2] - entry_p[i, 2]) * -n[2])
            x = min(max(x, 0.0), opposite[i])
            back = 1.0 / (1.0 + math.exp(min((opposite[i] - 2.0 * x) / vi, 700.0)))
            backward = u3 < back
        if guided:
            cos_t = vi - (vi + 1.0) * math.exp(-u4 * lg)
            if backward:
                cos_t = -cos_t
            cos_t = min(max(cos_t, -1.0), 1.0)
            frame = n
        else:
            cos_t = hg_sample_mu(gi, u4)
            frame = d
        sin_t = math.sqrt(max(0.0, 1.0 - cos_t * cos_t))
        phi = 2.0 * math.pi * u5
        tt, ss = orthonormal_basis(frame)
        cx, cy = sin_t * math.cos(phi), sin_t * math.sin(phi)
        w = (cx * tt[0] + cy * ss[0] + cos_t * frame[0], cx * tt[1] + cy * ss[1] + cos_t * frame[1],
             cx * tt[2] + cy * ss[2] + cos_t * frame[2])
        hg = hg_pdf(gi, d[0] * w[0] + d[1] * w[1] + d[2] * w[2])
        cos_n = w[0] * n[0] + w[1] * n[1] + w[2] * n[2]
        ff = dwivedi_phase(vi, lg, cos_n) / (2.0 * math.pi * hg)
        bf = dwivedi_phase(vi, lg, -cos_n) / (2.0 * math.pi * hg)
        fs = 1.0 - cos_n / vi
        bs = 1.0 + cos_n / vi
        if guided:
            sst *= bs if backward else fs
        for k in range(3):
            direction[i, k] = w[k]
    t = -math.log(max(1.0 - u1, 1e-300)) / max(sst, 1e-300)
    trace = max(t, 10.0 / max(min(st[0], min(st[1], st[2])), 1e-300)) if b == 0 else t
    return t, trace, ff, bf, fs, bs, back, gf


@device
def advance_step(i, b, st, ss, p0, p1, p2, throughput, position, direction, have_opposite, tj, hit, ff, bf, fs, bs,
                 back, gf):
    """Row i's step over distance tj (to the surface where ``hit``): the throughput times its
    value over the pdf of all the ways the step could have been drawn (Cycles: classic,
    guided and backward-guided, times the three channels, by the balance heuristic; the
    medium and the channel probabilities sample_step drew it with), and the new position;
    returns the status, WALKING, EXITED or LOST, and the bounce count after it."""
    num0 = num1 = num2 = 0.0
    den = 0.0
    for c in range(3):
        tr = math.exp(-st[c] * tj)
        pdf = tr if hit else st[c] * tr
        if b > 0:
            trf = math.exp(-fs * st[c] * tj)
            guided = trf if hit else fs * st[c] * trf
            if have_opposite[i]:
                trb = math.exp(-bs * st[c] * tj)
                backward = trb if hit else bs * st[c] * trb
                guided = (1.0 - back) * guided * ff + back * backward * bf
            else:
                guided *= ff
            pdf = (1.0 - gf) * pdf + gf * guided
        den += (p0 if c == 0 else (p1 if c == 1 else p2)) * pdf
        value = tr if hit else ss[c] * tr
        if c == 0:
            num0 = value
        elif c == 1:
            num1 = value
        else:
            num2 = value
    if den > 0.0:
        throughput[i, 0] *= num0 / den
        throughput[i, 1] *= num1 / den
        throughput[i, 2] *= num2 / den
    else:
        throughput[i, 0] = throughput[i, 1] = throughput[i, 2] = 0.0
    for c in range(3):
        position[i, c] += tj * direction[i, c]
    ok = (math.isfinite(throughput[i, 0]) and math.isfinite(throughput[i, 1])
          and math.isfinite(throughput[i, 2]))
    if hit:
        return (EXITED if ok else LOST), b
    b += 1
    if not ok or max(throughput[i, 0], max(throughput[i, 1], throughput[i, 2])) < THROUGHPUT_EPSILON \
            or b >= MAX_BOUNCES:
        return LOST, b
    return WALKING, b


@kernel
def walk_rows(fn, scenes, first, prim_rows, rows, mat, state, sigma_t, alpha, g, throughput, position, direction,
              entry_p, entry_n, v, phase_log, fraction, have_opposite, opposite, exit_prim, exit_u, exit_v):
    """The whole walk of each row in ``rows``, step after step (sample_step, a ray to the
    nearest surface of the row's material within the step, advance_step) until it leaves
    the surface (exit_prim, exit_u, exit_v: the Geometry row and barycentrics it left
    through; -1 where it was lost); returns how many rays it traced.  The rays go through
    rtcIntersect1 (``fn``, as core.embree.intersect_rays) into ``scenes[mat]``, the Embree
    scene of material mat's triangles alone (core.embree.TriangleScenes), whose triangle k
    is the Geometry row prim_rows[first[mat] + k].  One call walks the whole batch: a step
    costs no Python, numpy or Embree call of its own (the wavefront loop before cost
    ~100 us a step in Python, numpy and embreex glue on shrinking batches: 1.39 of 1.99
    CPU-s of 16 passes of the wax ball, 13,947 steps of 87 rows on average, measured with
    thread_time).  ``state``: each row's random stream (uniform)."""
    sigma_t, alpha, g, throughput, position, direction = (borrowed(sigma_t), borrowed(alpha), borrowed(g),
                                                          borrowed(throughput), borrowed(position),
                                                          borrowed(direction))
    entry_p, entry_n, v, phase_log, fraction = (borrowed(entry_p), borrowed(entry_n), borrowed(v),
                                                borrowed(phase_log), borrowed(fraction))
    have_opposite, opposite, state = borrowed(have_opposite), borrowed(opposite), borrowed(state)
    words = np.zeros(RAYHIT_WORDS + 4, np.float32)
    skip = ((16 - words.ctypes.data % 16) % 16) // 4
    ray = words[skip:skip + RAYHIT_WORDS]
    ids = ray.view(np.uint32)
    address = ray.ctypes.data
    rays = 0
    for j in range(len(rows)):
        i = rows[j]
        exit_prim[i] = -1
        scene = scenes[mat[i]]
        if scene == 0:
            continue
        b = 0
        for step in range(MAX_BOUNCES + 1):
            st, ss, gi = step_medium(sigma_t, alpha, g, i, b)
            p0, p1, p2 = channel_pdf(throughput, alpha, i)
            u0, u1, u2 = uniform(state, i), uniform(state, i), uniform(state, i)
            u3, u4, u5 = uniform(state, i), uniform(state, i), uniform(state, i)
            t, trace, ff, bf, fs, bs, back, gf = sample_step(i, b, st, gi, p0, p1, position, direction, entry_p, entry_n,
                                                             v, phase_log, fraction, have_opposite, opposite, u0, u1,
                                                             u2, u3, u4, u5)
            ray[0], ray[1], ray[2], ray[3] = position[i, 0], position[i, 1], position[i, 2], 0.0
            ray[4], ray[5], ray[6], ray[7] = direction[i, 0], direction[i, 1], direction[i, 2], 0.0
            ray[8] = min(trace, 3.0e38)
            ids[9], ids[10], ids[11] = INVALID_ID, 0, 0
            ids[17], ids[18], ids[19] = INVALID_ID, INVALID_ID, INVALID_ID
            fn(scene, address, 0)
            rays += 1
            t_hit = float(ray[8])
            hit = ids[18] != INVALID_ID and t_hit < trace
            if step == 0 and hit:
                # The first step looked further: the opposite surface guides the walk away
                # from the entry; the step itself ends there only within its own distance.
                have_opposite[i] = True
                opposite[i] = ((position[i, 0] + t_hit * direction[i, 0] - entry_p[i, 0]) * -entry_n[i, 0]
                               + (position[i, 1] + t_hit * direction[i, 1] - entry_p[i, 1]) * -entry_n[i, 1]
                               + (position[i, 2] + t_hit * direction[i, 2] - entry_p[i, 2]) * -entry_n[i, 2])
                hit = t_hit < t
            status, b = advance_step(i, b, st, ss, p0, p1, p2, throughput, position, direction, have_opposite,
                                     t_hit if hit else t, hit, ff, bf, fs, bs, back, gf)
            if status == EXITED:
                exit_prim[i] = prim_rows[first[mat[i]] + ids[17]]
                exit_u[i], exit_v[i] = ray[15], ray[16]
            if status != WALKING:
                break
    return rays
