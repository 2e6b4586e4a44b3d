"""Image textures for the core (no bpy): a table of float32 RGB images and a vectorised
bilinear (or nearest) lookup at UV coordinates, Blender / Cycles conventions.

* UV (0, 0) is the image's bottom-left corner; images are stored with row 0 at the
  bottom (``Texture.from_top_down`` flips an image read from a file, which is top-down).
* Texel centres are at ((i + 0.5) / W, (j + 0.5) / H), as in Cycles' bilinear filter.
* Wrap modes: ``REPEAT``, ``EXTEND`` (clamp to the edge), ``CLIP`` (black outside [0, 1]),
  ``MIRROR``.  Pixels are linear RGB: colour-space conversion (sRGB -> linear) happens
  once when a texture is made (:func:`srgb_to_linear`).  An 8-bit sRGB image (``srgb``) is
  looked up as Cycles does (it keeps such images encoded, ImageMetaData's
  is_compressible_as_srgb, and decodes after filtering, svm_image_texture): the bilinear
  filter blends the encoded values and the blend is decoded (decoding first would make a
  texel edge brighter: the decoding is convex).

``Materials`` refer to textures by index (``base_color_tex`` etc., -1 = none);
:func:`apply_textures` replaces the per-hit parameters where a texture is set.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import texture_kernels as TK
from .scene import (ATTR_DPDU, ATTR_DPDV, ATTR_NORMAL, ATTR_UV, NORMAL_BLENDER_WORLD, NORMAL_TANGENT, NORMAL_WORLD,
                    SURFACE_ATTRS)

WRAP_MODES = ("REPEAT", "EXTEND", "CLIP", "MIRROR")
MAGENTA = (1.0, 0.0, 1.0)   # a missing image, as in Cycles


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((np.maximum(c, 0.04045) + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """The inverse of :func:`srgb_to_linear`."""
    c = np.asarray(c, np.float64)
    out = np.where(c <= 0.0031308, c * 12.92, 1.055 * np.maximum(c, 0.0031308) ** (1.0 / 2.4) - 0.055)
    return out.astype(np.float32)


@dataclass
class Texture:
    pixels: np.ndarray          # (H, W, 3) float32, linear, row 0 = bottom (v = 0)
    wrap: str = "REPEAT"
    interpolation: str = "Linear"   # or "Closest"
    name: str = ""
    srgb: bool = False          # an 8-bit sRGB image: filtered encoded (module docstring)
    _encoded: np.ndarray | None = field(default=None, repr=False, compare=False)

    @classmethod
    def from_top_down(cls, pixels, wrap="REPEAT", interpolation="Linear", name="", srgb=False):
        a = np.asarray(pixels, np.float32)
        if a.ndim == 2:
            a = a[..., None]
        if a.shape[-1] == 1:
            a = np.repeat(a, 3, axis=-1)
        elif a.shape[-1] == 2:          # grey + alpha
            a = np.repeat(a[..., :1], 3, axis=-1)
        a = np.ascontiguousarray(a[::-1, :, :3])
        return cls(a, wrap if wrap in WRAP_MODES else "REPEAT", interpolation, name, srgb)

    @classmethod
    def constant(cls, rgb, name=""):
        return cls(np.asarray(rgb, np.float32).reshape(1, 1, 3), "EXTEND", "Closest", name)

    def mean(self) -> np.ndarray:
        return self.pixels.reshape(-1, 3).mean(axis=0)

    @property
    def texels(self) -> np.ndarray:
        """The pixels as the kernels read them (core.texture_kernels): C-ordered float32."""
        return np.ascontiguousarray(self.pixels, np.float32)

    @property
    def wrap_code(self) -> int:
        """The wrap mode as core.texture_kernels numbers it (an unknown one extends)."""
        return WRAP_MODES.index(self.wrap) if self.wrap in WRAP_MODES else TK.WRAP_EXTEND

    def lookup(self, uv: np.ndarray) -> np.ndarray:
        """Linear RGB at UVs (N, 2) -> (N, 3) float64 (core.texture_kernels)."""
        uv = np.ascontiguousarray(uv, np.float64)
        out = np.empty((len(uv), 3))
        if self.srgb:
            if self._encoded is None or self._encoded.shape != self.pixels.shape:
                self._encoded = np.ascontiguousarray(linear_to_srgb(self.pixels))
            TK.lookup(self._encoded, self.wrap_code, self.interpolation == "Closest", True, uv, out)
        else:
            TK.lookup(self.texels, self.wrap_code, self.interpolation == "Closest", False, uv, out)
        return out


def _column(materials, name):
    col = getattr(materials, name, None)
    if col is None or len(col) != materials.count:
        return None
    return col


def lookup_column(textures, tex_ids: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RGB of texture ``tex_ids[i]`` at ``uv[i]`` where tex_ids >= 0: (rows, values)."""
    rows = np.nonzero(tex_ids >= 0)[0]
    out = np.zeros((len(rows), 3))
    ids = tex_ids[rows]
    for t in np.unique(ids):
        sel = ids == t
        out[sel] = textures[int(t)].lookup(uv[rows[sel]])
    return rows, out


