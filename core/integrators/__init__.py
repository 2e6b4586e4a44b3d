"""Integrators by name.  Each is one module with one class exposing ``name`` and
``render_pass(pass_index, film)``; :func:`make_integrator` resolves the user's choice."""
from __future__ import annotations

import numpy as np

from ..analysis import analyse, choose_algorithm
from ..settings import RenderSettings, SettingsError
from ..media import VolumeEmitters
from .common import RenderContext
from .path_tracer import PathTracer
from .photon_mapping import PhotonMapper
from .progressive import ProgressivePhotonMapper
from .vcm import VertexMerging


# The algorithms that carry light through participating media (core.media): pt, pm with
# volume photons (core.integrators.photon_mapping) and the progressive photon mappers with
# medium visible points (core.integrators.progressive).  Media inside meshes that emit light
# emit photons (core.media.VolumeEmitters); the world's volume emission (infinite glowing fog)
# emits none, so the photon methods render such a world with pt, with a warning.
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
    if ctx.media is not None and algorithm in PHOTON_MEDIA_ALGORITHMS:
        why = _volume_emission_not_covered(ctx, settings, algorithm)
        if why:
            stats.warnings.append(f"{why}: rendering with pt instead of {algorithm}")
            algorithm = "pt"
    # With the analysis switched off nothing is skipped (the analysis is still reported).
    kwargs = dict(ctx=ctx, effects=effects if settings.scene_analysis else None)
    integrator = _construct(algorithm, scene, settings, stats, should_stop, kwargs)
    integrator.scene_effects = effects
    return integrator


def _volume_emission_not_covered(ctx, settings, algorithm) -> str:
    """Why the photon method ``algorithm`` cannot render the scene's volume emission ('' if
    it can): the world's medium emits (no finite volume to start photons in), an emitting
    medium's meshes enclose no volume, or pm gathers nothing (the light of emitting media
    reaches its surfaces through the final-gather rays only)."""
    media = ctx.media
    world = media.world_medium
    if world >= 0 and np.any(media.emission[world] > 0.0):
        return (f"{algorithm} emits no photons from the world's volume emission (infinite glowing fog has no volume "
                "to start them in): it is rendered by pt only so far")
    emitting = VolumeEmitters.emitting_media(media)
    if not emitting:
        return ""
    covered = set() if ctx.volume_emitters is None else {int(m) for m in ctx.volume_emitters.medium}
    if set(emitting) - covered:
        return (f"{algorithm} emits photons only from emitting media whose meshes enclose a volume; an emitting "
                "medium's meshes enclose none (open or flat)")
    if algorithm == "pm" and int(settings.final_gather_rays) <= 0:
        return ("pm with final_gather_rays = 0 leaves out the light of emitting media on surfaces (final gathering "
                "carries it)")
    return ""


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
