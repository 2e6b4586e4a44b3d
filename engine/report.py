"""``kaustika report``: what accuracy costs in time, per algorithm, beside Cycles.

Renders one .blend with every available Kaustika algorithm (``core.settings.ALGORITHMS``,
``auto`` included, so the report grows with the table) and with Cycles, in the same run,
at a ladder of equal wall-clock budgets, and measures each image against a reference
(a given EXR, or a long render made first).  Writes into REPORT_DIR (engine/report_output.py):

    errors.csv        one row per render: algorithm, budget and measured seconds, passes,
                      relMSE, RMSE, mean difference, FLIP (when flip-evaluator imports)
    convergence.png   relMSE against measured seconds, log-log, one line per algorithm,
                      the fitted log-log slope in the legend
    images.png        crop sheet: reference | each budget, one row per algorithm
    errors.png        the same crops as per-pixel relative-squared-error maps
    index.html        ties them together (relative links, the CSV as a table)
    renders/          every render as EXR (linear) and PNG (sRGB preview), a Kaustika
                      render's stats (phases, passes, counters) as JSON; reference.exr
    progress.json     {"state", "fraction", "message", ...} while running (read by the
                      Blender operator); blender.log: what Blender printed

Every render goes through Blender's pipeline (``engine/batch.py``): Kaustika with
``time_limit`` = budget and ``passes`` = 0, Cycles with its ``time_limit`` = budget and a
huge sample count, from the recipe in ``batch.render_cycles``.  Only the rendering needs
bpy (imported lazily); the plots, sheets and HTML are numpy/matplotlib/OpenImageIO.
"""
from __future__ import annotations

import contextlib
import datetime
import json
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field

from ..core.settings import ALGORITHMS
from . import metrics
from .report_output import CSV_COLUMNS, CYCLES, ReportError, write_csv, write_exr, write_outputs, write_png


DEFAULT_BUDGETS = (2.0, 4.0, 8.0, 16.0, 32.0)
REFERENCE_TIME_FACTOR = 8.0         # default reference render: 8 x the largest budget
REFERENCE_SEED_OFFSET = 7919        # the reference's noise is independent of the renders'
CYCLES_SAMPLES = 1 << 24            # "unlimited": Cycles stops on its time limit




# --------------------------------------------------------------------------- options

def kaustika_algorithms() -> list[str]:
    """Every algorithm of core.settings.ALGORITHMS (auto included), in table order."""
    return [item[0] for item in ALGORITHMS]


def available_algorithms() -> list[str]:
    return kaustika_algorithms() + [CYCLES]


def parse_budgets(text: str) -> list[float]:
    try:
        values = [float(v) for v in str(text).replace(" ", "").split(",") if v]
    except ValueError:
        raise ReportError(f"--budgets {text!r}: expected seconds separated by commas, e.g. 2,4,8") from None
    if not values:
        raise ReportError(f"--budgets {text!r}: no budget given")
    for v in values:
        if not (math.isfinite(v) and v > 0):
            raise ReportError(f"--budgets {text!r}: every budget must be a positive number of seconds")
    return sorted(set(values))


def parse_algorithms(text: str | None) -> list[str]:
    known = available_algorithms()
    if text is None or not str(text).strip():
        return known
    names = [n.strip().lower() for n in str(text).split(",") if n.strip()]
    for n in names:
        if n not in known:
            raise ReportError(f"--algorithms: unknown algorithm {n!r} (available: {', '.join(known)})")
    return [n for n in known if n in names]  # table order, no duplicates


def parse_crop(text: str | None):
    if text is None:
        return None
    try:
        x, y, w, h = (int(v) for v in text.split(","))
    except ValueError:
        raise ReportError(f"--crop {text!r}: expected X,Y,W,H in pixels (top-left origin)") from None
    if w < 1 or h < 1 or x < 0 or y < 0:
        raise ReportError(f"--crop {text!r}: X, Y must be >= 0 and W, H >= 1")
    return x, y, w, h


