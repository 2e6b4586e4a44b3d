"""Pass subsets and their merge (core.parts, ``kaustika merge``): no Blender.

Part K of N renders the global passes K-1, K-1+N, ...; the parts' film sums added up are
the film of one process rendering every pass, so the merge of parts 1/3, 2/3, 3/3 must
equal the one-process image up to float rounding (the float64 sums are added in another
order; the float32 image of these scenes comes out bit-identical).  Parts of different
renders are refused with a one-line reason; a missing part is reported and the rest still
makes an image."""
import json
import os

import numpy as np
import pytest

import kaustika.core.render as core_render
from kaustika.core import parts
from kaustika.core.parts import PartError, PartSpec, merge_parts, write_part
from kaustika.core.render import render, render_film
from kaustika.core.settings import RenderSettings, SettingsError
from kaustika.engine import cli

from builders import cornell_scene, mirror_sds_scene

PASSES = 6
# Small photon counts: the parts must be cheap, not converged.
# pm with its visibility culling (the default): the cells are the probe's, which every part
# probes alike, and lookups outside them read the pass's own photons (core.visibility).
EXTRA = {"pm": {"global_photons": 3000, "caustic_photons": 3000, "final_gather_rays": 4},
         "pppm": {"photons_per_pass": 3000}}
INDEPENDENT = ("pt", "pm", "pppm", "lt", "bpt", "bpm", "vcm")


def _settings(algorithm, **values):
    return RenderSettings.from_mapping({"seed": 4, "algorithm": algorithm, "passes": PASSES, "processes": 1,
                                        **EXTRA.get(algorithm, {}), **values})


def _scene(algorithm):
    # Caustic paths (a mirror over a floor) for the photon mappers and the merging family.
    return mirror_sds_scene(size=16) if algorithm in ("pm", "pppm", "bpm", "vcm") else cornell_scene(size=16)


def _write_parts(tmp_path, scene, algorithm, count=3, only=None, tag="", **values):
    paths = []
    for k in only or range(1, count + 1):
        settings = _settings(algorithm, part_count=count, part_index=k, **values)
        film, stats = render_film(scene, settings)
        paths.append(write_part(str(tmp_path / f"{algorithm}{tag}-{k}of{count}{parts.PART_SUFFIX}"),
                                film, scene, settings, stats))
    return paths


@pytest.mark.parametrize("algorithm", INDEPENDENT)
def test_merged_parts_equal_the_one_process_render(tmp_path, algorithm):
    scene = _scene(algorithm)
    one, st = render(scene, _settings(algorithm))
    merged = merge_parts(_write_parts(tmp_path, scene, algorithm))
    image = merged.film.image()
    difference = float(np.max(np.abs(image - one)))
    print(f"{algorithm}: max abs difference {difference:.3g} (image max {float(np.max(one)):.3g})")
    assert difference <= 1e-6 * float(np.max(one))
    assert merged.passes == list(range(PASSES)) and not merged.missing
    # Every ray and photon counted, wherever it was traced, and pm's culled caustic photons
    # and lookups outside its cells are the same.
    for name in st.summed_counters():
        assert merged.counters[name] == st.counters[name], name
    if algorithm == "pm":
        assert st.counters["photons_culled_caustic"] > 0 and st.counters["visibility_misses_caustic"] > 0
    # Rays: each part probes what pass 0 fixes for all (pm's visibility cells, vcm's and
    # pppm's radius) once more, and those rays are traced too.
    if algorithm in ("pt", "lt", "bpt"):
        assert merged.counters["rays"] == st.counters["rays"]
    else:
        assert merged.counters["rays"] > st.counters["rays"]


