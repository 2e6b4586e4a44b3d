"""Lighting passes and the Caustics pass through Blender's pipeline (F12 into a multilayer
EXR, read back): they add up to Combined by Cycles' compositing rule, and the Caustics pass
holds the light that reached the floor through the glass ball and nothing in a diffuse box.

Tolerances.  The sum is exact in the film (every contribution goes to one pass, or is split
by shares that add up to 1); what is left is float32 rounding of the stored passes and of
the division by Color and the product with it: a few ulps of the pixel's value, bounded
here by 1e-5 of the brightest pixel.
"""
from __future__ import annotations

import os

import numpy as np
import pytest

from layers import render_layers

LIGHT_FLAGS = tuple(f"use_pass_{name}" for name in (
    "diffuse_direct", "diffuse_indirect", "diffuse_color", "glossy_direct", "glossy_indirect", "glossy_color",
    "transmission_direct", "transmission_indirect", "transmission_color", "emit", "environment"))
LOBES = ("Diffuse", "Glossy", "Transmission")


def composited(layers) -> np.ndarray:
    """Cycles' compositing rule: (Direct + Indirect) x Color per lobe, + Emission + Environment."""
    out = layers["Emission"][..., :3] + layers["Environment"][..., :3]
    for lobe in LOBES:
        out = out + (layers[f"{lobe} Direct"] + layers[f"{lobe} Indirect"]) * layers[f"{lobe} Color"]
    return out


def render(scenes, tmp_path, blend, **settings):
    """F12 of ``blend`` (48^2, pt unless the settings say otherwise) with every lighting pass
    and Caustics on: its passes and stats."""
    return render_layers(os.path.join(scenes, blend), str(tmp_path / "k.exr"), "KAUSTIKA", flags=LIGHT_FLAGS,
                         denoising_data=False, caustics_pass=True, **settings)


@pytest.fixture(scope="module")
def demo_layers(scenes, tmp_path_factory):
    """The Cornell box with a glass ball (scenes/build.py demo), path traced."""
    return render(scenes, tmp_path_factory.mktemp("light_passes"), "demo.blend")


def test_lighting_passes_add_up_to_combined(demo_layers):
    layers, stats = demo_layers
    assert set(layers) == {"Combined", "Caustics"} | {f"{lobe} {kind}" for lobe in LOBES
                                                     for kind in ("Direct", "Indirect", "Color")} \
        | {"Emission", "Environment"}
    assert not [w for w in stats["warnings"] if "render pass" in w], stats["warnings"]
    combined = layers["Combined"][..., :3]
    total = composited(layers)
    assert np.max(np.abs(total - combined)) <= 1e-5 * combined.max(), np.max(np.abs(total - combined))
    # The box is diffuse, the ball reflects and refracts (a delta lobe finds the lamp only by
    # chance: its Direct passes may be 0 here), the lamp is hidden from the camera.
    share = {name: float((layers[name] * layers[name.split()[0] + " Color"]).sum() / combined.sum())
             for lobe in LOBES for name in (f"{lobe} Direct", f"{lobe} Indirect")}
    assert share["Diffuse Direct"] > 0.3 and share["Diffuse Indirect"] > 0.2, share
    assert share["Glossy Indirect"] > 1e-3 and share["Transmission Indirect"] > 1e-3, share
    # Their Color is the clear glass's Fresnel split: reflection and refraction add up to 1
    # inside the ball's outline (at its edge, to the share of the samples that hit it).
    ball = layers["Transmission Color"].mean(axis=2) > 0.0
    assert ball.sum() > 20
    both = layers["Glossy Color"][ball] + layers["Transmission Color"][ball]
    assert np.all(both <= 1.0 + 1e-5) and np.mean(both > 1.0 - 1e-5) > 0.5, both


# Small photon maps: the passes must add up and hold the caustic, not converge.
PHOTONS = {"pt": dict(passes=16),
           "pm": dict(passes=2, global_photons=20000, caustic_photons=20000, final_gather_rays=4),
           "auto": dict(passes=4, photons_per_pass=20000), "pppm": dict(passes=4, photons_per_pass=20000),
           "vcm": dict(passes=4, light_paths=20000)}


@pytest.mark.parametrize("algorithm,chosen", [("pt", "pt"), ("pm", "pm"), ("auto", "sppm"), ("pppm", "pppm"),
                                              ("vcm", "vcm")])
