"""Unidirectional path tracing with next-event estimation and MIS (Veach 1997, ch. 9).

Wavefront form: all paths of a chunk advance one bounce at a time as numpy arrays.  At the
k-th hit (k = 0 for the camera ray's hit):
  * emission found by a BSDF-sampled ray is added with the power-heuristic weight against
    the light-sampling pdf of the same point (weight 1 after camera or delta bounces);
  * if k <= max_depth, one light sample (NEE) is weighted against the BSDF pdf, and the
    path scatters by BSDF importance sampling; Russian roulette from rr_depth on with
    survival q = min(1, max_rgb(throughput)), throughput /= q.
So max_depth counts bounces as Cycles' "Total" does: 0 gives direct light only.
"""
from __future__ import annotations

import numpy as np

from ..bsdf import BSDF
from ..render import Cancelled
from ..sampling import rng_for
from .common import RenderContext, collect_emission, next_event, russian_roulette


class PathTracer:
    name = "pt"
    CHUNK = 1 << 16

    def __init__(self, scene, settings, stats, should_stop, ctx=None, effects=None):
        self.scene = scene
        self.settings = settings
        self.stats = stats
        self.should_stop = should_stop
        self.ctx = ctx or RenderContext(scene, stats)
        cam = self.ctx.camera
        self.npix = cam.region_width * cam.region_height

    def render_pass(self, pass_index: int, film) -> None:
        spp = int(self.settings.samples_per_pass)
        rng = rng_for(self.settings.seed, pass_index, 0)
        pixels = np.repeat(np.arange(self.npix, dtype=np.int64), spp)
        for lo in range(0, len(pixels), self.CHUNK):
            if self.should_stop():
                raise Cancelled()
            chunk = pixels[lo:lo + self.CHUNK]
            film.add_samples(chunk, self.trace(chunk, rng))
        self.stats.counters["rays"] = self.ctx.accel.rays_traced

    def trace(self, pixels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        ctx = self.ctx
        mats = self.scene.materials
        max_depth = int(self.settings.max_depth)
        rr_depth = int(self.settings.rr_depth)
        n = len(pixels)
        o, d, tmin, tmax = ctx.camera.generate(pixels, rng.random((n, 2)))
        o = o + d * tmin[:, None]
        tmax = tmax - tmin
        radiance = np.zeros((n, 3))
        beta = np.ones((n, 3))
        path = np.arange(n)
        prev_pdf = np.zeros(n)
        prev_delta = np.ones(n, bool)     # the camera ray counts as a delta "bounce"
        prev_p = o.copy()

        for k in range(max_depth + 2):
            if len(path) == 0:
                break
            hits = ctx.accel.intersect(o, d, tmax)
            surf = np.nonzero(collect_emission(ctx, k, o, d, hits, path, beta, prev_pdf, prev_delta, prev_p,
                                               radiance))[0]
            if k > max_depth or len(surf) == 0:
                break
            p, ng, ns, mat, uv = ctx.surface(hits.prim[surf], hits.u[surf], hits.v[surf], with_uv=True)
            b = beta[surf]
            pid = path[surf]
            bsdf = BSDF(mats, mat, -d[surf], ng, ns, uv)
            next_event(ctx, bsdf, p, ng, b, pid, radiance, rng)

            wi, weight, pdf, delta = bsdf.sample(rng.random((len(surf), 3)))
            b = b * weight
            alive = np.any(b > 0.0, axis=1) & np.all(np.isfinite(b), axis=1)
            if k + 1 >= rr_depth:
                b, alive = russian_roulette(b, rng, alive)
            a = np.nonzero(alive)[0]
            path = pid[a]
            beta = b[a]
            d = wi[a]
            o = ctx.accel.spawn(p[a], ng[a], d)
            tmax = np.full(len(a), np.inf)
            prev_pdf = pdf[a]
            prev_delta = delta[a]
            prev_p = p[a]
        return radiance
