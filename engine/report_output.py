"""What ``kaustika report`` writes (engine/report.py runs the renders): errors.csv, the
convergence plot, the crop and error sheets, the images and index.html, from measurements
and images already made.  numpy, matplotlib (where it imports) and OpenImageIO; no bpy.
"""
from __future__ import annotations

import csv
import html
import math
import os
import platform

import numpy as np

from . import metrics

CYCLES = "cycles"
CROP_MAX = 192                      # default crop: the centre, at most this many pixels
CSV_COLUMNS = ("algorithm", "budget_seconds", "seconds", "passes", "relmse", "rmse",
               "mean_difference", "flip", "efficiency", "image", "error")


class ReportError(RuntimeError):
    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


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
        write_png(path, buf.get_pixels(oiio.FLOAT))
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
    write_png(path, buf.get_pixels(oiio.FLOAT))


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
    ``color_map``, whose colours are linear: encoded as sRGB, as every sheet tile is).  A
    NaN shows as the top of the scale, as +inf does: an error map must not paint a pixel
    whose error is undefined as one without error."""
    import OpenImageIO as oiio
    v = np.asarray(v, np.float32)
    a = np.ascontiguousarray(np.clip(np.where(np.isnan(v), 1.0, v), 0, 1)[..., None])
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
        write_png(path, sheet)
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


def write_png(path: str, img) -> None:
    """8-bit RGB PNG of an image whose values are already display-referred in [0, 1]."""
    import OpenImageIO as oiio
    _write_image(path, np.clip(np.asarray(img, np.float32)[..., :3], 0, 1), oiio.UINT8)


def write_exr(path: str, img) -> None:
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
