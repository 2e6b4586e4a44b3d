"""Lighting passes in the core (core.light_passes, core.path_categories): the split leaves
Combined as it was, the passes add up to it by Cycles' rule, and the film's sums that carry
them add up exactly over worker processes and farm parts.

The sum is exact up to rounding: every contribution goes to one slot, or is split by lobe
shares that add up to 1; the images are float32, and Direct / Indirect are divided by Color
and multiplied back, a few ulps of the pixel's value (bounded here by 1e-5 of the brightest).
"""
import dataclasses
import functools

import numpy as np
import pytest

import kaustika.core.render as core_render
from kaustika.core.integrators.vcm import VertexMerging
from kaustika.core.light_passes import LOBES, NAMES, wanted
from kaustika.core.parts import merge_parts, write_part
from kaustika.core.render import render_film
from kaustika.core.scene import Materials
from kaustika.core.settings import RenderSettings

import stats as S
from builders import MIRROR, cornell_scene, mirror_floor_radiance, mirror_sds_exact, mirror_sds_scene

FLOAT32_SUM = 1e-5


def composited(images) -> np.ndarray:
    """Cycles' compositing rule: (Direct + Indirect) x Color per lobe, + Volume Direct and
    Indirect + Emission + Environment."""
    out = images["Emission"] + images["Environment"] + images["Volume Direct"] + images["Volume Indirect"]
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


def glass_block_box(size=16, roughness=0.3):
    """glossy_box with its block made of clear glass (``roughness`` 0: a delta lobe, which
    the light tracer cannot see through; rough: an S vertex it can): Transmission at the
    first hit and a caustic under the block that pt finds too (the lamp is an area lamp).
    A box pixel filter, as light tracing's splats have."""
    scene = glossy_box(size)
    material = scene.geometry.material.copy()
    material[-12:] = 3                      # the block: the last of cornell_scene's parts
    rows = [dict(name="white", base_color=(0.73, 0.73, 0.73), metallic=0.5, roughness=0.35),
            dict(name="red", base_color=(0.65, 0.05, 0.05), metallic=1.0, roughness=0.3),
            dict(name="green", base_color=(0.12, 0.45, 0.15), specular=0.5, roughness=0.2),
            dict(name="glass", base_color=(1.0, 1.0, 1.0), transmission=1.0, roughness=roughness, ior=1.5)]
    return dataclasses.replace(scene, geometry=dataclasses.replace(scene.geometry, material=material),
                               materials=Materials.from_rows(rows),
                               camera=dataclasses.replace(scene.camera, filter_width=0.0))


# Small photon counts: the passes must add up, not converge.
PHOTONS = {"global_photons": 3000, "caustic_photons": 3000, "final_gather_rays": 4}
# The bidirectional algorithms' light subpaths per pass (the box is 16^2).
LIGHT_PATHS = {"light_paths": 1024}


def settings(**values):
    return RenderSettings.from_mapping({"seed": 4, "algorithm": "pt", "passes": 4, "processes": 1, **values})


@pytest.mark.parametrize("algorithm,extra", [
    ("pt", {}), ("pm", PHOTONS), ("pm", {**PHOTONS, "irradiance_cache": False}),
    ("sppm", {"photons_per_pass": 3000}), ("ppm", {"photons_per_pass": 3000}), ("pppm", {"photons_per_pass": 3000}),
    ("ppm", {"photons_per_pass": 3000, "samples_per_pass": 2}),    # two visible points per pixel
    ("lt", LIGHT_PATHS), ("bpt", LIGHT_PATHS), ("bpm", LIGHT_PATHS),
])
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
    if split.progressive is not None:
        # sppm's and ppm's running estimate (tau / (N_e pi R^2)) is split by the same rule
        # as its whole: its passes (all Indirect, its Color 0) add up to it, to rounding.
        lights = list(split.light_passes)
        indirect = sum(split.progressive_light[:, lights.index(f"{lobe} Indirect")] for lobe in LOBES)
        assert split.progressive.max() > 0.1 * combined.max()
        np.testing.assert_allclose(indirect, split.progressive, rtol=1e-9, atol=1e-12 * split.progressive.max())


NO_MIRROR = dict(MIRROR, mirror_z=(0.0, 0.0))


def by_the_mirror(X, Y):
    """The part of the floor's light in mirror_sds_scene that came by the mirror (L S D)."""
    return mirror_floor_radiance(X, Y) - mirror_floor_radiance(X, Y, NO_MIRROR)


