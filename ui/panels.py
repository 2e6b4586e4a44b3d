"""The "Kaustika" panel in Render Properties, generated from the settings table.

Settings whose ``Setting.panel`` is "sampling" (the first group) are drawn in the main
panel; every other group gets its own sub-panel, created at register time, so a setting
added to :data:`core.settings.SETTINGS` shows up without editing this file.  The main
panel ends with the "Measure accuracy vs. time" button (``ui/operators.py``).
"""
from __future__ import annotations

import bpy

from ..core.settings import SETTINGS

ENGINE_ID = "KAUSTIKA"
MAIN_GROUP = "sampling"


def groups() -> dict[str, list[str]]:
    """Panel name -> setting names, in table order (main group first)."""
    out: dict[str, list[str]] = {MAIN_GROUP: []}
    for s in SETTINGS:
        out.setdefault(s.panel or MAIN_GROUP, []).append(s.name)
    return out


def _title(group: str) -> str:
    return group.replace("_", " ").title()


class KaustikaButtonsPanel:
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "render"
    COMPAT_ENGINES = {ENGINE_ID}

    @classmethod
    def poll(cls, context):
        return context.engine in cls.COMPAT_ENGINES and getattr(context.scene, "kaustika", None) is not None


def _draw_settings(layout, props, names):
    layout.use_property_split = True
    layout.use_property_decorate = False
    col = layout.column()
    for name in names:
        col.prop(props, name)


class RENDER_PT_kaustika(KaustikaButtonsPanel, bpy.types.Panel):
    bl_label = "Kaustika"

    def draw(self, context):
        _draw_settings(self.layout, context.scene.kaustika, groups()[MAIN_GROUP])
        from . import operators
        operators.draw_report_controls(self.layout)


def _make_subpanel(group: str, names: list[str]):
    def draw(self, context):
        _draw_settings(self.layout, context.scene.kaustika, groups().get(group, []))

    return type(f"RENDER_PT_kaustika_{group}", (KaustikaButtonsPanel, bpy.types.Panel), {
        "bl_label": _title(group),
        "bl_parent_id": "RENDER_PT_kaustika",
        "bl_options": {"DEFAULT_CLOSED"},
        "draw": draw,
    })


_registered: list = []


def register():
    from . import operators
    operators.register()   # the panel's "Measure accuracy vs. time" button
    _registered.clear()
    classes = [RENDER_PT_kaustika]
    for group, names in groups().items():
        if group != MAIN_GROUP and names:
            classes.append(_make_subpanel(group, names))
    for cls in classes:
        bpy.utils.register_class(cls)
        _registered.append(cls)


def unregister():
    for cls in reversed(_registered):
        try:
            bpy.utils.unregister_class(cls)
        except RuntimeError:
            pass
    _registered.clear()
    from . import operators
    operators.unregister()
