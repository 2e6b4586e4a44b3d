"""The bpy-free scene description: plain numpy arrays, world space, SI-like units.

``engine/export.py`` fills a :class:`Scene` from Blender's depsgraph; tests build them
directly.  Every array is struct-of-arrays so integrators can gather per-hit data with one
fancy-index (``materials.base_color[mat_id]``) instead of per-hit Python objects.

Units follow Blender as measured against Cycles (SPEC.md, "Blender's light units"):
  point / spot  radiant intensity  I = color * P / (4 pi)        [W/sr]
  sun           irradiance         E = color * S                 [W/m^2]
  area          radiance           L = color * P / (pi * A)      [W/(m^2 sr)], one-sided, -Z
  emission      radiance           L = color * strength
  world         radiance           L = color * strength
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

# Light kinds (Lights.kind).
LIGHT_POINT = 0
LIGHT_SPOT = 1
LIGHT_SUN = 2
LIGHT_AREA = 3
LIGHT_KIND_NAMES = {LIGHT_POINT: "point", LIGHT_SPOT: "spot", LIGHT_SUN: "sun", LIGHT_AREA: "area"}

# Area light shapes (Lights.shape).
AREA_RECTANGLE = 0  # also Blender's SQUARE
AREA_ELLIPSE = 1    # also Blender's DISK

# Normal Map spaces (Materials.normal_space), as Blender's Normal Map node.
NORMAL_TANGENT = 0
NORMAL_WORLD = 1
NORMAL_BLENDER_WORLD = 2   # Blender's "strange convention": y and z negated

# Per-corner surface attributes (Geometry.uvs columns).  Plain scenes carry the UV only
# (width 2).  A scene with normal-mapped, bump-mapped or rough dielectric materials carries
# a tangent frame as well (width SURFACE_ATTRS): the triangle's dP/du and dP/dv (world
# space, constant over the triangle) and the corner's shading normal.  Integrators interpolate every column at
# a hit the same way (``RenderContext.uv``) and hand the row to the BSDF as its ``uv``, so
# every algorithm shades with the same perturbed normal, and a BSDF rebuilt from a stored
# vertex (whose ``ns`` is already the perturbed one) perturbs the unperturbed corner
# normal again instead of its own output.
ATTR_UV = slice(0, 2)
ATTR_DPDU = slice(2, 5)
ATTR_DPDV = slice(5, 8)
ATTR_NORMAL = slice(8, 11)
SURFACE_ATTRS = 11


@dataclass
class Materials:
    """One row per material; triangles refer to rows through ``Geometry.material``.

    The parameters are those of a Principled-style "uber" material; simpler Blender
    shaders map onto it (Diffuse BSDF: specular 0; Glossy: metallic 1; Glass: transmission 1;
    Emission: base color 0, emission set).
    """
    names: list = field(default_factory=list)
    base_color: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    metallic: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    roughness: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    transmission: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    ior: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    # Weight of the dielectric specular layer over the diffuse base (Principled's
    # "Specular IOR Level" 0.5 -> 1.0; a pure Diffuse BSDF -> 0.0).
    specular: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    emission: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    # Optional per-lobe colours (NaN = use base_color, textured or not): the metal lobe's
    # F0 and the glass lobe's transmission tint.  Mixed shaders (Mix Shader of Diffuse and
    # Glossy, ...) keep each lobe's own colour through them.  Empty arrays = all NaN.
    metal_color: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    glass_color: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    # Texture indices into ``textures`` (core.textures.Texture), -1 = none; empty = none.
    base_color_tex: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    roughness_tex: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    metallic_tex: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    textures: list = field(default_factory=list)
    # 1 = the glossy lobes are Blender's Multiscatter GGX (energy-compensated metal lobe).
    multiscatter: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    # Shading-normal perturbation (empty = none).  Normal Map: texture index (-1 none),
    # strength and space (NORMAL_*); the texture holds colours c, the normal is 2c - 1.
    # Bump: height texture index (-1 none; height = luminance), strength, and the signed
    # distance (Blender's Distance, negated by Invert).  With both, the bump perturbs the
    # normal-mapped normal (Blender's Bump node with a Normal Map on its Normal input).
    normal_tex: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    normal_strength: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    normal_space: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    bump_tex: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    bump_strength: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    bump_distance: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    # Blender's material setting "Bump Map Correction" (1 = on, its default): mapped normals
    # of glossy lobes keep reflections above the surface, diffuse light is softened at the
    # shadow terminator (core.bsdf).
    bump_correction: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    # Diffuse transmission (Blender's Translucent BSDF, core.bsdf): the share ``translucent``
    # of the opaque dielectric part (1 - metallic)(1 - transmission) that scatters to the
    # other side, of colour ``translucent_color`` (NaN = base_color, textured or not); the
    # rest is the diffuse base under the specular layer.  Empty = none.
    translucent: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    translucent_color: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    # 1 = the glass lobe only refracts (Blender's Refraction BSDF: no Fresnel reflection and
    # no (1 - F) on the refracted light, nothing at total internal reflection).  Empty = 0.
    refraction_only: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    # 1 = the specular and metal lobes use the Beckmann distribution (Blender's Glossy BSDF
    # distribution Beckmann), 0 = GGX.  Empty = 0.
    beckmann: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    # Principled coat (core.bsdf): weight 0..1, roughness, IOR and tint (RGB), layered over
    # every other lobe as Cycles does.  Empty = no coat.
    coat: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    coat_roughness: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    coat_ior: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    coat_tint: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    # Participating media (core.media): the medium inside each material's surface (index
    # into Scene.media, -1 none), entered where a path passes through the surface against
    # its geometric normal and left where it passes with it.  ``null_surface`` 1 marks a
    # surface that only bounds a medium (a Blender material with a Volume and no Surface):
    # rays cross it straight on without a bounce, as Cycles' volume-only boundaries.
    # Empty = no media.
    medium: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    null_surface: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))

    @property
    def count(self) -> int:
        return len(self.names)

    @classmethod
    def from_rows(cls, rows: list[dict], textures: list | None = None) -> "Materials":
        """Build from dicts with keys name, base_color, metallic, roughness, transmission,
        ior, specular, emission, optionally metal_color, glass_color and the *_tex indices
        into ``textures`` (missing keys take grey-diffuse defaults)."""
        def col(key, default, width=None):
            vals = [r.get(key, default) for r in rows]
            arr = np.asarray(vals, np.float32)
            if width is not None:
                arr = arr.reshape(len(rows), width)
            return arr
        return cls(
            names=[r.get("name", f"material{i}") for i, r in enumerate(rows)],
            base_color=col("base_color", (0.8, 0.8, 0.8), 3),
            metallic=col("metallic", 0.0),
            roughness=col("roughness", 0.5),
            transmission=col("transmission", 0.0),
            ior=col("ior", 1.5),
            specular=col("specular", 0.0),
            emission=col("emission", (0.0, 0.0, 0.0), 3),
            metal_color=col("metal_color", (np.nan, np.nan, np.nan), 3),
            glass_color=col("glass_color", (np.nan, np.nan, np.nan), 3),
            base_color_tex=np.asarray([r.get("base_color_tex", -1) for r in rows], np.int32).reshape(len(rows)),
            roughness_tex=np.asarray([r.get("roughness_tex", -1) for r in rows], np.int32).reshape(len(rows)),
            metallic_tex=np.asarray([r.get("metallic_tex", -1) for r in rows], np.int32).reshape(len(rows)),
            textures=list(textures or []),
            multiscatter=col("multiscatter", 0.0),
            normal_tex=np.asarray([r.get("normal_tex", -1) for r in rows], np.int32).reshape(len(rows)),
            normal_strength=col("normal_strength", 1.0),
            normal_space=np.asarray([r.get("normal_space", NORMAL_TANGENT) for r in rows], np.int32).reshape(len(rows)),
            bump_tex=np.asarray([r.get("bump_tex", -1) for r in rows], np.int32).reshape(len(rows)),
            bump_strength=col("bump_strength", 1.0),
            bump_distance=col("bump_distance", 1.0),
            bump_correction=col("bump_correction", 1.0),
            translucent=col("translucent", 0.0),
            translucent_color=col("translucent_color", (np.nan, np.nan, np.nan), 3),
            refraction_only=col("refraction_only", 0.0),
            beckmann=col("beckmann", 0.0),
            coat=col("coat", 0.0),
            coat_roughness=col("coat_roughness", 0.03),
            coat_ior=col("coat_ior", 1.5),
            coat_tint=col("coat_tint", (1.0, 1.0, 1.0), 3),
            medium=np.asarray([r.get("medium", -1) for r in rows], np.int32).reshape(len(rows)),
            null_surface=np.asarray([bool(r.get("null_surface", False)) for r in rows], bool).reshape(len(rows)),
        )

    @property
    def perturbs_normals(self) -> bool:
        """True when some material has a normal map or a bump map."""
        return any(len(c) == self.count and np.any(c >= 0) for c in (self.normal_tex, self.bump_tex))

    @property
    def rough_dielectric(self) -> bool:
        """True when some material may be a rough dielectric (core.bsdf: transmission with
        roughness^2 >= DELTA_ALPHA, or a roughness texture, at an IOR other than 1)."""
        if not self.count:
            return False
        rough = self.roughness.astype(np.float64) ** 2 >= 1.0e-3
        if len(self.roughness_tex) == self.count:
            rough |= self.roughness_tex >= 0
        return bool(np.any((self.transmission > 0) & rough & (np.abs(self.ior - 1.0) >= 1e-4)))

    @property
    def needs_surface_attributes(self) -> bool:
        """Normal / bump maps need the tangent frame; rough dielectrics the unperturbed
        corner normal, whose orientation tells a BSDF rebuilt from a stored vertex (whose
        ng was turned towards its wo) which side of the surface it is on (the IOR ratio)."""
        return self.perturbs_normals or self.rough_dielectric


@dataclass
class Media:
    """Homogeneous participating media, one row each (core.media), in scene units^-1:
    absorption and scattering coefficients (RGB), the Henyey-Greenstein anisotropy g and the
    emitted radiance per unit length (RGB), as Blender's volume shaders define them."""
    names: list = field(default_factory=list)
    sigma_a: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float64))
    sigma_s: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float64))
    g: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float64))
    emission: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float64))

    @property
    def count(self) -> int:
        return len(self.names)

    @classmethod
    def from_rows(cls, rows: list[dict]) -> "Media":
        """From dicts with keys name, sigma_a, sigma_s (RGB), g and emission (RGB)."""
        def col(key, default, width=None):
            arr = np.asarray([r.get(key, default) for r in rows], np.float64)
            return arr.reshape(len(rows), width) if width else arr.reshape(len(rows))
        return cls(names=[r.get("name", f"medium{i}") for i, r in enumerate(rows)],
                   sigma_a=col("sigma_a", (0.0, 0.0, 0.0), 3), sigma_s=col("sigma_s", (0.0, 0.0, 0.0), 3),
                   g=col("g", 0.0), emission=col("emission", (0.0, 0.0, 0.0), 3))


