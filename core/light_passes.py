"""Lighting passes: Combined split by what the light did, as Cycles defines its passes, and
Kaustika's own Caustics pass.

Cycles (kernel/film/light_passes.h, kernel/integrator/shade_surface.h) files each path
contribution by the camera path's first scattering vertex:
  * light seen directly (no scattering yet) goes to Emission (lamps, emissive surfaces) or
    Environment (the world);
  * otherwise to Diffuse, Glossy or Transmission, split by the share of the first vertex's
    BSDF that scattered it, per colour channel (bsdf_eval_pass_diffuse_weight / _glossy_:
    f_diffuse / f and f_glossy / f at the sampled direction, transmission the rest; a delta
    bounce is glossy when it leaves on the front side, transmission otherwise; glass counts
    as glossy when reflected, as transmission when refracted, Cycles' bsdf_eval_init);
  * Direct where the light reached the first vertex's lobe straight from the emitter (its
    light sample, or its BSDF-sampled ray's hit on an emitter), Indirect for the rest;
  * a path whose first scattering vertex is in a medium goes to Volume Direct (that
    vertex's light samples, its phase-sampled ray's hit on an emitter) or Volume Indirect
    (the rest); Volume passes have no Color and are written as they are.
The Color passes are the first vertex's lobe albedos (Cycles' surface_shader_diffuse /
_glossy / _transmission: closure_albedo), averaged over the pixel's samples like every pass.
Cycles writes Direct and Indirect divided by Color (its pass accessor's divide_type), so the
compositor's rule, Combined = (Diffuse Direct + Diffuse Indirect) x Diffuse Color + Glossy
(the same) + Transmission (the same) + Volume Direct + Volume Indirect + Emission +
Environment, holds; Kaustika writes them
the same way.

**Caustics** (not in Cycles): the light that reached a diffuse surface through specular ones,
the paths L S+ D S* E that Jensen's caustic photon map carries (core.photons: S = a delta
bounce or rough glass, D any other vertex), counted at the camera path's first D vertex.
It is a part of the Diffuse / Glossy / Transmission Indirect passes, not beside them.

The walks' bookkeeping is core.path_categories.  No kernels here: the engine reads the
names at registration, before any kernel loads.
"""
from __future__ import annotations

import numpy as np

# The lighting passes Kaustika writes: (name, Blender view-layer property).
LIGHT_PASSES = (
    ("Diffuse Direct", "use_pass_diffuse_direct"), ("Diffuse Indirect", "use_pass_diffuse_indirect"),
    ("Diffuse Color", "use_pass_diffuse_color"),
    ("Glossy Direct", "use_pass_glossy_direct"), ("Glossy Indirect", "use_pass_glossy_indirect"),
    ("Glossy Color", "use_pass_glossy_color"),
    ("Transmission Direct", "use_pass_transmission_direct"),
    ("Transmission Indirect", "use_pass_transmission_indirect"),
    ("Transmission Color", "use_pass_transmission_color"),
    ("Emission", "use_pass_emit"), ("Environment", "use_pass_environment"),
)
# Volume Direct / Indirect: properties of the view layer's Cycles settings (view_layer.cycles),
# as Blender keeps them; no Color (Cycles writes them undivided).
VOLUME_PASSES = (("Volume Direct", "use_pass_volume_direct"), ("Volume Indirect", "use_pass_volume_indirect"))
CAUSTICS = "Caustics"
NAMES = tuple(name for name, _ in LIGHT_PASSES + VOLUME_PASSES) + (CAUSTICS,)
LOBES = ("Diffuse", "Glossy", "Transmission")
VOLUME = "Volume"

def wanted(names) -> tuple[str, ...]:
    """The passes of ``names`` this module produces, in its order; a Direct or Indirect pass
    brings its Color (it is written divided by it)."""
    names = set(names)
    for lobe in LOBES:
        if f"{lobe} Direct" in names or f"{lobe} Indirect" in names:
            names.add(f"{lobe} Color")
    return tuple(n for n in NAMES if n in names)


def images(names, averages: np.ndarray) -> dict:
    """{name: (n, 3)} the passes as Cycles writes them, from the film's per-pixel averages
    ``averages`` (n, len(names), 3): Direct and Indirect divided by their Color (0 where the
    Color is 0, as Cycles' safe divide)."""
    names = list(names)
    out = {}
    for i, name in enumerate(names):
        value = averages[:, i]
        lobe_name, _, kind = name.partition(" ")
        if kind in ("Direct", "Indirect") and lobe_name in LOBES:
            colour = averages[:, names.index(f"{lobe_name} Color")]
            value = np.divide(value, colour, out=np.zeros_like(value), where=colour > 0.0)
        out[name] = value
    return out
