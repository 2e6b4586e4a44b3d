"""Blender lamps -> rows of core.scene.Lights, in Blender's units as measured against Cycles
(the docstring of core/scene.py)."""
from __future__ import annotations

import math

import numpy as np

from ..core.scene import AREA_ELLIPSE, AREA_RECTANGLE, LIGHT_AREA, LIGHT_POINT, LIGHT_SPOT, LIGHT_SUN

def _light_strength(light) -> np.ndarray:
    rgb = np.array(light.color[:3], np.float64) * float(light.energy)
    exposure = getattr(light, "exposure", None)
    if exposure:
        rgb *= 2.0 ** float(exposure)
    if getattr(light, "use_temperature", False) and hasattr(light, "temperature_color"):
        rgb *= np.array(light.temperature_color[:3], np.float64)
    return rgb


def _unit(v):
    n = np.linalg.norm(v)
    return v / n if n > 0 else np.array([0.0, 0.0, -1.0])


def convert_light(ob, light, M: np.ndarray, warnings: list) -> dict | None:
    A, pos = M[:3, :3], M[:3, 3].copy()
    strength = _light_strength(light)
    down = _unit(A @ np.array([0.0, 0.0, -1.0]))   # the light's local -Z in world space
    normalize = bool(getattr(light, "normalize", True))
    name = ob.name
    # Per-light ray visibility (Object > Visibility > Ray Visibility): camera, diffuse,
    # glossy and transmission go to core.scene.Lights; cast shadows aside, as the spec says.
    # Every algorithm honours them (camera paths, photons and light subpaths alike).
    row = {"name": name, "position": pos, "direction": down,
           "visible_camera": bool(getattr(ob, "visible_camera", False)),
           "visible_diffuse": bool(getattr(ob, "visible_diffuse", True)),
           "visible_glossy": bool(getattr(ob, "visible_glossy", True)),
           "visible_transmission": bool(getattr(ob, "visible_transmission", True))}
    kind = light.type
    cyc = getattr(light, "cycles", None)
    max_b = getattr(cyc, "max_bounces", 1024) if cyc is not None else 1024
    if max_b < 1024:
        warnings.append(f"Light '{name}': per-light Max Bounces ({max_b}) is not supported; "
                        "using the render's bounce limit")
    if kind in ("POINT", "SPOT"):
        radius = float(light.shadow_soft_size)
        intensity = strength / (4.0 * math.pi)
        if not normalize and radius > 0:
            # Without normalisation the sphere's radiance stays P/(4 pi): I = L * pi r^2.
            intensity = intensity * math.pi * radius * radius
        # Soft Falloff (Blender 4.0+, on for every new lamp): Cycles then draws the lamp as a
        # disk facing the shading point (core.lights).  Blender before 4.0 had no option and
        # drew such disks, so a missing attribute means on.
        row.update(kind=LIGHT_POINT, radius=radius, intensity=intensity,
                   soft_falloff=bool(getattr(light, "use_soft_falloff", True)))
        if kind == "SPOT":
            row.update(kind=LIGHT_SPOT, spot_half_angle=0.5 * float(light.spot_size),
                       spot_blend=float(light.spot_blend))
    elif kind == "SUN":
        row.update(kind=LIGHT_SUN, intensity=strength, sun_angle=float(light.angle))
    elif kind == "AREA":
        shape = light.shape
        sx = float(light.size)
        sy = float(light.size_y) if shape in ("RECTANGLE", "ELLIPSE") else sx
        axis_u = A @ np.array([0.5 * sx, 0.0, 0.0])
        axis_v = A @ np.array([0.0, 0.5 * sy, 0.0])
        area = 4.0 * np.linalg.norm(axis_u) * np.linalg.norm(axis_v)
        ellipse = shape in ("DISK", "ELLIPSE")
        if ellipse:
            area *= math.pi / 4.0
        if area <= 0:
            warnings.append(f"Light '{name}': area light of zero size; skipped")
            return None
        radiance = strength / math.pi
        if normalize:
            radiance = radiance / area
        row.update(kind=LIGHT_AREA, axis_u=axis_u, axis_v=axis_v, intensity=radiance,
                   shape=AREA_ELLIPSE if ellipse else AREA_RECTANGLE)
        spread = getattr(light, "spread", math.pi)
        if spread < math.pi - 1e-6:
            warnings.append(f"Light '{name}': area light spread is not supported yet; using 180°")
    else:
        warnings.append(f"Light '{name}': light type {kind} is not supported; skipped")
        return None
    return row
