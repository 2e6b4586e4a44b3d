"""Drawing a viewport :class:`engine.viewport.Frame` with Blender's ``gpu`` module.

Kept to the few calls that need a GPU context, which the bpy module refuses in background
mode ("GPU functions for drawing are not available in background mode"): everything that
decides what is drawn lives in ``engine/viewport.py`` and is tested there.  The pattern is
the one of Blender's RenderEngine example: the display-space shader bound around
``draw_texture_2d`` applies the scene's view transform, look and exposure.
"""
from __future__ import annotations


class FrameTexture:
    """The GPU texture of the last frame drawn, uploaded again only for a newer frame."""

    def __init__(self):
        self.version = -1
        self.texture = None

    def update(self, frame):
        import gpu
        if frame.version != self.version or self.texture is None:
            pixels = gpu.types.Buffer("FLOAT", frame.width * frame.height * 4, frame.pixels)
            self.texture = gpu.types.GPUTexture((frame.width, frame.height), format="RGBA32F", data=pixels)
            self.version = frame.version
        return self.texture


def draw_frame(engine, context, scene, frame, cache: FrameTexture) -> None:
    """Draw ``frame`` over the whole region (a coarse frame is scaled up by the GPU)."""
    import gpu
    from gpu_extras.presets import draw_texture_2d
    texture = cache.update(frame)
    region = context.region
    gpu.state.blend_set("ALPHA_PREMULT")
    engine.bind_display_space_shader(scene)
    draw_texture_2d(texture, (0, 0), region.width, region.height)
    engine.unbind_display_space_shader()
    gpu.state.blend_set("NONE")
