"""Instances (collection instances, geometry-nodes instances, particle instances) against the
same objects made real: the export reads each instanced mesh once, places the same
world-space triangles, and the render through Blender's pipeline is the same image."""
from __future__ import annotations

import math

import numpy as np
import pytest

from scene_building import empty_file_with_camera

WIDTH, HEIGHT = 64, 48


@pytest.fixture
def bpy(bpy_session):
    bpy = bpy_session
    scene = empty_file_with_camera(bpy, location=(0.0, -9.0, 7.0), rotation=(math.radians(52.0), 0.0, 0.0))
    scene.render.engine = "KAUSTIKA"
    scene.kaustika.algorithm = "pt"
    return bpy


def _material(bpy, name, colour):
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:      # Blender < 5.0: node trees only on request
        mat.use_nodes = True
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (*colour, 1.0)
    return mat


def _sphere(bpy, name, collection, material, **shape):
    import bmesh
    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    if "subdivisions" in shape:
        bmesh.ops.create_icosphere(bm, radius=0.5, **shape)
    else:
        bmesh.ops.create_uvsphere(bm, radius=0.5, **shape)
    bm.to_mesh(me)
    bm.free()
    me.polygons.foreach_set("use_smooth", [True] * len(me.polygons))
    me.materials.append(material)
    ob = bpy.data.objects.new(name, me)
    collection.objects.link(ob)
    return ob


