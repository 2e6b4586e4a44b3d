"""``kaustika report``: what accuracy costs in time, per algorithm, beside Cycles.

Renders one .blend with every available Kaustika algorithm (``core.settings.ALGORITHMS``,
``auto`` included, so the report grows with the table) and with Cycles, in the same run,
at a ladder of equal wall-clock budgets, and measures each image against a reference
(a given EXR, or a long render made first).  Writes into REPORT_DIR:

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
import csv
import datetime
import html
import json
import math
import os
import platform
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..core.settings import ALGORITHMS
from . import metrics

CYCLES = "cycles"
DEFAULT_BUDGETS = (2.0, 4.0, 8.0, 16.0, 32.0)
REFERENCE_TIME_FACTOR = 8.0         # default reference render: 8 x the largest budget
REFERENCE_SEED_OFFSET = 7919        # the reference's noise is independent of the renders'
CYCLES_SAMPLES = 1 << 24            # "unlimited": Cycles stops on its time limit
CROP_MAX = 192                      # default crop: the centre, at most this many pixels
CSV_COLUMNS = ("algorithm", "budget_seconds", "seconds", "passes", "relmse", "rmse",
               "mean_difference", "flip", "efficiency", "image", "error")


class ReportError(RuntimeError):
    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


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
            _write_exr(os.path.join(renders, "reference.exr"), reference_img)
        reference_img, bad = metrics.split_finite(reference_img)
        if bad:   # said, not hidden: the count goes into the summary and the terminal
            summary["reference_nonfinite_values"] = bad
            sys.stderr.write(f"kaustika report: the reference has {bad} non-finite values; "
                             "they are compared as 0\n")
        summary["reference"] = ref_desc
        _write_png(os.path.join(renders, "reference.png"), metrics.to_display(reference_img))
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
                _write_png(os.path.join(renders, name + ".png"), metrics.to_display(img))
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

def write_csv(path: str, measurements) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(CSV_COLUMNS))
        w.writeheader()
        for m in measurements:
            w.writerow(m.row())
    os.replace(tmp, path)


def read_csv(path: str) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def slopes(measurements) -> dict:
    """Fitted log-log slope of relMSE against measured seconds, per algorithm."""
    out = {}
    for a in dict.fromkeys(m.algorithm for m in measurements):
        ms = [m for m in measurements if m.algorithm == a and m.relmse is not None]
        out[a] = metrics.loglog_slope([m.seconds for m in ms], [m.relmse for m in ms])
    return out


def write_outputs(out, config, measurements, images, reference_img, ref_desc, started) -> dict:
    files = {"csv": "errors.csv", "plot": "convergence.png", "images": "images.png",
             "errors": "errors.png", "html": "index.html"}
    write_csv(os.path.join(out, files["csv"]), measurements)
    write_convergence_plot(os.path.join(out, files["plot"]), measurements,
                           title=f"{os.path.basename(config.scene)}  "
                                 f"{reference_img.shape[1]}x{reference_img.shape[0]}")
    crop = crop_box(reference_img.shape, config.crop)
    algorithms = [a for a in config.algorithms if any(k[0] == a for k in images)]
    write_sheets(os.path.join(out, files["images"]), os.path.join(out, files["errors"]),
                 images, reference_img, algorithms, list(config.budgets), crop)
    write_html(os.path.join(out, files["html"]), config, measurements, ref_desc, crop, files,
               started, reference_img.shape)
    return {k: os.path.join(out, v) for k, v in files.items()}


def _mpl():
    """matplotlib's object API on the Agg canvas (no pyplot state), or None if missing."""
    try:
        import matplotlib
        matplotlib.use("Agg", force=False)
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except Exception:
        return None
    return Figure, FigureCanvasAgg


