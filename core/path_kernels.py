"""Compiled kernels of the integrators' bookkeeping between Embree calls: MIS weights,
Russian roulette and adding path contributions into per-path or per-pixel sums.

numpy's ``np.add.at`` (an unbuffered scatter-add) costs about ten times a plain loop, and
the MIS and roulette expressions each made a handful of temporaries per element; here each
is one pass over the batch.  Sums are added in the order of the rows, as ``np.add.at``
does, so results do not depend on how a batch was split.
"""
from __future__ import annotations

import math

import numpy as np

from .bsdf_kernels import ETA, NG, W_GLASS, WIDTH
from .geometry_kernels import spawn_offset
from .jit import device, kernel


@device
def power_heuristic(pdf_a, pdf_b):
    """Veach's power heuristic (beta = 2) for the strategy of pdf_a against pdf_b, written
    as a ratio so huge pdfs cannot overflow; 0 where both are 0."""
    big = max(pdf_a, pdf_b)
    safe = big if big > 0.0 else 1.0
    a = pdf_a / safe
    b = pdf_b / safe
    den = a * a + b * b
    return a * a / den if den > 0.0 else 0.0


@device
def spawn_row(p, ng, d, i, rel_offset, floor, origin, n):
    """origin[n] = the spawned origin of a ray leaving p[i] along d[i] (geometric normal
    ng[i]; geometry_kernels.spawn_offset)."""
    pi = (p[i, 0], p[i, 1], p[i, 2])
    ni = (ng[i, 0], ng[i, 1], ng[i, 2])
    off = spawn_offset(pi, ni, (d[i, 0], d[i, 1], d[i, 2]), rel_offset, floor)
    for k in range(3):
        origin[n, k] = pi[k] + off * ni[k]


@kernel
def power_heuristics(pdf_a, pdf_b, out):
    for i in range(len(out)):
        out[i] = power_heuristic(pdf_a[i], pdf_b[i])


@kernel
def add_rows(out, rows, values):
    """out[rows[j]] += values[j] for (N,3) values, in row order (np.add.at)."""
    for j in range(len(rows)):
        r = rows[j]
        for c in range(3):
            out[r, c] += values[j, c]


@kernel
def add_emission(out, rows, beta, emitted, prev_pdf, light_pdf, prev_delta):
    """Emission found by BSDF-sampled rays: out[rows[j]] += beta[j] emitted[j] w with the
    power heuristic w of the BSDF pdf prev_pdf against the light-sampling pdf of the same
    point (w = 1 after a delta or camera bounce)."""
    for j in range(len(rows)):
        w = 1.0 if prev_delta[j] else power_heuristic(prev_pdf[j], light_pdf[j])
        r = rows[j]
        for c in range(3):
            out[r, c] += beta[j, c] * emitted[j, c] * w


@kernel
def useful_light_samples(light_pdf, f, light_radiance):
    """The light samples worth a shadow ray: pdf > 0, some f > 0 and some radiance > 0."""
    out = np.zeros(len(light_pdf), np.bool_)
    for j in range(len(light_pdf)):
        out[j] = (light_pdf[j] > 0.0 and (f[j, 0] > 0.0 or f[j, 1] > 0.0 or f[j, 2] > 0.0)
                  and (light_radiance[j, 0] > 0.0 or light_radiance[j, 1] > 0.0 or light_radiance[j, 2] > 0.0))
    return out


@kernel
def add_light_samples(out, path, beta, sample_point, use, f, light_radiance, cos, light_pdf, bsdf_pdf, no_partner,
                      visible, samples):
    """Next-event estimation: for the light samples j = use[i] that are visible[i], from
    shading point a = sample_point[j], out[path[a]] += beta[a] f L cos w / (pdf_light
    samples), w the power heuristic of the light pdf against the BSDF pdf (1 for samples
    with no BSDF-sampling partner: delta lights, or callers without MIS)."""
    for i in range(len(use)):
        if not visible[i]:
            continue
        j = use[i]
        a = sample_point[j]
        w = 1.0 if no_partner[j] else power_heuristic(light_pdf[j], bsdf_pdf[j])
        s = cos[j] * w / (light_pdf[j] * samples)
        r = path[a]
        for c in range(3):
            out[r, c] += beta[a, c] * f[j, c] * light_radiance[j, c] * s


