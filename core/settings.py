"""Every user-facing render setting, defined once.

``engine/properties.py`` turns this table into Blender properties (with the same limits and
tooltips), the command line's ``--set NAME=VALUE`` parses against it, and
:func:`validate` refuses out-of-range values with a reason before any work starts.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

ALGORITHMS = (
    ("auto", "Automatic", "Choose the algorithm from an analysis of the scene"),
    ("pt", "Path Tracing", "Unidirectional path tracing with next-event estimation and MIS"),
    ("pm", "Photon Mapping", "Jensen's photon mapping: caustic and global maps, final gathering"),
    ("sppm", "Stochastic PPM", "Stochastic progressive photon mapping: new visible points every pass"),
    ("ppm", "Progressive PM", "Progressive photon mapping with fixed visible points"),
    ("pppm", "Probabilistic PPM", "Progressive photon mapping with one global radius (Knaus & Zwicker)"),
    ("bpt", "Bidirectional PT", "Bidirectional path tracing (vertex connection) with MIS"),
    ("vcm", "VCM", "Vertex connection and merging: bidirectional path tracing plus photon merging"),
    ("bpm", "Bidirectional PM", "Bidirectional photon mapping: merging at every camera vertex"),
    ("lt", "Light Tracing", "Light tracing: light subpaths connected to the camera"),
)


class SettingsError(ValueError):
    """An invalid setting; the message names the setting and the reason."""


@dataclass(frozen=True)
class Setting:
    name: str
    kind: type            # bool, int, float, str (enum when ``items`` is given)
    default: Any
    label: str
    description: str
    minimum: float | None = None
    maximum: float | None = None
    soft_maximum: float | None = None
    items: tuple = ()
    panel: str = "sampling"

    def parse(self, text: str) -> Any:
        """Parse a command-line value; raises SettingsError with the reason."""
        try:
            if self.kind is bool:
                low = text.strip().lower()
                if low in ("1", "true", "yes", "on"):
                    return True
                if low in ("0", "false", "no", "off"):
                    return False
                raise ValueError(text)
            return self.kind(text)
        except ValueError:
            raise SettingsError(f"setting '{self.name}': cannot read {text!r} as {self.kind.__name__}") from None

    def check(self, value: Any) -> None:
        if self.items and value not in [i[0] for i in self.items]:
            names = ", ".join(i[0] for i in self.items)
            raise SettingsError(f"setting '{self.name}': {value!r} is not one of {names}")
        if self.kind in (int, float):
            if value != value:  # NaN
                raise SettingsError(f"setting '{self.name}': NaN is not a valid value")
            if self.minimum is not None and value < self.minimum:
                raise SettingsError(f"setting '{self.name}': {value} is below the minimum {self.minimum}")
            if self.maximum is not None and value > self.maximum:
                raise SettingsError(f"setting '{self.name}': {value} is above the maximum {self.maximum}")


# Passes before the noise target may stop a render (core.render; the estimate is core.film's).
# The estimate is unbiased for any pass count, but a rare bright path (a firefly, a caustic found by chance) is missing
# from both halves of a few passes, so early estimates are low more often than high, and
# stopping at the first low one favours that luck.  Measured on a point-lit box (pt, 16 x 16,
# 4 seeds): passes x estimate, which independent passes keep constant, is 0.5-0.7 of its
# 128-pass value after 4 passes and 0.75-0.9 after 8.
MIN_NOISE_PASSES = 8


SETTINGS: tuple[Setting, ...] = (
    Setting("algorithm", str, "auto", "Algorithm", "Light transport algorithm", items=ALGORITHMS),
    Setting("passes", int, 64, "Passes",
            "Number of passes to render (0 = no limit, stop on the time budget)", 0, 2**31 - 1, 4096),
    Setting("time_limit", float, 0.0, "Time Limit",
            "Wall-clock budget in seconds (0 = no limit, stop after the passes)", 0.0, 1e7, 3600.0),
    Setting("noise_target", float, 0.0, "Noise Target",
            "Stop once the image's estimated relMSE (its noise, from two halves of the passes; the "
            "metric of 'kaustika report') is at most this (0 = off; checked from the 8th pass on). Not "
            "applied by sppm and ppm, whose photon estimate cannot be split", 0.0, 1e6, 0.1),
    Setting("seed", int, 0, "Seed", "Random seed; the same seed gives the same image", 0, 2**31 - 1),
    Setting("samples_per_pass", int, 1, "Samples per Pass",
            "Camera samples per pixel in each pass (ppm: its visible points per pixel, from its one "
            "camera pass)", 1, 4096, 64),
    Setting("max_depth", int, 12, "Max Bounces",
            "Maximum number of bounces of a path (as Cycles' Total bounces)", 0, 1024, 64),
    Setting("processes", int, 0, "Processes",
            "Processes that render passes side by side (0 = one per CPU; in Blender, as its Threads "
            "setting, e.g. blender -t N). Path tracing, photon mapping, pppm and the bidirectional "
            "algorithms share out their passes; sppm and ppm refine one estimate in one process",
            0, 1024, 64, panel="performance"),
    Setting("scene_analysis", bool, True, "Skip Impossible Effects",
            "Analyse the scene first and skip the work for effects that cannot occur "
            "(no caustic map without specular surfaces, no gathering without indirect light, ...)"),
    Setting("rr_depth", int, 3, "Russian Roulette Depth",
            "Bounces before Russian roulette may end a path", 0, 1024, 16),
    Setting("denoise", bool, False, "Denoise",
            "Denoise the final image with Open Image Denoise (Blender's own), guided by the first "
            "diffuse surface's albedo and normal; the noisy image is kept as the 'Noisy Image' pass. "
            "Never applied by 'kaustika report', whose measurements must stay unbiased"),
    Setting("caustics_pass", bool, False, "Caustics",
            "Write a 'Caustics' pass: the light that reached diffuse surfaces through specular ones "
            "(what a caustic photon map holds), part of the Diffuse / Glossy / Transmission Indirect "
            "passes. Path tracing and photon mapping produce it", panel="passes"),
    Setting("viewport_passes", int, 32, "Viewport Passes",
            "Passes the rendered viewport renders before it stops (after a first pass at a "
            "quarter of the resolution)", 1, 2**31 - 1, 4096, panel="viewport"),
    Setting("viewport_time", float, 0.0, "Viewport Time Limit",
            "Seconds the rendered viewport renders before it stops (0 = no limit, stop after "
            "the viewport passes)", 0.0, 1e7, 600.0, panel="viewport"),
    Setting("light_samples", int, 4, "Light Samples",
            "Shadow rays per shading point in each pass where photon mapping reads its maps "
            "(stratified over the light); path tracing takes one per bounce", 1, 1024, 64,
            panel="photons"),
    Setting("global_photons", int, 200_000, "Global Photons",
            "Photons emitted for the global map in each pass", 1, 10**9, 10**7, panel="photons"),
    Setting("caustic_photons", int, 200_000, "Caustic Photons",
            "Photons emitted for the caustic map in each pass (0 = no caustic map)", 0, 10**9, 10**7,
            panel="photons"),
    Setting("aim_caustic_photons", bool, True, "Aim Caustic Photons",
            "Emit caustic photons only towards surfaces that can scatter specularly "
            "(Jensen's projection maps); the caustic map is the same, with more photons in it",
            panel="photons"),
    Setting("visibility_culling", bool, True, "Visibility Culling",
            "Store caustic photons only where the camera's lookups can reach them (a sparse camera "
            "probe marks the cells; LuxCore's visibility particles)", panel="photons"),
    Setting("photons_per_estimate", int, 50, "Photons per Estimate",
            "Nearest photons used by one radiance estimate (k)", 1, 10_000, 500, panel="photons"),
    Setting("max_radius", float, 0.0, "Max Search Radius",
            "Largest photon search radius in scene units (0 = automatic from the scene size)",
            0.0, 1e30, 10.0, panel="photons"),
    Setting("final_gather_rays", int, 16, "Final Gather Rays",
            "Gather rays per shading point in each pass (0 = read the global map directly)", 0, 4096, 256,
            panel="photons"),
    Setting("irradiance_cache", bool, True, "Irradiance Cache",
            "Gather the diffuse indirect light at sparse records and interpolate in between "
            "(Ward 1988); off = gather rays at every shading point", panel="photons"),
    Setting("cache_accuracy", float, 0.3, "Cache Accuracy",
            "Irradiance cache error bound a: smaller places more records (more time, less blur)",
            0.01, 2.0, panel="photons"),
    Setting("precompute_radiance", bool, True, "Precomputed Radiance",
            "Precompute radiance at every 8th global photon so a gather ray needs one lookup",
            panel="photons"),
    Setting("photon_max_depth", int, 12, "Photon Max Bounces",
            "Maximum bounces of a photon path", 0, 1024, 64, panel="photons"),
    Setting("photons_per_pass", int, 200_000, "Photons per Pass",
            "Photons emitted in each pass of the progressive algorithms", 1, 10**9, 10**7, panel="progressive"),
    Setting("alpha", float, 0.7, "Alpha",
            "Fraction of new photons kept per pass; radius shrink rate of the progressive algorithms",
            0.01, 1.0, panel="progressive"),
    Setting("initial_radius", float, 0.0, "Initial Radius",
            "Initial gather radius in scene units (0 = automatic from the photon density)",
            0.0, 1e30, 1.0, panel="progressive"),
    Setting("light_paths", int, 0, "Light Paths per Pass",
            "Light subpaths traced per pass by lt/bpt/bpm/vcm (0 = one per pixel)", 0, 10**9, 10**7,
            panel="bidirectional"),
    Setting("radius_factor", float, 0.0, "Radius Factor",
            "Initial merging radius as a fraction of the radius of the sphere around the geometry "
            "(0 = automatic from the light vertices' density; SmallVCM uses 0.003)", 0.0, 1.0, 0.05,
            panel="bidirectional"),
    Setting("vcm_alpha", float, 0.75, "Radius Alpha",
            "Merging radius shrink rate: r_i = r_0 i^((alpha - 1) / 2)", 0.01, 1.0, panel="bidirectional"),
    Setting("mis_heuristic", str, "balance", "MIS Heuristic", "Multiple importance sampling heuristic",
            items=(("balance", "Balance", "Balance heuristic"), ("power", "Power", "Power heuristic, beta = 2")),
            panel="bidirectional"),
    Setting("part_count", int, 0, "Parts",
            "Split the render into this many parts, each rendered on its own machine and merged by "
            "'kaustika merge' (0 = no split: a normal render). A part writes its film's sums to a "
            "part file next to the output image", 0, 2**20, 64, panel="farm"),
    Setting("part_index", int, 1, "Part",
            "Which part this machine renders (1..Parts): passes Part-1, Part-1+Parts, ... of the whole "
            "render, each seeded by its global pass index", 1, 2**20, 64, panel="farm"),
)

SETTINGS_BY_NAME = {s.name: s for s in SETTINGS}


@dataclass
class RenderSettings:
    """The validated values of all settings, with defaults from the table."""
    values: dict = field(default_factory=lambda: {s.name: s.default for s in SETTINGS})

    def __getattr__(self, name: str) -> Any:
        try:
            return self.__dict__["values"][name]
        except KeyError:
            raise AttributeError(name) from None

    @classmethod
    def from_mapping(cls, mapping: dict) -> "RenderSettings":
        """Take known names from ``mapping``; unknown names raise SettingsError."""
        values = {s.name: s.default for s in SETTINGS}
        for name, value in mapping.items():
            if name not in SETTINGS_BY_NAME:
                raise SettingsError(f"unknown setting '{name}' (known: {', '.join(SETTINGS_BY_NAME)})")
            values[name] = value
        settings = cls(values)
        validate(settings)
        return settings

    def replace(self, **changes) -> "RenderSettings":
        return RenderSettings.from_mapping({**self.values, **changes})


def validate(settings: RenderSettings) -> None:
    for s in SETTINGS:
        s.check(settings.values[s.name])
    if settings.values["passes"] == 0 and settings.values["time_limit"] == 0:
        raise SettingsError("passes and time_limit are both 0: the render would never stop; set one of them"
                            + (" (a noise target alone may never be reached)" if settings.values["noise_target"] else ""))
    count, index, passes = (settings.values[n] for n in ("part_count", "part_index", "passes"))
    if count and index > count:
        raise SettingsError(f"setting 'part_index': {index} is above part_count {count}")
    if count and passes and index > passes:
        raise SettingsError(f"part {index}/{count} of {passes} passes would render no pass: "
                            f"use at most {passes} parts")
