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
/ n on wo's side; see core.bsdf_kernels.rough_glass).  Photons and light subpaths then carry what the
radiance convention implies, so photon mapping, bidirectional connections and the path
tracer agree at an open interface too (a floor lit and seen through a water surface:
tests/core/test_open_interface.py); through closed objects the factors cancel between
entering and leaving, and photons keep carrying flux.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from . import bsdf_kernels as K
from . import jit
from .sampling import dot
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
HIDE_DIFFUSE, HIDE_GLOSSY, HIDE_TRANSMISSION = K.HIDE_DIFFUSE, K.HIDE_GLOSSY, K.HIDE_TRANSMISSION


@dataclass(frozen=True)
class BSDFContext:
    """How a BSDF is evaluated or sampled (as Mitsuba 3's BSDFContext):

    * ``importance``: the adjoint BSDF, for light transported from the emitters (photons,
      light subpaths): the transpose, with Veach's shading-normal correction (module
      docstring); radiance (camera paths) otherwise;
    * ``hidden``: per row, the HIDE_* bits of the lobe categories a lamp is hidden from
      (None: none); eval leaves them out of f only, the pdfs stay those of the whole BSDF;
    * ``by_bounce``: the hidden lobes are classified by the bounce a sample of wi would be
      (see HIDE_DIFFUSE), otherwise as Cycles' light sampling classifies closures."""
    importance: bool = False
    hidden: np.ndarray | None = None
    by_bounce: bool = False

    def hiding(self, hidden, by_bounce: bool = True) -> "BSDFContext":
        """This context with the lamp bits ``hidden`` (one per row, or None)."""
        return BSDFContext(self.importance, hidden, by_bounce)


RADIANCE = BSDFContext()
IMPORTANCE = BSDFContext(importance=True)
COS_EPS = K.COS_EPS
DENSITY_GRAZING_COS = 1.0e-3


LAYER_TABLE_SHAPE = (16, 32, 16)      # roughness, cos, z = (|ior - 1| / (ior + 1))^(1/2)


def fresnel_average(eta: np.ndarray, steps: int = 64) -> np.ndarray:
    """Favg = int_0^1 2 mu F(mu) dmu, midpoint rule (exact enough for a layer weight)."""
    eta = np.ascontiguousarray(eta, np.float64)
    out = np.empty(len(eta))
    K.fresnel_average(eta, steps, out)
    return out


def material_fresnel_average(materials: Materials) -> np.ndarray:
    """Favg per material row, computed once per Materials object (a per-hit integral would
    dominate the cost of building a BSDF)."""
    cached = materials.__dict__.get("_fresnel_average")
    if cached is None or len(cached) != materials.count:
        cached = fresnel_average(np.maximum(materials.ior.astype(np.float64), 1e-3))
        materials.__dict__["_fresnel_average"] = cached
    return cached


def lobe_color(materials, name, mat, base):
    """Per-lobe colour column (NaN or missing -> the base colour)."""
    col = getattr(materials, name, None)
    if col is None or len(col) != materials.count:
        return base
    c = col[mat].astype(np.float64)
    return np.where(np.isnan(c), base, c)


_GGX_ALBEDO = None
# The albedo tables (computed once per machine by the kernels of these files, ~0.15 s, and
# kept in the kernels' disk cache, core.jit.cached_array).
_TABLE_SOURCES = tuple(os.path.join(os.path.dirname(os.path.abspath(__file__)), name)
                       for name in ("bsdf.py", "bsdf_kernels.py", "warp_kernels.py", "jit.py"))


def ggx_albedo_table(n_mu: int = 32, n_alpha: int = 32, samples: int = 256) -> np.ndarray:
    """E(mu_o, alpha): directional albedo of single-scatter GGX with F = 1, on a grid
    mu = (i + 0.5) / n, alpha = (j + 0.5) / n, estimated with stratified visible-normal
    samples (weight G2 / G1).  Computed once per machine (kept in the disk cache), read once
    per process, on first use."""
    global _GGX_ALBEDO
    if _GGX_ALBEDO is None:
        def compute():
            table = np.empty((n_mu, n_alpha))
            K.ggx_albedo_grid((np.arange(n_mu) + 0.5) / n_mu, (np.arange(n_alpha) + 0.5) / n_alpha,
                              int(np.sqrt(samples)), DELTA_ALPHA, table)
            return table
        _GGX_ALBEDO = jit.cached_array(K.ggx_albedo_grid, f"ggx_albedo-{n_mu}-{n_alpha}-{samples}",
                                       _TABLE_SOURCES, compute)
    return _GGX_ALBEDO


