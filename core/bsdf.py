"""The surface scattering model, vectorised over hits: one Principled-style material.

Lobes (weights from core.scene.Materials):
  diffuse     (1-m)(1-t)                 base_color (1 - E(v)) / pi, v the camera-side direction
  specular    (1-m)(1-t) s               GGX reflection, dielectric Fresnel at the IOR
  metal       m                          GGX reflection, Schlick Fresnel with F0 = base_color
  glass       (1-m) t                    dielectric: Fresnel reflection / refraction, smooth
                                         (delta) or GGX microfacet (Walter et al. 2007)
                                         or refraction alone ("refraction_only", Cycles'
                                         Refraction BSDF: no Fresnel factor, none at TIR)
  translucent (1-m)(1-t) l               diffuse transmission, color / pi on the other side
                                         (Cycles' bsdf_translucent), cosine sampled
  coat        c, on top of all the above GGX reflection, dielectric Fresnel at the coat IOR
with m = metallic, t = transmission, s = specular weight, l = translucent share; the
diffuse and specular weights above are then times (1 - l).  The coat layers as Cycles'
Principled BSDF does (svm closure.h): everything under it is attenuated by
A(v) = (1 - c F_coat(v.n)) (1 - c + c tint^(1 / cos_t(v))), v the view direction (wo for
radiance; wi in the adjoint, which is the transpose), cos_t the view refracted into the
coat.  The diffuse base under the specular layer is layered as Cycles' Principled BSDF does
it (svm closure.h: closure_layering_weight of the specular closure's albedo, estimated for
the view sd->wi only): with E(v) = s R(v) the layer's directional albedo (s F(mu) for a
mirror; for a rough lobe its Fresnel-weighted albedo over its albedo with F = 1, as Cycles'
bsdf_microfacet_estimate_albedo, from layer_albedo_table), the base is times (1 - E(v)) for
the camera-side direction v alone -- wo for radiance, wi in the adjoint (photons, light
subpaths), which is the transpose f*(wo, wi) = f(wi, wo).  Not reciprocal, but the pair
never reflects more than 1 (the lobe's albedo is at most E(wo), the base's base (1 - E(wo))).

GGX (Trowbridge-Reitz) with alpha = roughness^2 as in Blender, height-correlated Smith
masking-shadowing (Heitz 2014) and visible-normal sampling (Heitz 2018, "Sampling the GGX
distribution of visible normals"); or, for the specular, metal and glass lobes of materials
flagged ``beckmann`` (the coat stays GGX), the Beckmann distribution with Cycles' rational
Smith Lambda, sampled by D(h) cos (Walter et al. 2007).  alpha below DELTA_ALPHA is a
perfect mirror (a delta lobe); the coat's limit is the lower COAT_DELTA_ALPHA.  Reflection
vs. transmission is decided by the geometric normal; shading normals only enter the
cosines, and in the adjoint (photon) direction the shading-normal correction |wo.ns||wi.ng|
/ (|wo.ng||wi.ns|) keeps light transport symmetric (Veach 1997, sec. 5.3).  Refraction,
smooth or rough, carries no 1/eta^2 in radiance (as Cycles: camera paths through closed
dielectrics see the factors cancel, and one crossing an open surface gets Cycles' answer),
and its adjoint is the exact transpose, the radiance value over eta^2 (eta = n on wi's side
/ n on wo's side; see BSDF._rough_glass).  Photons and light subpaths then carry what the
radiance convention implies, so photon mapping, bidirectional connections and the path
tracer agree at an open interface too (a floor lit and seen through a water surface:
tests/core/test_open_interface.py); through closed objects the factors cancel between
entering and leaving, and photons keep carrying flux.
"""
from __future__ import annotations

import numpy as np

from .sampling import INV_PI, cosine_hemisphere, dot, normalize, orthonormal_basis, to_local, to_world
from .scene import ATTR_NORMAL, SURFACE_ATTRS, Materials
from .textures import apply_textures, perturb_normals

DELTA_ALPHA = 1.0e-3
# The coat is a perfect mirror only below this alpha (alpha^2 <= 1e-7, where Cycles' microfacet
# closures stop evaluating): Blender's default coat roughness 0.03 (alpha 9e-4) is a sharp GGX
# lobe there, whose highlight of a point or spot lamp a mirror would lose.
COAT_DELTA_ALPHA = 3.2e-4
LOBE_TRANSLUCENT = 4      # columns of BSDF.p after diffuse, specular, metal, glass
LOBE_COAT = 5
# A lamp's ray visibility toggles (core.scene.Lights) as bits of the ``hidden`` mask of
# BSDF.eval.  Cycles applies them in two ways, both followed here:
#  * light sampling leaves out the closures of the hidden types (surface_shader.h,
#    _surface_shader_exclude): diffuse = the diffuse and translucent lobes (Cycles' diffuse
#    closure range includes Translucent), glossy = the specular, metal and coat lobes,
#    transmission = Refraction-only glass; a Glass closure, glossy and transmissive, goes
#    only when both are hidden;
#  * a BSDF-sampled ray that hits the lamp counts unless its bounce is of a hidden type
#    (light/common.h, is_light_shader_visible_to_path): diffuse bounces (diffuse and
#    translucent), glossy reflections (specular, metal, coat, glass reflection) and any
#    transmission (glass refraction, Refraction, translucent) -- ``by_bounce`` in eval.
HIDE_DIFFUSE = 1
HIDE_GLOSSY = 2
HIDE_TRANSMISSION = 4
COS_EPS = 1.0e-7
DENSITY_GRAZING_COS = 1.0e-3


def fresnel_dielectric(cos_i: np.ndarray, eta: np.ndarray) -> np.ndarray:
    """Unpolarised Fresnel reflectance; cos_i >= 0 on the incident side, eta = n_t / n_i."""
    cos_i = np.clip(cos_i, 0.0, 1.0)
    sin2_t = (1.0 - cos_i * cos_i) / (eta * eta)
    tir = sin2_t >= 1.0
    cos_t = np.sqrt(np.maximum(0.0, 1.0 - sin2_t))
    rs = (cos_i - eta * cos_t) / np.maximum(cos_i + eta * cos_t, 1e-30)
    rp = (eta * cos_i - cos_t) / np.maximum(eta * cos_i + cos_t, 1e-30)
    return np.where(tir, 1.0, 0.5 * (rs * rs + rp * rp))


def fresnel_average(eta: np.ndarray, steps: int = 64) -> np.ndarray:
    """Favg = int_0^1 2 mu F(mu) dmu, midpoint rule (exact enough for a layer weight)."""
    mu = (np.arange(steps) + 0.5) / steps
    f = fresnel_dielectric(mu[None, :], np.asarray(eta, np.float64)[:, None])
    return np.sum(2.0 * mu[None, :] * f, axis=1) / steps


def material_fresnel_average(materials: Materials) -> np.ndarray:
    """Favg per material row, computed once per Materials object (a per-hit integral would
    dominate the cost of building a BSDF)."""
    cached = materials.__dict__.get("_fresnel_average")
    if cached is None or len(cached) != materials.count:
        cached = fresnel_average(np.maximum(materials.ior.astype(np.float64), 1e-3))
        materials.__dict__["_fresnel_average"] = cached
    return cached


def ggx_d(h: np.ndarray, a2: np.ndarray) -> np.ndarray:
    c2 = h[:, 2] ** 2
    den = c2 * (a2 - 1.0) + 1.0
    return np.where(h[:, 2] > 0.0, a2 / (np.pi * den * den), 0.0)


def ggx_lambda(w: np.ndarray, a2: np.ndarray) -> np.ndarray:
    c2 = np.maximum(w[:, 2] ** 2, COS_EPS)
    t2 = np.maximum(1.0 - c2, 0.0) / c2
    return 0.5 * (np.sqrt(1.0 + a2 * t2) - 1.0)


def beckmann_d(h: np.ndarray, a2: np.ndarray) -> np.ndarray:
    """Beckmann normal distribution exp(-tan^2 / a^2) / (pi a^2 cos^4) (Walter et al. 2007,
    eq. 25; alpha = roughness^2 as Blender)."""
    c2 = np.maximum(h[:, 2] ** 2, 1e-300)
    t2 = np.maximum(1.0 - c2, 0.0) / c2
    return np.where(h[:, 2] > 0.0, np.exp(-t2 / a2) / (np.pi * a2 * c2 * c2), 0.0)


