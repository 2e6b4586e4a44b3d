"""Checks of command-line input that need no Blender (so bad input fails fast and quietly).

Used by ``engine/cli.py`` before bpy is loaded and by ``engine/batch.py``.
"""
from __future__ import annotations

import os
import re

from ..core.settings import SETTINGS_BY_NAME, SettingsError

OUTPUT_EXTENSIONS = (".exr", ".png")
MAX_RESOLUTION = 65536
_BLEND_MAGICS = (b"BLENDER", b"\x1f\x8b", b"\x28\xb5\x2f\xfd")  # plain, gzip, zstd


class InputError(ValueError):
    """Bad input; the message is the one-line reason."""


def check_scene_path(path: str) -> str:
    path = os.path.abspath(path)
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    if not os.path.isfile(path):
        raise InputError(f"{path}: not a file")
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError as ex:
        raise InputError(f"{path}: cannot read: {ex.strerror or ex}") from None
    if not any(head.startswith(m) for m in _BLEND_MAGICS):
        raise InputError(f"{path}: not a .blend file")
    return path


def check_output(path: str) -> str:
    path = os.path.abspath(path)
    if os.path.splitext(path)[1].lower() not in OUTPUT_EXTENSIONS:
        raise InputError(f"{path}: output must end in .exr or .png")
    if os.path.isdir(path):
        raise InputError(f"{path}: is a directory")
    return path


def parse_resolution(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text or "")
    if not m:
        raise InputError(f"resolution {text!r}: expected WIDTHxHEIGHT, e.g. 640x480")
    w, h = int(m.group(1)), int(m.group(2))
    if not (1 <= w <= MAX_RESOLUTION and 1 <= h <= MAX_RESOLUTION):
        raise InputError(f"resolution {text!r}: width and height must be 1..{MAX_RESOLUTION}")
    return w, h


def parse_set(text: str) -> tuple[str, object]:
    """'NAME=VALUE' -> (name, checked value); SettingsError names the problem."""
    if "=" not in text:
        raise SettingsError(f"--set {text!r}: expected NAME=VALUE")
    name, value = text.split("=", 1)
    name = name.strip()
    setting = SETTINGS_BY_NAME.get(name)
    if setting is None:
        raise SettingsError(f"unknown setting '{name}' (known: {', '.join(SETTINGS_BY_NAME)})")
    parsed = setting.parse(value.strip())
    setting.check(parsed)
    return name, parsed
