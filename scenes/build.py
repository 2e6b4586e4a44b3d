"""Build every test and demo scene into scenes/*.blend (or --out DIR).

Run with the project's Python that has the ``bpy`` module::

    .venv/bin/python scenes/build.py            # only rebuilds when something changed
    .venv/bin/python scenes/build.py --force
    .venv/bin/python scenes/build.py --out DIR  # e.g. for another Blender version

The numbers live in ``scenes/params.py`` (shared with ``tests/analytic.py``).  A stamp file
in the output directory holds a hash of this script, params.py and the bpy version, and
whether the Kaustika engine could be registered; the scenes are rebuilt only when that
changes.  Works on bpy 4.2 through 5.x (.blend files are not backwards compatible across
that range, so each Blender version builds its own copy).
"""
from __future__ import annotations

import argparse
import hashlib
import math
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import params as P  # noqa: E402

STAMP = ".build-stamp"


def _source_hash() -> str:
    h = hashlib.sha256()
    for name in ("build.py", "params.py"):
        with open(os.path.join(HERE, name), "rb") as f:
            h.update(f.read())
    return h.hexdigest()[:16]


# ---------------------------------------------------------------------------------------
# helpers (imported lazily so --help works without bpy)

def _bpy():
    import bpy
    return bpy


def register_kaustika() -> bool:
    """Register the add-on so scenes can be saved with engine 'KAUSTIKA'."""
    bpy = _bpy()
    if "KAUSTIKA" in _engine_ids():
        return True
    try:
        import kaustika
        kaustika.register()
    except Exception as exc:  # the engine is not there yet: keep the default engine
        print(f"build.py: Kaustika not registered ({type(exc).__name__}: {exc}); "
              "scenes keep the default engine", file=sys.stderr)
        return False
    return "KAUSTIKA" in _engine_ids()


def _engine_ids() -> set:
    bpy = _bpy()
    return {getattr(c, "bl_idname", None) for c in bpy.types.RenderEngine.__subclasses__()}


def new_scene(name: str, use_kaustika: bool):
    bpy = _bpy()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    w, h = P.RESOLUTION[name]
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = w, h, 100
    r.dither_intensity = 0.0
    r.film_transparent = False
    r.filter_size = 1.5            # Blackman-Harris width Kaustika samples (Cycles' default)
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    r.image_settings.file_format = "OPEN_EXR"
    r.image_settings.color_depth = "32"
    scene.frame_start = scene.frame_end = scene.frame_current = 1
    # Cycles settings of the file itself (the test fixture sets its own recipe anyway).
    c = scene.cycles
    c.device = "CPU"
    c.samples = 64
    c.use_denoising = False
    c.use_adaptive_sampling = False
    c.seed = 0
    c.blur_glossy = 0.0
    c.caustics_reflective = c.caustics_refractive = True
    c.sample_clamp_direct = c.sample_clamp_indirect = 0.0
    c.pixel_filter_type = "BLACKMAN_HARRIS"
    c.filter_width = 1.5
    c.max_bounces = c.diffuse_bounces = c.glossy_bounces = c.transmission_bounces = 12
    if use_kaustika:
        r.engine = "KAUSTIKA"
    # World: black background.
    world = bpy.data.worlds.new("World")
    scene.world = world
    _ensure_nodes(world)
    bg = world.node_tree.nodes.get("Background")
    if bg is not None:
        bg.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
        bg.inputs["Strength"].default_value = 0.0
    world.color = (0.0, 0.0, 0.0)
    return scene


def _ensure_nodes(idblock):
    if idblock.node_tree is None:  # Blender < 5.0: node trees only on request
        idblock.use_nodes = True


