"""Headless rendering helpers (used by ``engine/cli.py`` and by tests), in-process bpy.

Everything renders through Blender's own pipeline (``bpy.ops.render.render``), so a
batch render does what ``blender -b SCENE.blend -E KAUSTIKA -o OUT -f N`` does.
Failures raise :class:`BatchError` with a one-line reason; ``code`` is 2 for bad input
(missing/corrupt file, no camera, bad setting) and 1 for a render that failed.
"""
from __future__ import annotations

import os
import sys

import bpy
import numpy as np

from ..core.settings import SETTINGS_BY_NAME, SettingsError
from .inputs import InputError, check_output, check_scene_path, parse_resolution, parse_set
from .properties import ENGINE_ID, read_settings, set_setting
OUTPUT_FORMATS = {".exr": "OPEN_EXR", ".png": "PNG"}


class BatchError(RuntimeError):
    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


# --------------------------------------------------------------------------- add-on

def _engine_class():
    for cls in bpy.types.RenderEngine.__subclasses__():
        if getattr(cls, "bl_idname", None) == ENGINE_ID:
            return cls
    return None


_registered_here = False


def ensure_registered() -> None:
    """Register the engine and its settings (engine.registration: what a render needs; the
    add-on's panels are the UI's) unless an engine KAUSTIKA exists (call BEFORE opening a
    .blend: a file opened while the engine is missing loses its engine setting)."""
    global _registered_here
    if _engine_class() is None:
        from . import registration
        registration.register()
        if not _registered_here:
            import atexit
            atexit.register(release)   # before the interpreter tears bpy down
        _registered_here = True


def release() -> None:
    """Unregister what ensure_registered registered.  Blender unregisters add-ons before it
    quits; a bpy-module process must too: bpy 4.2 crashes (SIGSEGV) at interpreter exit
    while a Python Panel is still registered, turning a finished render into exit -11."""
    global _registered_here
    if _registered_here:
        from . import registration
        try:
            registration.unregister()
        except Exception:
            pass
        _registered_here = False


def engine_module():
    """The module of the registered engine class (this package, or an installed copy)."""
    cls = _engine_class()
    if cls is None:
        return None
    return sys.modules.get(cls.__module__)


def last_stats() -> dict | None:
    mod = engine_module()
    return getattr(mod, "last_stats", None) if mod is not None else None


# --------------------------------------------------------------------------- files

def open_blend(path: str):
    """Open a .blend (engine registered first); returns the active scene."""
    try:
        path = check_scene_path(path)
    except InputError as ex:
        raise BatchError(str(ex)) from None
    ensure_registered()
    try:
        bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
    except RuntimeError as ex:
        raise BatchError(f"{path}: cannot open: {_first_line(ex)}") from None
    scene = bpy.context.scene
    if scene is None:
        raise BatchError(f"{path}: the file has no scene")
    return scene


def _first_line(ex) -> str:
    text = str(ex).strip()
    for line in text.splitlines():
        line = line.strip()
        if line:
            return line.removeprefix("Error: ").strip()
    return type(ex).__name__


# --------------------------------------------------------------------------- overrides

def apply_overrides(scene, *, resolution=None, frame=None, seed=None, algorithm=None,
                    passes=None, time_limit=None, sets=()) -> None:
    """Apply command-line style overrides to ``scene`` (validated, never clamped)."""
    scene.render.engine = ENGINE_ID
    if scene.render.engine != ENGINE_ID:
        raise BatchError("the Kaustika engine is not registered", code=1)
    values = {}
    for item in sets:
        name, value = parse_set(item) if isinstance(item, str) else item
        if name not in SETTINGS_BY_NAME:
            raise SettingsError(f"unknown setting '{name}'")
        values[name] = value
    for name, value in (("seed", seed), ("algorithm", algorithm), ("passes", passes),
                        ("time_limit", time_limit)):
        if value is not None:
            setting = SETTINGS_BY_NAME[name]
            value = setting.kind(value) if setting.kind in (int, float) else value
            values[name] = value
    for name, value in values.items():
        set_setting(scene, name, value)
    if resolution is not None:
        try:
            w, h = parse_resolution(resolution) if isinstance(resolution, str) else resolution
        except InputError as ex:
            raise BatchError(str(ex)) from None
        scene.render.resolution_x, scene.render.resolution_y = int(w), int(h)
        scene.render.resolution_percentage = 100
    if frame is not None:
        scene.frame_set(int(frame))
    read_settings(scene)  # the combination must be valid too (e.g. passes=0 and time=0)


def set_output(scene, path: str) -> str:
    """Output format from the extension: .exr = linear float RGBA, .png = 8-bit RGBA."""
    try:
        path = check_output(path)
    except InputError as ex:
        raise BatchError(str(ex)) from None
    ext = os.path.splitext(path)[1].lower()
    out_dir = os.path.dirname(path)
    if not os.path.isdir(out_dir):
        try:
            os.makedirs(out_dir, exist_ok=True)
        except OSError as ex:
            raise BatchError(f"{out_dir}: cannot create the output directory: {ex.strerror}") from None
    im = scene.render.image_settings
    if hasattr(im, "media_type"):  # 5.0+
        im.media_type = "IMAGE"
    im.file_format = OUTPUT_FORMATS[ext]
    im.color_mode = "RGBA"
    if ext == ".exr":
        im.color_depth = "32"
        im.exr_codec = "ZIP"
    else:
        im.color_depth = "8"
    scene.render.use_file_extension = True
    scene.render.filepath = path
    return path


