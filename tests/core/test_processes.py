"""Passes rendered in worker processes (core.processes): real processes, real pipes.

The passes of pt, pm and the bidirectional family are seeded by their index alone, so a
render whose passes were shared out between processes must give the image one process
gives, up to the rounding of the float64 sums (float32 output: equal to ~1e-6).  A worker
that dies, or an interpreter that cannot be started, costs speed, never passes or the
image.  The start-up threshold (a worker starts only if the render has MIN_REMAINING_SECONDS
left after its first pass) is set to 0 here, so the tiny scenes use workers too."""
import numpy as np
import pytest

import kaustika.core.render as core_render
from kaustika.core import processes
from kaustika.core.render import render
from kaustika.core.settings import RenderSettings, SettingsError

from builders import cornell_scene, mirror_sds_scene
from test_media import fog_cornell


@pytest.fixture
def start_workers_at_once(monkeypatch):
    monkeypatch.setattr(core_render, "MIN_REMAINING_SECONDS", 0.0)


def _render(scene, **values):
    return render(scene, RenderSettings.from_mapping({"seed": 4, **values}))


@pytest.mark.parametrize("algorithm,scene,extra", [
    ("pt", "cornell", {}),
    ("vcm", "sds", {}),
    ("bpt", "cornell", {}),
    ("pm", "sds", {"global_photons": 4000, "caustic_photons": 4000, "final_gather_rays": 4}),
    ("pppm", "sds", {"photons_per_pass": 4000}),
    ("pppm", "fog", {"photons_per_pass": 4000}),      # medium visible points, volume radius shared
])
def test_shared_passes_give_the_single_process_image(start_workers_at_once, algorithm, scene, extra):
    name = scene
    scene = {"cornell": lambda: cornell_scene(size=16), "sds": lambda: mirror_sds_scene(size=16),
             "fog": lambda: fog_cornell(1.0, size=12)}[name]()
    one, st1 = _render(scene, algorithm=algorithm, passes=6, processes=1, **extra)
    two, st2 = _render(scene, algorithm=algorithm, passes=6, processes=2, **extra)
    assert "processes" not in st1.counters
    assert st2.counters["processes"] == 2
    assert st2.counters["worker_passes"] >= 1, "the worker rendered no pass"
    assert st1.passes == st2.passes == 6
    assert not st2.warnings, st2.warnings
    assert np.all(np.isfinite(two))
    np.testing.assert_allclose(two, one, rtol=1e-5, atol=1e-6 * float(np.max(one)))
    # Every ray and photon is counted, wherever it was traced.
    if name == "fog":
        # Each worker's core.media.MediumTracer probes the camera's medium stack again
        # (stack_at: a ray per surface crossed, 4 here; pt's workers alike).
        assert 0 <= st2.counters["rays"] - st1.counters["rays"] <= 64
    else:
        assert st2.counters["rays"] == st1.counters["rays"]
    # pm culls the same caustic photons in every process (core.visibility).
    for name in st1.summed:
        assert st2.counters[name] == st1.counters[name], name


def test_sequential_progressive_photon_mapping_stays_in_one_process(start_workers_at_once):
    _, st = _render(cornell_scene(size=12), algorithm="sppm", passes=3, photons_per_pass=2000, processes=2)
    assert "processes" not in st.counters and st.passes == 3


def test_a_dying_worker_costs_no_pass(start_workers_at_once, monkeypatch):
    """The worker exits at once; the main process renders the passes it was given."""
    monkeypatch.setattr(processes, "BOOTSTRAP", "import sys; sys.exit(3)")
    scene = cornell_scene(size=16)
    one, _ = _render(scene, algorithm="pt", passes=5, processes=1)
    two, st = _render(scene, algorithm="pt", passes=5, processes=2)
    assert st.passes == 5
    assert any("render process 1 failed" in w for w in st.warnings), st.warnings
    np.testing.assert_allclose(two, one, rtol=1e-5, atol=1e-6 * float(np.max(one)))


def test_a_worker_error_is_reported_with_its_reason(start_workers_at_once, monkeypatch):
    monkeypatch.setattr(processes, "BOOTSTRAP", "raise RuntimeError('no numpy here')")
    _, st = _render(cornell_scene(size=12), algorithm="pt", passes=3, processes=2)
    assert st.passes == 3
    assert any("render process 1 failed" in w for w in st.warnings), st.warnings


def test_an_interpreter_that_cannot_start_is_reported(start_workers_at_once, monkeypatch, tmp_path):
    not_executable = tmp_path / "python3"
    not_executable.write_text("")
    monkeypatch.setattr(processes, "python_executable", lambda: str(not_executable))
    _, st = _render(cornell_scene(size=12), algorithm="pt", passes=3, processes=2)
    assert st.passes == 3
    assert any("could not be started" in w for w in st.warnings), st.warnings


def test_no_interpreter_renders_in_one_process(start_workers_at_once, monkeypatch):
    monkeypatch.setattr(processes, "python_executable", lambda: None)
    _, st = _render(cornell_scene(size=12), algorithm="pt", passes=3, processes=2)
    assert st.passes == 3
    assert any("rendered in one process" in w for w in st.warnings), st.warnings


def test_time_budget_with_workers_ends_and_counts_their_passes(start_workers_at_once):
    image, st = _render(cornell_scene(size=24), algorithm="vcm", passes=0, time_limit=2.0, processes=2)
    assert not st.cancelled
    assert st.counters["processes"] == 2
    assert st.passes >= 1
    assert np.all(np.isfinite(image)) and float(np.mean(image[..., :3])) > 0.0


def test_cancel_with_workers_returns_promptly_and_finite(start_workers_at_once):
    calls = {"n": 0}

    def stop():
        calls["n"] += 1
        return calls["n"] > 40

    image, st = render(cornell_scene(size=24), RenderSettings.from_mapping(
        {"algorithm": "pt", "passes": 1000, "samples_per_pass": 4, "processes": 2, "seed": 1}), should_stop=stop)
    assert st.cancelled
    assert 1 <= st.passes < 1000
    assert np.all(np.isfinite(image))


def test_processes_setting_is_checked():
    with pytest.raises(SettingsError, match="processes"):
        RenderSettings.from_mapping({"processes": -1})
    assert processes.process_count(0) == processes.cpu_count() >= 1
    assert processes.process_count(3) == 3


def test_workers_are_limited_by_the_memory_of_a_photon_pass(start_workers_at_once, monkeypatch):
    """Each process builds photon maps of its own: where memory holds only this process's
    pass, no worker starts, and the render says why."""
    from kaustika.core import budget
    settings = {"algorithm": "pm", "passes": 3, "global_photons": 4000, "caustic_photons": 0,
                "final_gather_rays": 4, "processes": 3}
    scene = cornell_scene(size=12)
    need = budget.photon_pass_bytes(RenderSettings.from_mapping(settings), scene.materials)[0]
    monkeypatch.setattr(budget, "available_memory", lambda: int(1.5 * need / budget.MEMORY_FRACTION))
    _, st = render(scene, RenderSettings.from_mapping(settings))
    assert st.passes == 3 and "processes" not in st.counters
    assert any("1 of 3 processes" in w for w in st.warnings), st.warnings
    # Room for two passes beside this process's: two workers.
    assert processes.affordable_workers(2, need, int(3.01 * need / budget.MEMORY_FRACTION)) == 2
    assert processes.affordable_workers(2, 0, 1) == 2           # no estimate: no limit
