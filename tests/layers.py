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
