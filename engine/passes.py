"""Render passes beside Combined: which ones a view layer enables, and their images.

``update_render_passes`` (the RenderEngine method) registers the data passes Kaustika
produces (core.aovs) that the view layer enables, with Cycles' names and channels, so the
RenderResult, the compositor's Render Layers node and a multilayer EXR carry them.  After
the render, :func:`layer_images` gives the images of those passes (and, with the
``denoise`` setting, the denoised Combined plus the noisy one as "Noisy Image", as Cycles
names it).  A pass the user enables that Kaustika cannot produce is named in one warning.
"""
from __future__ import annotations

import numpy as np

from ..core import aovs, light_passes

# (view layer property, pass name, channels, type), as Cycles' list_render_passes.
DATA_PASSES = (
    ("use_pass_z", "Depth", "Z", "VALUE"),
    ("use_pass_mist", "Mist", "Z", "VALUE"),
    ("use_pass_position", "Position", "XYZ", "VECTOR"),
    ("use_pass_normal", "Normal", "XYZ", "VECTOR"),
    ("use_pass_uv", "UV", "UVA", "VECTOR"),
    ("use_pass_object_index", "Object Index", "X", "VALUE"),
    ("use_pass_material_index", "Material Index", "X", "VALUE"),
)
# view_layer.cycles.denoising_store_passes (only where the Cycles add-on is registered).
DENOISING_PASSES = (
    ("Denoising Normal", "XYZ", "VECTOR"),
    ("Denoising Albedo", "RGB", "COLOR"),
    ("Denoising Depth", "Z", "VALUE"),
)
NOISY_IMAGE = ("Noisy Image", "RGBA", "COLOR")
# The lighting passes (core.light_passes), RGB colours as in Cycles, and Kaustika's Caustics
# pass (the setting caustics_pass: a view layer has no property for it).
LIGHT_PASS_CHANNELS = ("RGB", "COLOR")
# Passes of Blender's view layer (and of its Cycles / EEVEE settings) Kaustika cannot
# produce yet: (settings group or None for the view layer, property, the pass's name).
UNSUPPORTED = (
    (None, "use_pass_vector", "Vector"),
    (None, "use_pass_subsurface_direct", "Subsurface Direct"),
    (None, "use_pass_subsurface_indirect", "Subsurface Indirect"),
    (None, "use_pass_subsurface_color", "Subsurface Color"),
    (None, "use_pass_ambient_occlusion", "Ambient Occlusion"),
    (None, "use_pass_shadow", "Shadow"),
    (None, "use_pass_cryptomatte_object", "Cryptomatte Object"),
    (None, "use_pass_cryptomatte_material", "Cryptomatte Material"),
    (None, "use_pass_cryptomatte_asset", "Cryptomatte Asset"),
    ("cycles", "use_pass_volume_scatter", "Volume Scatter"),
    ("cycles", "use_pass_volume_transmit", "Volume Transmit"),
    ("cycles", "use_pass_volume_majorant", "Volume Majorant"),
    ("cycles", "use_pass_shadow_catcher", "Shadow Catcher"),
    ("cycles", "pass_debug_sample_count", "Debug Sample Count"),
    ("eevee", "use_pass_volume_direct", "Volume Light"),
    ("eevee", "use_pass_transparent", "Transparent"),
)
_MIST_FALLOFF = {"LINEAR": 1.0, "QUADRATIC": 2.0, "INVERSE_QUADRATIC": 0.5}


def _flag(group, prop) -> bool:
    return bool(getattr(group, prop, False)) if group is not None else False


def stores_denoising_data(view_layer) -> bool:
    return _flag(getattr(view_layer, "cycles", None), "denoising_store_passes")


def light_passes_wanted(view_layer, caustics: bool = False) -> list[str]:
    """Names of the lighting passes the view layer enables (and Caustics, with the scene's
    caustics_pass setting), in core.light_passes' order."""
    cycles = getattr(view_layer, "cycles", None)
    wanted = {name for name, prop in light_passes.LIGHT_PASSES if _flag(view_layer, prop)}
    wanted |= {name for name, prop in light_passes.VOLUME_PASSES if _flag(cycles, prop)}
    return [name for name in light_passes.NAMES if name in wanted] + ([light_passes.CAUSTICS] if caustics else [])


def enabled_passes(view_layer, denoise: bool = False, caustics: bool = False) -> list[tuple[str, str, str]]:
    """(name, channels, type) of the passes besides Combined that Kaustika writes for
    this view layer."""
    out = [(name, chans, kind) for prop, name, chans, kind in DATA_PASSES if _flag(view_layer, prop)]
    out += [(name,) + LIGHT_PASS_CHANNELS for name in light_passes_wanted(view_layer, caustics)]
    if stores_denoising_data(view_layer):
        out.extend(DENOISING_PASSES)
    if denoise:
        out.append(NOISY_IMAGE)
    return out


def unsupported_passes(view_layer) -> list[str]:
    """Names of the passes the view layer enables that Kaustika cannot produce."""
    names = []
    for group, prop, name in UNSUPPORTED:
        owner = view_layer if group is None else getattr(view_layer, group, None)
        if _flag(owner, prop):
            names.append(name)
    for aov in getattr(view_layer, "aovs", ()):
        names.append(f"AOV '{aov.name}'")
    for group in getattr(view_layer, "lightgroups", ()):
        names.append(f"Light Group '{group.name}'")
    return names


def unsupported_warning(name: str) -> str:
    return f"render pass '{name}' is not supported by Kaustika; it is left out of the result"


