"""The Kaustika ``bpy.types.RenderEngine``.

render(depsgraph): export the evaluated scene, run ``core.render.render`` pass by pass and
write the whole current estimate into ONE RenderResult after every pass (one flat float32
``foreach_set``, rows flipped: Blender's row 0 is the bottom, the core's the top).
Nothing escapes ``render``: every failure becomes ``report({'ERROR'})`` + ``error_set``.
Material / world preview thumbnails (``is_preview``) render with PREVIEW_SETTINGS.

view_update / view_draw (Viewport Shading: Rendered) hand the depsgraph and the 3D view to
an ``engine.viewport.ViewportSession``, which renders in a background thread; view_draw
only draws the latest frame (``engine/viewport_draw.py``).  A main-thread timer asks for a
redraw when a new frame is ready (tag_redraw is not safe from another thread).
A part render (settings part_count / part_index, core.parts) also writes its film's sums to
a part file next to the frame's output path, for ``kaustika merge``.
"""
from __future__ import annotations

import time
import traceback

import bpy
import numpy as np

from ..core.settings import SettingsError
from . import export as export_mod
from .camera import render_size
from .properties import read_settings
from .status import TimeLeft, forget_auto_choices, remember_auto_choice, stop_reason

ENGINE_ID = "KAUSTIKA"

# Phases every render reports in its stats (seconds; 0.0 when an algorithm has no such
# phase).  camera_passes is the whole time of the passes and CONTAINS the photon phases
# (photon_tracing, tree_build, gathering) of algorithms that run them inside a pass.
PHASES = ("export", "accel_build", "photon_tracing", "tree_build", "gathering", "camera_passes")
_PHASE_LABELS = {"export": "export", "accel_build": "accel", "photon_tracing": "photons",
                 "tree_build": "trees", "gathering": "gather", "camera_passes": "passes",
                 "data_passes": "data passes"}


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


# Preview thumbnails (materials, worlds, lights) are small and must appear within about a
# second: path tracing (no photon set-up), few passes and bounces, one process.
PREVIEW_SETTINGS = {"algorithm": "pt", "passes": 16, "time_limit": 0.0, "samples_per_pass": 1,
                    "max_depth": 4, "processes": 1}
# How often the viewport's timer looks for a new frame (seconds).
VIEWPORT_POLL = 0.1


# The stats of the last render in this process (dict; see RenderStats.as_dict plus
# "export", "error", "width", "height"), read by the command line's --stats.
last_stats: dict | None = None


