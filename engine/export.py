"""Evaluated depsgraph -> :class:`core.scene.Scene` (numpy arrays, world space).

Meshes go through ``loop_triangles`` and ``foreach_get`` straight into numpy; each distinct
evaluated mesh (per material-slot list) is read once, whichever way it is instanced (linked
duplicates, collection instances, geometry nodes, particles: depsgraph.object_instances),
and all of its instances are written into the world-space arrays by one compiled loop
(place_instances).  Light, world and material conversions follow
Blender's units as measured against Cycles (see the docstring of ``core/scene.py``).

Everything Kaustika cannot represent yet is reported in ``Scene.warnings`` (one warning
per material / light / world, naming it) instead of silently rendering something else.
"""
from __future__ import annotations

import math
import time

import bpy
import numpy as np

from ..core.budget import check_export_memory
from ..core.scene import (AREA_ELLIPSE, AREA_RECTANGLE, LIGHT_AREA, LIGHT_POINT, LIGHT_SPOT,
                          LIGHT_SUN, Camera, Geometry, Instances, Lights, Materials, Scene)

# engine.test_break() is polled every TEST_BREAK_EVERY instances and after every mesh
# conversion (to_mesh + loop_triangles + foreach_get, the export's costly step), so the work
# between two polls is one mesh or 64 instance records; one huge mesh is not interruptible.
TEST_BREAK_EVERY = 64


class ExportError(RuntimeError):
    """The scene cannot be rendered (no camera, unsupported camera type, ...)."""


class ExportCancelled(RuntimeError):
    """engine.test_break() turned true during the export."""


def _blender_before(major, minor) -> bool:
    return tuple(bpy.app.version[:2]) < (major, minor)


# --------------------------------------------------------------------------- materials
# Shader node trees are read in engine/materials.py; the names stay importable from here.
from .materials import (DEFAULT_MATERIAL_NAME, GREY, MaterialTable, convert_material,  # noqa: E402,F401
                        convert_shader_node, diffuse_row as _diffuse_row, follow_link as _follow_link,
                        world_environment)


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


# --------------------------------------------------------------------------- meshes

def mesh_arrays(me) -> dict:
    """Local-space per-corner triangle arrays of a Mesh, with numpy foreach_get only."""
    nv, nl = len(me.vertices), len(me.loops)
    nt = len(me.loop_triangles)
    co = np.empty(nv * 3, np.float32)
    me.vertices.foreach_get("co", co)
    tri_v = np.empty(nt * 3, np.int32)
    me.loop_triangles.foreach_get("vertices", tri_v)
    tri_l = np.empty(nt * 3, np.int32)
    me.loop_triangles.foreach_get("loops", tri_l)
    mat_idx = np.empty(nt, np.int32)
    me.loop_triangles.foreach_get("material_index", mat_idx)
    normals = np.empty(nl * 3, np.float32)
    if hasattr(me, "corner_normals"):
        me.corner_normals.foreach_get("vector", normals)
    else:  # Blender < 4.1 (not supported by the manifest, kept for robustness)
        me.calc_normals_split()
        me.loops.foreach_get("normal", normals)
    uv_layer = me.uv_layers.active
    if uv_layer is not None and nl:
        uv = np.empty(nl * 2, np.float32)
        uv_layer.uv.foreach_get("vector", uv)
        uvs = uv.reshape(nl, 2)[tri_l].reshape(nt, 3, 2)
    else:
        uvs = np.zeros((nt, 3, 2), np.float32)
    co = co.reshape(nv, 3)
    return {
        "vertices": co[tri_v].reshape(nt, 3, 3).astype(np.float64),
        "normals": normals.reshape(nl, 3)[tri_l].reshape(nt, 3, 3).astype(np.float64),
        "uvs": uvs,
        "material_index": mat_idx,
        "uv_mapped": uv_layer is not None,
    }


