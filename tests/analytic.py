"""Exact (analytic) images of the generated scenes, in numpy -- no bpy.

The numbers come from ``scenes/params.py`` (the same table ``scenes/build.py`` builds the
.blend files from).  Every image is the *filtered* pixel value of the radiance: each pixel is
supersampled on a regular grid weighted by Blender's pixel filter (Blackman-Harris, 1.5 px,
as Cycles and Kaustika sample it; ``filter_width=0`` gives a plain box over the pixel), which
is what both renderers converge to.  Images are grey: shape (H, W), row 0 at the top.

Formulas (SPEC.md "Blender's light units"; testing_anchors.md section 6):
  point     E = I cos(theta) / d^2,  I = P / (4 pi)
  spot      point * smoothstep((cos(phi) - cos(h)) / ((1 - cos(h)) * blend)), h = spot_size / 2
  sun       E = S cos(tilt)
  area      E = L_e * sum_i gamma_i / 2 * n.(r_i x r_{i+1}) / |r_i x r_{i+1}|   (Lambert)
  Lambertian radiance L = albedo / pi * E
  furnace   L = Le / (1 - a) (with D Cycles-style bounces: Le (1 - a^(D+2)) / (1 - a))
  mirror    floor E = E(light) + E(mirror image of the light), the latter only where the
            segment from the floor point to the image crosses the mirror rectangle
"""
from __future__ import annotations

import importlib.util
import math
import os

import numpy as np

_PARAMS_PATH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenes", "params.py")


