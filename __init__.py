"""Kaustika: a Blender render engine for caustics and hard light transport.

Only registration lives here; ``engine/`` (render engine, export, command line) and
``ui/`` (panels, operators, presets) are imported lazily so that ``core/`` stays importable
without bpy (``import kaustika.core`` does not load Blender).
"""


def register():
    from .engine import registration
    from .ui import panels

    registration.register()      # the settings and the render engine (engine/registration.py)
    panels.register()            # panels, operators, presets


def unregister():
    from .engine import registration
    from .ui import panels

    panels.unregister()
    registration.unregister()
