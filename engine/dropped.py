"""What Cycles would render and Kaustika cannot yet (hair, displacement, volume objects,
motion blur): one warning per object, naming it (the export's list is de-duplicated, and
each object is checked once however often instanced)."""
from __future__ import annotations

import bpy

from .materials import follow_link
from .world import blender_before


def _output_socket_source(tree, name: str):
    """The node feeding the Cycles output's ``name`` input (Displacement, Volume), or None."""
    if tree is None:
        return None
    out = tree.get_output_node("CYCLES") or tree.get_output_node("ALL")
    sock = out.inputs.get(name) if out is not None else None
    return follow_link(sock) if sock is not None else None


def material_dropped_features(mat) -> list[str]:
    """What the material asks for beyond its surface: displacement (any method: true
    displacement moves the surface, Bump Only perturbs its normal).  Its volume is read
    (engine.volumes)."""
    if mat is None or (blender_before(5, 0) and not mat.use_nodes):
        return []
    tree = mat.node_tree
    found = []
    if _output_socket_source(tree, "Displacement") is not None:
        method = getattr(mat, "displacement_method", None) or getattr(getattr(mat, "cycles", None),
                                                                       "displacement_method", "BUMP")
        found.append(f"displacement of material '{mat.name}' (method {method}) is not supported; "
                     "rendering the undisplaced surface")
    return found


def hair_systems(ob) -> list[str]:
    """Names of the object's particle systems rendered as hair strands (Cycles' curves)."""
    return [ps.name for ps in getattr(ob, "particle_systems", ())
            if ps.settings.type == "HAIR" and ps.settings.render_type == "PATH"]


def is_animated(ob) -> bool:
    """The object or one of its parents has an action or drivers (it may move in the frame)."""
    seen = 0
    while ob is not None and seen < 64:
        ad = getattr(ob, "animation_data", None)
        if ad is not None and (ad.action is not None or len(ad.drivers)):
            return True
        ob, seen = ob.parent, seen + 1
    return False


class DroppedFeatures:
    """Warns, once per object and naming it, of hair, displacement, volumes and motion blur
    (material checks cached per material)."""

    def __init__(self, scene, warnings: list):
        self.warnings = warnings
        self.motion_blur = bool(getattr(scene.render, "use_motion_blur", False))
        self.scene_name = scene.name
        self.seen: set = set()
        self.materials: dict = {}
        self.moving = 0

    def _warn(self, ob, what: str):
        self.warnings.append(f"Object '{ob.name}': {what}")

    def check(self, ob, slots=(), geometry=False):
        """For every instance's object, exported (``geometry``: a mesh, with its material
        ``slots``) or not; each object is looked at once as either."""
        original = ob.original or ob
        key = (original.as_pointer(), geometry)
        if key in self.seen:
            return
        self.seen.add(key)
        if isinstance(ob.data, bpy.types.Curves):
            self._warn(ob, "hair curves are not supported; skipped")
        elif isinstance(ob.data, bpy.types.Volume):
            self._warn(ob, "volume objects are not supported; skipped")
        for name in hair_systems(ob):
            self._warn(ob, f"hair particle system '{name}' is not supported; rendering the emitter only")
        for mat in slots:
            if mat is None:
                continue
            if mat.as_pointer() not in self.materials:
                self.materials[mat.as_pointer()] = material_dropped_features(mat)
            for what in self.materials[mat.as_pointer()]:
                self._warn(ob, what)
        if geometry and self.motion_blur and is_animated(original):
            self.moving += 1
            self._warn(ob, "motion blur is not supported; rendering it at the frame's time")

    def finish(self, camera_ob=None):
        """Motion blur on: the animated camera, or with nothing found to move (deformation,
        simulations, ...) one warning for the scene."""
        if not self.motion_blur:
            return
        if camera_ob is not None and is_animated(camera_ob.original or camera_ob):
            self.warnings.append(f"Camera '{camera_ob.name}': motion blur is not supported; "
                                 "rendering from the frame's camera position")
        elif self.moving == 0:
            self.warnings.append(f"Scene '{self.scene_name}': motion blur is not supported; "
                                 "rendering the frame's time")
