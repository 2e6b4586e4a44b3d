# Kaustika preset "Caustics": caustics and light seen through glass and mirrors (SDS
# paths).  VCM merges where connections cannot reach (BENCHMARKS.md section 7: on the
# Cornell box with a glass and a mirror ball vcm beat Cycles, bpt and sppm at equal time);
# long specular chains need more bounces.
import bpy
kaustika = bpy.context.scene.kaustika

kaustika.algorithm = 'vcm'
kaustika.passes = 1024
kaustika.time_limit = 0.0
kaustika.max_depth = 16
kaustika.viewport_passes = 64
