"""Cancellation: ``should_stop`` turning true mid-pass ends the render at the next poll and
returns the finished passes plus the chunks of the unfinished pass that were completed
(the film counts samples per pixel, so every pixel stays an unbiased average)."""
import os
import sys
import threading

import numpy as np
import pytest

from kaustika.core.integrators import path_tracer, photon_mapping, progressive, vcm
from kaustika.core.render import render
from kaustika.core.settings import SETTINGS_BY_NAME, RenderSettings

from builders import cornell_scene


class StopAfter:
    """should_stop() that turns true after ``passes_done`` passes plus ``polls`` more polls
    (the integrator polls between chunks of a pass, so this lands inside a pass)."""

    def __init__(self, passes_done: int, polls: int):
        self.passes_done, self.polls = passes_done, polls
        self.images = []
        self.calls_after_stop = 0
        self.stopped = False
        self._polls_in_pass = 0

    def on_pass(self, image, progress):
        self.images.append(image.copy())

    def __call__(self) -> bool:
        if self.stopped:
            self.calls_after_stop += 1
            return True
        if len(self.images) >= self.passes_done:
            self._polls_in_pass += 1
            if self._polls_in_pass > self.polls:
                self.stopped = True
                return True
        return False


def test_cancel_mid_pass_keeps_finished_passes():
    scene = cornell_scene(size=64)
    # 64 x 64 x 48 samples = 196608 per pass: several chunks, so polls happen mid-pass.
    settings = RenderSettings.from_mapping({"algorithm": "pt", "passes": 50, "samples_per_pass": 48, "seed": 5,
                                         "processes": 1})   # worker processes: test_processes
    stop = StopAfter(passes_done=2, polls=2)
    image, stats = render(scene, settings, on_pass=stop.on_pass, should_stop=stop)
    assert stop.stopped, "the stop request was never polled"
    assert stats.cancelled
    assert stats.passes == 2
    assert len(stop.images) == 2
    # The partial image is the estimate after the last finished pass, except for the leading
    # pixels of the unfinished pass's completed chunks (chunks run over pixels in order).
    changed = np.any(image != stop.images[-1], axis=-1).ravel()
    first_same = int(np.argmin(changed)) if not changed.all() else changed.size
    assert 0 < first_same < changed.size, "the completed chunks should cover a leading run of pixels"
    assert not changed[first_same:].any(), "pixels the unfinished pass never reached must not change"
    assert np.all(np.isfinite(image))
    assert image[..., :3].mean() > 0.0
    # Prompt: after the first true answer nothing keeps polling (no further chunks/passes).
    assert stop.calls_after_stop == 0


def test_cancel_before_first_pass_gives_black_image():
    scene = cornell_scene(size=16)
    settings = RenderSettings.from_mapping({"passes": 4})
    image, stats = render(scene, settings, should_stop=lambda: True)
    assert stats.cancelled and stats.passes == 0
    assert image.shape == (16, 16, 4)
    assert np.all(image[..., :3] == 0.0)


def test_time_budget_stops_with_image():
    """passes = 0 and a tiny time budget: the render stops by itself after >= 1 pass."""
    scene = cornell_scene(size=16)
    settings = RenderSettings.from_mapping({"passes": 0, "time_limit": 0.05})
    image, stats = render(scene, settings)
    assert not stats.cancelled
    assert stats.passes >= 1
    assert np.all(np.isfinite(image)) and image[..., :3].mean() > 0.0


# --------------------------------------------------------------------------- every phase polls
#
# test_break must be honoured within about a second in every phase.  Tests are never timed
# (tools/bench.py section 8 measures the seconds); here we prove the two things the latency
# rests on: (1) every phase of every algorithm polls should_stop(), and a stop requested
# while a phase runs ends the render at the very next poll with a finite image; (2) the
# work between two polls is bounded by a count (the chunk constants), not by the image size
# or the photon budget.  The phase of a poll is read off the call stack: the innermost
# integrator function that called should_stop().  (Renaming one of these functions fails
# the tests below with "poll from an unknown place", which is the point: a new loop must be
# classified, i.e. someone has to look at whether it polls.)

