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
    # Subsurface scattering (core.subsurface; Principled BSDF's Subsurface): the weight, the
    # share of the diffuse base that random-walks inside the mesh instead; Radius (RGB) and
    # Scale (their product is the mean free path before Cycles' 1 / (4 pi)), Anisotropy (the
    # walk's Henyey-Greenstein g) and IOR (the Subsurface IOR; Random Walk refracts in at
    # the material's IOR, only Random Walk (Skin) reads this one).  Empty = none.
    subsurface: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    subsurface_radius: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    subsurface_scale: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    subsurface_anisotropy: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    subsurface_ior: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))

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
            subsurface=col("subsurface", 0.0),
            subsurface_radius=col("subsurface_radius", (1.0, 0.2, 0.1), 3),
            subsurface_scale=col("subsurface_scale", 0.05),
            subsurface_anisotropy=col("subsurface_anisotropy", 0.0),
            subsurface_ior=col("subsurface_ior", 1.4),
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


# Instances of one mesh from which its bounds are taken over its distinct corner points
# (Instances.bound_points).
DEDUPLICATE_FROM = 16


@dataclass
class Instances:
    """Meshes placed more than once, held once: each mesh's local triangles (the prototype
    tables, every mesh's rows one after another: mesh m owns prototype rows mesh_first[m] ..
    mesh_first[m + 1] - 1) and, per instance k, its mesh, 4x4 ``to_world`` matrix, whether
    it is ``mirrored`` (a negative determinant: its corners 1 and 2 swap, so the winding
    keeps agreeing with the shading normals) and its object's pass index.

    Instance k's triangles are the Geometry's rows first_row[k] .. first_row[k] + T - 1 (T
    its mesh's triangles), after every flat row and in instance order, as Embree reports a
    hit on them: (instance, primitive) is the row first_row[k] + primitive.  Nothing of them
    is stored in world space; the readers (core.geometry_kernels' surface and frames, the
    Geometry's per-row look-ups) place the prototype's corners through the matrix where they
    read them, with the arithmetic of engine.meshes' placement (flattened() writes the same
    world-space rows)."""
    vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3), np.float32))      # (P,3,3) local
    normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3), np.float32))       # (P,3,3) local
    uvs: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 2), np.float32))           # (P,3,2)
    material: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))                # (P,)
    mesh_first: np.ndarray = field(default_factory=lambda: np.zeros(1, np.int64))              # (M+1,)
    uv_mapped: np.ndarray = field(default_factory=lambda: np.ones(0, bool))                    # (M,)
    mesh: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))                    # (K,)
    to_world: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))                  # (K,4,4)
    mirrored: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))                    # (K,)
    object_index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))            # (K,)
    first_row: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))               # (K,)
    # Per mesh, a token naming its prototype's content (equal tokens: the same triangles) or
    # None: core.embree keeps a mesh's BVH for the next Embree scene of the same token.
    mesh_tokens: tuple = ()
    _kernel_tables: tuple | None = field(default=None, init=False, repr=False, compare=False)
    _bound_points: tuple | None = field(default=None, init=False, repr=False, compare=False)

    @classmethod
    def of_meshes(cls, meshes: list[dict], placements: list[list], first_row: int) -> "Instances":
        """From per-mesh local arrays (dicts of vertices, normals, uvs (T,3,2), material (T,)
        and optionally uv_mapped) and their placements [(4x4 matrix, pass index), ...]; the
        first instance's rows start at ``first_row`` (the flat rows before them)."""
        sizes = np.array([len(m["material"]) for m in meshes], np.int64)
        counts = [len(p) for p in placements]
        mesh = np.repeat(np.arange(len(meshes), dtype=np.int32), counts)
        to_world = (np.stack([np.asarray(matrix, np.float64) for p in placements for matrix, _ in p])
                    if mesh.size else np.zeros((0, 4, 4)))
        rows = sizes[mesh]
        mesh_first = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        # Allocated at their final size and filled mesh by mesh (cast in place: no float32
        # temporaries of the engine's float64 local arrays to concatenate).
        total = int(mesh_first[-1])
        tables = {"vertices": np.empty((total, 3, 3), np.float32), "normals": np.empty((total, 3, 3), np.float32),
                  "uvs": np.empty((total, 3, 2), np.float32), "material": np.empty(total, np.int32)}
        for m, a, b in zip(meshes, mesh_first[:-1], mesh_first[1:]):
            for name, table in tables.items():
                table[a:b] = m[name][..., :2] if name == "uvs" else m[name]
        return cls(**tables, mesh_first=mesh_first,
                   uv_mapped=np.array([bool(m.get("uv_mapped", True)) for m in meshes], bool),
                   mesh=mesh, to_world=to_world, mirrored=np.linalg.det(to_world[:, :3, :3]) < 0,
                   object_index=np.array([index for p in placements for _, index in p], np.int32),
                   first_row=(first_row + np.concatenate([[0], np.cumsum(rows)[:-1]])).astype(np.int64)
                   if mesh.size else np.zeros(0, np.int64),
                   mesh_tokens=tuple(m.get("token") for m in meshes))

    @property
    def count(self) -> int:
        return int(len(self.mesh))

    @property
    def meshes(self) -> int:
        return int(len(self.mesh_first) - 1)

    @property
    def mesh_triangles(self) -> np.ndarray:
        """(M,) triangles of each mesh."""
        return np.diff(self.mesh_first)

    @property
    def local(self) -> list:
        """Each mesh's local (T,3,3) float32 corners (views of the prototype table)."""
        return [self.vertices[a:b] for a, b in zip(self.mesh_first[:-1].tolist(), self.mesh_first[1:].tolist())]

    @property
    def local_triangles(self) -> int:
        return int(len(self.material))

    @property
    def placed_triangles(self) -> int:
        """The Geometry rows the instances stand for."""
        return int(self.mesh_triangles[self.mesh].sum()) if self.count else 0

    def normal_matrices(self) -> np.ndarray:
        """(K,3,3) inverses of the instances' linear parts (normals go by their transpose, as
        engine.meshes' placement applies them)."""
        from . import geometry_kernels as GK      # numba: not at import
        return GK.inverse_linear_parts(self.to_world)

    def kernel_tables(self) -> tuple:
        """The tables core.geometry_kernels' readers take, in their order and dtypes
        (first row, prototype offset, matrix, normal matrix and mirrored flag per instance;
        prototype corners, normals, UVs and material).  Made once: the placement is fixed
        when the instances are made, and the normal matrices of 10k instances take 20 ms."""
        if self._kernel_tables is None:
            self._kernel_tables = self._make_kernel_tables()
        return self._kernel_tables

    def __getstate__(self):
        # A worker process (core.processes) makes its own tables rather than receive them.
        return dict(self.__dict__, _kernel_tables=None, _bound_points=None)

    def bound_points(self) -> tuple[np.ndarray, np.ndarray]:
        """The local points whose placements bound the instances (core.geometry_kernels.
        instance_bounds): float32 (P,3) and each mesh's first row (M+1,).  A mesh placed
        DEDUPLICATE_FROM times or more gives its distinct corner points (a closed mesh's
        vertex is a corner of ~6 triangles: a sixth of the work per instance); one placed
        fewer times gives its corners as they are (np.unique sorted a 1.3 M-triangle mesh's
        corners in 2.8 s, where placing them all took milliseconds).  Made once."""
        if self._bound_points is None:
            placed = np.bincount(self.mesh, minlength=self.meshes)
            points = [np.unique(corners.reshape(-1, 3), axis=0) if placed[m] >= DEDUPLICATE_FROM
                      else corners.reshape(-1, 3) for m, corners in enumerate(self.local)]
            first = np.concatenate([[0], np.cumsum([len(p) for p in points])]).astype(np.int64)
            self._bound_points = (np.ascontiguousarray(np.concatenate(points), np.float32), first)
        return self._bound_points

    def _make_kernel_tables(self) -> tuple:
        return (np.ascontiguousarray(self.first_row, np.int64),
                np.ascontiguousarray(self.mesh_first[:-1][self.mesh], np.int64),
                np.ascontiguousarray(self.to_world, np.float64),
                np.ascontiguousarray(self.normal_matrices(), np.float64),
                np.ascontiguousarray(self.mirrored, np.bool_),
                np.ascontiguousarray(self.vertices, np.float32), np.ascontiguousarray(self.normals, np.float32),
                np.ascontiguousarray(self.uvs[..., :2], np.float32), np.ascontiguousarray(self.material, np.int32))

    def instance_of(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(instance, prototype row) of Geometry rows that are instances' (none flat)."""
        k = np.searchsorted(self.first_row, rows, side="right") - 1
        return k, self.mesh_first[self.mesh[k]] + (rows - self.first_row[k])


def no_instance_tables() -> tuple:
    """Instances.kernel_tables of a Geometry without instances (one signature for both)."""
    return Instances().kernel_tables()


@dataclass
class Geometry:
    """The triangles of the scene, in world space, one row each; ``instances``, if given,
    adds the rows of meshes placed more than once after these (``count`` counts both), held
    as their local triangles once and a transform per instance.  ``vertices`` .. ``uv_mapped``
    are the flat rows only: read per-row data of any row through ``material_of`` and the
    like, or core.accel.Accelerator (hit points, normals, attributes, frames)."""
    vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3), np.float32))  # (F,3,3)
    normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3), np.float32))   # (F,3,3) per-corner shading normals
    uvs: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 2), np.float32))       # (F,3,2)
    material: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))            # (F,)
    # Blender's Object pass_index of each triangle's object (the Object Index pass, core.aovs);
    # empty = 0 everywhere.
    object_index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))        # (F,)
    # Whether each triangle's mesh has a UV map (the UV pass's third channel: Cycles writes
    # 1 on meshes with one, 0 elsewhere); empty = every mesh has one.
    uv_mapped: np.ndarray = field(default_factory=lambda: np.ones(0, bool))                # (F,)
    instances: Instances | None = None

    @property
    def flat_count(self) -> int:
        """Rows held in world space (the first ones)."""
        return int(self.vertices.shape[0])

    @property
    def count(self) -> int:
        """Every row: the flat ones and the instances'."""
        return self.flat_count + (self.instances.placed_triangles if self.instances is not None else 0)

    # -- per-row look-ups of any row (flat or an instance's) -------------------------------
    def _split(self, rows):
        rows = np.asarray(rows, np.int64)
        flat = rows < self.flat_count
        return rows, flat, ~flat if self.instances is not None else np.zeros(len(rows), bool)

    def material_of(self, rows) -> np.ndarray:
        """Material row of Geometry rows."""
        if self.instances is None:
            return self.material[rows] if isinstance(rows, np.ndarray) else self.material[np.atleast_1d(rows)]
        rows, flat, placed = self._split(np.atleast_1d(rows))
        if not np.any(placed):
            return self.material[rows]
        out = np.empty(len(rows), np.int32)
        out[flat] = self.material[rows[flat]]
        out[placed] = self.instances.material[self.instances.instance_of(rows[placed])[1]]
        return out

    def object_index_of(self, rows) -> np.ndarray:
        """Object pass index of Geometry rows (0 where the geometry holds none)."""
        rows, flat, placed = self._split(np.atleast_1d(rows))
        out = np.zeros(len(rows), np.int32)
        if len(self.object_index) == self.flat_count:
            out[flat] = self.object_index[rows[flat]]
        if np.any(placed) and len(self.instances.object_index) == self.instances.count:
            out[placed] = self.instances.object_index[self.instances.instance_of(rows[placed])[0]]
        return out

    def uv_mapped_of(self, rows) -> np.ndarray:
        """Whether the meshes of Geometry rows have a UV map (True where not recorded)."""
        rows, flat, placed = self._split(np.atleast_1d(rows))
        out = np.ones(len(rows), bool)
        if len(self.uv_mapped) == self.flat_count:
            out[flat] = self.uv_mapped[rows[flat]]
        inst = self.instances
        if np.any(placed) and len(inst.uv_mapped) == inst.meshes:
            out[placed] = inst.uv_mapped[inst.mesh[inst.instance_of(rows[placed])[0]]]
        return out

    def used_materials(self) -> np.ndarray:
        """The material rows some triangle uses (sorted, unique)."""
        used = [self.material]
        if self.instances is not None and self.instances.count:
            inst = self.instances
            placed = np.unique(inst.mesh)
            used += [inst.material[a:b] for a, b in zip(inst.mesh_first[placed], inst.mesh_first[placed + 1])]
        return np.unique(np.concatenate(used)) if len(used) > 1 else np.unique(self.material)

    # -- world-space rows of instances, where a reader needs them all -----------------------
    def placed_rows(self, mesh: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World-space (vertices, normals, uvs) of every instance of ``mesh``, instance after
        instance (engine.meshes' placement kernel: the flattened scene's rows exactly)."""
        from . import geometry_kernels as GK      # numba: not at import
        inst = self.instances
        which = np.nonzero(inst.mesh == mesh)[0]
        a, b = int(inst.mesh_first[mesh]), int(inst.mesh_first[mesh + 1])
        n = len(which) * (b - a)
        vertices, normals = np.empty((n, 3, 3), np.float32), np.empty((n, 3, 3), np.float32)
        uvs = np.empty((n, 3, 2), np.float32)
        matrices = np.ascontiguousarray(inst.to_world[which], np.float64)
        GK.place_instances(inst.vertices[a:b].astype(np.float64), inst.normals[a:b].astype(np.float64),
                           np.ascontiguousarray(inst.uvs[a:b, :, :2], np.float32), matrices,
                           GK.inverse_linear_parts(matrices), np.ascontiguousarray(inst.mirrored[which]),
                           vertices, normals, uvs)
        return vertices, normals, uvs

    def flattened(self, meshes=None) -> "Geometry":
        """This geometry with the instances of ``meshes`` (default: all) written out as flat
        world-space rows, placed after the flat rows in row order (so a geometry flattened
        whole has the same rows in the same order as this one: what every reader sees of it).
        UVs come out UV-only (core.scene.Scene widens them again where materials need it)."""
        inst = self.instances
        if inst is None:
            return self
        chosen = set(range(inst.meshes) if meshes is None else (int(m) for m in meshes))
        keep = np.array([int(m) not in chosen for m in inst.mesh], bool)
        parts = {"vertices": [self.vertices], "normals": [self.normals],
                 "uvs": [np.ascontiguousarray(self.uvs[..., :2])], "material": [self.material],
                 "object_index": [self.object_index if len(self.object_index) == self.flat_count
                                  else np.zeros(self.flat_count, np.int32)],
                 "uv_mapped": [self.uv_mapped if len(self.uv_mapped) == self.flat_count
                               else np.ones(self.flat_count, bool)]}
        placed = {m: self.placed_rows(m) for m in sorted(chosen)}
        at = {m: 0 for m in placed}
        sizes = inst.mesh_triangles
        for k in np.nonzero(~keep)[0]:      # the flattened instances, in row order
            m = int(inst.mesh[k])
            t = int(sizes[m])
            v, n, uv = (a[at[m]:at[m] + t] for a in placed[m])
            at[m] += t
            parts["vertices"].append(v)
            parts["normals"].append(n)
            parts["uvs"].append(uv)
            parts["material"].append(inst.material[inst.mesh_first[m]:inst.mesh_first[m + 1]])
            parts["object_index"].append(np.full(t, inst.object_index[k] if len(inst.object_index) else 0, np.int32))
            parts["uv_mapped"].append(np.full(t, inst.uv_mapped[m] if len(inst.uv_mapped) else True, bool))
        flat = Geometry(**{name: np.concatenate(arrays) for name, arrays in parts.items()})
        if np.any(keep):
            # Only the meshes still instanced keep their prototypes (core.embree builds a BVH
            # for each), renumbered in their order.
            kept = np.unique(inst.mesh[keep])
            renumber = np.full(inst.meshes, -1, np.int32)
            renumber[kept] = np.arange(len(kept), dtype=np.int32)
            proto = np.concatenate([np.arange(inst.mesh_first[m], inst.mesh_first[m + 1]) for m in kept])
            rows = sizes[inst.mesh[keep]]
            flat.instances = Instances(
                vertices=inst.vertices[proto], normals=inst.normals[proto], uvs=inst.uvs[proto],
                material=inst.material[proto], mesh_first=np.concatenate([[0], np.cumsum(sizes[kept])]).astype(np.int64),
                uv_mapped=inst.uv_mapped[kept] if len(inst.uv_mapped) == inst.meshes else inst.uv_mapped,
                mesh=renumber[inst.mesh[keep]], to_world=inst.to_world[keep], mirrored=inst.mirrored[keep],
                object_index=inst.object_index[keep] if len(inst.object_index) else inst.object_index,
                first_row=(flat.flat_count + np.concatenate([[0], np.cumsum(rows)[:-1]])).astype(np.int64),
                mesh_tokens=tuple(inst.mesh_tokens[m] for m in kept) if inst.mesh_tokens else ())
        return flat

    def world_corners(self, rows) -> np.ndarray:
        """(N,3,3) float32 world-space corners of Geometry rows (flat or instances')."""
        from . import geometry_kernels as GK      # numba: not at import
        rows = np.ascontiguousarray(np.atleast_1d(rows), np.int64)
        out = np.empty((len(rows), 3, 3), np.float32)
        tables = self.instances.kernel_tables() if self.instances is not None else no_instance_tables()
        GK.corners_of_rows(rows, self.vertices, tables, out)
        return out

    def corner_bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(lo, hi) of every corner with finite coordinates (float64), or None if there is
        none.  The float32 corners are reduced as they are (exact in float64), one column at
        a time (numpy reduces a strided column ~20x faster than axis 0 of the (N,3) array),
        without a float64 copy: 9.8 M triangles took 9.7 s and ~2 GiB of temporaries that way,
        0.1 s and none this way.  NaN and inf show in the column extremes; only then are the
        points left out, a chunk at a time."""
        extremes = self._flat_bounds()
        if self.instances is None or not self.instances.count:
            return extremes
        from . import geometry_kernels as GK      # numba: not at import
        inst = self.instances
        points, point_first = inst.bound_points()
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        GK.instance_bounds(points, point_first, np.ascontiguousarray(inst.mesh, np.int32),
                           np.ascontiguousarray(inst.to_world, np.float64), lo, hi)
        if extremes is not None:
            lo, hi = np.minimum(lo, extremes[0]), np.maximum(hi, extremes[1])
        return (lo, hi) if np.all(lo <= hi) else None

    def _flat_bounds(self):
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
        """Per-corner (F, 3, SURFACE_ATTRS) float32 of the flat rows: UV, dP/du, dP/dv, shading normal.

        dP/du and dP/dv solve e1 = dPdu du1 + dPdv dv1, e2 = dPdu du2 + dPdv dv2 over the
        triangle's edges (one tangent frame per triangle, the MikkTSpace frame of a planar
        face; MikkTSpace additionally averages the frames of the faces around a vertex).
        Triangles with degenerate UVs get zero vectors: no perturbation there."""
        t = self.flat_count     # the instances' rows: core.geometry_kernels.surface, at each hit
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
        if geo.instances is not None and geo.instances.count and len(self.materials.emission):
            # Emissive meshes are light sources: LightSet's emitter tables (and the sampling
            # and photon-emission kernels) read world-space rows, so their instances are
            # flattened; the rest stay instances.
            emissive = np.max(np.asarray(self.materials.emission, np.float64).reshape(-1, 3), axis=1) > 0.0
            inst = geo.instances
            lit = [m for m in range(inst.meshes)
                   if np.any(emissive[inst.material[inst.mesh_first[m]:inst.mesh_first[m + 1]]])]
            if lit:
                geo = self.geometry = geo.flattened(lit)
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
        materials = self.geometry.used_materials()
        used = mats.medium[materials]
        used = used[(used >= 0) & (used < media.count)]
        return bool(np.any(active[used])) or bool(np.any(mats.null_surface[materials])
                                                  if len(mats.null_surface) == mats.count else False)

    def bounds(self, extremes=False) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds of geometry (:meth:`Geometry.corner_bounds`, or ``extremes``
        if the caller has them already), lamps and camera (never empty); points with a
        non-finite coordinate are left out."""
        if extremes is False:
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

    def bounding_sphere(self, extremes=False) -> tuple[np.ndarray, float]:
        """Centre and radius of the sphere around the bounds (SmallVCM's scene sphere);
        ``extremes`` as for :meth:`bounds`."""
        lo, hi = self.bounds(extremes)
        centre = 0.5 * (lo + hi)
        radius = float(0.5 * np.linalg.norm(hi - lo))
        return centre, max(radius, 1e-30)
