"""Presets, algorithm-dependent panels, preview thumbnails, the status line's time left and
the viewport engine's lifecycle hooks, with the real bpy module.

Background Blender renders no thumbnails and RNA's ``is_preview`` cannot be overridden,
so the preview test renders through Blender's pipeline (bpy.ops.render.render) with an
engine subclass whose ``_rendering_preview`` seam answers True: the code path of a
thumbnail, not Blender's thumbnail job itself.
"""
from __future__ import annotations

import os
import sys
import types

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "core"))


@pytest.fixture
def bpy(bpy_session):
    bpy = bpy_session
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.context.scene.render.engine = "KAUSTIKA"
    return bpy


# --------------------------------------------------------------------------- presets

PRESET_EXPECTED = {
    "Preview": {"algorithm": "pt", "passes": 16, "max_depth": 6, "viewport_passes": 8},
    "Production": {"algorithm": "auto", "passes": 1024, "max_depth": 12, "global_photons": 1_000_000,
                   "caustic_photons": 1_000_000, "photons_per_pass": 1_000_000, "viewport_passes": 64},
    "Caustics": {"algorithm": "vcm", "passes": 1024, "max_depth": 16, "viewport_passes": 64},
}


@pytest.mark.parametrize("name", sorted(PRESET_EXPECTED))
def test_bundled_preset_sets_its_values_and_resets_the_rest(bpy, name):
    """Applied through Blender's script.execute_preset from the presets popover's menu id:
    the preset's values are set, every other preset setting is back at its default (an
    earlier change does not leak through), and the machine settings are left alone."""
    from kaustika.core.settings import SETTINGS
    from kaustika.ui.presets import BUNDLED_PRESETS, preset_dirs
    k = bpy.context.scene.kaustika
    k.light_paths, k.alpha, k.time_limit, k.seed, k.processes = 777, 0.3, 5.0, 42, 3
    path = os.path.join(BUNDLED_PRESETS, f"{name}.py")
    assert preset_dirs()[0] == BUNDLED_PRESETS and os.path.isfile(path)
    assert bpy.ops.script.execute_preset(filepath=path, menu_idname="RENDER_PT_kaustika_presets") == {"FINISHED"}
    expected = PRESET_EXPECTED[name]
    for s in SETTINGS:
        value = getattr(k, s.name)
        if s.name in expected:
            assert value == expected[s.name], s.name
        elif s.name == "seed":
            assert value == 42
        elif s.name == "processes":
            assert value == 3
        else:
            assert value == pytest.approx(s.default) if s.kind is float else value == s.default, s.name
    assert bpy.types.RENDER_PT_kaustika_presets.bl_label == name


def test_add_preset_writes_a_preset_that_restores_the_settings(bpy, tmp_path, monkeypatch):
    """The "+" of the popover (AddPresetBase) saves every preset setting to the user's preset
    folder (here a temporary one), and applying that file restores them."""
    from kaustika.ui import presets
    monkeypatch.setattr(bpy.utils, "user_resource", lambda kind, path="", create=False: str(
        tmp_path / path) if not create else (os.makedirs(tmp_path / path, exist_ok=True) or str(tmp_path / path)))
    k = bpy.context.scene.kaustika
    k.algorithm, k.passes, k.vcm_alpha = "bpm", 99, 0.5
    assert bpy.ops.kaustika.preset_add(name="Mine") == {"FINISHED"}
    written = tmp_path / "presets" / presets.PRESET_SUBDIR / "Mine.py"
    assert written.is_file()
    text = written.read_text()
    assert "kaustika.seed" not in text and "kaustika.processes" not in text
    k.algorithm, k.passes, k.vcm_alpha = "pt", 1, 0.9
    bpy.ops.script.execute_preset(filepath=str(written), menu_idname="RENDER_PT_kaustika_presets")
    assert (k.algorithm, k.passes, k.vcm_alpha) == ("bpm", 99, pytest.approx(0.5))


# --------------------------------------------------------------------------- panels

