"""Cycles reference renders from one fixed recipe, cached on disk.

``cycles_reference(scene, samples, seed)`` returns the linear RGBA float32 image (row 0 at
the top) that Cycles renders for ``<scenes>/<scene>.blend`` with :data:`RECIPE` applied.
The EXR is cached as ``.cache/references/<scene>-<hash>.exr`` where the hash covers the
recipe, samples, seed, the .blend's content and the bpy version, so a changed scene or
recipe renders a new reference and a clean clone regenerates everything.

The recipe follows SPEC.md ("Peers"): Standard view transform, no denoising, no clamping,
fixed seed, Filter Glossy 0, caustics on, 12 bounces of every kind, CPU, the default
Blackman-Harris 1.5 px pixel filter (Kaustika samples the same filter), no adaptive sampling.

Rendering goes through ``engine/batch.py``'s Cycles helper when it offers one
(``render_cycles``); otherwise through the local implementation below.  Either way the
recipe in this file is what is applied.
"""
from __future__ import annotations

import hashlib
import json
import os

import numpy as np

from file_lock import file_lock

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CACHE = os.environ.get("KAUSTIKA_REFERENCE_CACHE", os.path.join(REPO, ".cache", "references"))

RECIPE = {
    "engine": "CYCLES",
    "device": "CPU",
    "view_transform": "Standard",
    "look": "None",
    "dither_intensity": 0.0,
    "use_denoising": False,
    "use_adaptive_sampling": False,
    "sample_clamp_direct": 0.0,
    "sample_clamp_indirect": 0.0,
    "blur_glossy": 0.0,
    "caustics_reflective": True,
    "caustics_refractive": True,
    "max_bounces": 12,
    "diffuse_bounces": 12,
    "glossy_bounces": 12,
    "transmission_bounces": 12,
    "transparent_max_bounces": 12,
    "volume_bounces": 0,
    "pixel_filter_type": "BLACKMAN_HARRIS",
    "filter_width": 1.5,   # Blender's default, as render.filter_size that Kaustika samples
    "use_animated_seed": False,
    "threads": 2,
    "version": 1,   # bump to invalidate every cached reference
}


def scenes_dir() -> str:
    return os.environ.get("KAUSTIKA_SCENES_DIR", os.path.join(REPO, "scenes"))


def blend_path(scene: str) -> str:
    return os.path.join(scenes_dir(), f"{scene}.blend")


def _file_hash(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def recipe_key(scene: str, samples: int, seed: int, overrides: dict | None = None) -> str:
    import bpy
    payload = {"recipe": RECIPE, "samples": int(samples), "seed": int(seed),
               "overrides": overrides or {}, "blend": _file_hash(blend_path(scene)),
               "bpy": bpy.app.version_string}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def apply_recipe(scene, samples: int, seed: int, overrides: dict | None = None) -> None:
    """Set the Cycles recipe on a bpy Scene (in place)."""
    r = dict(RECIPE, **(overrides or {}))
    scene.render.engine = "CYCLES"
    scene.render.dither_intensity = r["dither_intensity"]
    scene.render.threads_mode = "FIXED"
    scene.render.threads = r["threads"]
    scene.view_settings.view_transform = r["view_transform"]
    scene.view_settings.look = r["look"]
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    c = scene.cycles
    c.device = r["device"]
    c.samples = int(samples)
    c.seed = int(seed)
    for key in ("use_denoising", "use_adaptive_sampling", "sample_clamp_direct",
                "sample_clamp_indirect", "blur_glossy", "caustics_reflective",
                "caustics_refractive", "max_bounces", "diffuse_bounces", "glossy_bounces",
                "transmission_bounces", "transparent_max_bounces", "volume_bounces",
                "pixel_filter_type", "filter_width", "use_animated_seed"):
        setattr(c, key, r[key])
    for vl in scene.view_layers:
        if hasattr(vl, "cycles"):
            vl.cycles.use_denoising = False


def read_exr(path: str) -> np.ndarray:
    """RGBA float32, row 0 at the top (as the file stores it)."""
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise OSError(f"cannot open {path}: {oiio.geterror()}")
    try:
        spec = inp.spec()
        pix = inp.read_image(0, 0, 0, spec.nchannels, "float")
    finally:
        inp.close()
    pix = np.asarray(pix, np.float32).reshape(spec.height, spec.width, spec.nchannels)
    if spec.nchannels == 3:
        pix = np.concatenate([pix, np.ones_like(pix[..., :1])], axis=-1)
    return pix[..., :4]


def render_cycles_local(scene_name: str, out_path: str, samples: int, seed: int,
                        overrides: dict | None = None, resolution: tuple | None = None) -> np.ndarray:
    """Open the .blend, apply the recipe and render with Blender's pipeline to ``out_path``."""
    import bpy
    bpy.ops.wm.open_mainfile(filepath=blend_path(scene_name), load_ui=False)
    scene = bpy.context.scene
    apply_recipe(scene, samples, seed, overrides)
    if resolution is not None:
        scene.render.resolution_x, scene.render.resolution_y = resolution
        scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    scene.render.image_settings.exr_codec = "ZIP"
    scene.render.filepath = out_path
    scene.render.use_file_extension = False
    os.makedirs(os.path.dirname(out_path) or ".", exist_ok=True)
    bpy.ops.render.render(write_still=True)
    if not os.path.exists(out_path):
        raise RuntimeError(f"Cycles did not write {out_path}")
    return read_exr(out_path)


def cycles_reference(scene: str, samples: int, seed: int = 0,
                     overrides: dict | None = None) -> np.ndarray:
    """The cached Cycles reference image for ``scene`` (renders it on a cache miss)."""
    key = recipe_key(scene, samples, seed, overrides)
    path = os.path.join(CACHE, f"{scene}-{key}.exr")
    if not os.path.exists(path):
        # Test processes of one run that want the same reference wait for the first to make
        # it (tests/file_lock.py); the image appears whole, under its name, or not at all.
        with file_lock(path + ".lock"):
            if not os.path.exists(path):
                tmp = f"{path}.{os.getpid()}.tmp.exr"
                render_cycles_local(scene, tmp, samples, seed, overrides)
                os.replace(tmp, path)
    return read_exr(path)
