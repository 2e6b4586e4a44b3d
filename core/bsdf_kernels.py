"""The BSDF's evaluation and sampling as compiled kernels, one row (hit) at a time.

core.bsdf builds, per batch of hits, one float64 row of parameters per hit (the columns
below: frame, lobe weights and colours, roughness, IOR, lobe choice ...); these kernels
evaluate and sample that material.  The model and its references are in core.bsdf's
docstring; the functions here are its scalar form.  Vectors are 3-tuples.
"""
from __future__ import annotations

import math

import numpy as np

from .jit import borrowed, called, device, kernel, plain, row_layout
from .warp_kernels import cosine_hemisphere, orthonormal_basis

COS_EPS = 1.0e-7
INV_PI = 1.0 / math.pi
HIDE_DIFFUSE = 1
HIDE_GLOSSY = 2
HIDE_TRANSMISSION = 4

# -- the parameter row ----------------------------------------------------------------------
_NAMES = [
    # What every evaluation reads first (one row is read at random by VCM's connections and
    # merges: the hot columns share the first cache lines).
    ("WO", 3), ("WOL", 3), ("T", 3), ("S", 3), ("NS", 3), ("NG", 3), ("P", 6), ("DIFFUSE_COLOR", 3),
    ("W_SPEC", 1), ("W_METAL", 1), ("W_GLASS", 1), ("W_TRANSLUCENT", 1), ("W_COAT", 1), ("SPEC", 1),
    ("GLOSSY_DELTA", 1), ("GLASS_DELTA", 1), ("BUMP_ALPHA2", 1), ("A2", 1), ("IOR", 1), ("ETA", 1),
    ("LAYER_ROUGH", 1), ("LAYER_X", 1), ("LAYER_Z", 1), ("BECKMANN", 1), ("REFRACTION_ONLY", 1),
    ("DIFFUSE_BASE", 3), ("DIFFUSE_BASE_MAX", 1), ("METAL_COLOR", 3), ("MS_METAL", 3), ("GLASS_COLOR", 3),
    ("TRANSLUCENT_COLOR", 3), ("COAT_IOR", 1), ("COAT_A2", 1), ("COAT_DELTA", 1), ("COAT_TINT", 3), ("COAT_WO", 3),
    ("NS_SMOOTH", 3), ("P_METAL_RAW", 1), ("P_GLASS_RAW", 1), ("P_TRANSLUCENT_RAW", 1), ("BASE", 3),
    ("DELTA_ONLY", 1), ("E_WO", 1),
]
COLUMNS, WIDTH = row_layout(_NAMES)

(WO, WOL, T, S, NS, NG, P, DIFFUSE_COLOR, W_SPEC, W_METAL, W_GLASS, W_TRANSLUCENT, W_COAT, SPEC, GLOSSY_DELTA,
 GLASS_DELTA, BUMP_ALPHA2, A2, IOR, ETA, LAYER_ROUGH, LAYER_X, LAYER_Z, BECKMANN, REFRACTION_ONLY, DIFFUSE_BASE,
 DIFFUSE_BASE_MAX, METAL_COLOR, MS_METAL, GLASS_COLOR, TRANSLUCENT_COLOR, COAT_IOR, COAT_A2, COAT_DELTA, COAT_TINT,
 COAT_WO, NS_SMOOTH, P_METAL_RAW, P_GLASS_RAW, P_TRANSLUCENT_RAW, BASE, DELTA_ONLY, E_WO) = \
    (COLUMNS[n][0] for n, _ in _NAMES)


# -- vectors ------------------------------------------------------------------------------------
@device
def vec(r, c):
    return (r[c], r[c + 1], r[c + 2])


@device
def vdot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@device
def vscale(a, s):
    return (a[0] * s, a[1] * s, a[2] * s)


