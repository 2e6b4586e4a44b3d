"""Shared pytest configuration.  No bpy here: tests/core must run without Blender."""
import os

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
