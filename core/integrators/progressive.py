"""Progressive photon mapping: PPM, stochastic PPM and the global-radius variant.

All three share the camera walk (specular recursion, glossy continuation) up to a
*visible point* per pixel, where direct light is sampled (photons are not stored at their
first hit), and photon passes of ``photons_per_pass`` photons whose flux is Phi_e / p_e
(normalised by the photons emitted so far, N_e).

ppm  (Hachisuka, Ogaki, Jensen 2008): visible points from one camera pass, kept for ever;
     each keeps radius R, photon count N and flux tau; after a photon pass that put M
     photons (flux Phi_M, weighted by f at the point) inside R:
         N' = N + alpha M,   R' = R sqrt((N + alpha M) / (N + M)),   tau' = (tau + Phi_M) R'^2 / R^2
     and the point reads L = tau / (N_e pi R^2) (plus its sampled direct light).  That camera
     pass traces ``samples_per_pass`` paths per pixel (the paper's hit points, several per
     pixel): each visible point keeps its own statistics, and the pixel reads their average
     (its camera paths', e.g. its subsurface walks', noise falls with their number, never with
     the passes).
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

Participating media (core.media; Knaus & Zwicker 2011, pbrt-v4's SPPM visible
points, SmallUPBP's point-point "PP3D" estimator).  A camera path ends at its first medium
vertex as pm's does (camera_walk ``on_medium``: distance sampling; the vertex's light sample,
transmittance-weighted and MIS-combined with the equiangular one, is the walk's), which
becomes a *medium visible point* (MediumPoints) beside the surface ones.  Photons fly through
the media and are stored where they scatter (core.photons volume photons, Phi' / sigma_s;
their first scattering is not stored, as their first surface hit is not: direct light is the
light samples'), and a medium visible point gathers the volume photons inside its sphere:
    L_i(x, w) ~= sum_p p_HG(w . w_p) (Phi'_p / sigma_s) / (N_e (4/3) pi R^3),
the phase function in place of the BSDF and the sphere's volume in place of the disc's
area (the same estimate as pm's VolumeMap.radiance, by range search instead of k-NN).  ppm
and sppm keep a second set of statistics per pixel for the medium points (N_v, tau_v, R_v;
a pixel's surface and medium estimates are two terms of its sum: each pass's visible point
feeds the one of its kind) and reduce the radius in 3D: with M photons found inside R the
count of a sphere of the same density is N + alpha M in R'^3 = R^3 (N + alpha M) / (N + M),
tau' = (tau + Phi_M) (R' / R)^3 (Hachisuka's derivation with the sphere's volume for the
disc's area; Knaus & Zwicker 2011, extended to media: a d-dimensional kernel's variance goes as
r^-d, so the schedule that makes each pass's variance grow by (i + 1) / (i + alpha) is
r_{i+1}^d = r_i^d (i + alpha) / (i + 1), d = 3 for point queries in a volume).  pppm uses
that global schedule in 3D: r_v,i^3 = r_v,1^3 Gamma(i + alpha) / (Gamma(1 + alpha) Gamma(i + 1)),
as SmallUPBP's PP3D radius r_0 i^((alpha - 1) / 3).  The medium points' initial radius is
probed as the surfaces' (the median distance to the 8th nearest volume photon), on its own.
Emitting media inside meshes emit photons (core.media.VolumeEmitters: uniform in the volume
and on the sphere, chosen by power with the lamps).  No light sample reaches such an emitter,
so those photons are stored from their first interaction on, surface or medium
(core.photons.trace_photons ``emitted_in_volume``), and the visible points' light samples keep
the other emitters' direct light; the volume emission a camera ray passes through is added
along it (core.media.MediumTracer.propagate) and is no photon's.

Subsurface scattering (core.subsurface), as in pm: a camera path whose lobe choice picks a
subsurface lobe random-walks inside the mesh (camera_walk ``terminal_walks``), and where it
leaves the surface is its visible point (``walk_exit``), with a white Lambert BSDF there:
its light samples and the photons it gathers are the light that enters the surface at the
exit.  The other visible points on such a material keep the BSDF without the subsurface lobe
(core.subsurface.split: the diffuse base keeps 1 - weight, the walks carry the rest), and the
photons walk too (core.photons), so the light the surface sends on is in every pass's photons.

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

from ..bsdf import BSDF
from ..kdtree import cKDTree
from .. import qmc
from ..photons import PhotonBatch, VolumeBatch, emit, open_sphere_fraction, trace_photons
from ..rangesearch import pairs_within
from ..sampling import dot, rng_for
from ..path_categories import BEFORE_D, NOT_CAUSTIC, SLOTS, PathCategories, lobe_split, settled_passes
from .camera_walk import walk
from .. import media_kernels as MK
from .. import path_kernels as PK
from .. import subsurface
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
    # before it specular; core.path_categories).  Both for the lighting passes.  walk_exit:
    # the point is where a subsurface walk left the surface (module docstring); its BSDF is
    # white Lambert, its mat and uv are not the surface's.
    # depth: the camera vertex's index on its path (0: the first hit), its sampler queries'.
    FIELDS = ("pixel", "p", "wo", "ng", "ns", "mat", "beta", "uv", "first", "first_d", "walk_exit", "depth")
    # In scenes with media each point also keeps its medium stack (its light samples are
    # attenuated through the media), ``stack``, else None.
    OPTIONAL = ("stack",)

    def __init__(self, parts=None):
        parts = parts or []
        for f in self.FIELDS:
            setattr(self, f, _joined([q[f] for q in parts]) if parts else np.zeros((0,)))
        for f in self.OPTIONAL:
            setattr(self, f, np.concatenate([q[f] for q in parts]) if parts and f in parts[0] else None)

    def __len__(self):
        return len(self.pixel)

    def bsdf(self, materials, rows=None):
        """The BSDFs the camera walk handed over at these points (their non-delta lobes): a
        walk's exit's white Lambert one (core.subsurface.exit_bsdf, its wo the direction the
        walk left along), elsewhere the surface's."""
        rows = np.arange(len(self)) if rows is None else rows
        exits = self.walk_exit[rows]
        if not np.any(exits):
            return self._surface_bsdf(materials, rows)
        on_surface, exit_rows = np.nonzero(~exits)[0], np.nonzero(exits)[0]
        e = rows[exit_rows]
        return BSDF.merged([self._surface_bsdf(materials, rows[on_surface]),
                            subsurface.exit_bsdf(self.wo[e], self.ng[e], self.ns[e])], [on_surface, exit_rows])

    def _surface_bsdf(self, materials, rows):
        """The surface's BSDF at points that are no walk's exit, without the subsurface lobe
        where the material walks (core.subsurface.split, as the camera walk's lobe choice
        had it: the walks carry that share, the diffuse base keeps 1 - weight)."""
        mat = self.mat[rows]
        b = BSDF(materials, mat, self.wo[rows], self.ng[rows], self.ns[rows], self.uv[rows])
        if np.any(subsurface.walked_materials(materials)[mat]):
            b = subsurface.split(b, materials)[0]
        return b.nondelta()[0]


