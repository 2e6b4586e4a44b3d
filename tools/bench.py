"""`make bench`: measure the foundation's performance numbers and write BENCHMARKS.md.

Sections (each independent; a missing dependency prints "not available yet: <reason>"
instead of failing the run):
  1. machine: CPU model, cores, Python / bpy / numpy / embreex versions;
  2. export time of a ~1M-triangle mesh through engine/export.py (goal < 2 s);
  3. Embree rays/s alone (random rays against the Cornell box triangles) vs. the path
     tracer's effective rays/s (RenderStats counters["rays"] / render time);
  4. equal-time relMSE of Kaustika `pt` vs. Cycles on scenes/cornell.blend (same
     wall-clock budget, same run; reference = a long Cycles render), and the ratio.

    .venv/bin/python tools/bench.py [--budget SECONDS] [--out BENCHMARKS.md] [--quick]
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import tempfile
import time
import traceback

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))


class NotAvailable(Exception):
    pass


def _version(mod_name: str) -> str:
    try:
        mod = __import__(mod_name)
    except Exception as ex:
        return f"missing ({type(ex).__name__})"
    if mod_name == "bpy":
        return mod.app.version_string
    return getattr(mod, "__version__", None) or getattr(mod, "VERSION_STRING", "?")


def section_machine() -> list[str]:
    model = "?"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    rows = [("CPU", model), ("cores (os.cpu_count)", str(os.cpu_count())),
            ("usable cores", str(len(os.sched_getaffinity(0))) if hasattr(os, "sched_getaffinity") else "?"),
            ("OS", platform.platform()), ("Python", platform.python_version())]
    for m in ("bpy", "numpy", "embreex", "scipy", "OpenImageIO"):
        rows.append((m, _version(m)))
    return ["| item | value |", "| --- | --- |"] + [f"| {a} | {b} |" for a, b in rows]


def _bpy_with_kaustika():
    try:
        import bpy  # noqa: F401
    except Exception as ex:
        raise NotAvailable(f"bpy cannot be imported ({ex})")
    try:
        from kaustika.engine import batch
    except Exception as ex:
        raise NotAvailable(f"kaustika.engine.batch cannot be imported ({type(ex).__name__}: {ex})")
    batch.ensure_registered()
    return batch


def section_export(quick: bool) -> list[str]:
    _bpy_with_kaustika()
    import bmesh
    import bpy
    try:
        from kaustika.engine import export as kexport
    except Exception as ex:
        raise NotAvailable(f"engine/export.py cannot be imported ({ex})")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    # bmesh's ico sphere with subdivisions s has 20 * 4^(s-1) triangles: 9 -> 1,310,720.
    subdiv = 8 if quick else 9
    me = bpy.data.meshes.new("Big")
    bm = bmesh.new()
    bmesh.ops.create_icosphere(bm, subdivisions=subdiv, radius=1.0)
    bm.to_mesh(me)
    bm.free()
    ob = bpy.data.objects.new("Big", me)
    bpy.context.scene.collection.objects.link(ob)
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    cam.location = (0, -5, 0)
    cam.rotation_euler = (1.5708, 0, 0)
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.scene.camera = cam
    depsgraph = bpy.context.evaluated_depsgraph_get()
    times, tris = [], 0
    for _ in range(3):
        t0 = time.perf_counter()
        scene = kexport.export(depsgraph)
        times.append(time.perf_counter() - t0)
        tris = scene.geometry.count
    best = min(times)
    return ["| triangles | export, best of 3 [s] | all runs [s] | goal |", "| --- | --- | --- | --- |",
            f"| {tris:,} | {best:.3f} | {', '.join(f'{t:.3f}' for t in times)} | < 2 s "
            f"({'met' if best < 2 else 'NOT met'}) |"]


def _cornell_core_scene():
    batch = _bpy_with_kaustika()
    import bpy
    from kaustika.engine import export as kexport
    scene_path = os.path.join(ROOT, "scenes", "cornell.blend")
    if not os.path.exists(scene_path):
        raise NotAvailable("scenes/cornell.blend is missing (run `make scenes`)")
    batch.open_blend(scene_path)
    return kexport.export(bpy.context.evaluated_depsgraph_get())


def section_rays(quick: bool) -> list[str]:
    import numpy as np
    try:
        import embreex  # noqa: F401
        from embreex import rtcore_scene, mesh_construction
    except Exception as ex:
        raise NotAvailable(f"embreex ({ex})")
    scene = _cornell_core_scene()
    tris = scene.geometry.vertices.astype(np.float32)
    es = rtcore_scene.EmbreeScene()
    mesh_construction.TriangleMesh(es, tris)
    rng = np.random.default_rng(0)
    lo, hi = scene.bounds()
    n = 250_000 if quick else 1_000_000
    org = rng.uniform(lo, hi, (n, 3)).astype(np.float32)
    d = rng.normal(size=(n, 3))
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    es.run(org[:1000], d[:1000], output=1)  # warm-up
    t0 = time.perf_counter()
    es.run(org, d, output=1)
    bare = n / (time.perf_counter() - t0)
    lines = ["| measurement | rays/s |", "| --- | --- |",
             f"| bare Embree (embreex `scene.run`, output=1, {n:,} random rays, Cornell box, "
             f"{len(tris)} triangles, one batch) | {bare:,.0f} |"]
    # The path tracer through the core, with its counters.
    from kaustika.core.render import render
    from kaustika.core.settings import RenderSettings
    settings = RenderSettings.from_mapping({"algorithm": "pt", "passes": 4 if quick else 16, "seed": 1})
    t0 = time.perf_counter()
    _, stats = render(scene, settings)
    wall = time.perf_counter() - t0
    rays = stats.counters.get("rays")
    if not rays:
        lines.append("| path tracer | not available yet: RenderStats.counters has no 'rays' |")
        return lines
    eff = rays / wall
    lines.append(f"| path tracer `pt` (counters['rays'] / wall time, {stats.passes} passes, "
                 f"{rays:,} rays in {wall:.2f} s) | {eff:,.0f} |")
    embree_time = rays / bare
    lines.append("")
    lines.append(f"Estimated share of the path tracer's time inside Embree (rays / bare rate / wall): "
                 f"{100 * embree_time / wall:.0f} % (goal: at least 50 %).")
    phases = ", ".join(f"{k} {v:.2f} s" for k, v in stats.phases.items())
    lines.append(f"Phases: {phases}.")
    return lines


def section_equal_time(budget: float, quick: bool) -> list[str]:
    batch = _bpy_with_kaustika()
    import numpy as np
    import references as R
    import stats as S
    scene_path = os.path.join(ROOT, "scenes", "cornell.blend")
    if not os.path.exists(scene_path):
        raise NotAvailable("scenes/cornell.blend is missing (run `make scenes`)")
    ref_spp = 1024 if quick else 8192
    t0 = time.perf_counter()
    ref = R.cycles_reference("cornell", ref_spp, 1000)
    ref_time = time.perf_counter() - t0
    tmp = tempfile.mkdtemp(prefix="kaustika-bench-")
    rows = []
    # Kaustika: time budget, unlimited passes.
    out = os.path.join(tmp, "kaustika.exr")
    t0 = time.perf_counter()
    st = batch.render_file(scene_path, out, algorithm="pt", passes=0, time_limit=budget, seed=1)
    k_wall = time.perf_counter() - t0
    k_img = batch.read_image(out)
    rows.append(("Kaustika pt", k_wall, st.get("passes"), S.relmse(k_img, ref)))
    # Cycles: the same budget through its own time limit.
    scene = batch.open_blend(scene_path)
    out_c = os.path.join(tmp, "cycles.exr")
    R.apply_recipe(scene, 1 << 20, 1)
    scene.cycles.time_limit = budget
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    scene.render.filepath = out_c
    scene.render.use_file_extension = False
    import bpy
    t0 = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    c_wall = time.perf_counter() - t0
    c_img = R.read_exr(out_c)
    rows.append(("Cycles", c_wall, "-", S.relmse(c_img, ref)))
    lines = [f"Budget {budget:g} s each, scenes/cornell.blend at its own resolution; reference: Cycles "
             f"{ref_spp} spp (seed 1000, {ref_time:.0f} s incl. cache lookup), recipe in tests/references.py.",
             "", "| renderer | wall [s] | passes | relMSE | efficiency 1/(relMSE s) |", "| --- | --- | --- | --- | --- |"]
    for name, wall, passes, err in rows:
        lines.append(f"| {name} | {wall:.1f} | {passes} | {err:.4g} | {1 / (err * wall):.3g} |")
    ratio = rows[0][3] / rows[1][3]
    lines += ["", f"relMSE ratio Kaustika / Cycles at equal time: **{ratio:.2f}** (< 1 means Kaustika is better)."]
    mt = S.mean_test(k_img, ref)
    lines.append(f"Mean check against the reference: {mt}.")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Kaustika benchmarks -> BENCHMARKS.md")
    ap.add_argument("--budget", type=float, default=30.0, help="equal-time budget in seconds (default 30)")
    ap.add_argument("--out", default=os.path.join(ROOT, "BENCHMARKS.md"))
    ap.add_argument("--quick", action="store_true", help="smaller sizes, for a smoke run")
    args = ap.parse_args(argv)
    sections = [
        ("Machine", lambda: section_machine()),
        ("Export of a ~1M-triangle mesh", lambda: section_export(args.quick)),
        ("Embree alone vs. the path tracer", lambda: section_rays(args.quick)),
        (f"Equal-time relMSE on the Cornell box ({args.budget:g} s)", lambda: section_equal_time(args.budget, args.quick)),
    ]
    doc = ["# Kaustika benchmarks", "",
           f"Written by `make bench` (tools/bench.py) on {datetime.datetime.now().isoformat(timespec='seconds')}."
           " Benchmarks are measurements, not tests.", ""]
    for title, fn in sections:
        print(f"bench: {title} ...", flush=True)
        doc += [f"## {title}", ""]
        try:
            doc += fn()
        except NotAvailable as ex:
            doc.append(f"not available yet: {ex}")
        except Exception as ex:  # keep the other sections
            traceback.print_exc()
            doc.append(f"not available yet: {type(ex).__name__}: {ex}")
        doc.append("")
        print("\n".join(doc[-4:]), flush=True)
    with open(args.out, "w") as f:
        f.write("\n".join(doc))
    print(f"bench: wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
