"""The rendered viewport (Viewport Shading: Rendered), everything beneath Blender's drawing.

``KaustikaRenderEngine.view_update`` / ``view_draw`` hand the depsgraph and the 3D view
to a :class:`ViewportSession`; ``engine/viewport_draw.py`` only uploads the
:class:`Frame` it gets back into a GPU texture.  The session

* exports the scene on the main thread (bpy is not thread-safe) when the depsgraph says
  that scene data changed, reading again only the meshes whose geometry changed
  (engine.meshes.MeshCache); a change of the view alone, or of the Kaustika settings alone,
  restarts the render without exporting again (the 3D view is the camera, so camera
  objects never cause an export); renders of the same geometry share one Embree scene
  (core.accel.AcceleratorCache);
* renders with the same ``core.render.render`` and the same algorithm as F12, in a
  background thread (:class:`BackgroundRender`): one pass at a quarter of the resolution
  first, then the viewport's passes / time budget at full resolution;
* restarts by setting the running render's ``should_stop`` (polled between passes and
  inside them) and starting a new thread that first joins the old one, so the UI never
  waits for a pass to end; ``free`` stops and joins every thread.

Frames carry bottom-up float32 RGBA rows (the GPU's and Blender's order) and a version
that grows with every pass, so the drawing uploads a texture only when the image changed.
"""
from __future__ import annotations

import dataclasses
import threading
import traceback
import weakref
from typing import Callable

import numpy as np

from ..core.scene import Camera
from ..core.settings import SettingsError
from .camera import thin_lens
from .properties import read_settings, setting_changed_hooks
from .status import TimeLeft, format_seconds, remember_auto_choice

# The first image comes from a pass at this fraction of the resolution (per axis).
COARSE_DIVISOR = 4
# Seconds free() waits for the render thread; a pass polls should_stop far more often, so
# running into this means a pass that ignores the stop (reported, the thread is a daemon).
JOIN_TIMEOUT = 30.0


@dataclasses.dataclass(frozen=True)
class ViewState:
    """What the 3D view contributes to the render: Blender's view matrix (world -> view,
    looking down -Z), its window (projection) matrix, the region's size in pixels, the
    viewport's pixel size (Render Properties > Performance > Viewport > Pixel Size) and,
    looking through the scene camera, its depth of field (core Camera lens fields, as
    (name, value) pairs; a free view has none, as in Cycles)."""
    view_matrix: tuple
    window_matrix: tuple
    width: int
    height: int
    pixel_size: int = 1
    lens: tuple = ()

    @classmethod
    def from_matrices(cls, view_matrix, window_matrix, width: int, height: int, pixel_size: int = 1,
                      lens: tuple = ()):
        def flat(m):
            return tuple(float(x) for row in m for x in row)
        return cls(flat(view_matrix), flat(window_matrix), int(width), int(height), max(1, int(pixel_size)),
                   tuple(lens))

    @classmethod
    def from_context(cls, context) -> "ViewState | None":
        region, rv3d = context.region, context.region_data
        if region is None or rv3d is None:
            return None
        through_camera = getattr(rv3d, "view_perspective", "") == "CAMERA"
        return cls.from_matrices(rv3d.view_matrix, rv3d.window_matrix, region.width, region.height,
                                 viewport_pixel_size(context),
                                 camera_lens(context.scene, context.evaluated_depsgraph_get()) if through_camera
                                 else ())


def camera_lens(scene, depsgraph) -> tuple:
    """The scene camera's depth of field as the F12 render exports it (engine.export
    thin_lens), as (name, value) pairs; () without a camera or DOF."""
    cam = scene.camera
    if cam is None or cam.type != "CAMERA":
        return ()
    cam = cam.evaluated_get(depsgraph)
    M = np.array(cam.matrix_world, np.float64)
    scale = np.linalg.norm(M[:3, :3], axis=0)
    M[:3, :3] = M[:3, :3] / np.where(scale > 0, scale, 1.0)
    return tuple(sorted(thin_lens(cam.data, M).items()))


def viewport_pixel_size(context) -> int:
    """Blender's viewport Pixel Size; Automatic follows the interface's pixel size (HiDPI)."""
    size = context.scene.render.preview_pixel_size
    if size == "AUTO":
        return max(1, int(round(context.preferences.system.pixel_size)))
    return int(size)