def write_convergence_plot(path: str, measurements, title: str = "") -> None:
    fit = slopes(measurements)
    series = {}
    for m in measurements:
        if m.relmse is not None and m.relmse > 0 and m.seconds:
            series.setdefault(m.algorithm, []).append((m.seconds, m.relmse))
    mpl = _mpl()
    if mpl is None:
        _plot_fallback(path, series, fit, title)
        return
    Figure, Canvas = mpl
    fig = Figure(figsize=(7, 4.8), dpi=110)
    Canvas(fig)
    ax = fig.add_subplot(111)
    for a, pts in series.items():
        pts.sort()
        t, e = zip(*pts)
        s = fit.get(a)
        label = f"{a} (slope {s:+.2f})" if s is not None else f"{a}"
        style = dict(color="black", linestyle="--", marker="s") if a == CYCLES else dict(marker="o")
        ax.plot(t, e, label=label, linewidth=1.6, markersize=4, **style)
    if series:
        allt = [p[0] for pts in series.values() for p in pts]
        alle = [p[1] for pts in series.values() for p in pts]
        t0, t1 = min(allt), max(allt)
        if t1 > t0:   # a slope -1 guide through the geometric middle of the data
            tm, em = math.sqrt(t0 * t1), math.exp(np.mean(np.log(alle)))
            ax.plot([t0, t1], [em * tm / t0, em * tm / t1], color="0.6", linestyle=":",
                    linewidth=1, label="slope -1 (unbiased)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wall-clock seconds (measured)")
    ax.set_ylabel("relMSE = mean((x-r)² / (r² + 0.01))")
    ax.set_title(title or "relMSE vs. time")
    ax.grid(True, which="both", alpha=0.3)
    if series:
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no successful render", transform=ax.transAxes, ha="center")
    fig.tight_layout()
    fig.savefig(path)


_PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
            (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207)]


def _plot_fallback(path: str, series: dict, fit: dict, title: str) -> None:
    """Without matplotlib (e.g. inside Blender): the same log-log plot drawn with
    OpenImageIO -- lines, markers, and the title, axis labels, axis ranges and legend in the
    font OpenImageIO ships (ImageBufAlgo.render_text)."""
    import OpenImageIO as oiio
    draw = oiio.ImageBufAlgo
    W, H = 640, 440
    left, right, top, bottom = 70, W - 24, 36, H - 48
    black, grey = (0.0, 0.0, 0.0), (0.45, 0.45, 0.45)
    buf = oiio.ImageBuf(oiio.ImageSpec(W, H, 3, oiio.FLOAT))
    draw.fill(buf, (1.0, 1.0, 1.0))

    def text(x, y, words, size=13, color=black, alignx="left", aligny="baseline"):
        draw.render_text(buf, int(x), int(y), words, size, "", color, alignx, aligny)
    text(W / 2, 22, title or "relMSE vs. time", 15, alignx="center")
    text((left + right) / 2, H - 12, "wall-clock seconds (measured, log)", alignx="center")
    text(8, top - 8, "relMSE (log)")
    draw.render_line(buf, left, bottom, right, bottom, black)
    draw.render_line(buf, left, top, left, bottom, black)
    pts = [p for s in series.values() for p in s]
    if not pts:
        text((left + right) / 2, (top + bottom) / 2, "no successful render", 15, alignx="center")
        _write_png(path, buf.get_pixels(oiio.FLOAT))
        return
    lt, le = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    t0, t1 = lt.min(), max(lt.max(), lt.min() + 1e-9)
    e0, e1 = le.min(), max(le.max(), le.min() + 1e-9)

    def xy(t, e):
        return (int(round(left + (math.log(t) - t0) / (t1 - t0) * (right - left))),
                int(round(bottom - (math.log(e) - e0) / (e1 - e0) * (bottom - top))))
    text(left, bottom + 16, f"{math.exp(t0):.3g} s", 11, grey, alignx="center")
    text(right, bottom + 16, f"{math.exp(t1):.3g} s", 11, grey, alignx="right")
    text(left - 4, bottom, f"{math.exp(e0):.2g}", 11, grey, alignx="right")
    text(left - 4, top + 10, f"{math.exp(e1):.2g}", 11, grey, alignx="right")
    for i, (a, s) in enumerate(series.items()):
        col = black if a == CYCLES else tuple(c / 255.0 for c in _PALETTE[i % len(_PALETTE)])
        q = [xy(*p) for p in sorted(s)]
        for (xa, ya), (xb, yb) in zip(q, q[1:]):
            for d in (-1, 0, 1):   # 3 px wide
                draw.render_line(buf, xa, ya + d, xb, yb + d, col)
        for x, y in q:
            draw.render_box(buf, x - 3, y - 3, x + 3, y + 3, col, True)
        slope = fit.get(a)
        label = f"{a} (slope {slope:+.2f})" if slope is not None else a
        ly = top + 14 + 18 * i
        draw.render_box(buf, right - 190, ly - 8, right - 178, ly + 2, col, True)
        text(right - 172, ly + 2, label, 12)
    _write_png(path, buf.get_pixels(oiio.FLOAT))


