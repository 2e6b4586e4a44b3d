# Kaustika preset "Preview": a quick look while setting up a scene.  Path tracing, no
# photon set-up, few passes and bounces.  Settings not named here are reset to their
# defaults first (ui/presets.py), so a preset always gives the same render.
import bpy
kaustika = bpy.context.scene.kaustika

kaustika.algorithm = 'pt'
kaustika.passes = 16
kaustika.time_limit = 0.0
kaustika.max_depth = 6
kaustika.viewport_passes = 8
