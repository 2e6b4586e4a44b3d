"""Integrators by name.  Each is one module with one class exposing ``name`` and
``render_pass(pass_index, film)``; :func:`make_integrator` resolves the user's choice."""
from __future__ import annotations

import numpy as np

from ..analysis import analyse, choose_algorithm
from ..settings import RenderSettings, SettingsError
from .common import RenderContext
from .path_tracer import PathTracer
from .photon_mapping import PhotonMapper
from .progressive import ProgressivePhotonMapper
from .vcm import VertexMerging


# The algorithms that carry light through participating media (core.media): pt, pm with
# volume photons (core.integrators.photon_mapping) and the progressive photon mappers with
# medium visible points (core.integrators.progressive), the photon methods except in media
# that emit light (they emit no photons from volume emission: those render with pt, with a
# warning).
MEDIA_ALGORITHMS = ("pt", "pm", "ppm", "sppm", "pppm")
PHOTON_MEDIA_ALGORITHMS = ("pm", "ppm", "sppm", "pppm")
# The algorithms whose camera paths random-walk inside materials with subsurface
# (core.subsurface): pt's go on from the walk's exit, pm's and the progressive photon
# mappers' end there (a terminal vertex, a visible point).  lt, bpt, bpm and vcm draw the
# subsurface share as diffuse where their camera paths meet it.  Every photon method's
# photons walk (core.photons).
SUBSURFACE_ALGORITHMS = ("pt", "pm", "ppm", "sppm", "pppm")


def make_integrator(scene, settings: RenderSettings, stats, should_stop, effects=None, accelerators=None):
    """Build the integrator the settings name, after the scene analysis (core.analysis):
    ``auto`` picks the algorithm from it, and every algorithm skips the effects that cannot
    occur.  The analysis and the choice are recorded in ``stats.effects`` and warnings.
    ``effects``: an analysis already made (a worker process gets the main process's,
    core.processes); the integrator keeps it as ``scene_effects``.  ``accelerators``: an
    Embree scene to reuse (core.accel.AcceleratorCache)."""
    ctx = RenderContext(scene, stats, accelerators)
    if effects is None:
        effects = analyse(ctx, settings)
    stats.effects = effects.as_dict()
    algorithm = settings.algorithm
    if algorithm == "auto":
        algorithm, why = choose_algorithm(effects, ctx.camera.is_pinhole)
        stats.auto_choice = {"algorithm": algorithm, "reason": why}
    if ctx.media is not None and algorithm not in MEDIA_ALGORITHMS:
        stats.warnings.append(f"participating media are rendered by {', '.join(MEDIA_ALGORITHMS)} only so far: "
                              f"rendering with pt instead of {algorithm}")
        algorithm = "pt"
    if ctx.media is not None and algorithm in PHOTON_MEDIA_ALGORITHMS \
            and np.any(ctx.media.emission[ctx.media.used_media()] > 0.0):
        stats.warnings.append(f"{algorithm} emits no photons from volume emission: media that emit light are rendered "
                              f"by pt only so far: rendering with pt instead of {algorithm}")
        algorithm = "pt"
    # With the analysis switched off nothing is skipped (the analysis is still reported).
    kwargs = dict(ctx=ctx, effects=effects if settings.scene_analysis else None)
    integrator = _construct(algorithm, scene, settings, stats, should_stop, kwargs)
    integrator.scene_effects = effects
    return integrator


def _construct(algorithm, scene, settings, stats, should_stop, kwargs):
    if algorithm == "pt":
        return PathTracer(scene, settings, stats, should_stop, **kwargs)
    if algorithm == "pm":
        return PhotonMapper(scene, settings, stats, should_stop, **kwargs)
    if algorithm in ("ppm", "sppm", "pppm"):
        return ProgressivePhotonMapper(scene, settings, stats, should_stop, mode=algorithm, **kwargs)
    if algorithm in ("lt", "bpt", "bpm", "vcm"):
        return VertexMerging(scene, settings, stats, should_stop, mode=algorithm, **kwargs)
    raise SettingsError(f"setting 'algorithm': {algorithm!r} is not implemented")