def crop_box(shape, crop=None) -> tuple:
    """(x, y, w, h) inside an image of ``shape``: ``crop`` clipped, or the centre."""
    H, W = shape[:2]
    if crop is None:
        w, h = min(W, CROP_MAX), min(H, CROP_MAX)
        return (W - w) // 2, (H - h) // 2, w, h
    x, y, w, h = crop
    x, y = min(x, W - 1), min(y, H - 1)
    return x, y, max(1, min(w, W - x)), max(1, min(h, H - y))


def _cut(img, box):
    x, y, w, h = box
    return img[y:y + h, x:x + w]


def _magma(v: np.ndarray) -> np.ndarray:
    """Values in [0, 1] -> display RGB in [0, 1] by the magma colour map (OpenImageIO's
    ``color_map``, whose colours are linear: encoded as sRGB, as every sheet tile is)."""
    import OpenImageIO as oiio
    a = np.ascontiguousarray(np.clip(np.nan_to_num(np.asarray(v, np.float32)), 0, 1)[..., None])
    mapped = oiio.ImageBufAlgo.color_map(oiio.ImageBuf(a.reshape(a.shape[0], -1, 1)), 0, "magma")
    if mapped.has_error:
        raise ReportError(f"OpenImageIO color_map: {mapped.geterror()}", code=1)
    return metrics.to_display(np.asarray(mapped.get_pixels(oiio.FLOAT)).reshape(a.shape[:-1] + (3,)))


ERR_LOG_RANGE = (-4.0, 0.0)   # error maps show log10(relative squared error) in [-4, 0]


def error_image(img, reference) -> np.ndarray:
    e = metrics.relmse_map(img, reference)
    lo, hi = ERR_LOG_RANGE
    return _magma((np.log10(np.maximum(e, 1e-12)) - lo) / (hi - lo))


def write_sheets(images_path, errors_path, images, reference, algorithms, budgets, box) -> None:
    """The crop sheets: rows = algorithms, columns = budgets (images: the reference first)."""
    ref_tile = metrics.to_display(_cut(reference, box))
    tiles, etiles = [], []
    for a in algorithms:
        row, erow = [ref_tile], []
        for b in budgets:
            img = images.get((a, b))
            if img is None:
                row.append(None)
                erow.append(None)
            else:
                row.append(metrics.to_display(_cut(img, box)))
                erow.append(error_image(_cut(img, box), _cut(reference, box)))
        tiles.append(row)
        etiles.append(erow)
    cols = ["reference"] + [f"{b:g} s" for b in budgets]
    _sheet(images_path, tiles, algorithms, cols, "images (crop x=%d y=%d %dx%d)" % box)
    _sheet(errors_path, etiles, algorithms, cols[1:],
           "log10 (x-r)²/(r²+0.01): %g black .. %g white" % ERR_LOG_RANGE)


