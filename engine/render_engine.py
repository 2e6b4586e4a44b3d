"""The Kaustika ``bpy.types.RenderEngine``.

render(depsgraph) runs an ``engine.final_render.FinalRender``: export the evaluated scene,
run ``core.render.render`` pass by pass and write the whole current estimate into ONE
RenderResult after every pass (one flat float32 ``foreach_set``, rows flipped: Blender's
row 0 is the bottom, the core's the top).  Nothing escapes ``render``: every failure
becomes ``report({'ERROR'})`` + ``error_set``.
Material / world preview thumbnails (``is_preview``) render with PREVIEW_SETTINGS.

view_update / view_draw (Viewport Shading: Rendered) hand the depsgraph and the 3D view to
an ``engine.viewport.ViewportSession``, which renders in a background thread; view_draw
only draws the latest frame (``engine/viewport_draw.py``).  A main-thread timer asks for a
redraw when a new frame is ready (tag_redraw is not safe from another thread).
A part render (settings part_count / part_index, core.parts) also writes its film's sums to
a part file next to the frame's output path, for ``kaustika merge``.
"""
from __future__ import annotations

import traceback

import bpy

# PREVIEW_SETTINGS and the status line's summaries are named here by their callers too.
from .final_render import PREVIEW_SETTINGS, FinalRender, effects_summary, phase_summary, write_black  # noqa: F401
from . import preload
from .properties import ENGINE_ID
from .status import forget_auto_choices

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
            write_black(result)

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
        """Settings, sync, pass loop, the layer's passes and the status line
        (engine.final_render.FinalRender); nothing escapes into Blender."""
        global last_stats
        job = FinalRender(self, depsgraph)
        if not job.preview:   # a thumbnail must not replace the stats of the user's last render
            last_stats = job.stats
        job.run()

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
    if any(scene.render.engine == ENGINE_ID for scene in bpy.data.scenes):
        preload.start()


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
    preload.wait()            # no thread of the add-on outlives it
    for p in _panels_added:
        p.COMPAT_ENGINES.discard(ENGINE_ID)
    _panels_added.clear()
    bpy.utils.unregister_class(KaustikaRenderEngine)
