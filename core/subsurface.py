"""Subsurface scattering as a random walk inside the mesh (Cycles' Random Walk; the model
and its sources are in core.subsurface_kernels' docstring).

A material's subsurface (core.scene.Materials ``subsurface``, its weight) takes that share
of the diffuse base: the base's lobe keeps (1 - weight) of its colour and of its share of
the BSDF's lobe choice, and the subsurface lobe gets the rest, the share Cycles' Principled
BSDF gives its subsurface closure.  A path tracer's vertex that picks the subsurface lobe
refracts into the surface, random-walks in the homogeneous medium that the base colour and
the radius define (per channel), and leaves the surface where the walk reaches it, as a
diffuse vertex there (light sampling and the next bounce as at a white Lambert surface).

The walk ends at the first surface of the entry's material it reaches; surfaces of other
materials inside the mesh are passed through (Cycles intersects the entry's object alone;
the core has no object identity, and one material per closed mesh gives the same).

The path tracer and the photon mappers walk (core.integrators.SUBSURFACE_ALGORITHMS: pt's
camera paths go on from the exit; the camera paths of pm, ppm, sppm and pppm end there, a
terminal vertex or visible point with the exit's BSDF, and pm's final-gather rays walk too;
every photon method's photons walk, core.photons), where embreex's Embree 4 library is at
hand (the walk's kernel calls it, core.embree); otherwise, and in lt, bpt, bpm and vcm, the
subsurface share renders as diffuse (the BSDF kernels ignore the subsurface columns) and
core.render says so.
"""
from __future__ import annotations

import ctypes
import threading
import weakref
from typing import NamedTuple

import numpy as np

from . import embree
from . import subsurface_kernels as SK
from .bsdf import BSDF
from .scene import Materials

_WHITE_LAMBERT = Materials.from_rows([dict(name="subsurface exit", base_color=(1.0, 1.0, 1.0), specular=0.0)])


def has_subsurface(materials: Materials, geometry=None) -> bool:
    """Whether some material (of ``geometry``'s triangles, when given) has subsurface."""
    w = getattr(materials, "subsurface", None)
    if w is None or len(w) != materials.count:
        return False
    if geometry is not None:
        used = geometry.used_materials() if geometry.count else np.zeros(0, np.int64)
        w = w[used]
    return bool(np.any(w > 0.0))


def available() -> bool:
    """Whether the walks can run: their kernel calls the Embree 4 library of embreex's wheel
    itself (core.embree); without it pt renders subsurface as diffuse, as the other
    algorithms (core.render warns)."""
    return embree.library() is not None


def unavailable() -> str:
    """Why the walks cannot run ('' where they can)."""
    return embree.unavailable()


def channel_weights(materials: Materials, mat: np.ndarray) -> np.ndarray:
    """(N,3) the subsurface weight per row and channel: 0 where the material has none and in
    channels whose radius is below MIN_RADIUS (Cycles renders those diffuse)."""
    w = np.clip(materials.subsurface[mat].astype(np.float64), 0.0, 1.0)
    return w[:, None] * (walk_radius(materials, mat) >= SK.MIN_RADIUS)


def walked_materials(materials: Materials) -> np.ndarray:
    """Per material, whether :func:`split` takes a subsurface lobe out of its BSDF (some
    channel's weight above 0, and the walks can run)."""
    if not (has_subsurface(materials) and available()):
        return np.zeros(materials.count, bool)
    return np.any(channel_weights(materials, np.arange(materials.count)) > 0.0, axis=1)


def walk_radius(materials: Materials, mat: np.ndarray) -> np.ndarray:
    """(N,3) the mean free path of the walk's medium: Radius * Scale / (4 pi) (Random Walk)."""
    radius = np.maximum(materials.subsurface_radius[mat].astype(np.float64), 0.0)
    return radius * materials.subsurface_scale[mat].astype(np.float64)[:, None] * SK.RANDOM_WALK_RADIUS_SCALE


def split(bsdf, materials: Materials):
    """The subsurface lobe taken out of ``bsdf``'s diffuse base: (the BSDF of the other
    lobes, the subsurface lobe's probability q per row, its sample weight per row).

    The other lobes' BSDF keeps its lobe choice unnormalised (it sums to 1 - q), so its
    samples, drawn with a first random number u below 1 - q (the rows with u >= 1 - q take
    the subsurface lobe, ``entering``), and its pdfs are those of the whole mixture: light
    sampling's MIS sees the true density of a BSDF-sampled continuation (SK.split_rows, on a
    copy of the rows)."""
    rest = bsdf._with()                      # a copy of the rows: the caller's bsdf stays as it was
    params, rows = rest.parameter_rows()
    table = np.ascontiguousarray(channel_weights(materials, np.arange(materials.count)), np.float64)
    q, weight = np.empty(rest.n), np.empty((rest.n, 3))
    SK.split_rows(params, rows, np.ascontiguousarray(rest.mat, np.int64), table, q, weight)
    return rest, q, weight


