"""The "Kaustika" panel in Render Properties, generated from the settings table.

Settings whose ``Setting.panel`` is "sampling" (the first group) are drawn in the main
panel; every other group gets its own sub-panel, created at register time, so a setting
added to :data:`core.settings.SETTINGS` shows up without editing this file.  The main
panel ends with the "Measure accuracy vs. time" button (``ui/operators.py``); its header
holds the presets (``ui/presets.py``).

Only the settings the chosen algorithm reads are shown (ALGORITHM_SETTINGS; a sub-panel
with none of them is hidden).  With ``auto`` the panel says what auto chose in this scene's
last render (F12 or viewport) and shows that algorithm's settings; before any render, those
of every algorithm auto can choose.
"""
from __future__ import annotations

import bpy

from ..core.settings import SETTINGS
from ..engine.properties import ENGINE_ID

MAIN_GROUP = "sampling"
# Settings drawn in the view layer's Passes panel (VIEWLAYER_PT_kaustika_passes), not in a
# Render Properties sub-panel.
PASSES_GROUP = "passes"

# The settings that only some algorithms read, per algorithm.  Measured, not assumed:
# tests/blender/test_ui.py renders with every algorithm, records which settings it reads,
# and compares.  A setting in no list here is read by every algorithm (or by none: the
# viewport, performance and farm settings) and is always shown.
_PHOTON_MAPPING = ("light_samples", "global_photons", "caustic_photons", "aim_caustic_photons",
                   "visibility_culling", "photons_per_estimate", "max_radius", "final_gather_rays",
                   "irradiance_cache", "cache_accuracy", "precompute_radiance", "photon_max_depth")
_PROGRESSIVE = ("photons_per_pass", "alpha", "initial_radius", "photon_max_depth")
_CONNECTING = ("light_paths", "mis_heuristic")
_MERGING = _CONNECTING + ("radius_factor", "vcm_alpha")
ALGORITHM_SETTINGS = {
    "pt": ("samples_per_pass",),
    "pm": ("samples_per_pass",) + _PHOTON_MAPPING,
    "sppm": _PROGRESSIVE, "ppm": ("samples_per_pass",) + _PROGRESSIVE, "pppm": _PROGRESSIVE,
    "bpt": _CONNECTING, "lt": _CONNECTING,
    "vcm": _MERGING, "bpm": _MERGING,
}
ALGORITHM_DEPENDENT = frozenset(name for names in ALGORITHM_SETTINGS.values() for name in names)
# What core.analysis.choose_algorithm can pick.
AUTO_CANDIDATES = ("pt", "pm", "sppm")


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
        return _kaustika_active(context)


def _kaustika_active(context) -> bool:
    return context.engine == ENGINE_ID and getattr(context.scene, "kaustika", None) is not None


def shown_algorithms(scene) -> tuple[tuple[str, ...], dict | None]:
    """The algorithms whose settings the panels show, and auto's last choice (or None)."""
    from ..engine.status import auto_choice
    algorithm = scene.kaustika.algorithm
    if algorithm != "auto":
        return (algorithm,), None
    choice = auto_choice(scene.name)
    if choice:
        return (choice["algorithm"],), choice
    return AUTO_CANDIDATES, None


def visible_settings(names, algorithms) -> list[str]:
    used = {name for algorithm in algorithms for name in ALGORITHM_SETTINGS.get(algorithm, ())}
    return [name for name in names if name not in ALGORITHM_DEPENDENT or name in used]


def _draw_settings(layout, scene, group):
    layout.use_property_split = True
    layout.use_property_decorate = False
    col = layout.column()
    algorithms, _ = shown_algorithms(scene)
    for name in visible_settings(groups().get(group, []), algorithms):
        col.prop(scene.kaustika, name)
        if name == "algorithm" and scene.kaustika.algorithm == "auto":
            _draw_auto_choice(col, scene)


