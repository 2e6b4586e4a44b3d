"""Shared per-render state of the integrators: acceleration, lights, camera, shading."""
from __future__ import annotations

import threading
import time
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait

import numpy as np

from ..accel import Accelerator
from ..camera import CameraRays
from ..lights import LightSet
from ..progress import Cancelled
from ..bsdf import RADIANCE, visible_share
from ..path_categories import lobe_split
from .. import media_kernels as MK
from .. import path_kernels as PK
from ..media import MediumTracer, VolumeEmitters
from ..sampling import power_heuristic


# Seconds between should_stop checks while parallel_map's threads work.
POLL_INTERVAL = 0.05


class Integrator:
    """What every integrator keeps: the scene, its settings, the stats it reports into, the
    stop callback, the shared RenderContext and the number of film pixels."""

    # True where every pass is an estimate of its own, seeded by its index alone: then
    # passes may be rendered by other processes and their films added (core.processes).
    independent_passes = False
    # Threads for the work inside one pass (parallel_map); integrators whose passes go to
    # worker processes keep one.
    threads = 1
    # True where render_pass fills the lighting passes a film asks for (film.light_passes,
    # core.light_passes); the others' are left out with a warning (core.render).
    splits_light = False

    def __init__(self, scene, settings, stats, should_stop, ctx=None):
        self.scene = scene
        self.settings = settings
        self.stats = stats
        self.should_stop = should_stop
        self.ctx = ctx or RenderContext(scene, stats)
        self._owner = threading.get_ident()         # the thread that may ask should_stop
        self._stop_seen = threading.Event()
        cam = self.ctx.camera
        self.npix = cam.region_width * cam.region_height

    def poll(self) -> None:
        """The stop check between chunks of work (also handed to kd-tree builds, range
        searches and the precomputed radiance): raises Cancelled when ``should_stop`` says
        so; core.render keeps what the pass finished.  On parallel_map's threads it reads
        the answer the integrator's own thread got."""
        if threading.get_ident() != self._owner:
            if self._stop_seen.is_set():
                raise Cancelled()
            return
        if self.should_stop():
            raise Cancelled()

    def parallel_map(self, fn, items, fold=None) -> list | None:
        """[fn(item) for item in items], on ``threads`` threads of this process where the
        integrator has more than one (the kernels, Embree and scipy's trees release the
        GIL).  Each item must draw its random numbers from a stream of its own, so the result
        does not depend on the thread count.  Only this thread asks ``should_stop`` (it may
        be Blender's test_break); the items' polls see its answer, and a Cancelled raised in
        one of them is raised here once the others have stopped at their next poll.  With
        ``fold``, fold(result) is called on this thread for each result in item order as soon
        as it and those before it are done, and the result is dropped then (None is returned):
        results that are large and only summed are not all held at once."""
        items = list(items)
        if self.threads <= 1 or len(items) <= 1:
            if fold is None:
                return [fn(item) for item in items]
            for item in items:
                fold(fn(item))
            return None
        self._stop_seen.clear()
        pool = ThreadPoolExecutor(min(self.threads, len(items)))
        try:
            futures = [pool.submit(fn, item) for item in items]
            pending = set(futures)
            folded = 0
            while pending:
                _, pending = wait(pending, timeout=POLL_INTERVAL, return_when=FIRST_EXCEPTION)
                if pending and not self._stop_seen.is_set() and self.should_stop():
                    self._stop_seen.set()
                if any(f is not None and f.done() and f.exception() is not None for f in futures):
                    self._stop_seen.set()      # the others stop at their next poll
                    continue
                while fold is not None and folded < len(futures) and futures[folded].done():
                    fold(futures[folded].result())
                    futures[folded] = None
                    folded += 1
            errors = [f.exception() for f in futures if f is not None and f.exception() is not None]
            # A real error first: the other items' Cancelled may only be its echo.
            for error in sorted(errors, key=lambda e: isinstance(e, Cancelled)):
                raise error
            if fold is None:
                return [f.result() for f in futures]
            while folded < len(futures):
                fold(futures[folded].result())
                futures[folded] = None
                folded += 1
            return None
        except BaseException:
            self._stop_seen.set()              # a fold that raised: the items stop too
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    def shared_state(self) -> dict:
        """What an earlier pass fixed for all later ones (a probed radius, ...): a worker
        process adopts it before its first pass, so its passes equal this process's."""
        return {}

    def pass_bytes(self) -> int:
        """Peak memory of one pass where it is large (0: small or unknown); a worker process
        renders passes of its own, so each costs this much again (core.processes)."""
        return 0

    def adopt_shared_state(self, state: dict) -> None:
        """Take over another process's shared_state (a worker, before its first pass)."""
        for name, value in state.items():
            setattr(self, name, value)