def entering(q: np.ndarray, u_choice: np.ndarray) -> np.ndarray:
    """The rows whose lobe choice u_choice picks the subsurface lobe (probability q)."""
    return np.nonzero((q > 0.0) & (u_choice >= 1.0 - q))[0]


class Exits(NamedTuple):
    """Where walks left the surface: ``rows`` of the walked BSDF, exit points ``p``, the exit
    vertices' BSDF (:func:`exit_bsdf`; its ``ng`` faces the way the walk left) and the
    walks' ``throughput`` (the entry's beta times the walk's weight)."""
    rows: np.ndarray
    p: np.ndarray
    bsdf: BSDF
    throughput: np.ndarray

    def __len__(self) -> int:
        return len(self.rows)


def walk(accel, materials: Materials, bsdf, p, beta, rng) -> Exits:
    """Random walks of the rows of ``bsdf`` (surface points p, throughput beta including the
    entry's weight) in the scene ``accel`` traces: entry, walk, exit.  Returns the Exits of
    those that left the surface."""
    n = bsdf.n
    if n == 0:
        return _no_exits()
    scenes = walk_scenes(accel.geometry, materials)
    params, prow = bsdf.parameter_rows()
    direction = np.empty((n, 3))
    ok = np.empty(n, np.bool_)
    SK.enter(params, prow, rng.random((n, 2)), direction, ok)
    mat = np.ascontiguousarray(bsdf.mat, np.int64)
    albedo = np.clip(bsdf.base, 0.0, 1.0)
    g = np.clip(materials.subsurface_anisotropy[mat].astype(np.float64), 0.0, 0.9)
    throughput = np.ascontiguousarray(beta, np.float64).copy()
    sigma_t, alpha = np.empty((n, 3)), np.empty((n, 3))
    SK.coefficients(albedo, walk_radius(materials, mat), g, throughput, sigma_t, alpha)
    position = accel.spawn(p, bsdf.ng, direction)
    # Dwivedi guiding (core.subsurface_kernels): about the entry's shading normal, from its point.
    entry_p, entry_n = np.ascontiguousarray(p, np.float64), np.ascontiguousarray(bsdf.ns, np.float64)
    v, phase_log, fraction = np.empty(n), np.empty(n), np.empty(n)
    SK.guiding(alpha, g, v, phase_log, fraction)
    have_opposite, opposite = np.zeros(n, np.bool_), np.zeros(n)
    exit_prim = np.full(n, -1, np.int64)
    exit_u, exit_v = np.zeros(n), np.zeros(n)
    rows = np.nonzero(ok & (v > 1.0 + 1e-12))[0].astype(np.int64)
    # Each walk's own random stream (SK.uniform), seeded from the path tracer's generator.
    state = rng.integers(0, np.iinfo(np.int64).max, size=n, dtype=np.int64).view(np.uint64)
    rays = SK.walk_rows(scenes.intersect1, scenes.handles, scenes.first, scenes.prim_rows, rows, mat, state,
                        sigma_t, alpha, g, throughput, position, direction, entry_p, entry_n, v, phase_log, fraction,
                        have_opposite, opposite, exit_prim, exit_u, exit_v)
    accel.count_rays(rays)
    left = np.nonzero(exit_prim >= 0)[0]
    if len(left) == 0:
        return _no_exits()
    px, ngx, nsx, _, _ = accel.surface(exit_prim[left], exit_u[left], exit_v[left])
    return Exits(left, px, exit_bsdf(direction[left], ngx, nsx), throughput[left])


def _no_exits() -> Exits:
    z = np.zeros((0, 3))
    return Exits(np.zeros(0, np.int64), z, exit_bsdf(z, z, z), z)


