"""``kaustika report``, the "Measure accuracy vs. time" operator and the per-phase stats,
against the real bpy module with real (tiny) renders.  No timing assertions: the budgets
only keep the run short; what is checked is what the files say and that they agree with
an independent recomputation (tests/stats.py)."""
from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest

import stats as tstats

SMALL_PHOTONS = ["--set", "global_photons=4000", "--set", "caustic_photons=4000"]


def _cli(argv):
    from kaustika.engine import cli
    return cli.main(argv)


# --------------------------------------------------------------------------- no rendering

def test_metrics_agree_with_the_tests_own():
    from kaustika.engine import metrics
    rng = np.random.default_rng(1)
    r = rng.random((9, 7, 4)).astype(np.float32)
    x = r + rng.normal(0, 0.1, r.shape).astype(np.float32)
    assert metrics.relmse(x, r) == pytest.approx(tstats.relmse(x, r), rel=1e-12)
    assert metrics.rmse(x, r) == pytest.approx(tstats.rmse(x, r), rel=1e-12)
    assert metrics.mean_difference(x, r) == pytest.approx(tstats.mean_difference(x, r), rel=1e-12)
    assert metrics.relmse_map(x, r).mean() == pytest.approx(tstats.relmse(x, r), rel=1e-12)
    assert metrics.relmse(r, r) == 0.0
    # exact power laws give their exponent back
    t = np.array([1.0, 2.0, 4.0, 8.0])
    assert metrics.loglog_slope(t, 3.0 / t) == pytest.approx(-1.0)
    assert metrics.loglog_slope(t, t ** (-2 / 3)) == pytest.approx(-2 / 3)
    assert metrics.loglog_slope([1.0], [1.0]) is None
    if metrics.flip_available():
        assert metrics.flip(r, r) == pytest.approx(0.0, abs=1e-6)
        assert metrics.flip(x, r) > 0


def test_algorithms_grow_with_the_settings_table():
    from kaustika.core.settings import ALGORITHMS
    from kaustika.engine import report
    ids = [a[0] for a in ALGORITHMS]
    assert report.parse_algorithms(None) == ids + ["cycles"]
    assert "auto" in report.parse_algorithms(None)
    assert report.parse_algorithms("cycles,pt") == ["pt", "cycles"]
    assert report.parse_budgets("4, 2,8,2") == [2.0, 4.0, 8.0]


@pytest.mark.parametrize("argv, needle", [
    (["--budgets", "2,x"], "--budgets"),
    (["--budgets", "0,2"], "positive"),
    (["--algorithms", "pt,nope"], "unknown algorithm 'nope'"),
    (["--reference-algorithm", "nope"], "unknown algorithm 'nope'"),
    (["--reference", "/no/such.exr"], "no such file"),
    (["--resolution", "12"], "WIDTHxHEIGHT"),
    (["--set", "nope=1"], "unknown setting 'nope'"),
])
def test_report_bad_input_exits_2_with_one_line(scenes, tmp_path, capfd, argv, needle):
    code = _cli(["report", os.path.join(scenes, "cornell.blend"), "-o", str(tmp_path / "r"), *argv])
    err = capfd.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("kaustika: ") and needle in err[0], err


# --------------------------------------------------------------------------- the report

@pytest.fixture(scope="module")
def cornell_report(scenes, tmp_path_factory, bpy_session):
    """One real report: auto, pt, pm and Cycles at 0.5 s and 1 s, 32x32, a 2 s Cycles
    reference (the newer algorithms are left out only to keep the test short)."""
    out = tmp_path_factory.mktemp("report") / "cornell"
    argv = ["report", os.path.join(scenes, "cornell.blend"), "-o", str(out),
            "--budgets", "0.5,1", "--resolution", "32x32", "--algorithms", "auto,pt,pm,cycles",
            "--reference-time", "2", *SMALL_PHOTONS]
    code = _cli(argv)
    return code, out


def test_report_writes_every_file(cornell_report):
    code, out = cornell_report
    assert code == 0, (out / "blender.log").read_text()[-2000:]
    for name in ("errors.csv", "convergence.png", "images.png", "errors.png", "index.html",
                 "renders/reference.exr", "renders/reference.png"):
        assert (out / name).is_file(), name
    assert json.loads((out / "progress.json").read_text())["state"] == "done"
    from kaustika.engine.batch import read_image
    plot = read_image(str(out / "convergence.png"))
    assert plot.shape[0] > 200 and plot.shape[1] > 300 and plot.std() > 0