def test_a_part_shares_its_passes_with_worker_processes(tmp_path, monkeypatch):
    """Worker processes inside a part render that part's passes (the same indices)."""
    monkeypatch.setattr(core_render, "MIN_REMAINING_SECONDS", 0.0)
    scene = _scene("vcm")
    one, _ = render(scene, _settings("vcm", passes=8))
    paths = []
    for k in (1, 2):
        settings = _settings("vcm", passes=8, part_count=2, part_index=k, processes=2)
        film, stats = render_film(scene, settings)
        assert stats.pass_indices == list(range(k - 1, 8, 2))
        assert stats.counters.get("worker_passes", 0) >= 1
        paths.append(write_part(str(tmp_path / f"p{k}.kpart.npz"), film, scene, settings, stats))
    np.testing.assert_allclose(merge_parts(paths).film.image(), one, rtol=1e-5, atol=1e-6 * float(np.max(one)))


def test_a_missing_part_is_reported_and_the_rest_is_an_image(tmp_path):
    scene = cornell_scene(size=16)
    full, _ = render(scene, _settings("bpt", passes=12))
    merged = merge_parts(_write_parts(tmp_path, scene, "bpt", only=(1, 3), passes=12))
    assert [str(p) for p in merged.missing] == ["2/3"]
    assert merged.missing_passes == [1, 4, 7, 10]
    assert merged.passes == [0, 2, 3, 5, 6, 8, 9, 11]
    assert merged.report()[0].startswith("merged 8 of 12 passes from 2 of 3 parts")
    assert any("part 2/3 is missing" in line for line in merged.report())
    image = merged.film.image()
    assert np.all(np.isfinite(image))
    # An average of 8 of the 12 passes: the same image up to noise (light tracing's splats
    # are divided by the passes present, camera samples by the samples present).
    assert abs(float(np.mean(image[..., :3])) / float(np.mean(full[..., :3])) - 1.0) < 0.05


def test_time_budget_parts_render_their_own_pass_indices(tmp_path):
    scene = cornell_scene(size=16)
    paths = _write_parts(tmp_path, scene, "pt", count=2, passes=0, time_limit=0.5)
    merged = merge_parts(paths)
    assert merged.header["passes_total"] == 0 and not merged.missing
    assert len(merged.passes) >= 2
    for path in paths:
        part = parts.read_part(path)
        k, n = part.header["part"]
        assert all(i % n == k - 1 for i in part.header["passes"] + part.header["partial_passes"])
    assert np.all(np.isfinite(merged.film.image()))


@pytest.mark.parametrize("algorithm", ["sppm", "ppm"])
def test_sequential_progressive_passes_are_refused(algorithm):
    with pytest.raises(SettingsError, match=f"{algorithm} cannot be split into parts.*pppm"):
        render_film(cornell_scene(size=8), _settings(algorithm, photons_per_pass=500, part_count=2, part_index=1))


def test_part_settings_are_checked():
    with pytest.raises(SettingsError, match="part_index.*above part_count"):
        _settings("pt", part_count=2, part_index=3)
    with pytest.raises(SettingsError, match="would render no pass"):
        _settings("pt", passes=2, part_count=4, part_index=3)
    assert PartSpec.parse("2/3") == PartSpec(2, 3)
    for bad in ("0/3", "4/3", "x", "1/2/3"):
        with pytest.raises(PartError, match="part"):
            PartSpec.parse(bad)
    assert [PartSpec(2, 3).pass_index(j) for j in range(3)] == [1, 4, 7]
    assert PartSpec(3, 3).share(7) == 2


def _read_exr(path):
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(path)
    try:
        return np.asarray(inp.read_image(format="float"), np.float32)
    finally:
        inp.close()