@pytest.mark.parametrize("algorithm,parts", [("sppm", 2), ("ppm", 2), ("pppm", 2), ("lt", 1), ("bpt", 1), ("bpm", 2),
                                             ("vcm", 2)])
def test_the_caustics_pass_is_the_light_that_came_by_the_mirror(algorithm, parts):
    """mirror_sds_scene: a point lamp beside a mirror over a diffuse floor, seen directly
    (E D) and in the mirror (E S D).  The Caustics pass is the floor's light that came by the
    mirror, exactly known, in both parts of the view (``parts`` 1: the first alone; light
    tracing and connections cannot sample L S D S E from a point lamp, and neither can
    Combined); where the floor is seen in the mirror, it is a part of the mirror's Glossy
    Indirect.  Tolerance: the ratio of the sums over each part, measured over 20 seeds
    (4 passes of 20k photons, 16 x 16): mean 1.005-1.022, s.d. 0.025-0.034 (ppm by the mirror
    0.058: its visible points are fixed, not spread over the pixel); lt's and bpt's (their
    splats, 20k light paths) 1.011 +- 0.022 over 10 seeds, bpm's 1.041 +- 0.041 and 1.002 +-
    0.054, vcm's 1.021 +- 0.025 and the same 1.002 +- 0.054 by the mirror (merging alone finds
    it; radius factor 0.02: the automatic radius gave s.d. 0.11); 0.25 is 4.3 s.d. of the worst,
    and the wrong filings give 0 (no caustic found) or about 5 to 7 (all the floor's light
    taken for the caustic)."""
    scene = mirror_sds_scene(16)
    exact, via_mirror = mirror_sds_exact(scene, with_mirror_share=True, radiance=by_the_mirror)
    film, stats = render_film(scene, settings(algorithm=algorithm, photons_per_pass=20000, light_paths=20000,
                                              radius_factor=0.02), light_passes=NAMES)
    assert not stats.warnings, stats.warnings
    images = film.light_pass_images()
    combined = film.image()[..., :3]
    assert np.max(np.abs(composited(images) - combined)) <= FLOAT32_SUM * combined.max()
    caustics = images["Caustics"][..., 0]
    for part in (via_mirror == 0.0, via_mirror == 1.0)[:parts]:
        assert part.sum() > 50
        assert abs(caustics[part].sum() / exact[part].sum() - 1.0) < 0.25, (caustics[part].sum(), exact[part].sum())
    mirror = via_mirror == 1.0
    glossy = (images["Glossy Indirect"] * images["Glossy Color"])[..., 0]
    assert np.all(caustics[mirror] <= glossy[mirror] + FLOAT32_SUM * combined.max())
    assert np.all(images["Diffuse Color"][mirror] == 0.0)


def test_a_progressive_estimate_that_combined_drops_is_dropped_from_the_passes_too():
    """A pixel whose running estimate is not finite loses it in Combined (core.film) and in
    its lighting passes alike, so they still add up; the other pixels keep theirs."""
    from kaustika.core.film import Film
    names = ("Diffuse Indirect", "Diffuse Color")
    film = Film(2, 1, names)
    film.add_samples(np.arange(2), np.full((2, 3), 0.5), np.array([[[0.5] * 3, [1.0] * 3]] * 2))
    film.progressive = np.array([[np.nan, 0.0, 0.0], [0.25, 0.25, 0.25]])
    film.progressive_light = np.array([[[np.nan, 0.0, 0.0], [0.0] * 3], [[0.25] * 3, [0.0] * 3]])
    combined = film.image()[0, :, :3]
    indirect = film.light_pass_images()["Diffuse Indirect"][0]
    np.testing.assert_array_equal(combined, [[0.5] * 3, [0.75] * 3])
    np.testing.assert_array_equal(indirect, combined)


def test_a_direct_pass_brings_its_colour():
    assert wanted(["Glossy Indirect", "Emission"]) == ("Glossy Indirect", "Glossy Color", "Emission")


def light_of(images) -> dict:
    """The passes' light as the film averaged it: Direct and Indirect times their Color."""
    out = {}
    for name, image in images.items():
        lobe, _, kind = name.partition(" ")
        out[name] = image * images[f"{lobe} Color"] if kind in ("Direct", "Indirect") and lobe in LOBES else image
    return out


