"""Blender shader node trees -> rows of the core's uber material (``core.scene.Materials``).

The surface shader connected to the Material Output is read recursively:

* BSDF nodes map onto the uber parameters (Principled BSDF directly; Diffuse: specular 0;
  Glossy: metallic 1; Glass / Refraction: transmission 1 (Refraction without reflection,
  ``refraction_only``); Transparent: transmission 1 at
  IOR 1, which the core's smooth dielectric passes straight through; Translucent: the
  core's diffuse-transmission lobe, translucent 1; Emission: black base with emission).
* Mix Shader and Add Shader combine their inputs *lobe by lobe*: every row is seen as the
  weights of five lobes -- diffuse D = (1-m)(1-t)(1-l), metal M = m, glass G = (1-m) t,
  translucent L = (1-m)(1-t) l and the dielectric specular layer S = s D -- each with its
  own colour.  A mix sums f_i times
  each weight and each weighted colour, so Mix(Diffuse c1, Glossy c2, f) becomes a diffuse
  lobe of albedo (1-f) c1 plus a metal lobe f c2 exactly as Cycles mixes the closures
  (roughness and IOR, shared by the lobes in the core, are averaged by the glossy / glass
  weights).  Add sums the closures the same way (factors 1 and 1) and the emissions.
* Inputs may be linked to RGB, Value and Image Texture nodes (through reroutes); an Image
  Texture on Base Color (and Roughness / Metallic) is looked up per hit at the mesh's UVs;
  on a Mix factor between shaders that differ in colour alone it becomes a texture of the
  mixed colour (exact); elsewhere (other Mix factors, an emission colour) a texture counts
  with its mean value.
* A shader's Normal input may come from a Normal Map node (tangent or world space) and / or
  a Bump node, each on an Image Texture: the core perturbs the shading normal per hit
  (core.textures.perturb_normals; tangent frames from the mesh's UVs, one per triangle).
* Everything else falls back to something close (grey diffuse for an unknown shader, the
  unlinked value for an unknown input link) and the material gets ONE warning naming
  every node or input concerned.
"""
from __future__ import annotations

import os

import numpy as np

from .colour import to_scene_linear

GREY = (0.8, 0.8, 0.8)
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])   # Cycles' colour-to-float (Rec. 709)
DEFAULT_MATERIAL_NAME = "Kaustika Default"
LOBES = ("d", "m", "g", "l")   # diffuse, metal, glass, translucent (the specular layer rides on diffuse)


def diffuse_row(name, color=GREY):
    return {"name": name, "base_color": tuple(float(c) for c in color[:3]), "metallic": 0.0,
            "roughness": 0.0, "transmission": 0.0, "ior": 1.5, "specular": 0.0,
            "emission": (0.0, 0.0, 0.0)}


def _blender_before(major, minor) -> bool:
    import bpy
    return tuple(bpy.app.version[:2]) < (major, minor)


def source(socket):
    """(node, output socket) feeding ``socket`` through reroutes, or (None, None)."""
    seen = 0
    while socket is not None and socket.is_linked and seen < 64:
        link = socket.links[0]
        if getattr(link, "is_muted", False) or not getattr(link, "is_valid", True):
            return None, None
        node = link.from_node
        if node.type == "REROUTE":
            socket = node.inputs[0] if len(node.inputs) else None
            seen += 1
            continue
        if getattr(node, "mute", False):
            return None, None
        return node, link.from_socket
    return None, None


def follow_link(socket):
    return source(socket)[0]


# --------------------------------------------------------------------------- textures

class TextureTable:
    """Images used by the exported materials, each loaded once (core.textures.Texture)."""

    def __init__(self):
        self.textures: list = []
        self.messages: list = []     # per texture: what went wrong loading it (or [])
        self.index: dict = {}

    def get(self, node, note=None) -> int:
        """Texture index for an Image Texture node; problems go to ``note(msg)``."""
        image = node.image
        key = (None if image is None else image.original.as_pointer(), node.extension, node.interpolation)
        idx = self.index.get(key)
        if idx is None:
            idx = len(self.textures)
            self.warnings = []
            self.textures.append(self._load(node))
            self.messages.append(self.warnings)
            self.index[key] = idx
        if note is not None:
            for msg in self.messages[idx]:
                note(msg)
        return idx

    def constant(self, rgb, name) -> int:
        """Index of a 1 x 1 texture of colour ``rgb`` (an unlinked Normal Map colour)."""
        from ..core.textures import Texture
        key = ("constant", tuple(float(c) for c in rgb[:3]))
        idx = self.index.get(key)
        if idx is None:
            idx = len(self.textures)
            self.textures.append(Texture.constant(rgb[:3], name))
            self.messages.append([])
            self.index[key] = idx
        return idx

    def derived(self, pixels, wrap, interpolation, name, key) -> int:
        """Index of a texture computed from others (bottom-up pixels, as Texture keeps them)."""
        from ..core.textures import Texture
        idx = self.index.get(key)
        if idx is None:
            idx = len(self.textures)
            self.textures.append(Texture(np.ascontiguousarray(pixels, np.float32), wrap, interpolation, name))
            self.messages.append([])
            self.index[key] = idx
        return idx

    def _load(self, node):
        from ..core.textures import MAGENTA, Texture
        image = node.image
        wrap = node.extension if node.extension in ("REPEAT", "EXTEND", "CLIP", "MIRROR") else "REPEAT"
        interp = "Closest" if node.interpolation == "Closest" else "Linear"
        if node.interpolation not in ("Closest", "Linear"):
            self.warnings.append(f"image texture '{node.name}' interpolation {node.interpolation} "
                                 "is rendered as Linear")
        if image is None:
            self.warnings.append(f"image texture '{node.name}' has no image; rendering magenta")
            return Texture.constant(MAGENTA, node.name)
        pixels, encoded = load_image_pixels(image)
        if pixels is None:
            self.warnings.append(f"image '{image.name}' ({image.filepath}) cannot be loaded; "
                                 "rendering magenta")
            return Texture.constant(MAGENTA, image.name)
        space = image.colorspace_settings.name
        pixels, warning = to_scene_linear(pixels, space, encoded, image.name)
        if warning is not None:
            self.warnings.append(warning)
        # An 8-bit sRGB image is filtered encoded, as Cycles does (core.textures).
        return Texture.from_top_down(pixels, wrap, interp, image.name, srgb=space == "sRGB" and encoded)