def place_instances(entries: list, check_break=lambda: None) -> Geometry:
    """World-space Geometry of every instance of every mesh: ``entries`` holds per mesh its
    local arrays (mesh_arrays), its triangles' global material ids and its instances as
    [(4x4 matrix, pass_index), ...].  Each mesh was read once; the world-space arrays are
    allocated once at their final size and its instances are written straight into them by
    one compiled loop (core.geometry_kernels.place_instances: points by the matrix, normals
    by its inverse transpose, mirrored instances' winding flipped), without float64 or
    per-mesh intermediates to concatenate."""
    from ..core import geometry_kernels      # numba: loaded with the first render, not at registration
    counts = [len(e["material"]) * len(e["instances"]) for e in entries]
    total = int(sum(counts))
    geometry = Geometry(vertices=np.empty((total, 3, 3), np.float32), normals=np.empty((total, 3, 3), np.float32),
                        uvs=np.empty((total, 3, 2), np.float32), material=np.empty(total, np.int32),
                        object_index=np.empty(total, np.int32), uv_mapped=np.empty(total, bool))
    at = 0
    shared: list = []              # the meshes placed more than once, for core.embree
    for entry, count in zip(entries, counts):
        local, placed = entry["local"], entry["instances"]
        matrices = np.stack([m for m, _ in placed])
        linear = matrices[:, :3, :3]
        mirrored = np.linalg.det(linear) < 0
        rows = slice(at, at + count)
        geometry_kernels.place_instances(local["vertices"], local["normals"], local["uvs"], matrices,
                                         np.linalg.inv(linear), mirrored,
                                         geometry.vertices[rows], geometry.normals[rows], geometry.uvs[rows])
        triangles = len(entry["material"])
        if len(placed) > 1:
            shared.append((local["vertices"].astype(np.float32),          # float32 positions, exactly
                           at + triangles * np.arange(len(placed), dtype=np.int64), matrices, mirrored))
        geometry.material[rows].reshape(len(placed), triangles)[:] = entry["material"]
        geometry.object_index[rows].reshape(len(placed), triangles)[:] = \
            np.array([index for _, index in placed], np.int32)[:, None]
        geometry.uv_mapped[rows] = bool(local.get("uv_mapped", True))
        at += count
        check_break()
    if shared:
        geometry.instances = Instances(
            local=[corners for corners, _, _, _ in shared],
            mesh=np.concatenate([np.full(len(first), m, np.int32) for m, (_, first, _, _) in enumerate(shared)]),
            first_row=np.concatenate([first for _, first, _, _ in shared]),
            to_world=np.concatenate([matrices for _, _, matrices, _ in shared]),
            mirrored=np.concatenate([mirrored for _, _, _, mirrored in shared]))
    return geometry


# --------------------------------------------------------------------------- lights

def _light_strength(light) -> np.ndarray:
    rgb = np.array(light.color[:3], np.float64) * float(light.energy)
    exposure = getattr(light, "exposure", None)
    if exposure:
        rgb *= 2.0 ** float(exposure)
    if getattr(light, "use_temperature", False) and hasattr(light, "temperature_color"):
        rgb *= np.array(light.temperature_color[:3], np.float64)
    return rgb


def _unit(v):
    n = np.linalg.norm(v)
    return v / n if n > 0 else np.array([0.0, 0.0, -1.0])