@kernel
def unit_directions(p, rows, q, targets, w, dist2):
    """w[k] = the unit vector from p[rows[k]] towards q[targets[k]], dist2[k] their squared
    distance (w arbitrary where the points coincide)."""
    for k in range(len(rows)):
        a, b = rows[k], targets[k]
        d0, d1, d2 = q[b, 0] - p[a, 0], q[b, 1] - p[a, 1], q[b, 2] - p[a, 2]
        s = d0 * d0 + d1 * d1 + d2 * d2
        dist2[k] = s
        d = max(math.sqrt(s), 1e-300)
        w[k, 0], w[k, 1], w[k, 2] = d0 / d, d1 / d, d2 / d


@device
def mis_power(x, power):
    """The MIS heuristic's weight of a pdf ratio: x^2 (power heuristic) or x (balance)."""
    return x * x if power else x


@device
def connection_weight(pdf_c_a, pdf_l_a, pdf_c_rev, pdf_l_rev, l_dvcm, l_dvc, c_dvcm, c_dvc, power, mis_vm):
    """VCM eq. 40: 1 / (w_light + 1 + w_camera) of connecting a camera and a light vertex,
    from the area-measure pdfs of each side sampling the other, the reverse pdfs and the
    subpaths' dVCM, dVC."""
    w_light = mis_power(pdf_c_a, power) * (mis_vm + l_dvcm + l_dvc * mis_power(pdf_l_rev, power))
    w_cam = mis_power(pdf_l_a, power) * (mis_vm + c_dvcm + c_dvc * mis_power(pdf_c_rev, power))
    return 1.0 / (w_light + 1.0 + w_cam)


@device
def merge_weight(l_dvcm, l_dvm, pdf_c, c_dvcm, c_dvm, pdf_c_rev, power, mis_vc):
    """VCM eqs. 37-39: 1 / (w_light + 1 + w_camera) of merging a camera vertex with a light
    vertex, from the camera BSDF's pdf towards and from the light vertex's incoming
    direction and the subpaths' dVCM, dVM."""
    w_light = l_dvcm * mis_vc + l_dvm * mis_power(pdf_c, power)
    w_cam = c_dvcm * mis_vc + c_dvm * mis_power(pdf_c_rev, power)
    return 1.0 / (w_light + 1.0 + w_cam)


@kernel
def connection_weights(pdf_c_a, pdf_l_a, pdf_c_rev, pdf_l_rev, l_dvcm, l_dvc, c_dvcm, c_dvc, power, mis_vm, out):
    for k in range(len(out)):
        out[k] = connection_weight(pdf_c_a[k], pdf_l_a[k], pdf_c_rev[k], pdf_l_rev[k], l_dvcm[k], l_dvc[k],
                                   c_dvcm[k], c_dvc[k], power, mis_vm)


@kernel
def merge_weights(l_dvcm, l_dvm, pdf_c, c_dvcm, c_dvm, pdf_c_rev, power, mis_vc, out):
    for k in range(len(out)):
        out[k] = merge_weight(l_dvcm[k], l_dvm[k], pdf_c[k], c_dvcm[k], c_dvm[k], pdf_c_rev[k], power, mis_vc)