_LAYER_TABLES = {}


def layer_albedo_table(beckmann: bool = False, samples: int = 1024) -> np.ndarray:
    """rho(r, mu, z) = R / F(mu, eta): the directional albedo R of the specular layer (a GGX,
    or Beckmann, reflection lobe with dielectric Fresnel and weight 1) relative to the smooth
    surface's F(mu), on the grid r = i / 15 (roughness, alpha = r^2), mu = j / 31, z = k / 15
    (eta = (1 + z^2) / (1 - z^2), i.e. F0 = z^4; Cycles' parametrisation).

    R is the lobe's Fresnel-weighted albedo over its albedo with F = 1 (when that is below
    1), which is what Cycles' bsdf_microfacet_estimate_albedo tabulates for the layering of
    an energy-preserving (multiscatter) lobe; it is never below the single-scatter lobe's
    own albedo, so the base (1 - s R) under it never adds energy.  Stratified samples of the
    lobe's own sampling, computed once per machine (kept in the disk cache)."""
    key = bool(beckmann)
    if key not in _LAYER_TABLES:
        _LAYER_TABLES[key] = jit.cached_array(
            K.layer_albedo_grid, f"layer_albedo-{'beckmann' if key else 'ggx'}-{samples}", _TABLE_SOURCES,
            lambda: _layer_albedo_table(key, samples))
    return _LAYER_TABLES[key]


