"""Denoising with the Intel Open Image Denoise library that Blender itself ships.

Route chosen by measurement (issue 18 item 4; figures in the commit that added this file):
  * pyoidn 2.5.1.0 wheels: 87.6 MB (linux x86_64), 53.2 MB (win_amd64), macOS x86_64 only,
    none for macOS arm64: not every platform the extension supports, and a tenth of the
    download for one feature;
  * Blender's compositor Denoise node: runs the same OIDN and works headless, also from
    inside a RenderEngine.render in background mode (measured: a random 32^2 image, std
    0.288 -> 0.036); but it needs a scene of its own with a compositor node tree (built
    differently before and after Blender 5.0's compositor node groups), the image copied
    into a datablock, a nested bpy.ops.render.render, and the result saved to a file to be
    read back (a Render Result's pixels are not readable from Python); and in interactive
    Blender RenderEngine.render runs on the render job's thread, where operators must not
    be called;
  * Blender's own OIDN library, through ctypes (this module): nothing to bundle, the same
    library Cycles denoises with (OIDN 2.x, CPU device), on every platform Blender builds it
    for, called in-process on numpy buffers.
OIDN's ``RT`` filter is its path-tracing denoiser; it takes the noisy HDR colour and, as
guides, the first diffuse-like surface's albedo and normal (core.aovs' Denoising Albedo /
Normal, Cycles' definitions), ``cleanAux`` because they come noise-free enough from their
own rays.  Where the library is missing the image is left as it is and the reason is given.
"""
from __future__ import annotations

import ctypes
import os
import re

import numpy as np

_NAME = re.compile(r"^(lib)?OpenImageDenoise(\.\d+)*\.(so|dll|dylib)(\.\d+)*$")
# Where Blender keeps its shared libraries, relative to its version folder's parent:
# Linux (and the bpy module) lib/, Windows blender.shared/, macOS Contents/Resources/lib.
_LIB_DIRS = ("lib", "blender.shared", ".")

OIDN_DEVICE_TYPE_CPU = 1
OIDN_FORMAT_FLOAT3 = 3
OIDN_ERROR_NONE = 0


class DenoiserUnavailable(RuntimeError):
    """OIDN could not be loaded or refused the image; the message says why."""


def _candidates(start: str):
    """OIDN library files in Blender's library folders above ``start`` (a path inside the
    Blender installation, e.g. bpy's own file)."""
    here = os.path.dirname(os.path.abspath(start))
    seen = set()
    for _ in range(6):
        for sub in _LIB_DIRS:
            folder = os.path.normpath(os.path.join(here, sub))
            if folder in seen or not os.path.isdir(folder):
                continue
            seen.add(folder)
            names = sorted((n for n in os.listdir(folder) if _NAME.match(n)), key=len)
            for name in names:
                yield os.path.join(folder, name)
        parent = os.path.dirname(here)
        if parent == here:
            break
        here = parent


_library = None


def library():
    """Blender's OIDN as a ctypes library (loaded once); raises DenoiserUnavailable."""
    global _library
    if _library is not None:
        return _library
    import bpy
    tried = []
    for path in _candidates(bpy.__file__):
        try:
            lib = ctypes.CDLL(path)
        except OSError as ex:
            tried.append(f"{path}: {ex}")
            continue
        _declare(lib)
        _library = lib
        return lib
    own = _in_executable()
    if own is not None:
        _declare(own)
        _library = own
        return own
    raise DenoiserUnavailable("Open Image Denoise was not found in this Blender"
                              + (f" ({'; '.join(tried)})" if tried else ""))


def _in_executable():
    """The running program, when it links OIDN in and exports its symbols (POSIX), else None."""
    if os.name != "posix":
        return None
    try:
        own = ctypes.CDLL(None)
    except OSError:
        return None
    return own if hasattr(own, "oidnNewDevice") and hasattr(own, "oidnSetSharedFilterImage") else None


