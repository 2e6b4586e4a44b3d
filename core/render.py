"""The render loop: passes of an integrator until the pass count or time budget is met.

The engine (or a test) calls :func:`render` with two plain callbacks, so the core never
calls back into Blender: ``on_pass(image, progress)`` receives the whole current estimate
after every pass, ``should_stop()`` is polled between passes and inside long ones.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .film import Film
from .scene import Scene
from .settings import RenderSettings


@dataclass
class Progress:
    pass_index: int          # passes finished so far
    passes_total: int        # 0 = bounded by time only
    elapsed: float
    time_limit: float
    fraction: float          # 0..1, by passes or by time, whichever is nearer its end
    message: str


@dataclass
class RenderStats:
    algorithm: str = ""
    passes: int = 0
    cancelled: bool = False
    phases: dict = field(default_factory=dict)       # phase name -> seconds
    counters: dict = field(default_factory=dict)     # rays traced, photons, ...
    warnings: list = field(default_factory=list)
    dropped_samples: int = 0
    # Scene analysis: {"enabled": [...], "skipped": [...], "reasons": {name: why}}.
    effects: dict = field(default_factory=lambda: {"enabled": [], "skipped": [], "reasons": {}})
    auto_choice: dict = field(default_factory=dict)   # {"algorithm", "reason"} when auto

    def add_time(self, phase: str, seconds: float) -> None:
        self.phases[phase] = self.phases.get(phase, 0.0) + seconds

    def count(self, name: str, amount: int) -> None:
        self.counters[name] = self.counters.get(name, 0) + int(amount)

    def as_dict(self) -> dict:
        return {
            "algorithm": self.algorithm, "passes": self.passes, "cancelled": self.cancelled,
            "phases": {k: round(v, 6) for k, v in self.phases.items()},
            "counters": dict(self.counters), "warnings": list(self.warnings),
            "dropped_samples": self.dropped_samples,
            "effects": {k: (list(v) if isinstance(v, list) else dict(v)) for k, v in self.effects.items()},
            "auto": dict(self.auto_choice),
        }


class Cancelled(Exception):
    """Raised inside a pass when ``should_stop`` turns true.  The chunks of the pass already
    added to the film stay: the film counts samples per pixel, so each pixel is still an
    unbiased average and a cancelled first pass still shows what it reached."""


def render(scene: Scene, settings: RenderSettings,
           on_pass: Callable[[np.ndarray, Progress], None] | None = None,
           should_stop: Callable[[], bool] = lambda: False,
           stats: RenderStats | None = None) -> tuple[np.ndarray, RenderStats]:
    """Render ``scene``; returns the final RGBA image (row 0 on top) and the stats."""
    from .integrators import make_integrator

    stats = stats or RenderStats()
    stats.warnings.extend(w for w in scene.warnings if w not in stats.warnings)
    x0, y0, x1, y1 = scene.camera.render_region
    film = Film(x1 - x0, y1 - y0)
    start = time.perf_counter()
    passes_total = int(settings.passes)
    time_limit = float(settings.time_limit)
    pass_index = 0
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

    integrator = make_integrator(scene, settings, stats, stop_inside_pass)
    stats.algorithm = integrator.name
    try:
        while True:
            if should_stop():
                stats.cancelled = True
                break
            t0 = time.perf_counter()
            try:
                integrator.render_pass(pass_index, film)
            except Cancelled:
                stats.cancelled = not budget["hit"]
                break
            budget["first_pass_done"] = True
            stats.add_time("camera_passes", time.perf_counter() - t0)
            pass_index += 1
            stats.passes = pass_index
            elapsed = time.perf_counter() - start
            fraction = 0.0
            if passes_total:
                fraction = pass_index / passes_total
            if time_limit:
                fraction = max(fraction, elapsed / time_limit)
            done = (passes_total and pass_index >= passes_total) or (time_limit and elapsed >= time_limit)
            if on_pass is not None:
                total = f"/{passes_total}" if passes_total else ""
                msg = f"Pass {pass_index}{total} | {integrator.name} | {elapsed:.1f} s"
                if stats.auto_choice:
                    msg = msg.replace(f"| {integrator.name} |", f"| auto: {integrator.name} |")
                if time_limit:
                    msg += f" of {time_limit:.0f} s"
                on_pass(film.image(), Progress(pass_index, passes_total, elapsed, time_limit, min(fraction, 1.0), msg))
            if done:
                break
    finally:
        stats.dropped_samples = film.dropped + getattr(film, "progressive_dropped", 0)
        if stats.dropped_samples:
            msg = f"{stats.dropped_samples} non-finite or negative samples were discarded"
            if msg not in stats.warnings:
                stats.warnings.append(msg)
    return film.image(), stats