def _layer_albedo_table(key: bool, samples: int) -> np.ndarray:
    nr, nm, nz = LAYER_TABLE_SHAPE
    r = np.arange(nr) / (nr - 1.0)
    mu = np.clip(np.arange(nm) / (nm - 1.0), 1e-3, 1.0)
    z = np.clip(np.arange(nz) / (nz - 1.0), 1e-4, 0.99)
    eta_z = (1.0 + z * z) / (1.0 - z * z)
    k = int(np.sqrt(samples))
    cells = nr * nm
    # Jittered strata (midpoints alone miss the lobe's tail, where F rises: -0.7 % at
    # roughness 0.4); a fixed seed keeps the table the same in every process.
    jitter = np.random.default_rng(20261213).random((cells * k * k, 2))
    strata = np.stack([np.arange(k * k) % k, np.arange(k * k) // k], axis=1)
    u = ((np.tile(strata, (cells, 1)) + jitter) / k).reshape(cells, k * k, 2)
    table = np.empty((nr, nm, nz))
    K.layer_albedo_grid(r, mu, eta_z, u, key, table)
    table[0] = 1.0                          # roughness 0: the mirror's F(mu) itself
    return table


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
    reflected = -wo + 2.0 * dot(wo, n)[:, None] * n
    bad = dot(reflected, ng) < t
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


def material_table(materials: Materials) -> np.ndarray:
    """The columns of ``materials`` a BSDF reads, one row per material (core.bsdf_kernels'
    M_* columns; a missing optional column takes its default, a NaN lobe colour means the
    base colour).  Built per BSDF (a few dozen materials: microseconds), so edits to the
    materials' arrays always count."""
    m = materials.count
    table = np.zeros((m, K.MATERIAL_WIDTH))
    columns = (
        ("M_BASE", "base_color", 0.0), ("M_METAL", "metallic", 0.0), ("M_ROUGH", "roughness", 0.0),
        ("M_TRANS", "transmission", 0.0), ("M_IOR", "ior", 1.5), ("M_SPEC", "specular", 0.0),
        ("M_METAL_COLOR", "metal_color", np.nan), ("M_GLASS_COLOR", "glass_color", np.nan),
        ("M_TRANSLUCENT", "translucent", 0.0), ("M_TRANSLUCENT_COLOR", "translucent_color", np.nan),
        ("M_COAT", "coat", 0.0), ("M_COAT_ROUGH", "coat_roughness", 0.03), ("M_COAT_IOR", "coat_ior", 1.5),
        ("M_COAT_TINT", "coat_tint", 1.0), ("M_REFRACTION_ONLY", "refraction_only", 0.0),
        ("M_BECKMANN", "beckmann", 0.0), ("M_MULTISCATTER", "multiscatter", 0.0),
        ("M_BUMP_CORRECTION", "bump_correction", 1.0))
    for key, name, default in columns:
        col, width = K.MATERIAL_COLUMNS[key]
        value = getattr(materials, name, None)
        if value is None or len(value) != m:
            value = default
        table[:, col:col + width] = np.reshape(value, (m, width)) if np.ndim(value) else value
    return table


# Per-row quantities of a BSDF, read from its parameter rows (core.bsdf_kernels' columns):
# attribute name -> column name; flags are stored as 0 / 1.
_FIELDS = {
    "wo": "WO", "wo_local": "WOL", "t": "T", "s": "S", "ns": "NS", "ng": "NG", "ns_smooth": "NS_SMOOTH",
    "bump_alpha2": "BUMP_ALPHA2", "diffuse_base": "DIFFUSE_BASE", "diffuse_color": "DIFFUSE_COLOR",
    "w_spec": "W_SPEC", "spec": "SPEC", "ior": "IOR", "a2": "A2", "w_metal": "W_METAL",
    "metal_color": "METAL_COLOR", "ms_metal": "MS_METAL", "w_glass": "W_GLASS", "glass_color": "GLASS_COLOR",
    "eta": "ETA", "w_translucent": "W_TRANSLUCENT", "translucent_color": "TRANSLUCENT_COLOR", "w_coat": "W_COAT",
    "coat_ior": "COAT_IOR", "coat_a2": "COAT_A2", "coat_tint": "COAT_TINT", "coat_wo": "COAT_WO", "p": "P",
    "base": "BASE", "e_wo": "E_WO",
}
_FLAGS = {"glossy_delta": "GLOSSY_DELTA", "glass_delta": "GLASS_DELTA", "coat_delta": "COAT_DELTA",
          "refraction_only": "REFRACTION_ONLY", "beckmann": "BECKMANN", "delta_only": "DELTA_ONLY"}


def _tables():
    return layer_albedo_table(False), layer_albedo_table(True)


class BSDF:
    """The material at a batch of hits.  Directions are world-space unit vectors pointing
    away from the surface: ``wo`` towards where the path came from.

    Each hit is one row of parameters (core.bsdf_kernels' columns) that the compiled
    kernels evaluate and sample; per-row quantities (``ns``, ``p``, ``w_glass``, ...) are
    read from those rows.  ``view(rows)`` is the BSDF of some of the hits without copying
    their rows; ``nondelta``, ``diffuse_only`` and ``without_diffuse`` restrict the lobe
    choice (final gathering, the irradiance cache)."""

    def __init__(self, materials: Materials, mat: np.ndarray, wo: np.ndarray, ng: np.ndarray, ns: np.ndarray,
                 uv: np.ndarray | None = None):
        """``uv`` (N,2): texture coordinates of the hits (textured materials ignore their
        textures without them), or (N, SURFACE_ATTRS) surface attributes (core.scene:
        UV, tangent frame and unperturbed normal) for normal- and bump-mapped materials."""
        n = len(mat)
        mat = np.asarray(mat, np.int64)
        wo = np.ascontiguousarray(wo, np.float64)
        ng = np.ascontiguousarray(ng, np.float64)
        # Normal / bump maps (needs the surface attributes in ``uv``).
        ns, ns_base, mapped = perturb_normals(materials, mat, uv, ns)
        table = material_table(materials)
        fixed = np.zeros((0, 3))
        has_fixed = np.zeros(n, bool)
        if np.any(mapped):
            # Blender's "Bump Map Correction" (material setting, on by default): Cycles keeps
            # mapped normals of glossy / glass closures physically plausible (its diffuse
            # closures keep the raw one; the core has one shading normal).
            m = table[mat]
            has_fixed = mapped & (m[:, K.M_BUMP_CORRECTION] > 0) & (
                (m[:, K.M_METAL] > 0) | (m[:, K.M_TRANS] > 0) | (m[:, K.M_SPEC] > 0))
            if np.any(has_fixed):
                front = np.where(dot(wo, ng) >= 0.0, 1.0, -1.0)
                ng_f = ng * front[:, None]
                ns_f = ns * (np.sign(dot(ns_base, ng)) * front)[:, None]
                fixed = np.zeros((n, 3))
                fixed[has_fixed] = valid_specular_normal(ng_f[has_fixed], wo[has_fixed], ns_f[has_fixed])
        textured = bool(uv is not None and getattr(materials, "textures", None))
        if textured:
            base = materials.base_color[mat].astype(np.float64)
            rough = materials.roughness[mat].astype(np.float64)
            metal = materials.metallic[mat].astype(np.float64)
            base, rough, metal = apply_textures(materials, mat, uv, base, rough, metal)
        else:
            base, rough, metal = np.zeros((0, 3)), np.zeros(0), np.zeros(0)
        # eta = n (wi's side of a refraction) / n (wo's side), sides by the geometric normal.
        # A BSDF rebuilt from a stored vertex gets that vertex's ng, already turned towards
        # wo; the unperturbed corner normal in the surface attributes (core.scene) keeps the
        # surface's own orientation and tells the two apart.
        if uv is not None and np.ndim(uv) == 2 and np.shape(uv)[1] >= SURFACE_ATTRS:
            own = dot(np.asarray(uv, np.float64)[:, ATTR_NORMAL], ng)
        else:
            own = np.zeros(n)
        P = np.empty((n, K.WIDTH))
        K.bsdf_build(P, mat, wo, ng, np.ascontiguousarray(ns, np.float64), np.ascontiguousarray(ns_base, np.float64),
                     np.ascontiguousarray(mapped, np.bool_), fixed, has_fixed, textured,
                     np.ascontiguousarray(base, np.float64), np.ascontiguousarray(rough, np.float64),
                     np.ascontiguousarray(metal, np.float64), own, table, DELTA_ALPHA, COAT_DELTA_ALPHA,
                     np.asarray(LAYER_TABLE_SHAPE, np.int64), ggx_albedo_table(), *_tables())
        self._params = P
        self._rows = None
        self._mat = mat
        self._uv = np.zeros((n, 2)) if uv is None else np.asarray(uv, np.float64)
        self.n = n

    # -- rows and views ---------------------------------------------------------------------
    def __getattr__(self, name):
        # Per-row quantities from the parameter rows (cached: a view gathers each once).
        d = self.__dict__
        if "_params" not in d:
            raise AttributeError(name)
        if name in ("mat", "uv"):
            base = d["_" + name]
            value = base if d["_rows"] is None else base[d["_rows"]]
        elif name in _FIELDS or name in _FLAGS:
            col, width = K.COLUMNS[_FIELDS.get(name) or _FLAGS[name]]
            cols = col if width == 1 else slice(col, col + width)
            rows = d["_rows"]
            value = d["_params"][:, cols] if rows is None else d["_params"][rows, cols]
            if name in _FLAGS:
                value = value > 0.0
        else:
            raise AttributeError(name)
        d[name] = value
        return value

    def _row_index(self):
        return np.arange(self.n, dtype=np.int64) if self._rows is None else self._rows

    def parameter_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """(the parameter matrix, this BSDF's row indices into it), for kernels outside this
        module that read the rows (core.bsdf_kernels' columns), e.g. core.aovs."""
        return self._params, self._row_index()

    def view(self, idx) -> "BSDF":
        """The BSDF of rows ``idx`` (indices or a mask) of this one, sharing its parameters."""
        idx = np.asarray(idx)
        if idx.dtype == bool:
            idx = np.nonzero(idx)[0]
        out = object.__new__(BSDF)
        out._params = self._params
        out._rows = idx.astype(np.int64) if self._rows is None else self._rows[idx]
        out._mat, out._uv = self._mat, self._uv
        out.n = len(idx)
        return out

    def _with(self, **columns) -> "BSDF":
        """A copy of these rows with some columns replaced (the lobe choice, weights)."""
        P = self._params.copy() if self._rows is None else self._params[self._rows]
        for name, value in columns.items():
            col, width = K.COLUMNS[_FIELDS[name]]
            if width == 1:
                P[:, col] = value
            else:
                P[:, col:col + width] = value
        out = object.__new__(BSDF)
        out._params, out._rows, out.n = P, None, self.n
        out._mat, out._uv = self.mat, self.uv
        return out

    @staticmethod
    def merged(parts, where) -> "BSDF":
        """One BSDF whose rows ``where[k]`` (indices) are copies of ``parts[k]``'s rows: e.g.
        surface points and subsurface walks' exits among progressive photon mapping's
        visible points.  Its ``mat`` keeps each part's own material indices (an exit's are
        its white Lambert material's, core.subsurface.exit_bsdf): a scene's materials are
        not to be indexed by it.  Texture coordinates narrower than the widest part's are
        padded with zeros."""
        n = sum(len(rows) for rows in where)
        params = np.empty((n, parts[0]._params.shape[1]))
        mat = np.empty(n, np.int64)
        uv = np.zeros((n, max(part.uv.shape[1] for part in parts)))
        for part, rows in zip(parts, where):
            own_params, own_rows = part.parameter_rows()
            params[rows] = own_params[own_rows]
            mat[rows] = part.mat
            uv[rows, :part.uv.shape[1]] = part.uv
        out = object.__new__(BSDF)
        out._params, out._rows, out.n = params, None, n
        out._mat, out._uv = mat, uv
        return out

    def nondelta(self) -> tuple["BSDF", np.ndarray]:
        """A copy whose lobe choice is restricted to the non-delta lobes, and the
        probability P_nd the full BSDF gives them (final gathering samples only those)."""
        p = self.p.copy()
        p[:, 3] = np.where(self.glass_delta, 0.0, p[:, 3])
        p[:, 1:3] = np.where(self.glossy_delta[:, None], 0.0, p[:, 1:3])
        p[:, LOBE_COAT] = np.where(self.coat_delta, 0.0, p[:, LOBE_COAT])
        total = p.sum(axis=1)
        return self._with(p=p / np.where(total > 0, total, 1.0)[:, None]), total

    def diffuse_only(self) -> "BSDF":
        """The diffuse lobe alone with a white colour (under the coat, as the full BSDF):
        what the irradiance cache integrates, E = int L cos / pi."""
        p = np.zeros((self.n, 6))
        p[:, 0] = 1.0
        return self._with(diffuse_color=1.0, w_spec=0.0, w_metal=0.0, w_translucent=0.0, p=p)

    def without_diffuse(self) -> "BSDF":
        """The other non-delta lobes, chosen in proportion to their share (the diffuse
        lobe is the irradiance cache's)."""
        p = self.p.copy()
        p[:, 0] = 0.0
        return self._with(diffuse_color=0.0, p=p / p.sum(axis=1, keepdims=True))

    # -- per-row geometry ---------------------------------------------------------------------
    def cos_shading(self, wi: np.ndarray) -> np.ndarray:
        return np.abs(dot(wi, self.ns))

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

    # -- evaluation and sampling (core.bsdf_kernels) --------------------------------------------
    def eval(self, wi: np.ndarray, context: BSDFContext = RADIANCE, reverse: bool = False, with_cos: bool = False):
        """f(wo, wi) of the non-delta lobes (no cosine) and their combined sampling pdf of wi,
        in the ``context`` (radiance or importance; a lamp's hidden lobes are left out of f
        only, the pdfs stay those of the whole BSDF, as Cycles' light sampling does for a lamp
        hidden from some ray types: surface_shader_bsdf_eval's excluded closures add their
        pdf but not their eval).

        With ``reverse`` also the reverse pdf: the density with which this surface, reached
        from wi, would sample wo (Veach's p<-, SmallVCM's reverse pdf; VCM's MIS needs it at
        every vertex).  It is computed in this hit's frame: the lobe choice as if wi were
        the outgoing direction (the layer albedo E(wi) sets the diffuse and specular
        shares), every lobe's pdf with the two directions swapped, and across a refraction
        both flipped to wi's side with the relative IOR 1 / eta.  It is what a BSDF built at
        this hit with wo = wi gives wherever the shading normal is valid for both directions
        (always, without normal maps or smooth shading).

        ``with_cos`` appends |wi . ns| (cos_shading) to what is returned."""
        n = self.n
        f = np.empty((n, 3))
        pdf = np.empty(n)
        pdf_rev = np.empty(n)
        cos = np.empty(n)
        hidden = np.zeros(n, np.int64) if context.hidden is None else np.ascontiguousarray(context.hidden, np.int64)
        K.bsdf_eval(self._params, self._row_index(), np.ascontiguousarray(wi, np.float64), hidden,
                    bool(context.importance), bool(reverse), bool(context.by_bounce), *_tables(), f, pdf, pdf_rev, cos)
        out = (f, pdf, pdf_rev) if reverse else (f, pdf)
        return out + (cos,) if with_cos else out

    def sample(self, u: np.ndarray, context: BSDFContext = RADIANCE):
        """Sample wi with u (N,3) in the ``context`` (radiance or importance; sampling sees
        every lobe).  Returns wi, weight = f |cos| / pdf, pdf (0 for delta samples) and a
        delta flag.  Samples that fail have weight 0."""
        n = self.n
        wi = np.empty((n, 3))
        weight = np.empty((n, 3))
        pdf = np.empty(n)
        delta = np.empty(n, np.bool_)
        K.bsdf_sample(self._params, self._row_index(), np.ascontiguousarray(u, np.float64), bool(context.importance),
                      *_tables(), wi, weight, pdf, delta)
        return wi, weight, pdf, delta


def warm_up() -> None:
    """Build, evaluate and sample a tiny BSDF: compiles the kernels, or loads them from the
    disk cache (core.jit), before a render's first pass."""
    z = np.tile([0.0, 0.0, 1.0], (2, 1))
    b = BSDF(Materials.from_rows([dict(base_color=(0.5, 0.5, 0.5))]), np.zeros(2, np.int64), z, z, z)
    b.eval(z, RADIANCE.hiding(np.ones(2, np.int64)), reverse=True)
    b.sample(np.full((2, 3), 0.5))
    fresnel_average(np.ones(1))


def visible_share(bsdf: BSDF, w: np.ndarray, delta: np.ndarray, hidden: np.ndarray,
                  context: BSDFContext = RADIANCE) -> np.ndarray:
    """(N,3): what of a scattering into ``w`` (sampled by ``bsdf``; ``delta`` its flag)
    a lamp hiding the HIDE_* categories ``hidden`` may still light, per channel: f of the
    lobes whose bounce is not of a hidden type over the whole f at w (0 where f is 0), in
    the radiance direction (a camera path's bounce before it hits the lamp) or, in the
    IMPORTANCE context, the importance one (the first bounce of a photon or light subpath, which
    keeps its visible share).  Cycles drops the sample when its bounce is of a hidden type
    (light/common.h, is_light_shader_visible_to_path); this is the expected value of that
    when the lobe choice goes with f, exact where the side decides the bounce (glass), and
    needs no lobe bookkeeping (it is also Cycles' light_visibility_correction of path
    guiding).  A delta bounce's one lobe is glossy when w leaves on the geometric normal's
    side (mirrors, coat, glass reflection), transmission otherwise."""
    share = np.ones((len(w), 3))
    nd = np.nonzero(~delta)[0]
    if len(nd):
        sub = bsdf.view(nd)
        f_all, _ = sub.eval(w[nd], BSDFContext(context.importance))
        f_seen, _ = sub.eval(w[nd], BSDFContext(context.importance).hiding(hidden[nd]))
        share[nd] = np.divide(f_seen, f_all, out=np.zeros_like(f_all), where=f_all > 0.0)
    dl = np.nonzero(delta)[0]
    if len(dl):
        reflected = dot(w[dl], bsdf.ng[dl]) > 0.0
        bits = np.where(reflected, hidden[dl] & HIDE_GLOSSY, hidden[dl] & HIDE_TRANSMISSION)
        share[dl] = np.where(bits != 0, 0.0, 1.0)[:, None]
    return share
