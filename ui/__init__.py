"""Blender properties generated from core.settings and the Render Properties panels."""
