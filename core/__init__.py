"""Kaustika's renderer core: scene arrays, Embree acceleration, sampling, integrators.

Nothing in this package imports bpy; Blender talks to it only through ``engine/``.
"""
