"""Progressive photon mapping: PPM, stochastic PPM and the global-radius variant.

All three share the camera walk (specular recursion, glossy continuation) up to a
*visible point* per pixel, where direct light is sampled (photons are not stored at their
first hit), and photon passes of ``photons_per_pass`` photons whose flux is Phi_e / p_e
(normalised by the photons emitted so far, N_e).

ppm  (Hachisuka, Ogaki, Jensen 2008): visible points from one camera pass, kept for ever;
     each keeps radius R, photon count N and flux tau; after a photon pass that put M
     photons (flux Phi_M, weighted by f at the point) inside R:
         N' = N + alpha M,   R' = R sqrt((N + alpha M) / (N + M)),   tau' = (tau + Phi_M) R'^2 / R^2
     and the pixel reads L = tau / (N_e pi R^2) (plus its sampled direct light).
sppm (Hachisuka & Jensen 2009): the same statistics per pixel, but new visible points every
     pass (anti-aliasing, glossy surfaces and depth of field converge too).
pppm (Knaus & Zwicker 2011, "Progressive photon mapping: a probabilistic approach"): one
     global radius, r_{i+1}^2 = r_i^2 (i + alpha) / (i + 1), so
         r_i^2 = r_1^2 Gamma(i + alpha) / (Gamma(1 + alpha) Gamma(i + 1));
     every pass is an independent estimate and the film averages them.  The radius is a
     function of the pass index alone, so passes rendered on different machines with the
     same seed merge exactly by averaging.  Surface MSE falls as N^(-2/3) at alpha = 2/3.

The automatic initial radius (initial_radius = 0) is the median over visible points of the
distance to the 8th nearest photon of a probe pass (seeded by the seed alone, so every
machine computes the same radius), capped at 5% of the scene radius.

Lamps hidden from some ray types: direct light at the visible points is next_event's (f
without the hidden lobes), and photons, never stored at their first hit here, go on from
it only through the lobes their lamp lights (core.photons, module docstring).

Lighting passes (core.light_passes; the bookkeeping is core.path_categories): the camera
pass files the walk's own light into its slots; at each visible point the light samples
and the photons are split by lobe (lobe_split at their directions), the photons also by
kind: those that came L S+ D are the Caustics pass where the visible point is its path's
first D vertex, other light otherwise.  pppm's estimate of a pass goes to the film as a
sample, as the rest; sppm's and ppm's running tau is kept per lobe and kind beside it
(``tau_light``, the same update, so its parts add up to tau), with each pass's first-bounce
split applied as it is added (PathCategories.add_settled), and the film adds it to the
passes (Film.progressive_light) as it adds tau to Combined.
"""
from __future__ import annotations

import math
import time

import numpy as np
from scipy.spatial import cKDTree

from ..bsdf import BSDF
from ..photons import PhotonBatch, emit, trace_photons
from ..rangesearch import pairs_within
from ..sampling import dot, rng_for
from ..path_categories import BEFORE_D, NOT_CAUSTIC, SLOTS, PathCategories, lobe_split, settled_passes
from .camera_walk import walk
from .. import path_kernels as PK
from ..processes import process_count
from .common import Integrator, next_event

PHOTON_BATCH = 1 << 16
CAMERA_CHUNK = 1 << 15
PROBE_NEIGHBOURS = 8
# With lighting passes a visible point's photon flux is kept per lobe, for the other photons
# and the caustic ones (_gather).
LOBE_ROWS = 6


def translucent_rows(materials, mat: np.ndarray) -> np.ndarray:
    """Rows whose material has a Translucent share (core.scene.Materials.translucent)."""
    col = getattr(materials, "translucent", None)
    if col is None or len(col) != materials.count:
        return np.zeros(len(mat), bool)
    return col[mat] > 0.0


