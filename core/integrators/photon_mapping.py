"""Photon mapping with final gathering: Jensen's two-pass method, as in the lecture.

Each pass traces fresh photon maps and fresh camera samples; passes are averaged by the
film, so the image refines like the path tracer's (and each pass is independent).

Pass 1 (photons, core.photons): global map L{S|D}*D with direct light included, caustic
map LS+D from its own photons -- aimed at the surfaces that can scatter specularly
(core.projection, Jensen's projection maps) --, optional precomputed radiance at every 8th
global photon.

Pass 2 (camera, core.integrators.camera_walk): specular recursion and glossy path
continuation up to the first terminal (diffuse-like) vertex x, where the radiance is split
(BSDF restricted to its non-delta lobes):
  L(x) = L_emitted + L_direct (light sampling + shadow rays)
       + L_caustic (caustic map, cone filter)
       + L_indirect (final gathering: N BSDF-sampled rays; each follows specular bounces
         to its first non-delta hit y and reads the global map there -- L at y already
         contains y's direct light, so gather rays collect no emission of surfaces or lamps;
         emitting media: see below).

Lamps hidden from some ray types (core.photons, module docstring): photons carry their
lamp's bits to the first hit, where the global map keeps them for the direct photons (the
estimate at y drops the hidden lobes, as does the precomputed radiance) and the first
bounce's lobe decides whether the photon goes on.  The caustic map stores no first hits,
and the irradiance cache interpolates final-gather values whose photon lookups already
honour the bits, so neither needs more; direct light at x is next_event's.

Participating media (core.media; Jensen and Christensen 1998).  Photons fly through media and
are also stored where they scatter in one (core.photons: volume photons, stored as
Phi' / sigma_s).  The camera walk ends a path at its first medium vertex x (camera_walk
``on_medium``), where the in-scattered radiance is split as at a surface:
  L_i(x) = direct light (a light sample through the media, transmittance-weighted, with
           distance and equiangular sampling MIS-combined as pt does; camera_walk)
         + the volume caustic map (L S+ V: the dedicated caustic photons that scattered in
           a medium after specular bounces only)
         + the rest of the global volume map (photons that scattered before, not L S+ V);
so each light path is counted once: direct light (0 scatterings) by light sampling only.
Without caustic photons the global volume map's L S+ V photons stand in for the caustic map.
Surface vertices keep the split above, with their light samples attenuated through media and
photons that arrive attenuated.  Final-gather rays fly through media too: one that scatters
at y reads the whole global volume map there (direct photons included: at y the map carries
y's direct light, as the surface global map does at a surface), one that reaches a surface
reads the global map at its attenuated throughput.  The throughput at x (or y) carries
sigma_s Tr / pdf and the map estimates int p L dw' (core.photons VolumeMap), so their product
is the vertex's in-scattered share of the pixel.
Emitting media inside meshes emit photons (core.media.VolumeEmitters: uniform in the volume
and on the sphere, by power with the lamps); light sampling has no such emitter, so their
light is split as follows.  Along camera rays the medium's emission is added as pt adds it
(core.media.MediumTracer.propagate).  At a surface vertex x the light that comes straight
from the medium is the emission along the gather rays' first segments (x's direct light of
the medium, in place of a light sample); after a delta bounce on a gather ray it is the
caustic map's (L_V S+ D photons), and the global map at y carries the medium's light at y.
At a medium vertex the photons of the emitting medium count as having scattered once (core.
photons.trace_photons ``emitted_in_volume``), so the camera's volume map holds their first
scattering, which no light sample stands in for.  The world's volume emission emits no
photons (core.integrators.make_integrator renders it with pt), nor pm without final gathering.

Subsurface scattering (core.subsurface, the path tracer's random walk).  A camera path whose
lobe choice picks a subsurface lobe walks inside the mesh, and its exit x is a terminal
vertex with a white Lambert BSDF (camera_walk ``terminal_walks``): direct light, caustics
and final gathering there read the light that enters the surface at x.  A gather ray that
reaches such a surface walks the same way and reads the global map at its exit, and photons
walk too (core.photons), so the light a glowing surface sends on is in the maps.
"""
from __future__ import annotations

