"""Participating media along rays: where paths scatter in a medium, and what light samples
see through media (Cycles' homogeneous volumes; Pharr, Jakob and Humphreys, pbrt-v4 ch. 14).

A medium is bounded by the closed meshes whose material holds it (core.scene.Materials
``medium``) or fills space (the world's volume).  Every path carries a medium stack
(core.media_kernels.STACK_DEPTH entries): a surface crossed against its geometric normal
pushes its material's medium, one crossed with it takes that medium off, and the path's
medium is the sum of the stack's (as Cycles' volume stack).  Surfaces that only bound a
medium (``null_surface``) are crossed straight on inside one propagation, without a bounce.
The camera's stack comes from one ray traced out of the camera through every surface
(Cycles' volume_stack_init): a medium left more often than entered holds the camera.

The kernels are in core.media_kernels; here is the loop over the segments between null
surfaces, in wavefront form.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import media_kernels as MK
from .accel import Hits
from .lights import KIND_LAMP
from .sampling import luminance, uniform_sphere
from .scene import LIGHT_SUN

# Null surfaces one propagation may cross before the path is ended (a ray grazing a
# tessellated boundary can cross it several times).
MAX_CROSSINGS = 16
# Lamp attenuation keeps this many segments per ray (the rest use the last one's medium).
SEGMENTS_KEPT = 8
# The camera's stack: the probe ray's direction (any works for closed meshes; this one
# avoids running along the axis-aligned faces of boxes).
PROBE_DIRECTION = np.array([0.3417, 0.8164, 0.4655]) / np.linalg.norm([0.3417, 0.8164, 0.4655])


@dataclass
class Propagation:
    """What happened to a batch of rays between their last vertex and the next one."""
    hits: Hits              # the surface each ray reached (prim -1: none), t from its origin;
                            # for rays that stopped in a medium, t is where (lamps count before it)
    beta: np.ndarray        # (N,3) throughput at the next vertex (surface, medium or sky)
    scattered: np.ndarray   # (N,) bool: the next vertex is in a medium
    stopped: np.ndarray     # (N,) bool: scattered, or ended (too many crossings); not escaped
    phase_g: np.ndarray     # (N,) anisotropy at medium vertices
    lamp_beta: object       # (rows, t) -> (len,3) throughput of lamps hit at t on the way
    light_weight: object    # (rows, emitter) -> (len,) MIS weight of light samples at medium vertices
    t_equiangular: np.ndarray  # (N,) the equiangular point's distance (inf: none)
    equiangular_beta: np.ndarray  # (N,3) throughput of its light sample, MIS weight included
    equiangular_g: np.ndarray  # (N,) anisotropy there
    equiangular_stack: np.ndarray  # (N, STACK_DEPTH) the medium stack there
    equiangular_choice: np.ndarray  # (N,) the uniform number choosing its emitter


class MediumTracer:
    """The scene's media for one render: coefficient tables, the surfaces that bound them,
    and the camera's medium stack."""

    def __init__(self, scene, accel, lights):
        media = scene.media
        self.accel = accel
        self.sigma_a = np.ascontiguousarray(media.sigma_a, np.float64).reshape(-1, 3)
        self.sigma_s = np.ascontiguousarray(media.sigma_s, np.float64).reshape(-1, 3)
        self.g = np.ascontiguousarray(np.clip(media.g, -0.999, 0.999), np.float64).reshape(-1)
        self.emission = np.ascontiguousarray(media.emission, np.float64).reshape(-1, 3)
        mats, geo = scene.materials, scene.geometry
        medium = mats.medium if len(mats.medium) == mats.count else np.full(mats.count, -1, np.int32)
        null = mats.null_surface if len(mats.null_surface) == mats.count else np.zeros(mats.count, bool)
        self.material_medium = medium.astype(np.int32)
        # Per material; a row's through Geometry.material_of (instances' rows have no
        # per-row copy).
        self.geometry = geo
        self.material_null = null.astype(bool)
        used = geo.used_materials() if geo.count else np.zeros(0, np.int64)
        self.media_used = self.material_medium[used]
        self.any_null = bool(np.any(self.material_null[used]))
        self.world_medium = int(scene.world_medium)
        self.camera_stack = self.stack_at(np.asarray(scene.camera.to_world, np.float64)[:3, 3])
        # Equiangular sampling's centres (core.media_kernels), per emitter of the light set:
        # the position of every lamp but the sun; emissive triangles and the world have none.
        self.lights = lights
        n_emitters = len(lights.cdf) if not lights.empty else 0
        self.eq_centre = np.zeros((n_emitters, 3))
        self.eq_has_centre = np.zeros(n_emitters, np.bool_)
        if n_emitters:
            lamp = np.nonzero(lights.kind == KIND_LAMP)[0]
            placed = lamp[np.asarray(scene.lights.kind)[lights.index[lamp]] != LIGHT_SUN]
            self.eq_centre[placed] = np.asarray(scene.lights.position, np.float64)[lights.index[placed]]
            self.eq_has_centre[placed] = True
        self.equiangular = bool(np.any(self.eq_has_centre))

    def used_media(self) -> np.ndarray:
        """The media the scene uses (its materials' and the world's), as indices."""
        used = [int(m) for m in np.unique(self.media_used) if m >= 0]
        if self.world_medium >= 0:
            used.append(self.world_medium)
        return np.asarray(sorted(set(used)), np.int64)

    def tri_medium(self, rows) -> np.ndarray:
        """The medium (-1 none) inside the surface of Geometry rows."""
        return self.material_medium[self.geometry.material_of(rows)]

    def tri_null(self, rows) -> np.ndarray:
        """Whether Geometry rows only bound a medium (crossed without a bounce)."""
        return self.material_null[self.geometry.material_of(rows)]

    def _table(self):
        return self.sigma_a, self.sigma_s, self.g, self.emission

    # -- stacks ---------------------------------------------------------------------------------
    def stack_at(self, point: np.ndarray) -> np.ndarray:
        """The medium stack (STACK_DEPTH,) of a path starting at ``point``: the world's
        medium, then every medium whose boundary a probe ray leaves more often than it enters."""
        stack = np.full(MK.STACK_DEPTH, -1, np.int32)
        entries = [self.world_medium] if self.world_medium >= 0 else []
        balance: dict = {}
        o = point[None].astype(np.float64)
        d = PROBE_DIRECTION[None]
        for _ in range(256):
            hits = self.accel.intersect(o, d)
            if not hits.hit[0]:
                break
            tri = int(hits.prim[0])
            m = int(self.tri_medium(tri)[0])
            if m >= 0:
                leaving = float(self.accel.normal_of(tri)[0] @ d[0]) > 0.0
                balance[m] = balance.get(m, 0) + (1 if leaving else -1)
            p = self.accel.surface(hits.prim, hits.u, hits.v)[0]
            o = self.accel.spawn(p, self.accel.normal_of(hits.prim), d)
        for m, count in sorted(balance.items()):
            entries.extend([m] * max(count, 0))
        entries = entries[:MK.STACK_DEPTH]
        stack[:len(entries)] = entries
        return stack

    def stacks_at(self, points: np.ndarray) -> np.ndarray:
        """stack_at for many points at once (photon origins): one probe ray each along
        PROBE_DIRECTION, traced in batches through every surface.  Where no material holds a
        medium (only the world's, or none) every point has the world's stack, without a probe."""
        n = len(points)
        stack = np.full((n, MK.STACK_DEPTH), -1, np.int32)
        bounded = np.nonzero(self.media_used >= 0)[0]
        if len(bounded) == 0 or n == 0:
            if self.world_medium >= 0:
                stack[:, 0] = self.world_medium
            return stack
        balance = np.zeros((n, len(self.sigma_s)), np.int32)
        rows = np.arange(n, dtype=np.int64)
        o = np.ascontiguousarray(points, np.float64)
        d_all = np.ascontiguousarray(np.broadcast_to(PROBE_DIRECTION, (n, 3)))
        for _ in range(256):
            hits = self.accel.intersect(o, d_all[:len(rows)])
            h = hits.hit
            rows, prim = rows[h], hits.prim[h]
            if len(rows) == 0:
                break
            m = self.tri_medium(prim)
            normal = self.accel.normal_of(prim)
            sel = np.nonzero(m >= 0)[0]
            if len(sel):
                leaving = normal[sel] @ PROBE_DIRECTION > 0.0
                np.add.at(balance, (rows[sel], m[sel]), np.where(leaving, 1, -1).astype(np.int32))
            p = self.accel.surface(prim, hits.u[h], hits.v[h])[0]
            o = self.accel.spawn(p, normal, d_all[:len(rows)])
        MK.stacks_from_balance(balance, self.world_medium, stack)
        return stack

    def unreachable(self, scene) -> list[str]:
        """One message per medium no light path can reach: every material bounding it is
        opaque (no transmission, diffuse transmission or null surface; metallic 1 counts as
        opaque), and neither the camera nor a lamp is inside it.  Such a medium changes
        nothing in the image, as in Cycles."""
        mats = scene.materials
        used = scene.geometry.used_materials()
        inside = set(int(m) for m in self.camera_stack if m >= 0)
        for position in np.asarray(scene.lights.position, np.float64)[np.asarray(scene.lights.kind) != LIGHT_SUN]:
            inside.update(int(m) for m in self.stack_at(position) if m >= 0)
        bounding: dict = {}
        for m in used:
            medium = int(mats.medium[m])
            if medium < 0 or medium in inside:
                continue
            dielectric = 1.0 - float(mats.metallic[m])
            transmits = (bool(mats.null_surface[m]) or dielectric * float(mats.transmission[m]) > 0.0
                         or dielectric * (1.0 - float(mats.transmission[m])) * float(mats.translucent[m]) > 0.0)
            bounding.setdefault(medium, []).append((mats.names[m], transmits))
        out = []
        for medium, boundaries in sorted(bounding.items()):
            if not any(transmits for _, transmits in boundaries):
                names = ", ".join(f"'{name}'" for name, _ in boundaries)
                out.append(f"the volume of material {names} (medium '{scene.media.names[medium]}') is unreachable: its "
                           "surface lets no light in (opaque, no transmission) and neither the camera nor a lamp is "
                           "inside it; it changes nothing in the image")
        return out

    def camera_stacks(self, n: int) -> np.ndarray:
        return np.ascontiguousarray(np.broadcast_to(self.camera_stack, (n, MK.STACK_DEPTH)))

    def cross(self, stack: np.ndarray, rows: np.ndarray, tri: np.ndarray, direction: np.ndarray) -> None:
        """Rows ``rows`` of ``stack`` pass through triangles ``tri`` along ``direction``
        (one row each): enter or leave the triangles' media."""
        if len(rows) == 0:
            return
        entering = np.einsum("ij,ij->i", direction, self.accel.normal_of(tri)) < 0.0
        MK.enter_exit(np.asarray(rows, np.int64), stack, self.tri_medium(tri), entering)

    def cross_bounces(self, stack, rows, mat, ng, wo, wi) -> None:
        """After a surface scattering: rows whose new direction wi is on the other side of the
        geometric normal ng than wo passed through the surface and its material's medium."""
        through = (np.einsum("ij,ij->i", wo, ng) > 0.0) != (np.einsum("ij,ij->i", wi, ng) > 0.0)
        through &= self.material_medium[mat] >= 0
        if np.any(through):
            t = np.nonzero(through)[0]
            entering = np.einsum("ij,ij->i", wi[t], ng[t]) < 0.0
            MK.enter_exit(np.asarray(rows[t], np.int64), stack, self.material_medium[mat[t]], entering)

    # -- propagation ----------------------------------------------------------------------------
    def propagate(self, o, d, tmax, hits, stack, beta, path, radiance, rng) -> Propagation:
        """Follow rays (o, d) whose first surface is ``hits`` through the media of their
        ``stack`` (updated in place at null surfaces): sample where each scatters, cross null
        surfaces, add volume emission into ``radiance[path]`` at throughput ``beta``."""
        n = len(o)
        tmax = np.broadcast_to(np.asarray(tmax, np.float64), (n,))
        prim, u, v = hits.prim.copy(), hits.u.copy(), hits.v.copy()
        t_end = np.minimum(hits.t, tmax).astype(np.float64)
        t_start = np.zeros(n)
        cum = np.ones((n, 3))
        seg_count = np.zeros(n, np.int64)
        seg_start = np.zeros((n, SEGMENTS_KEPT))
        seg_sigma_t = np.zeros((n, SEGMENTS_KEPT, 3))
        seg_sigma_s = np.zeros((n, SEGMENTS_KEPT, 3))
        seg_cum = np.zeros((n, SEGMENTS_KEPT, 3))
        t_scatter = np.full(n, np.inf)
        scatter_weight = np.zeros((n, 3))
        scatter_g = np.zeros(n)
        stopped = np.zeros(n, bool)
        o = np.ascontiguousarray(o, np.float64)
        d = np.ascontiguousarray(d, np.float64)
        # Equiangular sampling: the emitter each ray's light sample there will take (chosen by
        # the light set's cdf with u_choice, as LightSet.sample chooses) and its centre.
        u_choice = rng.random(n)
        if self.equiangular:
            emitter = np.minimum(np.searchsorted(self.lights.cdf, u_choice, side="right"), len(self.lights.cdf) - 1)
            eq_draw, centre = self.eq_has_centre[emitter], self.eq_centre[emitter]
        else:
            eq_draw, centre = np.zeros(n, np.bool_), np.zeros((n, 3))
        eq_pending = np.ones(n, np.bool_)
        eq_segment = np.zeros((n, 2))
        t_eq = np.full(n, np.inf)
        eq_weight = np.zeros((n, 3))
        eq_g = np.zeros(n)
        eq_stack = stack.copy()
        scatter_first = np.zeros(n, np.bool_)
        scatter_density = np.zeros(n)
        active = np.arange(n, dtype=np.int64)
        for crossing in range(MAX_CROSSINGS + 1):
            pending = eq_pending[active]
            MK.sample_segments(active, stack, *self._table(), t_start, t_end, rng.random((n, 3)), beta, cum, path,
                               radiance, seg_count, seg_start, seg_sigma_t, seg_sigma_s, seg_cum, t_scatter,
                               scatter_weight, scatter_g, o, d, centre, eq_draw, eq_pending, eq_segment, t_eq, eq_weight, eq_g,
                               scatter_first, scatter_density)
            drawn = active[pending & ~eq_pending[active]]
            if len(drawn) and crossing > 0:
                eq_stack[drawn] = stack[drawn]      # the stack of the segment it was drawn in
            if not self.any_null:
                break
            reached = active[~np.isfinite(t_scatter[active]) & (prim[active] >= 0)]
            crossing_rows = reached[self.tri_null(prim[reached])]
            if len(crossing_rows) == 0:
                break
            if crossing == MAX_CROSSINGS:
                stopped[crossing_rows] = True
                cum[crossing_rows] = 0.0
                break
            tri = prim[crossing_rows]
            self.cross(stack, crossing_rows, tri, d[crossing_rows])
            p = self.accel.surface(tri, u[crossing_rows], v[crossing_rows])[0]
            origin = self.accel.spawn(p, self.accel.normal_of(tri), d[crossing_rows])
            t_start[crossing_rows] = t_end[crossing_rows]
            nxt = self.accel.intersect(origin, d[crossing_rows], tmax[crossing_rows] - t_start[crossing_rows])
            prim[crossing_rows], u[crossing_rows], v[crossing_rows] = nxt.prim, nxt.u, nxt.v
            t_end[crossing_rows] = np.minimum(t_start[crossing_rows] + nxt.t, tmax[crossing_rows])
            active = crossing_rows
        scattered = np.isfinite(t_scatter)
        stopped |= scattered
        prim[stopped] = -1
        t_final = np.where(scattered, t_scatter, t_end)
        beta_next = beta * np.where(scattered[:, None], scatter_weight, cum)
        beta0 = beta

        def lamp_beta(rows, t):
            out = np.empty((len(rows), 3))
            MK.lamp_attenuation(np.asarray(rows, np.int64), np.asarray(t, np.float64), seg_count, seg_start,
                                seg_sigma_t, seg_sigma_s, seg_cum, out)
            return beta0[rows] * out

        centres, has_centre = self.eq_centre, self.eq_has_centre

        def light_weight(rows, emitter):
            out = np.empty(len(rows))
            MK.scattering_light_weights(np.asarray(rows, np.int64), o, d, t_scatter, eq_segment, scatter_first,
                                        scatter_density, centres, has_centre, np.asarray(emitter, np.int64), out)
            return out

        return Propagation(Hits(prim, t_final, u, v), beta_next, scattered, stopped, scatter_g, lamp_beta,
                           light_weight, t_eq, beta * eq_weight, eq_g, eq_stack, u_choice)

    def transmittance(self, origin, d, dist, stack) -> np.ndarray:
        """(N,3) transmittance of shadow segments from ``origin`` (already off its surface)
        along d over dist (inf: to the sky) for paths with medium stacks ``stack`` (one row
        each, copied): through media and null surfaces, 0 where any other surface blocks."""
        n = len(origin)
        tr = np.ones((n, 3))
        stack = stack.copy()
        rows = np.arange(n, dtype=np.int64)
        remaining = np.asarray(dist, np.float64).copy()
        o = np.asarray(origin, np.float64)
        for crossing in range(MAX_CROSSINGS + 1):
            hits = self.accel.intersect(o, d[rows], remaining[rows])
            blocked = hits.hit & (hits.t < remaining[rows])
            null = np.zeros(len(rows), bool)
            null[blocked] = self.tri_null(hits.prim[blocked])
            tr[rows[blocked & ~null]] = 0.0
            free = ~blocked
            length = np.where(free, remaining[rows], hits.t)
            go = free | null
            MK.attenuate(rows[go], stack, *self._table(), length[go], tr)
            c = np.nonzero(null)[0]
            if len(c) == 0 or crossing == MAX_CROSSINGS:
                tr[rows[c]] = 0.0
                break
            r = rows[c]
            tri = hits.prim[c]
            self.cross(stack, r, tri, d[r])
            p = self.accel.surface(tri, hits.u[c], hits.v[c])[0]
            o = self.accel.spawn(p, self.accel.normal_of(tri), d[r])
            remaining[r] = remaining[r] - hits.t[c]
            rows = r
        return tr

    def light_sample_transmittance(self, lights, p, ng, sample_point, use, ls, stack) -> np.ndarray:
        """(len(use),3) transmittance of the light samples ls (j = use[i], leaving point
        p[sample_point[j]] of normal ng, zero in a medium) for paths with stacks ``stack``
        (rows as p).  Shadow segments to emissive triangles stop short of them by both ends'
        ray offsets."""
        j = np.asarray(use, np.int64)
        a = np.asarray(sample_point, np.int64)[j]
        wi = ls.wi[j]
        origin = self.accel.spawn(p[a], ng[a], wi)
        dist = np.array(ls.dist[j], np.float64)
        to_surface, _ = lights.surface_normals(ls.emitter[j])
        if np.any(to_surface):
            s = np.nonzero(to_surface)[0]
            end = p[a[s]] + wi[s] * dist[s, None]
            dist[s] -= self.accel.offset_scale(end) + self.accel.offset_scale(p[a[s]])
        return self.transmittance(origin, wi, dist, stack[a])