def test_errors_csv_rows_match_an_independent_recomputation(cornell_report):
    code, out = cornell_report
    assert code == 0
    from kaustika.engine import metrics
    from kaustika.engine.batch import read_image
    from kaustika.engine.report import CSV_COLUMNS
    with open(out / "errors.csv", newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == CSV_COLUMNS
        rows = list(reader)
    assert [(r["algorithm"], float(r["budget_seconds"])) for r in rows] == [
        (a, b) for b in (0.5, 1.0) for a in ("auto", "pt", "pm", "cycles")]
    ref = read_image(str(out / "renders" / "reference.exr"))
    assert ref.shape[:2] == (32, 32) and np.isfinite(ref).all() and ref[..., :3].mean() > 0
    for r in rows:
        assert r["error"] == "", r
        img = read_image(str(out / r["image"]))
        assert img.shape == ref.shape
        assert float(r["relmse"]) == pytest.approx(tstats.relmse(img, ref), rel=1e-5)
        assert float(r["rmse"]) == pytest.approx(tstats.rmse(img, ref), rel=1e-5)
        assert float(r["mean_difference"]) == pytest.approx(tstats.mean_difference(img, ref),
                                                            rel=1e-4, abs=1e-7)
        assert float(r["seconds"]) > 0
        assert float(r["efficiency"]) == pytest.approx(
            1 / (float(r["relmse"]) * float(r["seconds"])), rel=1e-4)
        if r["algorithm"] == "cycles":
            assert r["passes"] == ""
        else:
            assert int(r["passes"]) >= 1
            st = json.loads((out / r["image"].replace(".exr", ".json")).read_text())
            assert st["passes"] == int(r["passes"]) and "camera_passes" in st["phases"]
        assert (r["flip"] != "") == metrics.flip_available()
        # a measured render is never the reference itself (independent seeds)
        assert float(r["relmse"]) > 0


def test_index_html_links_resolve_and_show_the_table(cornell_report):
    code, out = cornell_report
    assert code == 0
    page = (out / "index.html").read_text()
    links = re.findall(r'(?:href|src)="([^"]+)"', page)
    assert {"convergence.png", "errors.csv", "images.png", "errors.png"} <= set(links)
    for link in links:
        assert not os.path.isabs(link) and (out / link).is_file(), link
    assert page.count("<tr><td>cycles</td>") >= 2       # table rows (and the slope table)
    from kaustika.engine import report
    from kaustika.engine import report_output
    with open(out / "errors.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    fit = report_output.slopes([report.Measurement(r["algorithm"], float(r["budget_seconds"]),
                                            float(r["seconds"]), relmse=float(r["relmse"]))
                         for r in rows])
    for algorithm, slope in fit.items():
        assert slope is not None and np.isfinite(slope)
        # The page fits the full-precision numbers, the CSV keeps 6 significant digits: the
        # shown slope (3 decimals) may differ from the CSV's by one in the last place.
        shown = re.findall(rf"<tr><td>{re.escape(algorithm)}</td><td>([+-][0-9.]+)</td></tr>", page)
        assert shown and abs(float(shown[0]) - slope) <= 1.5e-3, (algorithm, shown, slope)


def test_report_against_a_given_reference_takes_its_resolution(cornell_report, scenes, tmp_path):
    code, out = cornell_report
    assert code == 0
    ref = str(out / "renders" / "reference.exr")
    out2 = tmp_path / "given"
    code = _cli(["report", os.path.join(scenes, "cornell.blend"), "-o", str(out2), "--no-progress",
                 "--budgets", "0.3", "--algorithms", "pt", "--reference", ref])
    assert code == 0
    rows = list(csv.DictReader(open(out2 / "errors.csv", newline="")))
    assert [r["algorithm"] for r in rows] == ["pt"]
    from kaustika.engine.batch import read_image
    assert read_image(str(out2 / rows[0]["image"])).shape[:2] == (32, 32)
    # a resolution that contradicts the reference is bad input
    code = _cli(["report", os.path.join(scenes, "cornell.blend"), "-o", str(tmp_path / "bad"),
                 "--no-progress", "--budgets", "0.3", "--algorithms", "pt", "--reference", ref,
                 "--resolution", "16x16"])
    assert code == 2