@dataclass
class ReportConfig:
    scene: str
    out_dir: str
    budgets: list = field(default_factory=lambda: list(DEFAULT_BUDGETS))
    algorithms: list = field(default_factory=available_algorithms)
    resolution: tuple | None = None          # (w, h); None = the file's (or the reference's)
    reference: str | None = None             # an EXR to compare against
    reference_algorithm: str = CYCLES        # else: render one first with this ...
    reference_time: float | None = None      # ... for this long (None = 8 x max budget)
    seed: int = 0
    sets: list = field(default_factory=list)  # (name, value) Kaustika settings for every render
    crop: tuple | None = None                # (x, y, w, h) for the sheets; None = centre
    threads: int | None = None               # Cycles threads (None = Blender's automatic)

    def reference_seconds(self) -> float:
        if self.reference_time:
            return float(self.reference_time)
        return REFERENCE_TIME_FACTOR * max(self.budgets)


@dataclass
class Measurement:
    algorithm: str
    budget_seconds: float
    seconds: float | None = None
    passes: int | None = None
    relmse: float | None = None
    rmse: float | None = None
    mean_difference: float | None = None
    flip: float | None = None
    efficiency: float | None = None
    image: str = ""          # EXR, relative to the report directory
    error: str = ""

    def row(self) -> dict:
        out = {}
        for k in CSV_COLUMNS:
            v = getattr(self, k)
            if v is None:
                out[k] = ""
            elif isinstance(v, float):
                out[k] = f"{v:.6g}"
            else:
                out[k] = v
        return out


# --------------------------------------------------------------------------- progress

class ProgressBar:
    """A progress bar on ``stream`` (stderr) plus ``progress.json`` for the Blender operator.

    The work is a plan of steps with expected seconds; a ticker thread redraws the bar
    twice a second while a render (which blocks this thread) runs.  On a non-terminal
    stream one line per step is printed instead of redrawing.
    """

    WIDTH = 28

    def __init__(self, steps: list, path: str | None, stream=None, enabled: bool = True):
        self.steps = steps                       # [(label, expected seconds)]
        self.weights = [max(0.2, s) + 0.5 for _, s in steps]   # + per-render overhead
        self.total = sum(self.weights) or 1.0
        self.path = path
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = bool(enabled and getattr(self.stream, "isatty", lambda: False)())
        self.index = -1
        self.step_start = time.perf_counter()
        self.start = time.perf_counter()
        self.done_weight = 0.0
        self.state = "running"
        self.message = "starting"
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = None

    # the fraction of the planned work done, by time inside the current step
    def fraction(self) -> float:
        if self.state == "done":
            return 1.0
        cur = 0.0
        if 0 <= self.index < len(self.weights):
            w = self.weights[self.index]
            cur = min(time.perf_counter() - self.step_start, 0.95 * w)
        return min(1.0, (self.done_weight + cur) / self.total)

    def __enter__(self):
        self._write()
        if self.tty or self.path:
            self._thread = threading.Thread(target=self._tick, daemon=True)
            self._thread.start()
        return self

    def __exit__(self, exc_type, exc, tb):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        if exc_type is not None and self.state == "running":
            self.state = "failed"
            self.message = f"failed: {exc}"
        self._write(final=True)
        return False

    def begin(self, index: int, message: str) -> None:
        with self._lock:
            if 0 <= self.index < len(self.weights) and self.index != index:
                self.done_weight += self.weights[self.index]
            self.index = index
            self.step_start = time.perf_counter()
            self.message = message
        self._write()

    def finish(self, message: str = "done") -> None:
        with self._lock:
            self.state = "done"
            self.message = message

    def _tick(self):
        while not self._stop.wait(0.5):
            self._write(redraw_only=True)

    def _write(self, final: bool = False, redraw_only: bool = False) -> None:
        with self._lock:
            frac = self.fraction()
            elapsed = time.perf_counter() - self.start
            data = {"state": self.state, "fraction": round(frac, 4), "message": self.message,
                    "step": min(self.index + 1, len(self.steps)), "steps": len(self.steps),
                    "elapsed": round(elapsed, 2), "pid": os.getpid()}
            if self.path:
                tmp = self.path + ".tmp"
                try:
                    with open(tmp, "w", encoding="utf-8") as f:
                        json.dump(data, f)
                    os.replace(tmp, self.path)
                except OSError:
                    pass
            if not self.enabled or (redraw_only and not self.tty):
                return
            bar = "#" * int(round(frac * self.WIDTH))
            eta = ""
            if 0.02 < frac < 1.0:
                eta = f" eta {_clock(elapsed * (1 - frac) / frac)}"
            step = min(self.index + 1, len(self.steps))
            line = (f"[{bar:<{self.WIDTH}}] {100 * frac:3.0f}%  {step}/{len(self.steps)} "
                    f"{self.message}  {_clock(elapsed)}{eta}")
            try:
                if self.tty:
                    self.stream.write("\r\x1b[2K" + line[:160] + ("\n" if final else ""))
                else:
                    self.stream.write(line + "\n")
                self.stream.flush()
            except (OSError, ValueError):
                pass


