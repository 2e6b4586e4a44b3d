"""Image colour spaces -> the scene-linear space Cycles renders in (Blender's ``scene_linear``
role, Linear Rec.709), through Blender's own OCIO config and OpenImageIO.

Blender tags every image with a colour space of its OCIO config
(``image.colorspace_settings.name``: sRGB, ACEScg, AgX Log, Filmic Log, Display P3, ...) and
Cycles converts the pixels from it to scene linear before shading; Kaustika does the same
once, when a texture is read, with ``ImageBufAlgo.colorconvert`` on the same ``config.ocio``
(``$OCIO`` when set, as Blender honours it, else Blender's datafiles).  Three cases keep
their own short path, so their numbers do not depend on OCIO: data and scene-linear images
are taken as they are, and 8-bit sRGB files go through the sRGB transfer function
(core.textures.srgb_to_linear, what the config's sRGB space is).
"""
from __future__ import annotations

import functools
import os

import numpy as np

SCENE_LINEAR = "Linear Rec.709"
# Names whose pixels are already scene linear, or are data that no conversion may touch.
AS_IS = frozenset(("Non-Color", "Raw", "Linear", SCENE_LINEAR, "scene_linear"))


@functools.lru_cache(maxsize=None)
def blender_ocio_config() -> str | None:
    """Path of the OCIO config Blender uses, or None when there is none to be found."""
    env = os.environ.get("OCIO")
    if env and os.path.isfile(env):
        return env
    try:
        import bpy
        roots = [bpy.utils.system_resource("DATAFILES")]
        roots += [os.path.join(bpy.utils.resource_path(kind), "datafiles") for kind in ("LOCAL", "SYSTEM")]
    except Exception:
        return None
    for root in roots:
        path = os.path.join(root, "colormanagement", "config.ocio") if root else ""
        if path and os.path.isfile(path):
            return path
    return None


def convert(pixels: np.ndarray, space: str, config: str | None = None) -> np.ndarray:
    """RGB pixels (..., 3) from colour space ``space`` to scene linear with OpenImageIO and
    ``config`` (Blender's by default).  Raises ValueError when the conversion cannot be made
    (no config, a name it does not know)."""
    import OpenImageIO as oiio
    config = config or blender_ocio_config()
    if config is None:
        raise ValueError("Blender's OCIO config (colormanagement/config.ocio) was not found")
    rgb = np.ascontiguousarray(np.asarray(pixels, np.float32).reshape(-1, 1, 3))
    out = oiio.ImageBufAlgo.colorconvert(oiio.ImageBuf(rgb), space, SCENE_LINEAR, False, "", "", config)
    if out.has_error:
        raise ValueError(out.geterror())
    converted = np.asarray(out.get_pixels(oiio.FLOAT), np.float32)
    if converted.size != rgb.size:
        raise ValueError(f"OpenImageIO returned {converted.size // 3} pixels for {rgb.size // 3}")
    return converted.reshape(np.shape(pixels)[:-1] + (3,))


def to_scene_linear(pixels: np.ndarray, space: str, encoded: bool, image_name: str):
    """(pixels, warning or None): an image's pixels (H, W, C) as the core takes them.
    ``encoded``: the values are an 8-bit file's own.  Alpha and other channels past the
    third are dropped where the colour is converted (the core keeps RGB only); grey images
    are converted as RGB greys.  A conversion that cannot be made leaves the pixels as they
    are, with a warning naming the image and the colour space; so does a colour space whose
    conversion gives non-finite values (those become 0)."""
    from ..core.textures import srgb_to_linear
    if space in AS_IS:
        return pixels, None
    if space == "sRGB" and encoded:
        return srgb_to_linear(pixels[..., :3] if pixels.shape[-1] >= 3 else pixels), None
    rgb = pixels[..., :3] if pixels.shape[-1] >= 3 else np.repeat(pixels[..., :1], 3, axis=-1)
    try:
        linear = convert(rgb, space)
    except Exception as exc:
        return pixels, f"image '{image_name}' colour space '{space}' cannot be converted ({exc}); read as linear"
    # A colour outside Rec.709's gamut has negative components here.  Cycles shades them as
    # 0 (measured in tests/blender/test_colour.py: an ACEScg texel that converts to
    # (-0.041, 0.492, 0.169) renders (0, 0.492, 0.169) on a Diffuse BSDF), while a negative
    # albedo would make the core discard the whole sample; so they are clamped at 0.
    finite = np.isfinite(linear)
    linear = np.maximum(np.where(finite, linear, 0.0), 0.0).astype(np.float32)
    if not np.all(finite):
        return linear, f"image '{image_name}' colour space '{space}': non-finite values after conversion set to 0"
    return linear, None
