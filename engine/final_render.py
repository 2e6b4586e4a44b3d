"""One final render (F12, ``blender -f``, a preview thumbnail), in the order it runs:
the settings, the sync (engine.export: depsgraph to core scene), the pass loop (core.render,
each pass written into the RenderResult), the layer's other passes, the stats and the
status line.  ``KaustikaRenderEngine.render`` makes a :class:`FinalRender` and runs it.

Nothing escapes :meth:`FinalRender.run`: every failure becomes the engine's
``report({'ERROR'})`` + ``error_set`` and the stats' ``error``.
"""
from __future__ import annotations

import time
import traceback

import bpy
import numpy as np

from ..core.settings import SettingsError
from . import export as export_mod
from . import preload
from .camera import render_size
from .properties import read_settings
from .status import TimeLeft, remember_auto_choice, stop_reason

# Phases every render reports in its stats (seconds; 0.0 when an algorithm has no such
# phase).  camera_passes is the whole time of the passes and CONTAINS the photon phases
# (photon_tracing, tree_build, gathering) of algorithms that run them inside a pass.
PHASES = ("export", "accel_build", "photon_tracing", "tree_build", "gathering", "camera_passes")
_PHASE_LABELS = {"export": "export", "accel_build": "accel", "photon_tracing": "photons",
                 "tree_build": "trees", "gathering": "gather", "camera_passes": "passes",
                 "data_passes": "data passes"}

# Preview thumbnails (materials, worlds, lights) are small and must appear within about a
# second: path tracing (no photon set-up), few passes and bounces, one process.
PREVIEW_SETTINGS = {"algorithm": "pt", "passes": 16, "time_limit": 0.0, "samples_per_pass": 1,
                    "max_depth": 4, "processes": 1}


class Stop(Exception):
    """The render ends here; its stats and messages are already set."""


def effects_summary(stats: dict) -> str:
    """What the scene analysis enabled and skipped, and the photon counts, for the status line."""
    fx = stats.get("effects") or {}
    on = ", ".join(fx.get("enabled", [])) or "-"
    off = ", ".join(fx.get("skipped", [])) or "-"
    c = stats.get("counters") or {}
    photons = [f"{name} {c.get(f'photons_emitted_{key}', 0):,} emitted / {c.get(f'photons_stored_{key}', 0):,} stored"
               for name, key in (("global", "global"), ("caustic", "caustic")) if f"photons_emitted_{key}" in c]
    if "photons_emitted" in c:
        photons.append(f"{c['photons_emitted']:,} emitted / {c.get('photons_stored', 0):,} stored")
    return f"enabled: {on} | skipped: {off}" + (f" | photons: {'; '.join(photons)}" if photons else "")


def phase_summary(phases: dict) -> str:
    """A short per-phase summary for the status line, e.g.
    'export 0.01 s, accel 0.02 s, photons 1.2 s, trees 0.4 s, gather 2.1 s, passes 3.8 s'
    (phases that took no time are left out; unknown phases follow the known ones)."""
    names = [p for p in PHASES if p in phases] + sorted(p for p in phases if p not in PHASES)
    parts = []
    for name in names:
        seconds = float(phases.get(name) or 0.0)
        if seconds <= 0.0:
            continue
        text = f"{seconds:.2f}" if seconds < 10 else f"{seconds:.1f}" if seconds < 100 else f"{seconds:.0f}"
        parts.append(f"{_PHASE_LABELS.get(name, name)} {text} s")
    return ", ".join(parts)


