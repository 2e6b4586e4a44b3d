# Kaustika preset "Production": the final frame.  The scene analysis picks the algorithm
# (auto), 16x the default passes, more photons per pass for the photon mappers.
import bpy
kaustika = bpy.context.scene.kaustika

kaustika.algorithm = 'auto'
kaustika.passes = 1024
kaustika.time_limit = 0.0
kaustika.max_depth = 12
kaustika.global_photons = 1000000
kaustika.caustic_photons = 1000000
kaustika.photons_per_pass = 1000000
kaustika.viewport_passes = 64