class RenderContext:
    """Built once per render: the Embree scene, the emitter table and the camera."""

    def __init__(self, scene, stats, accelerators=None):
        """``accelerators``: a core.accel.AcceleratorCache whose Embree scene is reused when
        it holds this scene's Geometry (the rendered viewport's restarts)."""
        t0 = time.perf_counter()
        self.scene = scene
        # The geometry's extremes once (every corner of it: instances placed by a kernel),
        # for the scene sphere, the world's light-selection weight and VCM's merge radius.
        self.geometry_bounds = scene.geometry.corner_bounds()
        self.centre, self.radius = scene.bounding_sphere(self.geometry_bounds)
        self.accel = (accelerators.get(scene.geometry, self.radius) if accelerators is not None
                      else Accelerator(scene.geometry, self.radius))
        self.lights = LightSet(scene, self.accel, (self.centre, self.radius), self.geometry_bounds)
        self.camera = CameraRays(scene.camera, scene.camera.filter_width)
        # Participating media (core.media); None in a scene without any, which then takes
        # none of the media code's paths.
        self.media = MediumTracer(scene, self.accel, self.lights) if scene.has_media else None
        stats.add_time("accel_build", time.perf_counter() - t0)
        for msg in self.media.unreachable(scene) if self.media is not None else ():
            if msg not in stats.warnings:
                stats.warnings.append(msg)
        stats.warnings.extend(w for w in self.accel.warnings if w not in stats.warnings)
        # How many instances Embree traces as instances (0: every triangle flat, core.accel).
        stats.counters["embree_instances"] = self.accel.instances_traced
        if self.lights.empty and not (self.media is not None and VolumeEmitters.emitting_media(self.media)):
            msg = "the scene has no lights (no lamps, emissive materials or world light): it renders black"
            if msg not in stats.warnings:
                stats.warnings.append(msg)

    @property
    def volume_emitters(self):
        """The emitting media inside meshes as photon emitters (core.media.VolumeEmitters),
        or None; made at the first use (the photon methods')."""
        if not hasattr(self, "_volume_emitters"):
            self._volume_emitters = VolumeEmitters.of(self.media, self.scene)
        return self._volume_emitters

    def surface(self, prim: np.ndarray, u: np.ndarray, v: np.ndarray, with_uv: bool = False):
        """Hit point, geometric normal, interpolated shading normal and material (and, with
        ``with_uv``, the interpolated texture coordinates or surface attributes as a fifth
        value: zeros (N,2) for geometry without UVs)."""
        p, ng, ns, mat, attrs = self.accel.surface(prim, u, v, with_attrs=with_uv)
        if with_uv:
            return p, ng, ns, mat, attrs if attrs is not None else np.zeros((len(prim), 2))
        return p, ng, ns, mat

    def shadow_rays_visible(self, p, ng, wi, dist):
        """True where the segment from p along wi over dist is unblocked (stopping short of
        a light's surface by the origin's offset; dist inf: to the sky)."""
        n = len(p)
        rows = np.arange(n)
        return self.accel.segments_visible(p, ng, rows, wi, dist, p, ng, np.zeros(n, bool), rows)

    def segments_visible(self, p, ng, q, q_ng):
        """True where the segment between surface points p (geometric normal ng) and q
        (normal q_ng) is unblocked: both ends pushed off their surfaces towards each other,
        as a spawned ray's origin is.  A ray from p's offset origin aimed at q itself ends
        beyond q's plane wherever p's offset points against q's normal (two surfaces facing
        each other), and at a grazing angle it crosses that plane short of its shortened
        end: it would be blocked by q's own surface."""
        n = len(p)
        rows = np.arange(n)
        return self.accel.segments_visible(p, ng, rows, q, np.zeros(n), q, q_ng, np.ones(n, bool), rows)

    def light_samples_visible(self, p, ng, wi, dist, emitter, sample_point=None, use=None):
        """shadow_rays_visible for light samples (wi, dist, emitter) from points p, except
        that samples on emissive triangles (surfaces) are tested as segments_visible between
        the two surfaces.  Sample j leaves from p[sample_point[j]] (default: row j); ``use``
        picks the samples to test (default: all), and the result has one entry per use."""
        n = len(wi)
        if sample_point is None:
            sample_point = np.arange(n)
        if use is None:
            use = np.arange(n)
        to_surface, end_ng = self.lights.surface_normals(emitter)
        if np.any(to_surface):
            end = p[sample_point] + wi * np.where(to_surface, dist, 0.0)[:, None]
        else:
            end = wi
        return self.accel.segments_visible(p, ng, sample_point[use], wi, dist, end, end_ng, to_surface, use)

    def close(self):
        self.accel.close()