# --------------------------------------------------------------------------- rendering

def _render_still(scene, path: str) -> str:
    if scene.camera is None:
        raise BatchError(f"scene '{scene.name}' has no camera")
    if os.path.exists(path):
        os.remove(path)
    try:
        bpy.ops.render.render(write_still=True, scene=scene.name)
    except RuntimeError as ex:
        raise BatchError(f"render failed: {_first_line(ex)}", code=1) from None
    if not os.path.exists(path):
        raise BatchError(f"render finished but {path} was not written", code=1)
    return path


def render(scene, path: str | None = None) -> str:
    """Render ``scene`` with Kaustika to ``path`` (or scene.render.filepath); returns it."""
    if path is not None:
        set_output(scene, path)
    path = scene.render.filepath
    if scene.render.engine != ENGINE_ID:
        raise BatchError(f"scene.render.engine is {scene.render.engine!r}, not {ENGINE_ID} "
                         "(was the add-on registered before the file was opened?)", code=1)
    mod = engine_module()
    if mod is not None:
        mod.last_stats = None
    try:
        _render_still(scene, path)
    except BatchError as ex:
        stats = last_stats()
        if stats and stats.get("error"):
            raise BatchError(stats["error"], code=ex.code) from None
        raise
    stats = last_stats()
    if stats is None:
        raise BatchError("the Kaustika engine did not run", code=1)
    if stats.get("error"):
        raise BatchError(stats["error"], code=2 if stats.get("error_kind") == "settings" else 1)
    return path


def render_file(blend: str, output: str, **overrides) -> dict:
    """Open ``blend``, apply overrides (see :func:`apply_overrides`), render to ``output``.
    Returns the engine's stats dict."""
    ensure_registered()
    scene = open_blend(blend)
    apply_overrides(scene, **overrides)
    set_output(scene, output)
    render(scene)
    return dict(last_stats() or {})


def render_cycles(scene, path: str, *, samples: int = 64, time_limit: float = 0.0, seed: int = 0,
                  max_depth: int | None = None, transparent: bool = False,
                  threads: int | None = None) -> np.ndarray:
    """Render ``scene`` with Cycles as the reference / speed peer; returns the image.

    Standard view transform, no denoising, no clamping, no Filter Glossy, caustics on,
    fixed seed, every bounce limit = ``max_depth`` (default: the Kaustika max_depth),
    CPU, Blackman-Harris of render.filter_size px (as Kaustika samples), opaque film
    unless ``transparent``.
    """
    if max_depth is None:
        max_depth = int(scene.kaustika.max_depth) if hasattr(scene, "kaustika") else 12
    scene.render.engine = "CYCLES"
    cy = scene.cycles
    cy.device = "CPU"
    cy.samples = int(samples)
    cy.time_limit = float(time_limit)
    cy.use_adaptive_sampling = False
    cy.seed = int(seed)
    cy.use_animated_seed = False
    cy.use_denoising = False
    cy.sample_clamp_direct = 0.0
    cy.sample_clamp_indirect = 0.0
    cy.blur_glossy = 0.0
    cy.caustics_reflective = True
    cy.caustics_refractive = True
    cy.max_bounces = max_depth
    cy.diffuse_bounces = max_depth
    cy.glossy_bounces = max_depth
    cy.transmission_bounces = max_depth
    cy.transparent_max_bounces = max_depth
    cy.volume_bounces = 0
    # Kaustika samples Blender's render.filter_size wide Blackman-Harris, Cycles' default.
    cy.pixel_filter_type = "BLACKMAN_HARRIS"
    cy.filter_width = float(scene.render.filter_size)
    for vl in scene.view_layers:
        if hasattr(vl, "cycles"):
            vl.cycles.use_denoising = False
    scene.render.film_transparent = bool(transparent)
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    scene.render.dither_intensity = 0.0
    if threads:
        scene.render.threads_mode = "FIXED"
        scene.render.threads = int(threads)
    path = set_output(scene, path)
    _render_still(scene, path)
    return read_image(path)


def read_image(path: str) -> np.ndarray:
    """An image file as float32 (height, width, channels), row 0 at the top."""
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise BatchError(f"{path}: cannot read: {oiio.geterror()}", code=1)
    try:
        pixels = inp.read_image(format="float")
    finally:
        inp.close()
    if pixels is None:
        raise BatchError(f"{path}: cannot read pixels", code=1)
    return np.asarray(pixels, np.float32)


__all__ = ["BatchError", "ensure_registered", "open_blend", "apply_overrides", "set_output",
           "render", "render_file", "render_cycles", "read_image", "parse_resolution",
           "parse_set", "last_stats"]
