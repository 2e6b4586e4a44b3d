"""engine/export.py against the real bpy module: tiny scenes built in code, no mocks."""
from __future__ import annotations

import math

import numpy as np
import pytest

from scene_building import empty_file_with_camera


@pytest.fixture
def bpy(bpy_session):
    """A fresh, empty file with a camera (the add-on stays registered)."""
    bpy = bpy_session
    scene = empty_file_with_camera(bpy)
    scene.render.resolution_x, scene.render.resolution_y = 1920, 1080
    scene.render.resolution_percentage = 100
    return bpy


def export(bpy, info=None):
    from kaustika.engine import export as ex
    return ex.export(bpy.context.evaluated_depsgraph_get(), info=info)


CUBE_V = [(-1, -1, -1), (1, -1, -1), (1, 1, -1), (-1, 1, -1),
          (-1, -1, 1), (1, -1, 1), (1, 1, 1), (-1, 1, 1)]
CUBE_F = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]


def add_mesh(bpy, name, verts=CUBE_V, faces=CUBE_F, collection=None, smooth=False):
    me = bpy.data.meshes.new(name)
    me.from_pydata(verts, [], faces)
    me.update()
    me.polygons.foreach_set("use_smooth", [smooth] * len(me.polygons))
    ob = bpy.data.objects.new(name, me)
    (collection or bpy.context.scene.collection).objects.link(ob)
    return ob


def uv_sphere(n_u=16, n_v=8, r=1.0):
    verts = [(0, 0, r)]
    for j in range(1, n_v):
        th = math.pi * j / n_v
        for i in range(n_u):
            ph = 2 * math.pi * i / n_u
            verts.append((r * math.sin(th) * math.cos(ph), r * math.sin(th) * math.sin(ph), r * math.cos(th)))
    verts.append((0, 0, -r))
    faces = []
    for i in range(n_u):
        faces.append((0, 1 + i, 1 + (i + 1) % n_u))
    for j in range(n_v - 2):
        a, b = 1 + j * n_u, 1 + (j + 1) * n_u
        for i in range(n_u):
            faces.append((a + i, b + i, b + (i + 1) % n_u, a + (i + 1) % n_u))
    last = len(verts) - 1
    base = 1 + (n_v - 2) * n_u
    for i in range(n_u):
        faces.append((base + (i + 1) % n_u, base + i, last))
    return verts, faces


def diffuse_material(bpy, name, color):
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:  # 4.x: node trees only with use_nodes
        mat.use_nodes = True
    nt = mat.node_tree
    for n in list(nt.nodes):
        if n.type != "OUTPUT_MATERIAL":
            nt.nodes.remove(n)
    out = nt.get_output_node("ALL") or nt.nodes.new("ShaderNodeOutputMaterial")
    d = nt.nodes.new("ShaderNodeBsdfDiffuse")
    d.inputs["Color"].default_value = (*color, 1.0)
    nt.links.new(d.outputs[0], out.inputs["Surface"])
    return mat


def geometric_normals(v):
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


# --------------------------------------------------------------------------- geometry

def test_cube_with_modifier_world_space(bpy):
    ob = add_mesh(bpy, "Cube")
    mod = ob.modifiers.new("Array", "ARRAY")
    mod.count = 3
    mod.relative_offset_displace = (1.5, 0, 0)   # 3 cubes, 3 units apart in local x
    ob.location = (10, 0, 0)
    ob.scale = (2, 2, 2)
    ob.rotation_euler = (0, 0, math.pi / 2)     # local +x -> world +y
    info = {}
    s = export(bpy, info)
    assert s.geometry.count == 3 * 12
    assert info["triangles"] == 36 and info["instances"] == 1
    v = s.geometry.vertices.reshape(-1, 3)
    # local x in [-1, 7] (3 cubes of width 2 at spacing 3), scale 2, rotated onto +y, moved by 10 in x
    assert v[:, 0].min() == pytest.approx(10 - 2, abs=1e-5)
    assert v[:, 0].max() == pytest.approx(10 + 2, abs=1e-5)
    assert v[:, 1].min() == pytest.approx(-2, abs=1e-5)
    assert v[:, 1].max() == pytest.approx(2 * 7, abs=1e-5)
    assert v[:, 2].min() == pytest.approx(-2, abs=1e-5) and v[:, 2].max() == pytest.approx(2, abs=1e-5)
    assert s.geometry.vertices.dtype == np.float32 and s.geometry.normals.shape == (36, 3, 3)
    # flat cube: shading normals equal the outward geometric normals
    g = geometric_normals(s.geometry.vertices.astype(np.float64))
    assert np.allclose(s.geometry.normals, g[:, None, :], atol=1e-5)


def test_smooth_and_flat_normals(bpy):
    verts, faces = uv_sphere()
    add_mesh(bpy, "Smooth", verts, faces, smooth=True)
    s = export(bpy)
    n, v = s.geometry.normals, s.geometry.vertices
    radial = v / np.linalg.norm(v, axis=-1, keepdims=True)
    assert np.allclose(n, radial, atol=0.05)            # smooth: vertex normals ~ position
    assert np.allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-5)
    assert not np.allclose(n[:, 0], n[:, 1], atol=1e-3)  # corners differ

    bpy.data.objects.remove(bpy.data.objects["Smooth"])
    add_mesh(bpy, "Flat", verts, faces, smooth=False)
    s = export(bpy)
    n, v = s.geometry.normals, s.geometry.vertices.astype(np.float64)
    assert np.allclose(n[:, 0], n[:, 1], atol=1e-6) and np.allclose(n[:, 0], n[:, 2], atol=1e-6)
    assert np.allclose(n[:, 0], geometric_normals(v), atol=1e-4)


