"""One frame over many machines: pass subsets, part files and their exact merge.

Part K of N renders the passes K-1, K-1+N, K-1+2N, ... (0-based) of the whole render.
Every pass is seeded by its global index (core.sampling.rng_for) and every per-pass
quantity that depends on the index (pppm's and VCM's radius schedule) is taken from it,
so a pass is the same wherever it is rendered.  A part writes its film's sums (not a
normalised image) to a part file; adding the parts' sums gives the film one machine
rendering every pass makes, up to the order of the float64 additions.

Only algorithms whose passes are independent can be split (Integrator.independent_passes:
pt, pm, pppm, lt, bpt, bpm, vcm).  sppm and ppm are refused: their passes refine per-pixel
statistics (radius R, photon count N, flux tau) that pass i takes from passes 0..i-1, so
pass i cannot be rendered without them; averaging independent chains instead would give a
different, more biased image (each chain's radius shrinks over 1/N of the passes), not the
render that was asked for.  pppm is the same estimator with one global radius schedule and
splits exactly.

A part file is a NumPy .npz (no new dependency): the film's ``sum``, ``splat`` and
``samples`` arrays and a JSON ``header``: format, Kaustika version (blender_manifest.toml),
a digest of the scene arrays, the settings that change the image, resolution and render
region, the resolved algorithm, part K/N, the total pass count, the pass indices rendered
(complete and cut short), splat passes, dropped samples and the counters that add up
(rays, photons).  :func:`merge_parts` refuses parts that do not belong together with a
one-line reason, and reports missing parts; the merge of the parts present is still a
valid image (the film averages what it has: samples are counted per pixel, light-tracing
splats per pass).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field

import numpy as np

from .film import Film

PART_FORMAT = 1
PART_SUFFIX = ".kpart.npz"
# Settings that decide how long or where a render runs, never what a pass computes.
RUN_SETTINGS = ("passes", "time_limit", "processes", "part_count", "part_index")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class PartError(ValueError):
    """A part file that cannot be read or merged; the message is the one-line reason."""


@dataclass(frozen=True)
class PartSpec:
    """Part ``index`` (1-based) of ``count``: passes index-1, index-1+count, ..."""
    index: int
    count: int

    @classmethod
    def parse(cls, text: str) -> "PartSpec":
        try:
            k, n = (int(x) for x in str(text).split("/"))
        except ValueError:
            raise PartError(f"part {text!r}: expected K/N, e.g. 2/3") from None
        if not 1 <= k <= n:
            raise PartError(f"part {text!r}: K must be 1..N")
        return cls(k, n)

    @classmethod
    def from_settings(cls, settings) -> "PartSpec | None":
        """The part the settings ask for, or None for a whole render."""
        if int(settings.part_count) <= 0:
            return None
        return cls(int(settings.part_index), int(settings.part_count))

    @property
    def first(self) -> int:
        return self.index - 1

    def pass_index(self, j: int) -> int:
        """Global index of this part's ``j``-th pass."""
        return self.first + j * self.count

    def share(self, passes_total: int) -> int:
        """How many of ``passes_total`` passes are this part's (0 total: unbounded, 0)."""
        return len(range(self.first, passes_total, self.count)) if passes_total else 0

    def __str__(self):
        return f"{self.index}/{self.count}"


def part_file_for(image_path: str) -> str:
    """Where the part file of a render whose image goes to ``image_path`` is written."""
    return os.path.splitext(image_path)[0] + PART_SUFFIX


def kaustika_version() -> str:
    import tomllib
    try:
        with open(os.path.join(ROOT, "blender_manifest.toml"), "rb") as f:
            return str(tomllib.load(f)["version"])
    except (OSError, KeyError, ValueError):
        return "unknown"


def scene_digest(scene) -> str:
    """SHA-256 of the scene's arrays and numbers (geometry, materials, textures, lights,
    camera, world).  Strings are left out: warnings and texture paths differ between
    machines that export the same scene."""
    h = hashlib.sha256()

    def feed(obj):
        if isinstance(obj, np.ndarray):
            h.update(f"a{obj.dtype.str}{obj.shape}".encode())
            h.update(np.ascontiguousarray(obj).tobytes())
        elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            for f in dataclasses.fields(obj):
                if f.name != "warnings":
                    h.update(f.name.encode())
                    feed(getattr(obj, f.name))
        elif isinstance(obj, (list, tuple)):
            h.update(b"[%d" % len(obj))
            for item in obj:
                feed(item)
        elif isinstance(obj, dict):
            for key in sorted(obj, key=str):
                h.update(str(key).encode())
                feed(obj[key])
        elif isinstance(obj, str):
            h.update(b"s")
        elif obj is None or isinstance(obj, (bool, int, float, np.generic)):
            h.update(repr(obj).encode())
        elif hasattr(obj, "__dict__"):
            feed(vars(obj))
        else:
            h.update(repr(type(obj)).encode())

    feed(scene)
    return h.hexdigest()


