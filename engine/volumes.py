"""Blender volume shaders -> rows of the core's homogeneous media (``core.scene.Media``).

The shader connected to a Material or World Output's Volume input is read recursively, with
Cycles' coefficients (svm closure.h), all per scene unit:

* Principled Volume: scattering sigma_s = Color x Density, absorption
  sigma_a = max(1 - Color, 0) x max(1 - sqrt(Absorption Color), 0) x Density, Henyey-Greenstein
  anisotropy, emission Emission Color x Emission Strength (per unit length); Blackbody
  Intensity > 0 is not supported (named warning).
* Volume Scatter: sigma_s = Color x Density, no absorption; its Henyey-Greenstein phase only
  (other phase functions fall back to it with a warning).
* Volume Absorption: sigma_a = (1 - Color) x Density.
* Volume Coefficients: its absorption, scattering and emission coefficients as given.
* Emission (on a Volume input): emission Color x Strength.
* Add Shader sums the coefficients, Mix Shader blends them by its factor; the anisotropy of
  a sum is weighted by the parts' scattering (as Cycles samples one phase closure by weight).

Density from a texture or an attribute and other linked inputs take their unlinked value
with one warning naming the node (through core's MaterialReader notes); volume objects
(OpenVDB grids) are not read (engine.export warns).
"""
from __future__ import annotations

import numpy as np

from .materials import MaterialReader, TextureTable, follow_link

ZERO3 = (0.0, 0.0, 0.0)


def _empty() -> dict:
    return {"sigma_a": np.zeros(3), "sigma_s": np.zeros(3), "g_weight": 0.0, "emission": np.zeros(3)}


def _scaled(part: dict, f: float) -> dict:
    return {"sigma_a": part["sigma_a"] * f, "sigma_s": part["sigma_s"] * f, "g_weight": part["g_weight"] * f,
            "emission": part["emission"] * f}


def _sum(a: dict, b: dict) -> dict:
    return {k: a[k] + b[k] for k in a}


def _scatter(sigma_s, g) -> dict:
    part = _empty()
    part["sigma_s"] = np.maximum(np.asarray(sigma_s, np.float64), 0.0)
    part["g_weight"] = float(np.mean(part["sigma_s"])) * float(np.clip(g, -1.0, 1.0))
    return part


def volume_output_node(tree):
    """The node feeding the output's Volume input (Cycles' output first), or None."""
    if tree is None:
        return None
    out = tree.get_output_node("CYCLES") or tree.get_output_node("ALL")
    sock = out.inputs.get("Volume") if out is not None else None
    return follow_link(sock) if sock is not None else None


class VolumeReader:
    """Reads one volume shader tree into coefficient sums; ``reader.notes`` collects what is
    approximated."""

    def __init__(self, name: str):
        self.reader = MaterialReader(name, TextureTable())

    def note(self, msg: str):
        self.reader.note(msg)

    def value(self, node, names, default):
        return self.reader.input(node, names, default)[0]

    def shader(self, node, depth: int = 0) -> dict:
        if node is None or depth > 32:
            return _empty()
        kind = node.type
        if kind == "PRINCIPLED_VOLUME":
            return self.principled(node)
        if kind in ("VOLUME_SCATTER", "VOLUME_COEFFICIENTS"):
            phase = getattr(node, "phase", "HENYEY_GREENSTEIN")
            if phase != "HENYEY_GREENSTEIN":
                self.note(f"phase function {phase} of node '{node.name}' is not supported; using Henyey-Greenstein")
        if kind == "VOLUME_COEFFICIENTS":
            part = _scatter(self.value(node, "Scatter Coefficients", (1.0, 1.0, 1.0)), self.value(node, "Anisotropy", 0.0))
            part["sigma_a"] = np.maximum(np.asarray(self.value(node, "Absorption Coefficients", (1.0, 1.0, 1.0))), 0.0)
            part["emission"] = np.maximum(np.asarray(self.value(node, "Emission Coefficients", ZERO3)), 0.0)
            return part
        if kind == "VOLUME_SCATTER":
            color = np.asarray(self.value(node, "Color", (0.8, 0.8, 0.8)))
            density = max(float(self.value(node, "Density", 1.0)), 0.0)
            return _scatter(np.maximum(color, 0.0) * density, self.value(node, "Anisotropy", 0.0))
        if kind == "VOLUME_ABSORPTION":
            color = np.asarray(self.value(node, "Color", (0.8, 0.8, 0.8)))
            density = max(float(self.value(node, "Density", 1.0)), 0.0)
            part = _empty()
            part["sigma_a"] = np.maximum(1.0 - color, 0.0) * density
            return part
        if kind == "EMISSION":
            part = _empty()
            part["emission"] = (np.maximum(np.asarray(self.value(node, "Color", (1.0, 1.0, 1.0))), 0.0)
                                * max(float(self.value(node, "Strength", 1.0)), 0.0))
            return part
        if kind == "ADD_SHADER":
            return _sum(self.shader(follow_link(node.inputs[0]), depth + 1),
                        self.shader(follow_link(node.inputs[1]), depth + 1))
        if kind == "MIX_SHADER":
            f = float(np.clip(self.value(node, "Fac", 0.5), 0.0, 1.0))
            return _sum(_scaled(self.shader(follow_link(node.inputs[1]), depth + 1), 1.0 - f),
                        _scaled(self.shader(follow_link(node.inputs[2]), depth + 1), f))
        self.note(f"node '{node.name}' ({node.bl_label}) is not supported as a volume; ignored")
        return _empty()

    def principled(self, node) -> dict:
        color = np.maximum(np.asarray(self.value(node, "Color", (0.5, 0.5, 0.5))), 0.0)
        density = max(float(self.value(node, "Density", 1.0)), 0.0)
        absorption = np.asarray(self.value(node, "Absorption Color", ZERO3))
        part = _scatter(color * density, self.value(node, "Anisotropy", 0.0))
        # Cycles and EEVEE take the square root of the Absorption Color first.
        part["sigma_a"] = (np.maximum(1.0 - color, 0.0) * np.maximum(1.0 - np.sqrt(np.maximum(absorption, 0.0)), 0.0)
                           * density)
        strength = max(float(self.value(node, "Emission Strength", 0.0)), 0.0)
        part["emission"] = np.maximum(np.asarray(self.value(node, "Emission Color", (1.0, 1.0, 1.0))), 0.0) * strength
        if float(self.value(node, "Blackbody Intensity", 0.0)) > 0.0:
            self.note(f"blackbody emission of node '{node.name}' is not supported; ignored")
        return part


def volume_row(tree, owner: str, warnings: list) -> dict | None:
    """The medium row (core.scene.Media.from_rows) of the tree's Volume output, or None
    without a volume shader.  ``owner`` names the material or world in warnings."""
    node = volume_output_node(tree)
    if node is None:
        return None
    reader = VolumeReader(owner)
    part = reader.shader(node)
    if reader.reader.notes:
        warnings.append(f"{owner} (volume): " + "; ".join(reader.reader.notes))
    mean_s = float(np.mean(part["sigma_s"]))
    g = part["g_weight"] / mean_s if mean_s > 0 else 0.0
    return {"name": owner, "sigma_a": tuple(part["sigma_a"]), "sigma_s": tuple(part["sigma_s"]),
            "g": float(np.clip(g, -0.999, 0.999)), "emission": tuple(part["emission"])}
