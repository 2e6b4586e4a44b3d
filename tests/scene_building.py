"""Small Blender files built in code, for the tests in tests/blender that need a scene of
their own (the bundled scenes come from scenes/build.py)."""
from __future__ import annotations


def empty_file_with_camera(bpy, location=(0.0, 0.0, 0.0), rotation=(0.0, 0.0, 0.0)):
    """Blender's empty file with one camera "Cam" at ``location`` / ``rotation`` (Euler,
    radians) as the scene's camera; returns the scene."""
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location, cam.rotation_euler = location, rotation
    scene.collection.objects.link(cam)
    scene.camera = cam
    return scene