@kernel
def connection_terms(rows, lights, beta, light_beta, f_c, f_l, pdf_c, pdf_l, pdf_c_rev, pdf_l_rev, cos_c, cos_l,
                     dist2, l_dvcm, l_dvc, c_dvcm, c_dvc, power, mis_vm, contrib, ok):
    """Vertex connection of camera vertex rows[k] to light vertex lights[k] (VCM, Georgiev
    et al. 2012, eq. 40; SmallVCM's ConnectVertices): both BSDFs non-zero at the distance
    d^2 > 0, the geometry term G = cos_l cos_c / d^2, the area-measure pdfs of each side
    sampling the other, the weight 1 / (w_light + 1 + w_camera) from the subpaths' dVCM,
    dVC (connection_weight), and the contribution beta_c beta_l f_c f_l G w."""
    for k in range(len(rows)):
        r, j = rows[k], lights[k]
        d2 = dist2[k]
        ok[k] = ((f_c[k, 0] > 0.0 or f_c[k, 1] > 0.0 or f_c[k, 2] > 0.0)
                 and (f_l[k, 0] > 0.0 or f_l[k, 1] > 0.0 or f_l[k, 2] > 0.0) and d2 > 0.0)
        if not ok[k]:
            continue
        g = cos_l[k] * cos_c[k] / d2
        pdf_c_a = pdf_c[k] * cos_l[k] / d2
        pdf_l_a = pdf_l[k] * cos_c[k] / d2
        s = connection_weight(pdf_c_a, pdf_l_a, pdf_c_rev[k], pdf_l_rev[k], l_dvcm[j], l_dvc[j], c_dvcm[r], c_dvc[r],
                              power, mis_vm) * g
        for c in range(3):
            contrib[k, c] = beta[r, c] * light_beta[j, c] * f_c[k, c] * f_l[k, c] * s


@kernel
def add_merges(out, path, rows, lights, beta, light_beta, f_c, pdf_c, pdf_c_rev, cos_ratio, l_dvcm, l_dvm, c_dvcm,
               c_dvm, power, mis_vc, vm_norm):
    """Vertex merging of camera vertex rows[k] with light vertex lights[k] (Georgiev et al.
    2012, eqs. 37-39; SmallVCM's MergeAtVertex): where f_c > 0, the weight merge_weight
    and out[path[rows[k]]] +=
    beta_c beta_l f_c w vm_norm cos_ratio (vm_norm = 1 / (pi r^2 n_light paths))."""
    for k in range(len(rows)):
        if not (f_c[k, 0] > 0.0 or f_c[k, 1] > 0.0 or f_c[k, 2] > 0.0):
            continue
        r, j = rows[k], lights[k]
        s = merge_weight(l_dvcm[j], l_dvm[j], pdf_c[k], c_dvcm[r], c_dvm[r], pdf_c_rev[k], power, mis_vc) * vm_norm \
            * cos_ratio[k]
        a = path[r]
        for c in range(3):
            out[a, c] += beta[r, c] * light_beta[j, c] * f_c[k, c] * s


@device
def usable_sample(radiance, i):
    """A sample the film takes: every channel finite and not negative."""
    for c in range(3):
        v = radiance[i, c]
        if not (math.isfinite(v) and v >= 0.0):
            return False
    return True


@kernel
def add_to_film(pixel, radiance, total, half_total, to_half, samples, half_samples, count_samples):
    """Samples into the film's sums (core.film): each usable one into its pixel's total
    (and half B's with ``to_half``); non-usable ones are dropped and counted (the return
    value).  With ``count_samples`` (camera samples, averaged per pixel) every entry also
    counts in its pixel's sample count, a dropped one too, so the pixel stays an unbiased
    average; light-tracing splats are normalised by the passes instead."""
    dropped = 0
    for i in range(len(pixel)):
        px = pixel[i]
        if count_samples:
            samples[px] += 1.0
            if to_half:
                half_samples[px] += 1.0
        if not usable_sample(radiance, i):
            dropped += 1
            continue
        for c in range(3):
            total[px, c] += radiance[i, c]
            if to_half:
                half_total[px, c] += radiance[i, c]
    return dropped