def image_settings(settings, algorithm: str) -> dict:
    """The settings that change what a pass computes, with the algorithm resolved."""
    values = {k: v for k, v in settings.values.items() if k not in RUN_SETTINGS}
    values["algorithm"] = algorithm
    return values


def write_part(path: str, film: Film, scene, settings, stats, extra: dict | None = None) -> str:
    """Write the part file of a finished part render (core.render.render_film)."""
    part = PartSpec.from_settings(settings)
    if part is None:
        raise PartError("not a part render (part_count is 0)")
    x0, y0, x1, y1 = scene.camera.render_region
    counters = stats.summed_counters()
    if "rays" in stats.counters:
        counters["rays"] = int(stats.counters["rays"])
    header = {
        "format": PART_FORMAT, "kaustika_version": kaustika_version(),
        "scene_digest": scene_digest(scene), "settings": image_settings(settings, stats.algorithm),
        "algorithm": stats.algorithm, "resolution": [int(scene.camera.width), int(scene.camera.height)],
        "region": [int(x0), int(y0), int(x1), int(y1)],
        "part": [part.index, part.count], "passes_total": int(settings.passes),
        "passes": sorted(int(i) for i in stats.pass_indices),
        "partial_passes": sorted(int(i) for i in stats.partial_passes),
        "splat_passes": int(film.splat_passes), "dropped": int(film.dropped),
        "light_passes": list(film.light_passes),
        "counters": {k: int(v) for k, v in counters.items()}, **(extra or {}),
    }
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:     # a file object: np.savez must not append its own .npz
        # The film's sums, and its noise estimate's halves when it has them (core.film).
        arrays = {k: np.asarray(v) for k, v in film.sums().items() if k not in ("splat_passes", "dropped")}
        np.savez(f, header=np.array(json.dumps(header, sort_keys=True)), **arrays)
    os.replace(tmp, path)          # a merge never sees half a part
    return path


@dataclass
class Part:
    path: str
    header: dict
    arrays: dict

    @property
    def spec(self) -> PartSpec:
        return PartSpec(*self.header["part"])


def read_part(path: str) -> Part:
    name = os.path.basename(path)
    if not os.path.isfile(path):
        raise PartError(f"{path}: no such part file")
    try:
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(str(data["header"]))
            arrays = {k: np.asarray(data[k], np.float64) for k in ("sum", "splat", "samples")}
            arrays.update((k, np.asarray(data[k])) for k in data.files if k not in arrays and k != "header")
    except (OSError, ValueError, KeyError) as ex:
        raise PartError(f"{name}: not a Kaustika part file ({type(ex).__name__})") from None
    if header.get("format") != PART_FORMAT:
        raise PartError(f"{name}: part file format {header.get('format')!r}, this Kaustika reads {PART_FORMAT}")
    return Part(path, header, arrays)


# Header fields every part of one render shares, with how a mismatch is named.
SHARED_FIELDS = (("kaustika_version", "Kaustika version"), ("resolution", "resolution"),
                 ("region", "render region"), ("algorithm", "algorithm"), ("frame", "frame"),
                 ("passes_total", "total pass count"), ("light_passes", "lighting passes"),
                 ("scene_digest", "scene"))


def _mismatch(first: Part, other: Part) -> str | None:
    a, b = first.header, other.header
    for key, label in SHARED_FIELDS:
        if a.get(key) != b.get(key):
            if key == "scene_digest":
                return "is of another scene (its scene arrays differ from those of {first})"
            return f"{label} {b.get(key)} differs from {a.get(key)} in {{first}}"
    if a["part"][1] != b["part"][1]:
        return f"is a part of {b['part'][1]}, not of {a['part'][1]} as {{first}}"
    differ = sorted(k for k in set(a["settings"]) | set(b["settings"])
                    if a["settings"].get(k) != b["settings"].get(k))
    if differ:
        k = differ[0]
        more = f" (and {len(differ) - 1} more)" if len(differ) > 1 else ""
        return f"setting '{k}' is {b['settings'].get(k)!r}, not {a['settings'].get(k)!r} as in {{first}}{more}"
    return None