def load_image_pixels(image):
    """(top-down float32 pixels (H, W, C), encoded) or (None, False).  ``encoded``: the values
    are the file's own (display-encoded for 8-bit sRGB files), not yet linear.  Files are
    read with OpenImageIO; packed or generated images through Blender's pixel buffer."""
    import bpy
    path = bpy.path.abspath(image.filepath_raw or image.filepath, library=image.library) if image.filepath else ""
    if image.source == "FILE" and image.packed_file is None and path:
        if not os.path.exists(path):
            return None, False
        try:
            import OpenImageIO as oiio
            inp = oiio.ImageInput.open(path)
            if inp is None:
                return None, False
            try:
                spec = inp.spec()
                pix = inp.read_image(0, 0, 0, min(spec.nchannels, 4), "float")
            finally:
                inp.close()
            pix = np.asarray(pix, np.float32).reshape(spec.height, spec.width, -1)
            is_float = spec.format.basetype in (oiio.FLOAT, oiio.HALF, oiio.DOUBLE)
            return pix, not is_float
        except Exception:
            return None, False
    try:
        w, h = image.size
        c = image.channels
        if w * h == 0:
            return None, False
        buf = np.empty(w * h * c, np.float32)
        image.pixels.foreach_get(buf)
        # Blender's buffer has row 0 at the bottom; make it top-down like a file.
        return buf.reshape(h, w, c)[::-1], not image.is_float
    except Exception:
        return None, False


# --------------------------------------------------------------------------- the reader