def apply_textures(materials, mat: np.ndarray, uv, base: np.ndarray, rough: np.ndarray,
                   metal: np.ndarray):
    """Apply the textures at ``uv`` (in place on the float64 per-hit arrays): the base
    colour is multiplied by its texture (the exporter sets it to 1, or to a Mix / Add
    weight), roughness and metallic are replaced.  A material without texture columns, or no ``uv``, leaves
    them as they are.  Scalar parameters take the channel mean (R + G + B) / 3 (scalar maps
    are grey; Cycles converts colour to float by luminance, equal on grey)."""
    textures = getattr(materials, "textures", None)
    if uv is None or not textures:
        return base, rough, metal
    uv = np.asarray(uv, np.float64)
    for name, target in (("base_color_tex", base), ("roughness_tex", rough), ("metallic_tex", metal)):
        col = _column(materials, name)
        if col is None:
            continue
        ids = col[mat]
        if not np.any(ids >= 0):
            continue
        rows, val = lookup_column(textures, ids, uv)
        if target.ndim == 2:
            target[rows] = val * target[rows]     # colour: texture x base colour
        else:
            target[rows] = np.clip(val.mean(axis=1), 0.0, 1.0)
    return base, rough, metal


# --------------------------------------------------------------------------- normal / bump maps

LUMINANCE = np.array([0.2126, 0.7152, 0.0722])   # Rec.709: Cycles' colour -> float


def _unit(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=1, keepdims=True)
    ok = (n > 1e-12) & np.all(np.isfinite(v), axis=1, keepdims=True)
    return np.where(ok, v / np.where(ok, n, 1.0), fallback)


def _lookup_rows(textures, ids: np.ndarray, uv: np.ndarray) -> np.ndarray:
    out = np.zeros((len(ids), 3))
    for t in np.unique(ids):
        sel = ids == t
        out[sel] = textures[int(t)].lookup(uv[sel])
    return out