@functools.lru_cache(maxsize=None)
def pt_passes(roughness):
    scene = glass_block_box(roughness=roughness)
    film, _ = render_film(scene, settings(passes=512, seed=1), light_passes=NAMES)
    return scene, light_of(film.light_pass_images())


@pytest.mark.parametrize("algorithm,roughness,passes", [("lt", 0.3, 128), ("bpt", 0.0, 64), ("bpm", 0.0, 64),
                                                      ("vcm", 0.0, 64)])
def test_the_bidirectional_algorithms_passes_agree_with_pt(algorithm, roughness, passes):
    """Every lighting pass of an algorithm against pt's on the same scene: the image means,
    by the z-test of independent renders (tests/stats.py: the standard error from the
    pixels' own differences), |z| <= 4.  Measured (16^2, pt 512 passes, seeds 1 and 2):
    lt |z| <= 1.3 over the passes on the rough-glass box, bpt |z| <= 2.1, bpm and vcm <= 1.4
    on the clear-glass box (through whose delta lobes the camera sees the floor: SDS paths,
    so vcm merges); a filing that swapped Diffuse
    Direct and Indirect would give z ~ 20, one that lost the caustic z ~ 8.  The passes add
    up to Combined here too, with Transmission and Caustics in them."""
    scene, reference = pt_passes(roughness)
    film, stats = render_film(scene, settings(algorithm=algorithm, passes=passes, seed=2, **LIGHT_PATHS),
                              light_passes=NAMES)
    assert stats.algorithm == algorithm and not stats.warnings, stats.warnings
    combined = film.image()[..., :3]
    images = film.light_pass_images()
    assert np.max(np.abs(composited(images) - combined)) <= FLOAT32_SUM * combined.max()
    light = light_of(images)
    for name in NAMES:
        if np.abs(reference[name]).max() < 1e-12 * combined.max():       # Emission, Environment, ...
            assert np.abs(light[name]).max() < 1e-12 * combined.max(), name
            continue
        t = S.mean_test(light[name], reference[name])
        assert abs(t.z) <= 4.0, f"{name}: {t}"
    assert reference["Caustics"].mean() > 0.005 * combined.mean()
    assert reference["Transmission Indirect"].mean() > 0.03 * combined.mean()


def test_an_algorithm_that_cannot_split_warns_once_and_leaves_them_out(monkeypatch):
    # Every algorithm splits now: one that would not (Integrator.splits_light False), as vcm.
    algorithm = "vcm"
    monkeypatch.setattr(VertexMerging, "splits_light", False)
    film, stats = render_film(cornell_scene(size=8), settings(algorithm=algorithm, passes=1, light_paths=64),
                              light_passes=NAMES)
    warned = [w for w in stats.warnings if "render passes" in w]
    assert len(warned) == 1 and algorithm in warned[0] and "'Diffuse Direct'" in warned[0], stats.warnings
    assert film.light_pass_images() == {}


@pytest.mark.parametrize("extra", [{}, {"algorithm": "pppm", "photons_per_pass": 3000},
                                   {"algorithm": "lt", "light_paths": 576}])
def test_parts_and_worker_processes_carry_the_passes_exactly(tmp_path, monkeypatch, extra):
    """Two parts, each with a worker process: their merged passes are the one-process render's
    (pt's, and pppm's: its passes are independent estimates, sppm's and ppm's are not)."""
    monkeypatch.setattr(core_render, "MIN_REMAINING_SECONDS", 0.0)
    scene = glossy_box(size=12)
    one, _ = render_film(scene, settings(passes=6, **extra), light_passes=NAMES)
    paths = []
    for k in (1, 2):
        part = settings(passes=6, part_count=2, part_index=k, processes=2, **extra)
        film, stats = render_film(scene, part, light_passes=NAMES)
        assert stats.counters.get("worker_passes", 0) >= 1
        paths.append(write_part(str(tmp_path / f"p{k}.kpart.npz"), film, scene, part, stats))
    merged = merge_parts(paths).film
    assert merged.light_passes == one.light_passes
    expected = one.light_pass_images()
    for name, image in merged.light_pass_images().items():
        np.testing.assert_allclose(image, expected[name], rtol=1e-5, atol=1e-6 * float(np.max(expected[name]) + 1e-30),
                                   err_msg=name)