def test_caustics_pass_holds_the_caustic_under_the_glass_ball(scenes, tmp_path, algorithm, chosen):
    """Where the ball shadows the floor from the lamp (light samples cannot pass the glass),
    the floor's light is what came through the ball: the Caustics pass holds nearly all of it
    (the rest is light from the floor itself via the ball).  It is a part of the Indirect
    passes, and it is nothing where no specular surface is.  pm's comes from its caustic map,
    pt's from the paths through the ball that hit the lamp, sppm's (auto's choice for a caustic
    seen through glass) and pppm's from their photons that came through it, vcm's from its
    light-tracing splats, connections and merges of light vertices that came through it; all
    add up to Combined."""
    layers, stats = render(scenes, tmp_path, "glass_caustic.blend", algorithm=algorithm, **PHOTONS[algorithm])
    assert stats["algorithm"] == chosen and not [w for w in stats["warnings"] if "render pass" in w]
    combined = layers["Combined"][..., :3]
    assert np.max(np.abs(composited(layers) - combined)) <= 1e-5 * combined.max()
    caustics = layers["Caustics"]
    colour = layers["Diffuse Color"]
    floor = colour.mean(axis=2) > 0.0
    direct = (layers["Diffuse Direct"] * colour).mean(axis=2)
    shadow = floor & (direct < 0.05 * np.median(direct[floor]))
    assert shadow.sum() > 50
    assert caustics[shadow].sum() > 0.9 * combined[shadow].sum()
    indirect = sum(layers[f"{lobe} Indirect"] * layers[f"{lobe} Color"] for lobe in LOBES)
    assert np.all(caustics <= indirect + 1e-5 * combined.max())
    assert np.all(caustics[floor & ~shadow].sum() < 0.2 * combined[floor & ~shadow].sum())


@pytest.mark.parametrize("algorithm", ["pt", "sppm"])
def test_caustics_pass_is_zero_without_specular_surfaces(scenes, tmp_path, algorithm):
    layers, stats = render(scenes, tmp_path, "cornell.blend", algorithm=algorithm, passes=2, photons_per_pass=20000)
    assert stats["algorithm"] == algorithm and not [w for w in stats["warnings"] if "render pass" in w]
    combined = layers["Combined"][..., :3]
    assert combined.max() > 0.1
    assert np.max(np.abs(composited(layers) - combined)) <= 1e-5 * combined.max()
    assert np.all(layers["Caustics"] == 0.0)


def test_volume_passes_in_fog_add_up_and_hold_the_fog_light(scenes, tmp_path):
    """The volumetric caustic scene (world fog, a glass ball, a spot lamp) with Volume Direct
    and Volume Indirect on as well (Cycles' view-layer settings, as Blender keeps them): pt
    writes them with no warning, everything adds up to Combined, and the fog's light is in
    them: the camera looks through fog at every pixel.  Measured at 48^2 beside Cycles (256
    samples, volume bounces 12) on the same file, as shares of Combined: Volume Direct 3.55 %
    (Cycles 3.73 %), Volume Indirect 10.3 % (Cycles 10.9 %; the volumetric caustic is in it)."""
    def volume_flags(scene):
        layer = scene.view_layers[0]
        layer.cycles.use_pass_volume_direct = layer.cycles.use_pass_volume_indirect = True

    layers, stats = render_layers(os.path.join(scenes, "fog_caustic.blend"), str(tmp_path / "fog.exr"), "KAUSTIKA",
                                  flags=LIGHT_FLAGS, denoising_data=False, caustics_pass=True, passes=16,
                                  prepare=volume_flags)
    assert not [w for w in stats["warnings"] if "render pass" in w], stats["warnings"]
    assert {"Volume Direct", "Volume Indirect"} <= set(layers)
    combined = layers["Combined"][..., :3]
    total = composited(layers) + layers["Volume Direct"][..., :3] + layers["Volume Indirect"][..., :3]
    assert np.max(np.abs(total - combined)) <= 1e-5 * combined.max(), np.max(np.abs(total - combined))
    share = {name: float(layers[name][..., :3].sum() / combined.sum()) for name in ("Volume Direct", "Volume Indirect")}
    assert share["Volume Direct"] > 0.01 and share["Volume Indirect"] > 0.01, share
