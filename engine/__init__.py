"""The Blender side: RenderEngine, depsgraph export, batch rendering and the command line."""
