"""Data passes (AOVs) of the first visible surface, as Cycles defines them.

Cycles writes its data passes where a camera ray first hits a surface
(kernel/film/data_passes.h) and its denoising features where a path first meets a surface
that is not mostly specular (kernel/film/denoising_passes.h).  Kaustika computes them once
per render from their own camera rays (PASS_SAMPLES per pixel, a stratified grid through
the pixel filter, so filtered as the Combined pass), independent of the algorithm:

  Depth             camera-space distance along the view axis (Cycles' camera_z_depth) of
                    the pixel centre's hit; background 1e10 (Cycles' pass accessor turns its
                    0 there into 1e10)
  Position          world-space hit point of the pixel centre's ray; background 0
  Object Index      Blender's Object pass_index of that ray's object; background 0
  Material Index    Blender's Material pass_index; background 0
  Normal            world-space shading normal (facing the camera ray), averaged over the
                    samples; background 0
  UV                (u, v, 1) of the active UV map, averaged; (0, 0, 0) on meshes without one
  Mist              1 - mean((1 - m)) over the samples, m = clamp((d - start) / depth)^falloff
                    with d the distance to the camera (along the axis for an orthographic
                    one); background 1
  Denoising Albedo  through perfect-specular hits (lobes with alpha <= 0.075 holding >= 75 %
                    of the sample weight) the product of their albedos, times the diffuse-like
                    albedo of the first other hit; emission and the world seen on the way add
                    their radiance times that product, as Cycles' film_write_emission_or_
                    background_pass does
  Denoising Normal  that hit's shading normal in Cycles' camera space (x right, y up, z into
                    the view); background 0
  Depth, Position and the indices are not averaged: Cycles writes them at its sample 0 only
  (an average of two objects' indices or depths is neither); Kaustika takes them from an
  extra ray through the pixel's centre rather than a random filter sample, so they stay
  aligned with the pixel grid (they differ from Cycles' where the pixel's filter support
  spans an edge).  The rest are averages over the PASS_SAMPLES rays.

Lobe albedos and sample weights come from the BSDF parameter rows (core.bsdf, read by the
kernel feature_albedos): diffuse colour (base x opaque share x (1 - specular layer
albedo)), specular layer albedo, metal / glass / translucent colours times their weights,
all under the coat's attenuation, and the coat's Fresnel reflectance; a lobe's sample weight
is its albedo's mean, as Cycles' closure sample_weight.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import bsdf_kernels as K
from .accel import Accelerator
from .bsdf import BSDF
from .camera import CameraRays
from .jit import kernel
from .lights import EnvironmentMap

# Camera rays per pixel: a 4 x 4 stratified grid through the pixel filter.  The passes are
# geometry, nearly noise-free; 16 samples resolve a pixel's edge coverage to 1/16.
PASS_SAMPLES = 16
# Cycles' threshold between specular-like and diffuse-like closures: roughness^2 (alpha)
# above 0.075, i.e. alpha^2 above 0.075^2 (core.bsdf's ``a2`` is alpha^2).
SPECULAR_ALPHA2 = 0.075 ** 2
# Bounces through specular surfaces before the albedo gives up (Cycles stops at max bounces).
MAX_SPECULAR_BOUNCES = 8
BACKGROUND_DEPTH = 1.0e10
# Rays traced together (memory: a few kB per ray of BSDF rows).
CHUNK_RAYS = 1 << 16

CHANNELS = {"Depth": 1, "Position": 3, "Normal": 3, "UV": 3, "Object Index": 1, "Material Index": 1,
            "Mist": 1, "Denoising Normal": 3, "Denoising Albedo": 3, "Denoising Depth": 1}
_FEATURES = ("Denoising Normal", "Denoising Albedo", "Denoising Depth")


@dataclass(frozen=True)
class Mist:
    """Blender's World > Mist Pass settings; falloff 1 linear, 2 quadratic, 0.5 inverse quadratic."""
    start: float = 5.0
    depth: float = 25.0
    falloff: float = 2.0