def test_progress_bar_goes_to_stderr_and_reaches_100(cornell_report, scenes, tmp_path, capfd):
    out = tmp_path / "bar"
    code = _cli(["report", os.path.join(scenes, "cornell.blend"), "-o", str(out), "--budgets", "0.2",
                 "--algorithms", "pt", "--resolution", "16x16", "--reference-algorithm", "pt",
                 "--reference-time", "0.5"])
    cap = capfd.readouterr()
    assert code == 0
    assert "100%" in cap.err and "[" in cap.err and "pt @ 0.2 s" in cap.err
    assert "100%" not in cap.out          # Blender's chatter goes to blender.log, not the bar


# --------------------------------------------------------------------------- per-phase stats

PHASES = ("export", "accel_build", "photon_tracing", "tree_build", "gathering", "camera_passes")


def test_render_stats_list_every_phase_and_the_status_line_sums_them(scenes, tmp_path, bpy_session):
    from kaustika.engine.render_engine import phase_summary
    for algorithm in ("pm", "pt"):
        js = tmp_path / f"{algorithm}.json"
        code = _cli(["render", os.path.join(scenes, "cornell.blend"), "-o", str(tmp_path / f"{algorithm}.exr"),
                     "--algorithm", algorithm, "--passes", "1", "--resolution", "16x16",
                     "--stats", str(js), *SMALL_PHOTONS])
        assert code == 0
        data = json.loads(js.read_text())
        phases = data["phases"]
        assert set(PHASES) <= set(phases), phases
        assert all(v >= 0 for v in phases.values())
        assert phases["camera_passes"] > 0
        if algorithm == "pm":
            assert phases["photon_tracing"] > 0 and phases["tree_build"] > 0 and phases["gathering"] > 0
            for word in ("export", "accel", "photons", "trees", "gather", "passes"):
                assert word in data["status"], data["status"]
        else:
            assert phases["photon_tracing"] == 0.0 and "photons" not in data["status"]
        assert data["status"].startswith("Kaustika | done: 1 passes")
        assert data["status"].endswith(phase_summary(phases))
    assert phase_summary({"export": 0.0123, "camera_passes": 12.34, "gathering": 0.0}) == \
        "export 0.01 s, passes 12.3 s"


# --------------------------------------------------------------------------- the operator

def test_operator_runs_in_background_and_loads_the_plot(scenes, tmp_path, bpy_session):
    bpy = bpy_session
    from kaustika.engine import batch
    from kaustika.ui import operators
    batch.open_blend(os.path.join(scenes, "cornell.blend"))
    before = bpy.data.filepath
    assert bpy.ops.kaustika.measure_accuracy.poll()
    out = tmp_path / "op"
    result = bpy.ops.kaustika.measure_accuracy(
        budgets="0.5", resolution="24x24", algorithms="pt,cycles", reference_time=1.0,
        directory=str(out), settings="max_depth=4")
    assert result == {"FINISHED"}, (out / "report.log").read_text()[-2000:]
    assert bpy.data.filepath == before                  # saved a copy, not "save as"
    assert (out / "scene-cornell.blend").is_file()
    image = bpy.data.images[operators.IMAGE_NAME]
    assert os.path.samefile(bpy.path.abspath(image.filepath), out / "convergence.png")
    assert image.size[0] > 300 and image.size[1] > 200
    rows = list(csv.DictReader(open(out / "errors.csv", newline="")))
    assert [r["algorithm"] for r in rows] == ["pt", "cycles"] and all(r["error"] == "" for r in rows)
    assert operators.last_report_dir == str(out) and operators.active_job() is None


def test_launched_report_can_be_polled_and_cancelled(scenes, tmp_path, bpy_session):
    from kaustika.ui import operators
    out = tmp_path / "cancel"
    job = operators.launch_report(os.path.join(scenes, "cornell.blend"), str(out),
                                  budgets="60", algorithms="pt", resolution="16x16",
                                  reference_time=60.0)
    try:
        state = job.poll()
        deadline = time.monotonic() + 120     # a safety net for a broken child, not a timing test
        while state["state"] == "running" and not job.progress().get("step") and time.monotonic() < deadline:
            time.sleep(0.2)
            state = job.poll()
        assert state["state"] == "running", job.failure_reason()
        assert 0.0 <= state["fraction"] < 1.0 and "reference" in state["message"]
    finally:
        job.cancel()
    assert job.process.returncode is not None
    assert job.poll()["state"] == "cancelled"
    assert not (out / "convergence.png").exists()


