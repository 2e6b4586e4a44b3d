"""`make bench`: measure Kaustika's performance beside its peers and write BENCHMARKS.md.

Every speed figure is a ratio to a peer measured in the same run on the same machine:
Blender's own mesh access for the export, bare Embree for ray throughput, Cycles on the
same .blend for image error at equal wall-clock time.  Sections (each independent; one that
cannot run writes "not available: <reason>" instead of failing the run):

  1. machine: CPU model, cores, Python / bpy / numpy / embreex / scipy versions;
  2. export of a ~1M-triangle mesh through engine/export.py (goal < 2 s), beside Blender's
     own ``to_mesh`` + ``foreach_get`` of the same arrays;
  3. bare Embree rays/s vs. the path tracer's effective rays/s, and the share of the
     tracer's time spent inside ``Accelerator._run`` (timed by wrapping it here);
  4. equal-time relMSE of ``pt`` vs. Cycles on scenes/cornell.blend;
  5. photon mapping: photons traced per second (beside bare Embree), cKDTree build and
     k-NN query rates at 1e6 and 1e7 photons, bytes per photon, and equal-time relMSE of
     ``pm`` vs. Cycles on the Cornell box and on scenes/glass_caustic.blend.
  14. media: equal-time relMSE beside Cycles on scenes/fog_caustic.blend (a volumetric caustic).
  15. subsurface: equal-time relMSE beside Cycles' Random Walk on the conformance suite's wax
      ball and wax slab lit from behind (scenes/conformance.py), rendered at 128x128.
  16. viewport: from an edit (view, lamp, object, mesh) to the restarted render's first frame
      on a 1.3 M-triangle mesh, beside a restart that keeps nothing (export + Embree build).
  8. cancellation: seconds from a stop request at a random time inside each phase (setup,
     photon tracing, tree build, gathering / camera passes; export) to the return, per
     algorithm, and the non-interruptible kd-tree build at 1e6 and 1e7 photons.
 13. instancing: scenes/instances_10k.blend (10,209 instances of one mesh), F12 to the first
     pass and the peak resident set of Kaustika (pt, one pass) beside Cycles (one sample),
     each in a fresh process.

References are long Cycles renders by the recipe in tests/references.py, rendered as two
halves with different seeds and cached in .cache/references (keyed on recipe, samples,
seed, resolution, the .blend and the bpy version).  The halves give the reference's own
noise, which is subtracted from every relMSE ("corrected" columns).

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

RES = (128, 128)            # equal-time resolution (both renderers)
QUICK = False


class NotAvailable(Exception):
    pass


# --------------------------------------------------------------------------- CPU accounting

def _proc_cpu() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _machine_busy() -> float:
    """Busy CPU seconds of the whole machine (all processes), from /proc/stat."""
    try:
        with open("/proc/stat") as f:
            parts = f.readline().split()[1:]
        vals = [int(x) for x in parts]
        idle = vals[3] + (vals[4] if len(vals) > 4 else 0)
        return (sum(vals[:8]) - idle) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError):
        return float("nan")


class Meter:
    """Wall time, this process's CPU time, and CPU time used by *other* processes."""

    def __enter__(self):
        self.w0, self.c0, self.m0 = time.perf_counter(), _proc_cpu(), _machine_busy()
        return self

    def __exit__(self, *exc):
        self.wall = time.perf_counter() - self.w0
        self.cpu = _proc_cpu() - self.c0
        self.others = max(0.0, (_machine_busy() - self.m0) - self.cpu)
        return False

    def line(self) -> str:
        cores = os.cpu_count() or 1
        return (f"Section wall {self.wall:.1f} s; this process {self.cpu:.1f} CPU-s "
                f"({self.cpu / max(self.wall, 1e-9):.2f} cores of {cores}); other processes on the "
                f"machine {self.others:.1f} CPU-s ({self.others / max(self.wall, 1e-9):.2f} cores)"
                + (" — **contended**: figures in this section are pessimistic" if
                   self.others / max(self.wall, 1e-9) > 0.25 else "") + ".")


# --------------------------------------------------------------------------- helpers

def _version(mod_name: str) -> str:
    try:
        mod = __import__(mod_name)
    except Exception as ex:
        return f"missing ({type(ex).__name__})"
    if mod_name == "bpy":
        return mod.app.version_string
    return getattr(mod, "__version__", None) or getattr(mod, "VERSION_STRING", "?")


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


def _scene_path(name: str) -> str:
    import references as R
    path = R.blend_path(name)
    if not os.path.exists(path):
        raise NotAvailable(f"{path} is missing (run `make scenes`)")
    return path


def _core_scene(name: str, resolution=None):
    """Export a generated .blend to the core scene (optionally at another resolution)."""
    batch = _bpy_with_kaustika()
    import bpy
    from kaustika.engine import export as kexport
    scene = batch.open_blend(_scene_path(name))
    if resolution is not None:
        scene.render.resolution_x, scene.render.resolution_y = resolution
        scene.render.resolution_percentage = 100
    return kexport.export(bpy.context.evaluated_depsgraph_get())


def _random_rays(lo, hi, n, seed=0):
    import numpy as np
    rng = np.random.default_rng(seed)
    org = rng.uniform(lo, hi, (n, 3)).astype(np.float32)
    d = rng.normal(size=(n, 3))
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    return org, d


def bare_embree(tris, org, d) -> dict:
    """Rays/s of embreex alone: one call on one thread, and the same 2^15-ray chunks on as
    many threads as the Accelerator uses (embreex releases the GIL)."""
    import numpy as np
    from concurrent.futures import ThreadPoolExecutor
    from embreex import rtcore_scene, mesh_construction
    from kaustika.core.accel import Accelerator
    es = rtcore_scene.EmbreeScene()
    mesh_construction.TriangleMesh(es, np.ascontiguousarray(tris, np.float32))
    es.run(org[:1000], d[:1000], output=1)  # warm-up (builds the BVH)
    n = len(org)
    t0 = time.perf_counter()
    es.run(org, d, output=1)
    one = n / (time.perf_counter() - t0)
    threads = min(2, os.cpu_count() or 1)
    chunk = Accelerator.CHUNK
    bounds = [(lo, min(lo + chunk, n)) for lo in range(0, n, chunk)]
    with ThreadPoolExecutor(threads) as pool:
        t0 = time.perf_counter()
        list(pool.map(lambda b: es.run(org[b[0]:b[1]], d[b[0]:b[1]], output=1), bounds))
        multi = n / (time.perf_counter() - t0)
    return {"one": one, "multi": multi, "threads": threads, "n": n}


class AccelTimer:
    """Wraps kaustika.core.accel.Accelerator._run (in this process only) to time Embree."""

    def __enter__(self):
        from kaustika.core import accel
        self.cls = accel.Accelerator
        self.orig = self.cls._run
        self.seconds, self.rays, self.calls = 0.0, 0, 0
        timer = self

        def timed(acc, origins, dirs, tmax, query):
            t0 = time.perf_counter()
            try:
                return timer.orig(acc, origins, dirs, tmax, query)
            finally:
                timer.seconds += time.perf_counter() - t0
                timer.rays += len(origins)
                timer.calls += 1
        self.cls._run = timed
        return self

    def __exit__(self, *exc):
        self.cls._run = self.orig
        return False


# --------------------------------------------------------------------------- references

def relmse_map(x, r):
    import numpy as np
    x, r = np.asarray(x, np.float64)[..., :3], np.asarray(r, np.float64)[..., :3]
    return (x - r) ** 2 / (r * r + 0.01)


