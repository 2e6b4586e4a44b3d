"""Unidirectional path tracing with next-event estimation and MIS (Veach 1997, ch. 9).

Wavefront form: all paths of a chunk advance one bounce at a time as numpy arrays.  At the
k-th hit (k = 0 for the camera ray's hit):
  * emission found by a BSDF-sampled ray is added with the power-heuristic weight against
    the light-sampling pdf of the same point (weight 1 after camera or delta bounces);
  * if k <= max_depth, one light sample (NEE) is weighted against the BSDF pdf, and the
    path scatters by BSDF importance sampling; Russian roulette from rr_depth on with
    survival q = min(1, sqrt(max_rgb(throughput))), throughput /= q.
So max_depth counts bounces as Cycles' "Total" does: 0 gives direct light only.
The camera sample and each vertex's light, BSDF and roulette numbers are a pixel's
scrambled Sobol points (core.qmc), its sample index running on across the passes of its
sequence (core.qmc.pass_sequence), as Cycles' are.
"""
from __future__ import annotations

import numpy as np

from ..qmc import PathSampler
from ..sampling import rng_for
from ..path_categories import PathCategories
from .camera_walk import walk
from .common import Integrator


class PathTracer(Integrator):
    name = "pt"
    # Paths per wavefront: at 2^16 a bounce's BSDF rows alone (640 bytes each) outgrow the
    # 32 MiB L3 cache (BENCHMARKS.md section 3).
    CHUNK = 1 << 15
    independent_passes = True
    splits_light = True

    def __init__(self, scene, settings, stats, should_stop, ctx=None, effects=None):
        super().__init__(scene, settings, stats, should_stop, ctx)

    def render_pass(self, pass_index: int, film) -> None:
        spp = int(self.settings.samples_per_pass)
        rng = rng_for(self.settings.seed, pass_index, 0)
        pixels = np.repeat(np.arange(self.npix, dtype=np.int64), spp)
        sample = np.arange(len(pixels), dtype=np.int64) % spp
        for lo in range(0, len(pixels), self.CHUNK):
            self.poll()
            chunk = pixels[lo:lo + self.CHUNK]
            sampler = PathSampler.for_pass(chunk, sample[lo:lo + self.CHUNK], pass_index, spp, self.settings)
            if film.light_passes:
                film.add_samples(chunk, *self.trace_passes(chunk, rng, film.light_passes, sampler))
            else:
                film.add_samples(chunk, self.trace(chunk, rng, sampler))
        self.stats.counters["rays"] = self.ctx.accel.rays_traced

    def trace(self, pixels: np.ndarray, rng: np.random.Generator, sampler=None) -> np.ndarray:
        return walk(self.ctx, self.settings, pixels, rng, sampler=sampler)

    def trace_passes(self, pixels, rng, names, sampler=None) -> tuple[np.ndarray, np.ndarray]:
        """(Combined, the lighting passes ``names``) of one camera path per pixel entry
        (core.light_passes); Combined is the estimate :meth:`trace` makes with the same rng
        and sampler."""
        categories = PathCategories(len(pixels))
        return categories.finish(walk(self.ctx, self.settings, pixels, rng, categories=categories, sampler=sampler),
                                 names)