def _draw_auto_choice(layout, scene):
    _, choice = shown_algorithms(scene)
    if choice is None:
        layout.label(text="Auto: chosen when the render starts", icon="INFO")
        return
    layout.label(text=f"Auto chose {choice['algorithm']}", icon="INFO")
    layout.label(text=choice.get("reason", ""))


class RENDER_PT_kaustika(KaustikaButtonsPanel, bpy.types.Panel):
    bl_label = "Kaustika"

    def draw_header_preset(self, context):
        from .presets import RENDER_PT_kaustika_presets
        RENDER_PT_kaustika_presets.draw_panel_header(self.layout)

    def draw(self, context):
        _draw_settings(self.layout, context.scene, MAIN_GROUP)
        from . import operators
        operators.draw_report_controls(self.layout)


def pass_toggles(view_layer, scene=None) -> list[tuple[object, str, str]]:
    """(owner, property, label) of the view layer's pass toggles for the passes Kaustika
    writes (engine.passes); Denoising Data is Cycles' toggle, where the Cycles add-on is on;
    the lighting passes, and with ``scene`` its Caustics setting (Kaustika's own pass)."""
    from ..core.light_passes import LIGHT_PASSES, VOLUME_PASSES
    from ..engine.passes import DATA_PASSES
    out = [(view_layer, "use_pass_combined", "Combined")]
    out += [(view_layer, prop, name) for prop, name, _, _ in DATA_PASSES]
    cycles = getattr(view_layer, "cycles", None)
    if cycles is not None and hasattr(cycles, "denoising_store_passes"):
        out.append((cycles, "denoising_store_passes", "Denoising Data"))
    out += [(view_layer, prop, name) for name, prop in LIGHT_PASSES]
    if cycles is not None:
        out += [(cycles, prop, name) for name, prop in VOLUME_PASSES if hasattr(cycles, prop)]
    if scene is not None and getattr(scene, "kaustika", None) is not None:
        out.append((scene.kaustika, "caustics_pass", "Caustics"))
    return out


class VIEWLAYER_PT_kaustika_passes(bpy.types.Panel):
    """View Layer Properties > Passes: Blender's own Passes panels list only EEVEE's and
    Workbench's engines."""
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "view_layer"
    bl_label = "Passes"
    COMPAT_ENGINES = {ENGINE_ID}

    @classmethod
    def poll(cls, context):
        return _kaustika_active(context)

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        col = layout.column(heading="Include", align=True)
        for owner, prop, label in pass_toggles(context.view_layer, context.scene):
            col.prop(owner, prop, text=label)
        layout.label(text="Lighting passes: every algorithm; AO, Shadow, Cryptomatte and AOVs "
                          "are not rendered yet", icon="INFO")


def _make_subpanel(group: str, names: list[str]):
    def draw(self, context):
        _draw_settings(self.layout, context.scene, group)

    @classmethod
    def poll(cls, context):
        # Hidden when the chosen algorithm reads none of the group's settings.
        return (_kaustika_active(context)
                and bool(visible_settings(groups().get(group, []), shown_algorithms(context.scene)[0])))

    return type(f"RENDER_PT_kaustika_{group}", (KaustikaButtonsPanel, bpy.types.Panel), {
        "bl_label": _title(group),
        "bl_parent_id": "RENDER_PT_kaustika",
        "bl_options": {"DEFAULT_CLOSED"},
        "draw": draw,
        "poll": poll,
    })


_registered: list = []


def register():
    from . import operators, presets
    operators.register()   # the panel's "Measure accuracy vs. time" button
    presets.register()     # the presets popover in its header
    _registered.clear()
    classes = [RENDER_PT_kaustika, VIEWLAYER_PT_kaustika_passes]
    for group, names in groups().items():
        if group not in (MAIN_GROUP, PASSES_GROUP) and names:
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
    from . import operators, presets
    presets.unregister()
    operators.unregister()