def stratified_offsets(pixels: int, samples: int, rng) -> np.ndarray:
    """(pixels, samples, 2) uniform numbers, per pixel on a jittered k x k grid
    (k = ceil(sqrt(samples)))."""
    k = int(np.ceil(np.sqrt(samples)))
    cells = np.arange(samples)
    grid = np.stack([cells % k, cells // k], axis=1)
    return (grid[None] + rng.random((pixels, samples, 2))) / k


@kernel
def feature_albedos(params, rows, diffuse_out, specular_out, done_out):
    """Per hit: the summed albedo of its diffuse-like lobes, of its specular-like lobes,
    and whether the diffuse-like ones hold more than a quarter of the sample weight
    (Cycles' test for writing the features here rather than at the next hit).  Lobes:
    diffuse, specular layer, metal, glass, translucent (all under the coat's attenuation)
    and the coat; a lobe's sample weight is its albedo's mean."""
    for j in range(len(rows)):
        r = params[rows[j]]
        cos = min(max(r[K.WOL + 2], 0.0), 1.0)
        glossy_rough = r[K.GLOSSY_DELTA] == 0.0 and r[K.A2] > SPECULAR_ALPHA2
        glass_rough = r[K.GLASS_DELTA] == 0.0 and r[K.A2] > SPECULAR_ALPHA2
        coat_rough = r[K.COAT_DELTA] == 0.0 and r[K.COAT_A2] > SPECULAR_ALPHA2
        coat = r[K.W_COAT] * K.fresnel_dielectric(cos, r[K.COAT_IOR]) if r[K.W_COAT] > 0.0 else 0.0
        total = 0.0
        diffuse_weight = 0.0
        for c in range(3):
            under = r[K.COAT_WO + c]
            lobes = (r[K.DIFFUSE_COLOR + c] * under, r[K.W_SPEC] * r[K.E_WO] * under,
                     r[K.W_METAL] * r[K.METAL_COLOR + c] * under, r[K.W_GLASS] * r[K.GLASS_COLOR + c] * under,
                     r[K.W_TRANSLUCENT] * r[K.TRANSLUCENT_COLOR + c] * under, coat)
            rough = (True, glossy_rough, glossy_rough, glass_rough, True, coat_rough)
            d = 0.0
            s = 0.0
            for k in range(6):
                a = lobes[k]
                if not (a > 0.0):        # NaN or none
                    continue
                if rough[k]:
                    d += a
                else:
                    s += a
            diffuse_out[j, c] = d
            specular_out[j, c] = s
            total += (d + s) / 3.0
            diffuse_weight += d / 3.0
        done_out[j] = total <= 0.0 or diffuse_weight * 4.0 > total


class DataPassRenderer:
    """Computes the requested data passes (names from CHANNELS) of a scene's camera."""

    def __init__(self, scene, names, object_index=None, material_index=None, mist: Mist | None = None,
                 samples: int = PASS_SAMPLES, seed: int = 0, accel: Accelerator | None = None):
        """``object_index``: per Geometry row (default: the geometry's own pass indices), ``material_index``: per material row (Blender's
        pass_index values; None = 0).  ``accel``: the render's Embree scene, else one is built.
        Each block of pixels draws numbers seeded by its first pixel: the passes do not depend
        on the order blocks run in (two threads over the blocks measured no faster on this
        2-core machine, contended: 320^2 cornell 2.23-3.79 s wall one thread, 2.18-2.61 two)."""
        unknown = sorted(set(names) - set(CHANNELS))
        if unknown:
            raise ValueError(f"unknown data pass(es): {', '.join(unknown)}")
        self.scene = scene
        self.names = [n for n in CHANNELS if n in set(names)]
        geo = scene.geometry
        # Per Geometry row; None: the geometry's own (Geometry.object_index_of).
        self.object_index = None if object_index is None else np.asarray(object_index, np.float64)
        self.material_index = (np.zeros(max(scene.materials.count, 1)) if material_index is None
                               else np.asarray(material_index, np.float64))
        self.mist = mist or Mist()
        self.samples = max(1, int(samples))
        self.seed = int(seed)
        self._own_accel = accel is None
        self.accel = accel if accel is not None else Accelerator(geo, scene.bounding_sphere()[1])
        self.rays = CameraRays(scene.camera, scene.camera.filter_width)
        self._environment = None
        c = np.asarray(scene.camera.to_world, np.float64)
        # Cycles' camera space: Blender's with z negated (looking down +z).
        self.world_to_camera = (c[:3, :3] * np.array([1.0, 1.0, -1.0])).T

    def render(self, should_stop=None) -> dict | None:
        """{name: (h, w, channels) float32 array}, rows top-down as the film's image; None
        when ``should_stop()`` turned true (polled between blocks of pixels)."""
        rw, rh = self.rays.region_width, self.rays.region_height
        out = {name: np.zeros((rh * rw, CHANNELS[name])) for name in self.names}
        if not self.names or rw * rh == 0:
            return {k: v.reshape(rh, rw, -1).astype(np.float32) for k, v in out.items()}
        per_chunk = max(1, CHUNK_RAYS // self.samples)
        try:
            for lo in range(0, rw * rh, per_chunk):
                if should_stop is not None and should_stop():
                    return None
                rng = np.random.default_rng([self.seed, 0xA0F5, lo])
                for name, v in self._chunk(np.arange(lo, min(lo + per_chunk, rw * rh)), rng).items():
                    out[name][lo:lo + len(v)] = v
        finally:
            if self._own_accel:
                self.accel.close()
        # A non-finite value (a degenerate surface, a bad index) is written as 0 and counted,
        # so the caller can say so (data_passes' ``warn``).
        self.non_finite = {k: int(np.count_nonzero(~np.isfinite(v))) for k, v in out.items()}
        return {k: np.where(np.isfinite(v), v, 0.0).reshape(rh, rw, -1).astype(np.float32) for k, v in out.items()}

    def _world(self, d: np.ndarray) -> np.ndarray:
        """The world's radiance towards directions d."""
        scene = self.scene
        if scene.world_texture is None:
            return np.broadcast_to(np.asarray(scene.world_radiance, np.float64), (len(d), 3))
        if self._environment is None:
            self._environment = EnvironmentMap(scene.world_texture)
        return self._environment.eval(d)

    # -- one block of pixels -------------------------------------------------------------
    def _chunk(self, pixels: np.ndarray, rng) -> dict:
        # Per pixel: one ray through its centre (the first-sample passes; through the lens
        # centre too), then the stratified samples that the averaged passes average, through
        # random points of the lens (a thin-lens camera's passes are as blurred as its image,
        # so the denoiser's guides match what they guide).
        s = self.samples + 1
        m = len(pixels)
        pix = np.repeat(pixels, s)
        dims = self.rays.sample_dimensions
        u = np.empty((m, s - 1, dims))
        u[..., :2] = stratified_offsets(m, s - 1, rng)
        u[..., 2:] = rng.random((m, s - 1, dims - 2))
        centre = self.rays.primary(pixels, np.full((m, 2), 0.5))      # two numbers: the lens centre
        spread = self.rays.primary(pix.reshape(m, s)[:, 1:].reshape(-1), u.reshape(-1, dims))
        o, d, tmax = (np.concatenate([a.reshape(m, 1, -1), b.reshape(m, s - 1, -1)], axis=1).reshape(m * s, -1)
                      for a, b in zip(centre, spread))
        tmax = tmax[:, 0]
        hits = self.accel.intersect(o, d, tmax)
        hit = hits.hit
        n = len(pix)
        geo, scene = self.scene.geometry, self.scene
        prim = np.where(hit, hits.prim, 0)
        if geo.count:
            p, ng, ns, mat, attrs = self.accel.surface(prim, hits.u, hits.v, with_attrs=True)
        else:                      # nothing to hit: every pass is the background's
            p, ng, ns, mat, attrs = o, -d, -d, np.zeros(n, np.int64), None
        values = {}
        want = set(self.names)
        first = np.arange(0, n, s)          # each pixel's centre ray
        cam = self.rays.position
        if "Depth" in want:
            z = (p - cam) @ self.rays.forward
            values["Depth"] = np.where(hit, z, BACKGROUND_DEPTH)[first, None]
        if "Position" in want:
            values["Position"] = np.where(hit[:, None], p, 0.0)[first]
        if "Object Index" in want:
            ids = self.object_index[prim] if self.object_index is not None else geo.object_index_of(prim)
            values["Object Index"] = np.where(hit, ids, 0.0)[first, None]
        if "Material Index" in want:
            values["Material Index"] = np.where(hit, self.material_index[np.clip(mat, 0, len(self.material_index) - 1)],
                                                0.0)[first, None]
        bsdf = None
        if want & {"Normal", "Denoising Normal", "Denoising Albedo", "Denoising Depth"}:
            bsdf = BSDF(scene.materials, mat, -d, ng, ns, attrs)
        if "Normal" in want:
            values["Normal"] = self._mean(np.where(hit[:, None], bsdf.ns, 0.0), s)
        if "UV" in want:
            uv = np.zeros((n, 3))
            if attrs is not None:
                uv[:, :2] = attrs[:, :2]
            uv[:, 2] = geo.uv_mapped_of(prim)
            values["UV"] = self._mean(np.where(hit[:, None], uv, 0.0), s)
        if "Mist" in want:
            dist = np.linalg.norm(p - cam, axis=1) if self.rays.is_pinhole else (p - cam) @ self.rays.forward
            m = np.clip((dist - self.mist.start) / max(self.mist.depth, 1e-30), 0.0, 1.0) ** self.mist.falloff
            values["Mist"] = 1.0 - self._mean(np.where(hit, 1.0 - m, 0.0)[:, None], s)
        if want & set(_FEATURES):
            albedo, normal, depth = self._features(d, hits, p, ng, ns, mat, attrs, bsdf, rng)
            for name, v in (("Denoising Albedo", albedo), ("Denoising Normal", normal), ("Denoising Depth", depth)):
                if name in want:
                    values[name] = self._mean(v, s)
        return values

    @staticmethod
    def _mean(v: np.ndarray, s: int) -> np.ndarray:
        """Per pixel, the mean over its stratified samples (its centre ray left out)."""
        return v.reshape(-1, s, v.shape[1])[:, 1:].mean(axis=1)

    def _features(self, d, hits, p, ng, ns, mat, attrs, bsdf, rng):
        """Cycles' denoising albedo, normal (camera space) and depth of camera rays in
        directions d whose first hits are (hits; p, ng, ns, mat, attrs; bsdf)."""
        scene, geo = self.scene, self.scene.geometry
        n = len(d)
        albedo, normal, depth = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 1))
        idx = np.arange(n)
        throughput = np.ones((n, 3))
        emission = scene.materials.emission
        for bounce in range(MAX_SPECULAR_BOUNCES + 1):
            if bounce:
                hits = self.accel.intersect(o, d)
                p, ng, ns, mat, attrs = self.accel.surface(np.where(hits.hit, hits.prim, 0), hits.u, hits.v,
                                                           with_attrs=True)
                bsdf = None
            hit = hits.hit
            miss = ~hit
            if np.any(miss):
                albedo[idx[miss]] += throughput[miss] * self._world(d[miss])
            if not np.any(hit):
                break
            sel = np.nonzero(hit)[0]
            idx, throughput, d, p, ng, ns, mat = idx[sel], throughput[sel], d[sel], p[sel], ng[sel], ns[sel], mat[sel]
            attrs = attrs[sel] if attrs is not None else None
            bsdf = bsdf.view(sel) if bsdf is not None else BSDF(scene.materials, mat, -d, ng, ns, attrs)
            depth[idx, 0] += throughput.mean(axis=1) * hits.t[sel]
            if len(emission) == scene.materials.count:
                albedo[idx] += throughput * emission[mat]
            m = bsdf.n
            diffuse_albedo, specular_albedo, done = np.empty((m, 3)), np.empty((m, 3)), np.empty(m, np.bool_)
            feature_albedos(*bsdf.parameter_rows(), diffuse_albedo, specular_albedo, done)
            if np.any(done):
                k = np.nonzero(done)[0]
                albedo[idx[k]] += throughput[k] * diffuse_albedo[k]
                has = (diffuse_albedo[k] + specular_albedo[k]).sum(axis=1) > 0.0
                normal[idx[k[has]]] = bsdf.view(k[has]).ns @ self.world_to_camera.T
            go = np.nonzero(~done)[0]
            if len(go) == 0 or bounce == MAX_SPECULAR_BOUNCES:
                break
            throughput = throughput[go] * specular_albedo[go]
            sub = bsdf.view(go)
            wi, weight_s, _, _ = sub.sample(rng.random((len(go), 3)))
            alive = np.any(weight_s > 0.0, axis=1)
            go, wi = go[alive], wi[alive]
            throughput = throughput[alive]
            o = self.accel.spawn(p[go], ng[go], wi)
            d = wi
            idx = idx[go]
            if len(idx) == 0:
                break
        return albedo, normal, depth


def data_passes(scene, names, should_stop=None, warn=None, **kwargs) -> dict | None:
    """The data passes ``names`` of ``scene`` (see DataPassRenderer; None if stopped).
    ``warn(message)`` hears of every pass in which non-finite values were written as 0."""
    renderer = DataPassRenderer(scene, names, **kwargs)
    images = renderer.render(should_stop)
    if images is not None and warn is not None:
        for name, count in renderer.non_finite.items():
            if count:
                warn(f"the {name} pass had {count} non-finite values; they were written as 0")
    return images


def warm_up() -> None:
    """Compile (or load) this module's kernel on a one-row call (core.render)."""
    feature_albedos(np.zeros((1, K.WIDTH)), np.zeros(1, np.int64), np.zeros((1, 3)), np.zeros((1, 3)),
                    np.zeros(1, np.bool_))