def material(name, shader="DIFFUSE", color=(0.8, 0.8, 0.8), **kw):
    """A material with one shader node feeding the output (node names looked up by type)."""
    bpy = _bpy()
    mat = bpy.data.materials.new(name)
    _ensure_nodes(mat)
    nt = mat.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    rgba = (*color, 1.0)
    if shader == "DIFFUSE":
        node = nt.nodes.new("ShaderNodeBsdfDiffuse")
        node.inputs["Color"].default_value = rgba
        node.inputs["Roughness"].default_value = 0.0
    elif shader == "EMISSION":
        node = nt.nodes.new("ShaderNodeEmission")
        node.inputs["Color"].default_value = rgba
        node.inputs["Strength"].default_value = kw.get("strength", 1.0)
    elif shader == "PRINCIPLED":
        node = nt.nodes.new("ShaderNodeBsdfPrincipled")
        node.inputs["Base Color"].default_value = rgba
        for key, socket in (("metallic", "Metallic"), ("roughness", "Roughness"), ("ior", "IOR"),
                            ("transmission", "Transmission Weight"),
                            ("specular", "Specular IOR Level"),
                            ("emission_strength", "Emission Strength")):
            if key in kw:
                node.inputs[socket].default_value = kw[key]
        if "emission_color" in kw:
            node.inputs["Emission Color"].default_value = (*kw["emission_color"], 1.0)
    else:
        raise ValueError(shader)
    nt.links.new(node.outputs[0], out.inputs["Surface"])
    mat.diffuse_color = rgba  # viewport colour
    return mat


def mesh_object(name, verts, faces, mat, smooth=False):
    bpy = _bpy()
    me = bpy.data.meshes.new(name)
    me.from_pydata([tuple(v) for v in verts], [], [tuple(f) for f in faces])
    me.update()
    if smooth:
        for p in me.polygons:
            p.use_smooth = True
    me.materials.append(mat)
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def quad(name, corners, mat):
    return mesh_object(name, corners, [(0, 1, 2, 3)], mat)


def box_object(name, location, size, rot_z_deg, mat):
    sx, sy, sz = (s / 2 for s in size)
    verts = [(x, y, z) for z in (-sz, sz) for y in (-sy, sy) for x in (-sx, sx)]
    # outward-facing quads of the cube (vertex index = x + 2y + 4z bits)
    faces = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    ob = mesh_object(name, verts, faces, mat)
    ob.location = location
    ob.rotation_euler = (0.0, 0.0, math.radians(rot_z_deg))
    return ob


def sphere_object(name, location, radius, mat, kind="UV", subdivisions=3, segments=48, rings=24,
                  smooth=True):
    import bmesh
    bpy = _bpy()
    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    if kind == "ICO":
        try:
            bmesh.ops.create_icosphere(bm, subdivisions=subdivisions, radius=radius)
        except TypeError:  # very old name of the argument
            bmesh.ops.create_icosphere(bm, subdivisions=subdivisions, diameter=radius)
    else:
        try:
            bmesh.ops.create_uvsphere(bm, u_segments=segments, v_segments=rings, radius=radius)
        except TypeError:
            bmesh.ops.create_uvsphere(bm, u_segments=segments, v_segments=rings, diameter=radius)
    return object_from_bmesh(name, me, bm, mat, location, smooth)


def object_from_bmesh(name, me, bm, mat, location, smooth):
    """Write bm into the mesh me, free it, shade, assign mat and link a new object."""
    bpy = _bpy()
    bm.to_mesh(me)
    bm.free()
    for p in me.polygons:
        p.use_smooth = smooth
    me.materials.append(mat)
    ob = bpy.data.objects.new(name, me)
    ob.location = location
    bpy.context.scene.collection.objects.link(ob)
    return ob


def camera(cfg):
    bpy = _bpy()
    cam = bpy.data.cameras.new("Camera")
    cam.type = cfg["type"]
    if cfg["type"] == "ORTHO":
        cam.ortho_scale = cfg["ortho_scale"]
    else:
        cam.sensor_fit = "AUTO"
        cam.angle = math.radians(cfg["angle_deg"])
    cam.clip_start, cam.clip_end = 0.01, 100.0
    ob = bpy.data.objects.new("Camera", cam)
    ob.location = cfg["location"]
    ob.rotation_euler = cfg.get("rotation", (0.0, 0.0, 0.0))
    bpy.context.scene.collection.objects.link(ob)
    bpy.context.scene.camera = ob
    return ob


def lamp(name, kind, location=(0.0, 0.0, 0.0), rotation=(0.0, 0.0, 0.0), **props):
    bpy = _bpy()
    data = bpy.data.lights.new(name, kind)
    for k, v in props.items():
        setattr(data, k, v)
    ob = bpy.data.objects.new(name, data)
    ob.location = location
    ob.rotation_euler = rotation
    ob.visible_camera = False      # Blender's default for lamps, stated explicitly
    bpy.context.scene.collection.objects.link(ob)
    return ob


# ---------------------------------------------------------------------------------------
# scenes