class KaustikaRenderEngine(bpy.types.RenderEngine):
    bl_idname = ENGINE_ID
    bl_label = "Kaustika"
    bl_use_preview = True
    bl_use_shading_nodes_custom = False
    bl_use_postprocess = True
    bl_use_eevee_viewport = True

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._reported: set = set()

    # ----------------------------------------------------------------- helpers
    def _warn_once(self, message: str, level: str = "WARNING") -> None:
        reported = getattr(self, "_reported", None)
        if reported is None:
            reported = self._reported = set()
        if message not in reported:
            reported.add(message)
            self.report({level}, message)

    def _fail(self, message: str, result=None) -> None:
        self.report({"ERROR"}, message)
        self.error_set(message)
        if result is not None:
            _write_black(result)

    # ----------------------------------------------------------------- farm
    # Called from the command line's --python-expr once the class is found registered
    # (engine/farm.py): a farm's Blender reaches the add-on through the engine it renders.
    @staticmethod
    def farm_setup():
        from . import farm
        farm.setup()

    @staticmethod
    def farm_merge():
        from . import farm
        farm.merge()

    def _rendering_preview(self) -> bool:
        """A material / world / light thumbnail (a seam for tests: background Blender
        renders no thumbnails, and RNA's is_preview cannot be overridden)."""
        return bool(self.is_preview)

    # ----------------------------------------------------------------- render
    def render(self, depsgraph):
        global last_stats
        t_start = time.perf_counter()
        stats_out = {"error": None, "export": {}, "warnings": []}
        preview = self._rendering_preview()
        if not preview:   # a thumbnail must not replace the stats of the user's last render
            last_stats = stats_out
        scene = depsgraph.scene
        layer_name = depsgraph.view_layer.name
        render = scene.render
        width, height = render_size(render)
        result = None
        try:
            result = self.begin_result(0, 0, width, height, layer=layer_name)
            stats_out.update(width=int(result.resolution_x), height=int(result.resolution_y))
            try:
                settings = read_settings(scene)
            except SettingsError as ex:
                self._fail(str(ex), result)
                stats_out["error"] = str(ex)
                return
            if preview:
                settings = settings.replace(**PREVIEW_SETTINGS)
            elif settings.processes == 0:
                # Automatic: as many as Blender's own Threads setting (Performance panel,
                # or ``blender -t N`` on a farm), which is the CPU count when automatic.
                settings = settings.replace(processes=max(1, int(render.threads)))
            stats_out["settings"] = dict(settings.values)
            from ..core.budget import MemoryBudgetError, check_film_memory
            try:      # a film that cannot fit is refused before the export (core.budget)
                check_film_memory(int(result.resolution_x), int(result.resolution_y))
            except MemoryBudgetError as ex:
                self._fail(str(ex))          # no black image: it would not fit either
                stats_out.update(error=str(ex), error_kind="settings")
                return

            self.update_stats("", "Kaustika | exporting scene")
            info: dict = {}
            try:
                core_scene = export_mod.export(depsgraph, engine=self, info=info)
            except export_mod.ExportCancelled:
                stats_out["error"] = None
                stats_out["cancelled"] = True
                _write_black(result)
                return
            except export_mod.ExportError as ex:
                self._fail(str(ex), result)
                stats_out["error"] = str(ex)
                return
            stats_out["export"] = info
            x0, y0, x1, y1 = core_scene.camera.render_region
            rw, rh = int(result.resolution_x), int(result.resolution_y)
            if not preview:   # thumbnails stay quiet: the F12 render reports the same
                for w in core_scene.warnings:
                    self._warn_once(w)

            from ..core import render as core_render  # imported late: needs the integrators

            combined = _combined_pass(result)
            time_left = TimeLeft()

            def on_pass(image, progress):
                _write_image(combined, image, rw, rh)
                self.update_result(result)
                self.update_progress(float(progress.fraction))
                self.update_stats("", f"Kaustika | {progress.message}{time_left.text(progress)}")

            from . import passes        # the data, lighting passes and denoising (never for a thumbnail)
            lighting = () if preview else passes.light_passes_wanted(depsgraph.view_layer, settings.caustics_pass)
            film, stats = core_render.render_film(core_scene, settings, on_pass=on_pass,
                                                  should_stop=self.test_break,
                                                  on_status=lambda msg: self.update_stats("", f"Kaustika | {msg}"),
                                                  light_passes=lighting)
            t_passes = time.perf_counter()
            images = {"Combined": film.image()} if preview else \
                passes.layer_images(depsgraph, core_scene, settings, film.image(), self._warn_once, self.test_break,
                                    lighting=film.light_pass_images())
            passes_seconds = time.perf_counter() - t_passes
            for name, layer_image in images.items():
                rpass = _result_pass(result, name)
                if rpass is not None:
                    _write_image(rpass, layer_image, rw, rh)
            if settings.part_count:
                stats_out["part_file"] = _write_part_file(self, scene, film, core_scene, settings, stats)
            d = stats.as_dict()
            d["phases"]["export"] = round(float(info.get("seconds", 0.0)), 6)
            if len(images) > 1:       # data passes or denoising were computed
                d["phases"]["data_passes"] = round(passes_seconds, 6)
            for phase in PHASES:
                d["phases"].setdefault(phase, 0.0)
            stats_out.update(d)
            stats_out["export"] = info
            if not preview:
                for w in stats.warnings:
                    self._warn_once(w)
            self.update_progress(1.0)
            state = "cancelled" if stats.cancelled else "done"
            algorithm = f"auto: {stats.algorithm}" if d.get("auto") else stats.algorithm
            stats_out["stop_reason"] = stop_reason({**d, "settings": stats_out.get("settings")})
            status = (f"Kaustika | {state}: {stats.passes} passes ({stats_out['stop_reason']}) | {algorithm} | "
                      f"{effects_summary(d)} | {phase_summary(d['phases'])}")
            if d.get("auto") and not preview:
                remember_auto_choice(scene.name, d["auto"])
                self._warn_once(f"auto chose '{d['auto']['algorithm']}': {d['auto']['reason']}", level="INFO")
            stats_out["status"] = status
            self.update_stats("", status)
        except SettingsError as ex:   # refused before any work (e.g. a photon budget too big)
            stats_out["error"] = str(ex)
            stats_out["error_kind"] = "settings"
            try:
                self._fail(str(ex), result)
            except Exception:
                pass
        except Exception as ex:  # never let an exception escape into Blender
            traceback.print_exc()
            msg = f"Kaustika: {type(ex).__name__}: {ex}"
            stats_out["error"] = msg
            try:
                self._fail(msg, result)
            except Exception:
                pass
        finally:
            stats_out["seconds_total"] = round(time.perf_counter() - t_start, 6)
            stats_out["warnings"] = list(dict.fromkeys(
                list(stats_out.get("warnings", [])) + sorted(getattr(self, "_reported", ()))))
            if result is not None:
                self.end_result(result)


    def update_render_passes(self, scene=None, renderlayer=None):
        from .passes import register_passes
        try:
            register_passes(self, scene, renderlayer)
        except Exception:   # never into Blender's pass listing
            traceback.print_exc()

    # ----------------------------------------------------------------- viewport
    def view_update(self, context, depsgraph):
        from .viewport import ViewState
        try:
            self._viewport_session().update(depsgraph, ViewState.from_context(context))
        except Exception:   # never into Blender's redraw loop
            traceback.print_exc()

    def view_draw(self, context, depsgraph):
        from .viewport import ViewState
        from .viewport_draw import draw_frame
        try:
            session = self._viewport_session()
            session.update_view(ViewState.from_context(context))
            frame = session.frame()
            if frame is None:
                return
            self.update_stats("", frame.message)
            draw_frame(self, context, depsgraph.scene, frame, self._viewport_texture)
        except Exception:
            traceback.print_exc()

    def _viewport_session(self):
        # Created on first use, never in __init__ (which Blender 5.0 may run twice on one
        # instance: a second run must not orphan a running session).
        session = getattr(self, "_viewport", None)
        if session is None:
            from .viewport import ViewportSession
            from .viewport_draw import FrameTexture
            session = self._viewport = ViewportSession()
            self._viewport_texture = FrameTexture()
            _watch_viewport(self, session)
        return session

    def __del__(self):
        # Blender frees the engine when the view leaves Rendered shading, the file changes
        # or Blender quits: the render thread goes with it.  No RNA access (it may be gone).
        try:
            session = self.__dict__.get("_viewport")
        except (AttributeError, ReferenceError):
            return
        if session is not None:
            session.free()


