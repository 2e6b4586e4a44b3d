"""The render loop: passes of an integrator until the pass count, the time budget or the
noise target (the film's estimated relMSE, core.film) is met, whichever comes first.

The engine (or a test) calls :func:`render` with two plain callbacks, so the core never
calls back into Blender: ``on_pass(image, progress)`` receives the whole current estimate
after every pass, ``should_stop()`` is polled between passes and inside long ones.
"""
from __future__ import annotations

import sys
import threading
import time
from typing import Callable

import numpy as np

from . import (accel, aovs, bsdf, camera_kernels, jit, lights, media_kernels, path_categories, path_kernels, photons,
               qmc, subsurface, textures, warp_kernels)
from .budget import check_render_memory, worker_bytes
from .film import Film
from .integrators import SUBSURFACE_ALGORITHMS, make_integrator
from .light_passes import wanted as wanted_light_passes
from .parts import PartSpec
from .processes import MIN_REMAINING_SECONDS, PassWorkers, affordable_workers, process_count, worker_payload
from .progress import Cancelled, Progress, RenderStats
from .scene import Scene
from .settings import MIN_NOISE_PASSES, RenderSettings, SettingsError

__all__ = ["Cancelled", "Progress", "RenderStats", "kernels_cached", "load_kernels", "render", "render_film"]


# One warm-up at a time: a render waits for the group of kernels one already running is
# loading (engine.preload's, in the background) instead of loading the same kernels beside it.
_KERNELS_LOCK = threading.Lock()


def kernels_cached(with_passes: bool = False) -> bool:
    """Whether the kernels a render loads are all in the disk cache (core.jit.cache_is_warm);
    ``with_passes``: the lighting passes' kernels too (loaded only for a render that asks
    for the passes)."""
    return jit.cache_is_warm(() if with_passes else (path_categories.__name__,))


# The kernels every render calls: the BSDF, light sampling, surface interaction and Embree's
# ray kernels, the paths' bookkeeping and the camera's rays.  A render from a warm cache
# loads these before its first pass and the others at their first call (numba reads them
# from the disk cache then; a pt render of scenes/instances_10k.blend calls 20 of the 70).
_EVERY_RENDER = (bsdf.warm_up, lights.warm_up, accel.warm_up, path_kernels.warm_up, camera_kernels.warm_up,
                 qmc.warm_up)
# Those some renders call: light subpaths (bpt / vcm connections and merges, photon
# bounces), warps (photon emission, sampling), participating media, feature passes, photon
# maps, textures, subsurface walks.
_SOME_RENDERS = (path_kernels.warm_up_light_paths, warp_kernels.warm_up, media_kernels.warm_up, aovs.warm_up,
                 photons.warm_up, textures.warm_up, subsurface.warm_up)


def load_kernels(with_passes: bool = False, every: bool = True, between=None) -> tuple[float, bool]:
    """Load (or compile, on a cold cache) every kernel a render may call, the media's too,
    or with ``every`` False only those every render calls (the rest load at their first
    call, from a warm cache): its seconds (waiting for a warm-up already under way
    included) and whether anything was compiled (core.jit.timed_warm_up).  Later calls in
    the process find them loaded.
    ``between()`` is called before each group of kernels (engine.preload waits there while
    a render runs)."""
    t0 = time.perf_counter()
    groups = _EVERY_RENDER + (_SOME_RENDERS if every else ()) + ((path_categories.warm_up,) if with_passes else ())
    compiled = False
    for warm in groups:
        if between is not None:
            between()
        with _KERNELS_LOCK:
            compiled |= jit.timed_warm_up(warm)[1]
    return time.perf_counter() - t0, compiled


def render(scene: Scene, settings: RenderSettings,
           on_pass: Callable[[np.ndarray, Progress], None] | None = None,
           should_stop: Callable[[], bool] = lambda: False,
           stats: RenderStats | None = None,
           on_status: Callable[[str], None] | None = None, light_passes=(),
           accelerators=None) -> tuple[np.ndarray, RenderStats]:
    """Render ``scene``; returns the final RGBA image (row 0 on top) and the stats.
    ``on_status`` hears of work before the first pass (compiling the kernels)."""
    film, stats = render_film(scene, settings, on_pass, should_stop, stats, on_status, light_passes, accelerators)
    return film.image(), stats