class MaterialReader:
    """Reads one material's node tree; ``notes`` collects everything approximated."""

    def __init__(self, name: str, textures: TextureTable):
        self.name = name
        self.textures = textures
        self.notes: list = []

    def note(self, msg: str):
        if msg not in self.notes:
            self.notes.append(msg)

    # -- inputs ------------------------------------------------------------------------
    def _socket(self, node, names):
        if isinstance(names, str):
            names = (names,)
        for n in names:
            s = node.inputs.get(n)
            if s is not None:
                return s
        return None

    def color_input(self, node, names, default):
        """A colour input that may be textured: (colour, texture index).  With a texture the
        colour is (1, 1, 1): the core multiplies the texture by the base colour, so Mix and
        Add weights keep scaling a textured lobe."""
        c, tex = self.input(node, names, default, texture_ok=True)
        return ((1.0, 1.0, 1.0) if tex >= 0 else c), tex

    def input(self, node, names, default, texture_ok=False):
        """(value, texture index or -1).  Colours as 3-tuples, scalars as floats.  A linked
        RGB / Value node gives its value; an Image Texture its index where ``texture_ok``
        (else its mean); anything else the unlinked default value, with a note."""
        sock = self._socket(node, names)
        if sock is None:
            return default, -1
        is_color = isinstance(default, tuple)

        def shape(v):
            try:
                t = tuple(float(x) for x in v)
                return t[:3] if is_color else float(np.mean(t[:3]))
            except TypeError:
                return (float(v),) * 3 if is_color else float(v)
        value = shape(getattr(sock, "default_value", default))
        if not sock.is_linked:
            return value, -1
        src, out = source(sock)
        if src is None:
            return value, -1
        if src.type in ("RGB", "VALUE"):
            return shape(out.default_value), -1
        if src.type == "TEX_IMAGE" and out.name == "Color":
            self._check_vector(src)
            idx = self.textures.get(src, self.note)
            if texture_ok:
                return value, idx
            mean = self.textures.textures[idx].mean()
            self.note(f"image texture '{src.name}' on input {sock.name} of node '{node.name}' "
                      "is approximated by its mean")
            return shape(mean), -1
        if src.type in ("NORMAL_MAP", "BUMP"):
            self.note(f"node '{src.name}' ({src.bl_label}) on input {sock.name} of node '{node.name}' "
                      "is not supported (only on a shader's Normal input); ignored")
            return value, -1
        self.note(f"linked input(s) {sock.name} of node '{node.name}' (from node '{src.name}') "
                  "are not supported yet; using their unlinked values")
        return value, -1

    def _check_vector(self, tex_node):
        sock = tex_node.inputs.get("Vector")
        if sock is None or not sock.is_linked:
            return
        src, out = source(sock)
        if src is None:
            return
        if src.type == "UVMAP" or (src.type == "TEX_COORD" and out.name == "UV"):
            return
        self.note(f"texture coordinates of '{tex_node.name}' from node '{src.name}' are not supported; "
                  "using the mesh's UV map")

    def normal_input(self, node) -> dict:
        """Row keys of what feeds the shader's Normal input: a Normal Map node (tangent or
        world space) and / or a Bump node, each on an Image Texture (see core.scene.Materials
        and core.textures.perturb_normals).  Anything else is noted and ignored."""
        sock = node.inputs.get("Normal")
        if sock is None or not sock.is_linked:
            return {}
        src, _ = source(sock)
        if src is None:
            return {}
        return self._normal_node(src, f"input Normal of node '{node.name}'")

    def _normal_node(self, src, where: str) -> dict:
        if src.type == "NORMAL_MAP":
            return self._normal_map(src)
        if src.type == "BUMP":
            return self._bump(src)
        self.note(f"node '{src.name}' ({src.bl_label}) on {where} is not supported yet; ignored")
        return {}

    def _image_on(self, node, socket_name, what):
        """Texture index of the Image Texture (Color output) on ``socket_name``; -1 with a
        note for anything else that is linked, -1 silently when unlinked."""
        sock = node.inputs.get(socket_name)
        if sock is None or not sock.is_linked:
            return -1
        src, out = source(sock)
        if src is None:
            return -1
        if src.type == "TEX_IMAGE" and out.name == "Color":
            self._check_vector(src)
            return self.textures.get(src, self.note)
        self.note(f"{what} '{node.name}': input {socket_name} from node '{src.name}' is not supported "
                  "(only an Image Texture's Color); ignored")
        return -1

    def _normal_map(self, node) -> dict:
        from ..core.scene import NORMAL_BLENDER_WORLD, NORMAL_TANGENT, NORMAL_WORLD
        space = {"TANGENT": NORMAL_TANGENT, "WORLD": NORMAL_WORLD,
                 "BLENDER_WORLD": NORMAL_BLENDER_WORLD}.get(getattr(node, "space", "TANGENT"))
        if space is None:
            self.note(f"Normal Map '{node.name}': {node.space.replace('_', ' ').lower()} space is not "
                      "supported yet (tangent and world are); ignored")
            return {}
        strength, _ = self.input(node, "Strength", 1.0)
        tex = self._image_on(node, "Color", "Normal Map")
        sock = node.inputs.get("Color")
        if tex < 0 and sock is not None and not sock.is_linked:
            rgb = tuple(float(c) for c in sock.default_value[:3])
            if not np.allclose(rgb, (0.5, 0.5, 1.0)) or space != NORMAL_TANGENT:
                tex = self.textures.constant(rgb, node.name)
        if tex < 0:
            return {}
        return {"normal_tex": tex, "normal_strength": float(strength), "normal_space": space}

    def _bump(self, node) -> dict:
        strength, _ = self.input(node, "Strength", 1.0)
        distance, _ = self.input(node, "Distance", 1.0)
        if getattr(node, "invert", False):
            distance = -distance
        row = {}
        sock = node.inputs.get("Normal")
        if sock is not None and sock.is_linked:
            src, _ = source(sock)
            if src is not None:
                inner = self._normal_node(src, f"input Normal of Bump '{node.name}'")
                if "bump_tex" in inner:
                    self.note(f"Bump '{node.name}' on another Bump node: only the outer one is kept")
                    inner = {k: v for k, v in inner.items() if not k.startswith("bump_")}
                row.update(inner)
        tex = self._image_on(node, "Height", "Bump")
        height = node.inputs.get("Height")
        if tex < 0 and (height is None or not height.is_linked):
            self.note(f"Bump '{node.name}' has no Height texture: it has no effect")
        if tex >= 0:
            row.update(bump_tex=tex, bump_strength=float(strength), bump_distance=float(distance))
        return row

    def _rough_glass_note(self, node, rough):
        """Rough transmission is single-scatter GGX (core.bsdf); say what differs."""
        from ..core.bsdf import DELTA_ALPHA
        if rough * rough < DELTA_ALPHA:
            return
        dist = getattr(node, "distribution", "GGX")
        if dist == "MULTI_GGX" and rough >= 0.5:
            # Single-scatter loss (tests/core/test_bsdf.py furnace): <= 1 % up to roughness
            # 0.3, 2-16 % at 0.6, up to ~50 % at 1 (from inside).
            self.note(f"{node.bl_label} '{node.name}': rough transmission is single-scatter GGX "
                      "(no Multiscatter GGX energy compensation; darker at high roughness)")

    # -- shaders -----------------------------------------------------------------------
    def shader(self, node, depth=0) -> dict:
        """Uber row of the closure produced by ``node``."""
        row = diffuse_row(self.name)
        if node is None:
            return diffuse_row(self.name, (0.0, 0.0, 0.0))
        if depth > 32:
            self.note(f"shader tree too deep at node '{node.name}'; using grey diffuse")
            return row
        kind = node.type
        if kind == "BSDF_PRINCIPLED":
            return self.principled(node)
        if kind == "BSDF_DIFFUSE":
            c, tex = self.color_input(node, "Color", GREY)
            rough, _ = self.input(node, "Roughness", 0.0)
            if rough > 0.0:
                self.note(f"Diffuse BSDF '{node.name}' roughness {rough:g} (Oren-Nayar) is rendered as Lambertian")
            row.update(base_color=c, base_color_tex=tex, **self.normal_input(node))
            return row
        if kind == "EMISSION":
            c, _ = self.input(node, "Color", (1.0, 1.0, 1.0))
            s, _ = self.input(node, "Strength", 1.0)
            # Emission alone scatters nothing: no BSDF weight in a Mix / Add.
            row.update(base_color=(0.0, 0.0, 0.0), emission=tuple(x * s for x in c), bsdf_weight=0.0)
            return row
        if kind in ("BSDF_GLOSSY", "BSDF_ANISOTROPIC"):
            c, tex = self.color_input(node, "Color", GREY)
            rough, rtex = self.input(node, "Roughness", 0.5, texture_ok=True)
            dist = getattr(node, "distribution", "GGX")
            if dist == "ASHIKHMIN_SHIRLEY":
                self.note(f"Glossy BSDF '{node.name}' distribution Ashikhmin-Shirley is rendered as GGX")
            aniso, _ = self.input(node, "Anisotropy", 0.0)
            if aniso != 0.0:
                self.note(f"Glossy BSDF '{node.name}' anisotropy is not supported; rendered isotropic")
            row.update(base_color=c, base_color_tex=tex, metallic=1.0, roughness=rough,
                       roughness_tex=rtex, specular=1.0, multiscatter=float(dist == "MULTI_GGX"),
                       beckmann=float(dist == "BECKMANN"), **self.normal_input(node))
            return row
        if kind in ("BSDF_GLASS", "BSDF_REFRACTION"):
            c, _ = self.input(node, "Color", (1.0, 1.0, 1.0))
            rough, _ = self.input(node, "Roughness", 0.0)
            ior, _ = self.input(node, "IOR", 1.5 if kind == "BSDF_GLASS" else 1.45)
            self._rough_glass_note(node, rough)
            # Refraction: the core's glass lobe without reflection and without the Fresnel
            # factor on the refracted light (Cycles' refraction closure has Fresnel NONE).
            row.update(base_color=c, transmission=1.0, ior=ior, roughness=rough, specular=1.0,
                       refraction_only=float(kind == "BSDF_REFRACTION"),
                       beckmann=float(getattr(node, "distribution", "GGX") == "BECKMANN"),
                       **self.normal_input(node))
            return row
        if kind == "BSDF_TRANSPARENT":
            c, _ = self.input(node, "Color", (1.0, 1.0, 1.0))
            row.update(base_color=c, transmission=1.0, ior=1.0, roughness=0.0, specular=0.0)
            return row
        if kind == "SUBSURFACE_SCATTERING":
            # Cycles' bssrdf closure alone (svm closure.h): albedo and weight the Color, the
            # entry through a microfacet interface of the node's IOR and of alpha = Roughness
            # (not squared, unlike the Principled BSDF's: the core's roughness is sqrt of it).
            c, tex = self.color_input(node, "Color", GREY)
            rough, _ = self.input(node, "Roughness", 1.0)
            ior, _ = self.input(node, "IOR", 1.4)
            walk = self.random_walk(node, "", getattr(node, "falloff", "RANDOM_WALK"),
                                    f"Subsurface Scattering '{node.name}' method")
            row.update(base_color=c, base_color_tex=tex, specular=0.0,
                       roughness=float(np.sqrt(np.clip(rough, 0.0, 1.0))), ior=float(ior), subsurface=1.0,
                       subsurface_ior=float(ior), **walk, **self.normal_input(node))
            return row
        if kind == "BSDF_TRANSLUCENT":
            c, tex = self.color_input(node, "Color", GREY)
            # Roughness does not shape the lobe; 1 keeps the photon integrators' camera walk
            # from taking it for a sharp glossy surface (core.integrators.camera_walk).
            row.update(base_color=c, base_color_tex=tex, translucent=1.0, roughness=1.0,
                       **self.normal_input(node))
            return row
        if kind == "MIX_SHADER":
            fac, fac_tex = self.input(node, ("Factor", "Fac"), 0.5, texture_ok=True)
            a = self.shader(follow_link(node.inputs[1]), depth + 1)
            b = self.shader(follow_link(node.inputs[2]), depth + 1)
            if fac_tex >= 0:
                mixed = self._textured_colour_mix(a, b, fac_tex)
                if mixed is not None:
                    return mixed
                fac = float(self.textures.textures[fac_tex].mean() @ LUMINANCE)
                self.note(f"the image texture on the Factor of Mix Shader '{node.name}' is approximated by "
                          "its mean (exact only between shaders that differ in their colour alone)")
            fac = float(np.clip(fac, 0.0, 1.0))
            return combine([(1.0 - fac, a), (fac, b)], self)
        if kind == "ADD_SHADER":
            a = self.shader(follow_link(node.inputs[0]), depth + 1)
            b = self.shader(follow_link(node.inputs[1]), depth + 1)
            return combine([(1.0, a), (1.0, b)], self)
        self.note(f"node '{node.name}' is not supported; using grey diffuse")
        return row

    def _textured_colour_mix(self, a: dict, b: dict, fac_tex: int):
        """Mix(a, b, factor texture) where a and b differ only in their (untextured) base
        colour -- two Diffuse BSDFs, say: the mix is one shader whose colour is
        a (1 - F) + b F per texel, F the factor image as a float (Cycles' colour-to-float
        conversion, Rec. 709 luminance).  A texture lookup interpolates linearly, so the
        derived texture is exact at every hit.  None when the rows differ otherwise."""
        ignore = {"base_color", "name"}
        if set(a) != set(b) or any(k not in ignore and not np.array_equal(np.asarray(a[k]), np.asarray(b[k]))
                                   for k in a):
            return None
        if a.get("base_color_tex", -1) >= 0 or np.any(np.asarray(a.get("emission", (0, 0, 0))) > 0):
            return None
        fac = self.textures.textures[fac_tex]
        f = np.clip(fac.pixels.astype(np.float64) @ LUMINANCE, 0.0, 1.0)[..., None]
        pixels = np.asarray(a["base_color"], np.float64) * (1.0 - f) + np.asarray(b["base_color"], np.float64) * f
        out = dict(a)
        out.update(base_color=(1.0, 1.0, 1.0),
                   base_color_tex=self.textures.derived(pixels, fac.wrap, fac.interpolation,
                                                        f"{fac.name} (mixed colour)", ("mix", fac_tex,
                                                        tuple(a["base_color"]), tuple(b["base_color"]))))
        return out

    def subsurface(self, node) -> dict:
        """The Principled BSDF's subsurface (core.subsurface: a random walk inside the mesh,
        Cycles' Random Walk): Weight, Radius, Scale, Anisotropy and IOR.  Random Walk (Skin)
        and Christensen-Burley are rendered as Random Walk, with a warning naming the method."""
        weight, _ = self.input(node, ("Subsurface Weight", "Subsurface"), 0.0)
        if not weight or weight <= 0.0:
            return {}
        ior, _ = self.input(node, "Subsurface IOR", 1.4)
        walk = self.random_walk(node, "Subsurface ", getattr(node, "subsurface_method", "RANDOM_WALK"),
                                f"Principled BSDF '{node.name}' subsurface method")
        return dict(subsurface=float(np.clip(weight, 0.0, 1.0)), subsurface_ior=float(ior), **walk)

    def random_walk(self, node, prefix: str, method: str, what: str) -> dict:
        """The random walk's Radius, Scale and Anisotropy inputs (named ``prefix`` + ...) as
        Materials columns; a method other than Random Walk is noted as approximated by it."""
        radius, _ = self.input(node, prefix + "Radius", (1.0, 0.2, 0.1))
        scale, _ = self.input(node, prefix + "Scale", 0.05)
        aniso, _ = self.input(node, prefix + "Anisotropy", 0.0)
        if method != "RANDOM_WALK":
            label = {"RANDOM_WALK_SKIN": "Random Walk (Skin)", "BURLEY": "Christensen-Burley"}.get(method, method)
            self.note(f"{what} {label} is approximated by Random Walk")
        return dict(subsurface_radius=tuple(max(0.0, float(c)) for c in tuple(radius)[:3]),
                    subsurface_scale=max(0.0, float(scale)), subsurface_anisotropy=float(aniso))

    def principled(self, node) -> dict:
        row = diffuse_row(self.name)
        base, btex = self.color_input(node, "Base Color", GREY)
        metal, mtex = self.input(node, "Metallic", 0.0, texture_ok=True)
        rough, rtex = self.input(node, "Roughness", 0.5, texture_ok=True)
        ior, _ = self.input(node, "IOR", 1.5)
        trans, _ = self.input(node, ("Transmission Weight", "Transmission"), 0.0)
        level, _ = self.input(node, ("Specular IOR Level", "Specular"), 0.5)
        ecol, _ = self.input(node, ("Emission Color", "Emission"), (0.0, 0.0, 0.0))
        estr, _ = self.input(node, "Emission Strength", 1.0)
        spec = 2.0 * level
        if trans == 0.0 and level > 0.0 and abs(level - 0.5) > 1e-6:
            # Cycles scales F0 by 2 * level and derives the IOR from it (the whole Fresnel
            # curve moves, grazing reflection stays at 1); do the same instead of scaling F.
            f0 = ((ior - 1.0) / (ior + 1.0)) ** 2 * spec
            r = min(np.sqrt(max(f0, 0.0)), 0.999)
            eta = (1.0 + r) / (1.0 - r)
            ior, spec = (eta if ior >= 1.0 else 1.0 / eta), 1.0
        elif trans > 0.0 and abs(level - 0.5) > 1e-6:
            self.note(f"Principled BSDF '{node.name}' Specular IOR Level with transmission is "
                      "approximated by scaling the reflection")
        row.update(base_color=base, base_color_tex=btex, metallic=metal, metallic_tex=mtex,
                   roughness=rough, roughness_tex=rtex, transmission=trans, ior=ior,
                   specular=spec, emission=tuple(c * estr for c in ecol),
                   multiscatter=float(getattr(node, "distribution", "GGX") == "MULTI_GGX"))
        tint, _ = self.input(node, "Specular Tint", (1.0, 1.0, 1.0))
        if any(abs(t - 1.0) > 1e-6 for t in tint):
            self.note(f"Principled BSDF '{node.name}' Specular Tint is approximated as white")
        coat, _ = self.input(node, ("Coat Weight", "Coat"), 0.0)
        if coat > 0.0:
            # Layered over the rest as Cycles does (core.bsdf: the coat lobe, and the base
            # attenuated by the coat's reflection and tint).
            coat_rough, _ = self.input(node, "Coat Roughness", 0.03)
            coat_ior, _ = self.input(node, "Coat IOR", 1.5)
            coat_tint, _ = self.input(node, "Coat Tint", (1.0, 1.0, 1.0))
            row.update(coat=float(np.clip(coat, 0.0, 1.0)), coat_roughness=float(np.clip(coat_rough, 0.0, 1.0)),
                       coat_ior=float(max(coat_ior, 1.0)), coat_tint=tuple(max(0.0, float(t)) for t in coat_tint))
            coat_normal = node.inputs.get("Coat Normal")
            if coat_normal is not None and coat_normal.is_linked:
                self.note(f"Principled BSDF '{node.name}' Coat Normal is not supported; the coat uses "
                          "the shading normal")
        row.update(self.subsurface(node))
        ignored = []
        for sock_name, label in (("Sheen Weight", "Sheen"), ("Thin Film Thickness", "Thin Film")):
            v, _ = self.input(node, sock_name, 0.0)
            if v not in (0.0, None):
                ignored.append(label)
        dr, _ = self.input(node, "Diffuse Roughness", 0.0)
        if dr > 0.0:
            ignored.append("Diffuse Roughness")
        alpha, _ = self.input(node, "Alpha", 1.0)
        if alpha < 1.0:
            ignored.append("Alpha")
        an, _ = self.input(node, "Anisotropic", 0.0)
        if an > 0.0:
            ignored.append("Anisotropic")
        if trans > 0.0:
            self._rough_glass_note(node, rough)
        row.update(self.normal_input(node))
        if ignored:
            self.note(f"Principled BSDF inputs {', '.join(ignored)} are not supported yet; ignored")
        return row