def beckmann_lambda(w: np.ndarray, a2: np.ndarray) -> np.ndarray:
    """Smith Lambda of Beckmann in the rational approximation Cycles uses (Walter et al.
    2007, below eq. 27, in a = 1 / (alpha tan): 0 for a >= 1.6; bsdf_microfacet.h,
    bsdf_lambda_from_sqr_alpha_tan_n), within 0.4 % of the erf form."""
    c2 = np.maximum(w[:, 2] ** 2, COS_EPS)
    s2 = a2 * np.maximum(1.0 - c2, 0.0) / c2          # (alpha tan)^2
    a = 1.0 / np.sqrt(np.maximum(s2, 1e-300))
    lam = ((0.396 * a - 1.259) * a + 1.0) / ((2.181 * a + 3.535) * a)
    return np.where(s2 < 0.39, 0.0, lam)              # s2 < 0.39 <=> a > 1.6


def beckmann_sample(alpha: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A microfacet normal with density D(h) h.z (Walter et al. 2007, eqs. 28-29:
    tan^2 = -alpha^2 ln(1 - u1), phi = 2 pi u2).  Not Cycles' visible-normal sampling, but its
    pdf is exact (no Lambda approximation), so the estimator stays unbiased."""
    t2 = -(alpha * alpha) * np.log1p(-np.clip(u[:, 0], 0.0, 1.0 - 1e-16))
    cos_t = 1.0 / np.sqrt(1.0 + t2)
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
    phi = 2.0 * np.pi * u[:, 1]
    return np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=1)


def ggx_sample_visible(wo: np.ndarray, alpha: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A microfacet normal drawn from the visible-normal distribution D_wo (Heitz 2018)."""
    vh = normalize(np.stack([alpha * wo[:, 0], alpha * wo[:, 1], wo[:, 2]], axis=1))
    lensq = vh[:, 0] ** 2 + vh[:, 1] ** 2
    inv = 1.0 / np.sqrt(np.where(lensq > 0.0, lensq, 1.0))
    t1 = np.where((lensq > 0.0)[:, None], np.stack([-vh[:, 1] * inv, vh[:, 0] * inv, np.zeros_like(inv)], 1),
                  np.array([1.0, 0.0, 0.0]))
    t2 = np.cross(vh, t1)
    r = np.sqrt(u[:, 0])
    phi = 2.0 * np.pi * u[:, 1]
    p1 = r * np.cos(phi)
    p2 = r * np.sin(phi)
    s = 0.5 * (1.0 + vh[:, 2])
    p2 = (1.0 - s) * np.sqrt(np.maximum(0.0, 1.0 - p1 * p1)) + s * p2
    nh = p1[:, None] * t1 + p2[:, None] * t2 + np.sqrt(np.maximum(0.0, 1.0 - p1 * p1 - p2 * p2))[:, None] * vh
    return normalize(np.stack([alpha * nh[:, 0], alpha * nh[:, 1], np.maximum(nh[:, 2], 1e-9)], axis=1))


def _material_column(materials, name, mat, default):
    col = getattr(materials, name, None)
    if col is None or len(col) != materials.count:
        return np.full(len(mat), default)
    return col[mat]


def _optional_column(materials, name, mat, default):
    """Column ``name`` per hit as float64; a read-only constant view when no material row
    differs from ``default`` (cached per Materials object), so scenes without translucent,
    coated, Beckmann or refraction-only materials gather nothing for them per hit."""
    uses = materials.__dict__.setdefault("_optional_columns_used", {})
    col = getattr(materials, name, None)
    key = (name, None if col is None else len(col))
    if key not in uses:
        uses[key] = bool(col is not None and len(col) == materials.count and materials.count > 0
                         and np.any(np.asarray(col) != default))
    if not uses[key]:
        return np.broadcast_to(np.float64(default), (len(mat),))
    return col[mat].astype(np.float64)


def bump_shadowing(alpha2: np.ndarray, cos_i: np.ndarray) -> np.ndarray:
    """G1 of GGX with alpha^2 at |cos| of the light to the unperturbed normal; 1 where
    alpha2 < 0 (no mapped normal), 0 at grazing light (see BSDF.bump_alpha2)."""
    c = np.clip(np.abs(cos_i), 0.0, 1.0)
    t2 = (1.0 - c * c) / np.maximum(c * c, 1e-30)
    g = 2.0 / (1.0 + np.sqrt(1.0 + np.maximum(alpha2, 0.0) * t2))
    g = np.where(c < 1e-6, 0.0, g)
    return np.where((alpha2 < 0.0) | (c >= 1.0), 1.0, g)


def _lobe_color(materials, name, mat, base):
    """Per-lobe colour column (NaN or missing -> the base colour)."""
    col = getattr(materials, name, None)
    if col is None or len(col) != materials.count:
        return base
    c = col[mat].astype(np.float64)
    return np.where(np.isnan(c), base, c)


_GGX_ALBEDO = None


def ggx_albedo_table(n_mu: int = 32, n_alpha: int = 32, samples: int = 256) -> np.ndarray:
    """E(mu_o, alpha): directional albedo of single-scatter GGX with F = 1, on a grid
    mu = (i + 0.5) / n, alpha = (j + 0.5) / n, estimated with stratified visible-normal
    samples (weight G2 / G1).  Computed once per process (~0.3 s), on first use."""
    global _GGX_ALBEDO
    if _GGX_ALBEDO is None:
        mu = (np.arange(n_mu) + 0.5) / n_mu
        al = (np.arange(n_alpha) + 0.5) / n_alpha
        M, A = np.meshgrid(mu, al, indexing="ij")
        m, a = np.repeat(M.ravel(), samples), np.repeat(A.ravel(), samples)
        k = int(np.sqrt(samples))
        g = (np.arange(samples) % k + 0.5) / k, (np.arange(samples) // k + 0.5) / (samples // k)
        u = np.stack([np.tile(g[0], M.size), np.tile(g[1], M.size)], axis=1)
        wo = np.stack([np.sqrt(1.0 - m * m), np.zeros_like(m), m], axis=1)
        h = ggx_sample_visible(wo, a, u)
        wi = reflect(wo, h)
        a2 = np.maximum(a, DELTA_ALPHA) ** 2
        lo, li = ggx_lambda(wo, a2), ggx_lambda(wi, a2)
        w = np.where(wi[:, 2] > 0.0, (1.0 + lo) / (1.0 + lo + li), 0.0)
        _GGX_ALBEDO = w.reshape(n_mu, n_alpha, samples).mean(axis=2)
    return _GGX_ALBEDO


_LAYER_TABLES = {}
LAYER_TABLE_SHAPE = (16, 32, 16)      # roughness, cos, z = (|ior - 1| / (ior + 1))^(1/2)


def layer_albedo_table(beckmann: bool = False, samples: int = 1024) -> np.ndarray:
    """rho(r, mu, z) = R / F(mu, eta): the directional albedo R of the specular layer (a GGX,
    or Beckmann, reflection lobe with dielectric Fresnel and weight 1) relative to the smooth
    surface's F(mu), on the grid r = i / 15 (roughness, alpha = r^2), mu = j / 31, z = k / 15
    (eta = (1 + z^2) / (1 - z^2), i.e. F0 = z^4; Cycles' parametrisation).

    R is the lobe's Fresnel-weighted albedo over its albedo with F = 1 (when that is below
    1), which is what Cycles' bsdf_microfacet_estimate_albedo tabulates for the layering of
    an energy-preserving (multiscatter) lobe; it is never below the single-scatter lobe's
    own albedo, so the base (1 - s R) under it never adds energy.  Stratified samples of the
    lobe's own sampling, computed once per process (~1 s)."""
    key = bool(beckmann)
    if key in _LAYER_TABLES:
        return _LAYER_TABLES[key]
    nr, nm, nz = LAYER_TABLE_SHAPE
    r = np.arange(nr) / (nr - 1.0)
    mu = np.clip(np.arange(nm) / (nm - 1.0), 1e-3, 1.0)
    z = np.clip(np.arange(nz) / (nz - 1.0), 1e-4, 0.99)
    eta_z = (1.0 + z * z) / (1.0 - z * z)
    R, M = np.meshgrid(r, mu, indexing="ij")                  # (nr, nm)
    cells = R.size
    k = int(np.sqrt(samples))
    # Jittered strata (midpoints alone miss the lobe's tail, where F rises: -0.7 % at
    # roughness 0.4); a fixed seed keeps the table the same in every process.
    jitter = np.random.default_rng(20261213).random((cells * k * k, 2))
    g0, g1 = np.arange(k * k) % k, np.arange(k * k) // k
    u = (np.stack([np.tile(g0, cells), np.tile(g1, cells)], axis=1) + jitter) / k
    m = np.repeat(M.ravel(), k * k)
    alpha = np.maximum(np.repeat(R.ravel(), k * k) ** 2, 1e-4)
    a2 = alpha * alpha
    wo = np.stack([np.sqrt(1.0 - m * m), np.zeros_like(m), m], axis=1)
    if beckmann:
        h = beckmann_sample(alpha, u)
        wi = reflect(wo, h)
        lo, li = beckmann_lambda(wo, a2), beckmann_lambda(wi, a2)
        c = dot(wo, h)
        w1 = np.where((wi[:, 2] > 0.0) & (c > 0.0), c / ((1.0 + lo + li) * m * h[:, 2]), 0.0)
    else:
        h = ggx_sample_visible(wo, alpha, u)
        wi = reflect(wo, h)
        lo, li = ggx_lambda(wo, a2), ggx_lambda(wi, a2)
        c = dot(wo, h)
        w1 = np.where(wi[:, 2] > 0.0, (1.0 + lo) / (1.0 + lo + li), 0.0)
    e1 = w1.reshape(cells, k * k).mean(axis=1)
    c = np.clip(c, 0.0, 1.0).reshape(cells, k * k)
    w1 = w1.reshape(cells, k * k)
    table = np.empty((nr, nm, nz))
    for iz, eta in enumerate(eta_z):        # 16 slices of the whole (r, mu) grid
        ef = (fresnel_dielectric(c, eta) * w1).mean(axis=1)
        rr = ef / np.clip(e1, 1e-12, 1.0)
        table[:, :, iz] = (rr / fresnel_dielectric(M.ravel(), eta)).reshape(nr, nm)
    table[0] = 1.0                          # roughness 0: the mirror's F(mu) itself
    _LAYER_TABLES[key] = table
    return table


def _trilinear(table, x, y, z):
    """``table`` at fractional indices x, y, z (clamped to the grid)."""
    out = 0.0
    idx = []
    for v, n in zip((x, y, z), table.shape):
        v = np.clip(v, 0.0, n - 1.0)
        i0 = np.minimum(v.astype(np.int64), n - 2)
        idx.append((i0, v - i0))
    (x0, fx), (y0, fy), (z0, fz) = idx
    for dx, wx in ((0, 1.0 - fx), (1, fx)):
        for dy, wy in ((0, 1.0 - fy), (1, fy)):
            for dz, wz in ((0, 1.0 - fz), (1, fz)):
                out = out + wx * wy * wz * table[x0 + dx, y0 + dy, z0 + dz]
    return out


def _multiscatter_factor(materials, mat, mu_o, alpha, f0):
    """Energy compensation of the metal lobe for materials flagged ``multiscatter``
    (Blender's Multiscatter GGX, the default of Glossy and Principled): Turquin et al. 2019,
    f_ms = f_ss (1 + F0 (1 - E(mu_o)) / E(mu_o)).  1 elsewhere."""
    col = getattr(materials, "multiscatter", None)
    n = len(mat)
    if col is None or len(col) != materials.count or not np.any(col[mat] > 0):
        return np.ones((n, 1))
    E = ggx_albedo_table()
    nm, na = E.shape
    x = np.clip(mu_o * nm - 0.5, 0.0, nm - 1.0)
    y = np.clip(alpha * na - 0.5, 0.0, na - 1.0)
    x0, y0 = np.minimum(x.astype(np.int64), nm - 2), np.minimum(y.astype(np.int64), na - 2)
    fx, fy = x - x0, y - y0
    e = ((1 - fx) * (1 - fy) * E[x0, y0] + fx * (1 - fy) * E[x0 + 1, y0]
         + (1 - fx) * fy * E[x0, y0 + 1] + fx * fy * E[x0 + 1, y0 + 1])
    e = np.clip(e, 1e-3, 1.0)
    fac = 1.0 + f0 * ((1.0 - e) / e)[:, None]
    return np.where((col[mat] > 0)[:, None], fac, 1.0)


def reflect(w: np.ndarray, n: np.ndarray) -> np.ndarray:
    return -w + 2.0 * dot(w, n)[:, None] * n


def valid_specular_normal(ng: np.ndarray, wo: np.ndarray, n: np.ndarray) -> np.ndarray:
    """The normal closest to ``n`` whose mirror reflection of ``wo`` stays above the surface
    by min(0.9 wo.ng, 0.01), what Cycles does to bumped / normal-mapped normals of its
    glossy and glass closures (``ensure_valid_specular_reflection``).  ``ng`` and ``wo`` on
    the same side, all unit.

    In the plane of ng and X = (n - (n.ng) ng)/|..|, with n' = sin(phi) X + cos(phi) ng,
    the reflection's height is R.ng = Ix sin(2 phi) + Iz cos(2 phi) (Ix = wo.X,
    Iz = wo.ng): it equals the threshold t at 2 phi = atan2(Ix, Iz) + acos(t / |(Ix, Iz)|),
    the valid angle closest to n (phi = 0, n' = ng, always gives Iz >= t)."""
    iz = np.clip(dot(wo, ng), 0.0, 1.0)
    t = np.minimum(0.9 * iz, 0.01)
    bad = dot(reflect(wo, n), ng) < t
    if not np.any(bad):
        return n
    x = n - dot(n, ng)[:, None] * ng
    xl = np.linalg.norm(x, axis=1)
    bad &= xl > 1e-12
    x = x / np.where(xl > 1e-12, xl, 1.0)[:, None]
    ix = dot(wo, x)
    length = np.sqrt(ix * ix + iz * iz)
    psi = np.arctan2(ix, iz) + np.arccos(np.clip(t / np.maximum(length, 1e-30), -1.0, 1.0))
    phi = np.clip(0.5 * psi, 0.0, 0.5 * np.pi)
    fixed = np.sin(phi)[:, None] * x + np.cos(phi)[:, None] * ng
    return np.where(bad[:, None], fixed, n)


class BSDF:
    """The material at a batch of hits.  Directions are world-space unit vectors pointing
    away from the surface: ``wo`` towards where the path came from."""

    def __init__(self, materials: Materials, mat: np.ndarray, wo: np.ndarray, ng: np.ndarray, ns: np.ndarray,
                 uv: np.ndarray | None = None):
        """``uv`` (N,2): texture coordinates of the hits (textured materials ignore their
        textures without them), or (N, SURFACE_ATTRS) surface attributes (core.scene:
        UV, tangent frame and unperturbed normal) for normal- and bump-mapped materials."""
        self.n = len(mat)
        self.mat = mat
        self.wo = wo
        cos_og = dot(wo, ng)
        # +1 when wo is on the side the geometric normal points to (outside a closed mesh).
        self.front = np.where(cos_og >= 0.0, 1.0, -1.0)
        self.ng = ng * self.front[:, None]
        # Normal / bump maps (needs the surface attributes in ``uv``): the side is decided
        # by the unperturbed normal, as Cycles flips a back-facing mapped normal.
        ns, ns_base, mapped = perturb_normals(materials, mat, uv, ns)
        ns_f = ns * (np.sign(dot(ns_base, ng)) * self.front)[:, None]
        # Blender's "Bump Map Correction" (material setting, on by default) for mapped normals.
        corr = mapped & (_material_column(materials, "bump_correction", mat, 1.0) > 0)
        if np.any(corr):
            # Cycles keeps mapped normals of glossy / glass closures physically plausible
            # (its diffuse closures keep the raw one; the core has one shading normal).
            spec = corr & ((materials.metallic[mat] > 0) | (materials.transmission[mat] > 0)
                           | (materials.specular[mat] > 0))
            if np.any(spec):
                ns_f[spec] = valid_specular_normal(self.ng[spec], wo[spec], ns_f[spec])
        ns_f = np.where((dot(ns_f, self.ng) > 0.0)[:, None], ns_f, self.ng)
        # A shading normal that puts wo below its hemisphere is replaced by the true one.
        ns_f = np.where((dot(wo, ns_f) > COS_EPS)[:, None], ns_f, self.ng)
        self.ns = ns_f
        # Diffuse light on a mapped normal is softened towards grazing incidence on the
        # unperturbed surface, as Cycles' bump_shadowing_term (Conty Estevez et al. 2019,
        # "A microfacet-based shadowing function to solve the bump terminator problem"):
        # times G1_GGX(alpha^2 = clamp(tan^2(d) / 8), |ns0 . w_light|), d the angle between
        # the mapped and the unperturbed normal ns0 (measured against Cycles 5.0).  -1 = off.
        self.bump_alpha2 = np.full(self.n, -1.0)
        if np.any(corr):
            cos_d = np.clip(np.abs(dot(ns_base, ns_f)), 0.0, 1.0)
            tan2 = 1.0 / np.maximum(cos_d * cos_d, 1e-12) - 1.0
            self.bump_alpha2 = np.where(corr & (cos_d < 1.0), np.clip(0.125 * tan2, 0.0, 1.0), -1.0)
        self.ns_smooth = ns_base
        self.t, self.s = orthonormal_basis(ns_f)
        self.wo_local = to_local(wo, self.t, self.s, ns_f)
        self.wo_local[:, 2] = np.maximum(self.wo_local[:, 2], COS_EPS)

        base = materials.base_color[mat].astype(np.float64)
        metal = materials.metallic[mat].astype(np.float64)
        rough = materials.roughness[mat].astype(np.float64)
        trans = materials.transmission[mat].astype(np.float64)
        ior = np.maximum(materials.ior[mat].astype(np.float64), 1e-3)
        spec = materials.specular[mat].astype(np.float64)
        base, rough, metal = apply_textures(materials, mat, uv, base, rough, metal)
        self.uv = np.zeros((self.n, 2)) if uv is None else np.asarray(uv, np.float64)
        self.base = base
        self.metal_color = _lobe_color(materials, "metal_color", mat, base)
        self.glass_color = _lobe_color(materials, "glass_color", mat, base)
        self.refraction_only = _optional_column(materials, "refraction_only", mat, 0.0) > 0
        # Beckmann microfacets for the specular, metal and glass lobes (Blender's Glossy,
        # Glass and Refraction BSDF distribution Beckmann).
        self.beckmann = _optional_column(materials, "beckmann", mat, 0.0) > 0
        translucent = np.clip(_optional_column(materials, "translucent", mat, 0.0), 0.0, 1.0)
        self.translucent_color = (_lobe_color(materials, "translucent_color", mat, base)
                                  if np.any(translucent > 0) else base)
        # Principled coat: weight, GGX alpha (roughness^2), IOR and tint.
        self.w_coat = np.clip(_optional_column(materials, "coat", mat, 0.0), 0.0, 1.0)
        self.coated = self.w_coat > 0.0
        if np.any(self.coated):
            coat_rough = _material_column(materials, "coat_roughness", mat, 0.03).astype(np.float64)
            self.coat_ior = np.maximum(_material_column(materials, "coat_ior", mat, 1.5).astype(np.float64), 1.0)
            tint = getattr(materials, "coat_tint", None)
            self.coat_tint = (np.ones((self.n, 3)) if tint is None or len(tint) != materials.count
                              else np.clip(tint[mat].astype(np.float64), 0.0, None))
        else:
            coat_rough = np.broadcast_to(0.0, (self.n,))
            self.coat_ior = np.broadcast_to(1.5, (self.n,))
            self.coat_tint = np.broadcast_to(1.0, (self.n, 3))
        self.coat_alpha = coat_rough * coat_rough
        self.coat_a2 = np.maximum(self.coat_alpha, COAT_DELTA_ALPHA) ** 2
        self.coat_delta = self.coat_alpha < COAT_DELTA_ALPHA
        self.ms_metal = _multiscatter_factor(materials, mat, self.wo_local[:, 2], rough * rough, self.metal_color)
        self.ior = ior
        self.spec = spec
        self.alpha = np.maximum(rough * rough, 0.0)
        self.a2 = np.maximum(self.alpha, DELTA_ALPHA) ** 2
        self.glossy_delta = self.alpha < DELTA_ALPHA
        # eta = n (wi's side of a refraction) / n (wo's side), sides by the geometric normal.
        # A BSDF rebuilt from a stored vertex gets that vertex's ng, already turned towards
        # wo; the unperturbed corner normal in the surface attributes (core.scene) keeps the
        # surface's own orientation and tells the two apart.
        outside = self.front > 0.0
        if uv is not None and np.ndim(uv) == 2 and np.shape(uv)[1] >= SURFACE_ATTRS:
            own = dot(np.asarray(uv, np.float64)[:, ATTR_NORMAL], ng)
            outside = np.where(own < 0.0, ~outside, outside)
        self.eta = np.where(outside, ior, 1.0 / ior)
        # A smooth dielectric, or one of IOR ~ 1 (Transparent BSDF: refraction does not bend,
        # a rough one would still pass straight through), is a delta lobe.
        self.glass_delta = self.glossy_delta | (np.abs(ior - 1.0) < 1e-4)
        self.w_translucent = (1.0 - metal) * (1.0 - trans) * translucent
        # The diffuse base and its specular layer share the opaque part with the translucent lobe.
        opaque = (1.0 - metal) * (1.0 - trans) * (1.0 - translucent)
        self.w_glass = (1.0 - metal) * trans
        self.w_metal = metal
        self.w_spec = opaque * spec
        # Which lobes occur in this batch at all: evaluation skips the others (a view of a
        # few rows keeps its parent's flags, which only costs it the skipped work).
        self.has_layer = bool(np.any(spec > 0.0))
        # Where the layer is a rough lobe: fractional indices of its roughness and IOR in
        # layer_albedo_table (IOR < 1, only reachable by hand, keeps the smooth F).
        self.layer_rough = (spec > 0.0) & ~self.glossy_delta & (ior >= 1.0)
        self.layer_rough_rows = bool(np.any(self.layer_rough))
        if self.layer_rough_rows:
            nr, _, nz = LAYER_TABLE_SHAPE
            self.layer_x = np.sqrt(self.alpha) * (nr - 1.0)
            self.layer_z = np.sqrt(np.abs(ior - 1.0) / (ior + 1.0)) * (nz - 1.0)
        self.has_bump = bool(np.any(self.bump_alpha2 >= 0.0))
        self.has_glossy = bool(np.any(~self.glossy_delta & ((self.w_spec > 0) | (self.w_metal > 0))))
        self.has_rough_glass = bool(np.any(~self.glass_delta & (self.w_glass > 0)))
        self.has_translucent = bool(np.any(self.w_translucent > 0))
        self.has_coat = bool(np.any(self.coated))
        # The direction-independent shares of the lobe choice (see _lobe_probabilities).
        self.p_metal_raw = self.w_metal * np.maximum(np.max(self.metal_color, axis=1), 0.05)
        self.p_glass_raw = self.w_glass
        self.p_translucent_raw = self.w_translucent * np.max(self.translucent_color, axis=1)
        self.e_wo = self._layer_albedo(self.wo_local[:, 2])
        # The base under the layer without its (1 - E(v)) factor, and its largest channel;
        # diffuse_color is the radiance value's, times (1 - E(wo)) (views of the irradiance
        # cache override it; the adjoint uses diffuse_base and E(wi)).
        self.diffuse_base = base * opaque[:, None]
        self.diffuse_base_max = np.max(self.diffuse_base, axis=1)
        self.diffuse_color = self.diffuse_base * (1.0 - self.e_wo)[:, None]
        self.coat_wo = self._coat_attenuation(self.wo_local[:, 2])
        self.p = self._lobe_probabilities(self.wo_local[:, 2])
        # Every lobe with weight is a delta lobe: next-event estimation is pointless.
        self.delta_only = (self.p[:, 0] == 0.0) & ((self.p[:, 1] + self.p[:, 2] == 0.0) | self.glossy_delta) \
            & ((self.p[:, 3] == 0.0) | self.glass_delta) & (self.p[:, LOBE_TRANSLUCENT] == 0.0) \
            & ((self.p[:, LOBE_COAT] == 0.0) | self.coat_delta)

    # -- helpers ----------------------------------------------------------------------------
    def _lobe_probabilities(self, cos_out, e_out=None):
        """Lobe selection probabilities (N, 6) -- diffuse, specular, metal, glass,
        translucent, coat -- for an outgoing direction at cosine ``cos_out`` to the shading
        normal: roughly proportional to each lobe's albedo (the base lobes' times the coat's
        attenuation)."""
        e_out = self._layer_albedo(cos_out) if e_out is None else e_out
        p = np.empty((self.n, 6))        # filled column by column: VCM asks for millions of rows
        p[:, 0] = self.diffuse_base_max * (1.0 - e_out)
        p[:, 1] = self.w_spec * e_out
        p[:, 2] = self.p_metal_raw
        p[:, 3] = self.p_glass_raw
        p[:, 4] = self.p_translucent_raw
        if self.has_coat:
            p[:, :5] *= np.max(self._coat_attenuation(cos_out), axis=1)[:, None]
            p[:, 5] = self.w_coat * fresnel_dielectric(np.abs(cos_out), self.coat_ior)
        else:
            p[:, 5] = 0.0
        total = p.sum(axis=1)
        empty = total <= 0.0
        p[:, 0] = np.where(empty, 1.0, p[:, 0])
        p /= np.where(empty, 1.0, total)[:, None]
        return p

    @staticmethod
    def _p_column(p, k):
        """Column ``k`` of lobe probabilities ``p``; 0 for a narrower table set by a caller
        that restricts the lobe choice to the first four lobes (the irradiance cache's
        diffuse-only view in core.integrators.photon_mapping)."""
        return p[:, k] if p.shape[1] > k else np.zeros(len(p))

    def _coat_attenuation(self, cos_view):
        """A(v) (N, 3): what the coat passes to the layers under it for a view at cosine
        ``cos_view`` (module docstring; Cycles: closure_layering_weight of the coat's albedo
        c F(v.n), and Beer's law through the coat, tint^(optical depth 1 / cos_t))."""
        if not self.has_coat:
            return np.ones((self.n, 3))
        c = np.clip(np.abs(cos_view), 0.0, 1.0)
        reflect_share = self.w_coat * fresnel_dielectric(c, self.coat_ior)
        cos_t = np.sqrt(np.maximum(1.0 - (1.0 - c * c) / (self.coat_ior * self.coat_ior), 1e-12))
        absorb = self.coat_tint ** (1.0 / cos_t)[:, None]
        return (1.0 - reflect_share)[:, None] * (1.0 - self.w_coat[:, None] + self.w_coat[:, None] * absorb)

    def _coat(self, wo, wi, reverse=False):
        """The coat lobe: GGX reflection (alpha = coat roughness^2) with dielectric Fresnel at
        the coat IOR, value (no cos, times the coat weight) and its visible-normal pdf of wi
        (and of wo from wi)."""
        h = normalize(wo + wi)
        a2 = self.coat_a2
        d = ggx_d(h, a2)
        lo = ggx_lambda(wo, a2)
        li = ggx_lambda(wi, a2)
        valid = (wi[:, 2] > COS_EPS) & (wo[:, 2] > COS_EPS) & self.coated & ~self.coat_delta
        ci = np.maximum(wi[:, 2], COS_EPS)
        fr = fresnel_dielectric(np.clip(dot(wo, h), 0.0, 1.0), self.coat_ior)
        value = np.where(valid, self.w_coat * fr * d / ((1.0 + lo + li) * 4.0 * wo[:, 2] * ci), 0.0)
        pdf = np.where(valid, d / ((1.0 + lo) * 4.0 * wo[:, 2]), 0.0)
        pdf_rev = np.where(valid, d / ((1.0 + li) * 4.0 * ci), 0.0) if reverse else None
        return value, pdf, pdf_rev

    def _layer_albedo(self, cos):
        """E(v) = s R(v): the specular layer's directional albedo at cosine ``cos`` (s F(mu)
        for a mirror, the rough lobe's from layer_albedo_table otherwise, as Cycles estimates
        it for closure_layering_weight)."""
        if not self.has_layer:
            return np.zeros(len(cos))
        c = np.abs(cos)
        e = self.spec * fresnel_dielectric(c, self.ior)
        if self.layer_rough_rows:
            nm = LAYER_TABLE_SHAPE[1]
            y = c * (nm - 1.0)
            rho = _trilinear(layer_albedo_table(False), self.layer_x, y, self.layer_z)
            if np.any(self.beckmann):
                rho = np.where(self.beckmann, _trilinear(layer_albedo_table(True), self.layer_x, y,
                                                          self.layer_z), rho)
            e = e * np.where(self.layer_rough, rho, 1.0)
        return np.clip(e, 0.0, 1.0)

    def _local(self, w):
        return to_local(w, self.t, self.s, self.ns)

    def cos_shading(self, wi: np.ndarray) -> np.ndarray:
        return np.abs(dot(wi, self.ns))

    def _adjoint_factor(self, wi: np.ndarray) -> np.ndarray:
        """Shading-normal correction for importance transport (photons, light paths)."""
        num = np.abs(dot(self.wo, self.ns)) * np.abs(dot(wi, self.ng))
        den = np.abs(dot(self.wo, self.ng)) * np.abs(dot(wi, self.ns))
        return np.where(den > COS_EPS * COS_EPS, num / np.maximum(den, 1e-300), 0.0)

    def _distribution(self, h, wo, wi, a2):
        """D(h), Lambda(wo), Lambda(wi): GGX, or Beckmann on rows flagged ``beckmann``; and
        the Beckmann D for those rows' sampling densities (None when no row has it)."""
        d, lo, li = ggx_d(h, a2), ggx_lambda(wo, a2), ggx_lambda(wi, a2)
        if not np.any(self.beckmann):
            return d, lo, li, None
        b = self.beckmann
        db = beckmann_d(h, a2)
        return (np.where(b, db, d), np.where(b, beckmann_lambda(wo, a2), lo),
                np.where(b, beckmann_lambda(wi, a2), li), db)

    def _glossy(self, wo, wi, a2, reverse=False):
        """GGX reflection values (without cos) of the specular and the metal lobe, and the
        visible-normal sampling pdf of wi (both lobes share it) and, with ``reverse``, of wo
        from wi: G1(wo) D / (4 wo.z) (Heitz 2018, eq. 17 with the reflection Jacobian).
        Rows flagged ``beckmann`` use the Beckmann D and Lambda instead, and the pdf of
        beckmann_sample, D h.z / (4 wo.h), which is its own reverse (wo.h = wi.h)."""
        h = normalize(wo + wi)
        d, lo, li, db = self._distribution(h, wo, wi, a2)
        valid = (wi[:, 2] > COS_EPS) & (wo[:, 2] > COS_EPS)
        c = np.clip(dot(wo, h), 0.0, 1.0)
        ci = np.maximum(wi[:, 2], COS_EPS)
        pdf = np.where(valid, d / ((1.0 + lo) * 4.0 * wo[:, 2]), 0.0)
        pdf_rev = np.where(valid, d / ((1.0 + li) * 4.0 * ci), 0.0) if reverse else None
        if db is not None:
            b = self.beckmann
            pb = np.where(valid, db * h[:, 2] / (4.0 * np.maximum(c, COS_EPS)), 0.0)
            pdf = np.where(b, pb, pdf)
            if reverse:
                pdf_rev = np.where(b, pb, pdf_rev)
        g2 = 1.0 / (1.0 + lo + li)
        value = np.where(valid, d * g2 / (4.0 * wo[:, 2] * ci), 0.0)[:, None]
        return self._fresnel_spec(c) * value, self._fresnel_metal(c) * value, pdf, pdf_rev

    def _rough_glass(self, wo, wi, refl, trans, adjoint, eta=None):
        """GGX dielectric (Walter et al. 2007): value (no cos, untinted, per unit lobe weight)
        and pdf of local directions, reflection where ``refl``, refraction where ``trans``.

        Reflection: F D G2 / (4 |wo.z| |wi.z|).  Refraction, with h = normalize(wo + eta wi)
        on wo's side: (1 - F) D G2 eta^2 |wo.h| |wi.h| / (|wo.z| |wi.z| (wo.h + eta wi.h)^2),
        i.e. without the radiance's 1/eta^2 (as Cycles and the smooth lobe here).  The adjoint
        is the exact transpose, f*(wo, wi) = f(wi, wo) = that / eta^2: a path then has one
        value whichever subpath holds a rough-glass vertex (BPT / VCM connections).  For
        closed objects the factors cancel between entering and leaving.  Sampling draws h
        from the visible normals D_wo and reflects with probability F:
        pdf = F G1 D / (4 wo.z) or (1 - F) G1 (wo.h) D / wo.z * eta^2 |wi.h| / (wo.h + eta wi.h)^2.
        G2 is height-correlated Smith for both (as Cycles).  ``eta`` overrides the relative
        IOR (the reverse pdf across the interface sees 1 / eta).  Rows flagged ``beckmann``
        use the Beckmann D and Lambda and draw h with density D h.z instead.

        Rows with ``refraction_only`` (Blender's Refraction BSDF) have no reflection and no
        (1 - F) in the value or the pdf: Cycles' refraction closure has Fresnel NONE, every
        visible facet refracts, and a facet at total internal reflection gives nothing
        (bsdf_microfacet.h, the refractive closure's ``valid = ... fresnel != 1``)."""
        n = len(wo)
        eta = self.eta if eta is None else eta
        a2 = self.a2
        h = np.where(refl[:, None], wo + wi, wo + eta[:, None] * wi)
        h = normalize(h)
        h = h * np.where(h[:, 2] < 0.0, -1.0, 1.0)[:, None]
        ch_o = dot(wo, h)
        ch_i = dot(wi, h)
        d, lo, li, db = self._distribution(h, wo, wi, a2)
        co = np.maximum(wo[:, 2], COS_EPS)
        # Density of the sampled facet normal: visible normals G1 (wo.h)+ D / wo.z for GGX;
        # D h.z for Beckmann rows (beckmann_sample; Cycles' Glass node distribution Beckmann).
        facet = np.maximum(ch_o, 0.0) * d / ((1.0 + lo) * co)
        if db is not None:
            facet = np.where(self.beckmann, db * h[:, 2], facet)
        g2 = 1.0 / (1.0 + lo + li)
        fr = fresnel_dielectric(np.clip(ch_o, 0.0, 1.0), eta)
        ci = np.maximum(np.abs(wi[:, 2]), COS_EPS)
        f = np.zeros(n)
        pdf = np.zeros(n)
        only = self.refraction_only
        r = refl & (ch_o > 0.0) & (ch_i > 0.0) & ~only
        f = np.where(r, fr * d * g2 / (4.0 * co * ci), f)
        pdf = np.where(r, fr * facet / (4.0 * np.maximum(ch_o, COS_EPS)), pdf)
        t = trans & (ch_o > 0.0) & (ch_i < 0.0) & (fr < 1.0)
        fr = np.where(only, 0.0, fr)        # refraction alone: no (1 - F) below
        den = (ch_o + eta * ch_i) ** 2
        den = np.where(t & (den > 0.0), den, 1.0)
        jac = eta * eta * np.abs(ch_i) / den
        ft = (1.0 - fr) * d * g2 * np.abs(ch_o) * jac / (co * ci)
        if adjoint:
            ft = ft / (eta * eta)
        f = np.where(t, ft, f)
        pdf = np.where(t, (1.0 - fr) * facet * jac, pdf)
        return f, pdf

    def _fresnel_spec(self, c):
        return np.clip(self.spec * fresnel_dielectric(c, self.ior), 0.0, 1.0)[:, None] * np.ones(3)

    def _fresnel_metal(self, c):
        return self.metal_color + (1.0 - self.metal_color) * ((1.0 - c) ** 5)[:, None]

    def _sub(self, idx):
        """A view of this BSDF restricted to rows ``idx`` (for lobe-wise evaluation).  Its
        per-row arrays are gathered from the parent when first used: callers that evaluate
        one pdf for millions of pairs (VCM merging) would otherwise copy ~30 arrays each."""
        sub = object.__new__(BSDF)
        sub.__dict__["_parent"] = self
        sub.__dict__["_rows"] = idx
        sub.n = int(np.count_nonzero(idx)) if idx.dtype == bool else len(idx)
        return sub

    def __getattr__(self, name):
        # Only reached for attributes a view has not gathered yet (see _sub).
        parent = self.__dict__.get("_parent")
        if parent is None or name.startswith("__"):
            raise AttributeError(name)
        value = getattr(parent, name)
        if isinstance(value, np.ndarray) and value.shape[:1] == (parent.n,):
            value = value[self.__dict__["_rows"]]
        self.__dict__[name] = value
        return value

    def refraction_flux_ratio(self, wi: np.ndarray) -> np.ndarray:
        """eta^2 where wi leaves through a dielectric (the other side of the surface of a
        material with a glass lobe), 1 elsewhere: the adjoint weight times this is what the
        photon would carry if refraction conserved flux.  Russian roulette on photons uses
        it (core.photons): the adjoint's 1/eta^2 is a change of convention, not a loss, and
        rouletting on it would kill 1 - 1/eta^2 of the photons entering glass (56 % at IOR
        1.5) to give the survivors eta^2 the power on the way out, doubling the caustic
        map's variance behind a glass object."""
        through = (dot(wi, self.ng) < 0.0) & (self.w_glass > 0.0)
        return np.where(through, self.eta * self.eta, 1.0)

    def density_cos_ratio(self, wi: np.ndarray) -> np.ndarray:
        """|ns.wi| / |ng.wi| for a density estimate at this surface (photon gathering,
        vertex merging): photon density is flux per unit *geometric* area, i.e. irradiance
        about ng, while the BSDF integrates radiance times |ns.wi| (Veach 1997, section
        5.3; it matters with normal maps and smooth-shaded meshes).  0 for photons within
        DENSITY_GRAZING_COS of the geometric plane: their ratio is unbounded (one photon
        would make a firefly) while their share of the flux density is ~cos, i.e. < 0.1 %."""
        num = np.abs(dot(wi, self.ns))
        den = np.abs(dot(wi, self.ng))
        return np.where(den > DENSITY_GRAZING_COS, num / np.maximum(den, DENSITY_GRAZING_COS), 0.0)

    @property
    def rough_glass_only(self) -> np.ndarray:
        """Rows whose only lobe is rough (non-delta) glass.  Camera paths, gather rays and
        caustic photons pass through these as through specular surfaces (the lecture's
        "glossy: continue the path"): a density estimate there would see one side's photons
        only, and light reaching a diffuse surface through rough glass is a caustic."""
        return ~self.glass_delta & (self.w_glass > 0) & (self.p[:, 3] >= 1.0 - 1e-12)

    def nondelta(self) -> tuple["BSDF", np.ndarray]:
        """A copy whose lobe choice is restricted to the non-delta lobes, and the
        probability P_nd the full BSDF gives them (final gathering samples only those)."""
        p = self.p.copy()
        p[:, 3] = np.where(self.glass_delta, 0.0, p[:, 3])
        p[:, 1:3] = np.where(self.glossy_delta[:, None], 0.0, p[:, 1:3])
        if p.shape[1] > LOBE_COAT:
            p[:, LOBE_COAT] = np.where(self.coat_delta, 0.0, p[:, LOBE_COAT])
        total = p.sum(axis=1)
        sub = self._sub(np.arange(self.n))
        sub.p = p / np.where(total > 0, total, 1.0)[:, None]
        return sub, total

    # -- evaluation -----------------------------------------------------------------------------
    def eval(self, wi: np.ndarray, adjoint: bool = False, reverse: bool = False, hidden=None,
             by_bounce: bool = False):
        """f(wo, wi) of the non-delta lobes (no cosine) and their combined sampling pdf of wi.

        ``hidden`` (an int per row of HIDE_* bits, or None) leaves the lobes of those
        categories out of f only; the pdfs stay those of the whole BSDF, as Cycles' light
        sampling does for a lamp hidden from some ray types (surface_shader_bsdf_eval:
        excluded closures add their pdf but not their eval).  The lobes are classified as
        Cycles' light sampling classifies closures, or with ``by_bounce`` as the bounce a
        sample of wi would be (see HIDE_DIFFUSE).

        With ``reverse`` also the reverse pdf: the density with which this surface, reached
        from wi, would sample wo (Veach's p<-, SmallVCM's reverse pdf; VCM's MIS needs it at
        every vertex).  It is computed in this hit's frame, without building a second BSDF:
        the lobe choice as if wi were the outgoing direction (the layer albedo E(wi) sets the
        diffuse and specular shares), every lobe's pdf with the two directions swapped, and
        across a refraction both flipped to wi's side with the relative IOR 1 / eta.  It is
        what a BSDF built at this hit with wo = wi gives wherever the shading normal is
        valid for both directions (always, without normal maps or smooth shading)."""
        wil = self._local(wi)
        wol = self.wo_local
        same_side = (dot(wi, self.ng) > 0.0) & (wil[:, 2] > COS_EPS)
        e_wi = self._layer_albedo(wil[:, 2])
        if hidden is not None:
            hidden = np.asarray(hidden)
            keep_diffuse = ((hidden & HIDE_DIFFUSE) == 0)[:, None]
            keep_glossy = ((hidden & HIDE_GLOSSY) == 0)[:, None]
            keep_transmission = ((hidden & HIDE_TRANSMISSION) == 0)[:, None]
            both = HIDE_GLOSSY | HIDE_TRANSMISSION
            keep_glass = ((hidden & both) != both)[:, None]
        # The base under the specular layer, attenuated for the camera-side view only:
        # (1 - E(wo)) for radiance, (1 - E(wi)) in the adjoint (the transpose; see the
        # module docstring).
        if adjoint:
            f = self.diffuse_base * ((1.0 - e_wi) * INV_PI)[:, None]
        else:
            f = self.diffuse_color * INV_PI
        if hidden is not None:
            f = np.where(keep_diffuse, f, 0.0)
        if self.has_bump:
            # The light's side: wi for radiance, wo for importance (photons, light paths).
            light = self.wo if adjoint else wi
            f = f * bump_shadowing(self.bump_alpha2, dot(light, self.ns_smooth))[:, None]
        pdf = self.p[:, 0] * np.maximum(wil[:, 2], 0.0) * INV_PI
        if reverse:
            p_rev = self._lobe_probabilities(wil[:, 2], e_wi)
            pdf_rev = p_rev[:, 0] * wol[:, 2] * INV_PI
        if self.has_glossy:
            rough = ~self.glossy_delta
            fs, fm, pg, pg_rev = self._glossy(wol, wil, self.a2, reverse)
            r = rough[:, None] if hidden is None else rough[:, None] & keep_glossy
            f = f + np.where(r, self.w_spec[:, None] * fs + self.w_metal[:, None] * fm * self.ms_metal, 0.0)
            pdf = pdf + np.where(rough, (self.p[:, 1] + self.p[:, 2]) * pg, 0.0)
            if reverse:
                pdf_rev = pdf_rev + np.where(rough, (p_rev[:, 1] + p_rev[:, 2]) * pg_rev, 0.0)
        f = np.where(same_side[:, None], f, 0.0)
        pdf = np.where(same_side, pdf, 0.0)
        if reverse:
            pdf_rev = np.where(same_side, pdf_rev, 0.0)
        other_side = (dot(wi, self.ng) < 0.0) & (wil[:, 2] < -COS_EPS)
        if self.has_translucent:
            # Diffuse transmission: symmetric in wo and wi, cosine-distributed about -ns.
            tl = other_side & (self.w_translucent > 0)
            tl_f = tl[:, None] if hidden is None else tl[:, None] & keep_diffuse
            if hidden is not None and by_bounce:
                tl_f = tl_f & keep_transmission        # a diffuse transmission bounce
            f = f + np.where(tl_f, self.translucent_color * (self.w_translucent * INV_PI)[:, None], 0.0)
            pdf = pdf + np.where(tl, self._p_column(self.p, LOBE_TRANSLUCENT) * -wil[:, 2] * INV_PI, 0.0)
            if reverse:
                pdf_rev = pdf_rev + np.where(tl, p_rev[:, LOBE_TRANSLUCENT] * wol[:, 2] * INV_PI, 0.0)
        if self.has_rough_glass:
            rough_glass = ~self.glass_delta & (self.w_glass > 0)
            refl = same_side & rough_glass
            trans = rough_glass & other_side
            fg, pg = self._rough_glass(wol, wil, refl, trans, adjoint)
            tint = np.where(trans[:, None], self.glass_color, 1.0)
            if hidden is not None:
                if by_bounce:
                    keep = np.where(trans[:, None], keep_transmission, keep_glossy)
                else:
                    keep = np.where(self.refraction_only[:, None], keep_transmission, keep_glass)
                tint = np.where(keep, tint, 0.0)
            f = f + (self.w_glass * fg)[:, None] * tint
            pdf = pdf + self.p[:, 3] * pg
            if reverse:
                flip = np.ones((self.n, 3))
                flip[:, 2] = np.where(trans, -1.0, 1.0)
                _, pg_rev = self._rough_glass(wil * flip, wol * flip, refl, trans, adjoint,
                                              eta=np.where(trans, 1.0 / self.eta, self.eta))
                pdf_rev = pdf_rev + p_rev[:, 3] * pg_rev
        if self.has_coat:
            # The base under the coat, attenuated for the view: wo, or wi in the adjoint.
            f = f * (self._coat_attenuation(wil[:, 2]) if adjoint else self.coat_wo)
            p_c = self._p_column(self.p, LOBE_COAT)
            # (a view whose lobe choice leaves the coat out -- p_c = 0 -- evaluates its base only)
            fc, pc, pc_rev = self._coat(wol, wil, reverse)
            coat_f = np.where(same_side & (p_c > 0), fc, 0.0)[:, None]
            f = f + (coat_f if hidden is None else np.where(keep_glossy, coat_f, 0.0))
            pdf = pdf + np.where(same_side, p_c * pc, 0.0)
            if reverse:
                pdf_rev = pdf_rev + np.where(same_side, p_rev[:, LOBE_COAT] * pc_rev, 0.0)
        if adjoint:
            f = f * self._adjoint_factor(wi)[:, None]
        if reverse:
            return f, pdf, pdf_rev
        return f, pdf

    def sample(self, u: np.ndarray, adjoint: bool = False):
        """Sample wi with u (N,3).  Returns wi, weight = f |cos| / pdf, pdf (0 for delta
        samples) and a delta flag.  Samples that fail have weight 0."""
        n = self.n
        cdf = np.cumsum(self.p, axis=1)
        last = self.p.shape[1] - 1
        lobe = np.minimum(np.sum(u[:, :1] >= cdf[:, :last], axis=1), last)
        wi = np.zeros((n, 3))
        weight = np.zeros((n, 3))
        pdf = np.zeros(n)
        delta = np.zeros(n, bool)

        # Diffuse and rough glossy lobes: sample the chosen lobe, then weight by the whole
        # non-delta mixture (one-sample MIS over lobes).
        glossy_pick = (lobe == 1) | (lobe == 2)
        rough_glass = (lobe == 3) & ~self.glass_delta
        translucent = lobe == LOBE_TRANSLUCENT
        coat_pick = lobe == LOBE_COAT
        mixture = (lobe == 0) | (glossy_pick & ~self.glossy_delta) | rough_glass | translucent \
            | (coat_pick & ~self.coat_delta)
        if np.any(mixture):
            idx = np.nonzero(mixture)[0]
            sub = self._sub(idx)
            local = cosine_hemisphere(u[idx, 1:])
            g = glossy_pick[idx]
            if np.any(g):
                m = ggx_sample_visible(sub.wo_local[g], np.sqrt(sub.a2[g]), u[idx[g], 1:])
                bk = sub.beckmann[g]
                if np.any(bk):
                    m[bk] = beckmann_sample(np.sqrt(sub.a2[g][bk]), u[idx[g][bk], 1:])
                local[g] = reflect(sub.wo_local[g], m)
            cp = coat_pick[idx]
            if np.any(cp):
                m = ggx_sample_visible(sub.wo_local[cp], np.sqrt(sub.coat_a2[cp]), u[idx[cp], 1:])
                local[cp] = reflect(sub.wo_local[cp], m)
            rg = rough_glass[idx]
            refracted = translucent[idx].copy()
            failed = np.zeros(len(idx), bool)
            local[refracted, 2] *= -1.0          # translucent: the cosine lobe about -ns
            if np.any(rg):
                # Microfacet normal from D_wo; reflect with probability F, chosen with the
                # lobe-selection number rescaled to [0, 1) inside the glass lobe's interval.
                k = idx[rg]
                wo_l = sub.wo_local[rg]
                m = ggx_sample_visible(wo_l, np.sqrt(sub.a2[rg]), u[k, 1:])
                bk = sub.beckmann[rg]
                if np.any(bk):
                    m[bk] = beckmann_sample(np.sqrt(sub.a2[rg][bk]), u[k[bk], 1:])
                eta = sub.eta[rg]
                c = np.clip(dot(wo_l, m), 0.0, 1.0)
                fr = fresnel_dielectric(c, eta)
                sel = np.clip((u[k, 0] - cdf[k, 2]) / np.maximum(self.p[k, 3], 1e-300), 0.0, 1.0)
                sin2_t = (1.0 - c * c) / (eta * eta)
                cos_t = np.sqrt(np.maximum(0.0, 1.0 - sin2_t))
                refr = -wo_l / eta[:, None] + (c / eta - cos_t)[:, None] * m
                # Refraction alone always refracts; a facet in total internal reflection gives
                # it nothing (the sample fails).
                only = sub.refraction_only[rg]
                refl_pick = (sel < fr) & ~only
                local[rg] = np.where(refl_pick[:, None], reflect(wo_l, m), normalize(refr))
                refracted[rg] = ~refl_pick
                # (a Beckmann facet facing away from wo neither reflects nor refracts it)
                failed[rg] = (only & (fr >= 1.0)) | (dot(wo_l, m) <= 0.0)
            w = to_world(local, sub.t, sub.s, sub.ns)
            f, p = sub.eval(w, adjoint)
            # A reflection that leaves below the surface (or a refraction above it) is not
            # where the mixture's pdf counts that lobe: rejected, or the other side's lobe
            # would be credited with it (rough glass makes both sides non-zero).
            up = (local[:, 2] > 0.0) & (dot(w, sub.ng) > 0.0)
            down = (local[:, 2] < 0.0) & (dot(w, sub.ng) < 0.0)
            ok = (p > 0.0) & np.where(refracted, down, up) & ~failed
            wi[idx] = w
            pdf[idx] = np.where(ok, p, 0.0)
            weight[idx] = np.where(ok[:, None], f * (sub.cos_shading(w) / np.where(ok, p, 1.0))[:, None], 0.0)

        # Perfect mirrors (specular layer or metal with roughness ~ 0).
        mirror = glossy_pick & self.glossy_delta
        if np.any(mirror):
            idx = np.nonzero(mirror)[0]
            sub = self._sub(idx)
            w = reflect(sub.wo, sub.ns)
            c = np.full(len(idx), 1.0) * sub.wo_local[:, 2]
            is_spec = lobe[idx] == 1
            fres = np.where(is_spec[:, None], sub.w_spec[:, None] * sub._fresnel_spec(c),
                            sub.w_metal[:, None] * sub._fresnel_metal(c))
            p_lobe = np.where(is_spec, sub.p[:, 1], sub.p[:, 2])
            ok = (dot(w, sub.ng) > 0.0) & (p_lobe > 0.0)
            wi[idx] = w
            # Under the coat (for a mirror, A(wi) = A(wo)).
            fres = fres * sub.coat_wo
            weight[idx] = np.where(ok[:, None], fres / np.where(ok, p_lobe, 1.0)[:, None], 0.0)
            delta[idx] = True

        # A perfectly smooth coat.
        coat_mirror = coat_pick & self.coat_delta
        if np.any(coat_mirror):
            idx = np.nonzero(coat_mirror)[0]
            sub = self._sub(idx)
            w = reflect(sub.wo, sub.ns)
            fres = sub.w_coat * fresnel_dielectric(sub.wo_local[:, 2], sub.coat_ior)
            p_lobe = sub.p[:, LOBE_COAT]
            ok = (dot(w, sub.ng) > 0.0) & (p_lobe > 0.0)
            wi[idx] = w
            weight[idx] = np.where(ok, fres / np.where(ok, p_lobe, 1.0), 0.0)[:, None] * np.ones(3)
            delta[idx] = True

        # Smooth dielectric: Fresnel-weighted choice of reflection or refraction.
        glass = (lobe == 3) & self.glass_delta
        if np.any(glass):
            idx = np.nonzero(glass)[0]
            sub = self._sub(idx)
            eta = sub.eta
            cos_i = sub.wo_local[:, 2]
            fr = fresnel_dielectric(cos_i, eta)
            refl = (u[idx, 1] < fr) & ~sub.refraction_only
            w_refl = reflect(sub.wo, sub.ns)
            sin2_t = (1.0 - cos_i * cos_i) / (eta * eta)
            cos_t = np.sqrt(np.maximum(0.0, 1.0 - sin2_t))
            w_refr = normalize(-sub.wo / eta[:, None] + (cos_i / eta - cos_t)[:, None] * sub.ns)
            w = np.where(refl[:, None], w_refl, w_refr)
            side_ok = np.where(refl, dot(w, sub.ng) > 0.0, dot(w, sub.ng) < 0.0)
            # Refraction alone (Cycles' sharp refraction closure): weight 1 without the
            # Fresnel choice, nothing at total internal reflection.
            side_ok &= ~(sub.refraction_only & (fr >= 1.0))
            tint = np.where(refl[:, None], 1.0, sub.glass_color)
            lobe_w = sub.w_glass / np.maximum(sub.p[:, 3], 1e-300)
            val = tint * lobe_w[:, None]
            if np.any(sub.coated):
                # Under the coat: the view is wo, or wi in the adjoint (the transpose).
                val = val * (sub._coat_attenuation(dot(w, sub.ns)) if adjoint else sub.coat_wo)
            if adjoint:
                # The transpose of the radiance lobe (module docstring): refraction / eta^2.
                val = val * (sub._adjoint_factor(w) / np.where(refl, 1.0, eta * eta))[:, None]
            wi[idx] = w
            weight[idx] = np.where(side_ok[:, None], val, 0.0)
            delta[idx] = True
        return wi, weight, pdf, delta


def visible_share(bsdf: BSDF, w: np.ndarray, delta: np.ndarray, hidden: np.ndarray,
                  adjoint: bool = False) -> np.ndarray:
    """(N,3): what of a scattering into ``w`` (sampled by ``bsdf``; ``delta`` its flag)
    a lamp hiding the HIDE_* categories ``hidden`` may still light, per channel: f of the
    lobes whose bounce is not of a hidden type over the whole f at w (0 where f is 0), in
    the radiance direction (a camera path's bounce before it hits the lamp) or, with
    ``adjoint``, the importance one (the first bounce of a photon or light subpath, which
    keeps its visible share).  Cycles drops the sample when its bounce is of a hidden type
    (light/common.h, is_light_shader_visible_to_path); this is the expected value of that
    when the lobe choice goes with f, exact where the side decides the bounce (glass), and
    needs no lobe bookkeeping (it is also Cycles' light_visibility_correction of path
    guiding).  A delta bounce's one lobe is glossy when w leaves on the geometric normal's
    side (mirrors, coat, glass reflection), transmission otherwise."""
    share = np.ones((len(w), 3))
    nd = np.nonzero(~delta)[0]
    if len(nd):
        sub = bsdf._sub(nd)
        f_all, _ = sub.eval(w[nd], adjoint=adjoint)
        f_seen, _ = sub.eval(w[nd], adjoint=adjoint, hidden=hidden[nd], by_bounce=True)
        share[nd] = np.divide(f_seen, f_all, out=np.zeros_like(f_all), where=f_all > 0.0)
    dl = np.nonzero(delta)[0]
    if len(dl):
        reflected = dot(w[dl], bsdf.ng[dl]) > 0.0
        bits = np.where(reflected, hidden[dl] & HIDE_GLOSSY, hidden[dl] & HIDE_TRANSMISSION)
        share[dl] = np.where(bits != 0, 0.0, 1.0)[:, None]
    return share