# Rounds of rejection sampling per emission batch (VolumeEmitters.sample): a medium filling
# 1/8 of its bounding box leaves a photon unplaced after 64 rounds with probability
# (7/8)^64 = 2e-4; such a photon is dropped (flux 0).
REJECTION_ROUNDS = 64


class VolumeEmitters:
    """Emitting media inside closed meshes as photon emitters (issue 19; the world's medium is
    not one: infinite glowing fog has no finite volume to start photons in).  Cycles' volume
    emission is radiance added per unit length, L_e (the path tracer's closed-form segment
    integral, core.media_kernels), isotropic, so a medium of volume V emits the power
    Phi = 4 pi L_e V (before absorption, which the photon's own flight applies).  A photon
    starts at a point uniform in the medium's volume (rejection sampling in the bounding box
    of the meshes bounding it, inside where the point's medium stack holds the medium:
    MediumTracer.stacks_at), in a uniform direction on the sphere, with flux
    4 pi L_e V / (p_e N).  Light sampling has no such emitters: the camera side meets their
    light as emission along its rays (core.media.MediumTracer.propagate) and through photons."""

    def __init__(self, media: MediumTracer, scene):
        geo = scene.geometry
        self.tracer = media
        emitting = self.emitting_media(media)
        medium_of_row = media.tri_medium(np.arange(geo.count)) if emitting else np.zeros(0, np.int32)
        lo, hi, volume, medium = [], [], [], []
        for m in emitting:
            corners = geo.world_corners(np.nonzero(medium_of_row == m)[0]).astype(np.float64)
            # The divergence theorem over the closed boundary: V = |sum v0 . (v1 x v2)| / 6.
            v = abs(float(np.einsum("ij,ij->", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])))) / 6.0
            if v > 0.0:
                lo.append(corners.reshape(-1, 3).min(axis=0))
                hi.append(corners.reshape(-1, 3).max(axis=0))
                volume.append(v)
                medium.append(m)
        self.medium = np.asarray(medium, np.int64)
        self.lo = np.asarray(lo, np.float64).reshape(-1, 3)
        self.size = np.asarray(hi, np.float64).reshape(-1, 3) - self.lo
        self.volume = np.asarray(volume, np.float64)
        self.emission = media.emission[self.medium].reshape(-1, 3)
        # Light selection weighs by luminance, as core.lights does for the other emitters.
        self.power = 4.0 * np.pi * luminance(self.emission) * self.volume if len(medium) else np.zeros(0)
        self.total_power = float(self.power.sum())
        self.cdf = np.cumsum(self.power / self.total_power) if self.total_power > 0.0 else np.zeros(0)
        if len(self.cdf):
            self.cdf[-1] = 1.0

    @staticmethod
    def emitting_media(media: MediumTracer) -> list:
        """The media inside meshes that emit light."""
        return [int(m) for m in np.unique(media.media_used) if m >= 0 and np.any(media.emission[m] > 0.0)]

    @classmethod
    def of(cls, media, scene):
        """The scene's volume emitters, or None where no medium inside a mesh emits."""
        if media is None or not cls.emitting_media(media):
            return None
        emitters = cls(media, scene)
        return emitters if emitters.total_power > 0.0 else None

    @property
    def count(self) -> int:
        return len(self.medium)

    def sample(self, n: int, rng, share: float, n_total: int):
        """n photons from the emitting media, chosen by power: origins, unit directions and
        flux 4 pi L_e V / (share p_e n_total) (share: the probability that emission picked the
        media rather than the light set)."""
        emitter = np.minimum(np.searchsorted(self.cdf, rng.random(n), side="right"), self.count - 1).astype(np.int64)
        origin = np.zeros((n, 3))
        placed = np.zeros(n, np.bool_)
        pending = np.arange(n, dtype=np.int64)
        for _ in range(REJECTION_ROUNDS):
            if len(pending) == 0:
                break
            e = emitter[pending]
            candidates = self.lo[e] + rng.random((len(pending), 3)) * self.size[e]
            MK.accept_inside(pending, emitter, self.medium, candidates, self.tracer.stacks_at(candidates), origin,
                             placed)
            pending = pending[~placed[pending]]
        direction = uniform_sphere(rng.random((n, 2)))
        prob = self.power[emitter] / self.total_power
        flux = (4.0 * np.pi * self.volume[emitter] / (share * prob * n_total))[:, None] * self.emission[emitter]
        flux[~placed] = 0.0
        return origin, direction, flux