def _watch_viewport(engine, session) -> None:
    """A main-thread timer: tag_redraw when the session has a newer frame; stop the session
    once Blender has freed the engine (its methods then raise ReferenceError), so the thread
    ends even if __del__ is late.  The timer holds the engine, not the render thread."""
    drawn = {"version": -1}

    def poll():
        if session.closed:
            return None
        frame = session.frame()
        try:
            if frame is not None and frame.version != drawn["version"]:
                drawn["version"] = frame.version
                engine.tag_redraw()
            else:
                engine.is_preview   # any RNA access shows whether the engine still exists
        except ReferenceError:
            session.free()
            return None
        return VIEWPORT_POLL

    bpy.app.timers.register(poll, first_interval=VIEWPORT_POLL)


def _write_part_file(engine, scene, film, core_scene, settings, stats) -> str:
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


def _combined_pass(result):
    return _result_pass(result, "Combined")


def _result_pass(result, name: str):
    """The pass ``name`` of the result's layer (None if the result has no such pass)."""
    layer = result.layers[0]
    rp = layer.passes.find_by_name(name, "") if hasattr(layer.passes, "find_by_name") else None
    if rp is None:
        rp = layer.passes.get(name)
    return rp


def _write_image(rpass, image: np.ndarray, rw: int, rh: int) -> None:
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


def _write_black(result) -> None:
    try:
        rp = _combined_pass(result)
        rw, rh = int(result.resolution_x), int(result.resolution_y)
        black = np.zeros((rh, rw, int(rp.channels)), np.float32)
        if rp.channels == 4:
            black[..., 3] = 1.0
        rp.rect.foreach_set(black.reshape(-1))
    except Exception:
        pass


# --------------------------------------------------------------------------- panels

# Blender panels (besides those listing BLENDER_RENDER) whose content applies to Kaustika:
# EEVEE's material / world surface and light panels show the node inputs we read.
EXTRA_PANELS = (
    "EEVEE_MATERIAL_PT_context_material",
    "EEVEE_MATERIAL_PT_surface",
    "EEVEE_WORLD_PT_surface",
    "EEVEE_WORLD_PT_mist",            # the Mist pass's start / depth / falloff
    "DATA_PT_EEVEE_light",
    "NODE_DATA_PT_EEVEE_light",
)
# BLENDER_RENDER panels that do not apply (own light panel above, no preview, no passes).
EXCLUDE_PANELS = {
    "DATA_PT_light",
    "NODE_DATA_PT_light",
    "DATA_PT_preview",
    "MATERIAL_PT_preview",
    "VIEWLAYER_PT_filter",
    "VIEWLAYER_PT_layer_passes",
}

_panels_added: list = []


def _all_panels():
    seen = set()
    stack = list(bpy.types.Panel.__subclasses__())
    while stack:
        p = stack.pop()
        if p in seen:
            continue
        seen.add(p)
        stack.extend(p.__subclasses__())
        yield p


def compat_panels():
    out = []
    for p in _all_panels():
        ce = getattr(p, "COMPAT_ENGINES", None)
        if ce is None or not isinstance(ce, set):
            continue
        if (("BLENDER_RENDER" in ce and p.__name__ not in EXCLUDE_PANELS)
                or p.__name__ in EXTRA_PANELS):
            out.append(p)
    return out


@bpy.app.handlers.persistent          # Blender drops handlers without it at every file load
def _file_loaded(*_args):
    forget_auto_choices()


def register():
    bpy.utils.register_class(KaustikaRenderEngine)
    if _file_loaded not in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.append(_file_loaded)
    _panels_added.clear()
    for p in compat_panels():
        if ENGINE_ID not in p.COMPAT_ENGINES:
            p.COMPAT_ENGINES.add(ENGINE_ID)
            _panels_added.append(p)


def unregister():
    if _file_loaded in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(_file_loaded)
    for p in _panels_added:
        p.COMPAT_ENGINES.discard(ENGINE_ID)
    _panels_added.clear()
    bpy.utils.unregister_class(KaustikaRenderEngine)