# --------------------------------------------------------------------------- combining

def _lobes(row):
    m = float(row.get("metallic", 0.0))
    t = float(row.get("transmission", 0.0))
    base = np.asarray(row.get("base_color", GREY), np.float64)
    mc = row.get("metal_color")
    gc = row.get("glass_color")
    mc = base if mc is None or np.any(np.isnan(mc)) else np.asarray(mc, np.float64)
    gc = base if gc is None or np.any(np.isnan(gc)) else np.asarray(gc, np.float64)
    lc = row.get("translucent_color")
    lc = base if lc is None or np.any(np.isnan(lc)) else np.asarray(lc, np.float64)
    k = float(row.get("bsdf_weight", 1.0))
    opaque = (1.0 - m) * (1.0 - t) * k
    tl = float(row.get("translucent", 0.0))
    D = opaque * (1.0 - tl)
    return {"d": (D, base), "m": (m * k, mc), "g": ((1.0 - m) * t * k, gc), "l": (opaque * tl, lc),
            "s": D * float(row.get("specular", 0.0))}


def combine(parts, reader=None) -> dict:
    """Sum of closures f_i * row_i (Mix: f = 1-fac, fac; Add: 1, 1) as one uber row."""
    name = parts[0][1]["name"]
    W = {k: 0.0 for k in LOBES}
    C = {k: np.zeros(3) for k in LOBES}
    S = 0.0
    emission = np.zeros(3)
    rough_w = rough_s = ior_w = ior_s = 0.0
    plain = [0.0, 0.0, 0.0]   # fallbacks when a weight is zero
    for f, row in parts:
        if f <= 0.0:
            continue
        lobes = _lobes(row)
        for k in LOBES:
            w, c = lobes[k]
            W[k] += f * w
            C[k] += f * w * c
        S += f * lobes["s"]
        emission += f * np.asarray(row.get("emission", (0, 0, 0)), np.float64)
        gw = f * (lobes["m"][0] + lobes["s"] + 1e-9)
        rough_w += gw
        rough_s += gw * float(row.get("roughness", 0.5))
        iw = f * (lobes["g"][0] + lobes["s"] + 1e-9)
        ior_w += iw
        ior_s += iw * float(row.get("ior", 1.5))
    total = sum(W.values())
    out = diffuse_row(name)
    if total <= 0.0:
        out.update(base_color=(0.0, 0.0, 0.0), emission=tuple(emission), bsdf_weight=0.0)
        return out
    if total > 1.0 + 1e-6 and reader is not None:
        reader.note("Add Shader sums to more than one closure (energy gain, as in Cycles)")
    n = {k: W[k] / total for k in LOBES}          # normalised lobe weights (sum 1)
    col = {k: (C[k] / W[k] if W[k] > 0 else np.zeros(3)) * total for k in LOBES}
    m = n["m"]
    t = n["g"] / (1.0 - m) if m < 1.0 - 1e-9 else 0.0
    opaque = n["d"] + n["l"]
    tl = n["l"] / opaque if opaque > 1e-12 else 0.0
    spec = S / W["d"] if W["d"] > 0 else 0.0
    base = next(col[k] for k in ("d", "m", "g", "l") if W[k] > 0)
    ms = [float(row.get("multiscatter", 0.0)) for f, row in parts if f > 0.0 and _lobes(row)["m"][0] > 0]
    out["multiscatter"] = max(ms) if ms else 0.0
    # One coat per row: the parts' coats averaged by their closure weights (exact when one
    # part is coated alone, or all alike).
    coats = [(f * float(row.get("bsdf_weight", 1.0)), row) for f, row in parts if f > 0.0]
    coat_w = sum(w for w, _ in coats)
    if coat_w > 0 and any(float(row.get("coat", 0.0)) > 0 for _, row in coats):
        def mean(key, default):
            return np.sum([w * np.asarray(row.get(key, default), np.float64) for w, row in coats], axis=0) / coat_w
        out["coat"] = float(mean("coat", 0.0))
        coated = [(w * float(row.get("coat", 0.0)), row) for w, row in coats if float(row.get("coat", 0.0)) > 0]
        cw = sum(w for w, _ in coated)
        for key, default in (("coat_roughness", 0.03), ("coat_ior", 1.5), ("coat_tint", (1.0, 1.0, 1.0))):
            v = np.sum([w * np.asarray(row.get(key, default), np.float64) for w, row in coated], axis=0) / cw
            out[key] = tuple(v) if np.ndim(v) else float(v)
        if len(coated) < len(coats) and reader is not None:
            reader.note("a coated Principled BSDF inside a Mix/Add Shader: its coat covers the whole mix")
    # One microfacet distribution per row: Beckmann when every glossy / glass part is Beckmann.
    glossy = {float(row.get("beckmann", 0.0)) for f, row in parts
              if f > 0.0 and (_lobes(row)["m"][0] > 0 or _lobes(row)["s"] > 0 or _lobes(row)["g"][0] > 0)}
    out["beckmann"] = 1.0 if glossy == {1.0} else 0.0
    if len(glossy) > 1 and reader is not None:
        reader.note("Beckmann and GGX shaders in one Mix/Add Shader: all rendered as GGX")
    # The glass lobe refracts only when every dielectric part is a Refraction BSDF.
    refr = {float(row.get("refraction_only", 0.0)) for f, row in parts if f > 0.0 and _lobes(row)["g"][0] > 0}
    out["refraction_only"] = 1.0 if refr == {1.0} else 0.0
    if len(refr) > 1 and reader is not None:
        reader.note("a Refraction BSDF mixed with a Glass / Principled transmission: rendered as Glass "
                    "(with Fresnel reflection)")
    out.update(base_color=tuple(base), metallic=m, transmission=t, specular=spec, translucent=tl,
               roughness=rough_s / rough_w, ior=ior_s / ior_w, emission=tuple(emission))
    # Subsurface is a share of the diffuse base: the mix's share is the parts' shares
    # weighted by their diffuse weights; its radius, scale, anisotropy and IOR are those of
    # the part with the most of it (exact when one part has subsurface, or all alike).
    walkers = [(f * _lobes(row)["d"][0] * float(row.get("subsurface", 0.0)), row) for f, row in parts if f > 0.0]
    walkers = [(w, row) for w, row in walkers if w > 0.0]
    if walkers and W["d"] > 0:
        out["subsurface"] = float(min(1.0, sum(w for w, _ in walkers) / W["d"]))
        top = max(walkers, key=lambda wr: wr[0])[1]
        for key in ("subsurface_radius", "subsurface_scale", "subsurface_anisotropy", "subsurface_ior"):
            if key in top:
                out[key] = top[key]
        if len({tuple(np.ravel(r.get("subsurface_radius", ()))) + (r.get("subsurface_scale"),) for _, r in walkers}) > 1 \
                and reader is not None:
            reader.note("subsurface of different radii inside a Mix/Add Shader: the largest share's is used for all")
    if W["m"] > 0 and not np.allclose(col["m"], base):
        out["metal_color"] = tuple(col["m"])
    if W["g"] > 0 and not np.allclose(col["g"], base):
        out["glass_color"] = tuple(col["g"])
    if W["l"] > 0 and not np.allclose(col["l"], base):
        out["translucent_color"] = tuple(col["l"])
    # Normal / bump maps: the core has one shading normal per material.  Exact when every
    # scattering part shares one setup (one Normal Map node feeding all the BSDFs).
    setups = [_normal_setup(row) for f, row in parts if f > 0.0 and float(row.get("bsdf_weight", 1.0)) > 0.0]
    distinct = list(dict.fromkeys(s for s in setups if s is not None))
    if distinct:
        out.update(dict(distinct[0]))
        if reader is not None and len(distinct) > 1:
            reader.note("different normal / bump maps inside a Mix/Add Shader: the first one is used for all")
        elif reader is not None and None in setups:
            reader.note("a normal / bump map on one shader inside a Mix/Add Shader is applied to the whole mix")
    # Textures: kept when a single part has them; its value then stands for the base.
    for key in ("base_color_tex", "roughness_tex", "metallic_tex"):
        ids = {row.get(key, -1) for f, row in parts if f > 0.0} - {-1}
        if len(ids) == 1:   # (a textured colour is texture x base_color, see color_input)
            out[key] = ids.pop()
            if key == "base_color_tex":
                # Exact when the untextured parts add no diffuse (textured diffuse + glossy,
                # + glass, + emission): the texture is the diffuse lobe's colour.  Otherwise
                # their diffuse colours are lost.
                others = [r for f, r in parts if f > 0 and r.get(key, -1) < 0 and _lobes(r)["d"][0] > 0
                          and np.any(np.asarray(r.get("base_color", GREY)) > 0)]
                if others and reader is not None:
                    reader.note("a textured shader inside a Mix/Add Shader: the texture replaces the "
                                "mixed base colour")
        elif len(ids) > 1 and reader is not None:
            reader.note(f"several textures mixed on {key[:-4]}; using none")
    return out