ALGORITHMS = ("pt", "pm", "sppm", "ppm", "pppm", "bpt", "vcm", "bpm", "lt")
# Read but without effect: the bidirectional integrator reads its merging radius settings
# whether or not it merges; bpt and lt never merge.
READ_WITHOUT_EFFECT = {"bpt": {"radius_factor", "vcm_alpha"}, "lt": {"radius_factor", "vcm_alpha"}}


@pytest.fixture(scope="module")
def settings_read(bpy_session):
    """algorithm -> the settings a render reads (RenderSettings attribute reads recorded),
    over a scene without and one with specular surfaces (caustic settings are read only
    where there are caustics), and what the scene analysis alone reads."""
    import builders
    from kaustika.core import settings as core_settings
    from kaustika.core.analysis import analyse
    from kaustika.core.integrators.common import RenderContext
    from kaustika.core.render import RenderStats, render
    reads: set = set()
    original = core_settings.RenderSettings.__getattr__

    def recording(self, name):
        reads.add(name)
        return original(self, name)

    core_settings.RenderSettings.__getattr__ = recording
    try:
        small = dict(passes=2, global_photons=500, caustic_photons=500, photons_per_pass=500,
                     final_gather_rays=2, processes=1)
        out = {}
        for algorithm in ALGORITHMS:
            reads.clear()
            for scene in (builders.cornell_scene(size=6), builders.mirror_sds_scene(size=6)):
                render(scene, core_settings.RenderSettings.from_mapping(dict(small, algorithm=algorithm)))
            out[algorithm] = set(reads)
        reads.clear()
        scene = builders.mirror_sds_scene(size=6)
        analyse(RenderContext(scene, RenderStats()), core_settings.RenderSettings.from_mapping(small))
        out["analysis"] = set(reads)
    finally:
        core_settings.RenderSettings.__getattr__ = original
    return out


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_panels_show_exactly_the_settings_the_algorithm_reads(bpy, settings_read, algorithm):
    from kaustika.ui.panels import ALGORITHM_DEPENDENT, visible_settings
    from kaustika.core.settings import SETTINGS
    shown = set(visible_settings([s.name for s in SETTINGS], (algorithm,))) & ALGORITHM_DEPENDENT
    read = (settings_read[algorithm] & ALGORITHM_DEPENDENT) - READ_WITHOUT_EFFECT.get(algorithm, set())
    assert read - settings_read["analysis"] <= shown, "read but hidden"
    assert shown <= read, "shown but never read"


def test_subpanels_hide_without_settings_and_auto_shows_its_choice(bpy):
    from kaustika.engine.status import remember_auto_choice
    from kaustika.ui.panels import shown_algorithms
    scene = bpy.context.scene
    context = types.SimpleNamespace(engine="KAUSTIKA", scene=scene)
    photons, progressive, bidirectional = (getattr(bpy.types, f"RENDER_PT_kaustika_{g}")
                                           for g in ("photons", "progressive", "bidirectional"))
    scene.kaustika.algorithm = "pt"
    assert not any(p.poll(context) for p in (photons, progressive, bidirectional))
    assert bpy.types.RENDER_PT_kaustika_viewport.poll(context)
    scene.kaustika.algorithm = "vcm"
    assert bidirectional.poll(context) and not photons.poll(context)
    scene.kaustika.algorithm = "auto"
    assert shown_algorithms(scene) == (("pt", "pm", "sppm"), None)   # nothing rendered yet
    assert photons.poll(context) and progressive.poll(context) and not bidirectional.poll(context)
    remember_auto_choice(scene.name, {"algorithm": "pm", "reason": "caustics exist"})
    assert shown_algorithms(scene)[0] == ("pm",)
    assert photons.poll(context) and not progressive.poll(context)
    assert not photons.poll(types.SimpleNamespace(engine="CYCLES", scene=scene))