def test_child_command_for_blender_and_for_the_bpy_module(bpy_session):
    from kaustika.ui import operators
    args = operators.report_arguments("/s.blend", "/out", budgets="1,2", resolution="8x8",
                                      algorithms="pt", reference_time=3, sets=[("seed", 2)])
    assert args == ["report", "/s.blend", "-o", "/out", "--budgets", "1,2", "--resolution", "8x8",
                    "--algorithms", "pt", "--reference-time", "3", "--set", "seed=2"]
    blender = operators.report_command(args, binary_path="/opt/blender/blender")
    assert blender[:2] == ["/opt/blender/blender", "--background"]
    assert blender[blender.index("--python-expr") + 1] == operators.bootstrap_code()
    assert blender[blender.index("--") + 1:] == args
    module = operators.report_command(args, binary_path="")
    assert module[0] == sys.executable and module[module.index("--") + 1:] == args


def test_bootstrap_imports_the_addon_from_its_directory(tmp_path):
    """The child finds the add-on by path when its package name is not importable (as in a
    Blender whose extension lives under another name)."""
    from kaustika.ui import operators
    code = operators._BOOTSTRAP.format(pkg="kaustika_elsewhere", root=operators.ADDON_ROOT)
    proc = subprocess.run([sys.executable, "-c", code, "--", "report", "--help"],
                          capture_output=True, text=True, timeout=120, cwd=str(tmp_path))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "REPORT_DIR" in proc.stdout


def test_operators_register_with_the_addon_and_go_with_it():
    code = r"""
import bpy, kaustika
kaustika.register()
assert hasattr(bpy.types, "KAUSTIKA_OT_measure_accuracy")
assert hasattr(bpy.types, "KAUSTIKA_OT_measure_accuracy_cancel")
assert bpy.ops.kaustika.measure_accuracy.poll() and not bpy.ops.kaustika.measure_accuracy_cancel.poll()
kaustika.unregister()
assert not hasattr(bpy.types, "KAUSTIKA_OT_measure_accuracy")
kaustika.register()
assert hasattr(bpy.types, "KAUSTIKA_OT_measure_accuracy")
print("OK")
kaustika.unregister()   # as Blender does before quitting (bpy 4.2 crashes at exit otherwise)
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "OK" in proc.stdout, proc.stderr[-2000:]


def test_plots_without_matplotlib(tmp_path, monkeypatch, bpy_session):
    """Blender does not ship matplotlib: the plot and the sheets fall back to plain rasters."""
    from kaustika.engine import report
    from kaustika.engine import report_output
    from kaustika.engine.batch import read_image
    monkeypatch.setattr(report_output, "_mpl", lambda: None)
    ms = [report.Measurement(a, b, b * 1.05, relmse=e / b) for a, e in (("pt", 0.2), ("cycles", 0.02))
          for b in (1.0, 2.0, 4.0)]
    report_output.write_convergence_plot(str(tmp_path / "c.png"), ms)
    plot = read_image(str(tmp_path / "c.png"))
    assert plot.shape[:2] == (440, 640) and (plot[..., :3] < 0.5).any()
    # The fallback writes text (OpenImageIO's render_text): the title band over the axes.
    assert (plot[:30, 100:540, :3] < 0.5).any()
    # The error maps are magma (matplotlib's magma(0.2) = #3b0f70, magma(1) = #fcfdbf).
    assert np.allclose(report_output._magma(np.array([[0.2, 1.0]])) * 255, [[(59, 15, 112), (252, 253, 191)]], atol=3)
    # An undefined error (NaN) shows as the worst, never as none.
    worst, none = report_output._magma(np.array([[np.nan, np.inf, 0.0]]))[0, :2], report_output._magma(np.zeros((1, 1)))
    assert np.allclose(worst, report_output._magma(np.ones((1, 2)))[0]) and not np.allclose(worst[0], none[0, 0])
    rng = np.random.default_rng(0)
    ref = rng.random((20, 30, 4)).astype(np.float32)
    images = {("pt", 1.0): ref * 1.1, ("pt", 2.0): ref * 0.9}
    report_output.write_sheets(str(tmp_path / "i.png"), str(tmp_path / "e.png"), images, ref, ["pt"],
                               [1.0, 2.0], report_output.crop_box(ref.shape))
    assert read_image(str(tmp_path / "i.png")).shape[:2] == (28, 3 * 34 + 4)
    assert read_image(str(tmp_path / "e.png")).shape[:2] == (28, 2 * 34 + 4)