def _sheet(path, tiles, rows, cols, title) -> None:
    mpl = _mpl()
    h, w = next((t.shape[:2] for r in tiles for t in r if t is not None), (8, 8))
    if mpl is None or not tiles:
        gap = 4
        H = max(1, len(tiles)) * (h + gap) + gap
        W = max(1, len(cols)) * (w + gap) + gap
        sheet = np.ones((H, W, 3), np.float32)
        for i, r in enumerate(tiles):
            for j, t in enumerate(r):
                if t is not None:
                    y, x = gap + i * (h + gap), gap + j * (w + gap)
                    sheet[y:y + h, x:x + w] = t
        _write_png(path, sheet)
        return
    Figure, Canvas = mpl
    scale = max(1.0, 1.6 / max(1e-6, min(h, w) / 100.0))
    tw, th = max(1.3, w / 100.0 * min(scale, 4)), max(1.3, h / 100.0 * min(scale, 4))
    fig = Figure(figsize=(max(3.2, 0.9 + tw * len(cols)), 0.8 + th * len(rows)), dpi=100)
    Canvas(fig)
    fig.suptitle(title, fontsize=8)
    for i, r in enumerate(tiles):
        for j, t in enumerate(r):
            ax = fig.add_subplot(len(rows), len(cols), i * len(cols) + j + 1)
            ax.set_xticks([])
            ax.set_yticks([])
            if t is not None:
                ax.imshow(np.clip(t, 0, 1), interpolation="nearest")
            else:
                ax.text(0.5, 0.5, "failed", ha="center", va="center", fontsize=7)
            if i == 0:
                ax.set_title(cols[j], fontsize=8)
            if j == 0:
                ax.set_ylabel(rows[i], fontsize=8)
    fig.subplots_adjust(left=0.6 / fig.get_figwidth(), right=0.99, top=1 - 0.6 / fig.get_figheight(),
                        bottom=0.02, wspace=0.04, hspace=0.04)
    fig.savefig(path)


def _write_png(path: str, img) -> None:
    """8-bit RGB PNG of an image whose values are already display-referred in [0, 1]."""
    import OpenImageIO as oiio
    _write_image(path, np.clip(np.asarray(img, np.float32)[..., :3], 0, 1), oiio.UINT8)


def _write_exr(path: str, img) -> None:
    import OpenImageIO as oiio
    _write_image(path, np.asarray(img, np.float32), oiio.FLOAT)


def _write_image(path: str, pixels: np.ndarray, pixel_type) -> None:
    """One image file through OpenImageIO (format from the file name), in ``pixel_type``."""
    import OpenImageIO as oiio
    a = np.ascontiguousarray(pixels)
    spec = oiio.ImageSpec(a.shape[1], a.shape[0], a.shape[2] if a.ndim == 3 else 1, pixel_type)
    o = oiio.ImageOutput.create(path)
    if o is None or not o.open(path, spec):
        raise ReportError(f"{path}: cannot write: {oiio.geterror()}", code=1)
    try:
        o.write_image(a)
    finally:
        o.close()


def _fmt(v, digits=4) -> str:
    if v is None or v == "":
        return ""
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return html.escape(str(v))


def write_html(path, config, measurements, ref_desc, crop, files, started, shape) -> None:
    fit = slopes(measurements)
    e = html.escape
    rows = []
    for m in measurements:
        png = m.image[:-4] + ".png" if m.image.endswith(".exr") else m.image
        link = f'<a href="{e(png)}">png</a> <a href="{e(m.image)}">exr</a>' if not m.error else ""
        if not m.error and m.algorithm != CYCLES:
            link += f' <a href="{e(m.image[:-4] + ".json")}">stats</a>'
        rows.append("<tr>" + "".join(f"<td>{c}</td>" for c in (
            e(m.algorithm), _fmt(m.budget_seconds), _fmt(m.seconds), _fmt(m.passes),
            _fmt(m.relmse), _fmt(m.rmse), _fmt(m.mean_difference), _fmt(m.flip),
            _fmt(m.efficiency), link, e(m.error))) + "</tr>")
    slope_rows = "".join(f"<tr><td>{e(a)}</td><td>{'' if s is None else f'{s:+.3f}'}</td></tr>"
                         for a, s in fit.items())
    flip_note = ("FLIP: mean HDR-FLIP (flip-evaluator)." if metrics.flip_available()
                 else "FLIP: the flip-evaluator package is not installed; the column is empty.")
    sets = ", ".join(f"{k}={v}" for k, v in config.sets) or "none"
    doc = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>Kaustika report: {e(os.path.basename(config.scene))}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; max-width: 75em; }}