class FinalRender:
    """The render of ``depsgraph`` by ``engine`` (a KaustikaRenderEngine) into one
    RenderResult; ``stats`` is what it reports (RenderStats.as_dict plus "export", "error",
    "width", "height", ...), filled as it goes."""

    def __init__(self, engine, depsgraph):
        self.t_start = time.perf_counter()
        self.engine = engine
        self.depsgraph = depsgraph
        self.scene = depsgraph.scene
        self.preview = engine._rendering_preview()
        self.stats = {"error": None, "export": {}, "warnings": []}
        self.result = None

    def run(self) -> None:
        with preload.render_running():
            self._run()

    def _run(self) -> None:
        engine = self.engine
        width, height = render_size(self.scene.render)
        try:
            self.result = engine.begin_result(0, 0, width, height, layer=self.depsgraph.view_layer.name)
            self.stats.update(width=int(self.result.resolution_x), height=int(self.result.resolution_y))
            settings = self.settings()
            core_scene, info = self.sync()
            film, stats, lighting = self.pass_loop(core_scene, settings)
            images, passes_seconds = self.write_passes(core_scene, settings, film, lighting)
            self.finish(core_scene, settings, film, stats, info, images, passes_seconds)
        except Stop:
            pass
        except SettingsError as ex:   # refused before any work (e.g. a photon budget too big)
            self.stats["error"] = str(ex)
            self.stats["error_kind"] = "settings"
            try:
                engine._fail(str(ex), self.result)
            except Exception:
                pass
        except Exception as ex:  # never let an exception escape into Blender
            traceback.print_exc()
            msg = f"Kaustika: {type(ex).__name__}: {ex}"
            self.stats["error"] = msg
            try:
                engine._fail(msg, self.result)
            except Exception:
                pass
        finally:
            self.stats["seconds_total"] = round(time.perf_counter() - self.t_start, 6)
            self.stats["warnings"] = list(dict.fromkeys(
                list(self.stats.get("warnings", [])) + sorted(getattr(engine, "_reported", ()))))
            if self.result is not None:
                engine.end_result(self.result)

    # ------------------------------------------------------------------------ steps
    def settings(self):
        """The scene's settings (a thumbnail's are PREVIEW_SETTINGS; automatic processes
        follow Blender's Threads), after the film's memory check."""
        try:
            settings = read_settings(self.scene)
        except SettingsError as ex:
            self.engine._fail(str(ex), self.result)
            self.stats["error"] = str(ex)
            raise Stop from ex
        if self.preview:
            settings = settings.replace(**PREVIEW_SETTINGS)
        elif settings.processes == 0:
            # Automatic: as many as Blender's own Threads setting (Performance panel,
            # or ``blender -t N`` on a farm), which is the CPU count when automatic.
            settings = settings.replace(processes=max(1, int(self.scene.render.threads)))
        self.stats["settings"] = dict(settings.values)
        from ..core.budget import MemoryBudgetError, check_film_memory
        from ..core.light_passes import wanted
        try:      # a film that cannot fit is refused before the export (core.budget)
            check_film_memory(int(self.result.resolution_x), int(self.result.resolution_y),
                              light_passes=len(wanted(self.lighting_passes(settings))))
        except MemoryBudgetError as ex:
            self.engine._fail(str(ex))          # no black image: it would not fit either
            self.stats.update(error=str(ex), error_kind="settings")
            raise Stop from ex
        return settings

    def sync(self):
        """The core scene of the depsgraph (engine.export) and the export's info; a
        cancelled or failed export ends the render with a black image."""
        engine = self.engine
        engine.update_stats("", "Kaustika | exporting scene")
        info: dict = {}
        try:
            core_scene = export_mod.export(self.depsgraph, engine=engine, info=info)
        except export_mod.ExportCancelled as ex:
            self.stats["error"] = None
            self.stats["cancelled"] = True
            write_black(self.result)
            raise Stop from ex
        except export_mod.ExportError as ex:
            engine._fail(str(ex), self.result)
            self.stats["error"] = str(ex)
            raise Stop from ex
        self.stats["export"] = info
        if not self.preview:   # thumbnails stay quiet: the F12 render reports the same
            for w in core_scene.warnings:
                engine._warn_once(w)
        return core_scene, info

    def pass_loop(self, core_scene, settings):
        """core.render's passes, each one's whole estimate written into the Combined pass
        as it finishes; (film, RenderStats, the lighting passes asked for)."""
        from ..core import render as core_render  # imported late: needs the integrators
        engine, result = self.engine, self.result
        rw, rh = int(result.resolution_x), int(result.resolution_y)
        combined = combined_pass(result)
        time_left = TimeLeft()

        def on_pass(image, progress):
            write_image(combined, image, rw, rh)
            engine.update_result(result)
            engine.update_progress(float(progress.fraction))
            engine.update_stats("", f"Kaustika | {progress.message}{time_left.text(progress)}")

        lighting = self.lighting_passes(settings)
        film, stats = core_render.render_film(core_scene, settings, on_pass=on_pass, should_stop=engine.test_break,
                                              on_status=lambda msg: engine.update_stats("", f"Kaustika | {msg}"),
                                              light_passes=lighting)
        return film, stats, lighting

    def lighting_passes(self, settings) -> list[str]:
        """The lighting passes the view layer asks for (none for a thumbnail)."""
        from . import passes
        return [] if self.preview else passes.light_passes_wanted(self.depsgraph.view_layer, settings.caustics_pass)

    def write_passes(self, core_scene, settings, film, lighting):
        """The layer's passes (the data and lighting passes, denoising; a thumbnail only
        Combined) written into the result; (their images, the seconds they took)."""
        from . import passes        # the data, lighting passes and denoising (never for a thumbnail)
        engine, result = self.engine, self.result
        t_passes = time.perf_counter()
        images = {"Combined": film.image()} if self.preview else \
            passes.layer_images(self.depsgraph, core_scene, settings, film.image(), engine._warn_once,
                                engine.test_break, lighting=film.light_pass_images())
        passes_seconds = time.perf_counter() - t_passes
        rw, rh = int(result.resolution_x), int(result.resolution_y)
        for name, layer_image in images.items():
            rpass = result_pass(result, name)
            if rpass is not None:
                write_image(rpass, layer_image, rw, rh)
        return images, passes_seconds

    def finish(self, core_scene, settings, film, stats, info, images, passes_seconds) -> None:
        """The part file (a part render), the stats, the warnings and the status line."""
        engine, out = self.engine, self.stats
        if settings.part_count:
            out["part_file"] = write_part_file(engine, self.scene, film, core_scene, settings, stats)
        d = stats.as_dict()
        d["phases"]["export"] = round(float(info.get("seconds", 0.0)), 6)
        if len(images) > 1:       # data passes or denoising were computed
            d["phases"]["data_passes"] = round(passes_seconds, 6)
        for phase in PHASES:
            d["phases"].setdefault(phase, 0.0)
        out.update(d)
        out["export"] = info
        if not self.preview:
            for w in stats.warnings:
                engine._warn_once(w)
        engine.update_progress(1.0)
        state = "cancelled" if stats.cancelled else "done"
        algorithm = f"auto: {stats.algorithm}" if d.get("auto") else stats.algorithm
        out["stop_reason"] = stop_reason({**d, "settings": out.get("settings")})
        status = (f"Kaustika | {state}: {stats.passes} passes ({out['stop_reason']}) | {algorithm} | "
                  f"{effects_summary(d)} | {phase_summary(d['phases'])}")
        if d.get("auto") and not self.preview:
            remember_auto_choice(self.scene.name, d["auto"])
            engine._warn_once(f"auto chose '{d['auto']['algorithm']}': {d['auto']['reason']}", level="INFO")
        out["status"] = status
        engine.update_stats("", status)


