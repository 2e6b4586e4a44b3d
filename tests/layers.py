"""Multilayer EXR output and reading for the render-pass tests (tests/blender)."""
from __future__ import annotations

import os

import numpy as np


def multilayer_output(scene, path: str) -> None:
    """Render ``scene`` into a float multilayer EXR at ``path`` (every pass of the result)."""
    im = scene.render.image_settings
    if hasattr(im, "media_type"):   # Blender 5.0+
        im.media_type = "MULTI_LAYER_IMAGE"
    im.file_format = "OPEN_EXR_MULTILAYER"
    im.color_depth = "32"
    scene.render.filepath = path
    scene.render.use_file_extension = False
    if os.path.exists(path):
        os.remove(path)


def read_layers(path: str) -> dict:
    """{pass: (h, w, c) array} of a multilayer EXR's first view layer, channels in
    Blender's order (R G B A, X Y Z, U V A)."""
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(path)
    assert inp is not None, oiio.geterror()
    out: dict = {}
    try:
        sub = 0
        while inp.seek_subimage(sub, 0):
            spec = inp.spec()
            pixels = inp.read_image(format="float")
            for c, full in enumerate(spec.channelnames):
                _, name, chan = full.split(".")
                out.setdefault(name, {})[chan] = pixels[..., c]
            sub += 1
    finally:
        inp.close()

    def order(chans):
        return "UVA" if set(chans) == set("UVA") else "RGBAXYZ"
    return {name: np.stack([chans[k] for k in sorted(chans, key=lambda k, o=order(chans): o.find(k))],
                           axis=-1) for name, chans in out.items()}


# The render-pass tests' resolution, and the view layer's data-pass toggles (engine.passes).
RES = 48
PASS_FLAGS = ("use_pass_z", "use_pass_mist", "use_pass_position", "use_pass_normal", "use_pass_uv",
              "use_pass_object_index", "use_pass_material_index")


def render_layers(blend: str, out: str, engine: str, flags=PASS_FLAGS, denoising_data=True, prepare=None,
                  algorithm="pt", **kaustika_settings) -> tuple[dict, dict | None]:
    """Render ``blend`` with ``engine`` at RES^2 (Kaustika: 4 passes of ``algorithm``, seed 3,
    one process, unless the settings say otherwise) into a multilayer EXR, the view layer's
    ``flags`` on; its passes, and Kaustika's stats (None for Cycles)."""
    import bpy
    from kaustika.engine import batch
    scene = batch.open_blend(blend)
    if engine == "KAUSTIKA":
        batch.apply_overrides(scene, passes=kaustika_settings.pop("passes", 4), time_limit=0.0,
                              algorithm=algorithm, seed=3, resolution=(RES, RES),
                              sets=[("processes", 1)] + list(kaustika_settings.items()))
    else:
        scene.render.engine = "CYCLES"
        scene.cycles.device = "CPU"
        scene.cycles.samples = 16
        scene.cycles.seed = 3
        scene.cycles.pixel_filter_type = "BLACKMAN_HARRIS"
        scene.cycles.filter_width = float(scene.render.filter_size)
        scene.render.resolution_x = scene.render.resolution_y = RES
        scene.render.resolution_percentage = 100
    layer = scene.view_layers[0]
    for flag in flags:
        setattr(layer, flag, True)
    layer.cycles.denoising_store_passes = denoising_data
    if prepare is not None:
        prepare(scene)
    multilayer_output(scene, out)
    bpy.ops.render.render(write_still=True, scene=scene.name)
    stats = dict(batch.last_stats() or {}) if engine == "KAUSTIKA" else None
    return read_layers(out), stats