def convert_light(ob, light, M: np.ndarray, warnings: list) -> dict | None:
    A, pos = M[:3, :3], M[:3, 3].copy()
    strength = _light_strength(light)
    down = _unit(A @ np.array([0.0, 0.0, -1.0]))   # the light's local -Z in world space
    normalize = bool(getattr(light, "normalize", True))
    name = ob.name
    # Per-light ray visibility (Object > Visibility > Ray Visibility): camera, diffuse,
    # glossy and transmission go to core.scene.Lights; cast shadows aside, as the spec says.
    # Every algorithm honours them (camera paths, photons and light subpaths alike).
    row = {"name": name, "position": pos, "direction": down,
           "visible_camera": bool(getattr(ob, "visible_camera", False)),
           "visible_diffuse": bool(getattr(ob, "visible_diffuse", True)),
           "visible_glossy": bool(getattr(ob, "visible_glossy", True)),
           "visible_transmission": bool(getattr(ob, "visible_transmission", True))}
    kind = light.type
    cyc = getattr(light, "cycles", None)
    max_b = getattr(cyc, "max_bounces", 1024) if cyc is not None else 1024
    if max_b < 1024:
        warnings.append(f"Light '{name}': per-light Max Bounces ({max_b}) is not supported; "
                        "using the render's bounce limit")
    if kind in ("POINT", "SPOT"):
        radius = float(light.shadow_soft_size)
        intensity = strength / (4.0 * math.pi)
        if not normalize and radius > 0:
            # Without normalisation the sphere's radiance stays P/(4 pi): I = L * pi r^2.
            intensity = intensity * math.pi * radius * radius
        # Soft Falloff (Blender 4.0+, on for every new lamp): Cycles then draws the lamp as a
        # disk facing the shading point (core.lights).  Blender before 4.0 had no option and
        # drew such disks, so a missing attribute means on.
        row.update(kind=LIGHT_POINT, radius=radius, intensity=intensity,
                   soft_falloff=bool(getattr(light, "use_soft_falloff", True)))
        if kind == "SPOT":
            row.update(kind=LIGHT_SPOT, spot_half_angle=0.5 * float(light.spot_size),
                       spot_blend=float(light.spot_blend))
    elif kind == "SUN":
        row.update(kind=LIGHT_SUN, intensity=strength, sun_angle=float(light.angle))
    elif kind == "AREA":
        shape = light.shape
        sx = float(light.size)
        sy = float(light.size_y) if shape in ("RECTANGLE", "ELLIPSE") else sx
        axis_u = A @ np.array([0.5 * sx, 0.0, 0.0])
        axis_v = A @ np.array([0.0, 0.5 * sy, 0.0])
        area = 4.0 * np.linalg.norm(axis_u) * np.linalg.norm(axis_v)
        ellipse = shape in ("DISK", "ELLIPSE")
        if ellipse:
            area *= math.pi / 4.0
        if area <= 0:
            warnings.append(f"Light '{name}': area light of zero size; skipped")
            return None
        radiance = strength / math.pi
        if normalize:
            radiance = radiance / area
        row.update(kind=LIGHT_AREA, axis_u=axis_u, axis_v=axis_v, intensity=radiance,
                   shape=AREA_ELLIPSE if ellipse else AREA_RECTANGLE)
        spread = getattr(light, "spread", math.pi)
        if spread < math.pi - 1e-6:
            warnings.append(f"Light '{name}': area light spread is not supported yet; using 180°")
    else:
        warnings.append(f"Light '{name}': light type {kind} is not supported; skipped")
        return None
    return row


# --------------------------------------------------------------------------- world, camera

def convert_world(world, warnings: list) -> np.ndarray:
    if world is None:
        return np.zeros(3)
    tree = world.node_tree
    uses_nodes = tree is not None
    if uses_nodes and _blender_before(5, 0):
        uses_nodes = bool(world.use_nodes)
    if not uses_nodes:
        return np.array(world.color[:3], np.float64)
    out = tree.get_output_node("CYCLES") or tree.get_output_node("ALL")
    if out is None:
        return np.array(world.color[:3], np.float64)
    surface = out.inputs.get("Surface")
    node = _follow_link(surface) if surface is not None else None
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


def render_size(render) -> tuple[int, int]:
    """Full-frame pixels, as Blender computes them (resolution x percentage / 100)."""
    pct = int(render.resolution_percentage)
    return int(render.resolution_x) * pct // 100, int(render.resolution_y) * pct // 100


def border_region(render, width: int, height: int):
    """The border in core pixels (x0, y0, x1, y1), row 0 at the top; None = full frame."""
    if not render.use_border:
        return None
    x0 = int(render.border_min_x * width)
    x1 = int(render.border_max_x * width)
    yb0 = int(render.border_min_y * height)   # Blender: measured from the bottom
    yb1 = int(render.border_max_y * height)
    x0, x1 = max(0, min(x0, width)), max(0, min(x1, width))
    yb0, yb1 = max(0, min(yb0, height)), max(0, min(yb1, height))
    if x1 <= x0 or yb1 <= yb0:
        raise ExportError("the render border is empty")
    region = (x0, height - yb1, x1, height - yb0)
    if region == (0, 0, width, height):
        return None
    return region