def cornell_box(name, use_kaustika, light="lamp", glass=False, spheres=False):
    B = P.BOX
    new_scene(name, use_kaustika)
    white = material("White", "DIFFUSE", B["white"])
    red = material("Red", "DIFFUSE", B["red"])
    green = material("Green", "DIFFUSE", B["green"])
    (x0, x1), (y0, y1), (z0, z1) = B["x"], B["y"], B["z"]
    # Normals face into the box.
    quad("Floor", [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0)], white)
    quad("Ceiling", [(x0, y0, z1), (x0, y1, z1), (x1, y1, z1), (x1, y0, z1)], white)
    quad("Back", [(x0, y1, z0), (x1, y1, z0), (x1, y1, z1), (x0, y1, z1)], white)
    quad("Left", [(x0, y0, z0), (x0, y1, z0), (x0, y1, z1), (x0, y0, z1)], red)
    quad("Right", [(x1, y0, z0), (x1, y0, z1), (x1, y1, z1), (x1, y1, z0)], green)
    if spheres:
        S = B["spheres"]
        mirror = material("Mirror", "PRINCIPLED", (1.0, 1.0, 1.0), roughness=0.0, metallic=1.0)
        glass_mat = material("Glass", "PRINCIPLED", (1.0, 1.0, 1.0), transmission=1.0,
                             roughness=0.0, ior=S["glass"]["ior"], metallic=0.0)
        for key, m in (("mirror", mirror), ("glass", glass_mat)):
            sphere_object(f"{key.title()}Ball", S[key]["location"], S[key]["radius"], m,
                          segments=S["segments"], rings=S["rings"])
    else:
        tb = B["tall_block"]
        box_object("TallBlock", tb["location"], tb["size"], tb["rotation_z_deg"], white)
        if glass:
            gs = B["glass_sphere"]
            glass_mat = material("Glass", "PRINCIPLED", (1.0, 1.0, 1.0), transmission=1.0,
                                 roughness=0.0, ior=gs["ior"], metallic=0.0)
            sphere_object("GlassSphere", gs["location"], gs["radius"], glass_mat)
        else:
            sb = B["short_block"]
            box_object("ShortBlock", sb["location"], sb["size"], sb["rotation_z_deg"], white)
    if light == "lamp":
        al = B["area_light"]
        lamp("AreaLight", "AREA", al["location"], shape="SQUARE", size=al["size"], energy=al["power"])
    else:
        eq = B["emissive_quad"]
        h = eq["size"] / 2
        cx, cy, cz = eq["location"]
        emit = material("Emitter", "EMISSION", (1.0, 1.0, 1.0), strength=eq["strength"])
        # Wound so the face normal points down (-Z), towards the box.
        quad("EmissiveQuad", [(cx - h, cy - h, cz), (cx - h, cy + h, cz),
                              (cx + h, cy + h, cz), (cx + h, cy - h, cz)], emit)
    camera(B["camera"])


def furnace(name, use_kaustika):
    F = P.FURNACE
    new_scene(name, use_kaustika)
    mat = material("Furnace", "PRINCIPLED", (F["albedo"],) * 3, roughness=1.0, metallic=0.0,
                   specular=0.0, emission_color=(1.0, 1.0, 1.0), emission_strength=F["emission"])
    # Flat shading: with interpolated normals on a coarse polyhedron the furnace identity
    # L = Le / (1 - a) holds only approximately (shading normals change the cosines).
    sphere_object("Sphere", (0.0, 0.0, 0.0), F["radius"], mat, kind="ICO",
                  subdivisions=F["subdivisions"], smooth=False)
    camera({"type": "PERSP", "angle_deg": 90.0, "location": (0.0, 0.0, 0.0),
            "rotation": (math.radians(70.0), 0.0, math.radians(20.0))})


def lit_plane(name, use_kaustika):
    L = P.LIGHT_SCENES[name]
    new_scene(name, use_kaustika)
    s = P.PLANE["size"] / 2
    mat = material("Plane", "DIFFUSE", (P.PLANE["albedo"],) * 3)
    quad("Plane", [(-s, -s, 0.0), (s, -s, 0.0), (s, s, 0.0), (-s, s, 0.0)], mat)
    kind = L["kind"]
    if kind == "POINT":
        lamp("Light", "POINT", L["location"], energy=L["power"], shadow_soft_size=L["radius"])
    elif kind == "SPOT":
        lamp("Light", "SPOT", L["location"], energy=L["power"], shadow_soft_size=L["radius"],
             spot_size=math.radians(L["spot_size_deg"]), spot_blend=L["spot_blend"])
    elif kind == "SUN":
        lamp("Light", "SUN", (0.0, 0.0, 3.0), (math.radians(L["tilt_deg"]), 0.0, 0.0),
             energy=L["strength"], angle=L["angle"])
    elif kind == "AREA":
        lamp("Light", "AREA", L["location"], shape="SQUARE", size=L["size"], energy=L["power"])
    camera(P.PLANE["camera"])


