"""Pass subsets through Blender's own pipeline (settings part_count / part_index, the part
file the engine writes beside the output image, ``kaustika merge``): parts 1/3, 2/3, 3/3
merged equal the one-machine render of the same passes for every algorithm with
independent passes, up to float rounding."""
import os

import numpy as np
import pytest

from kaustika.core.parts import PartError, merge_parts

PASSES = 6
# pm with its visibility culling (the default, core.visibility).
EXTRA = {"pm": {"global_photons": 3000, "caustic_photons": 3000, "final_gather_rays": 4},
         "pppm": {"photons_per_pass": 3000}}


def _render(scenes, tmp_path, name, algorithm, **sets):
    from kaustika.engine import batch
    out = str(tmp_path / f"{name}.exr")
    stats = batch.render_file(os.path.join(scenes, "cornell_spheres.blend"), out, seed=2, passes=PASSES,
                              time_limit=0.0, algorithm=algorithm, resolution=(16, 16),
                              sets=list({"processes": 1, **EXTRA.get(algorithm, {}), **sets}.items()))
    assert not stats.get("error"), stats.get("error")
    return batch.read_image(out), stats


@pytest.mark.parametrize("algorithm", ["pt", "pm", "pppm", "lt", "bpt", "bpm", "vcm"])
def test_parts_merged_equal_the_one_machine_render(scenes, tmp_path, algorithm):
    one, st = _render(scenes, tmp_path, "one", algorithm)
    part_files = []
    for k in (1, 2, 3):
        _, stats = _render(scenes, tmp_path, f"part{k}", algorithm, part_count=3, part_index=k)
        # Beside the output image, named after it.
        assert stats["part_file"] == str(tmp_path / f"part{k}.kpart.npz")
        part_files.append(stats["part_file"])
    merged = merge_parts(part_files)
    image = merged.film.image()
    difference = float(np.max(np.abs(image - one)))
    print(f"{algorithm} through Blender: max abs difference {difference:.3g} (image max {float(np.max(one)):.3g})")
    assert difference <= 1e-6 * float(np.max(one))
    assert merged.passes == list(range(PASSES))
    assert merged.header["frame"] == 1 and merged.header["resolution"] == [16, 16]


def test_a_part_of_sequential_ppm_fails_the_render_with_the_reason(scenes, tmp_path):
    from kaustika.engine import batch
    with pytest.raises(batch.BatchError, match="sppm cannot be split into parts"):
        _render(scenes, tmp_path, "sppm", "sppm", photons_per_pass=1000, part_count=2, part_index=1)


def test_parts_of_another_frame_are_refused(scenes, tmp_path):
    from kaustika.engine import batch
    _, first = _render(scenes, tmp_path, "f1", "pt", part_count=2, part_index=1)
    out = str(tmp_path / "f2.exr")
    stats = batch.render_file(os.path.join(scenes, "cornell_spheres.blend"), out, seed=2, passes=PASSES,
                              time_limit=0.0, algorithm="pt", resolution=(16, 16), frame=2,
                              sets=[("processes", 1), ("part_count", 2), ("part_index", 2)])
    with pytest.raises(PartError, match="frame 2 differs from 1"):
        merge_parts([first["part_file"], stats["part_file"]])