@dataclass
class Instances:
    """How a Geometry's rows were placed, for an acceleration structure that instances them
    (core.embree): instance k of mesh ``mesh[k]`` fills rows first_row[k] .. first_row[k] +
    T - 1 with that mesh's ``local`` (T,3,3) float32 corners through the 4x4 ``to_world[k]``,
    its corners 1 and 2 swapped where ``mirrored[k]`` (a negative determinant).  Only meshes
    placed more than once are listed; the other rows stand on their own."""
    local: list = field(default_factory=list)                                             # [(T,3,3) float32]
    mesh: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))               # (K,)
    first_row: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))          # (K,)
    to_world: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))             # (K,4,4)
    mirrored: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))               # (K,)

    @property
    def count(self) -> int:
        return int(len(self.mesh))

    @property
    def local_triangles(self) -> int:
        return int(sum(len(v) for v in self.local))

    @property
    def placed_triangles(self) -> int:
        """The Geometry rows the instances fill."""
        return int(sum(len(self.local[m]) for m in self.mesh))


@dataclass
class Geometry:
    """All triangles of all instances, already in world space (``instances``, if given,
    says which rows are copies of which mesh: an acceleration structure may instance them)."""
    vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3), np.float32))  # (T,3,3)
    normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3), np.float32))   # (T,3,3) per-corner shading normals
    uvs: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 2), np.float32))       # (T,3,2)
    material: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))            # (T,)
    # Blender's Object pass_index of each triangle's object (the Object Index pass, core.aovs);
    # empty = 0 everywhere.
    object_index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))        # (T,)
    # Whether each triangle's mesh has a UV map (the UV pass's third channel: Cycles writes
    # 1 on meshes with one, 0 elsewhere); empty = every mesh has one.
    uv_mapped: np.ndarray = field(default_factory=lambda: np.ones(0, bool))                # (T,)
    instances: Instances | None = None

    @property
    def count(self) -> int:
        return int(self.vertices.shape[0])

    def corner_bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(lo, hi) of every corner with finite coordinates (float64), or None if there is
        none.  The float32 corners are reduced as they are (exact in float64), one column at
        a time (numpy reduces a strided column ~20x faster than axis 0 of the (N,3) array),
        without a float64 copy: 9.8 M triangles took 9.7 s and ~2 GiB of temporaries that way,
        0.1 s and none this way.  NaN and inf show in the column extremes; only then are the
        points left out, a chunk at a time."""
        corners = self.vertices.reshape(-1, 3)
        if len(corners) == 0:
            return None
        lo = np.array([corners[:, k].min() for k in range(3)], np.float64)
        hi = np.array([corners[:, k].max() for k in range(3)], np.float64)
        if np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)):
            return lo, hi
        extremes = []
        for start in range(0, len(corners), 1 << 20):
            chunk = corners[start:start + (1 << 20)]
            chunk = chunk[np.all(np.isfinite(chunk), axis=1)]
            if len(chunk):
                extremes += [chunk.min(axis=0), chunk.max(axis=0)]
        if not extremes:
            return None
        extremes = np.asarray(extremes, np.float64)
        return extremes.min(axis=0), extremes.max(axis=0)

    def surface_attributes(self) -> np.ndarray:
        """Per-corner (T, 3, SURFACE_ATTRS) float32: UV, dP/du, dP/dv, shading normal.

        dP/du and dP/dv solve e1 = dPdu du1 + dPdv dv1, e2 = dPdu du2 + dPdv dv2 over the
        triangle's edges (one tangent frame per triangle, the MikkTSpace frame of a planar
        face; MikkTSpace additionally averages the frames of the faces around a vertex).
        Triangles with degenerate UVs get zero vectors: no perturbation there."""
        t = self.count
        v = self.vertices.astype(np.float64)
        uv = self.uvs[..., :2].astype(np.float64) if len(self.uvs) == t else np.zeros((t, 3, 2))
        e1, e2 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
        d1, d2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
        det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
        scale = np.abs(d1).max(axis=1) * np.abs(d2).max(axis=1)
        ok = np.isfinite(det) & (np.abs(det) > 1e-9 * np.maximum(scale, 1e-30)) & (scale > 0)
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)[:, None]
        dpdu = (d2[:, 1:2] * e1 - d1[:, 1:2] * e2) * inv
        dpdv = (d1[:, 0:1] * e2 - d2[:, 0:1] * e1) * inv
        out = np.empty((t, 3, SURFACE_ATTRS), np.float32)
        out[:, :, ATTR_UV] = uv
        out[:, :, ATTR_DPDU] = dpdu[:, None]
        out[:, :, ATTR_DPDV] = dpdv[:, None]
        out[:, :, ATTR_NORMAL] = self.normals if len(self.normals) == t else 0.0
        return out


@dataclass
class Lights:
    """Blender lamps (emissive meshes are found from ``Materials.emission``)."""
    names: list = field(default_factory=list)
    kind: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    position: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float64))
    # Emission axis: spot axis, area normal (the side it emits to), and for a sun the
    # direction the light travels (from the sun towards the scene).
    direction: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float64))
    # Area lights: half-extent vectors of the light's rectangle / ellipse in world space.
    axis_u: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float64))
    axis_v: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float64))
    shape: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    radius: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float64))       # point/spot sphere radius
    # Point / spot lamps with a radius: Blender's Soft Falloff (Light.use_soft_falloff, on by
    # default for every new lamp).  On, Cycles draws the lamp as a disk of that radius through
    # its centre facing the shading point (irradiance I / (d^2 + r^2) head-on); off, as a
    # true sphere (I / d^2).  core.lights has both.  A zero-length column means on.
    soft_falloff: np.ndarray = field(default_factory=lambda: np.ones(0, bool))
    # point/spot: intensity I [W/sr]; sun: irradiance E [W/m^2]; area: radiance L.
    intensity: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float64))
    spot_half_angle: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float64))
    spot_blend: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float64))
    sun_angle: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float64))    # angular diameter [rad]
    # Blender's object ray visibility: lamps are hidden from camera rays by default.
    visible_camera: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    # Blender's per-light ray visibility (Object > Visibility > Ray Visibility): a lamp
    # hidden from diffuse / glossy / transmission rays lights nothing through those BSDF
    # lobes (core.bsdf HIDE_*; honoured on camera paths, see core.integrators.common).
    visible_diffuse: np.ndarray = field(default_factory=lambda: np.ones(0, bool))
    visible_glossy: np.ndarray = field(default_factory=lambda: np.ones(0, bool))
    visible_transmission: np.ndarray = field(default_factory=lambda: np.ones(0, bool))

    @property
    def count(self) -> int:
        return int(self.kind.shape[0])

    def hidden_categories(self) -> np.ndarray:
        """Per lamp, the BSDF categories it is hidden from as core.bsdf HIDE_* bits (1
        diffuse, 2 glossy, 4 transmission; 0 for a lamp every ray type sees).  Columns left
        at their zero-length default (a Lights built field by field) mean visible."""
        def hidden(column):
            return ~column if len(column) == self.count else np.zeros(self.count, bool)
        return (hidden(self.visible_diffuse) * 1 + hidden(self.visible_glossy) * 2
                + hidden(self.visible_transmission) * 4).astype(np.int64)

    def soft_falloff_flags(self) -> np.ndarray:
        """Per lamp, Soft Falloff on (Blender's default where the column was left empty)."""
        return self.soft_falloff.astype(bool) if len(self.soft_falloff) == self.count else np.ones(self.count, bool)

    @classmethod
    def from_rows(cls, rows: list[dict]) -> "Lights":
        def col(key, default, width=None, dtype=np.float64):
            arr = np.asarray([r.get(key, default) for r in rows], dtype)
            return arr.reshape(len(rows), width) if width else arr.reshape(len(rows))
        return cls(
            names=[r.get("name", f"light{i}") for i, r in enumerate(rows)],
            kind=col("kind", LIGHT_POINT, dtype=np.int32),
            position=col("position", (0, 0, 0), 3),
            direction=col("direction", (0, 0, -1), 3),
            axis_u=col("axis_u", (0.5, 0, 0), 3),
            axis_v=col("axis_v", (0, 0.5, 0), 3),
            shape=col("shape", AREA_RECTANGLE, dtype=np.int32),
            radius=col("radius", 0.0),
            soft_falloff=col("soft_falloff", True, dtype=bool),
            intensity=col("intensity", (0, 0, 0), 3),
            spot_half_angle=col("spot_half_angle", np.pi / 4),
            spot_blend=col("spot_blend", 0.0),
            sun_angle=col("sun_angle", 0.0),
            visible_camera=col("visible_camera", False, dtype=bool),
            visible_diffuse=col("visible_diffuse", True, dtype=bool),
            visible_glossy=col("visible_glossy", True, dtype=bool),
            visible_transmission=col("visible_transmission", True, dtype=bool),
        )


@dataclass
class Camera:
    """A pinhole or orthographic camera, optionally with a thin lens.  Camera space looks
    down -Z with +Y up (Blender).

    ``frame`` is the image rectangle in camera space: for a perspective camera on the plane
    z = -1 (so shift and sensor fit are already applied), for an orthographic camera the
    rectangle itself (x_min, y_min, x_max, y_max).  ``width``/``height`` are the full frame
    in pixels; ``region`` is the sub-rectangle actually rendered (border), in pixels with
    row 0 at the top: (x0, y0, x1, y1), half-open.
    """
    kind: str = "PERSP"
    to_world: np.ndarray = field(default_factory=lambda: np.eye(4))
    frame: tuple = (-0.5, -0.5, 0.5, 0.5)
    clip_start: float = 1e-3
    clip_end: float = 1e30
    width: int = 64
    height: int = 64
    region: tuple | None = None
    # Pixel filter width in pixels (Blender's render.filter_size; Cycles' Blackman-Harris).
    filter_width: float = 1.5
    # Thin lens (depth of field), as Cycles' camera: the aperture's radius in scene units
    # (0 = pinhole), the distance of the plane in focus along the view axis, the blade
    # count (< 3 = a disk, otherwise a regular polygon inscribed in the radius), its
    # rotation (radians) and the anamorphic ratio (the aperture's x is divided by it).
    lens_radius: float = 0.0
    focus_distance: float = 10.0
    aperture_blades: int = 0
    aperture_rotation: float = 0.0
    aperture_ratio: float = 1.0

    @property
    def render_region(self) -> tuple:
        return self.region if self.region is not None else (0, 0, self.width, self.height)


@dataclass
class Scene:
    geometry: Geometry = field(default_factory=Geometry)
    materials: Materials = field(default_factory=Materials)
    lights: Lights = field(default_factory=Lights)
    camera: Camera = field(default_factory=Camera)
    world_radiance: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float64))
    # Optional HDR environment (core.textures.Texture, lat-long, linear, strength applied);
    # world_radiance then holds its mean radiance (over solid angle).
    world_texture: object = None
    warnings: list = field(default_factory=list)
    # Participating media (core.media): the table, and the world's medium (Blender's world
    # Volume: fills all space outside and inside objects, as in Cycles), -1 none.
    media: Media = field(default_factory=Media)
    world_medium: int = -1

    def __post_init__(self):
        # Normal / bump maps and rough dielectrics need more than the UV at every hit: widen
        # the per-corner attributes once (see SURFACE_ATTRS); the caller's Geometry is left
        # as it is.
        geo = self.geometry
        if (self.materials.needs_surface_attributes and geo.count
                and (geo.uvs.ndim != 3 or geo.uvs.shape[-1] < SURFACE_ATTRS)):
            self.geometry = replace(geo, uvs=geo.surface_attributes())

    @property
    def has_media(self) -> bool:
        """True when the world or a material the geometry uses holds a medium that does
        something (a medium of density 0 is none: the image is the one without it)."""
        media = self.media
        if media.count == 0:
            return False
        active = np.any((media.sigma_a > 0) | (media.sigma_s > 0) | (media.emission > 0), axis=1)
        if 0 <= self.world_medium < media.count and active[self.world_medium]:
            return True
        mats = self.materials
        if len(mats.medium) != mats.count or not self.geometry.count:
            return False
        used = mats.medium[np.unique(self.geometry.material)]
        used = used[(used >= 0) & (used < media.count)]
        return bool(np.any(active[used])) or bool(np.any(mats.null_surface[np.unique(self.geometry.material)])
                                                  if len(mats.null_surface) == mats.count else False)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds of geometry (:meth:`Geometry.corner_bounds`), lamps and camera
        (never empty); points with a non-finite coordinate are left out."""
        extremes = self.geometry.corner_bounds()
        pts = [np.asarray(extremes, np.float64).reshape(-1, 3)] if extremes is not None else []
        if self.lights.count:
            pts.append(self.lights.position[self.lights.kind != LIGHT_SUN])
        pts.append(self.camera.to_world[:3, 3][None])
        allp = np.concatenate([p for p in pts if len(p)], axis=0)
        allp = allp[np.all(np.isfinite(allp), axis=1)]
        if len(allp) == 0:
            return np.zeros(3), np.ones(3)
        return allp.min(axis=0), allp.max(axis=0)

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """Centre and radius of the sphere around the bounds (SmallVCM's scene sphere)."""
        lo, hi = self.bounds()
        centre = 0.5 * (lo + hi)
        radius = float(0.5 * np.linalg.norm(hi - lo))
        return centre, max(radius, 1e-30)