def mirror_caustic(name, use_kaustika):
    M = P.MIRROR
    new_scene(name, use_kaustika)
    f = M["floor"]
    (x0, x1), (y0, y1) = f["x"], f["y"]
    floor = material("Floor", "DIFFUSE", (f["albedo"],) * 3)
    quad("Floor", [(x0, y0, 0.0), (x1, y0, 0.0), (x1, y1, 0.0), (x0, y1, 0.0)], floor)
    m = M["mirror"]
    mx, (my0, my1), (mz0, mz1) = m["x"], m["y"], m["z"]
    mirror = material("Mirror", "PRINCIPLED", (1.0, 1.0, 1.0), metallic=1.0, roughness=0.0)
    # Normal towards -X (the light's side).
    quad("Mirror", [(mx, my0, mz0), (mx, my0, mz1), (mx, my1, mz1), (mx, my1, mz0)], mirror)
    lamp("Light", "POINT", M["light"]["location"], energy=M["light"]["power"], shadow_soft_size=0.0)
    camera(M["camera"])


def glass_caustic(name, use_kaustika):
    G = P.GLASS_CAUSTIC
    new_scene(name, use_kaustika)
    s = G["floor"]["size"] / 2
    floor = material("Floor", "DIFFUSE", (G["floor"]["albedo"],) * 3)
    quad("Floor", [(-s, -s, 0.0), (s, -s, 0.0), (s, s, 0.0), (-s, s, 0.0)], floor)
    gs = G["sphere"]
    glass = material("Glass", "PRINCIPLED", (1.0, 1.0, 1.0), transmission=1.0, roughness=0.0,
                     ior=gs["ior"], metallic=0.0)
    sphere_object("GlassBall", gs["location"], gs["radius"], glass, segments=gs["segments"],
                  rings=gs["rings"])
    li = G["light"]
    lamp("Light", "POINT", li["location"], energy=li["power"], shadow_soft_size=li["radius"])
    camera(G["camera"])


def fog_caustic(name, use_kaustika):
    glass_caustic(name, use_kaustika)
    bpy = _bpy()
    F = P.FOG_CAUSTIC
    bpy.data.objects.remove(bpy.data.objects["Light"])
    sp = F["spot"]
    lamp("Spot", "SPOT", sp["location"], sp["rotation"], energy=sp["power"], shadow_soft_size=sp["radius"],
         spot_size=math.radians(sp["spot_size_deg"]), spot_blend=sp["spot_blend"])
    tree = bpy.context.scene.world.node_tree
    fog = tree.nodes.new("ShaderNodeVolumeScatter")
    fog.inputs["Density"].default_value = F["fog"]["density"]
    fog.inputs["Anisotropy"].default_value = F["fog"]["anisotropy"]
    out = next(n for n in tree.nodes if n.type == "OUTPUT_WORLD")
    tree.links.new(fog.outputs[0], out.inputs["Volume"])
    bpy.context.scene.cycles.volume_bounces = 12


