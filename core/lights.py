"""Every emitter behind one interface: Blender lamps, emissive triangles and the world.

Emitters are picked with probability proportional to their power Phi (the same weights
photon emission uses), then sampled from the receiving point x:

  point / spot, radius 0   delta: L_eff = I / d^2 (spot masked by its smoothstep cone)
  point / spot, radius r   Soft Falloff off: sphere light, radiance I / (pi r^2), uniform in
                           the visible cone
  point / spot, radius r   Soft Falloff on (Blender's default): Cycles' disk of radius r
                           through the centre, facing the receiving point, radiance I / (pi r^2),
                           uniform on the disk (see "Soft Falloff" below)
  sun, angle 0             delta direction, L_eff = E
  sun, angle a             uniform in the cone of half angle a/2, radiance E / (pi sin^2(a/2))
  area                     uniform on the rectangle / ellipse, one-sided, radiance L
  emissive triangle        uniform on the triangle, two-sided (as Blender's Emission shader)
  world                    uniform on the sphere of directions, radiance L_world

Powers: point 4 pi I; spot 2 pi (1 - cos half-angle) I; area pi A L; triangle 2 pi A L;
sun E pi R^2 and world 4 pi^2 R^2 L over the scene's bounding sphere of radius R.

Soft Falloff (Cycles' point.h / spot.h with ``is_sphere`` false, which intern/cycles/
blender/light.cpp sets from ``!use_soft_falloff``).  From a point x at distance d from the
centre c the lamp is the disk of radius r through c perpendicular to x - c, of radiance
L = I / (pi r^2) (Cycles' eval_fac, the sphere's): a cone of half-angle atan(r / d), where
the sphere's is asin(r / d), so a surface facing the lamp receives I / (d^2 + r^2) instead
of I / d^2.  Light sampling picks the disk uniformly, pdf_w = t^2 / (pi r^2 cos) with
cos = d / t; a ray from o hits the disk facing o.  Such a disk depends on the receiver, so
the lamp is no surface: along a line at distance b < r from c, travelling along w, the
point at s past the closest point q sees the lamp iff s >= s0 = b^2 / sqrt(r^2 - b^2)
(tan of the angle to the centre, b / s, within r / d), through the segment from its own
disk point q - w b^2 / s.  Emission (core.photons) draws w as a delta lamp does and q
uniformly on the disk of radius r through c perpendicular to w (lines of density
1 / (pi r^2) per projected area, so the flux is the delta lamp's), and keeps the photon
only if its first hit from q lies past s0 and nothing lies between q and that hit's disk
point (``soft_falloff_lines_visible``): then every receiver sees what light sampling
there sees.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import light_kernels as LK
from .sampling import dot, luminance, normalize
from .textures import Texture
from .scene import AREA_ELLIPSE, LIGHT_AREA, LIGHT_POINT, LIGHT_SPOT, LIGHT_SUN, Scene

# Emitter kinds in the combined table.
KIND_LAMP, KIND_TRIANGLE, KIND_WORLD = LK.KIND_LAMP, LK.KIND_TRIANGLE, LK.KIND_WORLD


@dataclass
class LightSample:
    wi: np.ndarray        # (N,3) unit direction from x towards the light
    dist: np.ndarray      # (N,) distance to the sampled point (inf for sun and world)
    radiance: np.ndarray  # (N,3) emitted radiance (for delta lights: I/d^2 or E)
    pdf: np.ndarray       # (N,) solid-angle pdf incl. selection (delta: selection prob.)
    delta: np.ndarray     # (N,) bool
    emitter: np.ndarray   # (N,) index into the combined table


def lamp_table(lights, **derived) -> np.ndarray:
    """One row of core.light_kernels' columns per lamp of ``lights`` (core.scene.Lights);
    ``derived`` adds LightSet's per-lamp quantities (radiance, sphere / disk / delta flags,
    sun cone, area and normal) by column name."""
    table = np.zeros((lights.count, LK.WIDTH))
    for name, value in dict(KIND=lights.kind, POSITION=lights.position, DIRECTION=lights.direction,
                            RADIUS=lights.radius, SPOT_HALF_ANGLE=lights.spot_half_angle,
                            SPOT_BLEND=lights.spot_blend, INTENSITY=lights.intensity, SHAPE=lights.shape,
                            AXIS_U=lights.axis_u, AXIS_V=lights.axis_v, **derived).items():
        col, width = LK.COLUMNS[name]
        table[:, col:col + width] = np.reshape(np.asarray(value, np.float64), (lights.count, width))
    return table


def spot_mask(lights, lamp: np.ndarray, to_x: np.ndarray) -> np.ndarray:
    """Blender's spot cone with smoothstep blend, for unit directions light -> x (1 for
    lamps other than spots)."""
    out = np.empty(len(lamp))
    LK.spot_masks(lamp_table(lights), np.asarray(lamp, np.int64), np.ascontiguousarray(to_x, np.float64), out)
    return out


def warm_up() -> None:
    """Compile (or load) the light-sampling kernels on a one-point call of each kind of
    emitter row: a lamp, a triangle, the uniform world."""
    one = np.zeros((1, 3))
    out = (np.zeros(1, bool), np.zeros((1, 3)), np.zeros(1), np.zeros((1, 3)), np.zeros(1), np.zeros(1, bool),
           np.zeros(1, np.int64))
    lamps = np.zeros((1, LK.WIDTH))
    LK.sample_lights(one, np.full((1, 3), 0.5), np.ones(1), np.ones(1), np.full(1, KIND_WORLD, np.int64),
                     np.zeros(1, np.int64), lamps, np.zeros((1, 3, 3), np.float32), one, np.ones(1), one, np.zeros(3), False,
                     *out)
    LK.spot_masks(lamps, np.zeros(1, np.int64), one, np.zeros(1))
    LK.disk_pdfs(lamps, np.zeros(1, np.int64), one, one, np.zeros(1))
    LK.intersect_lamps(lamps, np.ones(1), one, one, np.ones(1), np.zeros(1, np.int64), np.ones(1), np.zeros((1, 3)),
                       np.zeros(1))
    env = EnvironmentMap(Texture(np.ones((2, 2, 3), np.float32)))
    d, _ = env.sample(np.full((1, 2), 0.5))
    env.eval(d)
    env.pdf(d)


def world_selection_power(radiance_integral: float, scene_radius: float, box_area: float) -> float:
    """The world's share of the emitters' power, as light selection (and photon emission)
    weighs it: the flux the world sends into the scene sphere, pi R^2 int L dw (SmallVCM's
    and pbrt's: pi L-bar times the sphere's area, L-bar = int L dw / 4 pi the mean
    radiance), but no more than what crosses the geometry's bounding box, whose surface all
    of the world's light that reaches a triangle passes: pi L-bar times the box's area.  The
    sphere holds the camera and the lamps too, so an open scene's is much larger than its
    geometry: the world took 41-43 % of the light samples in conformance scenes lit by
    lamps under a dim world, and a sample that reaches no surface is wasted.  Any positive
    value leaves the estimators unbiased (each sample is divided by its selection
    probability).  The box, not the triangles' area: an instanced scene and its flattened
    copy must weigh the world alike, to the bit."""
    sphere = np.pi * scene_radius ** 2 * radiance_integral
    if box_area > 0.0:
        return float(min(sphere, 0.25 * box_area * radiance_integral))
    return float(sphere)


class LightSet:
    def __init__(self, scene: Scene, accel, sphere: tuple | None = None, geometry_bounds=False):
        """``sphere``: the scene's bounding sphere (centre, radius), ``geometry_bounds`` the
        geometry's extremes (Geometry.corner_bounds), if already known: both reduce every
        corner of the geometry."""
        self.scene = scene
        self.accel = accel
        self.lights = scene.lights
        centre, radius = sphere if sphere is not None else scene.bounding_sphere()
        self.scene_centre, self.scene_radius = centre, radius
        lt = scene.lights
        L = lt.count
        au_len = np.linalg.norm(lt.axis_u, axis=1)
        av_len = np.linalg.norm(lt.axis_v, axis=1)
        self.area_normal = normalize(lt.direction) if L else np.zeros((0, 3))
        self.area = np.where(lt.shape == AREA_ELLIPSE, np.pi * au_len * av_len, 4.0 * au_len * av_len)
        half = lt.sun_angle * 0.5
        self.sun_cos = np.cos(half)
        lum = luminance(lt.intensity) if L else np.zeros(0)
        cos_spot = np.cos(np.minimum(lt.spot_half_angle, np.pi))
        power = np.select(
            [lt.kind == LIGHT_POINT, lt.kind == LIGHT_SPOT, lt.kind == LIGHT_SUN, lt.kind == LIGHT_AREA],
            [4.0 * np.pi * lum, 2.0 * np.pi * (1.0 - cos_spot) * lum, np.pi * radius ** 2 * lum, np.pi * self.area * lum],
            0.0) if L else np.zeros(0)
        # Sphere, Soft Falloff disk and area lamps: radiance of their surface.
        sized = ((lt.kind == LIGHT_POINT) | (lt.kind == LIGHT_SPOT)) & (lt.radius > 0.0)
        soft = lt.soft_falloff_flags()
        sphere = sized & ~soft
        self.lamp_radiance = np.where(
            sized[:, None], lt.intensity / np.where(sized, np.pi * lt.radius ** 2, 1.0)[:, None],
            np.where((lt.kind == LIGHT_SUN)[:, None] & (half > 0)[:, None],
                     lt.intensity / np.where(half > 0, np.pi * np.sin(half) ** 2, 1.0)[:, None], lt.intensity))
        self.lamp_is_sphere = sphere
        self.lamp_is_disk = sized & soft
        self.lamp_delta = ((lt.kind == LIGHT_POINT) | (lt.kind == LIGHT_SPOT)) & ~sized | ((lt.kind == LIGHT_SUN) & (half <= 0))
        self.lamp_area_ok = (lt.kind != LIGHT_AREA) | (self.area > 0.0)
        # Ray visibility toggles as core.bsdf HIDE_* bits per lamp; ``hides_any`` keeps the
        # common case (every lamp seen by every ray type) free of the per-category work.
        self.lamp_hidden = lt.hidden_categories()
        self.hides_any = bool(np.any(self.lamp_hidden))
        # The lamps of the sun disks escaped() returns, in its order.
        self.sun_disk_lamps = np.nonzero((lt.kind == LIGHT_SUN) & ~self.lamp_delta)[0] if L else np.zeros(0, np.int64)

        mats = scene.materials
        geo = scene.geometry
        # Emission is per material: looked up through each row's material (emission_of), with
        # no per-row copy (9.8 M rows held 224 MiB of it, and as much of selection probability).
        self.material_emission = np.asarray(mats.emission, np.float64).reshape(-1, 3)
        self.geometry = geo
        # Emissive triangles are flat rows: core.scene.Scene flattens the instances of
        # emissive meshes (the sampling and photon-emission kernels read flat rows' corners).
        if geo.flat_count and len(self.material_emission):
            material_luminance = luminance(self.material_emission)
            candidates = np.nonzero((material_luminance > 0.0)[geo.material])[0]
            tri_power = 2.0 * np.pi * accel.area_of(candidates) * material_luminance[geo.material[candidates]]
            self.tri_ids = candidates[tri_power > 0.0]
            tri_power = tri_power[tri_power > 0.0]
        else:
            self.tri_ids, tri_power = np.zeros(0, np.int64), np.zeros(0)
        world = np.asarray(scene.world_radiance, np.float64)
        self.world = world
        # An HDR environment (lat-long): importance-sampled by its luminance.
        tex = getattr(scene, "world_texture", None)
        self.env = EnvironmentMap(tex) if tex is not None else None
        radiance_integral = (self.env.luminance_integral if self.env is not None
                             else 4.0 * np.pi * float(luminance(world[None])[0]))     # int L dw
        extremes = geo.corner_bounds() if geometry_bounds is False else geometry_bounds
        box = np.maximum(extremes[1] - extremes[0], 0.0) if extremes is not None else np.zeros(3)
        world_power = world_selection_power(radiance_integral, radius,
                                            2.0 * float(box[0] * box[1] + box[1] * box[2] + box[2] * box[0]))

        powers = np.concatenate([np.where(self.lamp_area_ok, power, 0.0), tri_power, [world_power]])
        powers = np.where(np.isfinite(powers) & (powers > 0.0), powers, 0.0)
        self.kind = np.concatenate([np.full(L, KIND_LAMP), np.full(len(self.tri_ids), KIND_TRIANGLE), [KIND_WORLD]])
        self.index = np.concatenate([np.arange(L), self.tri_ids, [0]])
        self.power = powers
        self.total_power = float(powers.sum())
        self.prob = powers / self.total_power if self.total_power > 0 else powers
        self.cdf = np.cumsum(self.prob)
        if self.total_power > 0:
            self.cdf[-1] = 1.0
        # The emitted radiance of each emitter row, for the sampling kernel (lamps and the
        # world sample theirs from their own tables).
        self.emitter_emission = np.zeros((len(self.kind), 3))
        self.emitter_emission[L:L + len(self.tri_ids)] = self.emission_of(self.tri_ids)
        # ... and a triangle emitter's normal and area.
        self.emitter_normal, self.emitter_area = np.zeros((len(self.kind), 3)), np.zeros(len(self.kind))
        self.emitter_normal[L:L + len(self.tri_ids)], self.emitter_area[L:L + len(self.tri_ids)] = \
            accel.frames_of(self.tri_ids)
        self.lamp_prob = self.prob[:L]
        self.world_prob = float(self.prob[-1]) if len(self.prob) else 0.0
        self.has_world = world_power > 0.0
        self.lamp_rows = lamp_table(lt, RADIANCE=self.lamp_radiance, SPHERE=self.lamp_is_sphere,
                                    DISK=self.lamp_is_disk, DELTA=self.lamp_delta, SUN_COS=self.sun_cos,
                                    AREA=self.area, AREA_NORMAL=self.area_normal)

    @property
    def empty(self) -> bool:
        return self.total_power <= 0.0

    def emitter_hidden(self, emitter: np.ndarray) -> np.ndarray:
        """HIDE_* bits of the emitters ``emitter`` (LightSample.emitter): a lamp's toggles,
        0 for emissive triangles and the world."""
        lamp = self.kind[emitter] == KIND_LAMP
        return np.where(lamp, self.lamp_hidden[np.where(lamp, self.index[emitter], 0)] if len(self.lamp_hidden)
                        else 0, 0)

    def surface_normals(self, emitter: np.ndarray):
        """Which emitters (LightSample.emitter) are surfaces of the scene (emissive
        triangles), and their geometric normals ((N,3), zero for the others): a shadow ray
        to such a sample ends on that surface (RenderContext.light_samples_visible)."""
        on_surface = self.kind[emitter] == KIND_TRIANGLE
        normals = np.zeros((len(emitter), 3))
        if np.any(on_surface):
            normals[on_surface] = self.emitter_normal[emitter[on_surface]]
        return on_surface, normals

    # -- next-event estimation -------------------------------------------------------------------
    def sample(self, x: np.ndarray, u: np.ndarray) -> LightSample:
        """One emitter sample per point x, using u (N,3) uniform numbers
        (core.light_kernels.sample_lights; an environment map is sampled from its table)."""
        n = len(x)
        wi = np.zeros((n, 3))
        wi[:, 2] = 1.0
        dist = np.full(n, np.inf)
        rad = np.zeros((n, 3))
        pdf = np.zeros(n)
        delta = np.zeros(n, bool)
        emitter = np.zeros(n, np.int64)
        if self.empty or n == 0:
            return LightSample(wi, dist, rad, pdf, delta, emitter)
        env_rows = np.zeros(n, bool)
        LK.sample_lights(np.ascontiguousarray(x, np.float64), np.ascontiguousarray(u, np.float64), self.cdf,
                         self.prob, self.kind, self.index, self.lamp_rows, self.accel.vertices, self.emitter_normal,
                         self.emitter_area, self.emitter_emission, self.world, self.env is not None, env_rows, wi, dist,
                         rad, pdf, delta, emitter)
        if self.env is not None and np.any(env_rows):
            r = np.nonzero(env_rows)[0]
            wi[r], pdf_env = self.env.sample(u[r, 1:])
            rad[r] = self.env.eval(wi[r])
            pdf[r] = pdf_env * self.prob[emitter[r]]
        return LightSample(wi, dist, rad, pdf, delta, emitter)

    # -- emitters found by BSDF-sampled rays --------------------------------------------------------
    def triangle_pdf(self, tri: np.ndarray, x_prev: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Solid-angle pdf (incl. selection) with which NEE from x_prev samples point p on tri."""
        d = p - x_prev
        d2 = dot(d, d)
        w = d / np.sqrt(np.maximum(d2, 1e-300))[:, None]
        normal, area = self.accel.frames_of(tri)
        cos_l = np.abs(dot(w, normal))
        return self.triangle_prob(tri) * d2 / np.maximum(area * cos_l, 1e-300)

    def emission_of(self, rows: np.ndarray) -> np.ndarray:
        """Emitted radiance (N,3) of Geometry rows (their material's)."""
        if len(self.material_emission) == 0:
            return np.zeros((len(rows), 3))
        return self.material_emission[self.geometry.material_of(rows)]

    def triangle_prob(self, tri: np.ndarray) -> np.ndarray:
        """Selection probability of Geometry rows as emitters (0 for rows that are not)."""
        tri = np.asarray(tri, np.int64)
        at = np.minimum(np.searchsorted(self.tri_ids, tri), max(len(self.tri_ids) - 1, 0))
        found = (self.tri_ids[at] == tri) if len(self.tri_ids) else np.zeros(len(tri), bool)
        return np.where(found, self.prob[self.lights.count + at] if len(self.tri_ids) else 0.0, 0.0)

    def world_pdf(self, d: np.ndarray) -> np.ndarray:
        """Solid-angle pdf (without the selection probability) with which world sampling
        picks direction d: 1/(4 pi), or the environment map's importance pdf."""
        if self.env is None:
            return np.full(len(d), 1.0 / (4.0 * np.pi))
        return self.env.pdf(d)

    def disk_pdf(self, lamp: np.ndarray, x: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Solid-angle pdf (without selection) with which light sampling from x picks the
        unit direction w on the Soft Falloff disk of ``lamp``: t^2 / (pi r^2 cos) with
        cos = d / t the cosine at the disk, t the distance to it along w, d to the centre,
        i.e. d^2 / (pi r^2 cos^3); 0 edge-on or away from the lamp."""
        out = np.empty(len(lamp))
        LK.disk_pdfs(self.lamp_rows, np.asarray(lamp, np.int64), np.ascontiguousarray(x, np.float64),
                     np.ascontiguousarray(w, np.float64), out)
        return out

    def soft_falloff_lines_visible(self, q: np.ndarray, w: np.ndarray, b2: np.ndarray, r2: np.ndarray) -> np.ndarray:
        """For emission lines of Soft Falloff disks (see the module docstring): True where the
        first surface along w from q, the line's closest point to the lamp's centre (b^2 the
        squared distance between them, r^2 the lamp's squared radius), lies at s >= s0 =
        b^2 / sqrt(r^2 - b^2), so that it sees the lamp along this line, and nothing lies
        between q and that surface's disk point q - w b^2 / s, which light sampling there
        would find.  Lines that hit nothing are kept (they light nothing)."""
        gap = r2 - b2
        s0 = np.where(gap > 0, b2 / np.sqrt(np.where(gap > 0, gap, 1.0)), np.inf)
        s = self.accel.intersect(q, w).t
        ok = s >= s0
        hit = ok & np.isfinite(s) & (s > 0)
        back = np.where(hit, b2 / np.where(hit, s, 1.0), 0.0)
        rows = np.nonzero(back > 0)[0]
        if len(rows):
            ok[rows] &= ~self.accel.occluded(q[rows], -w[rows], back[rows])
        return ok

    def intersect_lamps(self, o: np.ndarray, d: np.ndarray, tmax: np.ndarray):
        """Nearest sphere, Soft Falloff disk or area lamp along each ray closer than tmax
        (core.light_kernels.intersect_lamps).  Returns (lamp index or -1, distance, radiance,
        pdf of NEE sampling that direction incl. selection)."""
        n = len(o)
        best = np.full(n, -1, np.int64)
        best_t = np.broadcast_to(np.asarray(tmax, np.float64), (n,)).copy()
        rad = np.zeros((n, 3))
        pdf = np.zeros(n)
        if self.lights.count and n:
            LK.intersect_lamps(self.lamp_rows, self.lamp_prob, np.ascontiguousarray(o, np.float64),
                               np.ascontiguousarray(d, np.float64), best_t.copy(), best, best_t, rad, pdf)
        return best, best_t, rad, pdf

    def escaped(self, d: np.ndarray):
        """Radiance and NEE pdf for rays leaving the scene: world plus suns with an angle."""
        n = len(d)
        rad = np.tile(self.world, (n, 1)) if self.env is None else self.env.eval(d)
        pdf = self.world_prob * self.world_pdf(d) if self.has_world else np.zeros(n)
        # Each term contributes with its own MIS weight, so suns are returned separately.
        suns = []
        lt = self.lights
        for li in self.sun_disk_lamps:
            inside = dot(d, np.tile(-normalize(lt.direction[li][None])[0], (n, 1))) >= self.sun_cos[li]
            p = self.lamp_prob[li] / (2.0 * np.pi * max(1.0 - self.sun_cos[li], 1e-12))
            suns.append((inside, self.lamp_radiance[li], p))
        return rad, pdf, suns


class EnvironmentMap:
    """World radiance from an equirectangular (lat-long) image, Cycles' mapping:
    u = 0.5 - atan2(y, x) / (2 pi), v = 1 - acos(z) / pi (v = 1 at the zenith), looked up
    bilinearly (``core.textures.Texture``, rows bottom-up).  Sampling: a 2-D piecewise-
    constant distribution over the texels, weight luminance * sin(theta) (plus a small floor
    so that texels the bilinear lookup can light never have pdf 0); uniform in (u, v) within
    a texel, so pdf_w = p_texel W H / (2 pi^2 sin(theta))."""

    def __init__(self, texture):
        self.tex = texture
        P = texture.pixels.astype(np.float64)
        H, W = P.shape[:2]
        self.H, self.W = H, W
        theta = np.pi * (1.0 - (np.arange(H) + 0.5) / H)
        sin_t = np.sin(theta)
        lum = np.maximum(luminance(P.reshape(-1, 3)).reshape(H, W), 0.0)
        # int L dw over the sphere, texel by texel (d_omega = sin(theta) dtheta dphi).
        d_omega = sin_t[:, None] * (np.pi / H) * (2.0 * np.pi / W)
        self.luminance_integral = float(np.sum(lum * d_omega))
        self.mean_radiance = np.sum(P * d_omega[..., None], axis=(0, 1)) / (4.0 * np.pi)
        w = (lum + 1e-3 * max(float(lum.mean()), 1e-30)) * sin_t[:, None]
        total = float(w.sum())
        self.texel_p = w / total
        row = w.sum(axis=1)
        self.row_p = row / total
        self.row_cdf = np.cumsum(self.row_p)
        self.row_cdf[-1] = 1.0
        self.col_cdf = np.cumsum(w, axis=1) / row[:, None]
        self.col_cdf[:, -1] = 1.0

    def eval(self, d: np.ndarray) -> np.ndarray:
        """Radiance (N,3) the world sends back along directions d (N,3) leaving the scene."""
        tex = self.tex
        out = np.empty((len(d), 3))
        LK.environment_radiance(tex.texels, tex.wrap_code, tex.interpolation == "Closest",
                                np.ascontiguousarray(d, np.float64), out)
        return out

    def pdf(self, d: np.ndarray) -> np.ndarray:
        """Solid-angle pdf with which :meth:`sample` picks the directions d (N,3)."""
        out = np.empty(len(d))
        LK.environment_pdf(self.texel_p, np.ascontiguousarray(d, np.float64), out)
        return out

    def sample(self, u2: np.ndarray):
        """Directions (N,3) and their solid-angle pdfs from uniform numbers u2 (N,2)."""
        d = np.empty((len(u2), 3))
        pdf = np.empty(len(u2))
        LK.sample_environment(self.row_cdf, self.row_p, self.col_cdf, self.texel_p,
                              np.ascontiguousarray(u2, np.float64), d, pdf)
        return d, pdf