def _geometry_nodes_row(bpy, target, count: int):
    """An object whose geometry nodes put ``count`` rotated, scaled instances of ``target`` on
    a line (Mesh Line -> Instance on Points <- Object Info as instance)."""
    tree = bpy.data.node_groups.new("Row", "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    line = tree.nodes.new("GeometryNodeMeshLine")
    line.inputs["Count"].default_value = count
    line.inputs["Offset"].default_value = (1.3, 0.0, 0.0)
    info = tree.nodes.new("GeometryNodeObjectInfo")
    info.inputs["Object"].default_value = target
    info.inputs["As Instance"].default_value = True
    place = tree.nodes.new("GeometryNodeInstanceOnPoints")
    place.inputs["Rotation"].default_value = (0.3, 0.0, 0.7)
    place.inputs["Scale"].default_value = (1.2, 0.8, 1.0)
    out = tree.nodes.new("NodeGroupOutput")
    tree.links.new(line.outputs["Mesh"], place.inputs["Points"])
    tree.links.new(info.outputs["Geometry"], place.inputs["Instance"])
    tree.links.new(place.outputs["Instances"], out.inputs["Geometry"])
    holder = bpy.data.objects.new("Row", bpy.data.meshes.new("Row"))
    holder.modifiers.new("Row", "NODES").node_group = tree
    holder.location = (-2.0, 2.0, 0.4)
    bpy.context.scene.collection.objects.link(holder)
    return holder


def _particle_instances(bpy, target, count: int):
    """An emitter plane whose hair particles are rendered as instances of ``target``."""
    me = bpy.data.meshes.new("Emitter")
    me.from_pydata([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], [], [(0, 1, 2, 3)])
    emitter = bpy.data.objects.new("Emitter", me)
    emitter.location = (2.5, -1.5, 0.0)
    emitter.show_instancer_for_render = emitter.show_instancer_for_viewport = False
    bpy.context.scene.collection.objects.link(emitter)
    modifier = emitter.modifiers.new("Particles", "PARTICLE_SYSTEM")
    settings = modifier.particle_system.settings
    settings.type = "HAIR"
    settings.count = count
    settings.render_type = "OBJECT"
    settings.instance_object = target
    settings.particle_size = 0.6
    settings.display_percentage = 100
    modifier.particle_system.seed = 7
    return emitter


def instanced_scene(bpy):
    """Two meshes instanced four ways: a UV sphere by three collection instances (one
    rotated and non-uniformly scaled, one mirrored) and by particles, an ico sphere by
    geometry nodes; over a floor, under a sun."""
    scene = bpy.context.scene
    props = bpy.data.collections.new("Props")        # not in the scene: seen only through instances
    ball = _sphere(bpy, "Ball", props, _material(bpy, "Red", (0.8, 0.2, 0.1)), u_segments=16, v_segments=8)
    pebble = _sphere(bpy, "Pebble", props, _material(bpy, "Blue", (0.1, 0.3, 0.8)), subdivisions=2)
    placements = [((-2.5, -1.0, 0.5), (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
                  ((0.0, -0.5, 0.6), (0.4, 0.2, 1.1), (1.5, 0.7, 1.2)),
                  ((-0.8, 0.8, 0.5), (0.0, 0.0, 0.3), (-1.0, 1.0, 1.0))]     # mirrored
    for i, (location, rotation, scale) in enumerate(placements):
        empty = bpy.data.objects.new(f"Instance{i}", None)
        empty.instance_type = "COLLECTION"
        empty.instance_collection = props
        empty.location, empty.rotation_euler, empty.scale = location, rotation, scale
        scene.collection.objects.link(empty)
    # The collection instances bring both meshes; geometry nodes and particles one each.
    _geometry_nodes_row(bpy, pebble, 4)
    _particle_instances(bpy, ball, 5)
    floor = bpy.data.meshes.new("Floor")
    floor.from_pydata([(-8, -8, 0), (8, -8, 0), (8, 8, 0), (-8, 8, 0)], [], [(0, 1, 2, 3)])
    floor.materials.append(_material(bpy, "Grey", (0.6, 0.6, 0.6)))
    scene.collection.objects.link(bpy.data.objects.new("Floor", floor))
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = 3.0
    sun.rotation_euler = (0.5, 0.3, 0.0)
    scene.collection.objects.link(sun)
    return scene


def make_real(bpy):
    """Replace every instance by an object of its own, with its own copy of the mesh, at the
    instance's matrix; the instancers stop instancing (what Blender's Make Instances Real
    does, built from the evaluated depsgraph so that geometry nodes and particles count)."""
    scene = bpy.context.scene
    depsgraph = bpy.context.evaluated_depsgraph_get()
    real = [(inst.object.original.data, inst.matrix_world.copy())
            for inst in depsgraph.object_instances
            if inst.is_instance and inst.object.type == "MESH"]
    for i, (mesh, matrix) in enumerate(real):
        ob = bpy.data.objects.new(f"Real{i}", mesh.copy())
        ob.matrix_world = matrix
        scene.collection.objects.link(ob)
    for ob in list(scene.objects):
        if ob.instance_type == "COLLECTION":
            ob.instance_type = "NONE"
        elif ob.name == "Row":
            ob.modifiers.clear()
        elif ob.name == "Emitter":
            bpy.data.objects.remove(ob)
    return len(real)


def _export_counting_reads(bpy, monkeypatch):
    from kaustika.engine import export as ex
    reads = []
    real = ex.mesh_arrays

    def counted(me):
        reads.append(me.name)
        return real(me)

    monkeypatch.setattr(ex, "mesh_arrays", counted)
    info: dict = {}
    scene = ex.export(bpy.context.evaluated_depsgraph_get(), info=info)
    monkeypatch.setattr(ex, "mesh_arrays", real)
    return scene, info, reads


def _matched(scene_a, scene_b):
    """For every triangle of scene_a the triangle of scene_b with the nearest corners (a
    k-d tree over the 9 corner coordinates, the instances' rows written out); the pairing must
    be one to one."""
    from scipy.spatial import cKDTree
    a = scene_a.geometry.flattened().vertices.reshape(-1, 9)
    b = scene_b.geometry.flattened().vertices.reshape(-1, 9)
    distance, partner = cKDTree(b).query(a)
    assert len(np.unique(partner)) == len(a)
    return distance, partner


def _render(bpy, tmp_path, name):
    from kaustika.engine import batch
    scene = bpy.context.scene
    batch.apply_overrides(scene, resolution=(WIDTH, HEIGHT), seed=5, passes=8, sets=[("processes", 1)])
    path = batch.render(scene, str(tmp_path / f"{name}.exr"))
    return batch.read_image(path), dict(batch.last_stats())


def test_instances_read_each_mesh_once_and_match_the_objects_made_real(bpy, monkeypatch):
    instanced_scene(bpy)
    scene_i, info_i, reads_i = _export_counting_reads(bpy, monkeypatch)
    # 3 collection instances x 2 meshes + 4 geometry-nodes + 5 particle instances, the floor.
    assert info_i["instances"] == 3 * 2 + 4 + 5 + 1
    # Each mesh read once: the floor, the UV sphere (collections and particles), the ico
    # sphere, and the geometry-nodes object's own mesh (empty: it holds only instances).
    assert sorted(reads_i) == ["Ball", "Floor", "Pebble", "Row"], reads_i
    copies = make_real(bpy)
    assert copies == 3 * 2 + 4 + 5
    scene_r, info_r, reads_r = _export_counting_reads(bpy, monkeypatch)
    assert len(reads_r) == copies + 2 and info_r["instances"] == info_i["instances"]
    # UV sphere 16 x 8: 2 x 16 cap + 6 x 16 quads x 2 = 224 triangles; ico sphere: 80.
    assert scene_i.geometry.count == scene_r.geometry.count == 3 * (224 + 80) + 4 * 80 + 5 * 224 + 2
    # The same world-space triangles, to float32 rounding: an object made real gets the
    # instance's matrix through Blender's location / rotation / scale, which rounds it.
    distance, partner = _matched(scene_i, scene_r)
    assert distance.max() < 1e-5 * 8.0, distance.max()
    # The instanced meshes are held once, not as world-space rows (core.scene.Instances).
    assert scene_i.geometry.flat_count == 2 and scene_r.geometry.instances is None
    assert scene_i.geometry.instances.local_triangles == 224 + 80
    g_i, g_r = scene_i.geometry.flattened(), scene_r.geometry
    np.testing.assert_allclose(g_i.normals, g_r.normals[partner], atol=1e-5)
    np.testing.assert_array_equal(g_i.uvs, g_r.uvs[partner][..., :2])
    names_i, names_r = scene_i.materials.names, scene_r.materials.names
    assert [names_i[m] for m in g_i.material] == [names_r[m] for m in g_r.material[partner]]
    # The mirrored instance keeps its winding agreeing with its shading normals (the
    # geometric normal from the corners' order, as the tracer computes it).
    v = g_i.vertices.astype(np.float64)
    winding = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    assert np.all(np.einsum("ij,ij->i", winding, g_i.normals.mean(axis=1)) > 0)


def test_instances_render_as_the_objects_made_real(bpy, tmp_path):
    instanced_scene(bpy)
    image_i, stats_i = _render(bpy, tmp_path, "instanced")
    make_real(bpy)
    image_r, stats_r = _render(bpy, tmp_path, "real")
    assert stats_i["export"]["meshes"] == 3 and stats_r["export"]["meshes"] == 3 * 2 + 4 + 5 + 1
    assert stats_i["export"]["triangles"] == stats_r["export"]["triangles"]
    # Traced as Embree instances (core.embree): the ball's 3 + 5 and the pebble's 3 + 4
    # placements; the objects made real are placed once each, flat.
    assert stats_i["counters"]["embree_instances"] == 3 + 5 + 3 + 4 and stats_r["counters"]["embree_instances"] == 0
    # The same triangles to float32 rounding (the instances' hits from their own frames,
    # core.embree), the same seed and samples: every path takes the same turns, and the
    # pixels differ by rounding only (measured: at most 1.3e-5 at a mean of 0.40; 3.7e-6
    # with both traced flat), far below the 8 passes' noise; a misplaced or missing
    # instance moves whole pixels by the colour of a ball against the floor.
    assert np.all(np.isfinite(image_i)) and image_i[..., :3].mean() > 0.05
    assert np.abs(image_i - image_r).max() <= 1e-4 * image_r[..., :3].mean()


def test_geometry_nodes_instances_of_objects_sharing_a_mesh_keep_their_own_materials(bpy):
    """Two objects share one mesh, each with its own material linked to the object; geometry
    nodes instance both, alternately, from a collection (Collection Info, separate children,
    Pick Instance by index).  The export looks each instance's object up once (engine.export)
    but must tell the two apart: every instance keeps its source object's material."""
    scene = bpy.context.scene
    props = bpy.data.collections.new("Pair")
    red, green = _material(bpy, "Red", (0.8, 0.1, 0.1)), _material(bpy, "Green", (0.1, 0.8, 0.1))
    first = _sphere(bpy, "First", props, red, subdivisions=1)
    second = bpy.data.objects.new("Second", first.data)
    props.objects.link(second)
    for ob, mat in ((first, red), (second, green)):
        ob.material_slots[0].link = "OBJECT"
        ob.material_slots[0].material = mat
    tree = bpy.data.node_groups.new("Alternate", "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    line = tree.nodes.new("GeometryNodeMeshLine")
    line.inputs["Count"].default_value = 6
    line.inputs["Offset"].default_value = (1.3, 0.0, 0.0)
    info = tree.nodes.new("GeometryNodeCollectionInfo")
    info.inputs["Collection"].default_value = props
    info.inputs["Separate Children"].default_value = True
    place = tree.nodes.new("GeometryNodeInstanceOnPoints")
    place.inputs["Pick Instance"].default_value = True
    index = tree.nodes.new("GeometryNodeInputIndex")
    out = tree.nodes.new("NodeGroupOutput")
    tree.links.new(line.outputs["Mesh"], place.inputs["Points"])
    tree.links.new(info.outputs["Instances"], place.inputs["Instance"])
    tree.links.new(index.outputs["Index"], place.inputs["Instance Index"])
    tree.links.new(place.outputs["Instances"], out.inputs["Geometry"])
    holder = bpy.data.objects.new("Alternate", bpy.data.meshes.new("Alternate"))
    holder.modifiers.new("Alternate", "NODES").node_group = tree
    scene.collection.objects.link(holder)
    from kaustika.engine.export import export
    exported = export(bpy.context.evaluated_depsgraph_get())
    geometry = exported.geometry.flattened()
    names = np.array(exported.materials.names)[geometry.material]
    centres = geometry.vertices.astype(np.float64).mean(axis=1)
    slot = np.rint(centres[:, 0] / 1.3).astype(int)       # which point of the line
    assert sorted(set(slot.tolist())) == list(range(6))
    for k in range(6):
        assert set(names[slot == k]) == {"Red" if k % 2 == 0 else "Green"}, (k, set(names[slot == k]))