def instance_on_grid(target, points: tuple, spacing: float):
    """A geometry-nodes object placing ``points`` = (nx, ny) instances of ``target`` on a
    grid (Mesh Grid -> Instance on Points <- Object Info as instance): one object holding
    nx * ny instances of one mesh, as Blender's scatter set-ups do."""
    bpy = _bpy()
    tree = bpy.data.node_groups.new("Scatter", "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = tree.nodes, tree.links
    out = nodes.new("NodeGroupOutput")
    grid = nodes.new("GeometryNodeMeshGrid")
    nx, ny = points
    grid.inputs["Size X"].default_value = spacing * (nx - 1)
    grid.inputs["Size Y"].default_value = spacing * (ny - 1)
    grid.inputs["Vertices X"].default_value = nx
    grid.inputs["Vertices Y"].default_value = ny
    info = nodes.new("GeometryNodeObjectInfo")
    info.inputs["Object"].default_value = target
    info.inputs["As Instance"].default_value = True
    place = nodes.new("GeometryNodeInstanceOnPoints")
    links.new(grid.outputs["Mesh"], place.inputs["Points"])
    links.new(info.outputs["Geometry"], place.inputs["Instance"])
    links.new(place.outputs["Instances"], out.inputs["Geometry"])
    holder = bpy.data.objects.new("Scatter", bpy.data.meshes.new("Scatter"))
    holder.modifiers.new("Scatter", "NODES").node_group = tree
    bpy.context.scene.collection.objects.link(holder)
    return holder


def instances_10k(name, use_kaustika):
    I = P.INSTANCES
    new_scene(name, use_kaustika)
    nx, ny = I["grid"]
    half_x, half_y = I["spacing"] * nx / 2 + 1.0, I["spacing"] * ny / 2 + 1.0
    floor = material("Floor", "DIFFUSE", I["floor"])
    quad("Floor", [(-half_x, -half_y, -I["radius"]), (half_x, -half_y, -I["radius"]),
                   (half_x, half_y, -I["radius"]), (-half_x, half_y, -I["radius"])], floor)
    ball = sphere_object("Ball", (0.0, 0.0, 0.0), I["radius"], material("Ball", "DIFFUSE", I["sphere"]),
                         segments=I["segments"], rings=I["rings"])
    # The source sphere renders only through its instances (as a scatter's source object).
    ball.hide_render = True
    instance_on_grid(ball, I["grid"], I["spacing"])
    sun = I["sun"]
    lamp("Sun", "SUN", (0.0, 0.0, 5.0), (math.radians(sun["tilt_deg"]), 0.0, 0.0), energy=sun["strength"])
    camera(I["camera"])


BUILDERS = {
    "demo": lambda n, k: cornell_box(n, k, light="lamp", glass=True),
    "cornell": lambda n, k: cornell_box(n, k, light="lamp"),
    "cornell_emissive": lambda n, k: cornell_box(n, k, light="emissive"),
    "cornell_spheres": lambda n, k: cornell_box(n, k, light="lamp", spheres=True),
    "furnace": furnace,
    "light_point": lit_plane,
    "light_spot": lit_plane,
    "light_sun": lit_plane,
    "light_area": lit_plane,
    "mirror_caustic": mirror_caustic,
    "glass_caustic": glass_caustic,
    "fog_caustic": fog_caustic,
    "instances_10k": instances_10k,
}
assert set(BUILDERS) == set(P.SCENE_NAMES)


def build(out_dir: str, force: bool = False, only: list | None = None) -> list[str]:
    os.makedirs(out_dir, exist_ok=True)
    bpy = _bpy()
    registered = register_kaustika()
    key = f"{_source_hash()} bpy={bpy.app.version_string} kaustika={registered}"
    stamp = os.path.join(out_dir, STAMP)
    names = only or list(P.SCENE_NAMES)
    paths = [os.path.join(out_dir, f"{n}.blend") for n in names]
    if not force and not only and os.path.exists(stamp) and all(map(os.path.exists, paths)):
        with open(stamp) as f:
            if f.read().strip() == key:
                print(f"build.py: scenes up to date in {out_dir}")
                return paths
    for name, path in zip(names, paths):
        BUILDERS[name](name, registered)
        bpy.ops.wm.save_as_mainfile(filepath=path, compress=False)
        print(f"build.py: wrote {path}" + ("" if registered else " (engine not set: Kaustika unavailable)"))
    if not only:
        with open(stamp, "w") as f:
            f.write(key + "\n")
    return paths


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=HERE, help="output directory (default: scenes/)")
    ap.add_argument("--force", action="store_true", help="rebuild even if up to date")
    ap.add_argument("names", nargs="*", help=f"scenes to build (default all: {', '.join(P.SCENE_NAMES)})")
    args = ap.parse_args(argv)
    unknown = [n for n in args.names if n not in BUILDERS]
    if unknown:
        print(f"build.py: unknown scene(s): {', '.join(unknown)}", file=sys.stderr)
        return 2
    build(os.path.abspath(args.out), args.force, args.names or None)
    unregister_kaustika()
    return 0


def unregister_kaustika():
    """bpy 4.2 crashes (SIGSEGV) at interpreter exit while an add-on's Panel is registered;
    unregister as Blender does before quitting."""
    if "KAUSTIKA" in _engine_ids():
        try:
            import kaustika
            kaustika.unregister()
        except Exception:
            pass


if __name__ == "__main__":
    sys.exit(main())