def test_negative_scale_keeps_winding_and_normals_consistent(bpy):
    verts, faces = uv_sphere()
    ob = add_mesh(bpy, "Mirror", verts, faces, smooth=True)
    ob.scale = (-1, 2, 1)
    s = export(bpy)
    v = s.geometry.vertices.astype(np.float64)
    g = geometric_normals(v)
    centre = v.mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", g, centre) > 0)            # still outward
    assert np.all(np.einsum("ij,ij->i", g, s.geometry.normals.mean(axis=1)) > 0)


def test_instanced_collection_is_exported_once_per_instance(bpy):
    coll = bpy.data.collections.new("Props")        # not linked to the scene: only instanced
    add_mesh(bpy, "Prop", collection=coll)
    for i, x in enumerate((-5.0, 5.0)):
        empty = bpy.data.objects.new(f"Inst{i}", None)
        empty.instance_type = "COLLECTION"
        empty.instance_collection = coll
        empty.location = (x, 0, 0)
        bpy.context.scene.collection.objects.link(empty)
    info = {}
    s = export(bpy, info)
    assert s.geometry.count == 24
    assert info["instances"] == 2 and info["meshes"] == 1
    # The mesh is kept once with the two transforms; written out, its rows are both copies.
    assert s.geometry.flat_count == 0 and s.geometry.instances.local_triangles == 12
    xs = s.geometry.flattened().vertices[..., 0]
    assert xs.min() == pytest.approx(-6) and xs.max() == pytest.approx(6)
    assert np.sum(xs.mean(axis=1) < 0) == 12


def test_two_materials_and_default_material(bpy):
    ob = add_mesh(bpy, "Two")
    ob.data.materials.append(diffuse_material(bpy, "Red", (1, 0, 0)))
    ob.data.materials.append(diffuse_material(bpy, "Blue", (0, 0, 1)))
    ob.data.polygons.foreach_set("material_index", [0, 1, 1, 0, 0, 0])
    other = add_mesh(bpy, "NoMat")
    other.location = (5, 0, 0)
    s = export(bpy)
    names = s.materials.names
    assert sorted(names) == ["Blue", "Kaustika Default", "Red"]
    m = s.geometry.material
    red, blue, grey = names.index("Red"), names.index("Blue"), names.index("Kaustika Default")
    right = s.geometry.vertices[..., 0].mean(axis=1) > 3
    assert np.all(m[right] == grey)
    assert np.sum(m[~right] == red) == 8 and np.sum(m[~right] == blue) == 4
    assert np.allclose(s.materials.base_color[red], (1, 0, 0))
    assert np.allclose(s.materials.base_color[grey], (0.8, 0.8, 0.8))
    assert s.materials.specular[red] == 0.0


def test_principled_and_simple_bsdfs(bpy):
    mat = bpy.data.materials.new("Glassy")
    if mat.node_tree is None:
        mat.use_nodes = True
    p = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    p.inputs["Base Color"].default_value = (0.2, 0.4, 0.6, 1)
    p.inputs["Metallic"].default_value = 0.25
    p.inputs["Roughness"].default_value = 0.3
    p.inputs["IOR"].default_value = 1.33
    p.inputs["Transmission Weight"].default_value = 0.75
    p.inputs["Emission Color"].default_value = (1, 0.5, 0, 1)
    p.inputs["Emission Strength"].default_value = 2.0
    ob = add_mesh(bpy, "P")
    ob.data.materials.append(mat)
    s = export(bpy)
    i = s.materials.names.index("Glassy")
    M = s.materials
    assert np.allclose(M.base_color[i], (0.2, 0.4, 0.6))
    assert M.metallic[i] == pytest.approx(0.25) and M.roughness[i] == pytest.approx(0.3)
    assert M.ior[i] == pytest.approx(1.33) and M.transmission[i] == pytest.approx(0.75)
    assert M.specular[i] == pytest.approx(1.0)        # Specular IOR Level 0.5 -> 1.0
    assert np.allclose(M.emission[i], (2, 1, 0))
    # Rough transmission is a GGX dielectric now: nothing here is approximated.
    assert s.warnings == []

    from kaustika.engine.materials import convert_shader_node
    nt = mat.node_tree
    cases = {
        "ShaderNodeEmission": dict(base_color=(0, 0, 0), specular=0.0, emission=(3, 3, 3)),
        "ShaderNodeBsdfGlossy": dict(metallic=1.0, base_color=(0.8, 0.8, 0.8), roughness=0.5),
        "ShaderNodeBsdfGlass": dict(transmission=1.0, ior=1.45, base_color=(1, 1, 1)),
        "ShaderNodeBsdfDiffuse": dict(specular=0.0, roughness=0.0, base_color=(0.8, 0.8, 0.8)),
        "ShaderNodeBsdfTranslucent": dict(translucent=1.0, base_color=(0.8, 0.8, 0.8)),
        "ShaderNodeBsdfRefraction": dict(transmission=1.0, refraction_only=1.0, ior=1.45),
    }
    coated = nt.nodes.new("ShaderNodeBsdfPrincipled")
    coated.inputs["Coat Weight"].default_value = 0.7
    coated.inputs["Coat Roughness"].default_value = 0.2
    coated.inputs["Coat IOR"].default_value = 1.6
    coated.inputs["Coat Tint"].default_value = (0.9, 0.5, 0.2, 1)
    warnings = []
    row = convert_shader_node("X", coated, warnings)
    assert warnings == [] and row["coat"] == pytest.approx(0.7) and row["coat_roughness"] == pytest.approx(0.2)
    assert row["coat_ior"] == pytest.approx(1.6) and np.allclose(row["coat_tint"], (0.9, 0.5, 0.2))
    beckmann = nt.nodes.new("ShaderNodeBsdfGlossy")
    beckmann.distribution = "BECKMANN"
    warnings = []
    assert convert_shader_node("X", beckmann, warnings)["beckmann"] == 1.0 and warnings == []
    for idname, expect in cases.items():
        node = nt.nodes.new(idname)
        if idname == "ShaderNodeEmission":
            node.inputs["Strength"].default_value = 3.0
        if idname == "ShaderNodeBsdfGlass":
            node.inputs["IOR"].default_value = 1.45
        warnings = []
        row = convert_shader_node("X", node, warnings)
        assert warnings == [], idname
        for key, value in expect.items():
            assert np.allclose(row[key], value, atol=1e-6), (idname, key, row[key])


