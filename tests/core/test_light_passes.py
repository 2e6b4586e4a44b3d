"""Lighting passes in the core (core.light_passes, core.path_categories): the split leaves
Combined as it was, the passes add up to it by Cycles' rule, and the film's sums that carry
them add up exactly over worker processes and farm parts.

The sum is exact up to rounding: every contribution goes to one slot, or is split by lobe
shares that add up to 1; the images are float32, and Direct / Indirect are divided by Color
and multiplied back, a few ulps of the pixel's value (bounded here by 1e-5 of the brightest).
"""
import dataclasses

import numpy as np
import pytest

import kaustika.core.render as core_render
from kaustika.core.light_passes import LOBES, NAMES, wanted
from kaustika.core.parts import merge_parts, write_part
from kaustika.core.render import render_film
from kaustika.core.scene import Materials
from kaustika.core.settings import RenderSettings

from builders import cornell_scene

FLOAT32_SUM = 1e-5


def composited(images) -> np.ndarray:
    """Cycles' compositing rule: (Direct + Indirect) x Color per lobe, + Emission + Environment."""
    out = images["Emission"] + images["Environment"]
    for lobe in LOBES:
        out = out + (images[f"{lobe} Direct"] + images[f"{lobe} Indirect"]) * images[f"{lobe} Color"]
    return out


def glossy_box(size=16):
    """The Cornell box with half-metallic rough white surfaces, a rough metal and a rough
    plastic wall: diffuse and glossy lobes at the first hit."""
    scene = cornell_scene(size=size)
    return dataclasses.replace(scene, materials=Materials.from_rows([
        dict(name="white", base_color=(0.73, 0.73, 0.73), metallic=0.5, roughness=0.35),
        dict(name="red", base_color=(0.65, 0.05, 0.05), metallic=1.0, roughness=0.3),
        dict(name="green", base_color=(0.12, 0.45, 0.15), specular=0.5, roughness=0.2),
    ]))


# Small photon counts: the passes must add up, not converge.
PHOTONS = {"global_photons": 3000, "caustic_photons": 3000, "final_gather_rays": 4}


def settings(**values):
    return RenderSettings.from_mapping({"seed": 4, "algorithm": "pt", "passes": 4, "processes": 1, **values})


@pytest.mark.parametrize("algorithm,extra", [("pt", {}), ("pm", PHOTONS), ("pm", {**PHOTONS, "irradiance_cache": False})])
def test_passes_leave_combined_unchanged_and_add_up_to_it(algorithm, extra):
    scene = glossy_box()
    plain, _ = render_film(scene, settings(algorithm=algorithm, **extra))
    split, stats = render_film(scene, settings(algorithm=algorithm, **extra), light_passes=NAMES)
    assert not stats.warnings, stats.warnings
    combined = split.image()[..., :3]
    # The same random numbers and the same contributions, only filed apart.
    np.testing.assert_allclose(combined, plain.image()[..., :3], rtol=1e-6, atol=1e-7)
    images = split.light_pass_images()
    assert set(images) == set(NAMES)
    total = composited(images)
    assert np.max(np.abs(total - combined)) <= FLOAT32_SUM * combined.max()
    share = {name: float((images[name] * images[name.split()[0] + " Color"]).sum() / combined.sum())
             for lobe in ("Diffuse", "Glossy") for name in (f"{lobe} Direct", f"{lobe} Indirect")}
    assert min(share.values()) > 0.01, share
    assert np.all(images["Transmission Color"] == 0.0) and np.all(images["Caustics"] == 0.0)


def test_a_direct_pass_brings_its_colour():
    assert wanted(["Glossy Indirect", "Emission"]) == ("Glossy Indirect", "Glossy Color", "Emission")


@pytest.mark.parametrize("algorithm", ["vcm", "sppm"])
def test_an_algorithm_that_cannot_split_warns_once_and_leaves_them_out(algorithm):
    film, stats = render_film(cornell_scene(size=8), settings(algorithm=algorithm, passes=1, photons_per_pass=500,
                                                               light_paths=64), light_passes=NAMES)
    warned = [w for w in stats.warnings if "render passes" in w]
    assert len(warned) == 1 and algorithm in warned[0] and "'Diffuse Direct'" in warned[0], stats.warnings
    assert film.light_pass_images() == {}


def test_parts_and_worker_processes_carry_the_passes_exactly(tmp_path, monkeypatch):
    """Two parts, each with a worker process: their merged passes are the one-process render's."""
    monkeypatch.setattr(core_render, "MIN_REMAINING_SECONDS", 0.0)
    scene = glossy_box(size=12)
    one, _ = render_film(scene, settings(passes=6), light_passes=NAMES)
    paths = []
    for k in (1, 2):
        part = settings(passes=6, part_count=2, part_index=k, processes=2)
        film, stats = render_film(scene, part, light_passes=NAMES)
        assert stats.counters.get("worker_passes", 0) >= 1
        paths.append(write_part(str(tmp_path / f"p{k}.kpart.npz"), film, scene, part, stats))
    merged = merge_parts(paths).film
    assert merged.light_passes == one.light_passes
    expected = one.light_pass_images()
    for name, image in merged.light_pass_images().items():
        np.testing.assert_allclose(image, expected[name], rtol=1e-5, atol=1e-6 * float(np.max(expected[name]) + 1e-30),
                                   err_msg=name)
