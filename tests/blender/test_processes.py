"""Worker processes through Blender's own pipeline: Kaustika's automatic process count is
Blender's Threads setting (Performance panel, ``blender -t N``), and the passes the
workers render give the image one process gives (core.processes)."""
import os

import numpy as np
import pytest

import kaustika.core.render as core_render


@pytest.fixture
def render_with_threads(scenes, tmp_path, monkeypatch):
    from kaustika.engine import batch
    # Start workers whatever the render's length (the tiny test renders would not).
    monkeypatch.setattr(core_render, "MIN_REMAINING_SECONDS", 0.0)

    def render(threads: int, **sets):
        scene = batch.open_blend(os.path.join(scenes, "cornell.blend"))
        batch.apply_overrides(scene, seed=3, passes=6, time_limit=0.0, algorithm="vcm",
                              resolution=(32, 32), sets=list(sets.items()))
        scene.render.threads_mode = "FIXED"
        scene.render.threads = threads
        out = batch.set_output(scene, str(tmp_path / f"t{threads}-{len(sets)}.exr"))
        batch.render(scene)
        return batch.read_image(out), batch.last_stats()
    return render


def test_blender_threads_set_the_process_count_and_the_image_is_the_same(render_with_threads):
    one, st1 = render_with_threads(1)
    two, st2 = render_with_threads(2)
    assert st1["settings"]["processes"] == 1 and "processes" not in st1["counters"]
    assert st2["settings"]["processes"] == 2
    assert st2["counters"]["processes"] == 2 and st2["counters"]["worker_passes"] >= 1
    assert st1["passes"] == st2["passes"] == 6
    assert not st2["error"] and not any("render process" in w for w in st2["warnings"]), st2["warnings"]
    np.testing.assert_allclose(two, one, rtol=1e-5, atol=1e-6 * float(np.max(one)))


def test_a_fixed_process_count_overrides_blender_threads(render_with_threads):
    _, st = render_with_threads(2, processes=1)
    assert st["settings"]["processes"] == 1 and "processes" not in st["counters"]
