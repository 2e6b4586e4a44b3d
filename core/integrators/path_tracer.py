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
from ..sampling import dot, power_heuristic, rng_for
from .common import RenderContext


class PathTracer:
    name = "pt"
    CHUNK = 1 << 16

    def __init__(self, scene, settings, stats, should_stop):
        self.scene = scene
        self.settings = settings
        self.stats = stats
        self.should_stop = should_stop
        self.ctx = RenderContext(scene, stats)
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
        lights = ctx.lights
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
            lamp, _, lamp_rad, lamp_pdf = lights.intersect_lamps(o, d, hits.t)
            if k == 0:   # lamps seen directly count only when visible to the camera
                lamp = np.where((lamp >= 0) & lights.lights.visible_camera[np.maximum(lamp, 0)], lamp, -1) \
                    if lights.lights.count else lamp
            on_lamp = lamp >= 0
            if np.any(on_lamp):
                w = np.where(prev_delta[on_lamp], 1.0, power_heuristic(prev_pdf[on_lamp], lamp_pdf[on_lamp]))
                np.add.at(radiance, path[on_lamp], beta[on_lamp] * lamp_rad[on_lamp] * w[:, None])
            escaped = ~hits.hit & ~on_lamp
            if np.any(escaped):
                e = np.nonzero(escaped)[0]
                rad, pdf, suns = lights.escaped(d[e])
                w = np.where(prev_delta[e], 1.0, power_heuristic(prev_pdf[e], pdf))
                contrib = rad * w[:, None]
                for inside, sun_rad, sun_pdf in suns:
                    ws = np.where(prev_delta[e], 1.0, power_heuristic(prev_pdf[e], np.full(len(e), sun_pdf)))
                    contrib = contrib + np.where(inside[:, None], sun_rad[None, :] * ws[:, None], 0.0)
                np.add.at(radiance, path[e], beta[e] * contrib)

            surf = np.nonzero(hits.hit & ~on_lamp)[0]
            prim = hits.prim[surf]
            p, ng, ns, mat = ctx.surface(prim, hits.u[surf], hits.v[surf])
            wo = -d[surf]
            b = beta[surf]
            pid = path[surf]
            emission = lights.tri_emission[prim]
            emits = np.any(emission > 0.0, axis=1)
            if np.any(emits):
                i = np.nonzero(emits)[0]
                pdf_light = lights.triangle_pdf(prim[i], prev_p[surf[i]], p[i])
                w = np.where(prev_delta[surf[i]], 1.0, power_heuristic(prev_pdf[surf[i]], pdf_light))
                np.add.at(radiance, pid[i], b[i] * emission[i] * w[:, None])
            if k > max_depth or len(surf) == 0:
                break

            bsdf = BSDF(mats, mat, wo, ng, ns)
            # Next-event estimation.
            nee = np.nonzero(~bsdf.delta_only)[0]
            if len(nee) and not lights.empty:
                ls = lights.sample(p[nee], rng.random((len(nee), 3)))
                sub = bsdf._sub(nee)
                f, pdf_b = sub.eval(ls.wi)
                cos = sub.cos_shading(ls.wi)
                useful = (ls.pdf > 0.0) & np.any(f > 0.0, axis=1) & np.any(ls.radiance > 0.0, axis=1)
                u = np.nonzero(useful)[0]
                if len(u):
                    visible = ctx.shadow_rays_visible(p[nee[u]], ng[nee[u]], ls.wi[u], ls.dist[u])
                    w = np.where(ls.delta[u], 1.0, power_heuristic(ls.pdf[u], pdf_b[u]))
                    contrib = b[nee[u]] * f[u] * ls.radiance[u] * (cos[u] * w / ls.pdf[u])[:, None]
                    np.add.at(radiance, pid[nee[u]], np.where(visible[:, None], contrib, 0.0))

            # Continue by BSDF sampling.
            wi, weight, pdf, delta = bsdf.sample(rng.random((len(surf), 3)))
            b = b * weight
            alive = np.any(b > 0.0, axis=1) & np.all(np.isfinite(b), axis=1)
            if k + 1 >= rr_depth:
                q = np.minimum(1.0, np.max(b, axis=1))
                survive = rng.random(len(surf)) < q
                b = b / np.where(survive, np.maximum(q, 1e-300), 1.0)[:, None]
                alive &= survive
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