def test_a_loaded_file_forgets_what_auto_chose_before(bpy):
    """Scenes of different files share names ("Scene"): what auto chose for the last file's
    does not show for a new one."""
    from kaustika.engine.status import auto_choice, remember_auto_choice
    remember_auto_choice(bpy.context.scene.name, {"algorithm": "pm", "reason": "caustics exist"})
    bpy.ops.wm.read_homefile(use_empty=True)
    assert auto_choice(bpy.context.scene.name) is None


def test_f12_render_remembers_what_auto_chose(bpy, scenes, tmp_path):
    from kaustika.engine import batch
    from kaustika.engine.status import auto_choice
    stats = batch.render_file(os.path.join(scenes, "cornell.blend"), str(tmp_path / "auto.exr"), seed=0, passes=1,
                              time_limit=0.0, algorithm="auto", sets=[("global_photons", 2000),
                                                                      ("caustic_photons", 2000)],
                              resolution="8x8")
    choice = auto_choice(bpy.context.scene.name)
    assert choice == stats["auto"] and choice["algorithm"] in ("pt", "pm", "sppm")
    assert f"auto: {choice['algorithm']}" in stats["status"]


# --------------------------------------------------------------------------- previews

def test_preview_thumbnail_renders_small_and_quick(bpy, monkeypatch):
    """A material-preview-like scene (a sphere over a floor, an area lamp, a world) rendered
    through the preview path: an image with light in it, path tracing with the preview's
    passes whatever the scene's settings say, and the user's last stats untouched."""
    from kaustika.engine import render_engine
    for name, op in (("Ball", lambda: bpy.ops.mesh.primitive_uv_sphere_add(radius=1, location=(0, 0, 1))),
                     ("Floor", lambda: bpy.ops.mesh.primitive_plane_add(size=10))):
        op()
    lamp = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", "AREA"))
    lamp.data.energy, lamp.location = 300.0, (2, -2, 4)
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location, cam.rotation_euler = (0, -6, 2.5), (1.2, 0, 0)
    scene = bpy.context.scene
    for ob in (lamp, cam):
        scene.collection.objects.link(ob)
    scene.camera = cam
    scene.render.resolution_x = scene.render.resolution_y = 32
    scene.render.resolution_percentage = 100
    scene.kaustika.algorithm, scene.kaustika.passes = "vcm", 100000   # ignored by a preview
    # (A registered engine subclass answering True crashes a later render of bpy 5.0.1 once
    # unregistered, so the seam is patched on the engine class for this test only.)
    monkeypatch.setattr(render_engine.KaustikaRenderEngine, "_rendering_preview", lambda self: True)
    from kaustika.core import render as core_render
    used = []
    render_film = core_render.render_film

    def spy(scene, settings, *args, **kwargs):
        used.append(settings)
        return render_film(scene, settings, *args, **kwargs)

    monkeypatch.setattr(core_render, "render_film", spy)
    before = render_engine.last_stats
    path = os.path.join(bpy.app.tempdir, "preview.exr")
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.filepath = path
    bpy.ops.render.render(write_still=True)
    assert render_engine.last_stats is before
    from kaustika.engine.batch import read_image
    image = read_image(path)
    assert image.shape[:2] == (32, 32) and np.isfinite(image).all() and image[..., :3].mean() > 0.01
    (settings,) = used
    assert {k: settings.values[k] for k in render_engine.PREVIEW_SETTINGS} == render_engine.PREVIEW_SETTINGS


# --------------------------------------------------------------------------- status