def reference(scene: str, samples: int, resolution=RES, seeds=(1000, 1001), overrides=None):
    """(mean image, per-pixel variance of that mean, seconds spent rendering) of a Cycles
    reference made of two halves of ``samples // 2`` each, cached (``overrides``: recipe
    settings changed, as tests/references.py takes them)."""
    import numpy as np
    import references as R
    half = max(1, samples // 2)
    imgs, spent = [], 0.0
    for seed in seeds:
        key = R.recipe_key(scene, half, seed, dict(overrides or {}, bench_resolution=list(resolution)))
        path = os.path.join(R.CACHE, f"bench-{scene}-{resolution[0]}x{resolution[1]}-{key}.exr")
        if not os.path.exists(path):
            os.makedirs(R.CACHE, exist_ok=True)
            print(f"bench: rendering the Cycles reference {scene} {half} spp seed {seed} ...", flush=True)
            t0 = time.perf_counter()
            tmp = path + ".tmp.exr"
            R.render_cycles_local(scene, tmp, half, seed, overrides, tuple(resolution))
            os.replace(tmp, path)
            spent += time.perf_counter() - t0
        imgs.append(R.read_exr(path)[..., :3].astype(np.float64))
    a, b = imgs
    return (a + b) / 2, (a - b) ** 2 / 4, spent


def score(img, ref, ref_var) -> dict:
    """relMSE against the reference, raw and with the reference's own noise removed."""
    import numpy as np
    import stats as S
    den = ref * ref + 0.01
    per_pixel = np.mean(relmse_map(img, ref), axis=-1).ravel()
    raw = float(np.mean(per_pixel))
    worst = np.sort(per_pixel)[::-1][:max(1, len(per_pixel) // 100)]
    noise = float(np.mean(ref_var / den))
    return {"raw": raw, "ref_noise": noise, "corrected": raw - noise,
            "top1": float(worst.sum() / max(per_pixel.sum(), 1e-300)),
            "mean": float(np.mean(np.asarray(img)[..., :3])), "ref_mean": float(np.mean(ref)),
            "rmse": float(S.rmse(np.asarray(img)[..., :3], ref)) if hasattr(S, "rmse") else float("nan")}


def _cycles_threads() -> int:
    """The threads Cycles renders with here (Blender's automatic count)."""
    _bpy_with_kaustika()
    import bpy
    return int(bpy.context.scene.render.threads)


def render_cycles_budget(scene_name: str, budget: float, resolution=RES, seed=1, overrides=None):
    """Cycles by the recipe, stopped by its own time limit (sample count unbounded)."""
    _bpy_with_kaustika()
    import bpy
    import references as R
    tmp = tempfile.mkdtemp(prefix="kaustika-bench-")
    out = os.path.join(tmp, "cycles.exr")
    bpy.ops.wm.open_mainfile(filepath=_scene_path(scene_name), load_ui=False)
    scene = bpy.context.scene
    R.apply_recipe(scene, 1 << 24, seed, overrides)
    scene.cycles.time_limit = budget
    scene.render.resolution_x, scene.render.resolution_y = resolution
    scene.render.resolution_percentage = 100
    im = scene.render.image_settings
    if hasattr(im, "media_type"):
        im.media_type = "IMAGE"
    im.file_format = "OPEN_EXR"
    im.color_depth = "32"
    scene.render.filepath = out
    scene.render.use_file_extension = False
    t0 = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    wall = time.perf_counter() - t0
    return R.read_exr(out)[..., :3], wall


def render_kaustika_budget(scene_name: str, algorithm: str, budget: float, resolution=RES, seed=1,
                           sets=()):
    batch = _bpy_with_kaustika()
    tmp = tempfile.mkdtemp(prefix="kaustika-bench-")
    out = os.path.join(tmp, f"{algorithm}.exr")
    t0 = time.perf_counter()
    st = batch.render_file(_scene_path(scene_name), out, algorithm=algorithm, passes=0,
                           time_limit=budget, seed=seed, resolution=resolution, sets=list(sets))
    wall = time.perf_counter() - t0
    return batch.read_image(out)[..., :3], wall, st


def equal_time(scene_name: str, algorithms, budget: float, ref_spp: int,
               overrides=None) -> tuple[list[str], dict]:
    """Render ``scene_name`` with each Kaustika algorithm and with Cycles for ``budget`` s
    each, score all against the reference (Cycles' recipe with ``overrides``); returns
    markdown lines and the scores."""
    ref, ref_var, ref_time = reference(scene_name, ref_spp, overrides=overrides)
    rows = []
    for alg in algorithms:
        img, wall, st = render_kaustika_budget(scene_name, alg, budget)
        rows.append((f"Kaustika `{alg}`", wall, st.get("passes"), score(img, ref, ref_var), st))
    img, wall = render_cycles_budget(scene_name, budget, overrides=overrides)
    rows.append(("Cycles (recipe, time limit)", wall, "-", score(img, ref, ref_var), None))
    made = f"rendered in this run in {ref_time:.0f} s" if ref_time else "from the cache"
    lines = [f"Scene `scenes/{scene_name}.blend` at {RES[0]}x{RES[1]}; budget {budget:g} s of wall-clock "
             f"time for each renderer, run one after the other in this process. Reference: Cycles "
             f"{ref_spp} spp as two halves (seeds 1000, 1001; {made}); its own noise, estimated "
             f"from the halves, is subtracted in the *corrected* column. Kaustika renders with its "
             f"automatic process count (Blender's Threads, as Cycles' threads): worker processes for "
             f"independent passes, threads inside each pass for ppm and sppm.", "",
             "| renderer | wall [s] | passes | processes | relMSE raw | relMSE corrected | image mean (ref) |"
             " efficiency 1/(relMSE·wall) | share of raw error in the worst 1 % of pixels |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, wall, passes, sc, st in rows:
        eff = 1.0 / (max(sc["corrected"], 1e-12) * wall)
        procs = (st.get("counters") or {}).get("processes", 1) if st else f"{_cycles_threads()} threads"
        lines.append(f"| {name} | {wall:.1f} | {passes} | {procs} | {sc['raw']:.4g} | {sc['corrected']:.4g} | "
                     f"{sc['mean']:.4f} ({sc['ref_mean']:.4f}) | {eff:.3g} | {sc['top1']:.0%} |")
    lines.append(f"\nReference noise alone contributes relMSE {rows[0][3]['ref_noise']:.3g} to every raw figure.")
    cyc = rows[-1]
    out = {"cycles": cyc[3]["corrected"], "cycles_wall": cyc[1]}
    for name, wall, passes, sc, st in rows[:-1]:
        alg = name.split("`")[1]
        ratio = sc["corrected"] / cyc[3]["corrected"]
        eff_ratio = (sc["corrected"] * wall) / (cyc[3]["corrected"] * cyc[1])
        out[alg] = ratio
        over = wall / max(cyc[1], 1e-9)
        lines.append(f"- **relMSE ratio {alg} / Cycles at equal budget: {ratio:.3g}** (< 1: Kaustika better); "
                     f"with Cycles' relMSE scaled to {alg}'s actual wall ({wall:.1f} s vs. {cyc[1]:.1f} s; "
                     f"Cycles is unbiased, relMSE ∝ 1/t): {eff_ratio:.3g}."
                     + (f" {alg} overran the budget {over:.1f}x: the time limit is checked between passes."
                        if over > 1.2 else ""))
        if st:
            phases = ", ".join(f"{k} {v:.1f} s" for k, v in (st.get("phases") or {}).items())
            counters = st.get("counters") or {}
            lines.append(f"  - {alg} phases: {phases}; counters: "
                         + ", ".join(f"{k} {v:,}" for k, v in counters.items() if isinstance(v, int)))
    return lines, out


# --------------------------------------------------------------------------- sections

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
            ("memory", _meminfo()), ("OS", platform.platform()), ("Python", platform.python_version())]
    for m in ("bpy", "numpy", "embreex", "scipy", "OpenImageIO"):
        rows.append((m, _version(m)))
    rows.append(("load average at start (1/5/15 min)", " / ".join(f"{x:.2f}" for x in os.getloadavg())))
    try:
        import subprocess
        head = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", ROOT, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True).stdout.strip()
        rows.append(("code", f"git {head}" + (" plus uncommitted changes in the work tree" if dirty else "")))
    except OSError:
        pass
    return ["| item | value |", "| --- | --- |"] + [f"| {a} | {b} |" for a, b in rows]


def _meminfo() -> str:
    try:
        with open("/proc/meminfo") as f:
            kb = int(f.readline().split()[1])
        return f"{kb / 2**20:.1f} GiB"
    except (OSError, ValueError, IndexError):
        return "?"


def _big_mesh_scene(subdiv: int):
    """A fresh Blender scene of one smooth, UV-mapped bmesh ico sphere ("Big": 20 * 4^(s-1)
    triangles: 8 -> 327,680, 9 -> 1,310,720), a camera looking at it from 5 m and a point
    lamp ("Lamp"); returns (the sphere object, the evaluated depsgraph)."""
    import bmesh
    import bpy
    import numpy as np
    bpy.ops.wm.read_factory_settings(use_empty=True)
    me = bpy.data.meshes.new("Big")
    bm = bmesh.new()
    try:
        bmesh.ops.create_icosphere(bm, subdivisions=subdiv, radius=1.0, calc_uvs=True)
    except TypeError:
        bmesh.ops.create_icosphere(bm, subdivisions=subdiv, radius=1.0)
    bm.to_mesh(me)
    bm.free()
    me.polygons.foreach_set("use_smooth", np.ones(len(me.polygons), bool))
    ob = bpy.data.objects.new("Big", me)
    bpy.context.scene.collection.objects.link(ob)
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    cam.location = (0, -5, 0)
    cam.rotation_euler = (1.5708, 0, 0)
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.scene.camera = cam
    lamp = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", "POINT"))
    lamp.location = (3.0, -3.0, 3.0)
    bpy.context.scene.collection.objects.link(lamp)
    return ob, bpy.context.evaluated_depsgraph_get()


def section_export(quick: bool) -> list[str]:
    _bpy_with_kaustika()
    import numpy as np
    try:
        from kaustika.engine import export as kexport
    except Exception as ex:
        raise NotAvailable(f"engine/export.py cannot be imported ({ex})")
    ob, depsgraph = _big_mesh_scene(8 if quick else 9)

    def blender_own():
        """What any exporter must at least do: to_mesh and foreach_get of the same arrays
        (vertex positions, triangle vertices and corners, material index, corner normals, UVs)."""
        ob_eval = ob.evaluated_get(depsgraph)
        m = ob_eval.to_mesh()
        nt, nv, nl = len(m.loop_triangles), len(m.vertices), len(m.loops)
        co = np.empty(nv * 3, np.float32)
        m.vertices.foreach_get("co", co)
        tv = np.empty(nt * 3, np.int32)
        m.loop_triangles.foreach_get("vertices", tv)
        tl = np.empty(nt * 3, np.int32)
        m.loop_triangles.foreach_get("loops", tl)
        mi = np.empty(nt, np.int32)
        m.loop_triangles.foreach_get("material_index", mi)
        nrm = np.empty(nl * 3, np.float32)
        if hasattr(m, "corner_normals"):
            m.corner_normals.foreach_get("vector", nrm)
        else:
            m.loops.foreach_get("normal", nrm)
        if m.uv_layers.active is not None:
            uv = np.empty(nl * 2, np.float32)
            m.uv_layers.active.uv.foreach_get("vector", uv)
        ob_eval.to_mesh_clear()
        return nt

    times, base, tris = [], [], 0
    for _ in range(3):
        t0 = time.perf_counter()
        blender_own()
        base.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        scene = kexport.export(depsgraph)
        times.append(time.perf_counter() - t0)
        tris = scene.geometry.count
    best, bbest = min(times), min(base)
    many = _export_many_materials(kexport, quick)
    return ["Mesh: bmesh ico sphere, smooth shaded, with UVs; one object, one point lamp, a camera. "
            "Export = `engine.export.export(depsgraph)` to the core scene (arrays in world space). "
            "Blender's own = `to_mesh()` + `foreach_get` of positions, triangle vertices/corners, "
            "material index, corner normals and UVs into numpy + `to_mesh_clear()` (the floor any "
            "exporter pays). Alternated, 3 runs each, best reported.", "",
            "| triangles | Kaustika export, best [s] | all runs [s] | Blender's own, best [s] | ratio export / Blender's own | goal |",
            "| --- | --- | --- | --- | --- | --- |",
            f"| {tris:,} | {best:.3f} | {', '.join(f'{t:.3f}' for t in times)} | {bbest:.3f} | "
            f"**{best / bbest:.2f}** | < 2 s ({'met' if best < 2 else 'NOT met'}) |"] + many


def _sphere_grid(objects: int, subdiv: int, per_row: int, material=None):
    """A fresh Blender scene of ``objects`` ico spheres (20 * 4^(subdiv-1) triangles each)
    on a grid, a camera and a point lamp; ``material(i)`` may give each sphere a material.
    Returns the evaluated depsgraph."""
    import bmesh
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    for i in range(objects):
        me = bpy.data.meshes.new(f"M{i}")
        bm = bmesh.new()
        bmesh.ops.create_icosphere(bm, subdivisions=subdiv, radius=0.4)
        bm.to_mesh(me)
        bm.free()
        if material is not None:
            me.materials.append(material(i))
        ob = bpy.data.objects.new(f"O{i}", me)
        ob.location = (i % per_row, i // per_row, 0)
        sc.collection.objects.link(ob)
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    cam.location = (per_row / 2, -2 * per_row, 5)
    sc.collection.objects.link(cam)
    sc.camera = cam
    lamp = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", "POINT"))
    sc.collection.objects.link(lamp)
    return bpy.context.evaluated_depsgraph_get()


def _export_many_materials(kexport, quick: bool) -> list[str]:
    """issue 6: a ~1M-triangle scene of 50 objects, each with its own Principled BSDF
    material (base colour, roughness, metallic, transmission varied), under 3 s."""
    import bpy
    objects, subdiv = (50, 5) if quick else (50, 6)          # 20 * 4^(s-1) triangles each

    def principled(i):
        mat = bpy.data.materials.new(f"Mat{i}")
        mat.use_nodes = True
        bsdf = mat.node_tree.nodes["Principled BSDF"]
        bsdf.inputs["Base Color"].default_value = ((i * 37 % 100) / 100, (i * 53 % 100) / 100, 0.5, 1.0)
        bsdf.inputs["Roughness"].default_value = (i % 10) / 10
        bsdf.inputs["Metallic"].default_value = float(i % 3 == 0)
        name = "Transmission Weight" if "Transmission Weight" in bsdf.inputs else "Transmission"
        bsdf.inputs[name].default_value = float(i % 7 == 0)
        return mat

    dg = _sphere_grid(objects, subdiv, 10, principled)
    times, tris, mats = [], 0, 0
    for _ in range(3):
        t0 = time.perf_counter()
        scene = kexport.export(dg)
        times.append(time.perf_counter() - t0)
        tris, mats = scene.geometry.count, scene.materials.count
    best = min(times)
    return ["", f"{objects} objects (ico spheres), each with its own Principled BSDF material (base colour, "
            "roughness, metallic and transmission varied), one point lamp: the scene issue 6 names. "
            "3 runs, best reported.", "",
            "| triangles | materials | Kaustika export, best [s] | all runs [s] | goal |", "| --- | --- | --- | --- | --- |",
            f"| {tris:,} | {mats} | {best:.3f} | {', '.join(f'{t:.3f}' for t in times)} | "
            f"< 3 s ({'met' if best < 3 else 'NOT met'}) |"]


def section_rays(quick: bool) -> list[str]:
    import numpy as np
    try:
        import embreex  # noqa: F401
    except Exception as ex:
        raise NotAvailable(f"embreex ({ex})")
    size = RES if quick else (512, 512)
    scene = _core_scene("cornell", size)
    lo, hi = scene.bounds()
    org, d = _random_rays(lo, hi, 250_000 if quick else 1_000_000)
    bare = bare_embree(scene.geometry.vertices, org, d)
    from kaustika.core.render import render
    from kaustika.core.settings import RenderSettings
    # One process (a worker's Embree time would not be seen here), after a one-pass render
    # that loads the kernels, so the share is that of the passes.
    settings = RenderSettings.from_mapping({"algorithm": "pt", "passes": 4, "seed": 1, "processes": 1})
    render(scene, settings.replace(passes=1))
    with AccelTimer() as at:
        t0 = time.perf_counter()
        c0 = _proc_cpu()
        _, stats = render(scene, settings)
        wall = time.perf_counter() - t0
        cpu = _proc_cpu() - c0
    rays = stats.counters.get("rays") or at.rays
    eff = rays / wall
    inside = at.rays / max(at.seconds, 1e-12)
    lines = [f"Scene: scenes/cornell.blend exported at {size[0]}x{size[1]} ({scene.geometry.count} triangles). "
             f"Bare Embree: embreex `scene.run(..., output=1)` on {bare['n']:,} random rays (uniform origins "
             f"in the scene bounds, uniform directions). The path tracer runs through `core.render.render` "
             f"({stats.passes} passes, 1 sample/pixel each, max 12 bounces, one process, kernels loaded "
             f"by a render before); its time inside Embree is "
             f"measured by wrapping `Accelerator._run` (which also converts the arrays to float32 and "
             f"splits them over {bare['threads']} threads).", "",
             "| measurement | rays/s | ratio to bare Embree (same threads) |", "| --- | --- | --- |",
             f"| bare Embree, one call, 1 thread | {bare['one']:,.0f} | - |",
             f"| bare Embree, 2^15-ray chunks on {bare['threads']} threads (as the Accelerator) | "
             f"{bare['multi']:,.0f} | 1 |",
             f"| Embree as called by the path tracer (rays / time inside `Accelerator._run`) | "
             f"{inside:,.0f} | {inside / bare['multi']:.2f} |",
             f"| path tracer `pt` effective (counters['rays'] {rays:,} / wall {wall:.2f} s) | {eff:,.0f} | "
             f"**{eff / bare['multi']:.3f}** |", "",
             f"Share of the path tracer's wall time inside Embree calls: **{100 * at.seconds / wall:.1f} %** "
             f"({at.seconds:.2f} s of {wall:.2f} s, {at.calls} calls, mean {at.rays / max(at.calls, 1):,.0f} "
             f"rays per call; goal: at least 50 %). The tracer used {cpu / wall:.2f} cores on average "
             f"(CPU {cpu:.1f} s / wall {wall:.1f} s).",
             "Phases: " + ", ".join(f"{k} {v:.2f} s" for k, v in stats.phases.items()) + "."]
    return lines


def sample_variance(scene_name: str, algorithm: str, spp: int, seeds: int = 4, resolution=RES) -> str:
    """A markdown line: the variance of one sample of ``algorithm`` beside one of Cycles',
    at ``spp`` samples per pixel: the mean over pixels of each renderer's per-pixel variance
    across ``seeds`` renders, over (ref^2 + 0.01) (relMSE's weights), times spp.  Unlike
    equal time it does not depend on the machine's speed: the sampling alone."""
    import numpy as np
    import references as R
    batch = _bpy_with_kaustika()
    ref, _, _ = reference(scene_name, 1024)
    den = ref * ref + 0.01
    tmp = tempfile.mkdtemp(prefix="kaustika-bench-")
    ks, cs = [], []
    for s in range(seeds):
        out = os.path.join(tmp, f"k{s}.exr")
        batch.render_file(_scene_path(scene_name), out, algorithm=algorithm, passes=spp, seed=11 + s,
                          resolution=resolution)
        ks.append(batch.read_image(out)[..., :3].astype(np.float64))
        cs.append(R.render_cycles_local(scene_name, os.path.join(tmp, f"c{s}.exr"), spp, 100 + s, None,
                                        tuple(resolution))[..., :3].astype(np.float64))

    def per_sample(imgs):
        return float(np.mean(np.var(np.array(imgs), axis=0, ddof=1) / den)) * spp

    k, c = per_sample(ks), per_sample(cs)
    return (f"- Variance of one sample at {spp} samples per pixel ({seeds} seeds each; per-pixel variance "
            f"over (ref^2 + 0.01), times {spp}): `{algorithm}` {k:.3g}, Cycles {c:.3g}: **ratio {k / c:.2f}** "
            f"(machine-independent: equal time is this ratio times the ratio of the time a sample takes).")


def section_equal_time_pt(budget: float, quick: bool, cache: dict) -> list[str]:
    # A reference of 4096 samples: at 1024 its own noise (relMSE 5.7e-4) exceeded what both
    # renderers reach in 30 s, and subtracting it left their figures to its luck.
    lines, out = equal_time("cornell", ("pt", "pm"), budget, 1024 if quick else 4096)
    cache["cornell"] = (lines, out)
    lines = [l for l in lines if "`pm`" not in l and "pm phases" not in l and "ratio pm" not in l]
    return lines + [sample_variance("cornell", "pt", 16 if quick else 64)]


def _surface_points(tris, count: int, seed: int):
    """``count`` points uniform by area over the triangles (T,3,3): float32 positions and
    the triangle of each (where photons land in a diffuse scene)."""
    import numpy as np
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    g = np.random.default_rng(seed)
    t = g.choice(len(tris), count, p=area / area.sum())
    a, b = g.random(count), g.random(count)
    flip = a + b > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    v = tris[t]
    return (v[:, 0] + a[:, None] * (v[:, 1] - v[:, 0]) + b[:, None] * (v[:, 2] - v[:, 0])).astype(np.float32), t


def section_photons(budget: float, quick: bool, cache: dict) -> list[str]:
    import numpy as np
    from scipy.spatial import cKDTree
    from kaustika.core import photons as kp
    from kaustika.core.integrators.common import RenderContext
    from kaustika.core.render import RenderStats
    from kaustika.core.sampling import rng_for
    lines = []
    # -- photons traced per second ------------------------------------------------------
    scene = _core_scene("cornell", RES)
    ctx = RenderContext(scene, RenderStats())
    lo, hi = scene.bounds()
    org, d = _random_rays(lo, hi, 250_000 if quick else 1_000_000)
    bare = bare_embree(scene.geometry.vertices, org, d)
    n = 100_000 if quick else 400_000
    rng = rng_for(1, 0, 1)
    batch = 1 << 17
    ctx.accel.rays_traced = 0
    stored = 0
    with AccelTimer() as at:
        t0 = time.perf_counter()
        parts = []
        for lo_ in range(0, n, batch):
            m = min(batch, n - lo_)
            o, dd, flux = kp.emit(ctx.lights, m, rng, n_total=n)
            g, _c = kp.trace_photons(ctx, o, dd, flux, rng, 12)
            parts.append(g)
        wall = time.perf_counter() - t0
    gbatch = kp.PhotonBatch.concat(parts)
    stored = len(gbatch)
    segs = at.rays
    lines += [f"Photon tracing: {n:,} photons emitted from the Cornell box's area light and traced "
              f"(`core.photons.emit` + `trace_photons`, max 12 bounces, Russian roulette) in batches of "
              f"{batch:,}, as `pm` does for its global map.", "",
              "| measurement | rate /s | ratio to bare Embree rays/s (2 threads) |", "| --- | --- | --- |",
              f"| bare Embree rays (2^15-ray chunks, {bare['threads']} threads) | {bare['multi']:,.0f} | 1 |",
              f"| photons emitted and traced to termination | {n / wall:,.0f} | **{n / wall / bare['multi']:.3f}** |",
              f"| photon records stored ({stored:,} = {stored / n:.2f} per photon) | {stored / wall:,.0f} | "
              f"{stored / wall / bare['multi']:.3f} |",
              f"| photon ray segments ({segs:,}) | {segs / wall:,.0f} | {segs / wall / bare['multi']:.3f} |", "",
              f"Share of the photon tracing time inside Embree: {100 * at.seconds / wall:.1f} % "
              f"({at.seconds:.2f} s of {wall:.2f} s).", ""]
    # -- bytes per photon ----------------------------------------------------------------
    pm = kp.PhotonMap(gbatch)
    held = {"records": pm.records.nbytes}
    if pm.hidden is not None:
        held["hidden-ray bits"] = pm.hidden.nbytes
    if pm.tree is not None:
        held["tree positions (float64)"] = pm.tree.data.nbytes
        held["tree indices"] = pm.tree.indices.nbytes
    total = sum(held.values())
    lines += [f"Bytes held per stored photon (`PhotonMap.bytes_per_photon`, records, arrays and tree): "
              f"**{pm.bytes_per_photon:.1f}** over a map of {pm.count:,} photons ("
              + ", ".join(f"{k} {v / max(pm.count, 1):.1f}" for k, v in held.items() if v)
              + f"; the record: {kp.PHOTON_RECORD}; the kd-tree's node array is not counted; goal <= 40).", ""]
    # -- kd-tree build and k-NN query ----------------------------------------------------
    tris = scene.geometry.vertices.astype(np.float64)
    centre, radius = scene.bounding_sphere()
    r_max = 0.1 * radius                   # PhotonMapper's automatic global radius
    k = 50
    nq = 100_000 if not quick else 20_000
    sizes = (1_000_000,) if quick else (1_000_000, 10_000_000)

    def surface_points(count, seed):
        return _surface_points(tris, count, seed)[0]

    q = surface_points(nq, 7)
    lines += [f"kd-tree: scipy {_version('scipy')} `cKDTree(positions, leafsize=16, balanced_tree=True, "
              f"compact_nodes=True)` as `PhotonMap` builds it, over float32 positions distributed uniformly "
              f"over the Cornell box's surfaces (where photons land); queries: {nq:,} surface points, "
              f"`query(k={k}, distance_upper_bound={r_max:.3f} (= 0.1 x scene radius, pm's automatic global "
              f"radius), workers=2)`.", "",
              "| photons | build [s] | build rate [photons/s] | k-NN queries/s (k=50) | photons found per query (mean) |",
              "| --- | --- | --- | --- | --- |"]
    for size in sizes:
        pts = surface_points(size, size)
        t0 = time.perf_counter()
        tree = cKDTree(pts, leafsize=16, balanced_tree=True, compact_nodes=True)
        tb = time.perf_counter() - t0
        tree.query(q[:1000], k=k, distance_upper_bound=r_max, workers=2)
        t0 = time.perf_counter()
        dist, _ = tree.query(q, k=k, distance_upper_bound=r_max, workers=2)
        tq = time.perf_counter() - t0
        found = float(np.isfinite(dist).sum(axis=1).mean())
        lines.append(f"| {size:,} | {tb:.2f} | {size / tb:,.0f} | {nq / tq:,.0f} | {found:.1f} |")
        del tree, pts, dist
    lines.append("")
    # -- equal time ----------------------------------------------------------------------
    if "cornell" in cache:
        c_lines, _ = cache["cornell"]
        lines += ["### Equal time, Cornell box (same run as the `pt` section above)", ""]
        lines += [l for l in c_lines if "`pt`" not in l and "pt phases" not in l and "ratio pt" not in l]
    else:
        c_lines, _ = equal_time("cornell", ("pm",), budget, 1024 if quick else 4096)
        lines += ["### Equal time, Cornell box", ""] + c_lines
    lines += ["", "### Equal time, glass caustic (goal: `pm` beats Cycles)", "",
              "Glass ball (IOR 1.5, roughness 0) floating over a diffuse floor, lit by a sphere light "
              "of radius 0.08 m behind and above it (scenes/params.py GLASS_CAUSTIC). The caustic disc "
              "in the ball's shadow is lit only by L S S D paths.", ""]
    g_lines, g_out = equal_time("glass_caustic", ("pm", "pt"), budget, 2048 if quick else 4096)
    lines += g_lines
    verdict = "met" if g_out.get("pm", 9) < 1 else "NOT met"
    lines += ["", f"Goal `pm` beats Cycles on the glass caustic at equal time: **{verdict}** "
                  f"(ratio {g_out.get('pm', float('nan')):.3g})."]
    return lines


def section_auto(budget: float, quick: bool) -> list[str]:
    """issue 7: on diffuse scenes, is `auto` within 1.5x of the best fixed algorithm's time
    to a given relMSE?  Efficiency = 1 / (relMSE x wall): for unbiased estimators relMSE x t
    is constant, so the efficiency ratio is the ratio of times to equal relMSE."""
    lines = []
    for scene in ("cornell", "cornell_emissive"):
        e_lines, _ = equal_time(scene, ("auto", "pt", "pm", "sppm"), budget, 512 if quick else 1024)
        lines += [f"### `{scene}`", ""] + [l for l in e_lines if not l.startswith("  -")]
        eff = {}
        column = None
        for line in e_lines:
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if line.startswith("| renderer |"):
                column = next(i for i, c in enumerate(cells) if c.startswith("efficiency"))
            elif line.startswith("| Kaustika `"):
                eff[cells[0].split("`")[1]] = float(cells[column])
        fixed = {a: e for a, e in eff.items() if a != "auto"}
        best = max(fixed, key=fixed.get)
        ratio = fixed[best] / max(eff.get("auto", 0.0), 1e-300)
        lines += ["", f"Best fixed algorithm: `{best}`; its efficiency over `auto`'s: **{ratio:.2f}x** "
                      f"(goal <= 1.5: **{'met' if ratio <= 1.5 else 'NOT met'}**).", ""]
    return lines


def _existing_sections(path: str) -> dict:
    """Sections of an existing BENCHMARKS.md by number ("## 3. ..." -> "3"), with their lines."""
    if not os.path.exists(path):
        return {}
    out, current = {}, None
    for line in open(path).read().splitlines():
        if line.startswith("## "):
            head = line[3:].split(".")[0]
            current = head if head.isdigit() else None
            if current:
                out[current] = []
        if current:
            out[current].append(line)
    return out


def _fit_slope(xs, ys) -> float:
    """Least-squares slope of log(y) against log(x)."""
    import numpy as np
    lx, ly = np.log(np.asarray(xs, float)), np.log(np.asarray(ys, float))
    return float(np.polyfit(lx, ly, 1)[0])


def section_progressive(quick: bool) -> list[str]:
    """Error vs. passes and vs. seconds of ppm, sppm and pppm against the exact answer."""
    import numpy as np
    sys.path.insert(0, os.path.join(ROOT, "tests", "core"))
    from builders import mirror_caustic_exact, mirror_caustic_scene
    from kaustika.core.render import render
    from kaustika.core.settings import RenderSettings
    scene = mirror_caustic_scene(32)
    exact = mirror_caustic_exact(scene)
    ladder = [1, 4, 16] if quick else [1, 4, 16, 64]
    lines = ["Core scene `tests/core/builders.py: mirror_caustic_scene(32)` (a point light beside a mirror "
             "over a diffuse floor, orthographic view); exact answer = direct light + its mirror image. "
             "50 000 photons per pass, alpha = 2/3 (the optimum of Knaus & Zwicker) and the default 0.7; "
             "relMSE over the floor, one seed. Theory: MSE falls as N^(-2/3) at best (alpha = 2/3).", "",
             "| algorithm | alpha | " + " | ".join(f"relMSE @{n}" for n in ladder) +
             " | slope vs. passes | slope vs. seconds |", "| --- | --- |" + " --- |" * (len(ladder) + 2)]
    for alg in ("ppm", "sppm", "pppm"):
        for alpha in (2 / 3, 0.7):
            errs, secs = [], []
            for n in ladder:
                t0 = time.perf_counter()
                img, _ = render(scene, RenderSettings().replace(algorithm=alg, passes=n, seed=1, alpha=alpha,
                                                                photons_per_pass=50_000))
                secs.append(time.perf_counter() - t0)
                x = img[..., 0]
                errs.append(float(np.mean((x - exact) ** 2 / (exact ** 2 + 0.01))))
            lines.append(f"| `{alg}` | {alpha:.3g} | " + " | ".join(f"{e:.3g}" for e in errs) +
                         f" | {_fit_slope(ladder, errs):.2f} | {_fit_slope(secs, errs):.2f} |")
    lines.append("\n`ppm` keeps its first pass's visible points, so against the pixel-averaged exact image it "
                 "levels off at the sub-pixel sampling error (its own test compares it at its visible points).")
    return lines


SMALLVCM_CPU_S_PER_PASS = (1.4, 2.9)   # ../shared/reference/anchors_algorithms.md, 512^2 VCM iteration
# Its per-scene figures (``vcm -i 64``: CPU seconds / 64 iterations, same file, section 1.10).
# Scene 1 is the one lit as ours are, by an area light under the ceiling (its "light box"),
# in the same Cornell box; scene 3's constant sky enters through the open front.
SMALLVCM_SCENE_CPU_S = {"s0 sun": 133 / 64, "s1 area light": 185 / 64, "s2 point": 148 / 64, "s3 sky": 88 / 64}
SMALLVCM_SAME_SCENE = "s1 area light"


def vcm_pass_cpu(name: str, res) -> tuple[list[float], dict]:
    """CPU seconds of VCM passes 1 and 2 (pass 0 warms up) on scene ``name``, as SmallVCM's
    iteration: its merge radius rule (0.003 of the scene sphere's radius) and maximum path
    length of 10 segments (max_depth 8, see core.integrators.vcm), one process, set-up
    (imports, Embree build, scene analysis) left out as in its per-iteration figure."""
    from kaustika.core.film import Film
    from kaustika.core.integrators import make_integrator
    from kaustika.core.render import RenderStats
    from kaustika.core.settings import RenderSettings
    scene = _core_scene(name, resolution=res)
    settings = RenderSettings().replace(algorithm="vcm", passes=1, seed=1, scene_analysis=False, radius_factor=0.003,
                                        max_depth=8, processes=1)
    stats = RenderStats()
    integrator = make_integrator(scene, settings, stats, lambda: False)
    film = Film(*res)
    cpu = []
    for index in range(3):
        c0 = time.process_time()
        integrator.render_pass(index, film)
        cpu.append(time.process_time() - c0)
    return cpu[1:], stats.counters


def section_vcm(budget: float, quick: bool, cache: dict) -> list[str]:
    """One 512^2 VCM pass on the Cornell boxes beside SmallVCM's figure; equal-time table."""
    res = (128, 128) if quick else (512, 512)
    scale = (512 * 512) / (res[0] * res[1])
    lo, hi = SMALLVCM_CPU_S_PER_PASS
    same = SMALLVCM_SCENE_CPU_S[SMALLVCM_SAME_SCENE]
    lines = [f"CPU time of one VCM pass (merging and connections both on) at {res[0]}x{res[1]}, as SmallVCM's "
             "iteration: its radius rule (radius_factor 0.003) and maximum path length (10 segments, max_depth 8), "
             "one process, passes 1 and 2 of a render (pass 0 and the set-up left out). SmallVCM (C++, measured "
             "here earlier on the same kind of machine, ../shared/reference/anchors_algorithms.md; CPU-s per 512^2 "
             "iteration of `vcm -i 64`): " + ", ".join(f"{k} {v:.2f}" for k, v in SMALLVCM_SCENE_CPU_S.items())
             + f". Its scene {SMALLVCM_SAME_SCENE.split()[0]} is the one lit as ours: an area light under the "
             "ceiling of the Cornell box.", "",
             "| scene | light vertices | merge radius | CPU-s per pass (passes 1, 2) | / SmallVCM "
             f"{SMALLVCM_SAME_SCENE} | / SmallVCM {lo}-{hi} |", "| --- | --- | --- | --- | --- | --- |"]
    worst = 0.0
    for name in ("cornell", "cornell_spheres"):
        cpu, counters = vcm_pass_cpu(name, res)
        per = max(cpu) * scale
        worst = max(worst, per)
        lines.append(f"| `scenes/{name}.blend` | {counters.get('light_vertices', 0):,} | "
                     f"{counters.get('merge_radius', 0):.4g} | {', '.join(f'{c * scale:.1f}' for c in cpu)} | "
                     f"{per / same:.1f}x | {per / hi:.1f}x - {per / lo:.1f}x |")
    lines += ["", f"- **Kaustika / SmallVCM CPU time per 512^2 pass, the slower of the two passes and scenes: "
              f"{worst / same:.1f}x its area-lit scene ({worst / hi:.1f}x - {worst / lo:.1f}x its range over all "
              f"four scenes); goal within 5x: {'met' if worst / same <= 5 else 'not met'} for the same scene, "
              f"{'met' if worst / lo <= 5 else 'not met'} for its fastest (sky-lit) one**"
              + (" (scaled from 128^2)" if quick else "")]
    algorithms = ["pt", "lt", "bpt", "bpm", "vcm", "sppm", "pm"]
    # cornell_spheres: its caustics seen in the mirror ball and through the glass ball are
    # the noisiest part of a Cycles render, so its reference gets 4x the samples.
    for name, full_spp in (("cornell", 4096), ("glass_caustic", 4096), ("cornell_spheres", 16384)):
        spp = cache.get(f"{name}_spp", full_spp // 4 if quick else full_spp)
        table, out = equal_time(name, algorithms, budget, spp)
        lines += ["", f"### Equal time, `{name}` ({budget:g} s each)", ""] + table
        if name == "glass_caustic":
            lines.append("\n- The Cycles reference holds almost none of the caustic (a path tracer rarely reaches the "
                         "small lamp through the ball; see the worst-1 % column): this table ranks the methods "
                         "on the rest of the image, and counts a correct caustic as error.")
        if name == "cornell_spheres":
            lines.append("\n- lt's mean is low by construction: pixels that see the mirror or the glass ball start "
                         "with a specular camera vertex, which a light subpath cannot connect to.")
            rivals = {"bpt": out["bpt"], "sppm": out["sppm"], "Cycles": 1.0}
            beaten = all(out["vcm"] < v for v in rivals.values())
            lines.append("\n- **SDS goal, vcm beats bpt, sppm and Cycles in equal-time relMSE: "
                         f"{'met' if beaten else 'not met'}** (relMSE / vcm's: "
                         + ", ".join(f"{k} {v / out['vcm']:.3g}x" for k, v in rivals.items()) + ")")
    lines += ["", f"### Equal time against the exact answer, caustics seen in a mirror ({budget:g} s each)", ""]
    lines += equal_time_sds_exact(["pt", "bpt", "bpm", "vcm", "sppm", "pm"], budget, 64 if quick else 128)
    return lines


def equal_time_sds_exact(algorithms, budget: float, size: int) -> list[str]:
    """Equal wall time on the core scene tests/core/builders.py: mirror_sds_scene, whose
    exact image is known (no reference render, so no reference noise or missing caustic)."""
    import numpy as np
    sys.path.insert(0, os.path.join(ROOT, "tests", "core"))
    from builders import mirror_sds_exact, mirror_sds_scene
    from kaustika.core.render import render
    from kaustika.core.settings import RenderSettings
    scene = mirror_sds_scene(size)
    exact, via_mirror = mirror_sds_exact(scene, with_mirror_share=True)
    m = via_mirror == 1
    lines = [f"Core scene `mirror_sds_scene({size})` ({size}x{size}): a point light beside a mirror over a "
             f"diffuse floor, seen by a pinhole camera partly in the mirror: {int(m.sum()):,} of {m.size:,} pixels "
             "see the floor via the mirror, where the mirror image of the light makes paths L S D S E that pt and "
             "bpt cannot sample; the others see the floor directly (L D E, L S D E). Exact image: analytic, "
             "box-filtered. Default settings, seed 1, one after the other in this process.", "",
             "| algorithm | wall [s] | passes | relMSE | relMSE via the mirror | mean / exact | "
             "efficiency 1/(relMSE·wall) |", "| --- | --- | --- | --- | --- | --- | --- |"]
    best = {}
    for alg in algorithms:
        t0 = time.perf_counter()
        img, st = render(scene, RenderSettings().replace(algorithm=alg, seed=1, passes=0, time_limit=budget))
        wall = time.perf_counter() - t0
        err = np.mean((img[..., :3] - exact[..., None]) ** 2 / (exact[..., None] ** 2 + 0.01), axis=-1)
        rel, rel_m = float(err.mean()), float(err[m].mean())
        best[alg] = rel
        lines.append(f"| `{alg}` | {wall:.1f} | {st.passes} | {rel:.4g} | {rel_m:.4g} | "
                     f"{img[..., :3].mean() / exact.mean():.4f} | {1.0 / (max(rel, 1e-12) * wall):.3g} |")
    if "vcm" in best:
        others = ", ".join(f"{a} {best[a] / best['vcm']:.2g}x" for a in best if a != "vcm")
        lines.append(f"\n- **relMSE of each algorithm / vcm's** (> 1: vcm better): {others}")
    return lines


# --------------------------------------------------------------------------- 8. cancellation

def _latency_stats(values) -> str:
    import numpy as np
    if not len(values):
        return "- | -"
    return f"{np.median(values):.3f} | {np.max(values):.3f}"


def _phase_timeline(scene, settings):
    """One render with the times (from the render() call) of the first poll and of every
    ``stats.add_time`` (each called where its phase ends).  Returns the phase windows
    [(name, start, end)]: ``setup`` (accel build, scene analysis, integrator construction:
    up to the render loop's first poll), then the phases of pass 0 in the order they end."""
    from kaustika.core.render import RenderStats, render
    stats = RenderStats()
    events, polls = [], []
    real_add = stats.add_time
    t0 = time.perf_counter()

    def add_time(phase, seconds):
        real_add(phase, seconds)
        events.append((phase, time.perf_counter() - t0))

    def should_stop():
        polls.append(time.perf_counter() - t0)
        return False

    stats.add_time = add_time
    render(scene, settings, should_stop=should_stop, stats=stats)
    first_poll = polls[0]
    windows, start = [("setup", 0.0, first_poll)], first_poll
    in_pass = [(n, t) for n, t in events if n not in ("accel_build", "camera_passes")]
    if not in_pass:
        in_pass = [("camera", t) for n, t in events if n == "camera_passes"]
    for name, t in in_pass:
        windows.append((name, start, t))
        start = t
    return windows


def _stop_at(scene, settings, request: float, phases):
    """Render with should_stop() turning true ``request`` seconds after the call; returns
    (the phase running at the request, seconds from the request to render() returning,
    whether the render was cancelled rather than finished first) or None when the render
    ended before the request."""
    from kaustika.core.render import RenderStats, render
    stats = RenderStats()
    done, polls = [], []
    real_add = stats.add_time
    t0 = time.perf_counter()

    def add_time(phase, seconds):
        real_add(phase, seconds)
        if phase not in ("accel_build", "camera_passes"):
            done.append(time.perf_counter() - t0)

    def should_stop():
        now = time.perf_counter() - t0
        polls.append(now)
        return now >= request

    stats.add_time = add_time
    _, st = render(scene, settings, should_stop=should_stop, stats=stats)
    back = time.perf_counter() - t0
    if back < request:
        return None
    if polls[0] >= request:
        phase = "setup"
    else:
        finished = sum(1 for t in done if t < request)
        phase = phases[1 + min(finished, len(phases) - 2)]
    return phase, back - request, st.cancelled


def _cancel_export_rows(quick: bool, trials: int, rng) -> list[str]:
    """Export latency through engine/export.py with a stand-in engine whose test_break()
    turns true at a random time; and the one-mesh worst case."""
    _bpy_with_kaustika()
    import bmesh
    import bpy
    import numpy as np
    from kaustika.engine import export as kexport

    class Engine:
        camera_override = None

        def __init__(self, at):
            self.at, self.t0 = at, time.perf_counter()

        def test_break(self):
            return time.perf_counter() - self.t0 >= self.at

    def build(objects, subdiv):
        return _sphere_grid(objects, subdiv, 20)

    rows = []
    # 200 distinct meshes of 5,120 triangles (ico sphere, 5 subdivisions): ~1M triangles.
    objects = 50 if quick else 200
    dg = build(objects, 5)
    t0 = time.perf_counter()
    geo = kexport.export(dg).geometry
    total = time.perf_counter() - t0
    lat = []
    for _ in range(trials):
        at = rng.uniform(0, total)
        eng = Engine(at)
        try:
            kexport.export(dg, engine=eng)
        except kexport.ExportCancelled:
            lat.append(time.perf_counter() - eng.t0 - at)
    rows.append(f"| export | {objects} distinct meshes, {geo.count:,} triangles | {total:.2f} | {len(lat)} | "
                f"{_latency_stats(lat)} | after the next mesh conversion or every {kexport.TEST_BREAK_EVERY} instances |")
    # One big mesh: its conversion is one unit of work (to_mesh + foreach_get), not interruptible.
    subdiv = 8 if quick else 9
    dg = build(1, subdiv)
    t0 = time.perf_counter()
    geo = kexport.export(dg).geometry
    one = time.perf_counter() - t0
    rows.append(f"| export | one mesh of {geo.count:,} triangles | {one:.2f} | - | {one:.3f} (worst case) | "
                f"{one:.3f} | not interruptible: one conversion |")
    return rows


def section_cancel_latency(quick: bool) -> list[str]:
    """Seconds from a stop request to render() returning, per phase and algorithm."""
    import numpy as np
    sys.path.insert(0, os.path.join(ROOT, "tests", "core"))
    from builders import cornell_scene
    from kaustika.core import photons as kp
    from kaustika.core.render import render
    from kaustika.core.settings import RenderSettings
    size = 128 if quick else 512
    trials = 2 if quick else 5
    rng = np.random.default_rng(8)
    scene = cornell_scene(size=size)
    lines = [f"Core scene `tests/core/builders.py: cornell_scene(size={size})` (diffuse Cornell box, area "
             "light), default settings (photon counts, chunk sizes, scene analysis on), one pass. For each "
             "phase a calibration render gives its window (from the render loop's first poll, then from one "
             "`stats.add_time` to the next); then `should_stop()` turns true at a uniformly random time inside "
             f"the window, {trials} times, and the latency is the time from that moment to `render()` "
             "returning. The phase is re-read from each trial's own timeline (a request may land in a "
             "neighbour phase). `setup` = accel build, scene analysis probes, integrator construction: no "
             "poll inside, the render loop's first poll ends it.", "",
             "| algorithm | phase | phase length [s] | trials | latency median [s] | latency max [s] | "
             "what bounds it |", "| --- | --- | --- | --- | --- | --- | --- |"]
    from kaustika.core.integrators import path_tracer, photon_mapping, progressive, vcm
    pm_chunk, pm_batch = photon_mapping.PhotonMapper.CHUNK, photon_mapping.PHOTON_BATCH
    what = {
        "setup": "the first poll of the render loop",
        "camera": f"one chunk of {path_tracer.PathTracer.CHUNK:,} camera samples",
        "photon_tracing": f"one batch of {pm_batch:,} photons",
        "visibility_probe": f"one camera chunk of the probe ({pm_chunk:,} pixels)",
        "tree_build": "the kd-tree build (polled from its worker thread every 50 ms), then one chunk of "
                      "16,384 precomputed-radiance queries",
        "gathering": f"pm: {pm_chunk:,} camera samples with final gathering; sppm: one batch of "
                     f"{progressive.PHOTON_BATCH:,} photons traced and gathered",
        "radius_probe": "a camera chunk or a photon batch of the probe",
        "visible_points": f"a camera chunk ({progressive.CAMERA_CHUNK:,}) or its light samples",
        "light_paths": f"{4 * vcm.VertexMerging.CHUNK:,} light subpaths",
        "camera_paths": f"{vcm.VertexMerging.CHUNK:,} camera subpaths (connections, merging)",
    }
    worst, finished = {}, 0
    for alg in ("pt", "pm", "sppm", "vcm"):
        settings = RenderSettings().replace(algorithm=alg, passes=1, seed=1)
        render(cornell_scene(size=16), settings)          # warm-up: lazy imports, first-call costs
        windows = _phase_timeline(scene, settings)
        names = [w[0] for w in windows]
        got = {n: [] for n in names}
        for name, a, b in windows:
            for _ in range(trials):
                r = _stop_at(scene, settings, a + rng.uniform(0.02, 0.98) * (b - a), names)
                if r is not None:
                    got[r[0]].append(r[1])
                    finished += not r[2]
        for name, a, b in windows:
            lines.append(f"| `{alg}` | {name} | {b - a:.2f} | {len(got[name])} | {_latency_stats(got[name])} | "
                         f"{what.get(name, '')} |")
            if got[name]:
                worst[(alg, name)] = max(got[name])
        print(f"bench:   cancel latency {alg} done", flush=True)
    # -- the kd-tree (not interruptible) and the precomputed radiance at 1e6 and 1e7 photons
    import numpy as np
    from kaustika.core.integrators.common import RenderContext
    from kaustika.core.render import RenderStats
    ctx = RenderContext(scene, RenderStats())
    tris = scene.geometry.vertices.astype(np.float64)
    r_max = 0.1 * ctx.radius

    def batch_of(n, seed):
        pos, t = _surface_points(tris, n, seed)
        nrm = ctx.accel.normal_of(t).astype(np.float32)
        flux = np.full((n, 3), 1.0 / n, np.float32)
        return kp.PhotonBatch(pos, nrm, flux, nrm, scene.geometry.material[t].astype(np.int32))

    from kaustika.core.render import Cancelled
    lines += ["", "`pm`'s tree_build phase at large photon counts: the `PhotonMap` kd-tree builds in a worker "
              "thread while the stop check runs every 50 ms (`photons.build_tree`), then `PrecomputedRadiance` "
              "(k-NN at every 8th photon, k = 50, r_max = 0.1 x scene radius) polls between chunks of 16,384 "
              "queries. Photons uniformly on the Cornell box's surfaces; a stop requested at a random time "
              "inside the build (latency = request to the exception reaching the caller).", "",
              "| stored photons | `PhotonMap` build [s] | stop latency in the build [s] | "
              "`PrecomputedRadiance` [s] | its longest chunk [s] |", "| --- | --- | --- | --- | --- |"]
    for n in ((1_000_000,) if quick else (1_000_000, 10_000_000)):
        b = batch_of(n, 1)
        t0 = time.perf_counter()
        pmap = kp.PhotonMap(b)
        build = time.perf_counter() - t0
        request = time.perf_counter() + rng.uniform(0.1, 0.9) * build
        latency = float("nan")

        def stop_at_request():
            if time.perf_counter() >= request:
                raise Cancelled()

        try:
            kp.build_tree(b.position, stop_at_request)
        except Cancelled:
            latency = time.perf_counter() - request
        chunk_times = []
        last = [time.perf_counter()]

        def time_chunks():
            now = time.perf_counter()
            chunk_times.append(now - last[0])
            last[0] = now

        t0 = time.perf_counter()
        kp.PrecomputedRadiance(pmap, b, scene.materials, 50, r_max, poll=time_chunks)
        pre = time.perf_counter() - t0
        time_chunks()
        lines.append(f"| {n:,} | {build:.2f} | {latency:.3f} | {pre:.2f} | {max(chunk_times[1:]):.2f} |")
        del pmap, b
    ctx.close()
    # -- export
    lines += ["", "Export (`engine/export.py`) with a stand-in engine whose `test_break()` turns true at a "
              "random time inside the export:", "",
              "| phase | scene | export [s] | trials | latency median [s] | latency max [s] | what bounds it |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    try:
        lines += _cancel_export_rows(quick, trials, rng)
    except NotAvailable as ex:
        lines.append(f"| export | not available: {ex} | | | | | |")
    over = sorted(((v, k) for k, v in worst.items() if v > 1.0), reverse=True)
    lines += ["", f"{finished} of the render trials finished their pass before the next poll (counted: "
              "the render ended that long after the request). Phases whose measured latency exceeded 1 s: " +
              (", ".join(f"`{a}` {p} ({v:.2f} s)" for v, (a, p) in over) if over else "none") + "."]
    return lines


KERNEL_TIMING = r"""
import json, sys, time
t0 = time.perf_counter()
from kaustika.core.render import render
from kaustika.core.scene import Camera, Materials, Scene
from kaustika.core.settings import RenderSettings
messages = []
scene = Scene(materials=Materials.from_rows([dict(base_color=(0.5, 0.5, 0.5))]), camera=Camera(width=4, height=4))
_, stats = render(scene, RenderSettings().replace(algorithm="pt", passes=1, processes=1), on_status=messages.append)
print("RESULT " + json.dumps({"kernels": stats.phases["kernels"], "compiled": stats.counters["kernels_compiled"],
                              "status": messages, "process": time.perf_counter() - t0}))
"""


def section_kernels() -> list[str]:
    """The compiled kernels' cost at render start: a fresh process with an empty numba cache
    (NUMBA_CACHE_DIR pointed at a new folder: the first render after installing), then two
    fresh processes with that cache filled."""
    import json
    import subprocess
    import tempfile
    rows = []
    with tempfile.TemporaryDirectory(prefix="kaustika-numba-") as cache_dir:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
        for label in ("first render (empty cache: compiles)", "second render (from the cache)",
                      "third render (from the cache)"):
            out = subprocess.run([sys.executable, "-c", KERNEL_TIMING], capture_output=True, text=True, env=env,
                                 cwd=ROOT, timeout=900)
            line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
            if not line:
                raise NotAvailable(out.stderr[-300:])
            r = json.loads(line[-1][len("RESULT "):])
            rows.append(f"| {label} | {r['kernels']:.2f} | {'yes' if r['compiled'] else 'no'} | "
                        f"{'; '.join(r['status']) or '-'} | {r['process']:.2f} |")
    return ["Every kernel (BSDF, light sampling, surface interaction, spawning) is compiled by `core.render`'s "
            "warm-up before the first pass on an empty cache; from the cache the warm-up loads those every render "
            "calls (phase `kernels`) and the others load at their first call; each row is a fresh Python "
            "process rendering a 4x4 image, the process time including its imports.", "",
            "| render | kernels phase [s] | compiled | status line | process [s] |",
            "| --- | --- | --- | --- | --- |", *rows, "",
            "- **Kernel load from the cache at render start: "
            f"{rows[1].split('|')[2].strip()} s and {rows[2].split('|')[2].strip()} s** (goal: at most 1 s; "
            "the first compile is reported in the status line)"]


def section_media(budget: float, quick: bool) -> list[str]:
    """Issue 19's volumetric caustic: scenes/fog_caustic.blend at equal time beside Cycles,
    both scattering up to 12 times in volumes; pt, pm (volume photons) and sppm (medium visible
    points) with their default settings."""
    overrides = {"volume_bounces": 12}
    algorithms = ("pt", "pm", "sppm")
    lines = ["`scenes/fog_caustic.blend` (scenes/params.py FOG_CAUSTIC): the glass caustic scene in world "
             "fog (Volume Scatter, density 0.12, anisotropy 0.3), lit by a spot lamp of radius 5 cm whose cone "
             "the ball focuses: a volumetric caustic (L S S V E) below the ball, the surface caustic on the "
             "floor, the lamp's shaft. Cycles renders with volume bounces 12 (the recipe's 0 otherwise). "
             "`pt` and `pm` (volume photons: the camera path's first medium vertex takes direct light by light "
             "sampling, L S+ V from the caustic photons' volume map, the rest from the global volume map) and "
             "`sppm` (medium visible points: the camera path's first medium vertex takes direct light by light "
             "sampling and gathers the volume photons inside its own sphere, whose radius shrinks in 3D) carry "
             "light through media, as do ppm and pppm; the bidirectional algorithms render `pt` there.", ""]
    table, out = equal_time("fog_caustic", algorithms, budget, 1024 if quick else 4096, overrides=overrides)
    lines += table
    best = min(algorithms, key=lambda a: out[a])
    ratio = out[best]
    lines.append(f"- **Best Kaustika method / Cycles at equal time: {ratio:.3g}** (`{best}`; goal <= 0.3: "
                 f"**{'met' if ratio <= 0.3 else 'NOT met'}**)")
    return lines


def section_subsurface(budget: float, quick: bool) -> list[str]:
    """Issue 19's subsurface rows: Kaustika's random walks (core.subsurface) in pt, pm and sppm
    beside Cycles' Random Walk at equal time, on the conformance suite's wax scenes at RES
    (built by the suite: scenes/conformance.py)."""
    algorithms = ("pt", "pm", "sppm")
    lines = ["The conformance suite's `principled_subsurface` (a translucent wax Principled ball: Random Walk, "
             "Radius (1, 0.6, 0.3), Scale 1, roughness 0.4) and `subsurface_slab` (a 4 cm wax slab, Scale 0.5, "
             "lit from behind only, so its camera side shows what the walks carry through), rendered at "
             f"{RES[0]}x{RES[1]}. Issue 19's goal: within 3 % of Cycles' Random Walk in the mean and within "
             "2x Cycles' relMSE at equal time. pt and the photon mappers walk (pm and sppm shown: their "
             "camera paths end at the walk's exit, photons walk too); lt, bpt, bpm and vcm render subsurface "
             "as diffuse.", ""]
    import subprocess
    import references as R
    # The suite's scenes, built as its conftest builds them (skipped when up to date).
    subprocess.run([sys.executable, os.path.join(ROOT, "scenes", "conformance.py"), "--out",
                    os.path.join(R.scenes_dir(), "conformance")], check=True, stdout=subprocess.DEVNULL)
    for scene in ("principled_subsurface", "subsurface_slab"):
        lines += [f"### `{scene}`", ""]
        table, out = equal_time(f"conformance/{scene}", algorithms, budget, 1024 if quick else 4096)
        lines += table
        best = min(algorithms, key=lambda a: out[a])
        lines.append("- relMSE / Cycles at equal time: " + ", ".join(f"{a} {out[a]:.3g}" for a in algorithms))
        lines.append(f"- **best ({best}) / Cycles relMSE at equal time: {out[best]:.3g}** (goal <= 2: "
                     f"**{'met' if out[best] <= 2.0 else 'NOT met'}**)")
        lines.append("")
    return lines


def section_cores(budget: float, quick: bool) -> list[str]:
    """issue 16: every algorithm on two cores beside one.  Each algorithm renders the core
    Cornell box for the same wall-time budget with processes = 1 and then 2 (pt, pm and the
    bidirectional family: a worker process joins after the first pass; ppm and sppm: threads
    inside each pass; pppm: worker processes, its passes being independent); the speed-up is
    the ratio of passes finished (of photons emitted for the progressive ones)."""
    sys.path.insert(0, os.path.join(ROOT, "tests", "core"))
    from builders import cornell_scene
    from kaustika.core.render import render
    from kaustika.core.settings import RenderSettings
    size = 64 if quick else 128
    scene = cornell_scene(size=size)
    render(scene, RenderSettings().replace(algorithm="pt", passes=1, processes=1))    # warm-up
    rows, worst = [], None
    for algorithm in ("pt", "pm", "ppm", "sppm", "pppm", "lt", "bpt", "bpm", "vcm"):
        done = {}
        for processes in (1, 2):
            settings = RenderSettings().replace(algorithm=algorithm, passes=0, time_limit=budget, seed=1,
                                                processes=processes)
            t0 = time.perf_counter()
            _, stats = render(scene, settings)
            done[processes] = (stats.passes, time.perf_counter() - t0)
        (p1, w1), (p2, w2) = done[1], done[2]
        speedup = (p2 / w2) / max(p1 / w1, 1e-300)
        worst = speedup if worst is None else min(worst, speedup)
        rows.append(f"| `{algorithm}` | {p1} in {w1:.1f} s | {p2} in {w2:.1f} s | **{speedup:.2f}x** |")
    return [f"Core scene `cornell_scene(size={size})`, {budget:g} s of wall time per render, passes per second "
            "with the `processes` setting 2 over 1, measured one after the other in this run (with 1, Embree "
            "still traces each batch on 2 threads; with 2, a worker process joins after the first pass, or "
            "ppm / sppm split each pass over 2 threads).", "",
            "| algorithm | processes 1: passes | processes 2: passes | speed-up |", "| --- | --- | --- | --- |",
            *rows, "",
            f"- **Smallest speed-up: {worst:.2f}x** (goal: at least 1.7x for every algorithm)"]


INSTANCED_RUN = r"""
import json, os, sys, time
try:
    import resource
except ImportError:              # Windows: no getrusage
    resource = None
from kaustika.engine import batch
batch.ensure_registered()
renderer, blend, out, idle = sys.argv[1:5]
scene = batch.open_blend(blend)
# A user looks at the file before pressing F12: Kaustika loads its kernels meanwhile
# (engine.preload); idle 0 is F12 straight after opening.
time.sleep(float(idle))


def peak_rss():
    if resource is None:
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak if sys.platform == "darwin" else peak * 1024      # macOS: bytes, Linux: KiB


def reset_peak():
    # Linux: the peak resident set restarts from the current one (clear_refs 5), so the
    # peak after the render is the render's; elsewhere it stays the process's.
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


loaded = peak_rss()
reset = reset_peak()
walls = []
for _ in range(2):      # the first F12 of the process, then a second one in the same session
    t0 = time.perf_counter()
    if renderer == "cycles":
        batch.render_cycles(scene, out, samples=1, threads=os.cpu_count())
        stats = {}
    else:
        batch.apply_overrides(scene, algorithm="pt", passes=1, sets=[("processes", 1)])
        batch.render(scene, out)
        stats = batch.last_stats()
    walls.append(time.perf_counter() - t0)
    if len(walls) == 1:
        first_stats = stats
wall, second = walls
stats = first_stats


def vm_hwm():
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmHWM:"))
    except (OSError, StopIteration):
        return peak_rss()


print("RESULT " + json.dumps({"wall": wall, "second": second, "rss_loaded": loaded, "rss_peak": vm_hwm() if reset else peak_rss(),
                              "size": [scene.render.resolution_x, scene.render.resolution_y],
                              "phases": stats.get("phases", {}), "export": stats.get("export", {})}))
"""


IDLE_BEFORE_F12 = 2.0      # seconds between opening the file and F12 in section 13's second variant


def section_instances(runs: int = 2) -> list[str]:
    """issue 20 item 2: scenes/instances_10k.blend (10,209 geometry-nodes instances of a
    960-triangle UV sphere, a floor, a sun), F12 to the first finished pass: Kaustika pt, one
    pass, beside Cycles, one sample, at the file's resolution, each in a fresh process (the
    peak resident set is the render's), alternated."""
    import json
    import subprocess
    blend = _scene_path("instances_10k")
    _bpy_with_kaustika()
    # The kernels compiled / loaded once beforehand, so that the runs load them from the cache.
    from kaustika.core.render import render
    from kaustika.core.settings import RenderSettings
    sys.path.insert(0, os.path.join(ROOT, "tests", "core"))
    from builders import cornell_scene
    render(cornell_scene(size=8), RenderSettings().replace(algorithm="pt", passes=1, processes=1))
    results: dict = {(renderer, idle): [] for renderer in ("kaustika", "cycles") for idle in (0.0, IDLE_BEFORE_F12)}
    with tempfile.TemporaryDirectory() as tmp:
        for run in range(runs):
            for renderer, idle in results:
                proc = subprocess.run([sys.executable, "-c", INSTANCED_RUN, renderer, blend,
                                       os.path.join(tmp, f"{renderer}-{run}.exr"), str(idle)],
                                      capture_output=True, text=True, timeout=1800)
                line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
                if proc.returncode != 0 or not line:
                    raise NotAvailable(f"{renderer} run failed: {(proc.stderr or proc.stdout)[-500:]}")
                results[renderer, idle].append(json.loads(line[-1][len("RESULT "):]))
    kaustika, cycles = results["kaustika", 0.0], results["cycles", 0.0]
    idle_k = min(r["wall"] for r in results["kaustika", IDLE_BEFORE_F12])
    idle_c = min(r["wall"] for r in results["cycles", IDLE_BEFORE_F12])
    best_k = min(kaustika, key=lambda r: r["wall"])
    best_c = min(cycles, key=lambda r: r["wall"])
    ratio = best_k["wall"] / max(best_c["wall"], 1e-9)
    second_k, second_c = min(r["second"] for r in kaustika), min(r["second"] for r in cycles)
    width, height = best_k["size"]

    def mib(value):
        return "n/a" if value is None else f"{value / 2**20:,.0f}"

    def _runs(rows):
        return ", ".join(f"{r['wall']:.2f}" for r in rows)

    phases = best_k["phases"]
    export = best_k["export"]
    order = ("kernels", "export", "accel_build", "camera_passes")
    lines = [f"`scenes/instances_10k.blend`: 10,209 geometry-nodes instances of one 960-triangle UV sphere "
             f"({export.get('triangles', 0):,} triangles with the floor, {export.get('meshes', '?')} meshes read), "
             f"a sun, {width}x{height} px. Each render in a fresh process (`bpy.ops.render.render` through "
             "`engine/batch.py`, timed from the call to its return: for Kaustika `pt` with one pass this is "
             "F12 to the first finished pass; Cycles: 1 sample, CPU, every core), Kaustika's kernels "
             f"already in the disk cache; {runs} runs each, alternated, best reported; each process then "
             "renders the file a second time. Peak RSS = the "
             "peak resident set during the two renders (Linux: VmHWM reset just before them; elsewhere the process's "
             "getrusage peak); after loading = the process's peak before the render (bpy, the file, its "
             "evaluated geometry nodes).", "",
             "| renderer | F12 to first pass, best [s] | all runs [s] | second F12 in the same process, best [s] | "
             "peak RSS in the renders [MiB] | peak RSS after loading [MiB] |",
             "| --- | --- | --- | --- | --- | --- |",
             f"| Kaustika `pt`, 1 pass | {best_k['wall']:.2f} | {_runs(kaustika)} | {second_k:.2f} | "
             f"{mib(best_k['rss_peak'])} | {mib(best_k['rss_loaded'])} |",
             f"| Cycles, 1 sample | {best_c['wall']:.2f} | {_runs(cycles)} | {second_c:.2f} | "
             f"{mib(best_c['rss_peak'])} | {mib(best_c['rss_loaded'])} |", "",
             f"- **Kaustika / Cycles, F12 straight after opening: {ratio:.1f}x** (goal: within 2x: "
             f"**{'met' if ratio <= 2 else 'NOT met'}**)",
             f"- **F12 {IDLE_BEFORE_F12:g} s after opening** (a user looking at the file first; Kaustika loads its "
             f"kernels in the background meanwhile, engine.preload): Kaustika {idle_k:.2f} s, Cycles {idle_c:.2f} s: "
             f"**{idle_k / max(idle_c, 1e-9):.1f}x** (goal within 2x: **{'met' if idle_k <= 2 * idle_c else 'NOT met'}**)",
             f"- a second F12 in the same process (numba imported, kernels loaded, as in a Blender session "
             f"after its first render): {second_k / max(second_c, 1e-9):.1f}x",
             "- Kaustika's phases in its best run: " + ", ".join(
                 f"{name} {float(phases.get(name, 0.0)):.2f} s" for name in order if name in phases)]
    return lines


def section_viewport(quick: bool, size=(320, 240), runs: int = 2) -> list[str]:
    """issue 18 item 1: how soon the rendered viewport shows an edit on a big mesh.  Each
    edit goes through engine.viewport.ViewportSession as Blender's view_update / view_draw
    hand it over; the peer is, in the same run, what a restart cost with nothing kept
    (export the scene and build its render context, Embree included), which every restart
    paid before the session kept its meshes and Embree scene."""
    _bpy_with_kaustika()
    import bpy
    import mathutils
    from kaustika.core.integrators.common import RenderContext
    from kaustika.core.progress import RenderStats
    from kaustika.core.render import load_kernels
    from kaustika.engine import export as kexport
    from kaustika.engine.viewport import ViewportSession, ViewState
    load_kernels()
    big, depsgraph = _big_mesh_scene(8 if quick else 9)
    scene = bpy.context.scene
    scene.render.engine = "KAUSTIKA"
    scene.kaustika.algorithm, scene.kaustika.viewport_passes, scene.kaustika.viewport_time = "pt", 2, 0.0
    lamp = bpy.data.objects["Lamp"]
    lamp.data.energy = 500.0
    bpy.context.view_layer.update()
    width, height = size

    def view(dx):
        cam = scene.camera.evaluated_get(depsgraph)
        matrix = mathutils.Matrix.Translation((dx, 0.0, 0.0)) @ cam.matrix_world.inverted()
        return ViewState.from_matrices(matrix, cam.calc_matrix_camera(depsgraph, x=width, y=height), width, height)

    session = ViewportSession()
    session.update(depsgraph, view(0.0))
    session.renderer.wait(timeout=600)

    def on_update(_scene, graph):
        session.update(graph)

    def timed(edit):
        t0 = time.perf_counter()
        edit()
        while session.frame() is None or session.frame().generation != session.renderer.generation:
            time.sleep(0.002)
        first = time.perf_counter() - t0
        session.renderer.wait(timeout=600)
        return first, time.perf_counter() - t0

    def vertex_edit():
        co = big.data.vertices[0].co
        co.z += 0.01
        big.data.update()
        bpy.context.view_layer.update()

    moves = iter(range(1, 1000))
    edits = [("view moved", lambda: session.update_view(view(0.05 * next(moves)))),
             ("lamp edited (energy)", lambda: (setattr(lamp.data, "energy", lamp.data.energy * 1.5),
                                              bpy.context.view_layer.update())),
             ("object moved", lambda: (setattr(big, "location", (big.location.x + 0.01, 0.0, 0.0)),
                                       bpy.context.view_layer.update())),
             ("mesh edited (a vertex)", vertex_edit)]
    bpy.app.handlers.depsgraph_update_post.append(on_update)
    try:
        results = {name: [] for name, _ in edits}
        for _ in range(runs):
            for name, edit in edits:
                results[name].append(timed(edit))
    finally:
        bpy.app.handlers.depsgraph_update_post.remove(on_update)
        session.free()
    scratch = []
    for _ in range(runs):
        t0 = time.perf_counter()
        core_scene = kexport.export(bpy.context.evaluated_depsgraph_get())
        RenderContext(core_scene, RenderStats())
        scratch.append(time.perf_counter() - t0)
    nothing_kept = min(scratch)
    triangles = core_scene.geometry.count
    rows = []
    for name, _ in edits:
        first = min(f for f, _ in results[name])
        done = min(d for _, d in results[name])
        rows.append(f"| {name} | {first:.3f} | {done:.3f} | {first / nothing_kept:.3f} |")
    return [f"One smooth ico sphere of {triangles:,} triangles, a point lamp, the viewport {width}x{height} px "
            "through `engine.viewport.ViewportSession` (as Blender's view_update / view_draw feed it; depsgraph "
            f"updates through `depsgraph_update_post`), `pt`, 2 viewport passes after a 1/4-resolution pass, one "
            f"process. Each edit {runs} times, best reported. First frame = from the edit to the first image of "
            "the restarted render; done = to the viewport's last pass. Peer, same run: export + render context "
            f"(Embree build included) from scratch, what every restart paid with nothing kept: {nothing_kept:.2f} s "
            f"(best of {', '.join(f'{t:.2f}' for t in scratch)}).", "",
            "| edit | first frame [s] | done [s] | first frame / nothing kept |", "| --- | --- | --- | --- |",
            *rows, "",
            "- View moves and lamp, world or material edits keep the meshes and the Embree scene; in the viewport "
            "every mesh is an Embree instance, so moving an object builds the top-level scene alone; a mesh edit "
            "reads that mesh again and builds its BVH (engine.meshes.MeshCache, core.accel.AcceleratorCache, "
            "core.embree.InstancedScene)."]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Kaustika benchmarks -> BENCHMARKS.md")
    ap.add_argument("--budget", type=float, default=30.0, help="equal-time budget in seconds (default 30)")
    ap.add_argument("--out", default=os.path.join(ROOT, "BENCHMARKS.md"))
    ap.add_argument("--quick", action="store_true", help="smaller sizes and references, for a smoke run")
    ap.add_argument("--only", default="", help="comma-separated section numbers to run (e.g. 1,3)")
    args = ap.parse_args(argv)
    cache: dict = {}
    sections = [
        ("1. Machine", lambda: section_machine()),
        ("2. Export of a ~1M-triangle mesh", lambda: section_export(args.quick)),
        ("3. Embree alone vs. the path tracer", lambda: section_rays(args.quick)),
        (f"4. Equal-time relMSE of `pt` vs. Cycles, Cornell box ({args.budget:g} s)",
         lambda: section_equal_time_pt(args.budget, args.quick, cache)),
        (f"5. Photon mapping (`pm`): photon rate, kd-tree, memory, equal time ({args.budget:g} s)",
         lambda: section_photons(args.budget, args.quick, cache)),
        ("6. Progressive photon mapping: error vs. passes and seconds", lambda: section_progressive(args.quick)),
        (f"7. VCM: one 512² pass beside SmallVCM; equal time, all modes and Cycles ({args.budget:g} s)",
         lambda: section_vcm(args.budget, args.quick, cache)),
        ("8. Cancellation latency: stop request to return, per phase and algorithm",
         lambda: section_cancel_latency(args.quick)),
        (f"9. `auto` vs. the best fixed algorithm on diffuse scenes ({args.budget / 2:g} s)",
         lambda: section_auto(args.budget / 2, args.quick)),
        ("10. Compiled kernels: first compile and load from the cache", lambda: section_kernels()),
        ("12. Two cores beside one, every algorithm", lambda: section_cores(10.0 if args.quick else 20.0, args.quick)),
        ("13. 10,209 instances: F12 to the first pass and memory, beside Cycles",
         lambda: section_instances(1 if args.quick else 2)),
        ("14. Participating media: a volumetric caustic at equal time (30 s)",
         lambda: section_media(args.budget, args.quick)),
        (f"15. Subsurface scattering: wax at equal time beside Cycles' Random Walk ({args.budget:g} s)",
         lambda: section_subsurface(args.budget, args.quick)),
        ("16. Rendered viewport: from an edit to the next frame on a 1.3 M-triangle mesh",
         lambda: section_viewport(args.quick)),
    ]
    only = {s.strip() for s in args.only.split(",") if s.strip()}
    previous = _existing_sections(args.out)
    kept = previous if only else {}
    t_start, c_start, m_start = time.perf_counter(), _proc_cpu(), _machine_busy()
    doc = ["# Kaustika benchmarks", "",
           f"Written by `make bench` (`tools/bench.py{' --quick' if args.quick else ''} --budget "
           f"{args.budget:g}`) on {datetime.datetime.now().isoformat(timespec='seconds')}. "
           "Benchmarks are measurements, not tests: speed figures are ratios to a peer measured in the "
           "same run on the same machine (Blender's own mesh access, bare Embree, Cycles on the same "
           ".blend). relMSE = mean((x - r)^2 / (r^2 + 0.01)) over pixels and RGB. Each section states its "
           "wall time, its own CPU time and the CPU time other processes took meanwhile (this machine "
           "is shared; wall > own CPU / threads means contention).", ""]
    for title, fn in sections:
        if only and title.split(".")[0] not in only:
            number = title.split(".")[0]
            if number in kept:          # --only: the other sections stay as last measured
                doc += kept[number]
            continue
        print(f"bench: {title} ...", flush=True)
        doc += [f"## {title}", ""]
        with Meter() as meter:
            try:
                doc += fn()
            except NotAvailable as ex:
                doc.append(f"not available: {ex}")
            except Exception as ex:  # keep the other sections
                traceback.print_exc()
                doc.append(f"not available: {type(ex).__name__}: {ex}")
        doc += ["", f"*{meter.line()}*", ""]
        print("\n".join(doc[-6:]), flush=True)
        with open(args.out, "w") as f:   # partial results survive an interrupted run
            f.write("\n".join(doc))
    listed = {title.split(".")[0] for title, _ in sections}
    for number, lines in sorted(previous.items(), key=lambda kv: int(kv[0])):
        if number not in listed:        # a hand-run section (its own script): kept as it is
            doc += lines
    wall = time.perf_counter() - t_start
    cpu = _proc_cpu() - c_start
    others = max(0.0, _machine_busy() - m_start - cpu)
    doc += ["## Whole run", "",
            f"Wall {wall:.0f} s, this process {cpu:.0f} CPU-s, other processes {others:.0f} CPU-s "
            f"({others / wall:.2f} of {os.cpu_count()} cores on average); load average at the end "
            + " / ".join(f"{x:.2f}" for x in os.getloadavg()) + ".", ""]
    with open(args.out, "w") as f:
        f.write("\n".join(doc))
    print(f"bench: wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