# ---------------------------------------------------------------------------- the result

def write_part_file(engine, scene, film, core_scene, settings, stats) -> str:
    """The part file beside the output image (core.parts.part_file_for): the frame's path
    (``#`` replaced by the frame) when rendering frames (``blender -f N``), the output path
    itself for a still (F12, ``render.render(write_still=True)``)."""
    from ..core.parts import part_file_for, write_part
    render = scene.render
    if engine.is_animation:
        image_path = render.frame_path(frame=scene.frame_current)
    else:
        image_path = render.filepath
        if render.use_file_extension:
            image_path = bpy.path.ensure_ext(image_path, render.file_extension)
    return write_part(part_file_for(bpy.path.abspath(image_path)), film, core_scene, settings, stats,
                      {"frame": int(scene.frame_current)})


def combined_pass(result):
    return result_pass(result, "Combined")


def result_pass(result, name: str):
    """The pass ``name`` of the result's layer (None if the result has no such pass)."""
    layer = result.layers[0]
    rp = layer.passes.find_by_name(name, "") if hasattr(layer.passes, "find_by_name") else None
    if rp is None:
        rp = layer.passes.get(name)
    return rp


def write_image(rpass, image: np.ndarray, rw: int, rh: int) -> None:
    """Write a core image (h, w, 4; row 0 on top) into a pass of rw x rh pixels."""
    channels = int(rpass.channels)
    img = np.asarray(image, np.float32)
    if img.shape[0] != rh or img.shape[1] != rw:  # defensive: never write a wrong size
        fixed = np.zeros((rh, rw, img.shape[2]), np.float32)
        h, w = min(rh, img.shape[0]), min(rw, img.shape[1])
        fixed[:h, :w] = img[:h, :w]
        img = fixed
    if img.shape[2] != channels:
        out = np.ones((rh, rw, channels), np.float32)
        c = min(channels, img.shape[2])
        out[..., :c] = img[..., :c]
        img = out
    flat = np.ascontiguousarray(img[::-1]).reshape(-1)
    rpass.rect.foreach_set(flat)


def write_black(result) -> None:
    try:
        rp = combined_pass(result)
        rw, rh = int(result.resolution_x), int(result.resolution_y)
        black = np.zeros((rh, rw, int(rp.channels)), np.float32)
        if rp.channels == 4:
            black[..., 3] = 1.0
        rp.rect.foreach_set(black.reshape(-1))
    except Exception:
        pass