NORMAL_KEYS = ("normal_tex", "normal_strength", "normal_space", "bump_tex", "bump_strength", "bump_distance")


def _normal_setup(row):
    """The row's normal / bump keys as a hashable tuple, or None without any."""
    if row.get("normal_tex", -1) < 0 and row.get("bump_tex", -1) < 0:
        return None
    return tuple((k, row[k]) for k in NORMAL_KEYS if k in row)


# --------------------------------------------------------------------------- materials

def convert_material(mat, warnings: list, textures: TextureTable) -> dict:
    if mat is None:
        return diffuse_row(DEFAULT_MATERIAL_NAME)
    name = mat.name
    tree = mat.node_tree
    uses_nodes = tree is not None
    if uses_nodes and _blender_before(5, 0):
        uses_nodes = bool(mat.use_nodes)
    if not uses_nodes:
        # Node-less material: Cycles renders it as a diffuse of the viewport colour.
        row = diffuse_row(name, tuple(mat.diffuse_color)[:3])
        row.update(metallic=float(mat.metallic), roughness=float(mat.roughness))
        return row
    out = tree.get_output_node("CYCLES") or tree.get_output_node("ALL")
    if out is None:
        warnings.append(f"Material '{name}': no Material Output node; using grey diffuse")
        return diffuse_row(name)
    surface = out.inputs.get("Surface")
    node = follow_link(surface) if surface is not None else None
    volume = out.inputs.get("Volume")
    if node is None and volume is not None and follow_link(volume) is not None:
        # Only a volume: the surface bounds the medium and rays cross it unchanged (Cycles'
        # volume-only boundary); a Transparent surface, crossed without a bounce.
        row = diffuse_row(name, (0.0, 0.0, 0.0))
        row.update(transmission=1.0, ior=1.0, glass_color=(1.0, 1.0, 1.0), null_surface=True)
        return row
    if node is None:
        warnings.append(f"Material '{name}': nothing is connected to the Material Output's "
                        "Surface; rendering it black")
        return diffuse_row(name, (0.0, 0.0, 0.0))
    reader = MaterialReader(name, textures)
    row = reader.shader(node)
    row["name"] = name
    cyc = getattr(mat, "cycles", None)
    row["bump_correction"] = float(bool(getattr(cyc, "use_bump_map_correction", True)))
    if reader.notes:
        warnings.append(f"Material '{name}': " + "; ".join(reader.notes))
    return row