class VisiblePoints:
    """Terminal camera vertices of one pass: enough to rebuild their (non-delta) BSDFs."""

    # first: the point is its path's first hit; first_d: its first D vertex (all bounces
    # before it specular; core.path_categories).  Both for the lighting passes.
    FIELDS = ("pixel", "p", "wo", "ng", "ns", "mat", "beta", "uv", "first", "first_d")

    def __init__(self, parts=None):
        parts = parts or []
        for f in self.FIELDS:
            setattr(self, f, np.concatenate([q[f] for q in parts]) if parts else np.zeros((0,)))

    def __len__(self):
        return len(self.pixel)

    def bsdf(self, materials, rows=None):
        rows = np.arange(len(self)) if rows is None else rows
        b = BSDF(materials, self.mat[rows], self.wo[rows], self.ng[rows], self.ns[rows], self.uv[rows])
        return b.nondelta()[0]


class ProgressivePhotonMapper(Integrator):
    CHUNK = CAMERA_CHUNK
    splits_light = True

    def __init__(self, scene, settings, stats, should_stop, mode="sppm", ctx=None, effects=None):
        assert mode in ("ppm", "sppm", "pppm")
        super().__init__(scene, settings, stats, should_stop, ctx)
        self.name = mode
        self.mode = mode
        # pppm's passes are estimates of their own (radius from the pass index, r_1 from a
        # probe seeded by the seed alone): other processes and machines may render some.
        # ppm and sppm carry per-pixel statistics from pass to pass.
        self.independent_passes = mode == "pppm"
        # ppm and sppm passes depend on the ones before, so their cores work inside a pass:
        # camera chunks and photon batches on threads (pppm's passes go to worker processes).
        if not self.independent_passes:
            self.threads = process_count(settings.processes)
        self.alpha = float(settings.alpha)
        self.photons_per_pass = int(settings.photons_per_pass)
        self.N = np.zeros(self.npix)
        self.tau = np.zeros((self.npix, 3))
        self.R = None
        self.emitted = 0
        self.r1 = None
        self.fixed = None          # ppm: the visible points and walk radiance of pass 0
        self.tau_light = None      # ppm, sppm: tau per lighting-pass slot (core.path_categories)
        # Radii never shrink below what float32 positions resolve (relative to the scene),
        # so pi R^2 cannot underflow and tau / (N_e pi R^2) stays finite.
        self.r_floor = 1e-6 * self.ctx.radius

    def shared_state(self) -> dict:
        """pppm: the probed initial radius (a worker would probe the same, at a cost)."""
        return {"r1": self.r1} if self.mode == "pppm" and self.r1 is not None else {}

    # -- pieces ---------------------------------------------------------------------------------
    def _camera_pass(self, *stream, lobes=False):
        """Visible points for every pixel (one camera sample each) and the radiance the
        walk gathered on the way (emission, glossy vertices).  Chunks of pixels run on the
        integrator's threads, each with its own random stream rng_for(seed, *stream, chunk).
        With ``lobes`` (the lighting passes) the radiance is in core.path_categories' slots
        and the image's PathCategories comes third (else None)."""
        slots = SLOTS if lobes else 1
        radiance = np.zeros((self.npix * slots, 3))
        image = PathCategories(self.npix) if lobes else None
        starts = range(0, self.npix, self.CHUNK)

        def camera_chunk(index):
            self.poll()
            lo = starts[index]
            pixels = np.arange(lo, min(lo + self.CHUNK, self.npix), dtype=np.int64)
            parts = []
            categories = PathCategories(len(pixels)) if lobes else None

            def terminal(nd, p, ng, beta, rows, depth):
                first_d = categories.state[rows] == BEFORE_D if lobes else np.zeros(len(rows), bool)
                parts.append(dict(pixel=pixels[rows], p=p, wo=nd.wo, ng=nd.ng, ns=nd.ns, mat=nd.mat, beta=beta,
                                  uv=nd.uv, first=np.full(len(rows), depth == 0), first_d=first_d))

            rng = rng_for(self.settings.seed, *stream, index)
            return parts, walk(self.ctx, self.settings, pixels, rng, terminal, categories=categories), categories

        parts = []
        for index, (chunk_parts, walked, categories) in enumerate(self.parallel_map(camera_chunk, range(len(starts)))):
            parts.extend(chunk_parts)
            lo = starts[index]
            radiance[lo * slots:lo * slots + len(walked)] = walked
            if lobes:
                image.split[lo:lo + categories.n] = categories.split
                image.albedo[lo:lo + categories.n] = categories.albedo
        vps = VisiblePoints(parts)
        if lobes:
            image.state[:] = NOT_CAUSTIC
            image.state[vps.pixel] = np.where(vps.first_d, BEFORE_D, NOT_CAUSTIC)
        return vps, radiance, image

    def _direct(self, vps, *stream, lobes=False):
        """Direct light at the visible points (light sampling, weight 1: photons skip it),
        chunks of them on the integrator's threads, each with rng_for(seed, *stream, chunk).
        Per pixel (npix, 3); with ``lobes`` per visible point and lobe, without its
        throughput (len(vps), 3 lobes, 3), for PathCategories.add_terminal."""
        out = np.zeros((len(vps), 3, 3) if lobes else (self.npix, 3))
        if len(vps) == 0:
            return out
        starts = range(0, len(vps), self.CHUNK)

        def direct_chunk(index):
            self.poll()
            rows = np.arange(starts[index], min(starts[index] + self.CHUNK, len(vps)))
            nd = vps.bsdf(self.scene.materials, rows)
            local = np.zeros((len(rows) * (3 if lobes else 1), 3))
            beta = np.ones((len(rows), 3)) if lobes else vps.beta[rows]
            own = np.arange(len(rows))
            next_event(self.ctx, nd, vps.p[rows], vps.ng[rows], beta, 3 * own if lobes else own, local,
                       rng_for(self.settings.seed, *stream, index), mis=False, lobes=(0, 1, 2) if lobes else None)
            return rows, local

        for rows, local in self.parallel_map(direct_chunk, range(len(starts))):
            if lobes:
                out[rows] = local.reshape(len(rows), 3, 3)
            else:
                PK.add_rows(out, vps.pixel[rows], local)
        return out

    def _photon_batches(self, *stream, caustic=False):
        """The sizes of this pass's photon batches (as equal as may be, at most
        PHOTON_BATCH) and a function tracing batch b with rng_for(seed, *stream, b): its
        stored photons (first hits not stored), flux Phi_e / p_e; with ``caustic`` (the
        lighting passes) also a bool per photon, True for those that came L S+ D."""
        n = self.photons_per_pass
        count = max(1, -(-n // PHOTON_BATCH))
        sizes = [n // count + (1 if b < n % count else 0) for b in range(count)]

        def photon_batch(b):
            self.poll()
            rng = rng_for(self.settings.seed, *stream, b)
            o, d, flux, hidden = emit(self.ctx.lights, sizes[b], rng, n_total=1, with_hidden=True)
            g, c = trace_photons(self.ctx, o, d, flux, rng, int(self.settings.photon_max_depth), skip_direct=True,
                                 hidden=hidden, flag_caustic=caustic)
            return (g, c) if caustic else g

        return sizes, photon_batch

    def _gather(self, vps, radius_per_vp, photons: PhotonBatch, caustic=None):
        """Per visible point: sum over photons inside its radius of f(wo, w_p) Phi_p, and
        their count (photons arriving from behind the surface are ignored, except on
        Translucent materials, whose diffuse transmission takes them).  With ``caustic``
        (a bool per photon: the lighting passes) the sum is split by lobe
        (core.path_categories.lobe_split) and by the photons' kind, (len(vps), 6, 3): the
        other photons' three lobes, then the caustic photons'."""
        lobes = caustic is not None
        flux = np.zeros((len(vps), LOBE_ROWS, 3) if lobes else (len(vps), 3))
        count = np.zeros(len(vps))
        if len(photons) == 0 or len(vps) == 0:
            return flux, count
        # Every visible point is a ball query against this batch's photons: the stop check
        # runs between chunks of queries (bench section 8: 2.4 s to stop without it).
        qi, pj, _ = pairs_within(vps.p, radius_per_vp, photons.position.astype(np.float64), poll=self.poll)
        if len(qi) == 0:
            return flux, count
        w_in = photons.incoming[pj].astype(np.float64)
        # Photons from behind count only where the surface lets light through diffusely.
        front = (dot(w_in, vps.ng[qi]) > 0.0) | translucent_rows(self.scene.materials, vps.mat[qi])
        qi, pj, w_in = qi[front], pj[front], w_in[front]
        # The pairs come grouped by visible point (pairs_within answers queries in order):
        # each chunk of visible points builds its BSDF once for all of its pairs.
        bounds = np.searchsorted(qi, np.arange(0, len(vps) + self.CHUNK, self.CHUNK))
        by_row = flux.reshape(-1, 3)
        for c_lo, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:])):
            if hi == lo:
                continue
            self.poll()          # between chunks of pairs too (bench section 8: up to 1.3 s without)
            first = c_lo * self.CHUNK
            rows = np.arange(first, min(first + self.CHUNK, len(vps)))
            local = qi[lo:hi] - first
            at = vps.bsdf(self.scene.materials, rows).view(local)
            w = w_in[lo:hi]
            f, _ = at.eval(w)
            contrib = f * (at.density_cos_ratio(w)[:, None] * photons.flux[pj[lo:hi]].astype(np.float64))
            if lobes:
                split = lobe_split(at, w)
                target = qi[lo:hi] * LOBE_ROWS + np.where(caustic[pj[lo:hi]], 3, 0)
                for lobe in range(3):
                    PK.add_rows(by_row, target + lobe, split[:, lobe] * contrib)
            else:
                for c in range(3):
                    flux[rows, c] += np.bincount(local, weights=contrib[:, c], minlength=len(rows))
            count[rows] += np.bincount(local, minlength=len(rows))
        return flux, count

    def _initial_radius(self):
        """Probe pass, seeded by the seed alone: median k-th-photon distance at visible points."""
        if float(self.settings.initial_radius) > 0:
            return float(self.settings.initial_radius)
        cap = 0.05 * self.ctx.radius
        vps = self._camera_pass(2**20, 7)[0]
        sizes, batch = self._photon_batches(2**20, 8)
        photons = PhotonBatch.concat(self.parallel_map(batch, range(len(sizes))))
        if len(vps) == 0 or len(photons) < PROBE_NEIGHBOURS:
            return cap
        tree = cKDTree(photons.position)
        dist, _ = tree.query(vps.p, k=PROBE_NEIGHBOURS, distance_upper_bound=cap, workers=2)
        kth = dist[:, -1]
        kth = kth[np.isfinite(kth)]
        return float(np.median(kth)) if len(kth) else cap

    # -- a pass -----------------------------------------------------------------------------------
    def render_pass(self, pass_index: int, film) -> None:
        st = self.stats
        if self.r1 is None:
            t0 = time.perf_counter()
            self.r1 = max(self._initial_radius(), self.r_floor)
            self.R = np.full(self.npix, self.r1)
            st.counters["initial_radius"] = self.r1
            st.add_time("radius_probe", time.perf_counter() - t0)
        t0 = time.perf_counter()
        # The lighting passes (core.path_categories): the walk's slots, per-lobe estimates.
        lobes = bool(film.light_passes)
        if self.mode == "ppm":
            if self.fixed is None:
                self.fixed = self._camera_pass(0, 3, lobes=lobes)
            vps, walk_radiance, image = self.fixed
        else:
            vps, walk_radiance, image = self._camera_pass(pass_index, 0, lobes=lobes)
        direct = self._direct(vps, pass_index, 2, lobes=lobes)
        st.add_time("visible_points", time.perf_counter() - t0)

        if self.mode == "pppm":
            i = pass_index + 1
            r2 = self.r1 ** 2 * math.exp(math.lgamma(i + self.alpha) - math.lgamma(1 + self.alpha) - math.lgamma(i + 1))
            radius = np.full(len(vps), max(math.sqrt(r2), self.r_floor))
        else:
            radius = self.R[vps.pixel] if len(vps) else np.zeros(0)
        flux = np.zeros((len(vps), LOBE_ROWS, 3) if lobes else (len(vps), 3))
        count = np.zeros(len(vps))
        sizes, batch = self._photon_batches(pass_index, 1, caustic=lobes)

        def traced_and_gathered(b):
            photons, caustic = batch(b) if lobes else (batch(b), None)
            t1 = time.perf_counter()
            f, c = self._gather(vps, radius, photons, caustic)
            return f, c, len(photons), time.perf_counter() - t1

        seconds = [0.0]

        def add(result):
            nonlocal flux, count
            f, c, stored, t = result
            flux += f
            count += c
            seconds[0] += t
            st.count("photons_stored", stored)

        # Batches are added up in order as they finish: one (len(vps), ...) array per batch
        # would otherwise be held for every batch of the pass.
        self.parallel_map(traced_and_gathered, range(len(sizes)), fold=add)
        st.count("photons_emitted", self.photons_per_pass)
        st.add_time("gathering", seconds[0])
        self.emitted += self.photons_per_pass

        # Per-pixel flux of this pass (one visible point per pixel at most).
        pix_flux = np.zeros((self.npix, 3))
        pix_count = np.zeros(self.npix)
        if len(vps):
            weighted = vps.beta * (flux.sum(axis=1) if lobes else flux)
            for c in range(3):
                pix_flux[:, c] = np.bincount(vps.pixel, weights=weighted[:, c], minlength=self.npix)
            pix_count = np.bincount(vps.pixel, weights=count, minlength=self.npix)

        pixels = np.arange(self.npix)
        if self.mode == "pppm":
            area = np.pi * radius[0] ** 2 if len(vps) else 1.0
            if lobes:
                scale = 1.0 / (self.photons_per_pass * area)
                slots = walk_radiance.copy()
                image.add_terminal(slots, vps.pixel, vps.first, vps.beta, direct, flux[:, :3] * scale,
                                   flux[:, 3:] * scale)
                film.add_samples(pixels, *image.finish(slots, film.light_passes))
            else:
                estimate = pix_flux / (self.photons_per_pass * area)
                film.add_samples(pixels, walk_radiance + direct + estimate)
        else:
            if lobes:
                slots = walk_radiance.copy()
                image.add_terminal(slots, vps.pixel, vps.first, vps.beta, direct, None, None)
                film.add_samples(pixels, *image.finish(slots, film.light_passes))
            else:
                film.add_samples(pixels, walk_radiance + direct)
            n_old, m = self.N, pix_count
            has = m > 0
            n_new = n_old + self.alpha * m
            ratio = np.where(has, n_new / np.where(has, n_old + m, 1.0), 1.0)
            r_new = np.maximum(self.R * np.sqrt(ratio), self.r_floor)
            self.tau = (self.tau + pix_flux) * ratio[:, None]
            self.N = n_new
            self.R = r_new
            film.progressive = self.tau / (self.emitted * np.pi * self.R ** 2)[:, None]
            if lobes:
                # tau per lighting-pass slot, by the same rule (it is linear in the flux), the
                # first bounce's split applied pass by pass (PathCategories.add_settled).
                if self.tau_light is None:
                    self.tau_light = np.zeros((self.npix, LOBE_ROWS, 3))
                image.add_settled(self.tau_light, vps.pixel, vps.first, vps.beta, flux[:, :3],
                                  flux[:, 3:])
                self.tau_light *= ratio[:, None, None]
                film.progressive_light = settled_passes(
                    self.tau_light / (self.emitted * np.pi * self.R ** 2)[:, None, None], film.light_passes)
        st.counters["rays"] = self.ctx.accel.rays_traced
        st.counters["mean_radius"] = float(np.mean(radius)) if len(radius) else 0.0