@pytest.fixture(scope="module")
def reference_parts(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("parts")
    return tmp, _write_parts(tmp, cornell_scene(size=12), "pt", count=2)


@pytest.mark.parametrize("make_other,reason", [
    (lambda tmp: _write_parts(tmp, cornell_scene(size=12), "pt", count=2, only=(2,), tag="s", seed=5),
     "setting 'seed' is 5, not 4"),
    (lambda tmp: _write_parts(tmp, cornell_scene(size=12, light="point"), "pt", count=2, only=(2,), tag="l"),
     "another scene"),
    (lambda tmp: _write_parts(tmp, cornell_scene(size=8), "pt", count=2, only=(2,), tag="r"),
     "resolution"),
    (lambda tmp: _write_parts(tmp, cornell_scene(size=12), "bpt", count=2, only=(2,)), "algorithm bpt"),
    (lambda tmp: _write_parts(tmp, cornell_scene(size=12), "pt", count=3, only=(2,), tag="n"),
     "a part of 3, not of 2"),
    (lambda tmp: _write_parts(tmp, cornell_scene(size=12), "pt", count=2, only=(1,), tag="d"), "given twice"),
])
def test_parts_of_different_renders_are_refused(reference_parts, make_other, reason):
    tmp, (first, _) = reference_parts
    other = make_other(tmp)[0]
    with pytest.raises(PartError, match=reason) as info:
        merge_parts([first, other])
    assert "\n" not in str(info.value)


def test_parts_of_another_kaustika_version_are_refused(reference_parts, monkeypatch, tmp_path):
    _, (first, _) = reference_parts
    monkeypatch.setattr(parts, "kaustika_version", lambda: "9.9.9")
    other = _write_parts(tmp_path, cornell_scene(size=12), "pt", count=2, only=(2,))[0]
    with pytest.raises(PartError, match="Kaustika version 9.9.9 differs"):
        merge_parts([first, other])


def test_a_file_that_is_not_a_part_is_refused(tmp_path):
    bogus = tmp_path / "bogus.kpart.npz"
    bogus.write_bytes(b"not a zip")
    with pytest.raises(PartError, match="not a Kaustika part file"):
        merge_parts([str(bogus)])
    with pytest.raises(PartError, match="no such part file"):
        merge_parts([str(tmp_path / "absent.kpart.npz")])


def test_merge_command_writes_the_image_and_sums_the_stats(reference_parts, tmp_path, capsys):
    _, paths = reference_parts
    scene = cornell_scene(size=12)
    one, st = render(scene, _settings("pt"))
    out, stats = tmp_path / "merged.exr", tmp_path / "merged.json"
    assert cli.main(["merge", *paths, "-o", str(out), "--stats", str(stats)]) == 0
    assert "merged 6 of 6 passes from 2 of 2 parts" in capsys.readouterr().err
    image = _read_exr(str(out))
    assert float(np.max(np.abs(image - one))) <= 1e-6 * float(np.max(one))
    data = json.loads(stats.read_text())
    assert data["passes"] == PASSES and data["parts"] == ["1/2", "2/2"]
    assert data["counters"]["rays"] == st.counters["rays"]


def test_merge_command_refuses_bad_input_with_one_line(reference_parts, tmp_path, capsys):
    _, paths = reference_parts
    cases = [
        (["merge", paths[0], paths[0], "-o", str(tmp_path / "a.exr")], "given twice"),
        (["merge", paths[0], "-o", str(tmp_path / "a.png")], "must end in .exr"),
        (["merge", str(tmp_path / "none.kpart.npz"), "-o", str(tmp_path / "a.exr")], "no such part file"),
        (["merge", "-o", str(tmp_path / "a.exr")], "PART"),
    ]
    for argv, reason in cases:
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and reason in err, err
        assert not os.path.exists(tmp_path / "a.exr")


def test_merge_command_reports_a_missing_part(tmp_path, capsys):
    """Not given, or given but absent (a machine that failed): reported, the rest merged."""
    paths = _write_parts(tmp_path, cornell_scene(size=12), "pt", count=3, only=(1, 3))
    out = tmp_path / "m.exr"
    absent = str(tmp_path / "pt-2of3.kpart.npz")
    for given in (paths, [paths[0], absent, paths[1]]):
        assert cli.main(["merge", *given, "-o", str(out)]) == 0
        err = capsys.readouterr().err
        assert "merged 4 of 6 passes from 2 of 3 parts" in err and "part 2/3 is missing" in err
        assert (absent in err) == (absent in given)
    assert out.exists()