def lamp_visibility(lights, lamp, rows, d, prev_bsdf, prev_delta):
    """(N,3) factors for rays ``rows`` that hit lamps ``lamp`` after a bounce: 1 for lamps
    every ray type sees; for the others the visible share of the bounce before
    (core.bsdf.visible_share) when the caller hands over the previous vertex's BSDF, and
    otherwise 0 after a non-delta bounce (next_event then gives those lamps weight 1: light
    sampling alone is their estimator) and 1 after a delta one (which the caller cannot
    classify without the BSDF)."""
    hidden = lights.lamp_hidden[lamp]
    factor = np.ones((len(rows), 3))
    h = np.nonzero(hidden != 0)[0]
    if len(h) == 0:
        return factor
    r = rows[h]
    if prev_bsdf is not None:
        factor[h] = visible_share(prev_bsdf.view(r), d[r], prev_delta[r], hidden[h])
    else:
        factor[h] = np.where(prev_delta[r], 1.0, 0.0)[:, None]
    return factor


def collect_emission(ctx, k, o, d, hits, path, beta, prev_pdf, prev_delta, prev_p, radiance, prev_bsdf=None,
                     world_rows=None, medium=None):
    """Add what the rays (o, d) see of the emitters before or at their hit: sphere and area
    lamps, the world and sun disks for escaped rays, and emissive triangles.  Each is
    weighted by the power heuristic against the light-sampling pdf of the same point
    (weight 1 after a camera or delta bounce; ``prev_pdf`` = 0 marks "no MIS partner").
    Lamps do not block rays: as in Cycles, a ray adds the lamp's emission and goes on to the
    surface or sky behind it.  Lamps hidden from some ray types (Lights.visible_diffuse ...)
    light only through the previous vertex's other lobes: ``prev_bsdf`` (that vertex's BSDF,
    one row per ray, needed only when ``ctx.lights.hides_any``) gives Cycles' correction;
    without it such lamps are left to light sampling (see next_event's
    ``visibility_corrected``).  ``path`` are the rows of ``radiance`` the rays add to;
    ``world_rows`` other rows for what they see of the world (the Environment pass,
    core.light_passes).  ``medium`` (a core.media.Propagation, in scenes with media): rays it
    stopped in a medium see no sky, lamps before that point count at its lamp throughput, and
    ``beta`` is the throughput at the surface reached.  Returns the mask of rays with a
    surface to shade."""
    lights = ctx.lights
    lamp, lamp_t, lamp_rad, lamp_pdf = lights.intersect_lamps(o, d, hits.t)
    if k == 0 and lights.lights.count:   # lamps seen directly count only when visible to the camera
        lamp = np.where((lamp >= 0) & lights.lights.visible_camera[np.maximum(lamp, 0)], lamp, -1)
    on_lamp = lamp >= 0
    correct = k > 0 and lights.hides_any
    if np.any(on_lamp):
        rows = np.nonzero(on_lamp)[0]
        emitted = lamp_rad[rows]
        if correct:
            emitted = emitted * lamp_visibility(lights, lamp[rows], rows, d, prev_bsdf, prev_delta)
        lamp_beta = beta[rows] if medium is None else medium.lamp_beta(rows, lamp_t[rows])
        PK.add_emission(radiance, path[rows], lamp_beta, emitted, prev_pdf[rows], lamp_pdf[rows], prev_delta[rows])
    escaped = ~hits.hit if medium is None else ~hits.hit & ~medium.stopped
    if np.any(escaped):
        e = np.nonzero(escaped)[0]
        rad, pdf, suns = lights.escaped(d[e])
        w = np.where(prev_delta[e], 1.0, power_heuristic(prev_pdf[e], pdf))
        contrib = rad * w[:, None]
        for sun, (inside, sun_rad, sun_pdf) in zip(lights.sun_disk_lamps, suns):
            ws = np.where(prev_delta[e], 1.0, power_heuristic(prev_pdf[e], np.full(len(e), sun_pdf)))
            sun_contrib = np.where(inside[:, None], sun_rad[None, :] * ws[:, None], 0.0)
            if correct and lights.lamp_hidden[sun]:
                sun_contrib = sun_contrib * lamp_visibility(lights, np.full(len(e), sun), e, d, prev_bsdf,
                                                             prev_delta)
            contrib = contrib + sun_contrib
        PK.add_rows(radiance, (path if world_rows is None else world_rows)[e], beta[e] * contrib)
    surf = hits.hit
    s = np.nonzero(surf)[0]
    emission = lights.emission_of(hits.prim[s]) if len(s) else np.zeros((0, 3))
    emits = np.any(emission > 0.0, axis=1)
    if np.any(emits):
        i = s[emits]
        p = ctx.surface(hits.prim[i], hits.u[i], hits.v[i])[0]
        pdf_light = lights.triangle_pdf(hits.prim[i], prev_p[i], p)
        PK.add_emission(radiance, path[i], beta[i], emission[emits], prev_pdf[i], pdf_light, prev_delta[i])
    return surf