import time

import numpy as np

from ..bsdf import BSDF
from ..photons import (PhotonBatch, PhotonMap, PrecomputedRadiance, VolumeBatch, VolumeMap, emit, open_sphere_fraction,
                       trace_photons)
from ..irradiance_cache import IrradianceCache, place_records
from ..projection import SpecularTargets
from ..visibility import CulledPhotonMap, VisibleCells
from .. import qmc
from ..qmc import PathSampler
from ..sampling import rng_for
from ..path_categories import SLOTS, PathCategories, lobe_split
from .camera_walk import walk
from ..budget import check_photon_budget, photon_pass_bytes
from .common import Integrator, next_event
from .. import media_kernels as MK
from .. import subsurface

GATHER_SPECULAR_DEPTH = 8
PHOTON_BATCH = 1 << 16     # photons traced between two stop polls (~1 s on 2 cores)
PROBE_PIXELS = 128 * 128


class PhotonMapper(Integrator):
    name = "pm"
    CHUNK = 1 << 14
    # Fresh maps and cache every pass; the visibility probe is seeded by the seed alone.
    independent_passes = True
    splits_light = True

    def __init__(self, scene, settings, stats, should_stop, ctx=None, effects=None):
        check_photon_budget(settings, scene)   # refuse before tracing, with the numbers
        super().__init__(scene, settings, stats, should_stop, ctx)
        R = self.ctx.radius
        auto = float(settings.max_radius) <= 0.0
        self.r_global = 0.1 * R if auto else float(settings.max_radius)
        self.r_caustic = 0.05 * R if auto else float(settings.max_radius)
        self.k = int(settings.photons_per_estimate)
        # Volume estimates use a third of the photons (at least 8): a sphere's radius grows as
        # k^(1/3), and the blur with it.  Spheres cut by a medium's boundary (a wall, the floor,
        # a null surface) count the open part of their volume only (volume_radiance); measured
        # on the fog-filled Cornell box (tests/core/test_media_photons) before that: -1.5 %
        # against pt with k = 50, -0.7 % with the radius shrunk to ~0.5x.
        self.k_volume = max(8, self.k // 3)
        possible = effects.on("caustics") if effects is not None else True   # analysis off: nothing skipped
        self.caustics = possible and int(settings.caustic_photons) > 0
        self.gather_rays = int(settings.final_gather_rays)
        # Irradiance cache for the diffuse lobe's final gather (core.irradiance_cache);
        # record radii between a few pixels' and a tenth of the scene's size.
        self.use_cache = bool(settings.irradiance_cache) and self.gather_rays > 0
        self.record_rays = max(4 * self.gather_rays, 64)
        self.cache_r_min = 0.005 * R
        self.cache_r_max = 0.2 * R
        # Visibility cells (core.visibility): caustic photons are stored only where a lookup
        # can find them; built by a sparse camera probe at the first pass, fixed after it.
        self.culling = bool(settings.visibility_culling)
        self.caustic_cells = None
        self._probed = False
        # Caustic photons aimed at the specular surfaces (core.projection).
        self.aim = None
        if self.caustics and settings.aim_caustic_photons:
            targets = SpecularTargets.from_scene(scene)
            self.aim = targets if targets.count else None
        # Without indirect light the global map feeds nothing: no global photons, no gathering.
        self.indirect = effects.on("indirect") if effects is not None else True
        # Participating media: volume photon maps (module docstring); the global photons feed
        # the medium's multiple scattering even without diffuse surfaces.
        self.media = self.ctx.media
        if self.media is not None and effects is not None:
            effects.enabled["volume_photons"] = ("photons stored where they scatter in media: volume radiance "
                                                 "estimate at the camera's medium vertices and the gather rays'")
        # Emitting media inside meshes emit photons (core.media.VolumeEmitters); their light
        # reaches the surfaces through the gather rays (their first segments' emission, then
        # the global map), which light sampling does not stand in for.
        self.volume_emitters = self.ctx.volume_emitters
        if self.volume_emitters is not None:
            self.indirect = True
            if effects is not None:
                effects.enabled["volume_emission_photons"] = ("photons emitted from the emitting media inside "
                                                              "meshes, by power with the other emitters")
        if effects is not None:
            if possible and not self.caustics:
                effects.enabled.pop("caustics", None)
                effects.skipped["caustics"] = "caustic_photons = 0"
            if not self.indirect:
                self.gather_rays = 0
                effects.skipped["final_gathering"] = "no indirect light: no global photons, no gather rays"
            elif self.gather_rays == 0:
                effects.skipped["final_gathering"] = "final_gather_rays = 0"
            else:
                effects.enabled["final_gathering"] = f"{self.gather_rays} gather rays per shading point"
            if self.culling:
                effects.enabled["visibility_culling"] = "caustic photons stored only near what the camera sees"
            else:
                effects.skipped["visibility_culling"] = "visibility_culling = off"
            stats.effects = effects.as_dict()

    # -- photon pass -----------------------------------------------------------------------
    def _trace(self, rng, count, caustic_only):
        """Surface photons (global, caustic) and, in media, the volume photons."""
        parts_g, parts_c, parts_v = [], [], []
        media = self.media is not None
        for lo in range(0, count, PHOTON_BATCH):
            self.poll()
            n = min(PHOTON_BATCH, count - lo)
            emitted = emit(self.ctx.lights, n, rng, n_total=count, aim=self.aim if caustic_only else None,
                           with_hidden=True, with_infinite=media, volumes=self.volume_emitters)
            o, d, flux, hidden = emitted[:4]
            g, c = trace_photons(self.ctx, o, d, flux, rng, int(self.settings.photon_max_depth),
                                 caustic_only=caustic_only, hidden=hidden, volume=parts_v if media else None,
                                 infinite=emitted[4] if media else None,
                                 emitted_in_volume=emitted[5] if self.volume_emitters is not None else None)
            parts_g.append(g)
            parts_c.append(c)
        return PhotonBatch.concat(parts_g), PhotonBatch.concat(parts_c), VolumeBatch.concat(parts_v)

    def pass_bytes(self) -> int:
        return photon_pass_bytes(self.settings, self.scene.materials, self.scene.media)[0]

    def shared_state(self) -> dict:
        """The visibility cells pass 0 probed (the probe is seeded by the seed alone, and the
        cells stay as probed: core.visibility), so a worker skips the probe."""
        return {"caustic_cells": self.caustic_cells, "_probed": self._probed}

    def probe_visibility(self):
        """Visibility cells from a sparse camera pass (about PROBE_PIXELS pixels on a
        regular grid): caustic cells around its terminal vertices, a search radius wide,
        far coarser than the probe's spacing on the surfaces (the global map is not culled:
        see core.visibility)."""
        t0 = time.perf_counter()
        cam = self.ctx.camera
        w, h = cam.region_width, cam.region_height
        stride = max(1, int(np.ceil(np.sqrt(w * h / PROBE_PIXELS))))
        ys, xs = np.mgrid[0:h:stride, 0:w:stride]
        pixels = (ys * w + xs).ravel().astype(np.int64)
        rng = rng_for(self.settings.seed, 0, 7)
        self.caustic_cells = VisibleCells(self.r_caustic, reach=1) if self.caustics else None
        if self.caustic_cells is None:
            return

        def on_terminal(nd, p, ng, scale, rows, depth, stack=None, walk_exit=False):
            self.caustic_cells.add(p)

        for lo in range(0, len(pixels), self.CHUNK):
            self.poll()
            walk(self.ctx, self.settings, pixels[lo:lo + self.CHUNK], rng, on_terminal, terminal_walks=True)
        self.stats.add_time("visibility_probe", time.perf_counter() - t0)

    def build_maps(self, pass_index):
        st = self.stats
        if self.culling and not self._probed:
            self._probed = True
            self.probe_visibility()
        rng = rng_for(self.settings.seed, pass_index, 1)
        t0 = time.perf_counter()
        wanted = (self.indirect and self.gather_rays > 0) or (self.media is not None and int(self.settings.max_depth) > 0)
        n_global = int(self.settings.global_photons) if wanted else 0
        global_batch, _, global_volume = self._trace(rng, n_global, caustic_only=False)
        caustic_batch = PhotonBatch.concat([])
        caustic_volume = VolumeBatch.concat([])
        if self.caustics:
            _, caustic_batch, caustic_volume = self._trace(rng, int(self.settings.caustic_photons), caustic_only=True)
        if not (self.indirect and self.gather_rays > 0):
            global_batch = PhotonBatch.concat([])     # traced for the volume maps only
        t1 = time.perf_counter()
        st.add_time("photon_tracing", t1 - t0)
        gmap = PhotonMap(global_batch, poll=self.poll)
        if self.caustic_cells is not None and len(caustic_batch):
            cmap = CulledPhotonMap(caustic_batch, self.caustic_cells, poll=self.poll)
            st.count("photons_culled_caustic", cmap.culled)
            stored_caustic = cmap.stored
        else:
            cmap = PhotonMap(caustic_batch, poll=self.poll)
            stored_caustic = cmap.count
        self.poll()
        pre = None
        if self.settings.precompute_radiance:
            pre = PrecomputedRadiance(gmap, global_batch, self.scene.materials, self.k, self.r_global,
                                      poll=self.poll)
        volume = self.volume_maps(global_volume, caustic_volume) if self.media is not None else None
        st.add_time("tree_build", time.perf_counter() - t1)
        st.count("photons_emitted_global", n_global)
        st.count("photons_stored_global", gmap.count)
        st.count("photons_emitted_caustic", int(self.settings.caustic_photons) if self.caustics else 0)
        st.count("photons_stored_caustic", stored_caustic)
        st.counters["caustic_aim_targets"] = self.aim.count if self.aim is not None else 0
        st.counters["bytes_per_photon"] = int(round(gmap.bytes_per_photon))
        if volume is not None:
            st.count("photons_stored_volume", len(global_volume))
            st.count("photons_stored_volume_caustic", len(caustic_volume))
        return gmap, cmap, pre, volume

    def volume_maps(self, global_volume: VolumeBatch, caustic_volume: VolumeBatch) -> dict:
        """The volume photon maps (module docstring): ``camera``, the (map, radius) pairs a
        camera path's medium vertex reads (everything but direct light: the caustic map's
        L S+ V photons and the global photons that scattered before and are not L S+ V, or
        without caustic photons all the global ones that scattered before), ``gather`` the
        pairs a final-gather ray's medium vertex reads (every global volume photon).  The
        global photons are split into two maps, not copied: "other" (read by both) and the
        rest (direct, and L S+ V where the caustic map stands in for them at the camera); a
        sum of the two maps' estimates estimates the whole."""
        b = global_volume.bounces
        other = (b > 0) & ~global_volume.specular if self.caustics else b > 0
        other_map = (VolumeMap(global_volume.subset(other), poll=self.poll), self.r_global)
        rest_map = (VolumeMap(global_volume.subset(~other), poll=self.poll), self.r_global)
        camera = [other_map]
        if self.caustics:
            camera.append((VolumeMap(caustic_volume, poll=self.poll), self.r_caustic))
        return {"camera": camera, "gather": [other_map, rest_map]}

    def volume_radiance(self, pairs, x, d, g, rng) -> np.ndarray:
        """Sum of the volume estimates of (map, radius) pairs at medium points x, each over the
        share of its sphere the medium fills (core.photons.open_sphere_fraction)."""
        out = np.zeros((len(x), 3))

        def open_fraction(points, radius):
            return open_sphere_fraction(self.ctx.accel, points, radius, rng)

        for vmap, radius in pairs:
            if vmap.count:
                out += vmap.radiance(x, d, g, self.k_volume, radius, min_photons=4, open_fraction=open_fraction)
        return out

    # -- camera pass -----------------------------------------------------------------------
    def render_pass(self, pass_index: int, film) -> None:
        maps = self.build_maps(pass_index)
        t0 = time.perf_counter()
        rng = rng_for(self.settings.seed, pass_index, 0)
        spp = int(self.settings.samples_per_pass)
        pixels = np.repeat(np.arange(self.npix, dtype=np.int64), spp)
        sample = np.arange(len(pixels), dtype=np.int64) % spp
        # One cache per pass: fresh records every pass, so its interpolation error is
        # averaged over the passes like the rest of the noise.
        cache = IrradianceCache(self.settings.cache_accuracy, self.cache_r_min, self.cache_r_max) \
            if self.use_cache else None
        if cache is not None:
            # Chunks of pixels in scanline order would each place their own records, and the
            # interpolation error would change from chunk to chunk: bands 32 rows high.  In a
            # random order the first chunk's records spread over the whole image.
            order = np.random.default_rng([int(self.settings.seed), pass_index, 5]).permutation(len(pixels))
            pixels, sample = pixels[order], sample[order]
        for lo in range(0, len(pixels), self.CHUNK):
            self.poll()
            chunk = pixels[lo:lo + self.CHUNK]
            sampler = PathSampler.for_pass(chunk, sample[lo:lo + self.CHUNK], pass_index, spp, self.settings)
            if film.light_passes:
                categories = PathCategories(len(chunk))
                film.add_samples(chunk, *categories.finish(self.trace(chunk, rng, *maps, cache=cache,
                                                                      categories=categories, sampler=sampler),
                                                           film.light_passes))
            else:
                film.add_samples(chunk, self.trace(chunk, rng, *maps, cache=cache, sampler=sampler))
        self.stats.add_time("gathering", time.perf_counter() - t0)
        if cache is not None:
            self.stats.count("irradiance_cache_records", cache.count)
        cmap = maps[1]
        if isinstance(cmap, CulledPhotonMap):
            self.stats.count("visibility_misses_caustic", cmap.misses)
            if cmap.non_finite:
                self.stats.count("visibility_non_finite_points", cmap.non_finite)
        self.stats.counters["rays"] = self.ctx.accel.rays_traced

    def trace(self, pixels, rng, gmap, cmap, pre, volume=None, cache=None, categories=None, sampler=None):
        """The radiance of one camera path per pixel entry; with ``categories``
        (core.path_categories, the lighting passes) its rows are the categories' slots,
        and the terminal vertices at the first hit estimate per lobe.  ``volume``: the
        volume maps (volume_maps), in scenes with media.  ``sampler`` (core.qmc.PathSampler
        of these paths): the camera walk's numbers, the terminal vertices' light samples
        (light_samples each) and the final-gather rays' first directions (without the
        irradiance cache) are its scrambled Sobol points."""
        out = [None]

        def terminal(nd, p, ng, scale, rows, depth, stack=None, walk_exit=False):
            # A walk's exit (walk_exit) needs nothing of its own here: nd is its BSDF.
            m = len(p)
            lobes = categories is not None and depth == 0
            shape = (m, 3, 3) if lobes else (m, 3)
            direct = np.zeros((3 * m, 3) if lobes else (m, 3))
            idx = np.arange(m)
            samples = int(self.settings.light_samples)
            u_light = sampler.many(depth, qmc.LIGHT, rows, samples) if sampler is not None else None
            next_event(self.ctx, nd, p, ng, np.ones((m, 3)), 3 * idx if lobes else idx, direct, rng, mis=False,
                       samples=samples, lobes=(0, 1, 2) if lobes else None, stack=stack, u_light=u_light)
            direct = direct.reshape(shape)
            caustic = np.zeros(shape)
            if self.caustics and cmap.count:
                caustic = cmap.radiance(nd, p, self.k, self.r_caustic, min_photons=4, cone_filter=1.0, lobes=lobes)
            gathered = np.zeros(shape)
            if self.gather_rays > 0 and (gmap.count or volume is not None):
                if cache is not None:
                    gathered = self.cached_gather(nd, p, ng, rng, gmap, pre, cache, lobes=lobes, volume=volume,
                                                  stack=stack)
                else:
                    u_first = sampler.many(depth, qmc.GATHER, rows, self.gather_rays) if sampler is not None else None
                    gathered = self.final_gather(nd, p, ng, rng, gmap, pre, lobes=lobes, volume=volume,
                                                 stack=stack, u_first=u_first)[0]
            if categories is not None:
                categories.add_terminal(out[0], rows, depth == 0, scale, direct, gathered, caustic)
            else:
                np.add.at(out[0], rows, scale * (direct + caustic + gathered))

        def in_medium(d, g, x, beta, rows, stack):
            # The medium vertex's direct light was the walk's light sample; the rest is the
            # volume maps' (module docstring).
            np.add.at(out[0], rows, beta * self.volume_radiance(volume["camera"], x, d, g, rng))

        out[0] = np.zeros((len(pixels) * (1 if categories is None else SLOTS), 3))
        radiance = walk(self.ctx, self.settings, pixels, rng, terminal, categories=categories,
                        on_medium=in_medium if volume is not None else None, terminal_walks=True, sampler=sampler)
        return radiance + out[0]

    def gather_paths(self, bsdf, p, ng, rng, rays, lobes=False, stack=None, emission_out=None, u_first=None):
        """Gather rays (``rays`` per point) sampled from ``bsdf``, followed through delta
        bounces to their first non-delta hit.  Yields per bounce (owner and distance of the
        rays that hit, then for those stopping at a non-delta surface: owner, throughput
        f cos / pdf, position and BSDF there, and with ``lobes`` the lobe split of each one's
        first direction, core.path_categories.lobe_split, else None; last, in media, the
        rays that scattered in a medium: (owner, throughput, position, direction, anisotropy),
        else None; and whether the stopping rays are subsurface walks' exits, yielded after
        their bounce with no hits of their own).  ``stack``: the points' medium stacks, in
        scenes with media; ``emission_out`` (per point, as final_gather's sum; scenes with
        emitting media) receives the volume emission along the rays' first segments.
        ``u_first`` (one row per ray, each point's rays consecutive): the numbers of the rays'
        first directions, instead of drawing them from ``rng``."""
        ctx = self.ctx
        media = ctx.media if stack is not None else None
        mats = self.scene.materials
        walks = subsurface.has_subsurface(mats) and subsurface.available()
        rows = np.repeat(np.arange(len(p)), rays)
        sub = bsdf.view(rows)
        wi, weight, _, _ = sub.sample(rng.random((len(rows), 3)) if u_first is None else u_first)
        ok = np.any(weight > 0, axis=1)
        owner, beta, d = rows[ok], weight[ok], wi[ok]
        split = lobe_split(sub.view(ok), d) if lobes else None
        o = ctx.accel.spawn(p[owner], ng[owner], d)
        if media is not None:
            ray_stack = stack[owner]
            kept = np.nonzero(ok)[0]
            media.cross_bounces(ray_stack, np.arange(len(owner)), sub.mat[kept], ng[owner], sub.wo[kept], d)
            no_emission = np.zeros((1, 3))      # gather rays collect no surface emission (module docstring)
        for bounce in range(GATHER_SPECULAR_DEPTH):
            if len(owner) == 0:
                break
            hits = ctx.accel.intersect(o, d)
            scattered = None
            if media is not None:
                if bounce == 0 and emission_out is not None:
                    # The volume emission along the first segment is the light x receives
                    # from emitting media directly (module docstring); after a delta bounce
                    # it is the caustic map's.
                    emitted = np.zeros((len(o), 3))
                    prop = media.propagate(o, d, np.inf, hits, ray_stack, beta, np.arange(len(o), dtype=np.int64),
                                           emitted, rng)
                    np.add.at(emission_out, owner, split * emitted[:, None, :] if lobes else emitted)
                else:
                    prop = media.propagate(o, d, np.inf, hits, ray_stack, beta, np.zeros(len(o), np.int64),
                                           no_emission, rng)
                hits, beta = prop.hits, prop.beta
                m = np.nonzero(prop.scattered)[0]
                if len(m):
                    scattered = (owner[m], beta[m], o[m] + d[m] * hits.t[m, None], d[m], prop.phase_g[m])
                hit_or_scatter = np.nonzero(hits.hit | prop.scattered)[0]
            h = np.nonzero(hits.hit)[0]
            near = h if media is None else hit_or_scatter
            hit_owner, hit_t = owner[near], hits.t[near]
            owner, beta, d = owner[h], beta[h], d[h]
            if media is not None:
                ray_stack = ray_stack[h]
            split = split[h] if lobes else None
            y, ny, nsy, maty, uvy = ctx.surface(hits.prim[h], hits.u[h], hits.v[h], with_uv=True)
            by = BSDF(mats, maty, -d, ny, nsy, uvy)
            if walks:
                by, q_subsurface, entry_weight = subsurface.split(by, mats)
            u = rng.random((len(h), 3))
            wi, weight, _, delta = by.sample(u)
            # Gather rays reaching a non-delta surface read the global map there; through a
            # delta lobe, or rough glass, they continue (a specular chain inside the gather).
            # Those whose lobe choice picks a subsurface lobe walk and read the map at their
            # exits (white Lambert BSDFs: the map itself, not the precomputed diffuse values).
            stop = ~delta & ~by.rough_glass_only
            entering = subsurface.entering(q_subsurface, u[:, 0]) if walks else np.zeros(0, np.int64)
            stop[entering] = False
            weight[entering] = 0.0
            s = np.nonzero(stop)[0]
            yield (hit_owner, hit_t, owner[s], beta[s], y[s], by if len(s) == len(h) else by.view(s),
                   split[s] if lobes else None, scattered, False)
            if len(entering):
                exits = subsurface.walk(ctx.accel, mats, by.view(entering), y[entering],
                                        beta[entering] * entry_weight[entering], rng)
                if len(exits):
                    rows_x = entering[exits.rows]
                    yield (rows_x[:0], hits.t[:0], owner[rows_x], exits.throughput, exits.p, exits.bsdf,
                           split[rows_x] if lobes else None, None, True)
            c = np.nonzero(~stop & np.any(weight > 0, axis=1))[0]
            if media is not None:
                ray_stack = ray_stack[c]
                media.cross_bounces(ray_stack, np.arange(len(c)), maty[c], ny[c], -d[c], wi[c])
            owner, beta, d = owner[c], beta[c] * weight[c], wi[c]
            split = split[c] if lobes else None
            o = ctx.accel.spawn(y[c], ny[c], d)

    def final_gather(self, bsdf, p, ng, rng, gmap, pre, rays=None, lobes=False, volume=None, stack=None,
                     u_first=None):
        """Mean over the gather rays (``rays`` per point, default final_gather_rays) of
        f cos / pdf * L_global(y) ((m, 3 lobes, 3) with ``lobes``: split by the lobes of each
        ray's direction), and the harmonic mean distance of the rays' first hits (inf where
        none hit; the irradiance cache's record radius).  In media (``volume``, the volume
        maps, and ``stack``, the points' medium stacks) rays that scatter in a medium at y
        read the global volume map there (module docstring).  ``u_first``: the rays' first
        numbers (gather_paths)."""
        rays = np.broadcast_to(np.asarray(self.gather_rays if rays is None else rays, np.int64), (len(p),))
        out = np.zeros((len(p), 3, 3) if lobes else (len(p), 3))
        walkers = subsurface.walked_materials(self.scene.materials)
        inverse_distance = np.zeros(len(p))
        for bounce, (hit_owner, hit_t, owner, beta, y, by, split, scattered, exits) in enumerate(
                self.gather_paths(bsdf, p, ng, rng, rays, lobes, stack=stack if volume is not None else None,
                                  emission_out=out if volume is not None and self.volume_emitters is not None
                                  else None, u_first=u_first)):
            if bounce == 0:
                np.add.at(inverse_distance, hit_owner, 1.0 / np.maximum(hit_t, 1e-300))
            if scattered is not None:
                m_owner, m_beta, m_y, m_d, m_g = scattered
                L = self.volume_radiance(volume["gather"], m_y, m_d, m_g, rng)
                np.add.at(out, m_owner, m_beta * L)     # lighting passes are not split in media
            if len(owner) == 0 or gmap.count == 0:
                continue
            if pre is not None and not exits:
                # Precomputed values are diffuse reflection only, of the whole diffuse base:
                # translucent surfaces, those whose subsurface share walks (gather_paths), and
                # points no precomputed disc reaches, read the photon map itself.
                L, ok = pre.lookup(y, by.ng, self.r_global)
                miss = np.nonzero(~ok | (by.w_translucent > 0.0) | walkers[by.mat])[0]
                if len(miss):
                    L[miss] = gmap.radiance(by.view(miss), y[miss], self.k, self.r_global, min_photons=4)
            else:
                L = gmap.radiance(by, y, self.k, self.r_global, min_photons=4)
            # One-sample lobe choice at y: the non-delta part was chosen with P_nd.
            _, p_nd = by.nondelta()
            value = beta * (L / np.where(p_nd > 0, p_nd, 1.0)[:, None])
            np.add.at(out, owner, split * value[:, None, :] if lobes else value)
        n_rays = np.maximum(rays, 1)
        harmonic = np.where(inverse_distance > 0, rays / np.where(inverse_distance > 0, inverse_distance, 1.0), np.inf)
        return out / n_rays.reshape((-1,) + (1,) * (out.ndim - 1)), harmonic

    def cached_gather(self, nd, p, ng, rng, gmap, pre, cache, lobes=False, volume=None, stack=None):
        """Final gathering with the diffuse lobe from the irradiance cache: diffuse_color(x)
        times the interpolated E of core.irradiance_cache, plus the other non-delta lobes
        (glossy) by gather rays sampled from them alone, in proportion to their share
        ((m, 3 lobes, 3) with ``lobes``: the cache's share is the diffuse lobe's)."""
        out = np.zeros((len(p), 3, 3) if lobes else (len(p), 3))
        has_diffuse = nd.p[:, 0] > 0.0
        d = np.nonzero(has_diffuse)[0]
        if len(d):
            white = nd.view(d).diffuse_only()     # the other lobes are the gather rays' (below)

            def gather(rows):
                return self.final_gather(white.view(rows), p[d][rows], ng[d][rows], rng, gmap, pre,
                                         rays=self.record_rays, volume=volume,
                                         stack=stack[d][rows] if stack is not None else None)

            e = place_records(cache, p[d], white.ns, white.mat, gather, rng)
            if lobes:
                out[d, 0] = nd.diffuse_color[d] * e
            else:
                out[d] = nd.diffuse_color[d] * e
        others = 1.0 - nd.p[:, 0]
        g = np.nonzero(others > 0.0)[0]
        if len(g):
            rest = nd.view(g).without_diffuse()
            rays = np.maximum(1, np.ceil(self.gather_rays * others[g])).astype(np.int64)
            out[g] += self.final_gather(rest, p[g], ng[g], rng, gmap, pre, rays=rays, lobes=lobes, volume=volume,
                                        stack=stack[g] if stack is not None else None)[0]
        return out
