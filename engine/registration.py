"""What the engine package registers with Blender: its settings (``Scene.kaustika``,
engine.properties) and the render engine class with its handlers (engine.render_engine).

The add-on's root registers these and then ui/'s panels, operators and presets; a headless
process (engine.batch: the command line, tests, benchmarks) registers these alone, which is
all a render needs.  Neither imports upwards: the root calls down into engine/ and ui/.
"""
from __future__ import annotations


def register() -> None:
    from . import properties, render_engine
    properties.register()
    render_engine.register()


def unregister() -> None:
    from . import properties, render_engine
    render_engine.unregister()
    properties.unregister()