def convert_shader_node(mat_name: str, node, warnings: list, textures: TextureTable | None = None) -> dict:
    """One material row from the shader node ``node`` (what feeds the output's Surface)."""
    reader = MaterialReader(mat_name, textures or TextureTable())
    row = reader.shader(node)
    row["name"] = mat_name
    if reader.notes:
        warnings.append(f"Material '{mat_name}': " + "; ".join(reader.notes))
    return row


class MaterialTable:
    """Global material rows, deduplicated by the original material datablock."""

    def __init__(self, warnings: list):
        self.rows: list[dict] = []
        self.index: dict = {}
        self.warnings = warnings
        self.textures = TextureTable()
        self.media_rows: list[dict] = []     # core.scene.Media rows (engine.volumes)

    def get(self, mat) -> int:
        key = None if mat is None else mat.original.as_pointer()
        idx = self.index.get(key)
        if idx is None:
            idx = len(self.rows)
            row = convert_material(mat, self.warnings, self.textures)
            medium = self.medium(mat.node_tree, f"Material '{mat.name}'") if mat is not None else None
            if medium is not None:
                row["medium"] = medium
            self.rows.append(row)
            self.index[key] = idx
        return idx

    def medium(self, tree, owner: str) -> int | None:
        """The index of the medium the tree's Volume output holds (a new media row), or None."""
        from .volumes import volume_row
        row = volume_row(tree, owner, self.warnings)
        if row is None:
            return None
        self.media_rows.append(row)
        return len(self.media_rows) - 1

    def materials(self):
        from ..core.scene import Materials
        return Materials.from_rows(self.rows, self.textures.textures)

    def media(self):
        from ..core.scene import Media
        return Media.from_rows(self.media_rows)


