"""The conformance scenes (issue 6): one feature each, rendered by Kaustika `pt` and by
Cycles in ``tests/blender/test_conformance.py``.

    .venv/bin/python scenes/conformance.py [--out DIR] [--force] [names...]

Writes ``<out>/<case>.blend`` (default ``scenes/conformance/``) and the images they use
(``<out>/textures/``: an sRGB checker PNG, a Non-Color gradient PNG, a small lat-long HDR
EXR).  A stamp holds a hash of this file, build.py and the bpy version; nothing is rebuilt
while it matches.

Every material case is the same small stage: a smooth UV sphere (r 0.5) on a grey diffuse
floor, a square area lamp above and to the side, a dim grey world (so mirrors and glass
have something to show), 40 x 40 px.  Light cases replace the lamp; texture cases look at
a textured quad.
"""
from __future__ import annotations

import argparse
import hashlib
import math
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import build as B  # noqa: E402

STAMP = ".build-stamp"
SIZE = 40


def _hash() -> str:
    h = hashlib.sha256()
    for name in ("conformance.py", "build.py"):
        with open(os.path.join(HERE, name), "rb") as f:
            h.update(f.read())
    return h.hexdigest()[:16]


# --------------------------------------------------------------------------- images

def write_images(tex_dir: str) -> dict:
    import numpy as np
    import OpenImageIO as oiio
    os.makedirs(tex_dir, exist_ok=True)

    def write(path, pix, fmt):
        h, w, c = pix.shape
        out = oiio.ImageOutput.create(path)
        out.open(path, oiio.ImageSpec(w, h, c, fmt))
        out.write_image(pix)
        out.close()
    paths = {}
    # 8 x 8 checker of an orange and a blue (display-encoded sRGB bytes), 64 x 64 px.
    y, x = np.mgrid[0:64, 0:64]
    odd = ((x // 8 + y // 8) % 2).astype(bool)
    checker = np.where(odd[..., None], np.array([230, 140, 40]), np.array([40, 90, 200])).astype(np.uint8)
    paths["checker"] = os.path.join(tex_dir, "checker_srgb.png")
    write(paths["checker"], checker, "uint8")
    # Horizontal gradient 0.1 .. 0.9 (data), grey.
    g = (0.1 + 0.8 * (x + 0.5) / 64.0)
    grad = np.repeat((g * 255 + 0.5).astype(np.uint8)[..., None], 3, axis=-1)
    paths["gradient"] = os.path.join(tex_dir, "gradient_data.png")
    write(paths["gradient"], grad, "uint8")
    # Lat-long environment 64 x 32: blue-ish sky above, brown ground below, and a small
    # bright "sun" patch (what importance sampling is for).
    h, w = 32, 64
    yy, xx = np.mgrid[0:h, 0:w]
    theta = (yy + 0.5) / h * math.pi          # 0 at the top (zenith)
    sky = np.where((theta < math.pi / 2)[..., None], np.array([0.35, 0.5, 0.8]), np.array([0.25, 0.18, 0.1]))
    env = sky.astype(np.float32)
    env[5:8, 40:44] = (60.0, 55.0, 45.0)
    paths["env"] = os.path.join(tex_dir, "env.exr")
    write(paths["env"], env.astype(np.float32), "float")
    # Egg-crate height field over UV [0,1]^2: h = sin(2 pi 3 u) sin(2 pi 3 v), 128 x 128.
    # Its tangent-space normal map (Non-Color, 8-bit, n = normalize(-s dh/du, -s dh/dv, 1),
    # tilts up to ~40 degrees) and the height itself as a grey image (Non-Color) for Bump.
    n = 128
    c = (np.arange(n) + 0.5) / n
    U, V = np.meshgrid(c, c[::-1])            # top-down rows: row 0 is v = 1
    k = 2.0 * math.pi * 3.0
    slope = 0.045
    hu = slope * k * np.cos(k * U) * np.sin(k * V)
    hv = slope * k * np.sin(k * U) * np.cos(k * V)
    nrm = np.stack([-hu, -hv, np.ones_like(hu)], axis=-1)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    paths["normal"] = os.path.join(tex_dir, "eggcrate_normal.png")
    write(paths["normal"], np.round((0.5 * nrm + 0.5) * 255).astype(np.uint8), "uint8")
    height = 0.5 + 0.5 * np.sin(k * U) * np.sin(k * V)
    paths["height"] = os.path.join(tex_dir, "eggcrate_height.png")
    write(paths["height"], np.repeat(np.round(height * 255).astype(np.uint8)[..., None], 3, axis=-1), "uint8")
    return paths


# --------------------------------------------------------------------------- stage

def begin(name):
    B.P.RESOLUTION[name] = (SIZE, SIZE)
    return B.new_scene(name, B.register_kaustika())


def stage(name, mat, lamp="area", world=0.15, sphere=True):
    """The floor, the ball (with ``mat``), lamp, world and camera of the current scene."""
    scene = B._bpy().context.scene
    world_bg = scene.world.node_tree.nodes.get("Background")
    world_bg.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    world_bg.inputs["Strength"].default_value = world
    floor = B.material("Floor", "DIFFUSE", (0.5, 0.5, 0.5))
    s = 3.0
    B.quad("Floor", [(-s, -s, 0.0), (s, -s, 0.0), (s, s, 0.0), (-s, s, 0.0)], floor)
    if sphere:
        uv_sphere("Ball", (0.0, 0.0, 0.5), 0.5, mat)
    if lamp == "area":
        B.lamp("Lamp", "AREA", (1.2, -0.8, 2.2), (math.radians(30), math.radians(25), 0.0),
               shape="SQUARE", size=1.0, energy=150.0)
    B.camera({"type": "PERSP", "angle_deg": 30.0, "location": (0.0, -3.0, 1.9),
              "rotation": (math.radians(62.0), 0.0, 0.0)})
    return scene


def uv_sphere(name, location, radius, mat, segments=32, rings=16):
    """A smooth UV sphere with its UV map (bmesh's calc_uvs), as Add > UV Sphere makes."""
    import bmesh
    bpy = B._bpy()
    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    uv = bm.loops.layers.uv.new("UVMap")
    bmesh.ops.create_uvsphere(bm, u_segments=segments, v_segments=rings, radius=radius, calc_uvs=True)
    del uv
    return B.object_from_bmesh(name, me, bm, mat, location, smooth=True)


def nodes(mat):
    nt = mat.node_tree
    return nt, nt.get_output_node("ALL") or next(n for n in nt.nodes if n.type == "OUTPUT_MATERIAL")


def shader_material(name, idname, output="Surface", **inputs):
    """A material with one shader node ``idname`` on its output's ``output`` socket;
    ``inputs`` set its socket defaults (underscores for spaces); ``distribution=`` sets that
    property."""
    bpy = B._bpy()
    mat = bpy.data.materials.new(name)
    B._ensure_nodes(mat)
    nt = mat.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    node = nt.nodes.new(idname)
    for key, value in inputs.items():
        if key == "distribution":
            node.distribution = value
            continue
        sock = node.inputs[key.replace("_", " ")]
        if isinstance(value, tuple) and len(value) == 3:
            value = (*value, 1.0)
        sock.default_value = value
    nt.links.new(node.outputs[0], out.inputs[output])
    return mat, node


def mix_material(name, a, b, fac=0.5, add=False, fac_node=None):
    """Mix (or Add) of two shader nodes given as (idname, inputs) pairs."""
    mat, _ = shader_material(name, "ShaderNodeMixShader" if not add else "ShaderNodeAddShader")
    nt, out = nodes(mat)
    mix = next(n for n in nt.nodes if n.type in ("MIX_SHADER", "ADD_SHADER"))
    first = 0 if add else 1
    if not add:
        mix.inputs[0].default_value = fac
        if fac_node is not None:
            nt.links.new(fac_node(nt), mix.inputs[0])
    for slot, (idname, inputs) in enumerate((a, b)):
        node = nt.nodes.new(idname)
        for key, value in inputs.items():
            if key == "distribution":
                node.distribution = value
                continue
            if isinstance(value, tuple) and len(value) == 3:
                value = (*value, 1.0)
            node.inputs[key.replace("_", " ")].default_value = value
        nt.links.new(node.outputs[0], mix.inputs[first + slot])
    return mat


def image_node(nt, path, colorspace):
    bpy = B._bpy()
    tex = nt.nodes.new("ShaderNodeTexImage")
    tex.image = bpy.data.images.load(path, check_existing=True)
    tex.image.colorspace_settings.name = colorspace
    return tex


# --------------------------------------------------------------------------- cases

def case(f):
    """Register a case; the new empty scene exists before its body runs."""
    def run(name):
        begin(name)
        f(name)
    CASES[f.__name__] = run
    return f


CASES: dict = {}
IMAGES: dict = {}

ORANGE = (0.8, 0.35, 0.1)


@case
def principled_dielectric(name):
    mat, _ = shader_material(name, "ShaderNodeBsdfPrincipled", Base_Color=ORANGE, Roughness=0.4)
    stage(name, mat)


@case
def principled_metal(name):
    mat, _ = shader_material(name, "ShaderNodeBsdfPrincipled", Base_Color=(0.9, 0.7, 0.4), Metallic=1.0,
                             Roughness=0.3)
    stage(name, mat)


@case
def principled_specular(name):
    mat, _ = shader_material(name, "ShaderNodeBsdfPrincipled", Base_Color=(0.1, 0.3, 0.6), Roughness=0.2,
                             Specular_IOR_Level=1.0, IOR=1.6)
    stage(name, mat)


@case
def principled_glass(name):
    mat, _ = shader_material(name, "ShaderNodeBsdfPrincipled", Base_Color=(1.0, 1.0, 1.0),
                             Transmission_Weight=1.0, Roughness=0.0, IOR=1.45)
    stage(name, mat)


@case
def principled_emission(name):
    mat, _ = shader_material(name, "ShaderNodeBsdfPrincipled", Base_Color=(0.2, 0.2, 0.2),
                             Emission_Color=(1.0, 0.6, 0.2), Emission_Strength=3.0)
    stage(name, mat)


@case
def principled_coat(name):
    mat, _ = shader_material(name, "ShaderNodeBsdfPrincipled", Base_Color=ORANGE, Roughness=0.5,
                             Coat_Weight=1.0, Coat_Roughness=0.05)
    stage(name, mat)


@case
def principled_coat_default(name):
    """Blender's default coat roughness 0.03 (alpha 9e-4: a sharp GGX lobe in Cycles, not a
    mirror) lit by a point lamp of radius 0, whose highlight only that lobe can show."""
    mat, _ = shader_material(name, "ShaderNodeBsdfPrincipled", Base_Color=ORANGE, Roughness=0.5,
                             Coat_Weight=1.0)
    stage(name, mat, lamp=None, world=0.05)
    B.lamp("Point", "POINT", (1.0, -1.0, 2.0), energy=200.0, shadow_soft_size=0.0, color=(1.0, 0.9, 0.8))


@case
def principled_coat_tinted(name):
    """A rougher, tinted coat of another IOR, weight 0.8 (the base partly uncoated)."""
    mat, _ = shader_material(name, "ShaderNodeBsdfPrincipled", Base_Color=(0.8, 0.35, 0.1), Roughness=0.5,
                             Coat_Weight=0.8, Coat_Roughness=0.2, Coat_IOR=1.6, Coat_Tint=(0.6, 0.8, 1.0))
    stage(name, mat)


@case
def principled_sheen(name):
    mat, _ = shader_material(name, "ShaderNodeBsdfPrincipled", Base_Color=(0.1, 0.1, 0.4), Roughness=0.5,
                             Sheen_Weight=1.0)
    stage(name, mat)


@case
def principled_subsurface(name):
    # Translucent wax: Random Walk subsurface of mean free paths 1/6 .. 1/20 of the ball
    # (Radius x Scale / (4 pi), Cycles 5.0) under the default specular layer; translucent
    # enough that rendering it diffuse fails the per-pixel test (test_conformance).
    mat, node = shader_material(name, "ShaderNodeBsdfPrincipled", Base_Color=(0.9, 0.7, 0.45), Roughness=0.4,
                                IOR=1.45, Subsurface_Weight=1.0, Subsurface_Scale=1.0)
    node.subsurface_method = "RANDOM_WALK"
    node.inputs["Subsurface Radius"].default_value = (1.0, 0.6, 0.3)
    stage(name, mat)


@case
def diffuse(name):
    mat, _ = shader_material(name, "ShaderNodeBsdfDiffuse", Color=ORANGE, Roughness=0.0)
    stage(name, mat)


@case
def glossy_ggx(name):
    mat, _ = shader_material(name, "ShaderNodeBsdfGlossy", Color=(0.8, 0.8, 0.8), Roughness=0.3,
                             distribution="GGX")
    stage(name, mat)


@case
def glossy_multiscatter(name):
    mat, _ = shader_material(name, "ShaderNodeBsdfGlossy", Color=(0.8, 0.8, 0.8), Roughness=0.6,
                             distribution="MULTI_GGX")
    stage(name, mat)


@case
def glossy_beckmann(name):
    mat, _ = shader_material(name, "ShaderNodeBsdfGlossy", Color=(0.8, 0.8, 0.8), Roughness=0.3,
                             distribution="BECKMANN")
    stage(name, mat)


@case
def glass(name):
    mat, _ = shader_material(name, "ShaderNodeBsdfGlass", Color=(1.0, 1.0, 1.0), Roughness=0.0, IOR=1.5)
    stage(name, mat)


@case
def glass_rough(name):
    """GGX (single-scatter) Glass BSDF, roughness 0.4: rough reflection and refraction."""
    mat, _ = shader_material(name, "ShaderNodeBsdfGlass", Color=(1.0, 1.0, 1.0), Roughness=0.4, IOR=1.5,
                             distribution="GGX")
    stage(name, mat)


@case
def glass_beckmann(name):
    """Glass BSDF with the Beckmann distribution, roughness 0.4."""
    mat, _ = shader_material(name, "ShaderNodeBsdfGlass", Color=(1.0, 1.0, 1.0), Roughness=0.4, IOR=1.5,
                             distribution="BECKMANN")
    stage(name, mat)


@case
def principled_rough_transmission(name):
    """Principled BSDF, transmission 1, roughness 0.25, its default Multiscatter GGX."""
    mat, _ = shader_material(name, "ShaderNodeBsdfPrincipled", Base_Color=(1.0, 1.0, 1.0),
                             Transmission_Weight=1.0, Roughness=0.25, IOR=1.45)
    stage(name, mat)


@case
def refraction(name):
    mat, _ = shader_material(name, "ShaderNodeBsdfRefraction", Color=(1.0, 1.0, 1.0), Roughness=0.0, IOR=1.5)
    stage(name, mat)


@case
def refraction_rough(name):
    """Refraction BSDF, GGX roughness 0.3: rough transmission without Fresnel reflection."""
    mat, _ = shader_material(name, "ShaderNodeBsdfRefraction", Color=(1.0, 1.0, 1.0), Roughness=0.3, IOR=1.5,
                             distribution="GGX")
    stage(name, mat)


@case
def transparent(name):
    mat, _ = shader_material(name, "ShaderNodeBsdfTransparent", Color=(0.9, 0.6, 0.3))
    stage(name, mat)


@case
def translucent(name):
    mat, _ = shader_material(name, "ShaderNodeBsdfTranslucent", Color=(0.8, 0.8, 0.8))
    stage(name, mat)


@case
def mix_diffuse_translucent(name):
    """Mix of a red Diffuse and a green Translucent (0.4): both lobes with their own colours."""
    mat = mix_material(name, ("ShaderNodeBsdfDiffuse", dict(Color=(0.8, 0.2, 0.2))),
                       ("ShaderNodeBsdfTranslucent", dict(Color=(0.2, 0.8, 0.3))), fac=0.4)
    stage(name, mat)


@case
def emission(name):
    mat, _ = shader_material(name, "ShaderNodeEmission", Color=(0.3, 0.6, 1.0), Strength=2.0)
    stage(name, mat)


@case
def mix_diffuse_glossy(name):
    mat = mix_material(name, ("ShaderNodeBsdfDiffuse", {"Color": ORANGE}),
                       ("ShaderNodeBsdfGlossy", {"Color": (0.9, 0.9, 0.9), "Roughness": 0.2,
                                                 "distribution": "GGX"}), fac=0.3)
    stage(name, mat)


@case
def mix_diffuse_transparent(name):
    mat = mix_material(name, ("ShaderNodeBsdfDiffuse", {"Color": ORANGE}),
                       ("ShaderNodeBsdfTransparent", {"Color": (1.0, 1.0, 1.0)}), fac=0.5)
    stage(name, mat)


@case
def mix_texture_factor(name):
    def fac(nt):
        return image_node(nt, IMAGES["gradient"], "Non-Color").outputs["Color"]
    mat = mix_material(name, ("ShaderNodeBsdfDiffuse", {"Color": ORANGE}),
                       ("ShaderNodeBsdfDiffuse", {"Color": (0.1, 0.3, 0.8)}), fac_node=fac)
    stage(name, mat)


@case
def add_diffuse_emission(name):
    mat = mix_material(name, ("ShaderNodeBsdfDiffuse", {"Color": (0.3, 0.3, 0.3)}),
                       ("ShaderNodeEmission", {"Color": (1.0, 0.5, 0.2), "Strength": 1.0}), add=True)
    stage(name, mat)


@case
def rgb_value_inputs(name):
    mat, node = shader_material(name, "ShaderNodeBsdfPrincipled")
    nt, _ = nodes(mat)
    rgb = nt.nodes.new("ShaderNodeRGB")
    rgb.outputs[0].default_value = (0.2, 0.7, 0.3, 1.0)
    val = nt.nodes.new("ShaderNodeValue")
    val.outputs[0].default_value = 0.25
    nt.links.new(rgb.outputs[0], node.inputs["Base Color"])
    nt.links.new(val.outputs[0], node.inputs["Roughness"])
    stage(name, mat)


def _textured(name, key, space, socket="Base Color", shader="ShaderNodeBsdfPrincipled", **inputs):
    mat, node = shader_material(name, shader, **inputs)
    nt, _ = nodes(mat)
    tex = image_node(nt, IMAGES[key], space)
    nt.links.new(tex.outputs["Color"], node.inputs[socket])
    return mat


@case
def image_srgb(name):
    stage(name, _textured(name, "checker", "sRGB", Roughness=0.5))


@case
def image_noncolor(name):
    stage(name, _textured(name, "gradient", "Non-Color", shader="ShaderNodeBsdfDiffuse", socket="Color"))


@case
def image_roughness(name):
    mat = _textured(name, "gradient", "Non-Color", socket="Roughness", Base_Color=(0.9, 0.9, 0.9), Metallic=1.0)
    # Single-scatter GGX: this case is about the texture (glossy_multiscatter shows the
    # multiscatter gap: -2.0 % here with Principled's default MULTI_GGX).
    next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED").distribution = "GGX"
    stage(name, mat)


def _mix_textured(name, other, fac):
    """Mix(Diffuse with the sRGB checker, ``other``) -- a textured lobe inside a mix."""
    mat = mix_material(name, ("ShaderNodeBsdfDiffuse", {}), other, fac=fac)
    nt, _ = nodes(mat)
    d = next(n for n in nt.nodes if n.type == "BSDF_DIFFUSE")
    nt.links.new(image_node(nt, IMAGES["checker"], "sRGB").outputs["Color"], d.inputs["Color"])
    return mat


@case
def mix_textured_glossy(name):
    stage(name, _mix_textured(name, ("ShaderNodeBsdfGlossy", {"Color": (0.9, 0.9, 0.9), "Roughness": 0.2,
                                                              "distribution": "GGX"}), 0.3))


@case
def mix_textured_emission(name):
    stage(name, _mix_textured(name, ("ShaderNodeEmission", {"Color": (1.0, 0.5, 0.2), "Strength": 2.0}), 0.4))


@case
def image_missing(name):
    bpy = B._bpy()
    mat, node = shader_material(name, "ShaderNodeBsdfDiffuse")
    nt, _ = nodes(mat)
    tex = nt.nodes.new("ShaderNodeTexImage")
    img = bpy.data.images.new("missing", 4, 4)
    img.source = "FILE"
    img.filepath = "//textures/this_file_does_not_exist.png"
    tex.image = img
    nt.links.new(tex.outputs["Color"], node.inputs["Color"])
    stage(name, mat)


def plane_stage(name, mat, size=64):
    """A 2 m x 2 m plane with the UV map [0,1]^2 (u along +x, v along +y) seen from straight
    above, lit by a square area lamp low on the +x side (light arriving ~26 degrees over the
    horizon: normals tilted towards it brighten, away from it darken), dim grey world."""
    bpy = B._bpy()
    scene = bpy.context.scene
    scene.render.resolution_x = scene.render.resolution_y = size
    bg = scene.world.node_tree.nodes.get("Background")
    bg.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    bg.inputs["Strength"].default_value = 0.1
    ob = B.quad("Plane", [(-1.0, -1.0, 0.0), (1.0, -1.0, 0.0), (1.0, 1.0, 0.0), (-1.0, 1.0, 0.0)], mat)
    uv = ob.data.uv_layers.new(name="UVMap")
    for loop, corner in zip(ob.data.loops, ((0, 0), (1, 0), (1, 1), (0, 1))):
        uv.data[loop.index].uv = corner
    B.lamp("Lamp", "AREA", (2.5, 0.0, 1.2), (0.0, math.radians(64.4), 0.0), shape="SQUARE", size=1.0,
           energy=300.0)
    B.camera({"type": "PERSP", "angle_deg": 30.0, "location": (0.0, 0.0, 3.2), "rotation": (0.0, 0.0, 0.0)})
    return scene


def _normal_mapped(name, shader="ShaderNodeBsdfDiffuse", **inputs):
    mat, node = shader_material(name, shader, **inputs)
    nt, _ = nodes(mat)
    nm = nt.nodes.new("ShaderNodeNormalMap")
    nm.space = "TANGENT"
    nt.links.new(image_node(nt, IMAGES["normal"], "Non-Color").outputs["Color"], nm.inputs["Color"])
    nt.links.new(nm.outputs["Normal"], node.inputs["Normal"])
    return mat


@case
def normal_map(name):
    """Tangent-space Normal Map on a diffuse plane (the flat plane would be uniform)."""
    plane_stage(name, _normal_mapped(name, Color=(0.8, 0.8, 0.8)))


@case
def normal_map_principled(name):
    """The normal map under a glossy Principled BSDF (roughness 0.3, metallic 0.5): mapped
    normals in the specular, metal and diffuse lobes."""
    plane_stage(name, _normal_mapped(name, "ShaderNodeBsdfPrincipled", Base_Color=(0.8, 0.5, 0.3),
                                     Roughness=0.3, Metallic=0.5))


@case
def normal_map_glossy(name):
    """The normal map under a Glossy BSDF (GGX, roughness 0.3): highlights follow the map."""
    plane_stage(name, _normal_mapped(name, "ShaderNodeBsdfGlossy", Color=(0.9, 0.8, 0.6), Roughness=0.3,
                                     distribution="GGX"))


@case
def bump(name):
    """Bump node on the egg-crate height image (Non-Color), Distance 0.1 m: slopes up to
    ~25 degrees on the diffuse plane."""
    mat, node = shader_material(name, "ShaderNodeBsdfDiffuse", Color=(0.8, 0.8, 0.8))
    nt, _ = nodes(mat)
    b = nt.nodes.new("ShaderNodeBump")
    b.inputs["Distance"].default_value = 0.1
    nt.links.new(image_node(nt, IMAGES["height"], "Non-Color").outputs["Color"], b.inputs["Height"])
    nt.links.new(b.outputs["Normal"], node.inputs["Normal"])
    plane_stage(name, mat)


GREY_BALL = ("ShaderNodeBsdfDiffuse", {"Color": (0.7, 0.7, 0.7)})


def grey_ball(name):
    mat, _ = shader_material(name, "ShaderNodeBsdfDiffuse", Color=(0.7, 0.7, 0.7))
    return mat


@case
def light_point_radius(name):
    stage(name, grey_ball(name), lamp=None, world=0.0)
    B.lamp("Point", "POINT", (1.0, -1.0, 2.0), energy=200.0, shadow_soft_size=0.25, color=(1.0, 0.9, 0.8))


@case
def light_point_sphere(name):
    """Soft Falloff off: Cycles' true sphere light, which Kaustika's sphere lamp is."""
    stage(name, grey_ball(name), lamp=None, world=0.0)
    ob = B.lamp("Point", "POINT", (1.0, -1.0, 2.0), energy=200.0, shadow_soft_size=0.25, color=(1.0, 0.9, 0.8))
    ob.data.use_soft_falloff = False


def soft_falloff_stage(name):
    """The grey ball, the floor and a grey back wall 0.8 m behind the ball's centre (the
    upper half of the frame), no world: Soft Falloff lamps close to the wall and the floor,
    where it matters (irradiance I / (d^2 + r^2) instead of the sphere's I / d^2)."""
    stage(name, grey_ball(name), lamp=None, world=0.0)
    s = 3.0
    B.quad("Wall", [(-s, 0.8, 0.0), (s, 0.8, 0.0), (s, 0.8, s), (-s, 0.8, s)],
           B.material("Wall", "DIFFUSE", (0.5, 0.5, 0.5)))


@case
def light_point_soft_10cm(name):
    """Soft Falloff on (Blender's default), radius 0.1 m, 25 cm from the wall, 35 cm above the floor."""
    soft_falloff_stage(name)
    B.lamp("Point", "POINT", (0.55, 0.55, 0.35), energy=20.0, shadow_soft_size=0.1, color=(1.0, 0.9, 0.8))


@case
def light_point_soft_30cm(name):
    """Soft Falloff on, radius 0.3 m, 40 cm from the wall, 26 cm from the ball."""
    soft_falloff_stage(name)
    B.lamp("Point", "POINT", (-0.6, 0.4, 0.75), energy=40.0, shadow_soft_size=0.3, color=(0.8, 0.9, 1.0))


@case
def light_spot_soft(name):
    """Soft Falloff on, a spot of radius 0.15 m 35 cm from the wall, aimed at it and a little down."""
    soft_falloff_stage(name)
    B.lamp("Spot", "SPOT", (0.3, 0.45, 0.9), (math.radians(80), 0.0, 0.0), energy=60.0, shadow_soft_size=0.15,
           spot_size=math.radians(100), spot_blend=0.3)


@case
def light_spot_blend(name):
    stage(name, grey_ball(name), lamp=None, world=0.0)
    B.lamp("Spot", "SPOT", (0.0, -1.0, 3.0), (math.radians(20), 0.0, 0.0), energy=400.0,
           shadow_soft_size=0.1, spot_size=math.radians(50), spot_blend=0.4)


@case
def light_sun_angle(name):
    stage(name, grey_ball(name), lamp=None, world=0.0)
    B.lamp("Sun", "SUN", (0.0, 0.0, 3.0), (math.radians(35), math.radians(20), 0.0), energy=3.0,
           angle=math.radians(10))


@case
def light_area_disk(name):
    stage(name, grey_ball(name), lamp=None, world=0.0)
    B.lamp("Disk", "AREA", (-1.0, -1.0, 2.0), (math.radians(30), math.radians(-30), 0.0), shape="DISK",
           size=1.0, energy=150.0)


@case
def light_area_ellipse(name):
    stage(name, grey_ball(name), lamp=None, world=0.0)
    B.lamp("Ellipse", "AREA", (0.8, -0.8, 2.0), (math.radians(30), math.radians(30), 0.0), shape="ELLIPSE",
           size=1.4, size_y=0.5, energy=150.0)


@case
def light_area_rectangle(name):
    stage(name, grey_ball(name), lamp=None, world=0.0)
    B.lamp("Rect", "AREA", (0.8, -0.8, 2.0), (math.radians(30), math.radians(30), 0.0), shape="RECTANGLE",
           size=1.4, size_y=0.5, energy=150.0)


def _hidden_lamp_stage(name, toggle):
    """A Principled ball with a strong rough specular layer under the stage's area lamp with
    one ray visibility toggle off (Object > Visibility > Ray Visibility)."""
    mat, _ = shader_material(name, "ShaderNodeBsdfPrincipled", Base_Color=ORANGE, Roughness=0.3,
                             Specular_IOR_Level=1.0)
    scene = stage(name, mat)
    setattr(scene.objects["Lamp"], toggle, False)


@case
def light_hidden_diffuse(name):
    """The lamp lights the ball's specular layer only; the floor sees the world and the ball."""
    _hidden_lamp_stage(name, "visible_diffuse")


@case
def light_hidden_glossy(name):
    """The lamp lights diffuse surfaces only: no highlight on the ball."""
    _hidden_lamp_stage(name, "visible_glossy")


@case
def light_hidden_transmission(name):
    """A rough glass ball under a lamp hidden from transmission: its reflections stay, what
    reaches the ball's inside and the floor through it does not."""
    mat, _ = shader_material(name, "ShaderNodeBsdfGlass", Color=(1.0, 1.0, 1.0), Roughness=0.2, IOR=1.45,
                             distribution="GGX")
    scene = stage(name, mat)
    scene.objects["Lamp"].visible_transmission = False


@case
def light_emissive_mesh(name):
    stage(name, grey_ball(name), lamp=None, world=0.0)
    emit = B.material("Emitter", "EMISSION", (1.0, 0.8, 0.6), strength=8.0)
    # A small quad facing down-ish, and a dimmer, larger one: power-proportional sampling.
    B.quad("Emitter", [(0.6, -0.9, 1.8), (0.6, -0.3, 1.8), (1.2, -0.3, 1.8), (1.2, -0.9, 1.8)], emit)
    dim = B.material("DimEmitter", "EMISSION", (0.6, 0.7, 1.0), strength=1.0)
    B.quad("DimEmitter", [(-2.0, 1.5, 0.0), (-2.0, 1.5, 2.0), (2.0, 1.5, 2.0), (2.0, 1.5, 0.0)], dim)


@case
def world_color(name):
    stage(name, grey_ball(name), lamp=None, world=1.0)
    bg = B._bpy().context.scene.world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (0.6, 0.8, 1.0, 1.0)


def hdri_world():
    """The lat-long HDR image (linear) as the world's Background colour."""
    bpy = B._bpy()
    world = bpy.context.scene.world
    nt = world.node_tree
    env = nt.nodes.new("ShaderNodeTexEnvironment")
    env.image = bpy.data.images.load(IMAGES["env"], check_existing=True)
    env.image.colorspace_settings.name = "Linear Rec.709"
    nt.links.new(env.outputs["Color"], nt.nodes["Background"].inputs["Color"])


@case
def world_hdri(name):
    stage(name, grey_ball(name), lamp=None, world=1.0)
    hdri_world()


@case
def user_scene(name):
    """Several features at once, as a Blender user builds a scene (issue 6's check): Principled
    BSDFs at their defaults but for an sRGB image texture on one ball's base colour and a
    Non-Color one on a metal ball's roughness, the HDRI world, and four lamp types (the
    stage's area lamp, a point lamp with radius, a spot with blend, a sun with angle)."""
    stage(name, None, world=0.4, sphere=False)
    checker = _textured(name + "_checker", "checker", "sRGB")
    uv_sphere("CheckerBall", (-0.55, 0.1, 0.45), 0.45, checker)
    metal = _textured(name + "_metal", "gradient", "Non-Color", socket="Roughness", Base_Color=(0.9, 0.75, 0.5),
                      Metallic=1.0)
    uv_sphere("MetalBall", (0.6, 0.3, 0.45), 0.45, metal)
    hdri_world()
    B.lamp("Point", "POINT", (-1.2, -1.0, 1.6), energy=80.0, shadow_soft_size=0.2, color=(1.0, 0.85, 0.7))
    B.lamp("Spot", "SPOT", (0.8, -1.5, 2.5), (math.radians(35), 0.0, math.radians(20)), energy=250.0,
           shadow_soft_size=0.1, spot_size=math.radians(45), spot_blend=0.3)
    B.lamp("Sun", "SUN", (0.0, 0.0, 3.0), (math.radians(50), 0.0, math.radians(-40)), energy=1.0,
           angle=math.radians(5), color=(0.9, 0.95, 1.0))


# --------------------------------------------------------------------------- media (issue 19)
# fog_world: the world's Volume Scatter (global fog); fog_box: a volume-only cube around the
# ball lit by an area and a spot lamp inside it, the camera outside; murky_glass: a glass ball
# holding a Principled Volume (the medium bounded by the glass); absorber: a ball of Volume
# Absorption only.  Cycles renders them with volume bounces (test_conformance CASE_OVERRIDES).

def volume_material(name, idname, surface=None, **inputs):
    """A material whose output's Volume is node ``idname`` (inputs by socket name, underscores
    for spaces); its Surface is ``surface`` (a shader idname) or unconnected."""
    mat, _ = shader_material(name, idname, output="Volume", **inputs)
    if surface is not None:
        nt, out = nodes(mat)
        nt.links.new(nt.nodes.new(surface).outputs[0], out.inputs["Surface"])
    return mat


def cube(name, lo, hi, mat):
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    verts = [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0),
             (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)]
    faces = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    return B.mesh_object(name, verts, faces, mat)


@case
def fog_world(name):
    scene = stage(name, grey_ball(name))
    tree = scene.world.node_tree
    fog = tree.nodes.new("ShaderNodeVolumeScatter")
    fog.inputs["Density"].default_value = 0.15
    fog.inputs["Anisotropy"].default_value = 0.3
    out = tree.get_output_node("ALL") or next(n for n in tree.nodes if n.type == "OUTPUT_WORLD")
    tree.links.new(fog.outputs[0], out.inputs["Volume"])


@case
def fog_box(name):
    stage(name, grey_ball(name), lamp=None)
    fog = volume_material("Fog", "ShaderNodeVolumePrincipled", Color=(0.9, 0.85, 0.8), Density=0.4,
                          Anisotropy=0.2, Absorption_Color=(0.6, 0.6, 0.7))
    cube("FogBox", (-2.0, -1.5, -0.2), (2.0, 2.0, 2.6), fog)    # bottom below the floor: no coplanar faces
    B.lamp("Area", "AREA", (0.9, -0.6, 2.2), (math.radians(30), math.radians(25), 0.0),
           shape="SQUARE", size=0.8, energy=120.0)
    B.lamp("Spot", "SPOT", (-1.2, 0.5, 2.3), (math.radians(-20), math.radians(-25), 0.0),
           energy=300.0, spot_size=math.radians(40.0), spot_blend=0.2)


@case
def fog_glowing(name):
    # A box of glowing fog (Principled Volume emission, issue 19) beside the grey ball under
    # the area lamp: the photon methods emit photons from it; lifted off the floor (no
    # coplanar faces).
    stage(name, grey_ball(name))
    glow = volume_material("GlowingFog", "ShaderNodeVolumePrincipled", Color=(0.8, 0.8, 0.8), Density=0.6,
                           Anisotropy=0.2, Absorption_Color=(0.7, 0.7, 0.7), Emission_Strength=4.0,
                           Emission_Color=(1.0, 0.5, 0.2))
    cube("GlowBox", (-0.8, -0.75, 0.02), (-0.3, -0.25, 0.52), glow)


@case
def murky_glass(name):
    water = volume_material("MurkyWater", "ShaderNodeVolumePrincipled", surface="ShaderNodeBsdfGlass",
                            Color=(0.7, 0.8, 0.9), Density=2.0, Anisotropy=0.5, Absorption_Color=(0.3, 0.6, 0.8))
    stage(name, water)


@case
def absorber(name):
    stage(name, volume_material("Ink", "ShaderNodeVolumeAbsorption", Color=(0.2, 0.5, 0.9), Density=1.5))


@case
def subsurface_slab(name):
    # A thin wax slab (4 cm) standing between the camera and an area lamp that lights only its
    # back: on the camera side it glows with what the random walk carries through (drawn
    # diffuse it would show the room light alone).  Lifted off the floor: no coplanar faces.
    stage(name, None, lamp=None, sphere=False)
    mat, node = shader_material("Wax", "ShaderNodeBsdfPrincipled", Base_Color=(0.9, 0.7, 0.45), Roughness=0.4,
                                IOR=1.45, Subsurface_Weight=1.0, Subsurface_Scale=0.5)
    node.subsurface_method = "RANDOM_WALK"
    node.inputs["Subsurface Radius"].default_value = (1.0, 0.6, 0.3)
    cube("Slab", (-0.7, -0.02, 0.02), (0.7, 0.02, 1.22), mat)
    B.lamp("Back", "AREA", (0.0, 0.8, 0.62), (math.radians(-90.0), 0.0, 0.0), shape="SQUARE", size=1.0,
           energy=100.0)


def build(out_dir: str, force=False, only=None) -> list:
    bpy = B._bpy()
    os.makedirs(out_dir, exist_ok=True)
    IMAGES.update(write_images(os.path.join(out_dir, "textures")))
    registered = B.register_kaustika()
    key = f"{_hash()} bpy={bpy.app.version_string} kaustika={registered}"
    stamp = os.path.join(out_dir, STAMP)
    names = only or list(CASES)
    paths = [os.path.join(out_dir, f"{n}.blend") for n in names]
    if not force and not only and os.path.exists(stamp) and all(map(os.path.exists, paths)):
        with open(stamp) as f:
            if f.read().strip() == key:
                return paths
    for name, path in zip(names, paths):
        CASES[name](name)
        bpy.ops.wm.save_as_mainfile(filepath=path, compress=False, relative_remap=True)
    if not only:
        with open(stamp, "w") as f:
            f.write(key + "\n")
    return paths


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(HERE, "conformance"))
    ap.add_argument("--force", action="store_true")
    ap.add_argument("names", nargs="*")
    args = ap.parse_args(argv)
    bad = [n for n in args.names if n not in CASES]
    if bad:
        print(f"conformance.py: unknown case(s) {', '.join(bad)}", file=sys.stderr)
        return 2
    paths = build(os.path.abspath(args.out), args.force, args.names or None)
    print(f"conformance.py: {len(paths)} scenes in {os.path.abspath(args.out)}")
    B.unregister_kaustika()
    return 0


if __name__ == "__main__":
    sys.exit(main())