@device
def vadd(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@device
def vnormalize(a):
    n = math.sqrt(vdot(a, a))
    if n > 0.0:
        return (a[0] / n, a[1] / n, a[2] / n)
    return a


@device
def vcross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@device
def reflect(w, n):
    c = 2.0 * vdot(w, n)
    return (-w[0] + c * n[0], -w[1] + c * n[1], -w[2] + c * n[2])


@device
def to_local(r, w):
    return (vdot(w, vec(r, T)), vdot(w, vec(r, S)), vdot(w, vec(r, NS)))


@device
def to_world(r, v):
    t, s, n = vec(r, T), vec(r, S), vec(r, NS)
    return (v[0] * t[0] + v[1] * s[0] + v[2] * n[0], v[0] * t[1] + v[1] * s[1] + v[2] * n[1],
            v[0] * t[2] + v[1] * s[2] + v[2] * n[2])


@device
def clip01(x):
    return min(max(x, 0.0), 1.0)


# -- microfacets and Fresnel ---------------------------------------------------------------------
@device
def fresnel_dielectric(cos_i, eta):
    """Unpolarised Fresnel reflectance; cos_i >= 0 on the incident side, eta = n_t / n_i."""
    c = clip01(cos_i)
    sin2_t = (1.0 - c * c) / (eta * eta)
    if sin2_t >= 1.0:
        return 1.0
    cos_t = math.sqrt(max(0.0, 1.0 - sin2_t))
    rs = (c - eta * cos_t) / max(c + eta * cos_t, 1e-30)
    rp = (eta * c - cos_t) / max(eta * c + cos_t, 1e-30)
    return 0.5 * (rs * rs + rp * rp)


@device
def ggx_d(hz, a2):
    if hz <= 0.0:
        return 0.0
    den = hz * hz * (a2 - 1.0) + 1.0
    return a2 / (math.pi * den * den)


@device
def ggx_lambda(wz, a2):
    c2 = max(wz * wz, COS_EPS)
    t2 = max(1.0 - c2, 0.0) / c2
    return 0.5 * (math.sqrt(1.0 + a2 * t2) - 1.0)


@device
def beckmann_d(hz, a2):
    if hz <= 0.0:
        return 0.0
    c2 = max(hz * hz, 1e-300)
    t2 = max(1.0 - c2, 0.0) / c2
    return math.exp(-t2 / a2) / (math.pi * a2 * c2 * c2)


@device
def beckmann_lambda(wz, a2):
    c2 = max(wz * wz, COS_EPS)
    s2 = a2 * max(1.0 - c2, 0.0) / c2
    if s2 < 0.39:
        return 0.0
    a = 1.0 / math.sqrt(max(s2, 1e-300))
    return ((0.396 * a - 1.259) * a + 1.0) / ((2.181 * a + 3.535) * a)


@device
def distribution(r, hz, wo_z, wi_z, a2):
    """D(h), Lambda(wo), Lambda(wi) and the Beckmann D for the sampling density (GGX rows:
    the same D)."""
    if r[BECKMANN] > 0.0:
        d = beckmann_d(hz, a2)
        return d, beckmann_lambda(wo_z, a2), beckmann_lambda(wi_z, a2), d
    return ggx_d(hz, a2), ggx_lambda(wo_z, a2), ggx_lambda(wi_z, a2), 0.0


@device
def ggx_sample_visible(wo, alpha, u1, u2):
    """A microfacet normal from the visible-normal distribution D_wo (Heitz 2018)."""
    vh = vnormalize((alpha * wo[0], alpha * wo[1], wo[2]))
    lensq = vh[0] * vh[0] + vh[1] * vh[1]
    if lensq > 0.0:
        inv = 1.0 / math.sqrt(lensq)
        t1 = (-vh[1] * inv, vh[0] * inv, 0.0)
    else:
        t1 = (1.0, 0.0, 0.0)
    t2 = vcross(vh, t1)
    rr = math.sqrt(u1)
    phi = 2.0 * math.pi * u2
    p1 = rr * math.cos(phi)
    p2 = rr * math.sin(phi)
    s = 0.5 * (1.0 + vh[2])
    p2 = (1.0 - s) * math.sqrt(max(0.0, 1.0 - p1 * p1)) + s * p2
    pz = math.sqrt(max(0.0, 1.0 - p1 * p1 - p2 * p2))
    nh = (p1 * t1[0] + p2 * t2[0] + pz * vh[0], p1 * t1[1] + p2 * t2[1] + pz * vh[1],
          p1 * t1[2] + p2 * t2[2] + pz * vh[2])
    return vnormalize((alpha * nh[0], alpha * nh[1], max(nh[2], 1e-9)))


@device
def beckmann_sample(alpha, u1, u2):
    """A microfacet normal with density D(h) h.z (Walter et al. 2007, eqs. 28-29)."""
    t2 = -(alpha * alpha) * math.log1p(-min(max(u1, 0.0), 1.0 - 1e-16))
    cos_t = 1.0 / math.sqrt(1.0 + t2)
    sin_t = math.sqrt(max(0.0, 1.0 - cos_t * cos_t))
    phi = 2.0 * math.pi * u2
    return (sin_t * math.cos(phi), sin_t * math.sin(phi), cos_t)


@device
def trilinear(table, x, y, z):
    nx, ny, nz = table.shape
    x = min(max(x, 0.0), nx - 1.0)
    y = min(max(y, 0.0), ny - 1.0)
    z = min(max(z, 0.0), nz - 1.0)
    i, j, k = min(int(x), nx - 2), min(int(y), ny - 2), min(int(z), nz - 2)
    fx, fy, fz = x - i, y - j, z - k
    out = 0.0
    for dx in range(2):
        wx = fx if dx else 1.0 - fx
        for dy in range(2):
            wy = fy if dy else 1.0 - fy
            for dz in range(2):
                wz = fz if dz else 1.0 - fz
                out += wx * wy * wz * table[i + dx, j + dy, k + dz]
    return out


# -- the layers ----------------------------------------------------------------------------------
@device
def layer_albedo(r, cos, table_ggx, table_beckmann):
    """E(v) = s R(v): the specular layer's directional albedo at cosine ``cos`` (s F(mu) for
    a mirror, the rough lobe's from core.bsdf.layer_albedo_table otherwise, as Cycles
    estimates it for closure_layering_weight)."""
    if r[SPEC] == 0.0:
        return 0.0
    c = abs(cos)
    e = r[SPEC] * fresnel_dielectric(c, r[IOR])
    if r[LAYER_ROUGH] > 0.0:
        y = c * (table_ggx.shape[1] - 1.0)
        table = table_beckmann if r[BECKMANN] > 0.0 else table_ggx
        e *= trilinear(table, r[LAYER_X], y, r[LAYER_Z])
    return clip01(e)


@device
def coat_attenuation(r, cos_view):
    """A(v): what the coat passes to the layers under it for a view at cosine ``cos_view``
    (core.bsdf's docstring; Cycles: closure_layering_weight of the coat's albedo c F(v.n),
    and Beer's law through the coat, tint^(optical depth 1 / cos_t))."""
    w = r[W_COAT]
    if w <= 0.0:
        return (1.0, 1.0, 1.0)
    c = clip01(abs(cos_view))
    ior = r[COAT_IOR]
    keep = 1.0 - w * fresnel_dielectric(c, ior)
    cos_t = math.sqrt(max(1.0 - (1.0 - c * c) / (ior * ior), 1e-12))
    e = 1.0 / cos_t
    return (keep * (1.0 - w + w * r[COAT_TINT] ** e), keep * (1.0 - w + w * r[COAT_TINT + 1] ** e),
            keep * (1.0 - w + w * r[COAT_TINT + 2] ** e))


@device
def lobe_probabilities(r, cos_out, e_out):
    """Lobe selection probabilities (diffuse, specular, metal, glass, translucent, coat) for
    an outgoing direction at cosine ``cos_out`` to the shading normal: roughly proportional
    to each lobe's albedo (the base lobes' times the coat's attenuation)."""
    p0 = r[DIFFUSE_BASE_MAX] * (1.0 - e_out)
    p1 = r[W_SPEC] * e_out
    p2 = r[P_METAL_RAW]
    p3 = r[P_GLASS_RAW]
    p4 = r[P_TRANSLUCENT_RAW]
    p5 = 0.0
    if r[W_COAT] > 0.0:
        a = coat_attenuation(r, cos_out)
        m = max(a[0], max(a[1], a[2]))
        p0, p1, p2, p3, p4 = p0 * m, p1 * m, p2 * m, p3 * m, p4 * m
        p5 = r[W_COAT] * fresnel_dielectric(abs(cos_out), r[COAT_IOR])
    total = p0 + p1 + p2 + p3 + p4 + p5
    if total <= 0.0:
        return 1.0, 0.0, 0.0, 0.0, 0.0, 0.0
    return p0 / total, p1 / total, p2 / total, p3 / total, p4 / total, p5 / total


@device
def bump_shadowing(alpha2, cos_i):
    """G1 of GGX at the light's cosine to the unperturbed normal (core.bsdf.bump_shadowing)."""
    if alpha2 < 0.0:
        return 1.0
    c = clip01(abs(cos_i))
    if c >= 1.0:
        return 1.0
    if c < 1e-6:
        return 0.0
    t2 = (1.0 - c * c) / max(c * c, 1e-30)
    return 2.0 / (1.0 + math.sqrt(1.0 + max(alpha2, 0.0) * t2))


@device
def adjoint_factor(r, wi):
    """Shading-normal correction for importance transport (Veach 1997, sec. 5.3)."""
    wo, ns, ng = vec(r, WO), vec(r, NS), vec(r, NG)
    num = abs(vdot(wo, ns)) * abs(vdot(wi, ng))
    den = abs(vdot(wo, ng)) * abs(vdot(wi, ns))
    if den > COS_EPS * COS_EPS:
        return num / max(den, 1e-300)
    return 0.0


@device
def glossy(r, wo, wi, reverse):
    """GGX (or Beckmann) reflection of the specular and metal lobes: the value without
    Fresnel and cosine, wo.h for the Fresnel term, and the visible-normal sampling pdf of wi
    (both lobes share it) and of wo from wi: G1(wo) D / (4 wo.z) (Heitz 2018, eq. 17 with
    the reflection Jacobian).  Beckmann rows use the Beckmann D and Lambda, and the pdf of
    beckmann_sample, D h.z / (4 wo.h), which is its own reverse (wo.h = wi.h)."""
    a2 = r[A2]
    h = vnormalize(vadd(wo, wi))
    d, lo, li, db = distribution(r, h[2], wo[2], wi[2], a2)
    if not (wi[2] > COS_EPS and wo[2] > COS_EPS):
        return 0.0, clip01(vdot(wo, h)), 0.0, 0.0
    c = clip01(vdot(wo, h))
    ci = max(wi[2], COS_EPS)
    if r[BECKMANN] > 0.0:
        pdf = db * h[2] / (4.0 * max(c, COS_EPS))
        pdf_rev = pdf
    else:
        pdf = d / ((1.0 + lo) * 4.0 * wo[2])
        pdf_rev = d / ((1.0 + li) * 4.0 * ci) if reverse else 0.0
    value = d / ((1.0 + lo + li) * 4.0 * wo[2] * ci)
    return value, c, pdf, pdf_rev


@device
def rough_glass(r, wo, wi, refl, trans, adjoint, eta):
    """GGX / Beckmann dielectric (Walter et al. 2007): value (no cosine, untinted, per unit
    lobe weight) and pdf of local directions, reflection where ``refl``, refraction where
    ``trans``.

    Reflection: F D G2 / (4 |wo.z| |wi.z|).  Refraction, with h = normalize(wo + eta wi) on
    wo's side: (1 - F) D G2 eta^2 |wo.h| |wi.h| / (|wo.z| |wi.z| (wo.h + eta wi.h)^2), i.e.
    without the radiance's 1/eta^2 (as Cycles and the smooth lobe).  The adjoint is the
    exact transpose, f*(wo, wi) = f(wi, wo) = that / eta^2: a path then has one value
    whichever subpath holds a rough-glass vertex (BPT / VCM connections).  Sampling draws h
    from the visible normals D_wo and reflects with probability F: pdf = F G1 D / (4 wo.z)
    or (1 - F) G1 (wo.h) D / wo.z * eta^2 |wi.h| / (wo.h + eta wi.h)^2.  G2 is
    height-correlated Smith for both (as Cycles).  ``eta`` is the relative IOR (the reverse
    pdf across the interface sees 1 / eta).  Beckmann rows draw h with density D h.z.

    Rows with REFRACTION_ONLY (Blender's Refraction BSDF) have no reflection and no (1 - F)
    in the value or the pdf: Cycles' refraction closure has Fresnel NONE, every visible
    facet refracts, and a facet at total internal reflection gives nothing
    (bsdf_microfacet.h, the refractive closure's ``valid = ... fresnel != 1``)."""
    if not (refl or trans):
        return 0.0, 0.0
    a2 = r[A2]
    if refl:
        h = vnormalize(vadd(wo, wi))
    else:
        h = vnormalize(vadd(wo, vscale(wi, eta)))
    if h[2] < 0.0:
        h = vscale(h, -1.0)
    ch_o = vdot(wo, h)
    ch_i = vdot(wi, h)
    d, lo, li, db = distribution(r, h[2], wo[2], wi[2], a2)
    co = max(wo[2], COS_EPS)
    if r[BECKMANN] > 0.0:
        facet = db * h[2]
    else:
        facet = max(ch_o, 0.0) * d / ((1.0 + lo) * co)
    g2 = 1.0 / (1.0 + lo + li)
    fr = fresnel_dielectric(clip01(ch_o), eta)
    ci = max(abs(wi[2]), COS_EPS)
    only = r[REFRACTION_ONLY] > 0.0
    if refl:
        if ch_o > 0.0 and ch_i > 0.0 and not only:
            return fr * d * g2 / (4.0 * co * ci), fr * facet / (4.0 * max(ch_o, COS_EPS))
        return 0.0, 0.0
    if not (ch_o > 0.0 and ch_i < 0.0 and fr < 1.0):
        return 0.0, 0.0
    if only:
        fr = 0.0          # refraction alone: no (1 - F)
    den = (ch_o + eta * ch_i) ** 2
    if not den > 0.0:
        den = 1.0
    jac = eta * eta * abs(ch_i) / den
    ft = (1.0 - fr) * d * g2 * abs(ch_o) * jac / (co * ci)
    if adjoint:
        ft /= eta * eta
    return ft, (1.0 - fr) * facet * jac


@device
def coat_lobe(r, wo, wi):
    """The coat: GGX reflection with dielectric Fresnel at the coat IOR, times its weight;
    its value and the visible-normal pdfs of wi and of wo."""
    if not (wi[2] > COS_EPS and wo[2] > COS_EPS and r[W_COAT] > 0.0 and r[COAT_DELTA] == 0.0):
        return 0.0, 0.0, 0.0
    a2 = r[COAT_A2]
    h = vnormalize(vadd(wo, wi))
    d = ggx_d(h[2], a2)
    lo = ggx_lambda(wo[2], a2)
    li = ggx_lambda(wi[2], a2)
    ci = max(wi[2], COS_EPS)
    fr = fresnel_dielectric(clip01(vdot(wo, h)), r[COAT_IOR])
    return (r[W_COAT] * fr * d / ((1.0 + lo + li) * 4.0 * wo[2] * ci), d / ((1.0 + lo) * 4.0 * wo[2]),
            d / ((1.0 + li) * 4.0 * ci))


# -- evaluation ----------------------------------------------------------------------------------
@device
def eval_row(r, wi, adjoint, reverse, hidden, by_bounce, table_ggx, table_beckmann):
    """f (no cosine), pdf of wi and (with ``reverse``) pdf of wo from wi, for one row: the
    non-delta lobes (core.bsdf.BSDF.eval).  One compiled function for every caller."""
    return _eval_row(r, wi, plain(adjoint), plain(reverse), plain(hidden), plain(by_bounce), table_ggx,
                     table_beckmann)


@called
def _eval_row(r, wi, adjoint, reverse, hidden, by_bounce, table_ggx, table_beckmann):
    wil = to_local(r, wi)
    wol = vec(r, WOL)
    ng = vec(r, NG)
    cos_ng = vdot(wi, ng)
    same_side = cos_ng > 0.0 and wil[2] > COS_EPS
    other_side = cos_ng < 0.0 and wil[2] < -COS_EPS
    e_wi = layer_albedo(r, wil[2], table_ggx, table_beckmann)
    keep_diffuse = (hidden & HIDE_DIFFUSE) == 0
    keep_glossy = (hidden & HIDE_GLOSSY) == 0
    keep_transmission = (hidden & HIDE_TRANSMISSION) == 0
    both = HIDE_GLOSSY | HIDE_TRANSMISSION
    keep_glass = (hidden & both) != both
    # The base under the specular layer, attenuated for the camera-side view only.
    if adjoint:
        k = (1.0 - e_wi) * INV_PI
        f0, f1, f2 = r[DIFFUSE_BASE] * k, r[DIFFUSE_BASE + 1] * k, r[DIFFUSE_BASE + 2] * k
    else:
        f0, f1, f2 = r[DIFFUSE_COLOR] * INV_PI, r[DIFFUSE_COLOR + 1] * INV_PI, r[DIFFUSE_COLOR + 2] * INV_PI
    if not keep_diffuse:
        f0 = f1 = f2 = 0.0
    if r[BUMP_ALPHA2] >= 0.0:
        light = vec(r, WO) if adjoint else wi
        g = bump_shadowing(r[BUMP_ALPHA2], vdot(light, vec(r, NS_SMOOTH)))
        f0, f1, f2 = f0 * g, f1 * g, f2 * g
    pdf = r[P] * max(wil[2], 0.0) * INV_PI
    pdf_rev = 0.0
    # The reverse lobe choice: as if wi were the outgoing direction.
    p_rev = lobe_probabilities(r, wil[2], e_wi) if reverse else (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    if reverse:
        pdf_rev = p_rev[0] * wol[2] * INV_PI
    if r[GLOSSY_DELTA] == 0.0 and (r[W_SPEC] > 0.0 or r[W_METAL] > 0.0):
        value, c, pg, pg_rev = glossy(r, wol, wil, reverse)
        if keep_glossy and value > 0.0:
            fs = r[W_SPEC] * clip01(r[SPEC] * fresnel_dielectric(c, r[IOR])) * value
            m5 = (1.0 - c) ** 5
            wm = r[W_METAL] * value
            f0 += fs + wm * (r[METAL_COLOR] + (1.0 - r[METAL_COLOR]) * m5) * r[MS_METAL]
            f1 += fs + wm * (r[METAL_COLOR + 1] + (1.0 - r[METAL_COLOR + 1]) * m5) * r[MS_METAL + 1]
            f2 += fs + wm * (r[METAL_COLOR + 2] + (1.0 - r[METAL_COLOR + 2]) * m5) * r[MS_METAL + 2]
        pdf += (r[P + 1] + r[P + 2]) * pg
        if reverse:
            pdf_rev += (p_rev[1] + p_rev[2]) * pg_rev
    if not same_side:
        f0 = f1 = f2 = 0.0
        pdf = 0.0
        pdf_rev = 0.0
    if other_side and r[W_TRANSLUCENT] > 0.0:
        # Diffuse transmission: symmetric in wo and wi, cosine-distributed about -ns.
        if keep_diffuse and (keep_transmission or not by_bounce):
            k = r[W_TRANSLUCENT] * INV_PI
            f0 += r[TRANSLUCENT_COLOR] * k
            f1 += r[TRANSLUCENT_COLOR + 1] * k
            f2 += r[TRANSLUCENT_COLOR + 2] * k
        pdf += r[P + 4] * -wil[2] * INV_PI
        if reverse:
            pdf_rev += p_rev[4] * wol[2] * INV_PI
    if r[GLASS_DELTA] == 0.0 and r[W_GLASS] > 0.0 and (same_side or other_side):
        trans = other_side
        fg, pg = rough_glass(r, wol, wil, same_side, trans, adjoint, r[ETA])
        if by_bounce:
            keep = keep_transmission if trans else keep_glossy
        else:
            keep = keep_transmission if r[REFRACTION_ONLY] > 0.0 else keep_glass
        if keep:
            k = r[W_GLASS] * fg
            if trans:
                f0 += k * r[GLASS_COLOR]
                f1 += k * r[GLASS_COLOR + 1]
                f2 += k * r[GLASS_COLOR + 2]
            else:
                f0 += k
                f1 += k
                f2 += k
        pdf += r[P + 3] * pg
        if reverse:
            if trans:     # across the interface: both flipped to wi's side, relative IOR 1 / eta
                _, pg_rev = rough_glass(r, (wil[0], wil[1], -wil[2]), (wol[0], wol[1], -wol[2]), False, True,
                                        adjoint, 1.0 / r[ETA])
            else:
                _, pg_rev = rough_glass(r, wil, wol, True, False, adjoint, r[ETA])
            pdf_rev += p_rev[3] * pg_rev
    if r[W_COAT] > 0.0:
        # The base under the coat, attenuated for the view: wo, or wi in the adjoint.
        if adjoint:
            a = coat_attenuation(r, wil[2])
        else:
            a = vec(r, COAT_WO)
        f0, f1, f2 = f0 * a[0], f1 * a[1], f2 * a[2]
        p_c = r[P + 5]
        fc, pc, pc_rev = coat_lobe(r, wol, wil)
        if same_side and p_c > 0.0 and keep_glossy:
            f0 += fc
            f1 += fc
            f2 += fc
        if same_side:
            pdf += p_c * pc
            if reverse:
                pdf_rev += p_rev[5] * pc_rev
    if adjoint:
        g = adjoint_factor(r, wi)
        f0, f1, f2 = f0 * g, f1 * g, f2 * g
    return f0, f1, f2, pdf, pdf_rev


@kernel
def bsdf_eval(params, rows, wi, hidden, adjoint, reverse, by_bounce, table_ggx, table_beckmann, f, pdf, pdf_rev,
              cos):
    """Rows ``rows`` of params and directions wi -> f (N,3), pdf (N), pdf_rev (N) and the
    cosine |wi.ns| (N) (filled)."""
    params, table_ggx, table_beckmann = borrowed(params), borrowed(table_ggx), borrowed(table_beckmann)
    for i in range(len(rows)):
        r = params[rows[i]]
        w = (wi[i, 0], wi[i, 1], wi[i, 2])
        f0, f1, f2, p, pr = eval_row(r, w, adjoint, reverse, hidden[i], by_bounce, table_ggx, table_beckmann)
        f[i, 0], f[i, 1], f[i, 2] = f0, f1, f2
        pdf[i] = p
        pdf_rev[i] = pr
        cos[i] = abs(vdot(w, vec(r, NS)))


# -- sampling ------------------------------------------------------------------------------------
@kernel
def bsdf_sample(params, rows, u, adjoint, table_ggx, table_beckmann, wi_out, weight, pdf, delta):
    """Sample wi per row with u (N,3): wi, weight = f |cos| / pdf, pdf (0 for delta samples)
    and the delta flag (core.bsdf.BSDF.sample).  A failed sample has weight 0."""
    params, table_ggx, table_beckmann = borrowed(params), borrowed(table_ggx), borrowed(table_beckmann)
    for i in range(len(rows)):
        r = params[rows[i]]
        u0, u1, u2 = u[i, 0], u[i, 1], u[i, 2]
        # The lobe: the first whose cumulative probability exceeds u0.
        lobe = 5
        cdf = 0.0
        cdf_before_glass = 0.0
        for k in range(5):
            if k == 3:
                cdf_before_glass = cdf
            cdf += r[P + k]
            if u0 < cdf:
                lobe = k
                break
        if lobe == 5:
            cdf_before_glass = r[P] + r[P + 1] + r[P + 2]
        wo = vec(r, WO)
        wol = vec(r, WOL)
        ns = vec(r, NS)
        ng = vec(r, NG)
        glossy_pick = lobe == 1 or lobe == 2
        rough_glass_pick = lobe == 3 and r[GLASS_DELTA] == 0.0
        translucent = lobe == 4
        coat_pick = lobe == 5
        mixture = lobe == 0 or (glossy_pick and r[GLOSSY_DELTA] == 0.0) or rough_glass_pick or translucent \
            or (coat_pick and r[COAT_DELTA] == 0.0)
        w = (0.0, 0.0, 0.0)
        b0 = b1 = b2 = 0.0
        p_out = 0.0
        is_delta = False
        if mixture:
            # Sample the chosen lobe, then weight by the whole non-delta mixture.
            local = cosine_hemisphere(u1, u2)
            refracted = translucent
            failed = False
            if glossy_pick:
                alpha = math.sqrt(r[A2])
                m = beckmann_sample(alpha, u1, u2) if r[BECKMANN] > 0.0 else ggx_sample_visible(wol, alpha, u1, u2)
                local = reflect(wol, m)
            elif coat_pick:
                local = reflect(wol, ggx_sample_visible(wol, math.sqrt(r[COAT_A2]), u1, u2))
            elif translucent:
                local = (local[0], local[1], -local[2])       # the cosine lobe about -ns
            elif rough_glass_pick:
                # Facet normal from D_wo; reflect with probability F, chosen with u0 rescaled
                # to [0, 1) inside the glass lobe's interval.
                alpha = math.sqrt(r[A2])
                m = beckmann_sample(alpha, u1, u2) if r[BECKMANN] > 0.0 else ggx_sample_visible(wol, alpha, u1, u2)
                eta = r[ETA]
                c = clip01(vdot(wol, m))
                fr = fresnel_dielectric(c, eta)
                sel = clip01((u0 - cdf_before_glass) / max(r[P + 3], 1e-300))
                cos_t = math.sqrt(max(0.0, 1.0 - (1.0 - c * c) / (eta * eta)))
                only = r[REFRACTION_ONLY] > 0.0
                if sel < fr and not only:
                    local = reflect(wol, m)
                else:
                    local = vnormalize(vadd(vscale(wol, -1.0 / eta), vscale(m, c / eta - cos_t)))
                    refracted = True
                # Refraction alone at total internal reflection, or a Beckmann facet facing
                # away from wo: the sample fails.
                failed = (only and fr >= 1.0) or vdot(wol, m) <= 0.0
            w = to_world(r, local)
            f0, f1, f2, p, _ = eval_row(r, w, adjoint, False, 0, False, table_ggx, table_beckmann)
            # A reflection leaving below the surface (or a refraction above it) is not where
            # the mixture's pdf counts that lobe: rejected.
            cng = vdot(w, ng)
            if refracted:
                side = local[2] < 0.0 and cng < 0.0
            else:
                side = local[2] > 0.0 and cng > 0.0
            if p > 0.0 and side and not failed:
                p_out = p
                k = abs(vdot(w, ns)) / p
                b0, b1, b2 = f0 * k, f1 * k, f2 * k
        elif glossy_pick:
            # A perfect mirror: the specular layer or metal at roughness ~ 0, under the coat.
            w = reflect(wo, ns)
            c = wol[2]
            is_delta = True
            if lobe == 1:
                p_lobe = r[P + 1]
                fs = r[W_SPEC] * clip01(r[SPEC] * fresnel_dielectric(c, r[IOR]))
                f0 = f1 = f2 = fs
            else:
                p_lobe = r[P + 2]
                m5 = (1.0 - c) ** 5
                f0 = r[W_METAL] * (r[METAL_COLOR] + (1.0 - r[METAL_COLOR]) * m5)
                f1 = r[W_METAL] * (r[METAL_COLOR + 1] + (1.0 - r[METAL_COLOR + 1]) * m5)
                f2 = r[W_METAL] * (r[METAL_COLOR + 2] + (1.0 - r[METAL_COLOR + 2]) * m5)
            if vdot(w, ng) > 0.0 and p_lobe > 0.0:
                b0 = f0 * r[COAT_WO] / p_lobe
                b1 = f1 * r[COAT_WO + 1] / p_lobe
                b2 = f2 * r[COAT_WO + 2] / p_lobe
        elif coat_pick:
            # A perfectly smooth coat.
            w = reflect(wo, ns)
            is_delta = True
            p_lobe = r[P + 5]
            if vdot(w, ng) > 0.0 and p_lobe > 0.0:
                b0 = b1 = b2 = r[W_COAT] * fresnel_dielectric(wol[2], r[COAT_IOR]) / p_lobe
        else:
            # Smooth dielectric: a Fresnel-weighted choice of reflection or refraction.
            is_delta = True
            eta = r[ETA]
            cos_i = wol[2]
            fr = fresnel_dielectric(cos_i, eta)
            only = r[REFRACTION_ONLY] > 0.0
            refl = u1 < fr and not only
            if refl:
                w = reflect(wo, ns)
            else:
                cos_t = math.sqrt(max(0.0, 1.0 - (1.0 - cos_i * cos_i) / (eta * eta)))
                w = vnormalize(vadd(vscale(wo, -1.0 / eta), vscale(ns, cos_i / eta - cos_t)))
            cng = vdot(w, ng)
            side_ok = cng > 0.0 if refl else cng < 0.0
            # Refraction alone (Cycles' sharp refraction closure): nothing at total internal
            # reflection.
            if only and fr >= 1.0:
                side_ok = False
            if side_ok:
                lobe_w = r[W_GLASS] / max(r[P + 3], 1e-300)
                if refl:
                    v0 = v1 = v2 = lobe_w
                else:
                    v0, v1, v2 = r[GLASS_COLOR] * lobe_w, r[GLASS_COLOR + 1] * lobe_w, r[GLASS_COLOR + 2] * lobe_w
                if r[W_COAT] > 0.0:
                    # Under the coat: the view is wo, or wi in the adjoint (the transpose).
                    a = coat_attenuation(r, vdot(w, ns)) if adjoint else vec(r, COAT_WO)
                    v0, v1, v2 = v0 * a[0], v1 * a[1], v2 * a[2]
                if adjoint:
                    # The transpose of the radiance lobe: refraction / eta^2.
                    g = adjoint_factor(r, w) / (1.0 if refl else eta * eta)
                    v0, v1, v2 = v0 * g, v1 * g, v2 * g
                b0, b1, b2 = v0, v1, v2
        wi_out[i, 0], wi_out[i, 1], wi_out[i, 2] = w[0], w[1], w[2]
        weight[i, 0], weight[i, 1], weight[i, 2] = b0, b1, b2
        pdf[i] = p_out
        delta[i] = is_delta


# -- the direction-dependent parts of a new row, and the lobes' tables -----------------------------
@device
def finish_row(r, table_ggx, table_beckmann):
    """Completes a row whose material columns are set: E(wo), the diffuse colour under the
    layer, the coat's attenuation of the view, the lobe choice and the delta-only flag."""
    cos_o = r[WOL + 2]
    e_wo = layer_albedo(r, cos_o, table_ggx, table_beckmann)
    r[E_WO] = e_wo
    for k in range(3):
        r[DIFFUSE_COLOR + k] = r[DIFFUSE_BASE + k] * (1.0 - e_wo)
    a = coat_attenuation(r, cos_o)
    r[COAT_WO], r[COAT_WO + 1], r[COAT_WO + 2] = a[0], a[1], a[2]
    p = lobe_probabilities(r, cos_o, e_wo)
    for k in range(6):
        r[P + k] = p[k]
    glossy_delta = r[GLOSSY_DELTA] > 0.0
    # Every lobe with weight is a delta lobe: next-event estimation is pointless.
    r[DELTA_ONLY] = 1.0 if (r[P] == 0.0 and (r[P + 1] + r[P + 2] == 0.0 or glossy_delta)
                            and (r[P + 3] == 0.0 or r[GLASS_DELTA] > 0.0) and r[P + 4] == 0.0
                            and (r[P + 5] == 0.0 or r[COAT_DELTA] > 0.0)) else 0.0


@kernel
def fresnel_average(eta, steps, out):
    """Favg = int_0^1 2 mu F(mu) dmu per eta, midpoint rule (a layer weight)."""
    for i in range(len(eta)):
        total = 0.0
        for j in range(steps):
            mu = (j + 0.5) / steps
            total += 2.0 * mu * fresnel_dielectric(mu, eta[i])
        out[i] = total / steps


@kernel
def ggx_albedo_grid(mu, alpha, k, delta_alpha, out):
    """E(mu_o, alpha) of single-scatter GGX with F = 1 on the grid, from k x k stratified
    visible-normal samples (weight G2 / G1 = (1 + L(wo)) / (1 + L(wo) + L(wi)))."""
    for i in range(len(mu)):
        m = mu[i]
        wo = (math.sqrt(1.0 - m * m), 0.0, m)
        for j in range(len(alpha)):
            a2 = max(alpha[j], delta_alpha) ** 2
            lo = ggx_lambda(wo[2], a2)
            total = 0.0
            for s in range(k * k):
                h = ggx_sample_visible(wo, alpha[j], (s % k + 0.5) / k, (s // k + 0.5) / k)
                wi = reflect(wo, h)
                if wi[2] > 0.0:
                    total += (1.0 + lo) / (1.0 + lo + ggx_lambda(wi[2], a2))
            out[i, j] = total / (k * k)


@kernel
def layer_albedo_grid(rough, mu, eta_z, u, beckmann, out):
    """rho(r, mu, z) of core.bsdf.layer_albedo_table from the samples u (cells, S, 2), cell
    i * len(mu) + j for roughness i and cosine j:
    the lobe's Fresnel-weighted albedo over its albedo with F = 1 (when below 1), relative
    to the smooth surface's F(mu)."""
    n_s = u.shape[1]
    for i in range(len(rough)):
        alpha = max(rough[i] * rough[i], 1e-4)
        a2 = alpha * alpha
        for j in range(len(mu)):
            m = mu[j]
            wo = (math.sqrt(1.0 - m * m), 0.0, m)
            e1 = 0.0
            ef = np.zeros(len(eta_z))
            for s in range(n_s):
                cell = i * len(mu) + j
                u1, u2 = u[cell, s, 0], u[cell, s, 1]
                if beckmann:
                    h = beckmann_sample(alpha, u1, u2)
                else:
                    h = ggx_sample_visible(wo, alpha, u1, u2)
                wi = reflect(wo, h)
                c = vdot(wo, h)
                w1 = 0.0
                if beckmann:
                    if wi[2] > 0.0 and c > 0.0:
                        w1 = c / ((1.0 + beckmann_lambda(m, a2) + beckmann_lambda(wi[2], a2)) * m * h[2])
                elif wi[2] > 0.0:
                    lo = ggx_lambda(m, a2)
                    w1 = (1.0 + lo) / (1.0 + lo + ggx_lambda(wi[2], a2))
                e1 += w1
                c = clip01(c)
                for z in range(len(eta_z)):
                    ef[z] += fresnel_dielectric(c, eta_z[z]) * w1
            e1 /= n_s
            for z in range(len(eta_z)):
                rr = (ef[z] / n_s) / min(max(e1, 1e-12), 1.0)
                out[i, j, z] = rr / fresnel_dielectric(m, eta_z[z])


# -- building rows from the material table ---------------------------------------------------------
# Per material (core.bsdf.material_table): the columns of core.scene.Materials a BSDF reads,
# NaN colours meaning "the base colour".
_MATERIAL_NAMES = [
    ("M_BASE", 3), ("M_METAL", 1), ("M_ROUGH", 1), ("M_TRANS", 1), ("M_IOR", 1), ("M_SPEC", 1),
    ("M_METAL_COLOR", 3), ("M_GLASS_COLOR", 3), ("M_TRANSLUCENT", 1), ("M_TRANSLUCENT_COLOR", 3),
    ("M_COAT", 1), ("M_COAT_ROUGH", 1), ("M_COAT_IOR", 1), ("M_COAT_TINT", 3), ("M_REFRACTION_ONLY", 1),
    ("M_BECKMANN", 1), ("M_MULTISCATTER", 1), ("M_BUMP_CORRECTION", 1),
]
MATERIAL_COLUMNS, MATERIAL_WIDTH = row_layout(_MATERIAL_NAMES)
(M_BASE, M_METAL, M_ROUGH, M_TRANS, M_IOR, M_SPEC, M_METAL_COLOR, M_GLASS_COLOR, M_TRANSLUCENT,
 M_TRANSLUCENT_COLOR, M_COAT, M_COAT_ROUGH, M_COAT_IOR, M_COAT_TINT, M_REFRACTION_ONLY, M_BECKMANN, M_MULTISCATTER,
 M_BUMP_CORRECTION) = (MATERIAL_COLUMNS[n][0] for n, _ in _MATERIAL_NAMES)


@device
def sign(x):
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


@device
def multiscatter_factor(table, mu_o, alpha):
    """(1 - E) / E of single-scatter GGX at (mu_o, alpha) (Turquin et al. 2019: the metal
    lobe's energy compensation f_ms = f_ss (1 + F0 (1 - E) / E)), bilinear in the table."""
    nm, na = table.shape
    x = min(max(mu_o * nm - 0.5, 0.0), nm - 1.0)
    y = min(max(alpha * na - 0.5, 0.0), na - 1.0)
    i, j = min(int(x), nm - 2), min(int(y), na - 2)
    fx, fy = x - i, y - j
    e = ((1 - fx) * (1 - fy) * table[i, j] + fx * (1 - fy) * table[i + 1, j]
         + (1 - fx) * fy * table[i, j + 1] + fx * fy * table[i + 1, j + 1])
    e = min(max(e, 1e-3), 1.0)
    return (1.0 - e) / e


@device
def lobe_color(m, col, base, k):
    c = m[col + k]
    return base[k] if math.isnan(c) else c


@kernel
def bsdf_build(params, mat, wo_in, ng_in, ns_in, ns_base_in, mapped, ns_fixed, has_fixed, textured, base_in,
               rough_in, metal_in, own_normal_dot, materials, delta_alpha, coat_delta_alpha, layer_shape, ggx_table,
               table_ggx, table_beckmann):
    """The parameter rows of hits (core.bsdf.BSDF.__init__ has the model): the shading
    frame turned towards wo, the lobes' weights, colours and roughness from the material
    table (or, with ``textured``, base colour, roughness and metallic per hit), then the
    direction-dependent parts (finish_row).  ``ns_fixed`` replaces the shading normal of
    rows ``has_fixed`` (mapped normals made valid for specular reflection)."""
    params, materials, ggx_table = borrowed(params), borrowed(materials), borrowed(ggx_table)
    table_ggx, table_beckmann = borrowed(table_ggx), borrowed(table_beckmann)
    nr = layer_shape[0]
    nz = layer_shape[2]
    for i in range(len(mat)):
        r = params[i]
        m = materials[mat[i]]
        wo = (wo_in[i, 0], wo_in[i, 1], wo_in[i, 2])
        ng = (ng_in[i, 0], ng_in[i, 1], ng_in[i, 2])
        # +1 when wo is on the side the geometric normal points to (outside a closed mesh).
        front = 1.0 if vdot(wo, ng) >= 0.0 else -1.0
        ngf = vscale(ng, front)
        ns_base = (ns_base_in[i, 0], ns_base_in[i, 1], ns_base_in[i, 2])
        if has_fixed[i]:
            nsf = (ns_fixed[i, 0], ns_fixed[i, 1], ns_fixed[i, 2])
        else:
            # The side is decided by the unperturbed normal, as Cycles flips a back-facing
            # mapped normal.
            nsf = vscale((ns_in[i, 0], ns_in[i, 1], ns_in[i, 2]), sign(vdot(ns_base, ng)) * front)
        if not vdot(nsf, ngf) > 0.0:
            nsf = ngf
        # A shading normal that puts wo below its hemisphere is replaced by the true one.
        if not vdot(wo, nsf) > COS_EPS:
            nsf = ngf
        bump = -1.0
        if mapped[i] and m[M_BUMP_CORRECTION] > 0.0:
            cos_d = clip01(abs(vdot(ns_base, nsf)))
            if cos_d < 1.0:
                bump = clip01(0.125 * (1.0 / max(cos_d * cos_d, 1e-12) - 1.0))
        t, s = orthonormal_basis(nsf)
        wol = (vdot(wo, t), vdot(wo, s), max(vdot(wo, nsf), COS_EPS))
        for k in range(3):
            r[WO + k], r[WOL + k], r[T + k], r[S + k] = wo[k], wol[k], t[k], s[k]
            r[NS + k], r[NG + k], r[NS_SMOOTH + k] = nsf[k], ngf[k], ns_base[k]
        r[BUMP_ALPHA2] = bump

        if textured:
            base = (base_in[i, 0], base_in[i, 1], base_in[i, 2])
            rough, metal = rough_in[i], metal_in[i]
        else:
            base = (m[M_BASE], m[M_BASE + 1], m[M_BASE + 2])
            rough, metal = m[M_ROUGH], m[M_METAL]
        trans = m[M_TRANS]
        ior = max(m[M_IOR], 1e-3)
        spec = m[M_SPEC]
        translucent = clip01(m[M_TRANSLUCENT])
        w_coat = clip01(m[M_COAT])
        alpha = max(rough * rough, 0.0)
        glossy_delta = alpha < delta_alpha
        outside = front > 0.0
        if own_normal_dot[i] < 0.0:
            outside = not outside
        w_translucent = (1.0 - metal) * (1.0 - trans) * translucent
        # The diffuse base and its specular layer share the opaque part with the translucent lobe.
        opaque = (1.0 - metal) * (1.0 - trans) * (1.0 - translucent)
        w_glass = (1.0 - metal) * trans
        ms = multiscatter_factor(ggx_table, wol[2], alpha) if m[M_MULTISCATTER] > 0.0 else 0.0
        dmax = 0.0
        mmax = 0.0
        tmax = 0.0
        for k in range(3):
            r[BASE + k] = base[k]
            r[DIFFUSE_BASE + k] = base[k] * opaque
            dmax = max(dmax, base[k] * opaque)
            mc = lobe_color(m, M_METAL_COLOR, base, k)
            r[METAL_COLOR + k] = mc
            mmax = max(mmax, mc)
            r[MS_METAL + k] = 1.0 + mc * ms
            r[GLASS_COLOR + k] = lobe_color(m, M_GLASS_COLOR, base, k)
            tc = lobe_color(m, M_TRANSLUCENT_COLOR, base, k) if translucent > 0.0 else base[k]
            r[TRANSLUCENT_COLOR + k] = tc
            tmax = max(tmax, tc)
            r[COAT_TINT + k] = max(m[M_COAT_TINT + k], 0.0) if w_coat > 0.0 else 1.0
        r[DIFFUSE_BASE_MAX] = dmax
        r[W_SPEC] = opaque * spec
        r[SPEC] = spec
        r[IOR] = ior
        r[A2] = max(alpha, delta_alpha) ** 2
        r[GLOSSY_DELTA] = 1.0 if glossy_delta else 0.0
        r[W_METAL] = metal
        r[W_GLASS] = w_glass
        r[ETA] = ior if outside else 1.0 / ior
        # A smooth dielectric, or one of IOR ~ 1 (Transparent BSDF: refraction does not bend,
        # a rough one would still pass straight through), is a delta lobe.
        r[GLASS_DELTA] = 1.0 if glossy_delta or abs(ior - 1.0) < 1e-4 else 0.0
        r[REFRACTION_ONLY] = 1.0 if m[M_REFRACTION_ONLY] > 0.0 else 0.0
        r[BECKMANN] = 1.0 if m[M_BECKMANN] > 0.0 else 0.0
        r[W_TRANSLUCENT] = w_translucent
        r[W_COAT] = w_coat
        coat_rough = m[M_COAT_ROUGH] if w_coat > 0.0 else 0.0
        coat_alpha = coat_rough * coat_rough
        r[COAT_IOR] = max(m[M_COAT_IOR], 1.0) if w_coat > 0.0 else 1.5
        r[COAT_A2] = max(coat_alpha, coat_delta_alpha) ** 2
        r[COAT_DELTA] = 1.0 if coat_alpha < coat_delta_alpha else 0.0
        # Where the layer is a rough lobe: fractional indices of its roughness and IOR in the
        # layer table (IOR < 1, only reachable by hand, keeps the smooth F).
        r[LAYER_ROUGH] = 1.0 if spec > 0.0 and not glossy_delta and ior >= 1.0 else 0.0
        r[LAYER_X] = math.sqrt(alpha) * (nr - 1.0)
        r[LAYER_Z] = math.sqrt(abs(ior - 1.0) / (ior + 1.0)) * (nz - 1.0)
        # The direction-independent shares of the lobe choice.
        r[P_METAL_RAW] = metal * max(mmax, 0.05)
        r[P_GLASS_RAW] = w_glass
        r[P_TRANSLUCENT_RAW] = w_translucent * tmax
        finish_row(r, table_ggx, table_beckmann)