def latin_hypercube(points: int, samples: int, rng) -> np.ndarray:
    """``samples`` stratified 3-D sample vectors per point, (points * samples, 3) with each
    point's samples consecutive: a Latin hypercube per point (the light choice and the
    position on the light), so its shadow rays spread over the lights instead of clumping."""
    n = points * samples
    u = rng.random((n, 3))
    for dim in range(3):
        strata = np.argsort(rng.random((points, samples)), axis=1).reshape(-1)
        u[:, dim] = (strata + u[:, dim]) / samples
    return u


def next_event(ctx, bsdf, p, ng, beta, path, radiance, rng, mis=True, samples=1, visibility_corrected=False,
               lobes=None, stack=None, u_light=None):
    """``samples`` light samples per shading point (rows of ``bsdf``; stratified when more
    than one), shadow-tested, averaged into ``radiance`` with the power heuristic against
    the BSDF pdf (or weight 1 when the caller's BSDF-sampled rays do not collect emission,
    ``mis=False``).

    A lamp hidden from some ray types lights through the other lobes only: f is evaluated
    without them, the MIS pdf stays the whole BSDF's (Cycles' surface_shader_bsdf_eval with
    the light's shader exclude flags).  Its samples keep MIS when the caller's
    collect_emission corrects BSDF-sampled hits of such lamps (``visibility_corrected``: it
    hands over prev_bsdf); otherwise they get weight 1, as collect_emission then leaves those
    hits out.  In scenes with media, ``stack`` (the paths' medium stacks, rows as p) gives the
    shadow rays' transmittance (core.media).  ``u_light`` (rows of bsdf x samples, 3; each
    row's samples consecutive): the light samples' numbers, instead of drawing them from
    ``rng`` (core.qmc)."""
    lights = ctx.lights
    rows = np.nonzero(~bsdf.delta_only)[0]
    if len(rows) == 0 or lights.empty:
        return
    if u_light is not None:
        u_light = u_light.reshape(len(bsdf.delta_only), samples, 3)[rows].reshape(-1, 3)
        rows = np.repeat(rows, samples)
    elif samples > 1:
        u_light = latin_hypercube(len(rows), samples, rng)
        rows = np.repeat(rows, samples)
    else:
        u_light = rng.random((len(rows), 3))
    ls = lights.sample(p[rows], u_light)
    sub = bsdf.view(rows)
    hidden = lights.emitter_hidden(ls.emitter) if lights.hides_any else None
    # With BSDF-sampled hits corrected, Cycles' two rules apply (closures for light sampling,
    # bounces for BSDF-sampled hits; core.bsdf HIDE_*).  Without, light sampling alone
    # carries the lamp, by the bounce rule: the closure rule keeps a Glass closure whole for
    # light sampling, which only Cycles' dropped refracted hits make up for (measured on
    # light_hidden_transmission: by closure alone +10.9 %, by bounce -2.4 %).
    f, pdf_b, cos = sub.eval(ls.wi, RADIANCE.hiding(hidden, by_bounce=not visibility_corrected), with_cos=True)
    useful = np.nonzero(PK.useful_light_samples(ls.pdf, f, ls.radiance))[0]
    if len(useful) == 0:
        return
    light_radiance, visible = shadowed_light(ctx, p, ng, rows, useful, ls, stack)
    no_partner = ls.delta | (not mis)
    if hidden is not None and not visibility_corrected:
        no_partner = no_partner | (hidden != 0)
    no_partner = np.broadcast_to(no_partner, (len(rows),)).copy()
    if lobes is None:
        PK.add_light_samples(radiance, path, beta, rows, useful, f, light_radiance, cos, ls.pdf, pdf_b, no_partner,
                             visible, float(samples))
        return
    split = lobe_split(sub, ls.wi)
    for lobe, offset in enumerate(lobes):
        PK.add_light_samples(radiance, path + offset, beta, rows, useful, f * split[:, lobe], light_radiance, cos,
                             ls.pdf, pdf_b, no_partner, visible, float(samples))


