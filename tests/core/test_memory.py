"""Memory checked before work (core.budget): a render that cannot fit is refused before
its film or acceleration structure is allocated, with what it needs and what the machine
has; the per-pixel and per-triangle figures behind the refusal are upper bounds of what
the film and the accelerator really take (measured here, tracemalloc for numpy and the
process's peak resident memory for Embree)."""
from __future__ import annotations

import ctypes
import dataclasses
import json
import os
import subprocess
import sys
import textwrap
import tracemalloc

import numpy as np
import pytest

from kaustika.core import budget
from kaustika.core.render import render
from kaustika.core.settings import RenderSettings, SettingsError

from builders import cornell_scene

GiB = 2**30
# The brief's machine: "this machine has 7.6 GiB available".
SMALL_MACHINE = int(7.6 * GiB)


def _huge_film_scene(width=60000, height=60000):
    scene = cornell_scene(size=8)
    return dataclasses.replace(scene, camera=dataclasses.replace(scene.camera, width=width, height=height))


def test_a_film_larger_than_memory_is_refused_before_it_is_allocated(monkeypatch):
    monkeypatch.setattr(budget, "available_memory", lambda: SMALL_MACHINE)
    scene = _huge_film_scene()
    tracemalloc.start()
    try:
        with pytest.raises(budget.MemoryBudgetError) as refused:
            render(scene, RenderSettings.from_mapping({"algorithm": "pt", "passes": 1}))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    message = str(refused.value)
    # Needs 60000^2 x 272 B = 912.0 GiB for the film; names the size and what the machine has.
    assert "912.0 GiB for the film (60000 x 60000 px)" in message, message
    assert "this machine has 7.6 GiB available" in message, message
    assert isinstance(refused.value, SettingsError)      # the engine reports it as a refusal
    # Nothing was allocated: one film buffer alone would be 80.5 GiB.
    assert peak < 64 * 2**20, peak


def test_a_render_that_fits_is_not_refused(monkeypatch):
    scene = cornell_scene(size=8)
    need = budget.check_render_memory(scene, available=10**12)
    monkeypatch.setattr(budget, "available_memory", lambda: int(need / budget.MEMORY_FRACTION) + 1)
    image, stats = render(scene, RenderSettings.from_mapping({"algorithm": "pt", "passes": 1, "seed": 1}))
    assert image.shape == (8, 8, 4) and np.all(np.isfinite(image)) and image[..., :3].mean() > 0
    # One byte less than the fraction allows is refused.
    monkeypatch.setattr(budget, "available_memory", lambda: int(need / budget.MEMORY_FRACTION) - 1)
    with pytest.raises(budget.MemoryBudgetError):
        render(scene, RenderSettings.from_mapping({"algorithm": "pt", "passes": 1, "seed": 1}))