table {{ border-collapse: collapse; font-size: 0.9em; }}
td, th {{ border: 1px solid #bbb; padding: 0.2em 0.5em; text-align: right; }}
td:first-child, th:first-child {{ text-align: left; }}
img {{ max-width: 100%; image-rendering: pixelated; }}
.meta td {{ text-align: left; }}
</style></head><body>
<h1>Accuracy vs. time: {e(os.path.basename(config.scene))}</h1>
<table class="meta">
<tr><td>scene</td><td>{e(config.scene)}</td></tr>
<tr><td>resolution</td><td>{shape[1]}x{shape[0]}</td></tr>
<tr><td>budgets (s)</td><td>{e(", ".join(f"{b:g}" for b in config.budgets))}</td></tr>
<tr><td>algorithms</td><td>{e(", ".join(config.algorithms))}</td></tr>
<tr><td>reference</td><td>{e(ref_desc)} (<a href="renders/reference.png">png</a>,
 <a href="renders/reference.exr">exr</a>)</td></tr>
<tr><td>seed</td><td>{config.seed}</td></tr>
<tr><td>settings (--set)</td><td>{e(sets)}</td></tr>
<tr><td>machine</td><td>{e(platform.platform())}, {os.cpu_count()} CPUs, Python {e(platform.python_version())}</td></tr>
<tr><td>started</td><td>{e(started.isoformat(timespec="seconds"))}</td></tr>
</table>
<p>Every render went through Blender's render pipeline with the same wall-clock budget:
Kaustika with time limit = budget and no pass limit, Cycles with its time limit = budget
and unlimited samples (Standard view, no denoising, no clamping, Filter Glossy 0, caustics
on). relMSE = mean((x&minus;r)&sup2;/(r&sup2;+0.01)) over pixels and RGB; efficiency =
1/(relMSE&middot;seconds). Unbiased methods fall with slope &minus;1; a reference that is
not much better than the longest render flattens every curve. {e(flip_note)}</p>
<h2>Convergence</h2>
<p><img src="{files['plot']}" alt="relMSE vs seconds"></p>
<table><tr><th>algorithm</th><th>fitted log&ndash;log slope</th></tr>{slope_rows}</table>
<h2>Errors (<a href="{files['csv']}">errors.csv</a>)</h2>
<table>
<tr><th>algorithm</th><th>budget s</th><th>measured s</th><th>passes</th><th>relMSE</th>
<th>RMSE</th><th>mean diff.</th><th>FLIP</th><th>efficiency</th><th>image</th><th>error</th></tr>
{chr(10).join(rows)}
</table>
<h2>Images (crop x={crop[0]}, y={crop[1]}, {crop[2]}x{crop[3]} px)</h2>
<p><img src="{files['images']}" alt="image crops"></p>
<h2>Error maps</h2>
<p>log<sub>10</sub> of the per-pixel relative squared error, black = 10<sup>{ERR_LOG_RANGE[0]:g}</sup>
or less, white = 10<sup>{ERR_LOG_RANGE[1]:g}</sup> or more.</p>
<p><img src="{files['errors']}" alt="error map crops"></p>
<p>Blender's own output: <a href="blender.log">blender.log</a></p>
</body></html>
"""
    with open(path, "w", encoding="utf-8") as f:
        f.write(doc)
