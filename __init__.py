"""Kaustika: a Blender render engine for caustics and hard light transport.

Only registration lives here; ``engine/`` (render engine, export, command line) and
``ui/`` (panels, operators, presets) are imported lazily so that ``core/`` stays importable
without bpy (``import kaustika.core`` does not load Blender).
"""


def register():
    from .engine import properties, render_engine
    from .ui import panels

    properties.register()
    render_engine.register()
    panels.register()


def unregister():
    from .engine import properties, render_engine
    from .ui import panels

    panels.unregister()
    render_engine.unregister()
    properties.unregister()
