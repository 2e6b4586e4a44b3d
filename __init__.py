"""Kaustika: a Blender render engine for caustics and hard light transport.

Only registration lives here; ``engine/`` (render engine, export, command line) and
``ui/`` (properties, panels) are imported lazily so that ``core/`` stays importable
without bpy (``import kaustika.core`` does not load Blender).
"""


def register():
    from .ui import properties, panels
    from .engine import render_engine

    properties.register()
    render_engine.register()
    panels.register()


def unregister():
    from .ui import properties, panels
    from .engine import render_engine

    panels.unregister()
    render_engine.unregister()
    properties.unregister()