def _height_gradient(textures, ids: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(dh/du, dh/dv) of the height textures (luminance) by central differences in UV
    space, a quarter texel either side."""
    grad = np.zeros((len(ids), 2))
    for t in np.unique(ids):
        sel = ids == t
        tex = textures[int(t)]
        h, w = tex.pixels.shape[:2]
        base = uv[sel]
        for axis, size in ((0, w), (1, h)):
            d = np.zeros(2)
            d[axis] = 0.25 / size
            hp = np.einsum("ij,j->i", tex.lookup(base + d), LUMINANCE)   # not @: see core.camera
            hm = np.einsum("ij,j->i", tex.lookup(base - d), LUMINANCE)
            grad[sel, axis] = (hp - hm) / (2.0 * d[axis])
    return grad


def perturb_normals(materials, mat: np.ndarray, attrs, ns: np.ndarray):
    """The shading normals of hits on normal- or bump-mapped materials.

    ``attrs`` is the BSDF's ``uv`` argument: the interpolated per-corner surface attributes
    (core.scene.SURFACE_ATTRS: UV, dP/du, dP/dv, corner normal).  Returns ``(ns', base,
    rows)``: the perturbed normals (unit, not yet turned towards the viewer), the
    unperturbed normal they derive from (the interpolated corner normal where perturbed,
    ``ns`` elsewhere) and the mask of perturbed rows.  Without the tangent columns (plain
    UVs) nothing is perturbed.

    Normal Map, as Cycles' svm_node_normal_map: c = 2 rgb - 1; tangent space: T is dP/du
    made orthogonal to the normal N, B = sign * (N x T) with the sign of the UV
    parameterisation's handedness (dP/dv side), n = normalize(c.x T + c.y B + c.z N);
    world space: n = normalize(c) (Blender world: y, z negated); strength s:
    n = normalize(N + s (n - N)).

    Bump, as Cycles' svm_node_set_bump: the surface gradient of the height h, from its UV
    derivatives and the dual basis of (dP/du, dP/dv) around the normal N_in (the normal-
    mapped one, if any): grad h = (h_u (dPdv x N_in) + h_v (N_in x dPdu)) / det with
    det = dPdu . (dPdv x N_in); n = normalize(N_in - distance grad h), then
    normalize(s n + (1 - s) N_in)."""
    n = len(mat)
    none = np.zeros(n, bool)
    textures = getattr(materials, "textures", None)
    if attrs is None or not textures or not materials.perturbs_normals:
        return ns, ns, none
    attrs = np.asarray(attrs, np.float64)
    if attrs.ndim != 2 or attrs.shape[1] < SURFACE_ATTRS:
        return ns, ns, none
    ntex = _column(materials, "normal_tex")
    btex = _column(materials, "bump_tex")
    nid = ntex[mat] if ntex is not None else np.full(n, -1)
    bid = btex[mat] if btex is not None else np.full(n, -1)
    rows = (nid >= 0) | (bid >= 0)
    if not np.any(rows):
        return ns, ns, none
    r = np.nonzero(rows)[0]
    a = attrs[r]
    uv = a[:, ATTR_UV]
    dpdu, dpdv = a[:, ATTR_DPDU], a[:, ATTR_DPDV]
    N = _unit(a[:, ATTR_NORMAL], ns[r])
    frame_ok = (np.linalg.norm(dpdu, axis=1) > 0) & (np.linalg.norm(dpdv, axis=1) > 0)
    out = N.copy()
    m = mat[r]

    has_n = nid[r] >= 0
    if np.any(has_n):
        k = np.nonzero(has_n)[0]
        c = 2.0 * (_lookup_rows(textures, nid[r][k], uv[k]) - 0.5)
        space = materials.normal_space[m[k]] if len(materials.normal_space) == materials.count \
            else np.zeros(len(k), np.int32)
        Nk = N[k]
        T = _unit(dpdu[k] - Nk * np.sum(Nk * dpdu[k], axis=1, keepdims=True), np.zeros_like(Nk))
        cross = np.cross(Nk, T)
        sign = np.where(np.sum(cross * dpdv[k], axis=1) < 0.0, -1.0, 1.0)[:, None]
        tangent = _unit(c[:, 0:1] * T + c[:, 1:2] * sign * cross + c[:, 2:3] * Nk, Nk)
        world = _unit(c * np.where((space == NORMAL_BLENDER_WORLD)[:, None], [1.0, -1.0, -1.0], 1.0), Nk)
        mapped = np.where((space == NORMAL_TANGENT)[:, None] & frame_ok[k, None], tangent,
                          np.where(((space == NORMAL_WORLD) | (space == NORMAL_BLENDER_WORLD))[:, None], world, Nk))
        s = np.maximum(materials.normal_strength[m[k]].astype(np.float64), 0.0)[:, None] \
            if len(materials.normal_strength) == materials.count else 1.0
        out[k] = _unit(Nk + (mapped - Nk) * s, Nk)

    has_b = (bid[r] >= 0) & frame_ok
    if np.any(has_b):
        k = np.nonzero(has_b)[0]
        nin = out[k]
        grad_uv = _height_gradient(textures, bid[r][k], uv[k])
        rx = np.cross(dpdv[k], nin)
        ry = np.cross(nin, dpdu[k])
        det = np.sum(dpdu[k] * rx, axis=1)
        ok = np.abs(det) > 1e-30
        grad = (grad_uv[:, 0:1] * rx + grad_uv[:, 1:2] * ry) / np.where(ok, det, 1.0)[:, None]
        dist = materials.bump_distance[m[k]].astype(np.float64)[:, None]
        s = np.maximum(materials.bump_strength[m[k]].astype(np.float64), 0.0)[:, None]
        bumped = _unit(nin - dist * grad, nin)
        out[k] = np.where(ok[:, None], _unit(s * bumped + (1.0 - s) * nin, nin), nin)

    ns_out = ns.copy()
    base = ns.copy()
    ns_out[r] = out
    base[r] = N
    return ns_out, base, rows


def warm_up() -> None:
    """Compile (or load) the texture lookup kernel on a one-texel image."""
    Texture(np.ones((1, 1, 3), np.float32)).lookup(np.zeros((1, 2)))
    Texture(np.ones((1, 1, 3), np.float32), srgb=True).lookup(np.zeros((1, 2)))