def _declare(lib) -> None:
    p, c, z = ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t
    lib.oidnNewDevice.restype = p
    lib.oidnNewDevice.argtypes = [ctypes.c_int]
    lib.oidnCommitDevice.argtypes = [p]
    lib.oidnReleaseDevice.argtypes = [p]
    lib.oidnGetDeviceError.restype = ctypes.c_int
    lib.oidnGetDeviceError.argtypes = [p, ctypes.POINTER(c)]
    lib.oidnNewFilter.restype = p
    lib.oidnNewFilter.argtypes = [p, c]
    lib.oidnSetSharedFilterImage.argtypes = [p, c, p, ctypes.c_int, z, z, z, z, z]
    lib.oidnSetFilterBool.argtypes = [p, c, ctypes.c_bool]
    lib.oidnCommitFilter.argtypes = [p]
    lib.oidnExecuteFilter.argtypes = [p]
    lib.oidnReleaseFilter.argtypes = [p]


def _check(lib, device) -> None:
    message = ctypes.c_char_p()
    code = lib.oidnGetDeviceError(device, ctypes.byref(message))
    if code != OIDN_ERROR_NONE:
        text = message.value.decode("utf-8", "replace") if message.value else f"error {code}"
        raise DenoiserUnavailable(f"Open Image Denoise: {text}")


def denoise(color: np.ndarray, albedo: np.ndarray | None = None, normal: np.ndarray | None = None) -> np.ndarray:
    """The denoised (h, w, 3+) HDR image (extra channels, e.g. alpha, are kept), guided by
    (h, w, 3) albedo and normal if given (both or albedo alone, as OIDN accepts)."""
    lib = library()
    img = np.asarray(color, np.float32)
    h, w = img.shape[:2]
    inputs = {"color": img[..., :3], "albedo": None if albedo is None else albedo[..., :3],
              "normal": None if albedo is None or normal is None else normal[..., :3]}
    for name, values in inputs.items():
        bad = 0 if values is None else int(np.count_nonzero(~np.isfinite(values)))
        if bad:   # the film and the data passes never hold any: refuse rather than hide them
            raise DenoiserUnavailable(f"the {name} image to denoise holds {bad} non-finite values")
    buffers = {"color": np.ascontiguousarray(inputs["color"])}
    if inputs["albedo"] is not None:
        buffers["albedo"] = np.ascontiguousarray(np.clip(inputs["albedo"], 0.0, 1.0), np.float32)
    if inputs["normal"] is not None:
        buffers["normal"] = np.ascontiguousarray(np.clip(inputs["normal"], -1.0, 1.0), np.float32)
    out = np.empty((h, w, 3), np.float32)
    device = lib.oidnNewDevice(OIDN_DEVICE_TYPE_CPU)
    if not device:
        raise DenoiserUnavailable("Open Image Denoise could not create a CPU device")
    try:
        lib.oidnCommitDevice(device)
        _check(lib, device)
        flt = lib.oidnNewFilter(device, b"RT")
        _check(lib, device)
        try:
            for name, buf in list(buffers.items()) + [("output", out)]:
                lib.oidnSetSharedFilterImage(flt, name.encode(), buf.ctypes.data, OIDN_FORMAT_FLOAT3,
                                             w, h, 0, 12, 12 * w)
            lib.oidnSetFilterBool(flt, b"hdr", True)
            if "albedo" in buffers:
                lib.oidnSetFilterBool(flt, b"cleanAux", True)
            lib.oidnCommitFilter(flt)
            lib.oidnExecuteFilter(flt)
            _check(lib, device)
        finally:
            lib.oidnReleaseFilter(flt)
    finally:
        lib.oidnReleaseDevice(device)
    bad = int(out.size - np.count_nonzero(np.isfinite(out)))
    if bad:
        raise DenoiserUnavailable(f"Open Image Denoise returned {bad} non-finite values")
    result = img.copy()
    result[..., :3] = np.maximum(out, 0.0)     # OIDN's HDR filter may undershoot to below 0
    return result