def shadowed_light(ctx, p, ng, rows, useful, ls, stack):
    """The light samples' radiance and the mask (one entry per ``useful`` sample) of those
    that arrive: shadow-tested, or in scenes with media attenuated by the transmittance of
    the paths' medium stacks."""
    if ctx.media is None:
        return ls.radiance, ctx.light_samples_visible(p, ng, ls.wi, ls.dist, ls.emitter, rows, useful)
    tr = ctx.media.light_sample_transmittance(ctx.lights, p, ng, rows, useful, ls, stack)
    light_radiance = ls.radiance.copy()
    light_radiance[useful] *= tr
    return light_radiance, np.any(tr > 0.0, axis=1)


def medium_next_event(ctx, d, g, p, beta, path, stack, radiance, rng, choice=None, distance_weight=None, mis=True):
    """One light sample per medium vertex (p, reached along d, phase anisotropy g), weighted
    by the power heuristic against the phase function's pdf (Henyey-Greenstein, sampled
    exactly by the path's next direction).  ``choice``: the uniform numbers that choose the
    emitters (equiangular points: their lamp); ``distance_weight(emitter)``: each sample's
    weight against the equiangular strategy (core.media_kernels).  ``mis=False``: weight 1
    against phase sampling, for walks whose paths end at the vertex (pm: nothing collects
    the emission a phase-sampled ray would find)."""
    lights = ctx.lights
    n = len(p)
    if n == 0 or lights.empty:
        return
    rows = np.arange(n)
    u = rng.random((n, 3))
    if choice is not None:
        u[:, 0] = choice
    ls = lights.sample(p, u)
    if distance_weight is not None:
        beta = beta * distance_weight(ls.emitter)[:, None]
    phase = np.empty(n)
    MK.eval_phase(np.ascontiguousarray(d), rows, ls.wi, np.ascontiguousarray(g), phase)
    f = np.repeat(phase[:, None], 3, axis=1)
    useful = np.nonzero(PK.useful_light_samples(ls.pdf, f, ls.radiance))[0]
    if len(useful) == 0:
        return
    light_radiance, visible = shadowed_light(ctx, p, np.zeros_like(p), rows, useful, ls, stack)
    no_partner = ls.delta.copy() if mis else np.ones(n, bool)
    PK.add_light_samples(radiance, path, beta, rows, useful, f, light_radiance, np.ones(n), ls.pdf, phase,
                         no_partner, visible, 1.0)


def russian_roulette(beta, rng, active, previous=None, u=None):
    """Survival q = min(1, max_rgb(beta)), or with ``previous`` (the throughput before this
    bounce) the photon rule q = min(1, max_rgb(beta) / max_rgb(previous)), whose survival
    does not depend on the units of a light path's flux.  Survivors are divided by q
    (core.path_kernels.russian_roulette).  ``u``: the paths' uniform numbers (a sampler's),
    else drawn from ``rng``."""
    beta = np.array(beta, np.float64, order="C")
    alive = np.array(active, np.bool_)
    u = rng.random(len(beta)) if u is None else np.ascontiguousarray(u, np.float64)
    prev = beta if previous is None else np.ascontiguousarray(previous, np.float64)
    PK.russian_roulette(beta, u, prev, previous is not None, alive)
    return beta, alive