def test_the_acceleration_structure_is_counted_and_named(monkeypatch):
    scene = cornell_scene(size=8)
    triangles = scene.geometry.count
    film = budget.film_bytes(8, 8)
    accel = budget.accel_bytes(triangles)
    # Room for the film but not for the Embree scene over the triangles.
    available = int((film + accel // 2) / budget.MEMORY_FRACTION)
    with pytest.raises(budget.MemoryBudgetError, match=rf"for the acceleration structure \({triangles:,} triangles\)"):
        budget.check_render_memory(scene, available=available)
    assert budget.check_render_memory(scene, available=int((film + accel) / budget.MEMORY_FRACTION) + 1) == film + accel


def test_export_check_names_geometry_acceleration_structure_and_film():
    with pytest.raises(budget.MemoryBudgetError) as refused:
        budget.check_export_memory(50_000_000, 1000, 50_000, 1920, 1080, available=8 * GiB)
    message = str(refused.value)
    # 50M world-space triangles x 105 B + 1000 local ones x 176 B + 50,000 instances x 1 KiB = 4.9 GiB; 50M x 240 B = 11.2 GiB.
    assert "4.9 GiB for the geometry (50,000,000 triangles)" in message, message
    assert "11.2 GiB for the acceleration structure" in message
    assert "for the film (1920 x 1080 px)" in message and "this machine has 8.0 GiB available" in message
    assert budget.check_export_memory(1000, 1000, 1, 64, 64, available=8 * GiB) > 0


def test_unknown_available_memory_refuses_nothing(monkeypatch):
    monkeypatch.setattr(budget, "available_memory", lambda: None)
    assert budget.check_film_memory(60000, 60000) == budget.film_bytes(60000, 60000)


def test_film_figure_bounds_what_the_film_allocates():
    """Peak numpy memory of a film through passes of samples and splats, its image and its
    noise estimate (tracemalloc sees numpy's allocations), per pixel, is within the figure."""
    from kaustika.core.film import Film
    width, height = 400, 300
    n = width * height
    pixel = np.arange(n)
    radiance = np.random.default_rng(0).random((n, 3))
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        film = Film(width, height)
        for _ in range(3):
            film.begin_pass()
            film.add_samples(pixel, radiance)
            film.add_splats(pixel, radiance)
            film.splat_passes += 1
            film.end_pass()
        image = film.image()
        estimate = film.relmse_estimate()
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    assert image.shape == (height, width, 4) and estimate is not None
    # The film's Python objects and small arrays add a fixed few kilobytes.
    assert peak <= budget.film_bytes(width, height) + 64 * 1024, (peak / n, budget.FILM_BYTES_PER_PIXEL)
    assert peak >= 0.5 * budget.film_bytes(width, height)     # and not a wild overestimate



def test_film_figure_counts_the_lighting_passes():
    """With every lighting pass kept, samples and splats added and the passes' images made,
    the film's peak (tracemalloc) is within film_bytes(..., light_passes) and above the
    figure without them; a render asking for them is refused on that figure."""
    from kaustika.core.film import Film
    from kaustika.core.light_passes import NAMES
    width, height = 200, 150
    n = width * height
    pixel = np.arange(n)
    rng = np.random.default_rng(0)
    radiance, passes = rng.random((n, 3)), rng.random((n, len(NAMES), 3))
    Film(4, 4, NAMES).light_pass_images()          # kernels and modules loaded before measuring
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        film = Film(width, height, NAMES)
        for _ in range(3):
            film.begin_pass()
            film.add_samples(pixel, radiance, passes)
            film.add_splats(pixel, radiance, passes, np.ones(n))
            film.splat_passes += 1
            film.end_pass()
        images = film.light_pass_images()
        film.image()
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    assert len(images) == len(NAMES)
    assert budget.film_bytes(width, height) < peak <= budget.film_bytes(width, height, len(NAMES)) + 64 * 1024, \
        (peak / n, budget.FILM_BYTES_PER_PIXEL, budget.FILM_BYTES_PER_LIGHT_PASS)
    assert peak >= 0.5 * budget.film_bytes(width, height, len(NAMES))
    with pytest.raises(ValueError):                # a passes array of another width is refused
        film.add_samples(pixel, radiance, passes[:, :3])
    scene = cornell_scene(size=64)
    need = budget.check_render_memory(scene, available=10**12, light_passes=len(NAMES))
    assert need - budget.check_render_memory(scene, available=10**12) == 64 * 64 * len(NAMES) * \
        budget.FILM_BYTES_PER_LIGHT_PASS
    with pytest.raises(budget.MemoryBudgetError, match=f"{len(NAMES)} lighting passes"):
        budget.check_render_memory(scene, available=int(need * 0.9 / budget.MEMORY_FRACTION), light_passes=len(NAMES))

ACCEL_PEAK = textwrap.dedent(r"""
    import json, sys
    import numpy as np
    from kaustika.core.accel import Accelerator
    from kaustika.core.scene import Geometry
    n = int(sys.argv[1])
    rng = np.random.default_rng(1)
    vertices = np.empty((n, 3, 3), np.float32)      # a soup of small triangles in a box
    for lo in range(0, n, 50000):
        m = min(50000, n - lo)
        vertices[lo:lo + m] = rng.random((m, 1, 3)) * 10 + 0.01 * rng.standard_normal((m, 3, 3))
    geometry = Geometry(vertices=vertices, normals=vertices, uvs=np.zeros((n, 3, 2), np.float32),
                        material=np.zeros(n, np.int32))
    def peak():           # VmHWM, the peak resident set, in kB
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmHWM:"))
    from kaustika.core import accel as accel_module
    accel_module.warm_up()    # the kernels' first load (numba, LLVM) is not the scene's memory
    # Reset the peak to the current resident set: a child inherits its parent's peak
    # (getrusage's ru_maxrss survives fork and exec), and the set-up above had its own.
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    before = peak()
    accel = Accelerator(geometry, 10.0, threads=1)
    accel.intersect(np.array([[5.0, 5.0, 20.0]]), np.array([[0.0, 0.0, -1.0]]))   # commits: builds the BVH
    print(json.dumps({"peak_rise": peak() - before, "triangles": n}))
""")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="measured with Linux's peak resident set (VmHWM)")
def test_acceleration_structure_figure_bounds_embree_and_the_accelerator():
    """A fresh process: building the Accelerator (Embree's mesh and BVH) over 400k triangles
    raises the peak resident memory by no more than the per-triangle figure (measured: 177.6 B
    of the 240; 209.1 while it kept face normals and areas)."""
    n = 400_000
    proc = subprocess.run([sys.executable, "-c", ACCEL_PEAK, str(n)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rise = json.loads(proc.stdout.strip().splitlines()[-1])["peak_rise"]
    assert rise <= budget.accel_bytes(n), (rise / n, budget.ACCEL_BYTES_PER_TRIANGLE)
    assert rise >= 0.4 * budget.accel_bytes(n), (rise / n, budget.ACCEL_BYTES_PER_TRIANGLE)


def test_available_memory_on_this_machine_and_its_portable_fallback():
    avail = budget.available_memory()
    assert avail is None or avail > 0
    if sys.platform.startswith("linux"):
        assert avail is not None and avail > 16 * 2**20
        # Without /proc/meminfo (other POSIX systems): sysconf's free pages, never more than
        # MemAvailable (the page cache is left out).
        fallback = budget.available_memory(meminfo=os.path.join(os.sep, "nonexistent", "meminfo"))
        assert fallback is not None and 0 < fallback <= avail * 1.05


def test_windows_memory_status_matches_its_c_layout():
    # MEMORYSTATUSEX is 64 bytes (sysinfoapi.h: two DWORDs, seven DWORDLONGs); a wrong
    # layout would read ullAvailPhys from the wrong offset.
    assert ctypes.sizeof(budget.MEMORYSTATUSEX) == 64
    assert budget.MEMORYSTATUSEX.ullAvailPhys.offset == 16


def test_workers_are_limited_by_their_own_copy_of_the_scene(monkeypatch):
    """Each worker process holds its interpreter, its copy of the geometry, its Embree scene
    and its films: where memory holds one such copy beside this process, one worker starts
    (pt, whose passes need no memory of their own to speak of)."""
    import kaustika.core.render as core_render
    from kaustika.core import processes
    monkeypatch.setattr(core_render, "MIN_REMAINING_SECONDS", 0.0)
    scene = cornell_scene(size=12)
    own = budget.worker_bytes(scene)
    assert own > budget.WORKER_BASE_BYTES
    monkeypatch.setattr(budget, "available_memory", lambda: int(1.5 * own / budget.MEMORY_FRACTION))
    _, stats = render(scene, RenderSettings.from_mapping({"algorithm": "pt", "passes": 6, "seed": 4, "processes": 3}))
    assert stats.passes == 6 and stats.counters.get("processes") == 2, (stats.counters, stats.warnings)
    assert any(w.startswith("2 of 3 processes") and "its copy of the scene" in w for w in stats.warnings), stats.warnings
    # The photon pass and the copy add up; without a copy, the old rule (one pass for this process).
    assert processes.affordable_workers(3, 10, 100, process_bytes=25) == 2      # (80 - 10) // 35
    assert processes.affordable_workers(3, 10, 100) == 3 and processes.affordable_workers(9, 10, 100) == 7


INSTANCED_PEAK = textwrap.dedent(r"""
    import json, sys
    import numpy as np
    from kaustika.core import budget
    from kaustika.core.accel import Accelerator
    from kaustika.core.scene import Geometry, Instances
    n, t = int(sys.argv[1]), int(sys.argv[2])
    rng = np.random.default_rng(2)
    local = (rng.random((t, 3, 3)) * 0.1).astype(np.float32)
    to_world = np.tile(np.eye(4), (n, 1, 1))
    to_world[:, :3, 3] = rng.random((n, 3)) * 100
    geometry = Geometry(instances=Instances.of_meshes(
        [dict(vertices=local, normals=local, uvs=np.zeros((t, 3, 2), np.float32), material=np.zeros(t, np.int32))],
        [[(m, 0) for m in to_world]], first_row=0))
    def peak():
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmHWM:"))
    from kaustika.core import accel as accel_module
    accel_module.warm_up()
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    before = peak()
    accel = Accelerator(geometry, 100.0, threads=1)
    assert accel.instanced
    accel.intersect(np.array([[50.0, 50.0, 200.0]]), np.array([[0.0, 0.0, -1.0]]))
    print(json.dumps({"peak_rise": peak() - before, "figure": budget.geometry_accel_bytes(geometry),
                      "flat": budget.accel_bytes(geometry.count)}))
""")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="measured with Linux's peak resident set (VmHWM)")
def test_instanced_acceleration_structure_figure_bounds_embree_instances():
    """A fresh process: 20,000 Embree instances of one 80-triangle mesh raise the peak
    resident memory by no more than core.budget's instanced figure (measured: 15.1 MB of
    22.1), a small part of the flat figure for their 1.6 M rows (384 MB)."""
    from kaustika.core import embree
    if embree.library() is None:
        pytest.skip(f"no Embree 4 library: {embree.unavailable()}")
    proc = subprocess.run([sys.executable, "-c", INSTANCED_PEAK, "20000", "80"], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["peak_rise"] <= out["figure"], out
    assert out["peak_rise"] >= 0.4 * out["figure"], out
    assert out["figure"] < 0.1 * out["flat"], out


def test_instanced_geometry_is_budgeted_as_instances_only_where_they_are_traced_so(monkeypatch):
    """check_render_memory and the worker's copy count the instanced acceleration structure
    where core.embree's library is there, the flat one otherwise (core.accel falls back)."""
    from kaustika.core.scene import Instances
    scene = cornell_scene(size=8)
    g = scene.geometry
    # The first 12 rows become a mesh placed twice (24 rows); the others stay flat.
    prototype = dict(vertices=g.vertices[:12], normals=g.normals[:12], uvs=g.uvs[:12], material=g.material[:12])
    g = dataclasses.replace(g, vertices=g.vertices[12:], normals=g.normals[12:], uvs=g.uvs[12:],
                            material=g.material[12:], object_index=g.object_index[12:], uv_mapped=g.uv_mapped[12:],
                            instances=Instances.of_meshes([prototype], [[(np.eye(4), 0), (np.eye(4), 0)]],
                                                          first_row=g.count - 12))
    scene = dataclasses.replace(scene, geometry=g)
    assert g.count == g.flat_count + 24
    monkeypatch.setattr(budget, "instancing_available", lambda: True)
    instanced = budget.geometry_accel_bytes(g)
    assert instanced == budget.accel_bytes(g.count - 24, 12, 2, 24)
    assert budget.check_render_memory(scene, available=10**12) == instanced + budget.film_bytes(8, 8)
    monkeypatch.setattr(budget, "instancing_available", lambda: False)
    # Without the library core.accel writes the instances' rows out for embreex (36 B a row).
    assert budget.geometry_accel_bytes(g) == budget.accel_bytes(g.count) + 36 * 24
    assert budget.check_render_memory(scene, available=10**12) == budget.geometry_accel_bytes(g) + budget.film_bytes(8, 8)
    # The export's check: the shared meshes' rows as instances, or written out flat; their
    # geometry is the prototypes either way.
    flat = budget.check_export_memory(1_000_000, 1000, 1000, 64, 64, available=10**12, shared=(1_000_000, 1000, 1000))
    monkeypatch.setattr(budget, "instancing_available", lambda: True)
    shared = budget.check_export_memory(1_000_000, 1000, 1000, 64, 64, available=10**12, shared=(1_000_000, 1000, 1000))
    assert flat - shared == (budget.accel_bytes(1_000_000) + 36 * 1_000_000
                             - budget.accel_bytes(0, 1000, 1000, 1_000_000))
    assert shared - budget.accel_bytes(0, 1000, 1000, 1_000_000) - budget.film_bytes(64, 64) == \
        budget.geometry_bytes(0, 1000, 1000, 1000)
