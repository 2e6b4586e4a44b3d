"""Kaustika presets through Blender's preset system (the popover in the Kaustika panel's
header, as Cycles' sampling presets).

The bundled presets (``presets/kaustika/*.py`` in the add-on: Preview, Production,
Caustics) are read from the add-on's own folder, so nothing is written into the user's
configuration on install; the presets a user adds with "+" (``AddPresetBase``) go to the
user's ``scripts/presets/kaustika`` as usual and are listed after them.  Applying a preset
first resets every setting it may hold to the default (``reset_cb``), so a bundled preset
names only what it changes and gives the same settings whatever was set before.
"""
from __future__ import annotations

import os

import bpy
from bl_operators.presets import AddPresetBase
from bl_ui.utils import PresetPanel

from ..core.settings import SETTINGS

PRESET_SUBDIR = "kaustika"
BUNDLED_PRESETS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                               "presets", PRESET_SUBDIR)
# Settings that describe the machine or the farm job, not the quality of the render.
NOT_IN_PRESETS = {"seed", "processes", "part_count", "part_index"}


def preset_setting_names() -> list[str]:
    return [s.name for s in SETTINGS if s.name not in NOT_IN_PRESETS]


def preset_dirs() -> list[str]:
    return [BUNDLED_PRESETS] + [d for d in bpy.utils.preset_paths(PRESET_SUBDIR) if d != BUNDLED_PRESETS]


def reset_preset_settings(scene) -> None:
    props = scene.kaustika
    names = set(preset_setting_names())
    for s in SETTINGS:
        if s.name in names and getattr(props, s.name) != s.default:
            setattr(props, s.name, s.default)


class RENDER_PT_kaustika_presets(PresetPanel, bpy.types.Panel):
    bl_label = "Kaustika Presets"
    preset_subdir = PRESET_SUBDIR
    preset_operator = "script.execute_preset"
    preset_add_operator = "kaustika.preset_add"

    def draw(self, context):
        layout = self.layout
        layout.emboss = "PULLDOWN_MENU"
        layout.operator_context = "EXEC_DEFAULT"
        self.path_menu(preset_dirs(), self.preset_operator,
                       filter_ext=lambda ext: ext.lower() == ".py",
                       add_operator=self.preset_add_operator,
                       display_name=lambda name: bpy.path.display_name(name, title_case=False))

    @classmethod
    def reset_cb(cls, context, filepath):
        # Called by script.execute_preset before it runs the preset file.
        reset_preset_settings(context.scene)


class KAUSTIKA_OT_preset_add(AddPresetBase, bpy.types.Operator):
    """Add or remove a Kaustika preset"""
    bl_idname = "kaustika.preset_add"
    bl_label = "Add Kaustika Preset"
    preset_menu = "RENDER_PT_kaustika_presets"
    preset_subdir = PRESET_SUBDIR
    preset_defines = ["kaustika = bpy.context.scene.kaustika"]
    preset_values = [f"kaustika.{name}" for name in preset_setting_names()]


CLASSES = (RENDER_PT_kaustika_presets, KAUSTIKA_OT_preset_add)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