def render_film(scene: Scene, settings: RenderSettings,
                on_pass: Callable[[np.ndarray, Progress], None] | None = None,
                should_stop: Callable[[], bool] = lambda: False,
                stats: RenderStats | None = None,
                on_status: Callable[[str], None] | None = None, light_passes=(),
                accelerators=None) -> tuple[Film, RenderStats]:
    """:func:`render`, returning the film itself (its sums make a part file, core.parts).

    ``light_passes``: names of lighting passes (core.light_passes) to keep in the film, where
    the integrator can split its light (else one warning names them and the algorithm).
    ``accelerators``: a core.accel.AcceleratorCache, whose Embree scene is reused when it
    was built for this scene's Geometry object (the rendered viewport's restarts).

    With ``part_count`` set, only the part's passes are rendered (core.parts.PartSpec:
    passes part_index-1, part_index-1+part_count, ... of ``passes``, by global index), and
    only algorithms with independent passes accept it."""
    stats = stats or RenderStats()
    stats.warnings.extend(w for w in scene.warnings if w not in stats.warnings)
    # Film (with the lighting passes asked for) + Embree scene: refused before either is made.
    check_render_memory(scene, light_passes=len(wanted_light_passes(light_passes)))
    # The compiled kernels: loaded from the disk cache, or compiled once per machine.
    # The lighting passes' kernels: loaded only for a render that asks for the passes, and
    # only then asked about.
    # From a warm cache only the kernels every render calls are loaded here, the others at
    # their first call; a cold cache compiles them all now, as the status line says.
    with_passes = bool(wanted_light_passes(light_passes))
    cached = kernels_cached(with_passes)
    if on_status is not None and not cached:
        on_status("Compiling kernels (first render only)")
    seconds, compiled = load_kernels(with_passes, every=not cached)
    stats.add_time("kernels", seconds)
    stats.counters["kernels_compiled"] = int(compiled)
    x0, y0, x1, y1 = scene.camera.render_region
    start = time.perf_counter()
    passes_total = int(settings.passes)
    time_limit = float(settings.time_limit)
    noise_target = float(settings.noise_target)
    budget = {"first_pass_done": False, "hit": False}

    def stop_inside_pass() -> bool:
        """The user's stop, or the time budget once a first pass has finished (a budget
        shorter than one pass still yields one whole pass, never a black image)."""
        if should_stop():
            return True
        if time_limit and budget["first_pass_done"] and time.perf_counter() - start >= time_limit:
            budget["hit"] = True
            return True
        return False

    integrator = make_integrator(scene, settings, stats, stop_inside_pass, accelerators=accelerators)
    stats.algorithm = integrator.name
    light_passes = wanted_light_passes(light_passes)
    if light_passes and not integrator.splits_light:
        names = ", ".join(f"'{name}'" for name in light_passes)
        stats.warnings.append(f"render passes {names} are not produced by {integrator.name}, which does not split "
                              "its light by path type yet: they are left out "
                              "(pt, pm, ppm, sppm, pppm, lt, bpt, bpm and vcm produce them)")
        light_passes = ()
    if light_passes and integrator.ctx.media is not None and integrator.name != "pt":
        names = ", ".join(f"'{name}'" for name in light_passes)
        stats.warnings.append(f"render passes {names} are not produced by {integrator.name} in scenes with "
                              "participating media yet (pt produces them): they are left out")
        light_passes = ()
    if subsurface.has_subsurface(scene.materials, scene.geometry) and (
            integrator.name not in SUBSURFACE_ALGORITHMS or not subsurface.available()):
        why = f"{integrator.name}'s camera paths do not walk inside surfaces yet" if subsurface.available() else \
            f"the walks need embreex's Embree 4 library ({subsurface.unavailable()})"
        stats.warnings.append(f"subsurface scattering is rendered as diffuse: {why} (only "
                              f"{', '.join(SUBSURFACE_ALGORITHMS)} random-walk)")
    if noise_target and not integrator.independent_passes:
        stats.warnings.append(
            f"noise target not applied: {integrator.name} refines one photon estimate from all its passes, "
            "which the film cannot split into independent halves to measure its noise; pppm is the same "
            "estimator with independent passes")
    part = PartSpec.from_settings(settings)
    if part is not None and not integrator.independent_passes:
        raise SettingsError(
            f"{integrator.name} cannot be split into parts: its passes refine per-pixel statistics "
            "(radius, photon count, flux) from the passes before, so a pass needs all earlier ones; "
            "pppm is the same estimator with independent passes")
    # A part renders every part_count-th pass from its first; the whole render is part 1/1.
    part = part or PartSpec(1, 1)
    film = Film(x1 - x0, y1 - y0, light_passes, part_count=part.count)
    passes_wanted = part.share(passes_total) if passes_total else 0
    # Passes are handed out by index: to this process, and to worker processes once the
    # first pass shows the render is long enough to pay for starting them (core.processes).
    spare = process_count(settings.processes) - 1 if integrator.independent_passes else 0
    workers = None
    queue = {"next": 0, "retry": []}     # next: how many of this part's passes are handed out
    done_passes = 0

    def take():
        """The next (global) pass index to render, or None when all are handed out."""
        if queue["retry"]:
            return queue["retry"].pop(0)
        if passes_total and queue["next"] >= passes_wanted:
            return None
        queue["next"] += 1
        return part.pass_index(queue["next"] - 1)

    def feed():
        for worker in workers.wanting():
            index = take()
            if index is None:
                return
            worker.give(index)

    def merge(added):
        nonlocal done_passes
        complete = sum(1 for _, whole in added if whole)
        done_passes += complete
        for index, whole in added:
            (stats.pass_indices if whole else stats.partial_passes).append(index)
        stats.count("worker_passes", complete)
        queue["retry"] += workers.lost_passes()
        return bool(added)

    def noise_now():
        """The film's estimated relMSE when a noise target asks for it (~0.2 s at 1080p)."""
        return film.relmse_estimate() if noise_target else None

    def report(elapsed, noise):
        if on_pass is None:
            return
        fraction = 0.0
        if passes_total:
            fraction = done_passes / passes_wanted
        if time_limit:
            fraction = max(fraction, elapsed / time_limit)
        total = f"/{passes_wanted}" if passes_total else ""
        msg = f"Pass {done_passes}{total} | {integrator.name} | {elapsed:.1f} s"
        if part.count > 1:
            msg += f" | part {part}"
        if stats.auto_choice:
            msg = msg.replace(f"| {integrator.name} |", f"| auto: {integrator.name} |")
        if time_limit:
            msg += f" of {time_limit:.0f} s"
        if noise is not None:
            msg += f" | relMSE {noise:.3g} (target {noise_target:.3g})"
        if workers is not None and workers.workers:
            msg += f" | {1 + sum(w.alive for w in workers.workers)} processes"
        on_pass(film.image(), Progress(done_passes, passes_wanted, elapsed, time_limit, min(fraction, 1.0), msg,
                                       noise, noise_target))

    try:
        while True:
            if should_stop():
                stats.cancelled = True
                break
            pass_index = take()
            if pass_index is None:
                # Every pass is handed out: wait for the workers' last ones.
                if workers is None or workers.outstanding == 0:
                    break
                if merge(workers.collect(film, timeout=0.05)):
                    report(time.perf_counter() - start, noise_now())
                if time_limit and time.perf_counter() - start >= time_limit:
                    break
                continue
            t0 = time.perf_counter()
            film.begin_pass(pass_index)     # dealt to one of the film's halves (its noise estimate)
            try:
                integrator.render_pass(pass_index, film)
            except Cancelled:
                stats.cancelled = not budget["hit"]
                stats.partial_passes.append(pass_index)
                break
            finally:
                film.end_pass()
            stats.pass_indices.append(pass_index)
            budget["first_pass_done"] = True
            seconds = time.perf_counter() - t0
            stats.add_time("camera_passes", seconds)
            done_passes += 1
            elapsed = time.perf_counter() - start
            if spare > 0 and workers is None:
                remaining = (passes_wanted - queue["next"]) * seconds if passes_total else float("inf")
                if time_limit:
                    remaining = min(remaining, time_limit - elapsed)
                if remaining >= MIN_REMAINING_SECONDS:
                    wanted = min(spare, passes_wanted - queue["next"]) if passes_total else spare
                    need = integrator.pass_bytes()
                    own = worker_bytes(scene, len(light_passes))   # a worker's scene, Embree scene, films
                    count = affordable_workers(wanted, need, process_bytes=own)
                    if count < wanted:
                        stats.warnings.append(
                            f"{1 + count} of {1 + wanted} processes: a {integrator.name} pass needs about "
                            f"{need / 1e9:.2f} GB, and each process renders passes of its own "
                            f"beside {own / 1e9:.2f} GB for its copy of the scene, its Embree scene and films")
                    spare = 0
                    if count > 0:
                        integrator.ctx.accel.share_cores(1 + count)
                        payload = worker_payload(scene, settings, integrator, light_passes)
                        payload["processes"] = 1 + count
                        workers = PassWorkers(count, payload)
            if workers is not None:
                merge(workers.collect(film))
                feed()
            stats.passes = done_passes
            noise = noise_now()
            report(elapsed, noise)
            if done_passes >= MIN_NOISE_PASSES and noise is not None and noise <= noise_target:
                stats.stopped_by = "noise_target"
                break
            if (passes_total and done_passes >= passes_wanted) or (time_limit and elapsed >= time_limit):
                break
    finally:
        if workers is not None:
            integrator.ctx.accel.share_cores(1)     # a kept accelerator (the viewport's) has its cores back
            merge(workers.close(film, wait=not stats.cancelled))
            stats.counters["processes"] = 1 + len(workers.workers)
            for name, value in workers.counters.items():    # rays, photons, ... of every process
                stats.counters[name] = stats.counters.get(name, 0) + value
            for failure in workers.failures:
                stats.warnings.append(failure)
            if workers.interpreter is None:
                stats.warnings.append("no Python interpreter to start render processes in "
                                      f"(sys.executable is {sys.executable!r}): rendered in one process")
        stats.passes = done_passes
        stats.noise_estimate = film.relmse_estimate()
        if not stats.stopped_by:
            stats.stopped_by = ("cancelled" if stats.cancelled else "time" if budget["hit"] or (
                time_limit and time.perf_counter() - start >= time_limit) else "passes")
        stats.dropped_samples = film.dropped + getattr(film, "progressive_dropped", 0)
        if stats.dropped_samples:
            msg = f"{stats.dropped_samples} non-finite or negative samples were discarded"
            if msg not in stats.warnings:
                stats.warnings.append(msg)
    stats.pass_indices.sort()
    stats.partial_passes.sort()
    return film, stats