def _clock(seconds: float) -> str:
    s = int(max(0, seconds))
    return f"{s // 60}:{s % 60:02d}"


@contextlib.contextmanager
def _stdout_to(path: str):
    """Send what Blender prints on file descriptor 1 to ``path`` (keeps the bar readable)."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    with open(path, "ab") as log:
        os.dup2(log.fileno(), fd)
        try:
            yield
        finally:
            try:
                sys.stdout.flush()
            except (OSError, ValueError):
                pass
            os.dup2(saved, fd)
            os.close(saved)


# --------------------------------------------------------------------------- rendering (bpy)

def _open(config: ReportConfig, sets=()):
    from . import batch
    batch.ensure_registered()
    scene = batch.open_blend(config.scene)
    batch.apply_overrides(scene, resolution=config.resolution, sets=list(config.sets) + list(sets))
    return scene


def render_kaustika(config: ReportConfig, algorithm: str, seconds: float, seed: int, path: str):
    """One Kaustika render (time_limit = ``seconds``, passes = 0); (image, stats, wall)."""
    from . import batch
    scene = _open(config)
    # Never denoised, nor stopped short by a noise target: the report measures the
    # estimators' own error at its budgets.
    batch.apply_overrides(scene, seed=seed, algorithm=algorithm, passes=0, time_limit=seconds,
                          sets=[("denoise", False), ("noise_target", 0.0)])
    batch.set_output(scene, path)
    t0 = time.perf_counter()
    batch.render(scene)
    wall = time.perf_counter() - t0
    return batch.read_image(path), dict(batch.last_stats() or {}), wall


def render_cycles(config: ReportConfig, seconds: float, seed: int, path: str):
    """One Cycles render (time_limit = ``seconds``, unlimited samples); (image, {}, wall).
    The bounce limit is the Kaustika ``max_depth`` of the scene (after ``--set``)."""
    from . import batch
    scene = _open(config)
    t0 = time.perf_counter()
    image = batch.render_cycles(scene, path, samples=CYCLES_SAMPLES, time_limit=seconds,
                                seed=seed, threads=config.threads)
    wall = time.perf_counter() - t0
    return image, {}, wall


def render_one(config, algorithm, seconds, seed, path):
    if algorithm == CYCLES:
        return render_cycles(config, seconds, seed, path)
    return render_kaustika(config, algorithm, seconds, seed, path)


# --------------------------------------------------------------------------- the run

def _check_config(config: ReportConfig) -> None:
    from .inputs import InputError, check_scene_path
    try:
        config.scene = check_scene_path(config.scene)
    except InputError as ex:
        raise ReportError(str(ex)) from None
    if not config.algorithms:
        raise ReportError("no algorithm to measure")
    known = available_algorithms()
    for a in config.algorithms:
        if a not in known:
            raise ReportError(f"unknown algorithm {a!r} (available: {', '.join(known)})")
    if config.reference is None and config.reference_algorithm not in known:
        raise ReportError(f"--reference-algorithm: unknown algorithm {config.reference_algorithm!r} "
                          f"(available: {', '.join(known)})")
    if config.reference is not None and not os.path.isfile(config.reference):
        raise ReportError(f"{os.path.abspath(config.reference)}: no such file")
    if config.reference_time is not None and not (config.reference_time > 0):
        raise ReportError("--reference-time must be a positive number of seconds")
    for b in config.budgets:
        if not (b > 0 and math.isfinite(b)):
            raise ReportError("every budget must be a positive number of seconds")


def run(config: ReportConfig, stream=None, progress: bool = True) -> dict:
    """Render, measure and write the report; returns a summary dict (paths, measurements).

    A render that fails is recorded with its error and the run goes on; a reference that
    cannot be made is fatal (ReportError)."""
    _check_config(config)
    from . import batch
    out = os.path.abspath(config.out_dir)
    renders = os.path.join(out, "renders")
    os.makedirs(renders, exist_ok=True)
    log_path = os.path.join(out, "blender.log")
    open(log_path, "w").close()

    reference_img = None
    steps = []
    if config.reference is not None:
        reference_img = batch.read_image(os.path.abspath(config.reference))
        h, w = reference_img.shape[:2]
        if config.resolution is None:
            config.resolution = (w, h)
        elif tuple(config.resolution) != (w, h):
            raise ReportError(f"--reference is {w}x{h} but --resolution is "
                              f"{config.resolution[0]}x{config.resolution[1]}")
    else:
        steps.append((f"reference ({config.reference_algorithm}, {config.reference_seconds():g} s)",
                      config.reference_seconds()))
    plan = [(b, a) for b in config.budgets for a in config.algorithms]
    steps += [(f"{a} @ {b:g} s", b) for b, a in plan]

    measurements: list[Measurement] = []
    summary = {"out_dir": out, "scene": config.scene, "measurements": measurements}
    bar = ProgressBar(steps, os.path.join(out, "progress.json"), stream=stream, enabled=progress)
    started = datetime.datetime.now().astimezone()
    with bar:
        step = 0
        if reference_img is None:
            bar.begin(step, steps[0][0])
            step += 1
            ref_path = os.path.join(renders, "reference.exr")
            try:
                with _stdout_to(log_path):
                    reference_img, _, ref_wall = render_one(
                        config, config.reference_algorithm, config.reference_seconds(),
                        config.seed + REFERENCE_SEED_OFFSET, ref_path)
            except Exception as ex:
                raise ReportError(f"the reference render failed: {ex}", code=1) from None
            summary["reference_seconds"] = ref_wall
            ref_desc = (f"{config.reference_algorithm}, {config.reference_seconds():g} s budget "
                        f"({ref_wall:.1f} s measured), seed {config.seed + REFERENCE_SEED_OFFSET}")
        else:
            ref_desc = os.path.abspath(config.reference)
            write_exr(os.path.join(renders, "reference.exr"), reference_img)
        reference_img, bad = metrics.split_finite(reference_img)
        if bad:   # said, not hidden: the count goes into the summary and the terminal
            summary["reference_nonfinite_values"] = bad
            sys.stderr.write(f"kaustika report: the reference has {bad} non-finite values; "
                             "they are compared as 0\n")
        summary["reference"] = ref_desc
        write_png(os.path.join(renders, "reference.png"), metrics.to_display(reference_img))
        images: dict = {}
        for budget, algorithm in plan:
            bar.begin(step, steps[step][0])
            step += 1
            name = f"{algorithm}-{budget:g}s"
            path = os.path.join(renders, name + ".exr")
            m = Measurement(algorithm, float(budget), image=os.path.relpath(path, out))
            try:
                with _stdout_to(log_path):
                    img, stats, wall = render_one(config, algorithm, budget, config.seed, path)
                img, bad = metrics.split_finite(img)
                if bad:   # a render should never hold any (the film drops them): say so
                    stats = dict(stats or {}, nonfinite_values=bad)
                    sys.stderr.write(f"kaustika report: {name} has {bad} non-finite values; "
                                     "they are compared as 0\n")
                m.seconds = wall
                if algorithm != CYCLES:
                    m.passes = int(stats.get("passes", 0))
                    with open(os.path.join(renders, name + ".json"), "w", encoding="utf-8") as f:
                        json.dump(dict(stats, wall_seconds=wall), f, indent=1, sort_keys=True,
                                  default=str)
                if img.shape[:2] != reference_img.shape[:2]:
                    raise ReportError(f"the render is {img.shape[1]}x{img.shape[0]}, the reference "
                                      f"{reference_img.shape[1]}x{reference_img.shape[0]}")
                m.relmse = metrics.relmse(img, reference_img)
                m.rmse = metrics.rmse(img, reference_img)
                m.mean_difference = metrics.mean_difference(img, reference_img)
                m.flip = metrics.flip(img, reference_img)
                m.efficiency = metrics.efficiency(m.relmse, m.seconds)
                images[(algorithm, budget)] = img
                write_png(os.path.join(renders, name + ".png"), metrics.to_display(img))
            except Exception as ex:  # one failed render must not lose the others
                m.error = str(ex).splitlines()[0] if str(ex) else type(ex).__name__
            measurements.append(m)
            write_csv(os.path.join(out, "errors.csv"), measurements)
        bar.begin(step, "writing plots")
        summary["files"] = write_outputs(out, config, measurements, images, reference_img,
                                         ref_desc, started)
        bar.finish(f"done: {os.path.join(out, 'index.html')}")
    return summary


# --------------------------------------------------------------------------- outputs