def convert_camera(depsgraph, scene, cam_ob, warnings: list) -> Camera:
    if cam_ob is None:
        raise ExportError(f"scene '{scene.name}' has no active camera")
    if cam_ob.type != "CAMERA":
        raise ExportError(f"the active camera '{cam_ob.name}' is not a camera object")
    cam_eval = cam_ob.evaluated_get(depsgraph)
    data = cam_eval.data
    if data.type not in ("PERSP", "ORTHO"):
        raise ExportError(f"camera '{cam_ob.name}': {data.type} cameras are not supported yet "
                          "(use perspective or orthographic)")
    corners = np.array([tuple(v) for v in data.view_frame(scene=scene)], np.float64)
    if data.type == "PERSP":
        xy = corners[:, :2] / (-corners[:, 2:3])
    else:
        xy = corners[:, :2]
    frame = (float(xy[:, 0].min()), float(xy[:, 1].min()), float(xy[:, 0].max()), float(xy[:, 1].max()))
    M = np.array(cam_eval.matrix_world, np.float64)
    scale = np.linalg.norm(M[:3, :3], axis=0)
    M[:3, :3] = M[:3, :3] / np.where(scale > 0, scale, 1.0)
    width, height = render_size(scene.render)
    return Camera(kind=data.type, to_world=M, frame=frame, clip_start=float(data.clip_start),
                  clip_end=float(data.clip_end), width=width, height=height,
                  region=border_region(scene.render, width, height),
                  filter_width=float(scene.render.filter_size), **thin_lens(data, M))


def thin_lens(data, M: np.ndarray) -> dict:
    """Camera.lens_* fields from Blender's depth of field, as Cycles' blender/camera.cpp:
    aperture radius = focal length / (2 f-stop) with the focal length in mm taken as 1e-3
    scene units (orthographic: 1 / (2 f-stop)); no scene unit scale.  Without DOF: none."""
    dof = getattr(data, "dof", None)
    if dof is None or not dof.use_dof:
        return {}
    fstop = max(float(dof.aperture_fstop), 1e-5)
    radius = 1.0 / (2.0 * fstop) if data.type == "ORTHO" else float(data.lens) * 1e-3 / (2.0 * fstop)
    return dict(lens_radius=radius, focus_distance=focus_distance(dof, M),
                aperture_blades=int(dof.aperture_blades), aperture_rotation=float(dof.aperture_rotation),
                aperture_ratio=float(dof.aperture_ratio))


def focus_distance(dof, M: np.ndarray) -> float:
    """The focus distance, or the focus object's (or its bone's) distance along the camera's
    view axis (Cycles' blender_camera_focal_distance: |view axis . (camera - target)|)."""
    target = dof.focus_object
    if target is None:
        return float(dof.focus_distance)
    T = np.array(target.matrix_world, np.float64)
    bone_name = getattr(dof, "focus_subtarget", "")
    if target.pose is not None and bone_name and bone_name in target.pose.bones:
        T = T @ np.array(target.pose.bones[bone_name].matrix, np.float64)
    axis = M[:3, 2] / max(np.linalg.norm(M[:3, 2]), 1e-300)
    return float(abs(axis @ (M[:3, 3] - T[:3, 3])))


# --------------------------------------------------------------------------- dropped features
# What Cycles would render and Kaustika cannot yet: one warning per object, naming it (the
# export's list is de-duplicated, and each object is checked once however often instanced).

def _output_socket_source(tree, name: str):
    """The node feeding the Cycles output's ``name`` input (Displacement, Volume), or None."""
    if tree is None:
        return None
    out = tree.get_output_node("CYCLES") or tree.get_output_node("ALL")
    sock = out.inputs.get(name) if out is not None else None
    return _follow_link(sock) if sock is not None else None


def material_dropped_features(mat) -> list[str]:
    """What the material asks for beyond its surface: displacement (any method: true
    displacement moves the surface, Bump Only perturbs its normal).  Its volume is read
    (engine.volumes)."""
    if mat is None or (_blender_before(5, 0) and not mat.use_nodes):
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


# --------------------------------------------------------------------------- scene