POLL_SITES = {
    ("path_tracer.py", "render_pass"): "camera",
    ("photon_mapping.py", "_trace"): "photon_tracing",        # "caustic_tracing" for the caustic map
    ("photon_mapping.py", "build_maps"): "tree_build",        # after the kd-trees are built
    ("photon_mapping.py", "probe_visibility"): "visibility_probe",
    ("photon_mapping.py", "render_pass"): "gathering",
    ("progressive.py", "camera_chunk"): "visible_points",     # "radius_probe" inside _initial_radius
    ("progressive.py", "direct_chunk"): "visible_points",     # light samples at the visible points
    ("progressive.py", "photon_batch"): "photon_passes",      # tracing + gathering of one batch
    ("progressive.py", "_gather"): "photon_passes",           # between chunks of visible-point queries
    ("vcm.py", "trace_light_paths"): "light_paths",
    ("vcm.py", "render_pass"): "camera_paths",
    ("vcm.py", "trace_camera"): "camera_paths",               # per bounce of a chunk
    ("vcm.py", "probe_radius"): "radius_probe",               # camera chunks of the merge-radius probe
    ("vcm.py", "bsdf_views"): "camera_paths",                 # a block of light-vertex BSDFs built
}
POLL_HELPERS = {("common.py", "poll")}   # Integrator.poll, called by the loops above
PHASES = {
    "pt": {"camera"},
    "pm": {"photon_tracing", "caustic_tracing", "tree_build", "gathering"},
    "ppm": {"radius_probe", "visible_points", "photon_passes"},
    "sppm": {"radius_probe", "visible_points", "photon_passes"},
    "pppm": {"radius_probe", "visible_points", "photon_passes"},
    "lt": {"light_paths", "camera_paths"},
    "bpt": {"light_paths", "camera_paths"},
    "bpm": {"radius_probe", "light_paths", "camera_paths"},    # the probed merge radius
    "vcm": {"radius_probe", "light_paths", "camera_paths"},
}
if hasattr(photon_mapping.PhotonMapper, "probe_visibility"):     # pm's camera probe for photon culling
    PHASES["pm"].add("visibility_probe")
INTEGRATORS_DIR = os.path.join("core", "integrators") + os.sep

# Small chunks so a 32 x 32 image and 8192 photons make many chunks per phase.
CHUNK, PHOTON_BATCH = 64, 1024
DEPTH, GATHER, LIGHT_SAMPLES = 3, 4, 2
SETTINGS = dict(passes=2, seed=3, processes=1, scene_analysis=False, max_depth=DEPTH, photon_max_depth=DEPTH,
                global_photons=8 * PHOTON_BATCH, caustic_photons=8 * PHOTON_BATCH,
                photons_per_pass=8 * PHOTON_BATCH, final_gather_rays=GATHER, photons_per_estimate=8,
                light_samples=LIGHT_SAMPLES)
# pm's irradiance cache (where it exists) gathers many rays at a few records: bounded too,
# but not by a bound this small scene can show to be tight; the plain final gather is.
if "irradiance_cache" in SETTINGS_BY_NAME:
    SETTINGS["irradiance_cache"] = False


@pytest.fixture
def small_chunks(monkeypatch):
    monkeypatch.setattr(path_tracer.PathTracer, "CHUNK", CHUNK)
    monkeypatch.setattr(photon_mapping.PhotonMapper, "CHUNK", CHUNK)
    monkeypatch.setattr(photon_mapping, "PHOTON_BATCH", PHOTON_BATCH)
    monkeypatch.setattr(progressive.ProgressivePhotonMapper, "CHUNK", CHUNK)
    monkeypatch.setattr(progressive, "PHOTON_BATCH", PHOTON_BATCH)
    monkeypatch.setattr(vcm.VertexMerging, "CHUNK", CHUNK)        # light paths: 4 x CHUNK per poll