def split_as_combined(scene, **values):
    """(film, stats, pass images) of ``scene`` rendered with every lighting pass, after
    checking that Combined is the image without the passes (the same random numbers) and
    that the passes add up to it."""
    plain, _ = render_film(scene, settings(**values))
    split, stats = render_film(scene, settings(**values), light_passes=NAMES)
    combined = split.image()[..., :3]
    np.testing.assert_allclose(combined, plain.image()[..., :3], rtol=1e-6, atol=1e-7)
    images = split.light_pass_images()
    assert np.max(np.abs(composited(images) - combined)) <= FLOAT32_SUM * combined.max()
    return split, stats, images


def wax_block_box(size=16, weight=1.0):
    """The Cornell box, its surfaces without a specular layer, its block of wax (Principled
    subsurface, mean free paths a fifth to a twentieth of the block): every lobe is
    diffuse, and pt random-walks inside the block (core.subsurface)."""
    scene = cornell_scene(size=size)
    material = scene.geometry.material.copy()
    material[-12:] = 3                      # the block: the last of cornell_scene's parts
    rows = [dict(name="white", base_color=(0.73, 0.73, 0.73), specular=0.0),
            dict(name="red", base_color=(0.65, 0.05, 0.05), specular=0.0),
            dict(name="green", base_color=(0.12, 0.45, 0.15), specular=0.0),
            dict(name="wax", base_color=(0.9, 0.8, 0.6), specular=0.0, subsurface=weight,
                 subsurface_radius=(0.05, 0.025, 0.0125), subsurface_scale=1.0)]
    return dataclasses.replace(scene, geometry=dataclasses.replace(scene.geometry, material=material),
                               materials=Materials.from_rows(rows))


@pytest.mark.parametrize("algorithm,extra", [("pt", {}), ("sppm", {"photons_per_pass": 3000})])
def test_subsurface_walks_are_diffuse_bounces_in_the_passes(algorithm, extra):
    """pt (and sppm, whose visible points are the walks' exits) with the passes random-walks
    inside the wax (no 'rendered as diffuse' warning), with Combined as without the passes;
    every walk is filed as a Diffuse bounce (Cycles), so the passes add up with Glossy and
    Transmission empty, and the exits' light samples at the first hit are Diffuse Direct: the
    wax's Direct differs from the same block drawn diffuse."""
    split, stats, images = split_as_combined(wax_block_box(), passes=8, algorithm=algorithm, **extra)
    assert not any("subsurface" in w for w in stats.warnings), stats.warnings
    for lobe in ("Glossy", "Transmission"):
        for part in ("Direct", "Indirect"):
            assert np.all(images[f"{lobe} {part}"] == 0.0), lobe
    drawn_diffuse, _ = render_film(wax_block_box(weight=0.0), settings(passes=8, algorithm=algorithm, **extra),
                                   light_passes=NAMES)
    direct, direct_diffuse = images["Diffuse Direct"], drawn_diffuse.light_pass_images()["Diffuse Direct"]
    assert np.abs(direct - direct_diffuse).max() > 0.05 * direct.max()


def test_media_split_into_the_volume_passes_in_pt():
    """pt in a fog-filled Cornell box with the passes: no warning, Combined as without them,
    the passes add up to it, and a path whose first vertex is in the fog goes to Volume Direct
    (its light samples, its phase ray's emitter hits) or Volume Indirect, the others to the
    surface lobes; with the fog alone scattering (lamps in fog before a black backdrop) every
    light is Volume light."""
    from test_media import fog_cornell, lamps_in_fog
    split, stats, images = split_as_combined(fog_cornell(1.0, size=12), passes=8)
    assert not any("render passes" in w for w in stats.warnings), stats.warnings
    combined = split.image()[..., :3]
    share = {name: float(images[name].sum() / combined.sum()) for name in ("Volume Direct", "Volume Indirect")}
    share["Diffuse"] = float(((images["Diffuse Direct"] + images["Diffuse Indirect"]) * images["Diffuse Color"]).sum()
                             / combined.sum())
    assert min(share.values()) > 0.01, share
    only_fog, _ = render_film(lamps_in_fog(size=8), settings(passes=8), light_passes=NAMES)
    images = only_fog.light_pass_images()
    volume = images["Volume Direct"] + images["Volume Indirect"]
    assert volume.max() > 0.0
    np.testing.assert_allclose(volume, only_fog.image()[..., :3], rtol=1e-5, atol=1e-6 * volume.max())