def _joined(arrays):
    """The arrays one after another; 2-D ones narrower than the widest padded with zero
    columns (the texture coordinates of a walk's exit, (N,2), among surface points whose
    surface attributes may be wider: the exit's BSDF reads none)."""
    if arrays[0].ndim == 2:
        width = max(a.shape[1] for a in arrays)
        arrays = [a if a.shape[1] == width else np.pad(a, ((0, 0), (0, width - a.shape[1]))) for a in arrays]
    return np.concatenate(arrays)


class MediumPoints:
    """Medium visible points of one pass (module docstring): the camera paths' first medium
    vertices, where they end: position, the propagation direction that reached it, the phase
    function's anisotropy there and the throughput (sigma_s Tr / pdf included)."""

    FIELDS = ("pixel", "p", "d", "g", "beta")

    def __init__(self, parts=None):
        parts = parts or []
        for f in self.FIELDS:
            setattr(self, f, np.concatenate([q[f] for q in parts]) if parts else np.zeros((0,)))
        self.p = self.p.reshape(-1, 3)

    def __len__(self):
        return len(self.pixel)


def sphere_volume(r):
    return 4.0 / 3.0 * np.pi * np.asarray(r, np.float64) ** 3


class ProgressivePhotonMapper(Integrator):
    CHUNK = CAMERA_CHUNK
    splits_light = True

    def __init__(self, scene, settings, stats, should_stop, mode="sppm", ctx=None, effects=None):
        assert mode in ("ppm", "sppm", "pppm")
        super().__init__(scene, settings, stats, should_stop, ctx)
        # Participating media: medium visible points and volume photons (module docstring).
        self.media = self.ctx.media
        if self.media is not None and effects is not None:
            effects.enabled["volume_photons"] = ("photons stored where they scatter in media: gathered inside "
                                                 "the spheres of the camera paths' medium visible points")
            # Emitting media inside meshes emit photons (core.media.VolumeEmitters), stored
            # from their first interaction on (module docstring).
            if self.ctx.volume_emitters is not None:
                effects.enabled["volume_emission_photons"] = ("photons emitted from the emitting media inside "
                                                              "meshes, by power with the other emitters")
            stats.effects = effects.as_dict()
        self.volume_emitters = self.ctx.volume_emitters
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
        # ppm's visible points per pixel (module docstring); sppm and pppm trace one camera
        # path per pixel and pass.  Their statistics are kept per point: row r of the
        # per-point arrays is pixel r // per_pixel's.
        self.per_pixel = max(1, int(settings.samples_per_pass)) if mode == "ppm" else 1
        self.npoints = self.npix * self.per_pixel
        self.point_pixel = np.arange(self.npoints, dtype=np.int64) // self.per_pixel
        self.N = np.zeros(self.npoints)
        self.tau = np.zeros((self.npoints, 3))
        self.R = None
        self.emitted = 0
        self.r1 = None
        # The medium visible points' statistics per pixel (ppm: per point; module docstring), in media only.
        self.Nv = np.zeros(self.npoints)
        self.tau_v = np.zeros((self.npoints, 3))
        self.Rv = None
        self.r1_volume = None
        self.fixed = None          # ppm: the visible points and walk radiance of pass 0
        self.tau_light = None      # ppm, sppm: tau per lighting-pass slot (core.path_categories)
        # Radii never shrink below what float32 positions resolve (relative to the scene),
        # so pi R^2 cannot underflow and tau / (N_e pi R^2) stays finite.
        self.r_floor = 1e-6 * self.ctx.radius

    def shared_state(self) -> dict:
        """pppm: the probed initial radius (a worker would probe the same, at a cost)."""
        if self.mode != "pppm" or self.r1 is None:
            return {}
        return {"r1": self.r1, "r1_volume": self.r1_volume}

    # -- pieces ---------------------------------------------------------------------------------
    def _sampler(self, points: np.ndarray, pass_index: int) -> qmc.PathSampler:
        """The sample vectors of these point rows' camera paths in pass ``pass_index``: a
        pixel's per_pixel points are consecutive samples of its Sobol set (core.qmc)."""
        return qmc.PathSampler.for_pass(self.point_pixel[points], points % self.per_pixel, pass_index,
                                        self.per_pixel, self.settings)

    def _camera_pass(self, *stream, lobes=False, pass_index=None):
        """Visible points for every pixel (one camera sample each; ppm: ``per_pixel``, the
        points' ``pixel`` the row of the per-point statistics, point_pixel maps it to the
        film's) and the radiance the walk gathered on the way (emission, glossy vertices),
        per point.  Chunks of points run on the integrator's threads, each with its own
        random stream rng_for(seed, *stream, chunk).
        With ``lobes`` (the lighting passes) the radiance is in core.path_categories' slots
        and the image's PathCategories comes third (else None).  Fourth come the medium
        visible points (MediumPoints; none without media): the paths that ended in a medium.
        With ``pass_index`` the paths take that pass's sample vectors (core.qmc, as the path
        tracer's); without (the radius probe) every number comes from the stream."""
        slots = SLOTS if lobes else 1
        radiance = np.zeros((self.npoints * slots, 3))
        image = PathCategories(self.npoints) if lobes else None
        starts = range(0, self.npoints, self.CHUNK)

        def camera_chunk(index):
            self.poll()
            lo = starts[index]
            pixels = np.arange(lo, min(lo + self.CHUNK, self.npoints), dtype=np.int64)
            parts, medium_parts = [], []
            categories = PathCategories(len(pixels)) if lobes else None

            def terminal(nd, p, ng, beta, rows, depth, stack=None, walk_exit=False):
                first_d = categories.state[rows] == BEFORE_D if lobes else np.zeros(len(rows), bool)
                part = dict(pixel=pixels[rows], p=p, wo=nd.wo, ng=nd.ng, ns=nd.ns, mat=nd.mat, beta=beta,
                            uv=nd.uv, first=np.full(len(rows), depth == 0), first_d=first_d,
                            walk_exit=np.full(len(rows), walk_exit), depth=np.full(len(rows), depth, np.int64))
                if stack is not None:
                    part["stack"] = stack
                parts.append(part)

            def in_medium(d, g, x, beta, rows, stack):
                medium_parts.append(dict(pixel=pixels[rows], p=x, d=d, g=g, beta=beta))

            rng = rng_for(self.settings.seed, *stream, index)
            sampler = self._sampler(pixels, pass_index) if pass_index is not None else None
            walked = walk(self.ctx, self.settings, self.point_pixel[pixels], rng, terminal, categories=categories,
                          on_medium=in_medium if self.media is not None else None, terminal_walks=True,
                          sampler=sampler)
            return (parts, medium_parts), walked, categories

        parts, medium_parts = [], []
        for index, ((chunk_parts, chunk_medium), walked, categories) in enumerate(
                self.parallel_map(camera_chunk, range(len(starts)))):
            parts.extend(chunk_parts)
            medium_parts.extend(chunk_medium)
            lo = starts[index]
            radiance[lo * slots:lo * slots + len(walked)] = walked
            if lobes:
                image.split[lo:lo + categories.n] = categories.split
                image.albedo[lo:lo + categories.n] = categories.albedo
        vps = VisiblePoints(parts)
        if lobes:
            image.state[:] = NOT_CAUSTIC
            image.state[vps.pixel] = np.where(vps.first_d, BEFORE_D, NOT_CAUSTIC)
        return vps, radiance, image, MediumPoints(medium_parts)

    def _direct(self, vps, pass_index, lobes=False):
        """Direct light at the visible points (light sampling, weight 1: photons skip it),
        chunks of them on the integrator's threads.  The light samples are each point's
        light query of pass ``pass_index`` at its depth (core.qmc; ppm's fixed points take a
        new sample of it every pass), the rest draws from rng_for(seed, pass_index, 2, chunk).
        Per point row (npoints, 3); with ``lobes`` per visible point and lobe, without its
        throughput (len(vps), 3 lobes, 3), for PathCategories.add_terminal."""
        out = np.zeros((len(vps), 3, 3) if lobes else (self.npoints, 3))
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
            sampler = self._sampler(vps.pixel[rows], pass_index)
            u_light = np.empty((len(rows), 3))
            for depth in np.unique(vps.depth[rows]):
                at = np.nonzero(vps.depth[rows] == depth)[0]
                u_light[at] = sampler.bounce(int(depth), qmc.LIGHT, at, 3)
            next_event(self.ctx, nd, vps.p[rows], vps.ng[rows], beta, 3 * own if lobes else own, local,
                       rng_for(self.settings.seed, pass_index, 2, index), mis=False, lobes=(0, 1, 2) if lobes else None,
                       stack=vps.stack[rows] if vps.stack is not None else None, u_light=u_light)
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
        stored photons (first hits not stored), flux Phi_e / p_e: (surface photons, with
        ``caustic`` (the lighting passes) a bool per photon, True for those that came L S+ D,
        else None, and in media the volume photons (VolumeBatch; their first scattering not
        stored either), else None)."""
        n = self.photons_per_pass
        count = max(1, -(-n // PHOTON_BATCH))
        sizes = [n // count + (1 if b < n % count else 0) for b in range(count)]

        def photon_batch(b):
            self.poll()
            rng = rng_for(self.settings.seed, *stream, b)
            media = self.media is not None
            volumes = self.volume_emitters
            emitted = emit(self.ctx.lights, sizes[b], rng, n_total=1, with_hidden=True, with_infinite=media,
                           volumes=volumes)
            o, d, flux, hidden = emitted[:4]
            volume = [] if media else None
            g, c = trace_photons(self.ctx, o, d, flux, rng, int(self.settings.photon_max_depth), skip_direct=True,
                                 hidden=hidden, flag_caustic=caustic, volume=volume,
                                 infinite=emitted[4] if media else None,
                                 emitted_in_volume=emitted[5] if volumes is not None else None)
            return g, c if caustic else None, VolumeBatch.concat(volume) if media else None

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
        # Photons from behind count only where the surface lets light through diffusely (a
        # walk's exit reflects only: its mat is not the surface's).
        front = (dot(w_in, vps.ng[qi]) > 0.0) | (translucent_rows(self.scene.materials, vps.mat[qi])
                                                 & ~vps.walk_exit[qi])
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

    def _gather_volume(self, mvps, radius_per_vp, photons: VolumeBatch):
        """Per medium visible point (module docstring): sum over the volume photons inside
        its sphere of p_HG(w . w_p) Phi'_p / sigma_s, and their count."""
        flux = np.zeros((len(mvps), 3))
        count = np.zeros(len(mvps))
        if photons is None or len(photons) == 0 or len(mvps) == 0:
            return flux, count
        qi, pj, _ = pairs_within(mvps.p, radius_per_vp, photons.position.astype(np.float64), poll=self.poll)
        if len(qi) == 0:
            return flux, count
        # The phase function between the query's propagation direction and the direction
        # towards the photon's origin (core.media_kernels' convention, as VolumeMap's).
        phase = np.empty(len(qi))
        MK.eval_phase(np.ascontiguousarray(mvps.d, np.float64), np.ascontiguousarray(qi, np.int64),
                      np.ascontiguousarray(photons.incoming[pj], np.float64),
                      np.ascontiguousarray(mvps.g, np.float64), phase)
        contrib = phase[:, None] * photons.flux[pj].astype(np.float64)
        for c in range(3):
            flux[:, c] = np.bincount(qi, weights=contrib[:, c], minlength=len(mvps))
        count[:] = np.bincount(qi, minlength=len(mvps))
        return flux, count

    def _initial_radius(self):
        """Probe pass, seeded by the seed alone: median k-th-photon distance at visible points,
        for the surface points and (in media) for the medium points and volume photons."""
        if float(self.settings.initial_radius) > 0:
            return float(self.settings.initial_radius), float(self.settings.initial_radius)
        cap = 0.05 * self.ctx.radius
        vps, _, _, mvps = self._camera_pass(2**20, 7)
        sizes, batch = self._photon_batches(2**20, 8)
        traced = self.parallel_map(batch, range(len(sizes)))
        photons = PhotonBatch.concat([t[0] for t in traced])
        volume = VolumeBatch.concat([t[2] for t in traced]) if self.media is not None else None

        def median_kth(points, queries):
            if len(queries) == 0 or len(points) < PROBE_NEIGHBOURS:
                return cap
            tree = cKDTree(points)
            dist, _ = tree.query(queries, k=PROBE_NEIGHBOURS, distance_upper_bound=cap, workers=2)
            kth = dist[:, -1]
            kth = kth[np.isfinite(kth)]
            return float(np.median(kth)) if len(kth) else cap

        return median_kth(photons.position, vps.p), median_kth(volume.position, mvps.p) if volume is not None else cap

    def _per_pixel_mean(self, rows):
        """Per-point-row values (npoints, ...) averaged to their pixels' (npix, ...)."""
        if self.per_pixel == 1:
            return rows
        return rows.reshape((self.npix, self.per_pixel) + rows.shape[1:]).mean(axis=1)

    def _kept_counts(self, n_old, m):
        """PPM's statistics after M new photons: N' = N + alpha M and the ratio
        (N + alpha M) / (N + M) (1 where none came), R'^d / R^d for a d-dimensional estimate."""
        has = m > 0
        n_new = n_old + self.alpha * m
        return n_new, np.where(has, n_new / np.where(has, n_old + m, 1.0), 1.0)

    # -- a pass -----------------------------------------------------------------------------------
    def render_pass(self, pass_index: int, film) -> None:
        st = self.stats
        if self.r1 is None:
            t0 = time.perf_counter()
            r1, r1_volume = self._initial_radius()
            self.r1, self.r1_volume = max(r1, self.r_floor), max(r1_volume, self.r_floor)
            st.add_time("radius_probe", time.perf_counter() - t0)
        if self.R is None:
            self.R = np.full(self.npoints, self.r1)
            self.Rv = np.full(self.npoints, self.r1_volume)
            st.counters["initial_radius"] = self.r1
            if self.media is not None:
                st.counters["initial_radius_volume"] = self.r1_volume
        t0 = time.perf_counter()
        # The lighting passes (core.path_categories): the walk's slots, per-lobe estimates.
        lobes = bool(film.light_passes)
        if self.mode == "ppm":
            if self.fixed is None:
                self.fixed = self._camera_pass(0, 3, lobes=lobes, pass_index=0)
            vps, walk_radiance, image, mvps = self.fixed
        else:
            vps, walk_radiance, image, mvps = self._camera_pass(pass_index, 0, lobes=lobes, pass_index=pass_index)
        direct = self._direct(vps, pass_index, lobes=lobes)
        st.add_time("visible_points", time.perf_counter() - t0)

        if self.mode == "pppm":
            i = pass_index + 1
            # r_i^d = r_1^d Gamma(i + alpha) / (Gamma(1 + alpha) Gamma(i + 1)), d = 2 on surfaces
            # and 3 for the medium points (module docstring).
            shrink = math.exp(math.lgamma(i + self.alpha) - math.lgamma(1 + self.alpha) - math.lgamma(i + 1))
            radius = np.full(len(vps), max(math.sqrt(self.r1 ** 2 * shrink), self.r_floor))
            radius_v = np.full(len(mvps), max(self.r1_volume * shrink ** (1.0 / 3.0), self.r_floor))
        else:
            radius = self.R[vps.pixel] if len(vps) else np.zeros(0)
            radius_v = self.Rv[mvps.pixel] if len(mvps) else np.zeros(0)
        flux = np.zeros((len(vps), LOBE_ROWS, 3) if lobes else (len(vps), 3))
        count = np.zeros(len(vps))
        flux_v = np.zeros((len(mvps), 3))
        count_v = np.zeros(len(mvps))
        sizes, batch = self._photon_batches(pass_index, 1, caustic=lobes)

        def traced_and_gathered(b):
            photons, caustic, volume = batch(b)
            t1 = time.perf_counter()
            f, c = self._gather(vps, radius, photons, caustic)
            fv, cv = self._gather_volume(mvps, radius_v, volume)
            return f, c, fv, cv, len(photons), len(volume) if volume is not None else 0, time.perf_counter() - t1

        seconds = [0.0]

        def add(result):
            nonlocal flux, count, flux_v, count_v
            f, c, fv, cv, stored, stored_volume, t = result
            flux += f
            count += c
            flux_v += fv
            count_v += cv
            seconds[0] += t
            st.count("photons_stored", stored)
            if self.media is not None:
                st.count("photons_stored_volume", stored_volume)

        # Batches are added up in order as they finish: one (len(vps), ...) array per batch
        # would otherwise be held for every batch of the pass.
        self.parallel_map(traced_and_gathered, range(len(sizes)), fold=add)
        if len(mvps):
            # Near a medium's boundary the photons fill only the open part of a medium point's
            # sphere (core.photons.open_sphere_fraction, as pm's estimates): its flux and count
            # are scaled to the whole sphere's, which the estimate and the radius update assume.
            open_part = open_sphere_fraction(self.ctx.accel, mvps.p, radius_v,
                                             rng_for(self.settings.seed, pass_index, 4))
            flux_v /= open_part[:, None]
            count_v /= open_part
        st.count("photons_emitted", self.photons_per_pass)
        st.add_time("gathering", seconds[0])
        self.emitted += self.photons_per_pass

        # Per-point-row flux of this pass (one visible point per row at most: per pixel, ppm's
        # per_pixel rows a pixel).
        n = self.npoints
        pix_flux = np.zeros((n, 3))
        pix_count = np.zeros(n)
        if len(vps):
            weighted = vps.beta * (flux.sum(axis=1) if lobes else flux)
            for c in range(3):
                pix_flux[:, c] = np.bincount(vps.pixel, weights=weighted[:, c], minlength=n)
            pix_count = np.bincount(vps.pixel, weights=count, minlength=n)
        # The medium points' (module docstring): their photons, weighted by their throughput.
        pix_flux_v = np.zeros((n, 3))
        pix_count_v = np.zeros(n)
        if len(mvps):
            weighted = mvps.beta * flux_v
            for c in range(3):
                pix_flux_v[:, c] = np.bincount(mvps.pixel, weights=weighted[:, c], minlength=n)
            pix_count_v = np.bincount(mvps.pixel, weights=count_v, minlength=n)

        # Each row's walk and direct light is one sample of its pixel's.
        pixels = self.point_pixel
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
                if len(mvps):
                    estimate = estimate + pix_flux_v / (self.photons_per_pass * sphere_volume(radius_v[0]))
                film.add_samples(pixels, walk_radiance + direct + estimate)
        else:
            if lobes:
                slots = walk_radiance.copy()
                image.add_terminal(slots, vps.pixel, vps.first, vps.beta, direct, None, None)
                film.add_samples(pixels, *image.finish(slots, film.light_passes))
            else:
                film.add_samples(pixels, walk_radiance + direct)
            n_new, ratio = self._kept_counts(self.N, pix_count)
            r_new = np.maximum(self.R * np.sqrt(ratio), self.r_floor)
            self.tau = (self.tau + pix_flux) * ratio[:, None]
            self.N = n_new
            self.R = r_new
            progressive = self.tau / (self.emitted * np.pi * self.R ** 2)[:, None]
            if self.media is not None:
                # In 3D (module docstring): R'^3 = R^3 (N + alpha M) / (N + M), tau scaled by
                # (R' / R)^3 -- the radius actually kept, floor included.
                self.Nv, ratio_v = self._kept_counts(self.Nv, pix_count_v)
                rv_new = np.maximum(self.Rv * np.cbrt(ratio_v), self.r_floor)
                self.tau_v = (self.tau_v + pix_flux_v) * ((rv_new / self.Rv) ** 3)[:, None]
                self.Rv = rv_new
                progressive = progressive + self.tau_v / (self.emitted * sphere_volume(self.Rv))[:, None]
            # A pixel reads the average of its points' estimates.
            film.progressive = self._per_pixel_mean(progressive)
            if lobes:
                # tau per lighting-pass slot, by the same rule (it is linear in the flux), the
                # first bounce's split applied pass by pass (PathCategories.add_settled).
                if self.tau_light is None:
                    self.tau_light = np.zeros((self.npoints, LOBE_ROWS, 3))
                image.add_settled(self.tau_light, vps.pixel, vps.first, vps.beta, flux[:, :3],
                                  flux[:, 3:])
                self.tau_light *= ratio[:, None, None]
                film.progressive_light = settled_passes(self._per_pixel_mean(
                    self.tau_light / (self.emitted * np.pi * self.R ** 2)[:, None, None]), film.light_passes)
        st.counters["rays"] = self.ctx.accel.rays_traced
        st.counters["mean_radius"] = float(np.mean(radius)) if len(radius) else 0.0
        if self.media is not None:
            st.counters["medium_visible_points"] = len(mvps)
            st.counters["mean_radius_volume"] = float(np.mean(radius_v)) if len(radius_v) else 0.0