def max_rays_after_poll(alg: str, phase: str) -> int:
    """Rays the chunk that follows a poll of ``phase`` may trace, from the chunk sizes and
    depths alone (never from the image size or the photon count).  A camera path makes at
    most DEPTH + 2 intersections and as many shadow rays; pm adds at its terminal vertex a
    light sample and GATHER gather rays of up to GATHER_SPECULAR_DEPTH segments; a photon
    or light path makes DEPTH + 1 segments, a light vertex one camera connection; a
    bidirectional camera vertex one shadow ray and up to max_len connections.  After the
    last poll of a pass's last phase the next poll is the render loop's (no rays); after
    the render loop's poll, the next pass's first chunk."""
    camera = CHUNK * 2 * (DEPTH + 2)
    photons = PHOTON_BATCH * (DEPTH + 1)
    max_len = DEPTH + 2
    per_phase = {
        "camera": camera,
        "photon_tracing": photons, "caustic_tracing": photons,
        "tree_build": 0,                                   # precomputed radiance: k-NN only
        "visibility_probe": camera,
        "gathering": camera + CHUNK * (LIGHT_SAMPLES + GATHER * photon_mapping.GATHER_SPECULAR_DEPTH),
        "radius_probe": max(camera, photons),
        "visible_points": camera,
        "photon_passes": photons,
        "light_paths": 4 * CHUNK * max_len * 2,
        "camera_paths": CHUNK * max_len * (2 + max_len),
    }
    if phase == "between_passes":
        return max(per_phase[p] for p in PHASES[alg])
    return per_phase[phase]


class PollRecorder:
    """should_stop() that records, at every call, the phase that polls and the rays the
    render has traced so far; ``request_at`` = (phase, pass, n): the stop is requested
    right after the n-th poll of that phase in that pass returned False (i.e. while the
    phase's next chunk runs), so the next poll must see it."""

    def __init__(self, request_at=None):
        self.polls = []            # (pass index, phase, rays traced)
        self.request_at = request_at
        self.requested_after = None
        self.answered_true = 0
        self.accel = None
        self.passes_done = 0

    def on_pass(self, image, progress):
        self.passes_done = progress.pass_index

    def _where(self, frame):
        phase, integrator = None, None
        while frame is not None:
            code = frame.f_code
            if integrator is None:      # the integrator (its accelerator counts the rays)
                loc = frame.f_locals
                integrator = loc["self"] if hasattr(loc.get("self"), "ctx") else loc.get("integrator")
            if INTEGRATORS_DIR in code.co_filename:
                site = (os.path.basename(code.co_filename), code.co_name)
                if site in POLL_HELPERS:        # a poll helper: its caller names the phase
                    frame = frame.f_back
                    continue
                if phase is None:
                    assert site in POLL_SITES, f"poll from an unknown place {site}"
                    phase = POLL_SITES[site]
                    if phase == "photon_tracing" and frame.f_locals.get("caustic_only"):
                        phase = "caustic_tracing"
                if code.co_name in ("_initial_radius", "probe_radius"):
                    phase = "radius_probe"
            frame = frame.f_back
        return phase or "between_passes", integrator

    def __call__(self) -> bool:
        phase, integrator = self._where(sys._getframe(1))
        if integrator is not None:
            self.accel = integrator.ctx.accel
        rays = self.accel.rays_traced if self.accel is not None else 0
        self.polls.append((self.passes_done, phase, rays))
        if self.requested_after is not None:
            self.answered_true += 1
            return True
        if self.request_at is not None:
            want_phase, want_pass, n = self.request_at
            seen = sum(1 for p, ph, _ in self.polls if p == want_pass and ph == want_phase)
            if self.passes_done == want_pass and phase == want_phase and seen == n:
                self.requested_after = len(self.polls)
        return False


_RECORDINGS: dict = {}


def recorded_render(alg):
    """One 2-pass render of ``alg`` with every poll recorded (cached: two tests read it)."""
    if alg not in _RECORDINGS:
        rec = PollRecorder()
        _, stats = render(cornell_scene(size=32), RenderSettings.from_mapping(dict(SETTINGS, algorithm=alg)),
                          on_pass=rec.on_pass, should_stop=rec)
        assert stats.passes == 2 and not stats.cancelled
        _RECORDINGS[alg] = rec
    return _RECORDINGS[alg]


