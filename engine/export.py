"""Evaluated depsgraph -> :class:`core.scene.Scene` (numpy arrays, world space).

Meshes go through ``loop_triangles`` and ``foreach_get`` straight into numpy; each distinct
evaluated mesh (per material-slot list) is read once, whichever way it is instanced (linked
duplicates, collection instances, geometry nodes, particles: depsgraph.object_instances),
and all of its instances are written into the world-space arrays by one compiled loop
(place_instances).  One module per Blender type does the
converting, as Cycles' blender/sync*.cpp: engine/camera.py, engine/lights.py,
engine/world.py, engine/meshes.py, engine/materials.py (with engine/volumes.py) and
engine/dropped.py; this module walks the depsgraph and calls them in order.

Everything Kaustika cannot represent yet is reported in ``Scene.warnings`` (one warning
per material / light / world, naming it) instead of silently rendering something else.
"""
from __future__ import annotations

import time

import bpy
import numpy as np

from ..core.budget import check_export_memory
from ..core.scene import Camera, Lights, Scene
from .camera import ExportError, convert_camera  # noqa: F401  (ExportError: what the export's callers catch)
from .dropped import DroppedFeatures
from .lights import convert_light
from .materials import MaterialTable, world_environment
from .meshes import MeshCache, mesh_arrays, place_instances
from .world import convert_world

# engine.test_break() is polled every TEST_BREAK_EVERY instances and after every mesh
# conversion (to_mesh + loop_triangles + foreach_get, the export's costly step), so the work
# between two polls is one mesh or 64 instance records; one huge mesh is not interruptible.
TEST_BREAK_EVERY = 64


class ExportCancelled(RuntimeError):
    """engine.test_break() turned true during the export."""



def export(depsgraph, engine=None, camera=None, info: dict | None = None, meshes_read: MeshCache | None = None) -> Scene:
    """Export the evaluated ``depsgraph`` into a :class:`Scene`.

    ``camera`` overrides the scene camera (default: ``engine.camera_override`` or
    ``scene.camera``): a camera object, or a core :class:`Camera` already built (the
    viewport's, from the 3D view); ``info`` (if given) receives counts and the export time;
    ``meshes_read``: the meshes of an earlier export of this scene (engine.meshes.MeshCache,
    the rendered viewport's), reused where the depsgraph did not change them.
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
    instance_keys: dict = {}   # (object, original, data) pointers -> mesh_key's answer

    def mesh_key(ob, data):
        """The meshes table's key of an instance's object (its data and material slots) and
        the materials its faces index (the slots', or the mesh's own without slots), or False
        for an object that exports no geometry.  As Cycles: geometry is what evaluates to a
        Mesh.  Curves, text and the like appear once as their own type and once more as an
        instance holding the evaluated Mesh (geometry sets); only the latter is exported."""
        if not isinstance(data, bpy.types.Mesh):
            dropped.check(ob)
            return False
        slots = [slot.material for slot in ob.material_slots]
        dropped.check(ob, slots, geometry=True)
        key = (data.as_pointer(), tuple(None if m is None else m.as_pointer() for m in slots))
        return key, slots or list(data.materials)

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
        # What an instance's object exports is the same for every instance of it (10k
        # geometry-nodes instances share a handful): looked up by the object, its original
        # (a dupli's temporary object is reused for every source object) and its data.
        data = ob.data
        seen_as = (ob.as_pointer(), (ob.original or ob).as_pointer(), 0 if data is None else data.as_pointer())
        found = instance_keys.get(seen_as)
        if found is None:
            found = instance_keys[seen_as] = mesh_key(ob, data)
        if found is False:
            continue
        key, slots = found
        M = np.array(inst.matrix_world, np.float64)
        if key not in meshes:

            def read(ob=ob):
                me = None
                try:
                    me = ob.to_mesh()
                    return mesh_arrays(me) if me is not None else None
                except RuntimeError as ex:
                    warnings.append(f"Object '{ob.name}': cannot be converted to a mesh ({ex}); skipped")
                    return None
                finally:
                    if me is not None:
                        ob.to_mesh_clear()

            local = read() if meshes_read is None else meshes_read.local(key, ob, read)
            check_break()          # a conversion is the export's big unit of work: poll after each
            if local is None or len(local["material_index"]) == 0:
                meshes[key] = None
                continue
            if slots:
                gids = np.array([table.get(m) for m in slots], np.int32)
                global_mat = gids[np.clip(local["material_index"], 0, len(gids) - 1)]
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
    # Refuse before the meshes are placed (core.budget): their geometry (world-space rows of
    # the meshes placed once, the others kept once with their instances' transforms), the
    # acceleration structure over it and the film must fit together.
    placed_meshes = [(len(meshes[key]["material"]), len(placed)) for key, placed in instances.items() if placed]
    x0, y0, x1, y1 = cam.render_region
    shared = [(t, k) for t, k in placed_meshes if k > 1]      # kept once, instanced by core.accel where it can
    check_export_memory(sum(t * k for t, k in placed_meshes), sum(t for t, _ in placed_meshes), n_instances,
                        x1 - x0, y1 - y0, shared=(sum(t * k for t, k in shared), sum(t for t, _ in shared),
                                                  sum(k for _, k in shared)))

    entries = [dict(meshes[key], instances=placed) for key, placed in instances.items() if placed]
    geometry = (place_instances(entries, check_break) if meshes_read is None
                else meshes_read.geometry(entries, lambda e: place_instances(e, check_break, share_all=True)))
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
    if meshes_read is not None:
        meshes_read.scene_made(out.geometry)
    if info is not None:
        info.update(triangles=geometry.count, instances=n_instances,
                    meshes=sum(1 for v in meshes.values() if v is not None),
                    lights=lights.count, materials=out.materials.count,
                    seconds=time.perf_counter() - t0)
    return out