@kernel
def add_passes_to_film(pixel, radiance, passes, total):
    """The lighting passes of camera samples into the film's sums (core.film): passes[i]
    (passes x RGB) into total[pixel[i]] where the sample's Combined radiance[i] is usable
    (add_to_film keeps it)."""
    for i in range(len(pixel)):
        if not usable_sample(radiance, i):
            continue
        px = pixel[i]
        for k in range(passes.shape[1]):
            for c in range(3):
                total[px, k, c] += passes[i, k, c]


@kernel
def russian_roulette(beta, u, previous, use_previous, alive):
    """Survival q = min(1, max_rgb(beta)), or with ``use_previous`` the photon rule
    q = min(1, max_rgb(beta) / max_rgb(previous)); rows with u >= q die (alive False), the
    survivors' beta is divided by q, in place."""
    for i in range(len(beta)):
        q = max(beta[i, 0], beta[i, 1], beta[i, 2])
        if use_previous:
            old = max(previous[i, 0], previous[i, 1], previous[i, 2])
            q = q / (old if old > 0.0 else 1.0)
        q = min(1.0, q)
        if u[i] < q:
            s = max(q, 1e-300)
            for c in range(3):
                beta[i, c] = beta[i, c] / s
        else:
            alive[i] = False


@kernel
def continue_paths(cont, beta, weight, wi, p, ng, use_roulette, u, rel_offset, floor, keep, next_beta, origin):
    """The bounce from the scattering vertices cont (indices of this bounce's hits) to the
    next rays: throughput beta weight (f cos / pdf), paths with a zero or non-finite one
    end, then, with ``use_roulette``, Russian roulette with survival
    q = min(1, sqrt(max_rgb(throughput))) against u[j] (survivors divided by q): Cycles'
    path_state_continuation_probability, whose square root ends paths later than
    max_rgb alone (less variance a sample for a little more time).  The survivors
    are packed: keep[n] is the hit the n-th one continues from, next_beta its throughput,
    origin its spawned origin along wi.  Returns their number."""
    n = 0
    for j in range(len(cont)):
        i = cont[j]
        b0 = beta[i, 0] * weight[i, 0]
        b1 = beta[i, 1] * weight[i, 1]
        b2 = beta[i, 2] * weight[i, 2]
        if not ((b0 > 0.0 or b1 > 0.0 or b2 > 0.0)
                and math.isfinite(b0) and math.isfinite(b1) and math.isfinite(b2)):
            continue
        if use_roulette:
            q = min(1.0, math.sqrt(max(b0, b1, b2)))
            if not u[j] < q:
                continue
            s = max(q, 1e-300)
            b0, b1, b2 = b0 / s, b1 / s, b2 / s
        keep[n] = i
        next_beta[n, 0], next_beta[n, 1], next_beta[n, 2] = b0, b1, b2
        spawn_row(p, ng, wi, i, rel_offset, floor, origin, n)
        n += 1
    return n