# --------------------------------------------------------------------------- world

def world_environment(world, warnings: list):
    """The world's Environment Texture as a core Texture (linear, times the Background
    strength), when the Background / Emission colour is fed by one; else None."""
    if world is None or world.node_tree is None:
        return None
    if _blender_before(5, 0) and not world.use_nodes:
        return None
    tree = world.node_tree
    out = tree.get_output_node("CYCLES") or tree.get_output_node("ALL")
    if out is None or out.inputs.get("Surface") is None:
        return None
    bg = follow_link(out.inputs["Surface"])
    if bg is None or bg.type not in ("BACKGROUND", "EMISSION"):
        return None
    src, sock = source(bg.inputs["Color"])
    if src is None or src.type != "TEX_ENVIRONMENT":
        return None
    from ..core.textures import MAGENTA, Texture
    who = f"World '{world.name}'"
    strength_sock = bg.inputs.get("Strength")
    strength = float(strength_sock.default_value) if strength_sock is not None else 1.0
    if strength_sock is not None and strength_sock.is_linked:
        warnings.append(f"{who}: a linked Strength is not supported; using {strength:g}")
    if src.projection != "EQUIRECTANGULAR":
        warnings.append(f"{who}: environment projection {src.projection} is not supported; using equirectangular")
    vec = src.inputs.get("Vector")
    if vec is not None and vec.is_linked:
        warnings.append(f"{who}: the environment texture's Vector input (node "
                        f"'{follow_link(vec).name if follow_link(vec) else '?'}') is ignored")
    image = src.image
    pixels, encoded = (None, False) if image is None else load_image_pixels(image)
    if pixels is None:
        warnings.append(f"{who}: environment image '{getattr(image, 'name', None)}' cannot be loaded; "
                        "rendering magenta")
        tex = Texture.constant(MAGENTA, "missing")
    else:
        pixels, warning = to_scene_linear(pixels, image.colorspace_settings.name, encoded, image.name)
        if warning is not None:
            warnings.append(f"{who}: {warning}")
        tex = Texture.from_top_down(pixels, "REPEAT", "Closest" if src.interpolation == "Closest" else "Linear",
                                    image.name)
    tex.pixels = (tex.pixels * np.float32(strength)).astype(np.float32)
    return tex
