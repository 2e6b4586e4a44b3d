"""Integrators by name.  Each is one module with one class exposing ``name`` and
``render_pass(pass_index, film)``; :func:`make_integrator` resolves the user's choice."""
from __future__ import annotations

from ..settings import RenderSettings, SettingsError


def make_integrator(scene, settings: RenderSettings, stats, should_stop):
    algorithm = settings.algorithm
    if algorithm == "auto":
        # The scene analysis (issue 7) will choose; until then the path tracer is the
        # only algorithm and the choice says so.
        algorithm = "pt"
        stats.counters.setdefault("auto_choice", 0)
        note = "auto: chose 'pt' (the only algorithm available yet)"
        if note not in stats.warnings:
            stats.warnings.append(note)
    if algorithm == "pt":
        from .path_tracer import PathTracer
        return PathTracer(scene, settings, stats, should_stop)
    if algorithm == "pm":
        from .photon_mapping import PhotonMapper
        return PhotonMapper(scene, settings, stats, should_stop)
    if algorithm in ("ppm", "sppm", "pppm"):
        from .progressive import ProgressivePhotonMapper
        return ProgressivePhotonMapper(scene, settings, stats, should_stop, mode=algorithm)
    if algorithm in ("lt", "bpt", "bpm", "vcm"):
        from .vcm import VertexMerging
        return VertexMerging(scene, settings, stats, should_stop, mode=algorithm)
    raise SettingsError(f"setting 'algorithm': {algorithm!r} is not implemented")