@pytest.mark.parametrize("alg", list(PHASES))
def test_every_phase_polls(alg, small_chunks):
    rec = recorded_render(alg)
    phases = {ph for _, ph, _ in rec.polls} - {"between_passes"}
    assert phases == PHASES[alg], f"{alg}: phases that polled: {sorted(phases)}"
    for phase in PHASES[alg]:
        n = sum(1 for _, ph, _ in rec.polls if ph == phase)
        assert n >= 2, f"{alg}: {phase} polled only {n} times in 2 passes"


@pytest.mark.parametrize("alg", list(PHASES))
def test_work_between_polls_is_bounded_by_count(alg, small_chunks):
    rec = recorded_render(alg)
    rays = np.array([r for _, _, r in rec.polls])
    steps = np.diff(rays)
    for i, step in enumerate(steps):
        phase = rec.polls[i][1]
        bound = max_rays_after_poll(alg, phase)
        assert step <= bound, (f"{alg}: {step} rays after a poll in {phase} before the next poll "
                               f"(in {rec.polls[i + 1][1]}); the chunk sizes allow {bound}")
    # The bounds have teeth: each phase of a pass is more than one bound's worth of work, so
    # a loop in it that stopped polling would exceed its bound.  (lt's camera subpaths only
    # look for emission seen directly: one ray per pixel, far below the bidirectional bound.)
    for phase in PHASES[alg] - {"tree_build"} - ({"camera_paths"} if alg == "lt" else set()):
        passes = len({p for p, ph, _ in rec.polls if ph == phase})      # probes run in pass 0 only
        work = sum(steps[i] for i in range(len(steps)) if rec.polls[i][1] == phase) / passes
        assert work > max_rays_after_poll(alg, phase), \
            f"{alg}: {phase} is too small to tell ({work:.0f} rays per pass)"


def _stop_cases():
    for alg in ("pt", "pm", "sppm", "vcm"):
        for phase in sorted(PHASES[alg]):
            yield pytest.param(alg, phase, id=f"{alg}-{phase}")


@pytest.mark.parametrize("alg,phase", list(_stop_cases()))
def test_stop_requested_in_a_phase_ends_the_render_at_the_next_poll(alg, phase, small_chunks):
    """The stop is requested while a chunk of ``phase`` runs (after the middle poll of the
    phase in the last pass that has it); the next poll must end the render: nothing polls
    or traces after it, and the image is finite, non-negative and keeps the finished pass."""
    polls = recorded_render(alg).polls
    at_pass = max(p for p, ph, _ in polls if ph == phase)
    n = sum(1 for p, ph, _ in polls if p == at_pass and ph == phase)
    rec = PollRecorder(request_at=(phase, at_pass, (n + 1) // 2))
    image, stats = render(cornell_scene(size=32), RenderSettings.from_mapping(dict(SETTINGS, algorithm=alg)),
                          on_pass=rec.on_pass, should_stop=rec)
    assert rec.requested_after is not None, f"{alg}: no poll in {phase} in pass {at_pass}"
    assert rec.answered_true == 1, f"{alg}: {rec.answered_true - 1} polls after the one that saw the stop"
    assert len(rec.polls) == rec.requested_after + 1, "the render went on polling after the stop"
    assert rec.accel.rays_traced == rec.polls[-1][2], "rays were traced after the poll that saw the stop"
    assert stats.cancelled and stats.passes == at_pass
    assert np.all(np.isfinite(image)) and image[..., :3].min() >= 0.0
    if at_pass:
        assert image[..., :3].mean() > 0.0, "the finished pass was lost"


def test_kd_tree_build_is_polled_while_it_runs():
    """The photon map's kd-tree builds in a worker thread (scipy releases the GIL) and the
    stop check runs while it does: a stop during the build cancels without waiting for it."""
    from kaustika.core.photons import build_tree
    from kaustika.core.render import Cancelled
    points = np.random.default_rng(0).random((2_000_000, 3)).astype(np.float32)
    seen = []

    def poll():
        seen.append(threading.active_count())
        if len(seen) == 2:
            raise Cancelled()

    before = threading.active_count()
    with pytest.raises(Cancelled):
        build_tree(points, poll, interval=0.001)
    assert len(seen) == 2 and all(n > before for n in seen), "polled while the build thread ran"
    tree = build_tree(points[:1000], lambda: None)
    assert tree.n == 1000