def register_passes(engine, scene, view_layer) -> None:
    """RenderEngine.update_render_passes: Combined, then the enabled passes."""
    engine.register_pass(scene, view_layer, "Combined", 4, "RGBA", "COLOR")
    for name, chans, kind in enabled_passes(view_layer, _denoise_setting(scene), caustics_setting(scene)):
        engine.register_pass(scene, view_layer, name, len(chans), chans, kind)


def _denoise_setting(scene) -> bool:
    return bool(getattr(getattr(scene, "kaustika", None), "denoise", False))


def caustics_setting(scene) -> bool:
    return bool(getattr(getattr(scene, "kaustika", None), "caustics_pass", False))


def mist_settings(world) -> aovs.Mist:
    mist = getattr(world, "mist_settings", None)
    if mist is None:
        return aovs.Mist()
    return aovs.Mist(float(mist.start), float(mist.depth), _MIST_FALLOFF.get(mist.falloff, 2.0))


def material_pass_indices(core_scene) -> np.ndarray:
    """Blender's Material pass_index per material row (0 for the default material)."""
    import bpy
    out = np.zeros(max(core_scene.materials.count, 1))
    for i, name in enumerate(core_scene.materials.names):
        mat = bpy.data.materials.get(name)
        if mat is not None:
            out[i] = float(mat.pass_index)
    return out


# The viewport's guides: one filter sample per pixel (with the centre ray), a sixteenth of
# F12's cost; the denoiser tolerates their aliasing at a preview's resolution.
PREVIEW_GUIDE_SAMPLES = 1


class PreviewDenoiser:
    """Denoising for the rendered viewport: the image of passes 1, 2, 4, 8, ... is denoised
    and shown until the next of them (Cycles denoises its viewport from a start sample on;
    doubling keeps the denoiser's share of the time small, and the shown image never
    falls back to noise between two denoised ones), and the finished image is denoised.
    The guides are computed once, at the first denoise."""

    def __init__(self, core_scene, seed: int = 0, should_stop=None):
        self.scene, self.seed, self.should_stop = core_scene, int(seed), should_stop
        self._guides = None
        self._shown = None          # (passes, denoised image)
        self._failed = ""

    @staticmethod
    def due(passes: int) -> bool:
        return passes >= 1 and passes & (passes - 1) == 0

    def _denoise(self, image):
        from .denoise import DenoiserUnavailable, denoise
        if self._guides is None:
            self._guides = aovs.data_passes(self.scene, ["Denoising Albedo", "Denoising Normal"], seed=self.seed,
                                            samples=PREVIEW_GUIDE_SAMPLES, should_stop=self.should_stop)
            if self._guides is None:
                return None
        try:
            return denoise(image, self._guides["Denoising Albedo"], self._guides["Denoising Normal"])
        except DenoiserUnavailable as ex:
            self._failed = f" | denoising skipped: {ex}"
            return None

    def show(self, image: np.ndarray, passes: int) -> tuple[np.ndarray, str]:
        """What to draw after ``passes`` passes rendered ``image``, and a status note."""
        if self._failed:
            return image, self._failed
        if self.due(passes):
            out = self._denoise(image)
            if out is None:
                return image, self._failed
            self._shown = (passes, out)
        if self._shown is None:
            return image, ""
        return self._shown[1], f" | denoised at pass {self._shown[0]}"

    def final(self, image: np.ndarray, passes: int) -> tuple[np.ndarray, str]:
        """The finished image (``passes`` passes) denoised, and a status note."""
        if self._failed:
            return image, self._failed
        if self._shown is not None and self._shown[0] == passes:
            return self._shown[1], " | denoised"
        out = self._denoise(image)
        return (image, self._failed or " | denoising stopped") if out is None else (out, " | denoised")


def layer_images(depsgraph, core_scene, settings, image: np.ndarray, warn, should_stop=None,
                 lighting=None) -> dict:
    """{pass name: (h, w, c) image, rows top-down} for the render result: the enabled data
    passes, the lighting passes the render kept (``lighting``, core.film.Film.light_pass_images)
    and Combined (denoised with ``settings.denoise``, the noisy one then as "Noisy Image").  ``warn(message)`` is told once per pass that cannot be produced, and
    why denoising could not run.  A render stopped (``should_stop()``, Esc) before or while
    they are computed keeps its Combined alone."""
    view_layer = depsgraph.view_layer
    for name in unsupported_passes(view_layer):
        warn(unsupported_warning(name))
    denoise = bool(getattr(settings, "denoise", False))
    wanted = [name for name, _, _ in enabled_passes(view_layer) if name in aovs.CHANNELS]
    needed = list(wanted)
    if denoise:
        needed += [n for n in ("Denoising Albedo", "Denoising Normal") if n not in needed]
    out = {"Combined": image, **(lighting or {})}
    if needed:
        # The Object Index pass reads each row's pass index from the geometry (instances' too).
        images = aovs.data_passes(core_scene, needed,
                                  material_index=material_pass_indices(core_scene),
                                  mist=mist_settings(depsgraph.scene.world), seed=int(settings.seed),
                                  should_stop=should_stop, warn=warn)
        if images is None:
            return out
        out.update({name: images[name] for name in wanted})
    if denoise:
        from .denoise import DenoiserUnavailable, denoise as oidn
        out[NOISY_IMAGE[0]] = image
        try:
            out["Combined"] = oidn(image, images["Denoising Albedo"], images["Denoising Normal"])
        except DenoiserUnavailable as ex:
            warn(f"denoising skipped: {ex}")
    return out