class WalkScenes:
    """What the walks trace against: per material with subsurface, an Embree scene of its
    triangles alone (core.embree.TriangleScenes), so a step's ray finds the nearest surface
    of the walk's own material and passes through every other (Cycles intersects the entry's
    object alone; the core has no object identity, and one material per closed mesh gives
    the same).  ``prim_rows[first[m] + k]`` is the Geometry row of material m's triangle k.
    Instanced rows are placed in world space here (36 B a triangle, and Embree's BVH over
    them), only those of subsurface materials."""

    def __init__(self, geometry, materials: Materials):
        lib = embree.library()
        if lib is None:
            raise RuntimeError(f"subsurface walks need embreex's Embree 4 library: {embree.unavailable()}")
        self.intersect1 = lib.intersect1
        count = materials.count
        walking = _walking(materials)
        all_rows = np.arange(geometry.count, dtype=np.int64)
        row_mat = np.asarray(geometry.material_of(all_rows), np.int64) if geometry.count else all_rows
        keep = walking[row_mat] if geometry.count else np.zeros(0, bool)
        rows = all_rows[keep]
        order = np.argsort(row_mat[rows], kind="stable")
        self.prim_rows = np.ascontiguousarray(rows[order], np.int64)
        sorted_mat = row_mat[self.prim_rows]
        self.first = np.searchsorted(sorted_mat, np.arange(count)).astype(np.int64)
        last = np.searchsorted(sorted_mat, np.arange(count), side="right")
        corners = geometry.world_corners(self.prim_rows) if len(self.prim_rows) else np.zeros((0, 3, 3), np.float32)
        self._scenes = embree.TriangleScenes(
            [corners[self.first[m]:last[m]] if walking[m] else None for m in range(count)], lib)
        self.handles = self._scenes.handles

    def close(self) -> None:
        self._scenes.close()


def _walking(materials: Materials) -> np.ndarray:
    """Per material, whether it has subsurface (walks enter it)."""
    weight = getattr(materials, "subsurface", None)
    if weight is None or len(weight) != materials.count:
        return np.zeros(materials.count, bool)
    return np.asarray(weight) > 0.0


# id(Geometry) -> (a weak reference to it, the materials with subsurface, its WalkScenes);
# an entry goes with its Geometry (Geometry, a dataclass, is not hashable).
_SCENES: dict = {}
_SCENES_LOCK = threading.Lock()


def walk_scenes(geometry, materials: Materials) -> WalkScenes:
    """The WalkScenes of ``geometry`` for the materials that have subsurface, built on the
    first walk over it and kept while the Geometry object lives: threads of one render share
    them, and so do the rendered viewport's restarts, which keep the Geometry object (and its
    Embree scene, core.accel.AcceleratorCache) across view moves and edits of the materials;
    built again where other materials have subsurface."""
    walking = _walking(materials).tobytes()
    gid = id(geometry)
    with _SCENES_LOCK:
        entry = _SCENES.get(gid)
        if entry is None or entry[0]() is not geometry or entry[1] != walking:
            ref = weakref.ref(geometry, lambda _, gid=gid: _SCENES.pop(gid, None))
            entry = _SCENES[gid] = (ref, walking, WalkScenes(geometry, materials))
        return entry[2]


def exit_bsdf(d_out, ng, ns):
    """The diffuse vertex where a walk left the surface along d_out: a white Lambert BSDF on
    the outside (as if the path arrived from outside, Cycles' subsurface_shader_data_setup)."""
    return BSDF(_WHITE_LAMBERT, np.zeros(len(d_out), np.int64), d_out, ng, ns)


def warm_up() -> None:
    """Compile (or load) the walk's kernels on one-element inputs."""
    z = np.tile([0.0, 0.0, 1.0], (1, 1))
    b = BSDF(_WHITE_LAMBERT, np.zeros(1, np.int64), z, z, z)
    params, rows = b.parameter_rows()
    SK.split_rows(params.copy(), rows, np.zeros(1, np.int64), np.zeros((1, 3)), np.empty(1), np.empty((1, 3)))
    wi, ok = np.empty((1, 3)), np.empty(1, np.bool_)
    SK.enter(params, rows, np.full((1, 2), 0.5), wi, ok)
    one3, g = np.full((1, 3), 0.5), np.zeros(1)
    sigma_t, alpha, throughput = np.empty((1, 3)), np.empty((1, 3)), np.ones((1, 3))
    SK.coefficients(one3, one3.copy(), g, throughput, sigma_t, alpha)
    v, lg, fr = np.empty(1), np.empty(1), np.empty(1)
    SK.guiding(alpha, g, v, lg, fr)
    # The walk on no rows, with a never-called stand-in for rtcIntersect1 (as core.embree.warm_up).
    never_called = ctypes.CFUNCTYPE(None, ctypes.c_size_t, ctypes.c_size_t, ctypes.c_size_t)(lambda *_: None)
    none, one = np.zeros(0, np.int64), np.zeros(1, np.int64)
    SK.walk_rows(never_called, np.zeros(1, np.uint64), one, none, none, one, np.zeros(1, np.uint64), sigma_t, alpha,
                 g, throughput, np.zeros((1, 3)), z.copy(), np.zeros((1, 3)), z.copy(), v, lg, fr,
                 np.zeros(1, np.bool_), np.zeros(1), np.full(1, -1, np.int64), np.zeros(1), np.zeros(1))