def _load_params():
    spec = importlib.util.spec_from_file_location("kaustika_scene_params", _PARAMS_PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


P = _load_params()


# --- geometry helpers ----------------------------------------------------------------------

FILTER_WIDTH = 1.5   # Blender's default pixel filter: Blackman-Harris, "1.5 px"
# Cycles' Blackman-Harris window with filter_width w spans 2 w pixels (measured here
# against Cycles 5.0: the border rows of light_point match a 3-px span to 0.1 %, a 1.5-px
# span is 12 % off).  The analytic images follow Cycles.
BH_SPAN_PER_WIDTH = 2.0


def blackman_harris(x: np.ndarray, width: float) -> np.ndarray:
    """Blackman-Harris window over [-width/2, width/2] pixels (unnormalised)."""
    v = 2.0 * np.pi * (x / width + 0.5)
    w = 0.35875 - 0.48829 * np.cos(v) + 0.14128 * np.cos(2 * v) - 0.01168 * np.cos(3 * v)
    return np.where(np.abs(x) <= width / 2, np.maximum(w, 0.0), 0.0)


def subpixel_offsets(ss: int, filter_width: float = FILTER_WIDTH) -> tuple[np.ndarray, np.ndarray]:
    """1-D sub-pixel offsets (from the pixel centre) and their normalised filter weights.

    ``filter_width <= 0.01`` means a box over the pixel (as in core/camera.py)."""
    if filter_width <= 0.01:
        off = (np.arange(ss) + 0.5) / ss - 0.5
        return off, np.full(ss, 1.0 / ss)
    span = BH_SPAN_PER_WIDTH * filter_width
    n = ss * int(np.ceil(span))
    off = ((np.arange(n) + 0.5) / n - 0.5) * span
    w = blackman_harris(off, span)
    return off, w / w.sum()


def ortho_floor_points(cam: dict, width: int, height: int, ss: int = 4,
                       filter_width: float = FILTER_WIDTH) -> tuple[np.ndarray, np.ndarray]:
    """World points on z = 0 seen by a straight-down orthographic camera.

    Returns ``(points (H, W, S, 3), weights (S,))``: S sub-pixel positions per pixel and the
    pixel-filter weight of each (summing to 1), so ``(f(points) * weights).sum(-1)`` is the
    filtered pixel value.  Blender's orthographic frame: ``ortho_scale`` spans the larger
    image side.
    """
    cx, cy = cam["location"][0], cam["location"][1]
    scale = cam["ortho_scale"]
    aspect = width / height
    sx, sy = (scale, scale / aspect) if width >= height else (scale * aspect, scale)
    off, w1 = subpixel_offsets(ss, filter_width)
    j = np.arange(width)[:, None] + 0.5 + off[None, :]                # (W, s)
    i = np.arange(height)[:, None] + 0.5 + off[None, :]               # (H, s)
    x = cx - sx / 2 + j * sx / width                                   # (W, s)
    y = cy + sy / 2 - i * sy / height                                  # (H, s)
    s = len(off)
    X = np.broadcast_to(x[None, :, None, :], (height, width, s, s))
    Y = np.broadcast_to(y[:, None, :, None], (height, width, s, s))
    pts = np.stack([X, Y, np.zeros_like(X)], axis=-1).reshape(height, width, s * s, 3)
    weights = (w1[:, None] * w1[None, :]).reshape(-1)
    return pts, weights


def point_irradiance(pts: np.ndarray, light_pos, intensity: float, normal=(0.0, 0.0, 1.0)) -> np.ndarray:
    """E = I cos(theta) / d^2 at ``pts`` (..., 3) for a surface with ``normal``; 0 behind."""
    d = np.asarray(light_pos, np.float64) - pts
    d2 = np.sum(d * d, axis=-1)
    cos = np.sum(d * np.asarray(normal, np.float64), axis=-1) / np.sqrt(d2)
    return intensity * np.maximum(cos, 0.0) / d2


def smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def spot_mask(pts: np.ndarray, light_pos, axis, spot_size: float, blend: float) -> np.ndarray:
    """Blender/Cycles spot cone: 1 inside, smoothstep over ``blend`` of (1 - cos h), 0 outside."""
    d = pts - np.asarray(light_pos, np.float64)
    cosphi = np.sum(d * np.asarray(axis, np.float64), axis=-1) / np.linalg.norm(d, axis=-1)
    cos_h = math.cos(spot_size / 2)
    if blend <= 0:
        return (cosphi > cos_h).astype(np.float64)
    return smoothstep((cosphi - cos_h) / ((1.0 - cos_h) * blend))


def polygon_irradiance(pts: np.ndarray, corners: np.ndarray, radiance: float,
                       normal=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Irradiance at ``pts`` from a uniform Lambertian polygon (Lambert's formula).

    ``corners`` (K, 3) in order; the polygon must lie entirely above the receiver's
    tangent plane (no horizon clipping), which holds for every scene here.
    """
    n = np.asarray(normal, np.float64)
    r = np.asarray(corners, np.float64)[None] - pts.reshape(-1, 1, 3)             # (N, K, 3)
    r /= np.linalg.norm(r, axis=-1, keepdims=True)
    total = np.zeros(r.shape[0])
    k = r.shape[1]
    for a in range(k):
        ra, rb = r[:, a], r[:, (a + 1) % k]
        cross = np.cross(ra, rb)
        norm = np.linalg.norm(cross, axis=-1)
        gamma = np.arccos(np.clip(np.sum(ra * rb, axis=-1), -1.0, 1.0))
        total += gamma * (cross @ n) / np.maximum(norm, 1e-300)
    return (radiance * 0.5 * np.abs(total)).reshape(pts.shape[:-1])


# --- per-scene expected images --------------------------------------------------------------

def _lambert(E: np.ndarray, albedo: float) -> np.ndarray:
    return albedo / math.pi * E


def light_plane_image(name: str, width: int | None = None, height: int | None = None,
                      ss: int = 4, filter_width: float = FILTER_WIDTH) -> np.ndarray:
    """Expected radiance image of one of the ``light_*`` scenes, (H, W)."""
    w0, h0 = P.RESOLUTION[name]
    width, height = width or w0, height or h0
    L = P.LIGHT_SCENES[name]
    pts, wts = ortho_floor_points(P.PLANE["camera"], width, height, ss, filter_width)
    kind = L["kind"]
    if kind == "POINT":
        E = point_irradiance(pts, L["location"], L["power"] / (4 * math.pi))
    elif kind == "SPOT":
        E = point_irradiance(pts, L["location"], L["power"] / (4 * math.pi))
        E = E * spot_mask(pts, L["location"], (0.0, 0.0, -1.0), math.radians(L["spot_size_deg"]),
                          L["spot_blend"])
    elif kind == "SUN":
        E = np.full(pts.shape[:-1], L["strength"] * math.cos(math.radians(L["tilt_deg"])))
    elif kind == "AREA":
        s = L["size"] / 2
        cx, cy, cz = L["location"]
        corners = np.array([(cx - s, cy - s, cz), (cx + s, cy - s, cz), (cx + s, cy + s, cz), (cx - s, cy + s, cz)])
        Le = L["power"] / (math.pi * L["size"] ** 2)
        E = polygon_irradiance(pts, corners, Le)
    else:
        raise ValueError(kind)
    half = P.PLANE["size"] / 2
    inside = (np.abs(pts[..., 0]) <= half) & (np.abs(pts[..., 1]) <= half)
    return (_lambert(E, P.PLANE["albedo"]) * inside) @ wts


def furnace_value(max_depth: int | None = None) -> float:
    """Le / (1 - a); with ``max_depth`` bounces counted as Cycles' "Total" bounces (0 =
    direct light only, which in the furnace is emission + one reflection), the sum of
    Le a^k for k = 0 .. max_depth + 1 (measured: Cycles 5.0 gives 1.499 / 1.748 / 1.873
    for 0 / 1 / 2 bounces)."""
    a, le = P.FURNACE["albedo"], P.FURNACE["emission"]
    if max_depth is None:
        return le / (1.0 - a)
    return le * (1.0 - a ** (max_depth + 2)) / (1.0 - a)


def mirror_caustic_image(width: int | None = None, height: int | None = None, ss: int = 4,
                         include_direct: bool = True, include_mirror: bool = True,
                         filter_width: float = FILTER_WIDTH) -> tuple[np.ndarray, np.ndarray]:
    """Expected floor radiance of ``mirror_caustic`` and the mask of pixels fully on the floor.

    Returns ``(image (H, W), floor_mask (H, W) bool)``.
    """
    M = P.MIRROR
    w0, h0 = P.RESOLUTION["mirror_caustic"]
    width, height = width or w0, height or h0
    pts, wts = ortho_floor_points(M["camera"], width, height, ss, filter_width)
    light = np.asarray(M["light"]["location"], np.float64)
    intensity = M["light"]["power"] / (4 * math.pi)
    mx = M["mirror"]["x"]
    image_pos = light.copy()
    image_pos[0] = 2 * mx - light[0]
    f = M["floor"]
    on_floor = ((pts[..., 0] >= f["x"][0]) & (pts[..., 0] <= f["x"][1]) &
                (pts[..., 1] >= f["y"][0]) & (pts[..., 1] <= f["y"][1]))
    E = np.zeros(pts.shape[:-1])
    if include_direct:
        E += point_irradiance(pts, light, intensity)
    if include_mirror:
        # Where does the segment floor point -> image cross the plane x = mx?
        t = (mx - pts[..., 0]) / (image_pos[0] - pts[..., 0])
        cross = pts + t[..., None] * (image_pos - pts)
        (y0, y1), (z0, z1) = M["mirror"]["y"], M["mirror"]["z"]
        seen = ((t > 0) & (t < 1) & (cross[..., 1] >= y0) & (cross[..., 1] <= y1)
                & (cross[..., 2] >= z0) & (cross[..., 2] <= z1))
        E += point_irradiance(pts, image_pos, intensity) * seen
    img = (_lambert(E, f["albedo"]) * on_floor) @ wts
    return img, on_floor.all(axis=-1)


def expected_image(name: str, width: int | None = None, height: int | None = None, ss: int = 4) -> np.ndarray:
    """The analytic image for any scene that has one (light_*, furnace, mirror_caustic)."""
    if name.startswith("light_"):
        return light_plane_image(name, width, height, ss)
    if name == "furnace":
        w0, h0 = P.RESOLUTION[name]
        return np.full((height or h0, width or w0), furnace_value())
    if name == "mirror_caustic":
        return mirror_caustic_image(width, height, ss)[0]
    raise KeyError(f"no analytic image for scene {name!r}")