def viewport_camera(view: ViewState, divisor: int = 1, filter_width: float = 1.5) -> Camera:
    """The core camera that sees what the 3D view shows, at 1/``divisor`` of its pixels.

    The frame and clipping distances are read back from the OpenGL-style projection matrix
    (Blender's ``window_matrix``), so lens, sensor, shift, zoom and the camera view's
    framing are all honoured as the view draws them.  Perspective: NDC x = P00 x - P02 on
    the plane z = -1, near = P23 / (P22 - 1), far = P23 / (P22 + 1).  Orthographic: NDC
    x = P00 x + P03, near = (P23 + 1) / P22 (negative in Blender's ortho views: the view
    sees what lies behind its centre too), far = (P23 - 1) / P22.
    """
    P = np.array(view.window_matrix, np.float64).reshape(4, 4)
    V = np.array(view.view_matrix, np.float64).reshape(4, 4)
    to_world = np.linalg.inv(V)
    scale = np.linalg.norm(to_world[:3, :3], axis=0)
    to_world[:3, :3] /= np.where(scale > 0, scale, 1.0)
    ortho = abs(P[3, 3] - 1.0) < 1e-9 and abs(P[3, 2]) < 1e-9
    if ortho:
        xs = ((-1.0 - P[0, 3]) / P[0, 0], (1.0 - P[0, 3]) / P[0, 0])
        ys = ((-1.0 - P[1, 3]) / P[1, 1], (1.0 - P[1, 3]) / P[1, 1])
        near, far = (P[2, 3] + 1.0) / P[2, 2], (P[2, 3] - 1.0) / P[2, 2]
    else:
        xs = ((-1.0 + P[0, 2]) / P[0, 0], (1.0 + P[0, 2]) / P[0, 0])
        ys = ((-1.0 + P[1, 2]) / P[1, 1], (1.0 + P[1, 2]) / P[1, 1])
        near, far = P[2, 3] / (P[2, 2] - 1.0), P[2, 3] / (P[2, 2] + 1.0)
    divisor = max(1, int(divisor))
    return Camera(kind="ORTHO" if ortho else "PERSP", to_world=to_world,
                  frame=(min(xs), min(ys), max(xs), max(ys)), clip_start=float(near), clip_end=float(far),
                  width=max(1, view.width // divisor), height=max(1, view.height // divisor),
                  filter_width=float(filter_width), **dict(view.lens))


def viewport_settings(settings):
    """F12's settings with the viewport's budget.  One process: a restart must not wait for
    worker interpreters to start or to hand back their passes."""
    return settings.replace(passes=int(settings.viewport_passes), time_limit=float(settings.viewport_time),
                            processes=1)


def stages(view: ViewState, settings) -> list[tuple[int, object]]:
    """(divisor, settings) of each render a restart runs: a quick coarse pass, then the
    viewport's budget at the view's own pixel size."""
    fine = view.pixel_size
    out = []
    if min(view.width, view.height) // (fine * COARSE_DIVISOR) >= 8:
        out.append((fine * COARSE_DIVISOR, settings.replace(passes=1, time_limit=0.0)))
    out.append((fine, settings))
    return out


@dataclasses.dataclass(frozen=True)
class Frame:
    """One image for the drawing: ``pixels`` are float32 RGBA, bottom row first, flat."""
    version: int
    generation: int          # which restart rendered it
    width: int
    height: int
    pixels: np.ndarray
    message: str
    done: bool = False       # the viewport's budget is spent
    error: str | None = None


class BackgroundRender:
    """One core render at a time in a daemon thread, restartable without waiting."""

    def __init__(self, render: Callable | None = None):
        from ..core.accel import AcceleratorCache
        if render is None:
            from ..core.render import render
        self._render = render
        # One Embree scene for every restart and stage that renders the same exported
        # geometry (a moved view, a new stage, a settings change: no export, no rebuild).
        self.accelerators = AcceleratorCache()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop: threading.Event | None = None
        self._generation = 0
        self._version = 0
        self._frame: Frame | None = None
        self.restarts = 0
        self.scene_name = ""

    # ---------------------------------------------------------------- control (main thread)
    def restart(self, scene, view: ViewState, settings) -> None:
        """Stop the running render (without waiting) and start this one."""
        with self._lock:
            if self._stop is not None:
                self._stop.set()
            self._generation += 1
            self._stop = stop = threading.Event()
            thread = threading.Thread(
                target=self._run, args=(self._generation, self._thread, stop, scene, view, settings),
                name=f"kaustika-viewport-{self._generation}", daemon=True)
            self._thread = thread
            self.restarts += 1
        thread.start()

    def stop(self, timeout: float = JOIN_TIMEOUT) -> bool:
        """Stop and join the render threads; True when none is left running."""
        with self._lock:
            if self._stop is not None:
                self._stop.set()
            thread = self._thread
        if thread is not None:
            thread.join(timeout)   # each thread joins the one before it first
            if thread.is_alive():
                print(f"Kaustika: the viewport render did not stop within {timeout:.0f} s")
                return False
        self.accelerators.close()
        return True

    def fail(self, message: str) -> None:
        """Stop the running render (without waiting) and show ``message`` instead."""
        with self._lock:
            if self._stop is not None:
                self._stop.set()
            self._generation += 1
            generation = self._generation
        self._publish(generation, None, message, done=True, error=message)

    @property
    def alive(self) -> bool:
        thread = self._thread
        return thread is not None and thread.is_alive()

    @property
    def generation(self) -> int:
        return self._generation

    def frame(self) -> Frame | None:
        return self._frame

    def wait(self, generation: int | None = None, timeout: float = 60.0) -> Frame | None:
        """Block until ``generation`` (default: the latest restart) has finished."""
        generation = self._generation if generation is None else generation
        thread = self._thread
        if thread is not None:
            thread.join(timeout)
        frame = self._frame
        return frame if frame is not None and frame.generation == generation else None

    # ---------------------------------------------------------------- the thread
    def _publish(self, generation: int, image: np.ndarray | None, message: str,
                 done: bool = False, error: str | None = None) -> None:
        with self._lock:
            if generation != self._generation:
                return            # a stopped render's last pass never replaces a newer image
            previous = self._frame
            if image is not None:
                h, w = image.shape[:2]
                pixels = np.ascontiguousarray(image[::-1], np.float32).reshape(-1)
            elif previous is not None:
                h, w, pixels = previous.height, previous.width, previous.pixels
            else:
                h, w, pixels = 1, 1, np.zeros(4, np.float32)
            self._version += 1
            self._frame = Frame(self._version, generation, w, h, pixels, message, done, error)

    def _run(self, generation, previous, stop, scene, view, settings) -> None:
        if previous is not None:
            previous.join()
        final_stats = None
        denoiser = None
        for divisor, stage_settings in stages(view, settings):
            if stop.is_set():
                return
            camera = viewport_camera(view, divisor, scene.camera.filter_width)
            stage_scene = dataclasses.replace(scene, camera=camera)
            time_left = TimeLeft()
            label = f"1/{divisor} resolution | " if divisor > view.pixel_size else ""
            if getattr(settings, "denoise", False) and divisor == view.pixel_size:
                from .passes import PreviewDenoiser
                denoiser = PreviewDenoiser(stage_scene, int(settings.seed), stop.is_set)

            def on_pass(image, progress, label=label, time_left=time_left, denoiser=denoiser):
                message = f"Kaustika | {label}{progress.message}{time_left.text(progress)}"
                if denoiser is not None:
                    image, note = denoiser.show(image, int(progress.pass_index))
                    message += note
                self._publish(generation, image, message)

            try:
                image, final_stats = self._render(stage_scene, stage_settings, on_pass=on_pass,
                                                  should_stop=stop.is_set, accelerators=self.accelerators)
            except SettingsError as ex:
                self._publish(generation, None, f"Kaustika | {ex}", done=True, error=str(ex))
                return
            except Exception as ex:   # a thread's exception would vanish: show it instead
                traceback.print_exc()
                message = f"Kaustika: {type(ex).__name__}: {ex}"
                self._publish(generation, None, message, done=True, error=message)
                return
            if final_stats.auto_choice and self.scene_name:
                remember_auto_choice(self.scene_name, final_stats.auto_choice)
        if final_stats is not None and not stop.is_set():
            seconds = final_stats.phases.get("camera_passes", 0.0)
            algorithm = (f"auto: {final_stats.algorithm}" if final_stats.auto_choice
                         else final_stats.algorithm)
            message = f"Kaustika | done: {final_stats.passes} passes | {algorithm} | {format_seconds(seconds)}"
            if denoiser is not None:
                image, note = denoiser.final(image, int(final_stats.passes))
                message += note
            if not stop.is_set():
                self._publish(generation, image, message, done=True)


def data_changed(depsgraph) -> bool:
    """Whether the depsgraph's updates touch data the export reads: anything but the Scene
    itself (its own properties are compared by value: scene_properties) and cameras (the 3D
    view is the viewport's camera)."""
    import bpy
    for update in depsgraph.updates:
        data = update.id
        if isinstance(data, (bpy.types.Scene, bpy.types.Camera)):
            continue
        if isinstance(data, bpy.types.Object) and data.type == "CAMERA":
            continue
        return True
    return False


def scene_properties(scene) -> tuple:
    """The Scene's own properties that the export reads (a Scene update changes them, or the
    Kaustika settings, or nothing the viewport shows)."""
    world = scene.world
    return (world.as_pointer() if world is not None else 0, float(scene.render.filter_size))


# The sessions alive, for settings_changed (weak: a session lives as long as its engine).
_sessions: "weakref.WeakSet[ViewportSession]" = weakref.WeakSet()


def settings_changed(scene) -> None:
    """A Kaustika setting of ``scene`` changed (engine.properties' update callback)."""
    for session in list(_sessions):
        session.update_settings(scene)


setting_changed_hooks.append(settings_changed)


class ViewportSession:
    """The viewport's state between Blender's callbacks (main thread only)."""

    def __init__(self, render: Callable | None = None):
        self.renderer = BackgroundRender(render)
        self._scene = None
        self._settings = None
        self._view: ViewState | None = None
        self._scene_properties = None
        self.exports = 0
        self.closed = False
        # The meshes read by the last export: an edit re-reads only the meshes it changed,
        # and one that moves no mesh keeps the Geometry (and with it the Embree scene).
        from .meshes import MeshCache
        self.meshes = MeshCache()
        _sessions.add(self)

    def update(self, depsgraph, view: ViewState | None = None) -> None:
        """view_update: export what changed, then restart (once) if anything did."""
        from . import export as export_mod
        scene = depsgraph.scene
        self.renderer.scene_name = scene.name
        view_changed = view is not None and view != self._view
        if view is not None:
            self._view = view
        try:
            settings = viewport_settings(read_settings(scene))
        except SettingsError as ex:
            self._show_error(str(ex))
            return
        changed = view_changed or settings != self._settings
        self._settings = settings
        properties = scene_properties(scene)
        if self._scene is None or properties != self._scene_properties or data_changed(depsgraph):
            self._scene_properties = properties
            placeholder = Camera(filter_width=float(scene.render.filter_size))  # replaced per stage
            self.meshes.forget_updated(depsgraph)
            try:
                self._scene = export_mod.export(depsgraph, camera=placeholder, meshes_read=self.meshes)
            except export_mod.ExportError as ex:
                self._scene = None
                self._show_error(str(ex))
                return
            self.exports += 1
            changed = True
        if changed:
            self._restart()

    def update_settings(self, scene) -> None:
        """Restart when ``scene`` is this session's and its settings differ from the last."""
        if self.closed or self._scene is None or scene.name != self.renderer.scene_name:
            return
        try:
            settings = viewport_settings(read_settings(scene))
        except SettingsError as ex:
            self._settings = None
            self._show_error(str(ex))
            return
        if settings != self._settings:
            self._settings = settings
            self._restart()

    def update_view(self, view: ViewState | None) -> None:
        """view_draw: restart when the user moved the view or resized the region."""
        if view is not None and view != self._view:
            self._view = view
            self._restart()

    def frame(self) -> Frame | None:
        return self.renderer.frame()

    def free(self) -> bool:
        self.closed = True
        return self.renderer.stop()

    def _restart(self) -> None:
        if self.closed or self._scene is None or self._view is None or self._settings is None:
            return
        self.renderer.restart(self._scene, self._view, self._settings)

    def _show_error(self, message: str) -> None:
        self.renderer.fail(f"Kaustika | {message}")