def test_time_left_from_the_pass_rate_after_the_first_pass_and_the_time_limit():
    from kaustika.core.render import Progress
    from kaustika.engine.status import TimeLeft, format_seconds
    left = TimeLeft()
    assert left.seconds(Progress(1, 10, 5.0, 0.0, 0.1, "")) == pytest.approx(45.0)  # 1st pass: 5 s
    # the first pass held the set-up: the rate is measured from its end on (1 s per pass)
    assert left.seconds(Progress(3, 10, 7.0, 0.0, 0.3, "")) == pytest.approx(7.0)
    assert TimeLeft().seconds(Progress(0, 10, 1.0, 0.0, 0.0, "")) is None
    limited = TimeLeft()
    assert limited.seconds(Progress(1, 0, 2.0, 30.0, 0.07, "")) == pytest.approx(28.0)
    both = TimeLeft()
    both.seconds(Progress(1, 100, 1.0, 10.0, 0.1, ""))
    assert both.seconds(Progress(2, 100, 2.0, 10.0, 0.2, "")) == pytest.approx(8.0)  # the limit first
    assert limited.text(Progress(2, 0, 3.0, 30.0, 0.1, "")) == " | 27 s left"
    assert format_seconds(125) == "2 min 05 s" and format_seconds(3 * 3600 + 120) == "3 h 02 min"


@pytest.mark.parametrize("rules,expected", [
    (dict(passes=2, time_limit=0.0), "(pass count 2 reached)"),
    (dict(passes=0, time_limit=0.3), "(time limit 0.3 s reached)"),
    (dict(passes=64, time_limit=0.0, sets=[("noise_target", 100.0)]), "(noise target 100 reached, relMSE "),
])
def test_final_status_line_says_why_the_render_stopped(bpy, scenes, tmp_path, rules, expected):
    """F12's last status line (and the --stats) name the rule that ended the render."""
    from kaustika.engine import batch
    stats = batch.render_file(os.path.join(scenes, "cornell.blend"), str(tmp_path / "s.exr"), seed=0,
                              algorithm="pt", resolution="8x8", **rules)
    assert expected in stats["status"], stats["status"]
    assert stats["stop_reason"] in stats["status"]
    assert stats["stopped_by"] == {"p": "passes", "t": "time", "n": "noise_target"}[expected[1]]
    if expected.startswith("(noise"):
        assert stats["passes"] == 8          # MIN_NOISE_PASSES: the earliest the target may stop it


def test_stop_reason_names_a_cancelled_render():
    from kaustika.engine.status import stop_reason
    assert stop_reason({"stopped_by": "cancelled", "passes": 3}) == "cancelled by the user"


# --------------------------------------------------------------------------- engine lifecycle

class FreedEngine:
    """Stands in for a RenderEngine that Blender has freed (RNA raises ReferenceError)."""
    redraws = 0
    freed = False

    def tag_redraw(self):
        if self.freed:
            raise ReferenceError("StructRNA of type KaustikaRenderEngine has been removed")
        self.redraws += 1

    @property
    def is_preview(self):
        if self.freed:
            raise ReferenceError("StructRNA of type KaustikaRenderEngine has been removed")
        return False


def test_redraw_timer_redraws_new_frames_and_stops_the_session_once_the_engine_is_freed(bpy, monkeypatch):
    from kaustika.engine import render_engine
    from kaustika.engine.viewport import ViewportSession
    timers = []
    monkeypatch.setattr(bpy.app.timers, "register", lambda fn, first_interval=0: timers.append(fn))
    session, engine = ViewportSession(render=lambda *a, **k: None), FreedEngine()
    render_engine._watch_viewport(engine, session)
    (poll,) = timers
    assert poll() == render_engine.VIEWPORT_POLL and engine.redraws == 0   # no frame yet
    session.renderer._publish(session.renderer.generation, np.zeros((2, 2, 4), np.float32), "x")
    assert poll() == render_engine.VIEWPORT_POLL and engine.redraws == 1
    assert poll() == render_engine.VIEWPORT_POLL and engine.redraws == 1   # same frame: no redraw
    engine.freed = True
    assert poll() is None and session.closed


def test_engine_del_frees_its_viewport_session(bpy):
    from kaustika.engine import render_engine
    from kaustika.engine.viewport import ViewportSession
    holder = types.SimpleNamespace(_viewport=ViewportSession())
    render_engine.KaustikaRenderEngine.__del__(holder)
    assert holder._viewport.closed
    render_engine.KaustikaRenderEngine.__del__(types.SimpleNamespace())   # an F12 engine: nothing
