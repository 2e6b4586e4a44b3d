"""Image textures for the core (no bpy): a table of float32 RGB images and a vectorised
bilinear (or nearest) lookup at UV coordinates, Blender / Cycles conventions.

* UV (0, 0) is the image's bottom-left corner; images are stored with row 0 at the
  bottom (``Texture.from_top_down`` flips an image read from a file, which is top-down).
* Texel centres are at ((i + 0.5) / W, (j + 0.5) / H), as in Cycles' bilinear filter.
* Wrap modes: ``REPEAT``, ``EXTEND`` (clamp to the edge), ``CLIP`` (black outside [0, 1]),
  ``MIRROR``.  Pixels are linear RGB: colour-space conversion (sRGB -> linear) happens
  once when a texture is made (:func:`srgb_to_linear`).

``Materials`` refer to textures by index (``base_color_tex`` etc., -1 = none);
:func:`apply_textures` replaces the per-hit parameters where a texture is set.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WRAP_MODES = ("REPEAT", "EXTEND", "CLIP", "MIRROR")
MAGENTA = (1.0, 0.0, 1.0)   # a missing image, as in Cycles


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((np.maximum(c, 0.04045) + 0.055) / 1.055) ** 2.4).astype(np.float32)


@dataclass
class Texture:
    pixels: np.ndarray          # (H, W, 3) float32, linear, row 0 = bottom (v = 0)
    wrap: str = "REPEAT"
    interpolation: str = "Linear"   # or "Closest"
    name: str = ""

    @classmethod
    def from_top_down(cls, pixels, wrap="REPEAT", interpolation="Linear", name=""):
        a = np.asarray(pixels, np.float32)
        if a.ndim == 2:
            a = a[..., None]
        if a.shape[-1] == 1:
            a = np.repeat(a, 3, axis=-1)
        elif a.shape[-1] == 2:          # grey + alpha
            a = np.repeat(a[..., :1], 3, axis=-1)
        a = np.ascontiguousarray(a[::-1, :, :3])
        return cls(a, wrap if wrap in WRAP_MODES else "REPEAT", interpolation, name)

    @classmethod
    def constant(cls, rgb, name=""):
        return cls(np.asarray(rgb, np.float32).reshape(1, 1, 3), "EXTEND", "Closest", name)

    def mean(self) -> np.ndarray:
        return self.pixels.reshape(-1, 3).mean(axis=0)

    def _index(self, i: np.ndarray, n: int):
        """Integer texel indices wrapped into [0, n); also a validity mask (CLIP)."""
        if self.wrap == "REPEAT":
            return np.mod(i, n), None
        if self.wrap == "MIRROR":
            m = np.mod(i, 2 * n)
            return np.where(m < n, m, 2 * n - 1 - m), None
        valid = (i >= 0) & (i < n) if self.wrap == "CLIP" else None
        return np.clip(i, 0, n - 1), valid

    def lookup(self, uv: np.ndarray) -> np.ndarray:
        """RGB at UVs (N, 2) -> (N, 3) float64."""
        uv = np.asarray(uv, np.float64)
        h, w = self.pixels.shape[:2]
        x = uv[:, 0] * w
        y = uv[:, 1] * h
        ok = np.isfinite(x) & np.isfinite(y)
        x = np.where(ok, x, 0.0)
        y = np.where(ok, y, 0.0)
        if self.wrap == "CLIP":
            ok &= (uv[:, 0] >= 0) & (uv[:, 0] <= 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= 1)
        if self.interpolation == "Closest":
            xi, vx = self._index(np.floor(x).astype(np.int64), w)
            yi, vy = self._index(np.floor(y).astype(np.int64), h)
            out = self.pixels[yi, xi].astype(np.float64)
        else:
            x, y = x - 0.5, y - 0.5
            x0, y0 = np.floor(x), np.floor(y)
            fx, fy = (x - x0)[:, None], (y - y0)[:, None]
            x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
            xa, va = self._index(x0, w)
            xb, vb = self._index(x0 + 1, w)
            ya, wa = self._index(y0, h)
            yb, wb = self._index(y0 + 1, h)
            P = self.pixels

            def tex(yy, xx, vy, vx):
                t = P[yy, xx].astype(np.float64)
                if vy is not None:
                    t = np.where((vy & vx)[:, None], t, 0.0)
                return t
            out = ((1 - fy) * ((1 - fx) * tex(ya, xa, wa, va) + fx * tex(ya, xb, wa, vb))
                   + fy * ((1 - fx) * tex(yb, xa, wb, va) + fx * tex(yb, xb, wb, vb)))
        return np.where(ok[:, None], out, 0.0)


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