def export(depsgraph, engine=None, camera=None, info: dict | None = None) -> Scene:
    """Export the evaluated ``depsgraph`` into a :class:`Scene`.

    ``camera`` overrides the scene camera (default: ``engine.camera_override`` or
    ``scene.camera``): a camera object, or a core :class:`Camera` already built (the
    viewport's, from the 3D view); ``info`` (if given) receives counts and the export time.
    """
    t0 = time.perf_counter()
    scene = depsgraph.scene
    warnings: list = []
    table = MaterialTable(warnings)

    def check_break():
        if engine is not None and engine.test_break():
            raise ExportCancelled("export cancelled")

    dropped = DroppedFeatures(scene, warnings)
    cam_ob = None
    if isinstance(camera, Camera):
        cam = camera
    else:
        cam_ob = camera
        if cam_ob is None and engine is not None:
            cam_ob = getattr(engine, "camera_override", None)
        if cam_ob is None:
            cam_ob = scene.camera
        cam = convert_camera(depsgraph, scene, cam_ob, warnings)

    meshes: dict = {}          # key -> {"local": arrays, "global_mat": int32 array}
    instances: dict = {}       # key -> list of 4x4 matrices
    light_rows: list = []
    n_instances = 0
    for i, inst in enumerate(depsgraph.object_instances):
        if i % TEST_BREAK_EVERY == 0:
            check_break()
        ob = inst.object
        if not inst.show_self:
            continue
        kind = ob.type
        if kind == "LIGHT":
            M = np.array(inst.matrix_world, np.float64)
            row = convert_light(ob, ob.data, M, warnings)
            if row is not None:
                light_rows.append(row)
            continue
        # As Cycles: geometry is what evaluates to a Mesh.  Curves, text and the like
        # appear once as their own type and once more as an instance holding the
        # evaluated Mesh (geometry sets); only the latter is exported.
        if not isinstance(ob.data, bpy.types.Mesh):
            dropped.check(ob)
            continue
        M = np.array(inst.matrix_world, np.float64)
        slots = [slot.material for slot in ob.material_slots]
        dropped.check(ob, slots, geometry=True)
        data = ob.data
        data_key = data.as_pointer() if data is not None else ob.as_pointer()
        key = (data_key, tuple(None if m is None else m.as_pointer() for m in slots))
        if key not in meshes:
            me, local = None, None
            try:
                me = ob.to_mesh()
                local = mesh_arrays(me) if me is not None else None
                if not slots and me is not None:
                    slots = list(me.materials)
            except RuntimeError as ex:
                warnings.append(f"Object '{ob.name}': cannot be converted to a mesh ({ex}); skipped")
            finally:
                if me is not None:
                    ob.to_mesh_clear()
            check_break()          # a conversion is the export's big unit of work: poll after each
            if local is None or len(local["material_index"]) == 0:
                meshes[key] = None
                continue
            if slots:
                gids = np.array([table.get(m) for m in slots], np.int32)
                mi = np.clip(local["material_index"], 0, len(gids) - 1)
                global_mat = gids[mi]
            else:
                global_mat = np.full(len(local["material_index"]), table.get(None), np.int32)
            meshes[key] = {"local": local, "material": global_mat}
            instances[key] = []
        if meshes[key] is None:
            continue
        instances[key].append((M, ob.pass_index))
        n_instances += 1
    check_break()
    dropped.finish(cam_ob)
    world_medium = table.medium(scene.world.node_tree, f"World '{scene.world.name}'") if scene.world else None
    # Refuse before the instances are flattened into world-space triangles (core.budget):
    # their geometry, the acceleration structure over it and the film must fit together.
    placed_meshes = [(len(meshes[key]["material"]), len(placed)) for key, placed in instances.items() if placed]
    x0, y0, x1, y1 = cam.render_region
    shared = [(t, k) for t, k in placed_meshes if k > 1]      # instanced by core.accel where it can
    check_export_memory(sum(t * k for t, k in placed_meshes), sum(t for t, _ in placed_meshes), n_instances,
                        x1 - x0, y1 - y0, shared=(sum(t * k for t, k in shared), sum(t for t, _ in shared),
                                                  sum(k for _, k in shared)))

    geometry = place_instances([dict(meshes[key], instances=placed) for key, placed in instances.items() if placed],
                               check_break)
    if table.rows == []:
        table.get(None)  # keep at least one material row

    lights = Lights.from_rows(light_rows)
    world_tex = world_environment(scene.world, warnings)
    if world_tex is None:
        world = convert_world(scene.world, warnings)
    else:
        from ..core.lights import EnvironmentMap
        world = EnvironmentMap(world_tex).mean_radiance
    out = Scene(geometry=geometry, materials=table.materials(), lights=lights, camera=cam,
                world_radiance=world, world_texture=world_tex, warnings=list(dict.fromkeys(warnings)),
                media=table.media(), world_medium=-1 if world_medium is None else world_medium)
    if info is not None:
        info.update(triangles=geometry.count, instances=n_instances,
                    meshes=sum(1 for v in meshes.values() if v is not None),
                    lights=lights.count, materials=out.materials.count,
                    seconds=time.perf_counter() - t0)
    return out