@kernel
def continue_photons(flux, weight, wi, delta, through, params, rows, p, ng, specular_so_far, first_bounce,
                     caustic_only, u, rel_offset, floor, keep, next_flux, origin, next_specular):
    """A photon bounce (core.photons.trace_photons): flux <- flux weight, Russian roulette
    with survival q = min(1, max_rgb(new eta^2) / max_rgb(old)), eta^2 where wi leaves
    through a dielectric (the other side of a material with a glass lobe: the adjoint's
    1 / eta^2 is a change of convention, not absorption; BSDF.refraction_flux_ratio), the
    survivors divided by q.  A caustic_only photon also ends at its first non-specular
    (neither delta nor rough-glass-only) scattering.  The survivors are packed as in
    continue_paths, with next_specular = every bounce so far specular.  Returns their number."""
    n = 0
    for i in range(len(flux)):
        r = params[rows[i]]
        new0 = flux[i, 0] * weight[i, 0]
        new1 = flux[i, 1] * weight[i, 1]
        new2 = flux[i, 2] * weight[i, 2]
        old_max = max(flux[i, 0], flux[i, 1], flux[i, 2])
        leaves = wi[i, 0] * r[NG] + wi[i, 1] * r[NG + 1] + wi[i, 2] * r[NG + 2] < 0.0
        ratio = r[ETA] * r[ETA] if (leaves and r[W_GLASS] > 0.0) else 1.0
        q = min(1.0, max(new0 * ratio, new1 * ratio, new2 * ratio) / (old_max if old_max > 0.0 else 1.0))
        specular = delta[i] or through[i]
        if not (u[i] < q and q > 0.0 and math.isfinite(new0) and math.isfinite(new1) and math.isfinite(new2)):
            continue
        if caustic_only and not specular:
            continue
        keep[n] = i
        next_flux[n, 0], next_flux[n, 1], next_flux[n, 2] = new0 / q, new1 / q, new2 / q
        next_specular[n] = specular if first_bounce else (specular_so_far[i] and specular)
        spawn_row(p, ng, wi, i, rel_offset, floor, origin, n)
        n += 1
    return n


def warm_up() -> None:
    """Compile (or load) the camera paths' kernels on one-element calls (every render calls
    them)."""
    z3, i1 = np.zeros((1, 3)), np.zeros(1, np.int64)
    add_to_film(i1, z3, z3.copy(), z3.copy(), True, np.zeros(1), np.zeros(1), True)
    one, three, rows = np.ones(1), np.ones((1, 3)), np.zeros(1, np.int64)
    yes = np.ones(1, np.bool_)
    power_heuristics(one, one, np.zeros(1))
    add_rows(np.zeros((1, 3)), rows, three)
    add_emission(np.zeros((1, 3)), rows, three, three, one, one, yes)
    useful_light_samples(one, three, three)
    add_light_samples(np.zeros((1, 3)), rows, three, rows, rows, three, three, one, one, one, yes, yes, 1.0)
    russian_roulette(np.ones((1, 3)), np.zeros(1), three, False, yes.copy())
    continue_paths(rows, three, three, three, three, three, True, np.zeros(1), 1e-5, 1.0, rows.copy(),
                   np.zeros((1, 3)), np.zeros((1, 3)))


def warm_up_light_paths() -> None:
    """Compile (or load) the kernels of light subpaths (connections and merges of bpt / vcm,
    the photons' bounces) and of the lighting passes' film on one-element calls."""
    unit_directions(np.ones((1, 3)), np.zeros(1, np.int64), np.zeros((1, 3)), np.zeros(1, np.int64),
                    np.zeros((1, 3)), np.zeros(1))
    z1, z3, i1 = np.zeros(1), np.zeros((1, 3)), np.zeros(1, np.int64)
    connection_terms(i1, i1, z3, z3, z3, z3, z1, z1, z1, z1, z1, z1, z1, z1, z1, z1, z1, True, 0.0, z3.copy(),
                     np.zeros(1, np.bool_))
    add_merges(z3.copy(), i1, i1, i1, z3, z3, z3, z1, z1, z1, z1, z1, z1, z1, True, 0.0, 1.0)
    connection_weights(z1, z1, z1, z1, z1, z1, z1, z1, True, 0.0, np.zeros(1))
    merge_weights(z1, z1, z1, z1, z1, z1, True, 0.0, np.zeros(1))
    add_passes_to_film(i1, z3, np.zeros((1, 1, 3)), np.zeros((1, 1, 3)))
    three, rows = np.ones((1, 3)), np.zeros(1, np.int64)
    no = np.zeros(1, np.bool_)
    continue_photons(three, three, three, no, no, np.ones((1, WIDTH)), rows, three, three, no, True, False, np.zeros(1),
                     1e-5, 1.0, rows.copy(), np.zeros((1, 3)), np.zeros((1, 3)), no.copy())