@dataclass
class Merged:
    film: Film
    header: dict                  # the first part's, for what they share
    parts: list                   # PartSpec of the parts merged
    passes: list                  # complete pass indices merged
    partial_passes: list
    missing: list = field(default_factory=list)      # PartSpec of parts not given
    missing_passes: list = field(default_factory=list)
    counters: dict = field(default_factory=dict)
    absent_files: list = field(default_factory=list)  # paths given that do not exist

    def report(self) -> list[str]:
        """One line per fact a user should see: what was merged, what is missing."""
        h = self.header
        total = h["passes_total"]
        of = f" of {total}" if total else ""
        lines = [f"merged {len(self.passes)}{of} passes from {len(self.parts)} of {h['part'][1]} parts "
                 f"({h['algorithm']}, {self.film.width}x{self.film.height})"]
        if self.partial_passes:
            lines.append(f"{len(self.partial_passes)} pass(es) cut short by a time budget are included "
                         "(their pixels' samples are counted)")
        for path in self.absent_files:
            lines.append(f"{path}: no such part file, merged without it")
        for spec in self.missing:
            lines.append(f"part {spec} is missing: the image lacks its passes")
        return lines

    def stats(self) -> dict:
        return {"algorithm": self.header["algorithm"], "passes": len(self.passes),
                "passes_total": self.header["passes_total"], "pass_indices": self.passes,
                "partial_passes": self.partial_passes,
                "parts": [str(p) for p in self.parts], "missing_parts": [str(p) for p in self.missing],
                "missing_passes": self.missing_passes, "counters": dict(self.counters),
                "absent_files": list(self.absent_files),
                "dropped_samples": int(self.film.dropped), "noise_estimate": self.film.relmse_estimate(),
                "width": self.film.width,
                "height": self.film.height, "warnings": self.report()[1:]}


def merge_parts(paths) -> Merged:
    """Add the parts' film sums; refuses parts of different renders (PartError)."""
    if not paths:
        raise PartError("no part files given")
    # A part that never arrived (a failed machine) leaves the others a valid image: the
    # film averages the samples it has.  A file that is there but unreadable is refused.
    absent = [p for p in paths if not os.path.exists(p)]
    if len(absent) == len(paths):
        raise PartError(f"{absent[0]}: no such part file" + (f" (nor {len(absent) - 1} others)" if len(absent) > 1 else ""))
    parts = [read_part(p) for p in paths if p not in absent]
    first = parts[0]
    seen: dict[int, Part] = {}
    for part in parts:
        why = _mismatch(first, part)
        if why:
            raise PartError(f"{os.path.basename(part.path)}: "
                            f"{why.replace('{first}', os.path.basename(first.path))}: not parts of one render")
        k = part.spec.index
        if k in seen:
            raise PartError(f"{os.path.basename(part.path)}: part {part.spec} is given twice "
                            f"(also {os.path.basename(seen[k].path)})")
        seen[k] = part
    x0, y0, x1, y1 = first.header["region"]
    film = Film(x1 - x0, y1 - y0, first.header.get("light_passes", ()))
    counters: dict = {}
    for part in parts:
        film.add_sums({**part.arrays, "splat_passes": part.header["splat_passes"],
                       "dropped": part.header["dropped"]})
        for name, value in part.header["counters"].items():
            counters[name] = counters.get(name, 0) + int(value)
    count, total = first.header["part"][1], first.header["passes_total"]
    missing = [PartSpec(k, count) for k in range(1, count + 1) if k not in seen]
    missing_passes = sorted(i for spec in missing for i in range(spec.first, total, count)) if total else []
    return Merged(film, first.header, sorted((p.spec for p in parts), key=lambda s: s.index),
                  sorted(i for p in parts for i in p.header["passes"]),
                  sorted(i for p in parts for i in p.header["partial_passes"]),
                  missing, missing_passes, counters, absent)


def write_exr(path: str, image: np.ndarray, metadata: dict | None = None) -> str:
    """Linear float RGBA EXR (row 0 on top), as the render's own EXR output."""
    import OpenImageIO as oiio
    h, w, c = image.shape
    spec = oiio.ImageSpec(w, h, c, "float")
    spec.channelnames = ("R", "G", "B", "A")[:c]
    spec.attribute("compression", "zip")
    for key, value in (metadata or {}).items():
        spec.attribute(f"kaustika:{key}", str(value))
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    out = oiio.ImageOutput.create(path)
    if out is None or not out.open(path, spec):
        raise PartError(f"{path}: cannot write: {oiio.geterror()}")
    try:
        out.write_image(np.ascontiguousarray(image, np.float32))
    finally:
        out.close()
    return path


def merge_and_write(paths, output: str, stats_path: str | None = None) -> Merged:
    """``kaustika merge``: merge ``paths``, write the EXR (and the stats JSON)."""
    output = os.path.abspath(output)
    if not output.lower().endswith(".exr"):
        raise PartError(f"{output}: the merged image must end in .exr (linear float RGBA)")
    merged = merge_parts(paths)
    write_exr(output, merged.film.image(), {"passes": len(merged.passes), "algorithm": merged.header["algorithm"]})
    if stats_path:
        stats_path = os.path.abspath(stats_path)
        os.makedirs(os.path.dirname(stats_path), exist_ok=True)
        with open(stats_path, "w", encoding="utf-8") as f:
            json.dump({"output": output, "parts_files": [os.path.abspath(p) for p in paths], **merged.stats()},
                      f, indent=2, sort_keys=True)
            f.write("\n")
    return merged
