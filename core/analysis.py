"""Which light-transport effects can occur in a scene, decided before rendering.

From the exported arrays and two cheap probes with the real tracer:
  * a camera probe (a 32 x 32 grid of primary rays followed through specular bounces)
    tells whether the camera sees diffuse surfaces directly and/or through specular ones;
  * a photon probe (PROBE_PHOTONS photons traced until their first non-specular hit)
    tells whether light reaches a diffuse surface through specular ones (caustics).
Effects (plain names, as the render stats report them):
  direct_<kind>  direct light from each kind of emitter present
  indirect       diffuse inter-reflection (diffuse surfaces, bounces > 0)
  caustics       LS+D: a specular surface light reaches and that reaches a diffuse one
  volume_caustics  L S+ V in the world's fog: light focused by specular surfaces into open fog
                 (the photon probe's caustic photons that scatter in a medium)
  sds            caustics seen through specular surfaces (camera -> S+ -> D <- S+ <- light)
  transmission   refractive surfaces
  emissive_meshes, environment
A probe can miss a rare path; it never invents one, so a skipped effect is cheap to be wrong
about only where its contribution is tiny.  ``auto`` picks the algorithm from the result:
pt without caustics, pm with caustics, sppm with SDS paths (the best of our algorithms on
the benchmark's SDS scene at equal time), and pm for indirect light from lamps alone.  In
media: pm where light is focused into the world's fog (volume caustics), pt otherwise.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .bsdf import BSDF, DELTA_ALPHA
from .lights import KIND_LAMP, KIND_TRIANGLE, KIND_WORLD
from .photons import VolumeBatch, emit, trace_photons
from .sampling import rng_for
from .scene import LIGHT_KIND_NAMES

PROBE_PHOTONS = 20_000
CAMERA_PROBE = 32


@dataclass
class SceneEffects:
    enabled: dict = field(default_factory=dict)    # name -> reason
    skipped: dict = field(default_factory=dict)
    camera_sees_through_specular: bool = False
    caustic_photons_found: int = 0
    volume_caustic_photons_found: int = 0

    def on(self, name: str) -> bool:
        return name in self.enabled

    def as_dict(self) -> dict:
        return {"enabled": list(self.enabled), "skipped": list(self.skipped),
                "reasons": {**self.enabled, **self.skipped}}


def specular_materials(materials) -> np.ndarray:
    """Materials with a delta lobe (smooth glass, mirrors, smooth coats)."""
    rough = materials.roughness.astype(np.float64)
    mirror = (rough * rough < DELTA_ALPHA) & ((materials.metallic > 0) | (materials.specular > 0))
    specular = (materials.transmission > 0) | mirror
    if len(materials.null_surface) == materials.count:
        specular &= ~materials.null_surface     # a medium's boundary does not bend light
    return specular


def analyse(ctx, settings) -> SceneEffects:
    scene = ctx.scene
    lights = ctx.lights
    mats = scene.materials
    fx = SceneEffects()
    used = scene.geometry.used_materials() if scene.geometry.count else np.zeros(0, np.int64)
    spec = specular_materials(mats)[used] if len(used) else np.zeros(0, bool)
    opaque = (1 - mats.metallic[used]) * (1 - mats.transmission[used]) if len(used) else np.zeros(0)
    diffuse = (opaque > 0) & (np.max(mats.base_color[used], axis=1) > 0) if len(used) else np.zeros(0, bool)

    # Direct light, per kind of emitter present (with power).
    if lights.empty:
        fx.skipped["direct"] = "the scene has no lights"
    powered = lights.power > 0
    for kind_name, kinds in (("lamp", KIND_LAMP), ("emissive_meshes", KIND_TRIANGLE), ("environment", KIND_WORLD)):
        rows = np.nonzero((lights.kind == kinds) & powered)[0]
        if kinds == KIND_LAMP:
            for k in np.unique(lights.lights.kind[lights.index[rows]]) if len(rows) else []:
                fx.enabled[f"direct_{LIGHT_KIND_NAMES[int(k)]}"] = f"{LIGHT_KIND_NAMES[int(k)]} lights present"
        elif len(rows):
            fx.enabled[kind_name] = "emissive materials present" if kinds == KIND_TRIANGLE else "the world emits light"
        else:
            fx.skipped[kind_name] = "no emissive materials" if kinds == KIND_TRIANGLE else "the world is black"

    if lights.empty:
        fx.skipped["indirect"] = "the scene has no lights"
    elif not np.any(diffuse):
        fx.skipped["indirect"] = "no diffuse surface to reflect light"
    elif int(settings.max_depth) < 1:
        fx.skipped["indirect"] = "max_depth = 0 (direct light only)"
    else:
        fx.enabled["indirect"] = "diffuse surfaces and bounces > 0"

    if ctx.media is not None:
        named = sorted({scene.media.names[m] for m in np.unique(ctx.media.media_used) if m >= 0})
        if ctx.media.world_medium >= 0:
            named.insert(0, f"world: {scene.media.names[ctx.media.world_medium]}")
        fx.enabled["media"] = "participating media present (" + ", ".join(named) + ")"
    else:
        fx.skipped["media"] = "no participating medium"

    walkers = [mats.names[m] for m in used if len(mats.subsurface) == mats.count and mats.subsurface[m] > 0]
    if walkers:
        fx.enabled["subsurface"] = ("subsurface scattering in " + ", ".join(f"'{n}'" for n in walkers)
                                    + " (pt and the photon mappers random-walk inside; lt, bpt, bpm and vcm draw it "
                                    "diffuse)")
    else:
        fx.skipped["subsurface"] = "no subsurface material"

    if np.any(mats.transmission[used] > 0) if len(used) else False:
        fx.enabled["transmission"] = "refractive materials present"
    else:
        fx.skipped["transmission"] = "no refractive material"

    if not np.any(spec):
        fx.skipped["caustics"] = "no specular surface"
        fx.skipped["sds"] = "no specular surface"
        return fx
    if lights.empty:
        fx.skipped["caustics"] = fx.skipped["sds"] = "the scene has no lights"
        return fx
    fx.caustic_photons_found, fx.volume_caustic_photons_found = _photon_probe(ctx, settings)
    fx.camera_sees_through_specular = _camera_probe(ctx)
    if ctx.media is not None:
        if fx.volume_caustic_photons_found:
            fx.enabled["volume_caustics"] = (f"light is focused by specular surfaces into the world's fog "
                                             f"({fx.volume_caustic_photons_found} of {PROBE_PHOTONS} probe photons)")
        else:
            fx.skipped["volume_caustics"] = "no probe photon scattered in the world's fog after specular bounces only"
    if fx.caustic_photons_found:
        fx.enabled["caustics"] = (f"light reaches diffuse surfaces through specular ones "
                                  f"({fx.caustic_photons_found} of {PROBE_PHOTONS} probe photons)")
        if fx.camera_sees_through_specular:
            fx.enabled["sds"] = "the camera sees diffuse surfaces through specular ones"
        else:
            fx.skipped["sds"] = "the camera sees no diffuse surface through a specular one"
    else:
        fx.skipped["caustics"] = f"no probe photon ({PROBE_PHOTONS}) reached a diffuse surface through a specular one"
        fx.skipped["sds"] = "no caustics"
    return fx


def _photon_probe(ctx, settings) -> tuple[int, int]:
    """(caustic photons stored on diffuse surfaces, L S+ V photons scattered in the world's fog
    alone: inside no bounded medium; 0 without media)."""
    rng = rng_for(settings.seed, 2**21, 11)
    # With the lamps' ray visibility bits: a caustic only lamps hidden from its bounces make
    # does not turn the caustic work on.
    media = ctx.media
    o, d, flux, hidden, infinite = emit(ctx.lights, PROBE_PHOTONS, rng, with_hidden=True, with_infinite=True)
    volume = [] if media is not None else None
    _, caustic = trace_photons(ctx, o, d, flux, rng, min(int(settings.photon_max_depth), 8), caustic_only=True,
                               hidden=hidden, volume=volume, infinite=infinite)
    in_fog = 0
    if volume and media.world_medium >= 0:
        vol = VolumeBatch.concat(volume)
        stacks = media.stacks_at(vol.position.astype(np.float64))
        # Only the world's medium there (a bounded medium -- murky water in its glass -- is
        # small beside pm's volume estimate and reads low near its boundary: pt stays).
        in_fog = int(np.count_nonzero((stacks[:, 0] == media.world_medium) & np.all(stacks[:, 1:] < 0, axis=1)))
    return len(caustic), in_fog


def _camera_probe(ctx) -> bool:
    cam = ctx.camera
    n_side = CAMERA_PROBE
    xs = (np.arange(n_side) + 0.5) / n_side
    px = np.minimum((xs * cam.region_width).astype(np.int64), cam.region_width - 1)
    py = np.minimum((xs * cam.region_height).astype(np.int64), cam.region_height - 1)
    pixels = (py[:, None] * cam.region_width + px[None, :]).ravel()
    rng = np.random.default_rng(0)
    o, d, _ = cam.primary(pixels, rng.random((len(pixels), cam.sample_dimensions)))
    mats = ctx.scene.materials
    through = np.zeros(len(o), bool)
    for _ in range(8):
        hits = ctx.accel.intersect(o, d)
        h = np.nonzero(hits.hit)[0]
        if len(h) == 0:
            return False
        p, ng, ns, mat = ctx.surface(hits.prim[h], hits.u[h], hits.v[h])
        bsdf = BSDF(mats, mat, -d[h], ng, ns)
        if np.any(through[h] & ~bsdf.delta_only):
            return True
        wi, weight, _, delta = bsdf.sample(rng.random((len(h), 3)))
        keep = np.nonzero(delta & np.any(weight > 0, axis=1))[0]
        o = ctx.accel.spawn(p[keep], ng[keep], wi[keep])
        d = wi[keep]
        through = np.ones(len(keep), bool)
    return False


def choose_algorithm(fx: SceneEffects, pinhole: bool) -> tuple[str, str]:
    """auto: the algorithm for the effects found, and why."""
    if fx.on("media"):
        if fx.on("volume_caustics"):
            # Measured (BENCHMARKS.md section 14, scenes/fog_caustic.blend, equal time 30 s):
            # pm 0.0087x and 0.021x Cycles' relMSE in two runs, pt 0.83x and 1.42x (Cycles' and pt's error
            # is fireflies, which swing from run to run; pm's relMSE was 1.17-1.18 both times).
            return "pm", ("participating media with light focused into the fog by specular surfaces (volume "
                          "caustics): photon mapping with volume photons")
        return "pt", ("participating media: path tracing with distance sampling (pm's volume estimate reads low "
                      "near media boundaries; it is picked for volume caustics in the world's fog)")
    if fx.on("sds"):
        # Measured (BENCHMARKS.md section 7, glass caustic, equal time): sppm 0.32x Cycles'
        # relMSE, vcm 0.42x, bpt 1.47x; sppm also needs no camera connection.
        return "sppm", "caustics are seen through specular surfaces (SDS paths): stochastic PPM resolves them"
    if fx.on("caustics"):
        return "pm", "caustics exist: photon mapping with a caustic map"
    # Without caustics pt is the one to beat: measured (BENCHMARKS.md sections 7 and 9) on
    # the lamp-lit Cornell box, pt's efficiency is 1.4x pm's at 15 s and 1.8x at 30 s, and
    # 1.05x on the one lit by an emissive quad.
    return "pt", ("no caustics: path tracing converges without bias and fastest" if fx.on("indirect") else
                  "direct light only: path tracing")