def test_unsupported_node_and_linked_input_warnings(bpy):
    mat = bpy.data.materials.new("Wood")
    if mat.node_tree is None:
        mat.use_nodes = True
    nt = mat.node_tree
    out = nt.get_output_node("ALL")
    vor = nt.nodes.new("ShaderNodeTexVoronoi")
    nt.links.new(vor.outputs[0], out.inputs["Surface"])
    ob = add_mesh(bpy, "W")
    ob.data.materials.append(mat)

    mat2 = bpy.data.materials.new("Textured")
    if mat2.node_tree is None:
        mat2.use_nodes = True
    p = next(n for n in mat2.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    p.inputs["Base Color"].default_value = (0.1, 0.2, 0.3, 1)
    noise = mat2.node_tree.nodes.new("ShaderNodeTexNoise")
    mat2.node_tree.links.new(noise.outputs["Color"], p.inputs["Base Color"])
    ob2 = add_mesh(bpy, "T")
    ob2.data.materials.append(mat2)
    ob3 = add_mesh(bpy, "W2")     # a second user of Wood: still one warning
    ob3.data.materials.append(mat)

    s = export(bpy)
    assert "Material 'Wood': node 'Voronoi Texture' is not supported; using grey diffuse" in s.warnings
    assert sum("'Wood'" in w for w in s.warnings) == 1
    assert any("'Textured'" in w and "Base Color" in w for w in s.warnings)
    i = s.materials.names.index("Wood")
    assert np.allclose(s.materials.base_color[i], 0.8) and s.materials.specular[i] == 0
    j = s.materials.names.index("Textured")
    assert np.allclose(s.materials.base_color[j], (0.1, 0.2, 0.3))


# --------------------------------------------------------------------------- lights, world

def add_light(bpy, name, kind, energy, color=(1, 1, 1), location=(0, 0, 0), rotation=(0, 0, 0),
              scale=(1, 1, 1), **props):
    data = bpy.data.lights.new(name, kind)
    data.energy = energy
    data.color = color
    for k, v in props.items():
        setattr(data, k, v)
    ob = bpy.data.objects.new(name, data)
    ob.location, ob.rotation_euler, ob.scale = location, rotation, scale
    bpy.context.scene.collection.objects.link(ob)
    return ob


def light_row(scene, name):
    i = scene.lights.names.index(name)
    L = scene.lights
    return {k: getattr(L, k)[i] for k in ("kind", "position", "direction", "axis_u", "axis_v",
                                          "shape", "radius", "intensity", "spot_half_angle",
                                          "spot_blend", "sun_angle", "soft_falloff")}


def test_light_conversions(bpy):
    from kaustika.core import scene as cs
    add_light(bpy, "Point", "POINT", 100.0, (1, 0.5, 0.25), location=(1, 2, 3), shadow_soft_size=0.1)
    add_light(bpy, "Spot", "SPOT", 50.0, rotation=(math.pi, 0, 0), spot_size=1.0, spot_blend=0.3,
              shadow_soft_size=0.0, use_soft_falloff=False)
    add_light(bpy, "Sun", "SUN", 3.0, rotation=(0, math.pi / 2, 0), angle=0.1)
    add_light(bpy, "Square", "AREA", 40.0, scale=(1, 2, 1), shape="SQUARE", size=2.0)
    add_light(bpy, "Rect", "AREA", 40.0, shape="RECTANGLE", size=2.0, size_y=0.5)
    add_light(bpy, "Disk", "AREA", 40.0, shape="DISK", size=2.0)
    add_light(bpy, "Ellipse", "AREA", 40.0, shape="ELLIPSE", size=2.0, size_y=1.0)
    s = export(bpy)
    assert s.lights.count == 7

    p = light_row(s, "Point")
    assert p["kind"] == cs.LIGHT_POINT and p["radius"] == pytest.approx(0.1)
    assert p["soft_falloff"]                                      # Blender's default
    assert np.allclose(p["intensity"], np.array([1, 0.5, 0.25]) * 100 / (4 * math.pi))
    assert np.allclose(p["position"], (1, 2, 3))

    sp = light_row(s, "Spot")
    assert sp["kind"] == cs.LIGHT_SPOT and not sp["soft_falloff"]
    assert sp["spot_half_angle"] == pytest.approx(0.5) and sp["spot_blend"] == pytest.approx(0.3)
    assert np.allclose(sp["intensity"], 50 / (4 * math.pi))
    assert np.allclose(sp["direction"], (0, 0, 1), atol=1e-6)   # rotated 180° about x: -Z -> +Z

    su = light_row(s, "Sun")
    assert su["kind"] == cs.LIGHT_SUN and su["sun_angle"] == pytest.approx(0.1)
    assert np.allclose(su["intensity"], 3.0)
    assert np.allclose(su["direction"], (-1, 0, 0), atol=1e-6)  # -Z rotated 90° about y

    sq = light_row(s, "Square")
    assert sq["kind"] == cs.LIGHT_AREA and sq["shape"] == cs.AREA_RECTANGLE
    assert np.allclose(sq["axis_u"], (1, 0, 0)) and np.allclose(sq["axis_v"], (0, 2, 0))
    assert np.allclose(sq["intensity"], 40 / (math.pi * 8.0))    # A = 2 x (2*2)
    assert np.allclose(sq["direction"], (0, 0, -1))

    r = light_row(s, "Rect")
    assert np.allclose(r["axis_v"], (0, 0.25, 0)) and np.allclose(r["intensity"], 40 / (math.pi * 1.0))
    d = light_row(s, "Disk")
    assert d["shape"] == cs.AREA_ELLIPSE
    assert np.allclose(d["intensity"], 40 / (math.pi * math.pi))  # A = pi/4 * 2 * 2
    e = light_row(s, "Ellipse")
    assert np.allclose(e["intensity"], 40 / (math.pi * math.pi / 2))


def test_light_exposure_and_normalize(bpy):
    probe = bpy.data.lights.new("probe", "AREA")
    if not hasattr(probe, "exposure"):
        pytest.skip("this Blender has no light exposure/normalize (4.2)")
    add_light(bpy, "Exp", "POINT", 10.0, exposure=1.0)
    add_light(bpy, "Raw", "AREA", 10.0, shape="SQUARE", size=3.0, normalize=False)
    s = export(bpy)
    assert np.allclose(light_row(s, "Exp")["intensity"], 2 * 10 / (4 * math.pi))
    assert np.allclose(light_row(s, "Raw")["intensity"], 10 / math.pi)


def test_world_background(bpy):
    world = bpy.data.worlds.new("W")
    if world.node_tree is None:
        world.use_nodes = True
    bpy.context.scene.world = world
    bg = next(n for n in world.node_tree.nodes if n.type == "BACKGROUND")
    bg.inputs["Color"].default_value = (0.5, 0.25, 1.0, 1)
    bg.inputs["Strength"].default_value = 2.0
    s = export(bpy)
    assert np.allclose(s.world_radiance, (1.0, 0.5, 2.0))
    bpy.context.scene.world = None
    assert np.allclose(export(bpy).world_radiance, 0)


# --------------------------------------------------------------------------- camera

def test_camera_perspective_sensor_fit_and_shift(bpy):
    cam = bpy.context.scene.camera
    cam.data.lens, cam.data.sensor_width, cam.data.sensor_fit = 50.0, 36.0, "AUTO"
    s = export(bpy)
    assert np.allclose(s.camera.frame, (-0.36, -0.2025, 0.36, 0.2025), atol=1e-6)
    assert (s.camera.width, s.camera.height) == (1920, 1080) and s.camera.kind == "PERSP"

    cam.data.shift_x = 0.1                              # 0.1 of the larger image side
    s = export(bpy)
    assert np.allclose(s.camera.frame, (-0.36 + 0.072, -0.2025, 0.36 + 0.072, 0.2025), atol=1e-6)
    cam.data.shift_x = 0.0

    cam.data.sensor_fit, cam.data.sensor_height = "VERTICAL", 24.0
    s = export(bpy)
    hh = 12.0 / 50.0
    assert np.allclose(s.camera.frame, (-hh * 1920 / 1080, -hh, hh * 1920 / 1080, hh), atol=1e-6)


def test_camera_ortho_clip_transform_and_percentage(bpy):
    scene = bpy.context.scene
    cam = scene.camera
    cam.data.type = "ORTHO"
    cam.data.ortho_scale = 6.0
    cam.data.clip_start, cam.data.clip_end = 0.5, 50.0
    cam.location = (1, 2, 3)
    cam.scale = (3, 3, 3)                               # camera scale is ignored
    scene.render.resolution_percentage = 50
    s = export(bpy)
    c = s.camera
    assert c.kind == "ORTHO" and (c.width, c.height) == (960, 540)
    assert np.allclose(c.frame, (-3, -3 * 1080 / 1920, 3, 3 * 1080 / 1920), atol=1e-6)
    assert (c.clip_start, c.clip_end) == (pytest.approx(0.5), pytest.approx(50.0))
    assert np.allclose(c.to_world[:3, :3], np.eye(3)) and np.allclose(c.to_world[:3, 3], (1, 2, 3))


def test_border_region_rows_from_top(bpy):
    r = bpy.context.scene.render
    r.resolution_x, r.resolution_y = 200, 100
    r.use_border = True
    r.border_min_x, r.border_max_x = 0.25, 0.75
    r.border_min_y, r.border_max_y = 0.0, 0.5           # Blender: the bottom half
    s = export(bpy)
    assert s.camera.region == (50, 50, 150, 100)        # core: rows 50..99 from the top
    r.border_min_x, r.border_max_x, r.border_min_y, r.border_max_y = 0, 1, 0, 1
    assert export(bpy).camera.region is None


def test_no_camera_is_a_clear_error(bpy):
    from kaustika.engine.export import ExportError
    bpy.context.scene.camera = None
    with pytest.raises(ExportError, match="no active camera"):
        export(bpy)


# --------------------------------------------------------------------------- engine (end to end)

def emissive_plane(bpy, y0, y1, strength=2.0):
    """A camera-facing emitter at z = -5 covering x in [-10, 10], y in [y0, y1]."""
    ob = add_mesh(bpy, "Emitter", [(-10, y0, -5), (10, y0, -5), (10, y1, -5), (-10, y1, -5)],
                  [(0, 1, 2, 3)])
    mat = bpy.data.materials.new("Glow")
    if mat.node_tree is None:
        mat.use_nodes = True
    nt = mat.node_tree
    em = nt.nodes.new("ShaderNodeEmission")
    em.inputs["Strength"].default_value = strength
    nt.links.new(em.outputs[0], nt.get_output_node("ALL").inputs["Surface"])
    ob.data.materials.append(mat)
    return ob


def render_engine(bpy, tmp_path, name="out.exr", w=16, h=8, passes=1):
    from kaustika.engine import batch
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = w, h
    batch.apply_overrides(scene, passes=passes, time_limit=0.0, algorithm="pt", seed=1)
    path = batch.set_output(scene, str(tmp_path / name))
    batch.render(scene)
    return batch.read_image(path), batch.last_stats()


def test_engine_rows_top_first(bpy, tmp_path):
    emissive_plane(bpy, 0.0, 10.0)                       # the upper half of the view
    img, stats = render_engine(bpy, tmp_path)
    assert img.shape == (8, 16, 4) and np.all(np.isfinite(img))
    assert img[:3, :, :3].mean() == pytest.approx(2.0, rel=0.02)   # file rows top first
    assert img[-3:, :, :3].max() == 0.0
    assert stats["passes"] == 1 and stats["error"] is None
    assert stats["phases"]["export"] >= 0 and stats["export"]["triangles"] == 2


def test_engine_border_with_and_without_crop(bpy, tmp_path):
    emissive_plane(bpy, -10.0, 0.0)                      # the lower half of the view
    r = bpy.context.scene.render
    r.use_border = True
    r.border_min_x, r.border_max_x, r.border_min_y, r.border_max_y = 0.5, 1.0, 0.0, 0.5
    r.use_crop_to_border = True
    img, stats = render_engine(bpy, tmp_path, "crop.exr", w=40, h=20)
    assert img.shape == (10, 20, 4) and (stats["width"], stats["height"]) == (20, 10)
    # the border sees the emitter (its first row straddles the emitter's edge: the
    # 1.5 px pixel filter takes some samples from above it)
    assert img[1:, :, :3].min() > 1.5
    r.use_crop_to_border = False
    img, _ = render_engine(bpy, tmp_path, "nocrop.exr", w=40, h=20)
    assert img.shape == (20, 40, 4)
    assert img[12:, 22:, :3].min() > 1.5                 # bottom right, inside the border
    assert img[:8, :, :3].max() == 0.0 and img[:, :18, :3].max() == 0.0


def test_engine_reports_invalid_settings(bpy, tmp_path):
    from kaustika.engine import batch
    scene = bpy.context.scene
    scene.render.engine = "KAUSTIKA"
    scene.render.resolution_x, scene.render.resolution_y = 8, 8
    scene.kaustika.passes = 0
    scene.kaustika.time_limit = 0.0                      # never stops: refused with a reason
    batch.set_output(scene, str(tmp_path / "bad.exr"))
    with pytest.raises(batch.BatchError, match="passes and time_limit are both 0"):
        batch.render(scene)


# --------------------------------------------------------------------------- command line

def run_cli(*argv):
    from kaustika.engine.cli import main
    return main(list(argv))


@pytest.fixture
def cube_blend(bpy, tmp_path):
    scene = bpy.context.scene
    scene.render.engine = "KAUSTIKA"
    scene.render.resolution_x, scene.render.resolution_y = 16, 8
    emissive_plane(bpy, 0.0, 10.0)
    path = str(tmp_path / "scene.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    return path


def one_line(capsys):
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("kaustika:")]
    assert len(err) == 1, err
    return err[0]


def test_cli_missing_file(capsys, tmp_path):
    assert run_cli("render", str(tmp_path / "nope.blend"), "-o", str(tmp_path / "o.exr")) == 2
    assert "no such file" in one_line(capsys)


def test_cli_corrupt_file(capsys, tmp_path):
    bad = tmp_path / "bad.blend"
    bad.write_bytes(b"not a blend file at all")
    assert run_cli("render", str(bad), "-o", str(tmp_path / "o.exr")) == 2
    assert "not a .blend file" in one_line(capsys)


def test_cli_unknown_setting_and_invalid_values(capsys, cube_blend, tmp_path):
    out = str(tmp_path / "o.exr")
    assert run_cli("render", cube_blend, "-o", out, "--set", "photons=5") == 2
    assert "unknown setting 'photons'" in one_line(capsys)
    assert run_cli("render", cube_blend, "-o", out, "--set", "passes=lots") == 2
    assert "setting 'passes'" in one_line(capsys)
    assert run_cli("render", cube_blend, "-o", out, "--set", "max_depth=-1") == 2
    assert "below the minimum" in one_line(capsys)
    assert run_cli("render", cube_blend, "-o", out, "--algorithm", "magic") == 2
    assert "'magic' is not one of" in one_line(capsys)
    assert run_cli("render", cube_blend, "-o", out, "--resolution", "big") == 2
    assert "WIDTHxHEIGHT" in one_line(capsys)
    assert run_cli("render", cube_blend, "-o", str(tmp_path / "o.jpg")) == 2
    assert ".exr or .png" in one_line(capsys)
    assert run_cli("render", cube_blend) == 2
    assert "required" in one_line(capsys)


def test_cli_no_camera(bpy, capsys, tmp_path):
    bpy.context.scene.camera = None
    bpy.data.objects.remove(bpy.data.objects["Cam"])
    path = str(tmp_path / "nocam.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    assert run_cli("render", path, "-o", str(tmp_path / "o.exr")) == 2
    assert "no camera" in one_line(capsys)


def test_cli_renders_with_overrides_and_stats(capsys, cube_blend, tmp_path):
    import json
    out, stats = str(tmp_path / "o.png"), str(tmp_path / "stats.json")
    rc = run_cli("render", cube_blend, "-o", out, "--passes", "2", "--seed", "3",
                 "--resolution", "12x6", "--algorithm", "pt", "--stats", stats,
                 "--set", "max_depth=2", "--frame", "1")
    assert rc == 0, capsys.readouterr().err
    data = json.load(open(stats))
    assert data["passes"] == 2 and data["settings"]["seed"] == 3
    assert data["settings"]["max_depth"] == 2 and (data["width"], data["height"]) == (12, 6)
    assert "export" in data["phases"] and data["counters"]
    from kaustika.engine import batch
    img = batch.read_image(out)
    assert img.shape == (6, 12, 4) and img[:2, :, :3].mean() > 0.5


# --------------------------------------------------------------------------- UI

def test_properties_mirror_the_settings_table(bpy):
    from kaustika.core.settings import SETTINGS
    group = bpy.context.scene.kaustika
    props = group.bl_rna.properties
    for s in SETTINGS:
        p = props[s.name]
        assert p.name == s.label and p.description == s.description
        assert getattr(group, s.name) == pytest.approx(s.default) if s.kind is float \
            else getattr(group, s.name) == s.default
        if s.items:
            assert [i.identifier for i in p.enum_items] == [i[0] for i in s.items]
        elif s.kind in (int, float):
            if s.minimum is not None:
                assert p.hard_min == pytest.approx(s.minimum)
            if s.maximum is not None:
                assert p.hard_max == pytest.approx(s.maximum, rel=1e-6)
            if s.soft_maximum is not None:
                assert p.soft_max == pytest.approx(s.soft_maximum, rel=1e-6)


def test_panels_and_compat_engines_register_and_unregister():
    import subprocess
    import sys
    code = r"""
import bpy, kaustika
names = ["EEVEE_MATERIAL_PT_surface", "EEVEE_WORLD_PT_surface", "DATA_PT_EEVEE_light",
         "RENDER_PT_format", "RENDER_PT_output", "DATA_PT_lens", "DATA_PT_spot"]
kaustika.register()
assert hasattr(bpy.types, "RENDER_PT_kaustika")
assert all("KAUSTIKA" in getattr(bpy.types, n).COMPAT_ENGINES for n in names)
assert "KAUSTIKA" not in bpy.types.DATA_PT_light.COMPAT_ENGINES
assert "KAUSTIKA" in {e.bl_idname for e in bpy.types.RenderEngine.__subclasses__() if hasattr(e, "bl_idname")}
kaustika.unregister()
assert not hasattr(bpy.types.Scene, "kaustika") and not hasattr(bpy.types, "RENDER_PT_kaustika")
assert not any("KAUSTIKA" in getattr(bpy.types, n).COMPAT_ENGINES for n in names)
print("OK")
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "OK" in proc.stdout, proc.stderr[-2000:]


def test_export_follows_the_frame(bpy):
    ob = add_mesh(bpy, "Moving")
    scene = bpy.context.scene
    ob.location = (0, 0, 0)
    ob.keyframe_insert("location", frame=1)
    ob.location = (4, 0, 0)
    ob.keyframe_insert("location", frame=11)
    scene.frame_set(11)
    assert export(bpy).geometry.vertices[..., 0].mean() == pytest.approx(4.0, abs=1e-5)
    scene.frame_set(6)
    assert export(bpy).geometry.vertices[..., 0].mean() == pytest.approx(2.0, abs=0.5)


def test_curve_geometry_is_exported_once(bpy):
    cu = bpy.data.curves.new("Pipe", "CURVE")
    cu.bevel_depth = 0.1
    sp = cu.splines.new("POLY")
    sp.points.add(1)
    sp.points[1].co = (0, 3, 0, 1)
    ob = bpy.data.objects.new("Pipe", cu)
    bpy.context.scene.collection.objects.link(ob)
    dg = bpy.context.evaluated_depsgraph_get()
    ob_eval = ob.evaluated_get(dg)
    me = ob_eval.to_mesh()
    expected = len(me.loop_triangles)
    ob_eval.to_mesh_clear()
    info = {}
    s = export(bpy, info)
    assert expected > 0 and s.geometry.count == expected and info["instances"] == 1


# --------------------------------------------------------------------------- shader nodes (issue 6)

def node_material(bpy, name):
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:
        mat.use_nodes = True
    nt = mat.node_tree
    for n in list(nt.nodes):
        if n.type != "OUTPUT_MATERIAL":
            nt.nodes.remove(n)
    out = nt.get_output_node("ALL") or nt.nodes.new("ShaderNodeOutputMaterial")
    return mat, nt, out


def material_row(s, name):
    i = s.materials.names.index(name)
    M = s.materials
    return {k: getattr(M, k)[i] for k in ("base_color", "metallic", "roughness", "transmission", "ior",
                                          "specular", "emission", "metal_color", "glass_color", "translucent",
                                          "translucent_color",
                                          "base_color_tex", "roughness_tex", "metallic_tex")}


def test_mix_and_add_shaders_blend_lobe_by_lobe(bpy):
    mat, nt, out = node_material(bpy, "Mix")
    d = nt.nodes.new("ShaderNodeBsdfDiffuse")
    d.inputs["Color"].default_value = (0.8, 0.2, 0.2, 1)
    g = nt.nodes.new("ShaderNodeBsdfGlossy")
    g.inputs["Color"].default_value = (0.9, 0.9, 0.9, 1)
    g.inputs["Roughness"].default_value = 0.3
    mix = nt.nodes.new("ShaderNodeMixShader")
    val = nt.nodes.new("ShaderNodeValue")
    val.outputs[0].default_value = 0.25
    nt.links.new(val.outputs[0], mix.inputs[0])
    nt.links.new(d.outputs[0], mix.inputs[1])
    nt.links.new(g.outputs[0], mix.inputs[2])
    nt.links.new(mix.outputs[0], out.inputs["Surface"])
    add_mesh(bpy, "A").data.materials.append(mat)

    mat2, nt2, out2 = node_material(bpy, "AddEmit")
    d2 = nt2.nodes.new("ShaderNodeBsdfDiffuse")
    rgb = nt2.nodes.new("ShaderNodeRGB")
    rgb.outputs[0].default_value = (0.1, 0.5, 0.3, 1)
    nt2.links.new(rgb.outputs[0], d2.inputs["Color"])
    e = nt2.nodes.new("ShaderNodeEmission")
    e.inputs["Strength"].default_value = 2.0
    add = nt2.nodes.new("ShaderNodeAddShader")
    nt2.links.new(d2.outputs[0], add.inputs[0])
    nt2.links.new(e.outputs[0], add.inputs[1])
    nt2.links.new(add.outputs[0], out2.inputs["Surface"])
    add_mesh(bpy, "B").data.materials.append(mat2)

    mat3, nt3, out3 = node_material(bpy, "HalfTransparent")
    d3 = nt3.nodes.new("ShaderNodeBsdfDiffuse")
    t3 = nt3.nodes.new("ShaderNodeBsdfTransparent")
    mix3 = nt3.nodes.new("ShaderNodeMixShader")
    mix3.inputs[0].default_value = 0.5
    nt3.links.new(d3.outputs[0], mix3.inputs[1])
    nt3.links.new(t3.outputs[0], mix3.inputs[2])
    nt3.links.new(mix3.outputs[0], out3.inputs["Surface"])
    add_mesh(bpy, "C").data.materials.append(mat3)

    mat4, nt4, out4 = node_material(bpy, "QuarterTranslucent")
    d4 = nt4.nodes.new("ShaderNodeBsdfDiffuse")
    d4.inputs["Color"].default_value = (0.8, 0.2, 0.2, 1)
    t4 = nt4.nodes.new("ShaderNodeBsdfTranslucent")
    t4.inputs["Color"].default_value = (0.2, 0.8, 0.2, 1)
    mix4 = nt4.nodes.new("ShaderNodeMixShader")
    mix4.inputs[0].default_value = 0.25
    nt4.links.new(d4.outputs[0], mix4.inputs[1])
    nt4.links.new(t4.outputs[0], mix4.inputs[2])
    nt4.links.new(mix4.outputs[0], out4.inputs["Surface"])
    add_mesh(bpy, "D").data.materials.append(mat4)

    s = export(bpy)
    assert s.warnings == []
    r = material_row(s, "QuarterTranslucent")
    assert r["translucent"] == pytest.approx(0.25) and r["transmission"] == pytest.approx(0.0)
    assert np.allclose(r["base_color"], (0.8, 0.2, 0.2)) and np.allclose(r["translucent_color"], (0.2, 0.8, 0.2))
    r = material_row(s, "Mix")
    assert r["metallic"] == pytest.approx(0.25) and r["transmission"] == pytest.approx(0.0)
    assert np.allclose(r["base_color"], (0.8, 0.2, 0.2))          # the diffuse lobe's own colour
    assert np.allclose(r["metal_color"], 0.9)                      # the glossy lobe's own colour
    assert r["roughness"] == pytest.approx(0.3, abs=1e-6)
    r = material_row(s, "AddEmit")
    assert np.allclose(r["base_color"], (0.1, 0.5, 0.3)) and np.allclose(r["emission"], 2.0)
    r = material_row(s, "HalfTransparent")
    assert r["transmission"] == pytest.approx(0.5) and r["ior"] == pytest.approx(1.0, abs=1e-6)
    assert np.allclose(r["base_color"], 0.8) and np.allclose(r["glass_color"], 1.0)


def _write_png(path, pixels):
    import OpenImageIO as oiio
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, "uint8")
    o = oiio.ImageOutput.create(str(path))
    o.open(str(path), spec)
    o.write_image((np.clip(pixels, 0, 1) * 255 + 0.5).astype(np.uint8))
    o.close()


def test_image_texture_colour_spaces_and_missing_file(bpy, tmp_path):
    png = tmp_path / "half.png"
    _write_png(png, np.full((4, 4, 3), 128 / 255.0))
    rows = {}
    for name, space in (("Srgb", "sRGB"), ("Raw", "Non-Color")):
        mat, nt, out = node_material(bpy, name)
        p = nt.nodes.new("ShaderNodeBsdfPrincipled")
        tex = nt.nodes.new("ShaderNodeTexImage")
        tex.image = bpy.data.images.load(str(png), check_existing=False)
        tex.image.colorspace_settings.name = space
        nt.links.new(tex.outputs["Color"], p.inputs["Base Color"])
        nt.links.new(p.outputs[0], out.inputs["Surface"])
        add_mesh(bpy, name).data.materials.append(mat)
        rows[name] = mat
    mat, nt, out = node_material(bpy, "Missing")
    d = nt.nodes.new("ShaderNodeBsdfDiffuse")
    tex = nt.nodes.new("ShaderNodeTexImage")
    img = bpy.data.images.new("gone", 4, 4)
    img.source = "FILE"
    img.filepath = str(tmp_path / "does_not_exist.png")
    tex.image = img
    nt.links.new(tex.outputs["Color"], d.inputs["Color"])
    nt.links.new(d.outputs[0], out.inputs["Surface"])
    add_mesh(bpy, "M").data.materials.append(mat)
    s = export(bpy)
    T = s.materials.textures
    i = material_row(s, "Srgb")["base_color_tex"]
    j = material_row(s, "Raw")["base_color_tex"]
    k = material_row(s, "Missing")["base_color_tex"]
    assert i >= 0 and j >= 0 and k >= 0 and len({i, j, k}) == 3
    assert np.allclose(T[i].mean(), 0.2158, atol=2e-3)      # sRGB 128/255 -> linear
    assert np.allclose(T[j].mean(), 128 / 255.0, atol=1e-3)  # Non-Color as is
    assert np.allclose(T[k].mean(), (1, 0, 1))               # magenta
    miss = [w for w in s.warnings if "'Missing'" in w]
    assert len(miss) == 1 and "magenta" in miss[0]
    assert not any("'Srgb'" in w or "'Raw'" in w for w in s.warnings)


def test_one_warning_per_material_naming_every_node(bpy):
    mat, nt, out = node_material(bpy, "Many")
    p = nt.nodes.new("ShaderNodeBsdfPrincipled")
    p.inputs["Sheen Weight"].default_value = 0.5
    p.inputs["Alpha"].default_value = 0.5
    bump = nt.nodes.new("ShaderNodeBump")
    nt.links.new(bump.outputs[0], p.inputs["Normal"])
    tl = nt.nodes.new("ShaderNodeBsdfSheen")
    toon = nt.nodes.new("ShaderNodeBsdfToon") if hasattr(bpy.types, "ShaderNodeBsdfToon") else nt.nodes.new("ShaderNodeHoldout")
    add1 = nt.nodes.new("ShaderNodeAddShader")
    add2 = nt.nodes.new("ShaderNodeAddShader")
    nt.links.new(p.outputs[0], add1.inputs[0])
    nt.links.new(tl.outputs[0], add1.inputs[1])
    nt.links.new(add1.outputs[0], add2.inputs[0])
    nt.links.new(toon.outputs[0], add2.inputs[1])
    nt.links.new(add2.outputs[0], out.inputs["Surface"])
    add_mesh(bpy, "X").data.materials.append(mat)
    s = export(bpy)
    ws = [w for w in s.warnings if "'Many'" in w]
    assert len(ws) == 1, s.warnings
    for word in ("Sheen", "Alpha", bump.name, tl.name, toon.name):
        assert word in ws[0], (word, ws[0])


def test_world_environment_texture_and_light_toggles(bpy, tmp_path):
    import OpenImageIO as oiio
    path = str(tmp_path / "env.exr")
    img = np.zeros((8, 16, 3), np.float32)
    img[:4] = (1.0, 2.0, 3.0)          # upper hemisphere (top-down rows)
    o = oiio.ImageOutput.create(path)
    o.open(path, oiio.ImageSpec(16, 8, 3, "float"))
    o.write_image(img)
    o.close()
    world = bpy.data.worlds.new("Env")
    if world.node_tree is None:
        world.use_nodes = True
    nt = world.node_tree
    bg = next(n for n in nt.nodes if n.type == "BACKGROUND")
    bg.inputs["Strength"].default_value = 2.0
    env = nt.nodes.new("ShaderNodeTexEnvironment")
    env.image = bpy.data.images.load(path)
    nt.links.new(env.outputs["Color"], bg.inputs["Color"])
    bpy.context.scene.world = world
    lamp = add_light(bpy, "Shy", "POINT", 10.0)
    lamp.visible_glossy = False
    s = export(bpy)
    assert s.world_texture is not None
    assert np.allclose(s.world_texture.pixels.max(axis=(0, 1)), (2, 4, 6))
    # mean radiance over the sphere: half of it lit -> (1, 2, 3) * 2 / 2
    assert np.allclose(s.world_radiance, (1, 2, 3), rtol=0.02)
    assert not any("World" in w for w in s.warnings), s.warnings
    # The toggle is exported; every algorithm honours it (tests/core/test_light_visibility*.py).
    i = s.lights.names.index("Shy")
    assert not s.lights.visible_glossy[i] and s.lights.visible_diffuse[i] and s.lights.visible_transmission[i]
    assert s.lights.hidden_categories()[i] == 2
    assert not any("'Shy'" in w for w in s.warnings), s.warnings


def test_principled_subsurface_columns_and_methods(bpy):
    mat = bpy.data.materials.new("Wax")
    if mat.node_tree is None:
        mat.use_nodes = True
    p = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    p.inputs["Subsurface Weight"].default_value = 0.75
    p.inputs["Subsurface Radius"].default_value = (1.0, 0.5, 0.25)
    p.inputs["Subsurface Scale"].default_value = 0.2
    p.inputs["Subsurface Anisotropy"].default_value = 0.3
    add_mesh(bpy, "W").data.materials.append(mat)
    skin = bpy.data.materials.new("Skin")
    if skin.node_tree is None:
        skin.use_nodes = True
    q = next(n for n in skin.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    q.subsurface_method = "RANDOM_WALK_SKIN"
    q.inputs["Subsurface Weight"].default_value = 1.0
    q.inputs["Subsurface IOR"].default_value = 1.3      # an input of Random Walk (Skin) only
    add_mesh(bpy, "S").data.materials.append(skin)
    s = export(bpy)
    M = s.materials
    i = M.names.index("Wax")
    assert M.subsurface[i] == pytest.approx(0.75)
    assert np.allclose(M.subsurface_radius[i], (1.0, 0.5, 0.25))
    assert M.subsurface_scale[i] == pytest.approx(0.2) and M.subsurface_anisotropy[i] == pytest.approx(0.3)
    # Random Walk is rendered as Cycles does: no warning; Skin is approximated by it, named.
    assert not any("'Wax'" in w for w in s.warnings), s.warnings
    assert any("'Skin'" in w and "Random Walk (Skin)" in w for w in s.warnings), s.warnings
    j = M.names.index("Skin")
    assert M.subsurface[j] == pytest.approx(1.0) and M.subsurface_ior[j] == pytest.approx(1.3)


def test_subsurface_scattering_node_columns_and_method(bpy):
    """The Subsurface Scattering node alone: the whole closure is the walk (weight 1), its
    Radius and Scale read as the Principled BSDF's Subsurface inputs; Christensen-Burley is
    named as approximated by Random Walk."""
    mat = bpy.data.materials.new("Jade")
    if mat.node_tree is None:
        mat.use_nodes = True
    nodes = mat.node_tree.nodes
    for n in list(nodes):
        if n.type == "BSDF_PRINCIPLED":
            nodes.remove(n)
    sss = nodes.new("ShaderNodeSubsurfaceScattering")
    sss.inputs["Radius"].default_value = (0.5, 1.0, 2.0)
    sss.inputs["Scale"].default_value = 0.3
    sss.falloff = "BURLEY"
    out = next(n for n in nodes if n.type == "OUTPUT_MATERIAL")
    mat.node_tree.links.new(sss.outputs["BSSRDF"], out.inputs["Surface"])
    add_mesh(bpy, "J").data.materials.append(mat)
    s = export(bpy)
    M = s.materials
    i = M.names.index("Jade")
    assert M.subsurface[i] == pytest.approx(1.0)
    assert np.allclose(M.subsurface_radius[i], (0.5, 1.0, 2.0)) and M.subsurface_scale[i] == pytest.approx(0.3)
    assert any("'Jade'" in w and "Christensen-Burley" in w and "Random Walk" in w for w in s.warnings), s.warnings
