"""The world's surface shader -> a constant world radiance (an environment texture is read in
engine/materials.py: world_environment)."""
from __future__ import annotations

import bpy
import numpy as np

from .materials import follow_link

def blender_before(major, minor) -> bool:
    return tuple(bpy.app.version[:2]) < (major, minor)


def _value(node, names, default, linked: list):
    """default_value of the first input called one of ``names`` (tuple for colours)."""
    if isinstance(names, str):
        names = (names,)
    for name in names:
        sock = node.inputs.get(name)
        if sock is None:
            continue
        if sock.is_linked:
            linked.append(sock.name)
        value = getattr(sock, "default_value", default)
        try:
            return tuple(float(x) for x in value)
        except TypeError:
            return float(value)
    return default


def _rgb(value):
    return tuple(float(x) for x in value[:3])


def convert_world(world, warnings: list) -> np.ndarray:
    if world is None:
        return np.zeros(3)
    tree = world.node_tree
    uses_nodes = tree is not None
    if uses_nodes and blender_before(5, 0):
        uses_nodes = bool(world.use_nodes)
    if not uses_nodes:
        return np.array(world.color[:3], np.float64)
    out = tree.get_output_node("CYCLES") or tree.get_output_node("ALL")
    if out is None:
        return np.array(world.color[:3], np.float64)
    surface = out.inputs.get("Surface")
    node = follow_link(surface) if surface is not None else None
    if node is None:
        return np.zeros(3)
    if node.type in ("BACKGROUND", "EMISSION"):
        linked: list = []
        col = _rgb(_value(node, "Color", (0.05, 0.05, 0.05, 1.0), linked))
        strength = _value(node, "Strength", 1.0, linked)
        if linked:
            warnings.append(f"World '{world.name}': linked input(s) {', '.join(linked)} of node "
                            f"'{node.name}' are not supported yet; using their unlinked values")
        return np.array(col, np.float64) * strength
    warnings.append(f"World '{world.name}': node '{node.name}' is not supported; "
                    "using the world's viewport colour")
    return np.array(world.color[:3], np.float64)
