"""``Scene.kaustika``: a PropertyGroup generated from :data:`core.settings.SETTINGS`, and
reading / writing it as a :class:`core.settings.RenderSettings`.

Every row of the settings table becomes a Blender property with the same default, label,
tooltip and limits, so a setting added to the table appears here (and in the panel, and on
the command line's ``--set``) without touching this file.
"""
from __future__ import annotations

import bpy

from ..core.settings import SETTINGS, SETTINGS_BY_NAME, RenderSettings

# The render engine's bl_idname: what a scene's render.engine names when it renders with
# Kaustika (the engine, batch rendering and the panels' COMPAT_ENGINES).
ENGINE_ID = "KAUSTIKA"

INT32_MAX = 2**31 - 1
INT32_MIN = -(2**31)


def _int_limit(value, default):
    if value is None:
        return default
    return int(max(INT32_MIN, min(INT32_MAX, value)))


# Called with the scene whenever one of its Kaustika settings changes (engine.viewport adds
# the rendered viewport's restart when it is first used).
setting_changed_hooks: list = []


def _setting_changed(group, context):
    """Every setting's update callback.  (Assigning a Python-defined property does not tag
    the depsgraph, so view_update would not hear of it.)"""
    for hook in setting_changed_hooks:
        hook(group.id_data)


def make_property(setting):
    """The bpy.props definition for one :class:`core.settings.Setting`."""
    common = {"name": setting.label, "description": setting.description, "update": _setting_changed}
    if setting.items:
        items = [(ident, label, desc) for ident, label, desc in setting.items]
        return bpy.props.EnumProperty(items=items, default=setting.default, **common)
    if setting.kind is bool:
        return bpy.props.BoolProperty(default=bool(setting.default), **common)
    if setting.kind is int:
        lo = _int_limit(setting.minimum, INT32_MIN)
        hi = _int_limit(setting.maximum, INT32_MAX)
        soft_hi = _int_limit(setting.soft_maximum, hi)
        return bpy.props.IntProperty(default=int(setting.default), min=lo, max=hi,
                                     soft_min=lo, soft_max=min(soft_hi, hi), **common)
    if setting.kind is float:
        kw = {}
        if setting.minimum is not None:
            kw["min"] = kw["soft_min"] = float(setting.minimum)
        if setting.maximum is not None:
            kw["max"] = float(setting.maximum)
        if setting.soft_maximum is not None:
            kw["soft_max"] = float(setting.soft_maximum)
        elif setting.maximum is not None:
            kw["soft_max"] = float(setting.maximum)
        return bpy.props.FloatProperty(default=float(setting.default), precision=3, **kw, **common)
    if setting.kind is str:
        return bpy.props.StringProperty(default=str(setting.default), **common)
    raise TypeError(f"setting '{setting.name}': unsupported kind {setting.kind!r}")


def _make_group_class():
    annotations = {s.name: make_property(s) for s in SETTINGS}
    return type("KaustikaRenderSettings", (bpy.types.PropertyGroup,), {
        "__annotations__": annotations,
        "__doc__": "Kaustika render settings (generated from core.settings.SETTINGS)",
    })


KaustikaRenderSettings = None


def read_settings(scene) -> RenderSettings:
    """The validated :class:`RenderSettings` of ``scene.kaustika`` (raises SettingsError)."""
    group = scene.kaustika
    values = {}
    for s in SETTINGS:
        value = getattr(group, s.name)
        if s.kind is float:
            value = float(value)
        elif s.kind is int and not s.items:
            value = int(value)
        elif s.kind is bool:
            value = bool(value)
        values[s.name] = value
    return RenderSettings.from_mapping(values)


def set_setting(scene, name: str, value) -> None:
    """Check ``value`` against the table (Blender would silently clamp) and store it."""
    setting = SETTINGS_BY_NAME[name]
    setting.check(value)
    setattr(scene.kaustika, name, value)


def register():
    global KaustikaRenderSettings
    KaustikaRenderSettings = _make_group_class()
    bpy.utils.register_class(KaustikaRenderSettings)
    bpy.types.Scene.kaustika = bpy.props.PointerProperty(
        type=KaustikaRenderSettings, name="Kaustika", description="Kaustika render settings")


def unregister():
    global KaustikaRenderSettings
    if hasattr(bpy.types.Scene, "kaustika"):
        del bpy.types.Scene.kaustika
    if KaustikaRenderSettings is not None:
        bpy.utils.unregister_class(KaustikaRenderSettings)
        KaustikaRenderSettings = None
