"""Memory budgets, checked before the memory is allocated: the film, the scene's geometry,
the acceleration structure and a photon pass.

A render larger than memory must be refused with the numbers (what it needs, what the
machine has), not end in a MemoryError after the export or an out-of-memory kill half-way
through tracing.  Where each check runs: the engine checks the film before the export
(engine.render_engine), the export checks geometry + acceleration structure + film once
it has counted the instances' triangles and before it flattens them (engine.export), and
core.render checks film + acceleration structure for core users before the film and the
Embree scene are made; a photon pass is checked when the photon mapper is set up.

**Film** (core.film.Film), bytes per pixel of the render region: sums 3 x 8 + splats
  3 x 8 + sample counts 8 = 56, held twice (the half B of the film's noise estimate) = 112
  kept; the float32 RGBA image handed to the caller after a pass, 16, alive while the
  noise estimate runs; and that estimate's transients (the halves' means, their
  difference and weights), 144.  Measured with tracemalloc on a 400 x 300 film, three
  passes of samples and splats: peak 185 B/px while adding a pass, 176 while making the
  image, 256 in the noise estimate, 272 with the image kept (tests/core/test_memory.py
  checks the figure bounds it).  272 B in all: a 60000 x 60000 film is 912 GiB (one of its
  float64 RGB buffers alone is the 80.5 GiB numpy names).  Each lighting pass the film
  keeps (core.light_passes) adds FILM_BYTES_PER_LIGHT_PASS: its camera-sample sums 3 x 8 and
  splat sums 3 x 8 (lt, bpt, vcm), the averages and their transients while
  ``light_pass_images`` makes the pass (3 x 8 each) and the float32 image handed out (12);
  measured the same way with every lighting pass (12) and with four, samples and splats
  added: 117 and 98 B/px more per pass.  Blender's own render result is not counted
  (Blender allocates it).
**Geometry** (core.scene.Geometry, float32 world-space triangles of the meshes placed
  once): vertices 36 + shading normals 36 + UVs 24 + material 4 + object index 4 + UV-mapped
  flag 1 = 105 B, allocated once at their final size (engine.meshes.place_instances writes
  them straight into them), plus each distinct mesh read once in local space
  (engine.meshes.mesh_arrays: float64 vertices 72 + normals 72, float32 UVs 24, material
  index 4 + global material 4 = 176 B per local triangle, and 8 B of transients: 184), plus,
  for a mesh placed more than once, its prototype (core.scene.Instances: float32 corners
  36 + normals 36 + UVs 24 + material 4 = 100 B per local triangle, however many instances
  it has; its instances' rows are never written out), plus INSTANCE_BYTES per instance (its
  matrix, the batch of matrices, their inverses and the instance's records: 927 B measured
  per instance of a one-triangle mesh, 20,000 instances, arrays included; 822 B with the
  Instances records).  Measured with tracemalloc on the export of 50 linked duplicates of
  one 20,000-triangle grid (tests/blender/test_memory.py, the place_instances kernel loaded
  before: numba's first load is not the scene's): peak 282.7 B per local triangle, the
  figure 284 (while every instance was written out as world-space rows: 109.29 B per
  world-space triangle, the figure then 109.29).
**Acceleration structure** (core.accel.Accelerator): nothing kept per triangle (its normal
  and area are computed where they are read, and the kernels read the geometry's float32
  corners, no float64 copy), plus Embree's copy of the mesh and its BVH, at the build's
  peak: ACCEL_BYTES_PER_TRIANGLE, measured (below).

The photon pass's estimate:

  bytes = emitted photons x expected stored per emitted photon x bytes per stored photon

* Stored per emitted: a photon is stored at every non-delta hit, at most
  ``photon_max_depth + 1`` times.  Russian roulette keeps a photon alive with probability
  about the albedo a of what it hits, so the expected number of stores is
  sum_{j=0}^{D} a^j with a = the largest reflectance of any material in the scene (glass
  and mirrors count as 1).  Caustic photons end at their first diffuse hit: at most 1.
* Bytes per stored photon (core/photons.py): the float32 working copy while tracing
  (position 12 + incoming 12 + flux 12 + normal 12 + material 4 = 52 B, held twice while
  the per-batch parts are concatenated), the compact record (direction and flux, 6 B) and
  the kd-tree's float64 positions (24 B) and index (8 B).

**Available memory** (:func:`available_memory`), per system; a render may use at most
``MEMORY_FRACTION`` of it, and where the system will not say, nothing is refused:
* Windows: ``GlobalMemoryStatusEx``'s ullAvailPhys (ctypes): physical memory free or
  on the standby list, i.e. allocatable without paging.
* macOS: the physical memory, ``sysctl hw.memsize`` (ctypes ``sysctlbyname``).  macOS
  reclaims inactive pages and compresses memory on demand and reports no "available"
  figure of its own, so physical memory is the ceiling a render cannot pass.
* Linux: ``MemAvailable`` of /proc/meminfo, the kernel's own estimate of what can be
  allocated without swapping (it counts the reclaimable page cache); the file is read only
  on Linux and only when present.
* Other POSIX systems (and Linux without /proc): ``os.sysconf`` free pages x page size
  (SC_AVPHYS_PAGES), which leaves the page cache out and so errs on the low side.
"""
from __future__ import annotations

import ctypes
import os
import sys

import numpy as np

from .settings import SettingsError

FLOAT_COPY_BYTES = 52
BYTES_PER_STORED_PHOTON = 2 * FLOAT_COPY_BYTES + 6 + 24 + 8    # 142 B at the peak
MEMORY_FRACTION = 0.8

FILM_BYTES_PER_PIXEL = 2 * (3 * 8 + 3 * 8 + 8) + 16 + 144                     # 272
FILM_BYTES_PER_LIGHT_PASS = 120
GEOMETRY_BYTES_PER_TRIANGLE = 36 + 36 + 24 + 4 + 4 + 1                          # 105
# Per mesh read: its held arrays 176 B, and 8 B of the export's transients besides (the
# export of 50 instances of one 20,000-triangle grid, tests/blender/test_memory.py, peaks at
# 282.7 B per local triangle in tracemalloc, against 176 + 100 for what it holds).
LOCAL_MESH_BYTES_PER_TRIANGLE = 72 + 72 + 24 + 4 + 4 + 8                        # 184
PROTOTYPE_BYTES_PER_TRIANGLE = 36 + 36 + 24 + 4                                  # 100, per instanced mesh
INSTANCE_BYTES = 1024
# The acceleration structure at its peak, measured: the rise of the peak resident set
# (VmHWM, reset just before, the kernels loaded) of a fresh process building
# core.accel.Accelerator (embreex 4.4.0.post1's TriangleMesh copy, 60 B, and the BVH
# built at the first query) over a scattered soup of small triangles: 176.9-177.6 B/triangle
# at 400k (209.1-209.4 while it held face normals and areas, 32 B; 206.9 at 2M then; 284.6
# and 278.7 while it held a float64 copy of the corners).  embreex alone over the same 2M
# float32 triangles: 160-164 B at the peak, 128-141 B kept after the build.  tests/core/test_memory.py repeats the 400k
# soup and checks the figure bounds it.
ACCEL_BYTES_PER_TRIANGLE = 240
# Embree instances (core.embree), measured the same way: one 80-triangle mesh placed 20,000
# / 100,000 times raised the peak by 630 / 590 B per instance (15.1 MB at 20,000 with the
# rows' 1 B mask below, tests/core/test_memory.py, against the figure's 22.1 MB); a
# 200,000-triangle mesh placed 10 times by 142 B per local triangle (under the flat figure,
# which counts each mesh once); the build marks the rows instances cover, 1 B a row.
EMBREE_INSTANCE_BYTES = 1024


# A worker process (core.processes) before its scene: the interpreter, numpy, scipy, numba
# with the kernels loaded from the disk cache, Embree: 167 MiB resident measured after one
# pt pass over a 24-triangle scene (Linux, CPython 3.11), rounded up.
WORKER_BASE_BYTES = 192 * 2**20
# A worker's one-pass film (sums, splats, counts: 56 B/px; with lighting passes 48 B/px
# more per pass: their sample and splat sums), its pickled copy on the way out and the copy
# this process unpickles.
WORKER_FILM_BYTES_PER_PIXEL = 3 * 56
WORKER_FILM_BYTES_PER_LIGHT_PASS = 3 * 48


class MemoryBudgetError(SettingsError):
    """A render refused before allocating: it needs more memory than the machine has."""


def available_memory(meminfo: str = "/proc/meminfo") -> int | None:
    """Bytes this process can allocate without paging, or None if the system will not say
    (see the module docstring for the source on each system)."""
    try:
        if sys.platform == "win32":
            return _windows_available()
        if sys.platform == "darwin":
            return _macos_physical()
        if sys.platform.startswith("linux"):
            linux = _linux_mem_available(meminfo)
            if linux is not None:
                return linux
        return _sysconf_available()
    except (OSError, ValueError, AttributeError):
        return None


class MEMORYSTATUSEX(ctypes.Structure):
    """Win32 MEMORYSTATUSEX (sysinfoapi.h); 64 bytes, dwLength set by the caller."""
    _fields_ = [("dwLength", ctypes.c_uint32), ("dwMemoryLoad", ctypes.c_uint32),
                ("ullTotalPhys", ctypes.c_uint64), ("ullAvailPhys", ctypes.c_uint64),
                ("ullTotalPageFile", ctypes.c_uint64), ("ullAvailPageFile", ctypes.c_uint64),
                ("ullTotalVirtual", ctypes.c_uint64), ("ullAvailVirtual", ctypes.c_uint64),
                ("ullAvailExtendedVirtual", ctypes.c_uint64)]


def _windows_available() -> int | None:
    status = MEMORYSTATUSEX()
    status.dwLength = ctypes.sizeof(MEMORYSTATUSEX)
    if not ctypes.windll.kernel32.GlobalMemoryStatusEx(ctypes.byref(status)):
        return None
    return int(status.ullAvailPhys)


def _macos_physical() -> int | None:
    libc = ctypes.CDLL(None)
    size = ctypes.c_uint64(0)
    length = ctypes.c_size_t(ctypes.sizeof(size))
    if libc.sysctlbyname(b"hw.memsize", ctypes.byref(size), ctypes.byref(length), None, ctypes.c_size_t(0)) != 0:
        return None
    return int(size.value) or None


def _linux_mem_available(meminfo: str) -> int | None:
    try:
        with open(meminfo) as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _sysconf_available() -> int | None:
    names = getattr(os, "sysconf_names", {})
    if "SC_AVPHYS_PAGES" not in names or "SC_PAGE_SIZE" not in names:
        return None
    pages, size = os.sysconf("SC_AVPHYS_PAGES"), os.sysconf("SC_PAGE_SIZE")
    return int(pages) * int(size) if pages > 0 and size > 0 else None


def film_bytes(width: int, height: int, light_passes: int = 0) -> int:
    """The film of a width x height region keeping ``light_passes`` lighting passes."""
    return int(width) * int(height) * (FILM_BYTES_PER_PIXEL + int(light_passes) * FILM_BYTES_PER_LIGHT_PASS)


def geometry_bytes(triangles: int, local_triangles: int = 0, instances: int = 0,
                   prototype_triangles: int = 0) -> int:
    """The export's geometry: ``triangles`` world-space triangles (the meshes placed once),
    the ``local_triangles`` of the distinct meshes (each read once), the
    ``prototype_triangles`` of those placed more than once (kept once, core.scene.Instances)
    and the ``instances``' records."""
    return (int(triangles) * GEOMETRY_BYTES_PER_TRIANGLE + int(local_triangles) * LOCAL_MESH_BYTES_PER_TRIANGLE
            + int(prototype_triangles) * PROTOTYPE_BYTES_PER_TRIANGLE + int(instances) * INSTANCE_BYTES)


def accel_bytes(triangles: int, local_triangles: int = 0, instances: int = 0, instanced_rows: int = 0) -> int:
    """The acceleration structure over ``triangles`` flat ones and, traced as Embree
    instances (core.embree), ``instances`` of meshes of ``local_triangles`` in all that cover
    ``instanced_rows`` rows of the geometry."""
    return ((int(triangles) + int(local_triangles)) * ACCEL_BYTES_PER_TRIANGLE + int(instances) * EMBREE_INSTANCE_BYTES
            + int(instanced_rows))


def instancing_available() -> bool:
    """Whether instanced meshes will be traced as Embree instances (core.embree's library)."""
    # Imported here: engine.export imports this module at registration, and core.embree's
    # kernels would bring numba along.
    from .embree import library
    return library() is not None


def geometry_accel_bytes(geometry) -> int:
    """accel_bytes of a Geometry as core.accel.Accelerator will build it: its instances as
    Embree instances where the library is there, otherwise every row flat, the instances'
    written out as float32 corners (36 B a row) for embreex."""
    inst = geometry.instances
    if inst is None:
        return accel_bytes(geometry.count)
    placed = inst.placed_triangles
    if not instancing_available():
        return accel_bytes(geometry.count) + 36 * placed
    return accel_bytes(geometry.flat_count, inst.local_triangles, inst.count, placed)


def _gib(b: float) -> str:
    """Binary units, as numpy's MemoryError names them (GiB, or MiB / KiB when small)."""
    for unit, size in (("GiB", 2**30), ("MiB", 2**20)):
        if b >= size:
            return f"{b / size:.1f} {unit}"
    return f"{b / 2**10:.1f} KiB"


def check_memory(needs: list[tuple[int, str]], available: int | None = None) -> int:
    """Refuse (MemoryBudgetError) when the sum of ``needs``, [(bytes, "what it is for"), ...],
    exceeds MEMORY_FRACTION of the available memory; returns the sum."""
    total = int(sum(b for b, _ in needs))
    avail = available_memory() if available is None else available
    if avail is not None and total > MEMORY_FRACTION * avail:
        parts = " + ".join(f"{_gib(b)} for {what}" for b, what in needs if b > 0)
        in_all = f" = {_gib(total)}" if sum(1 for b, _ in needs if b > 0) > 1 else ""
        raise MemoryBudgetError(
            f"not enough memory: the render needs {parts}{in_all}, this machine has {_gib(avail)} available "
            f"(a render may use {MEMORY_FRACTION:.0%}: {_gib(MEMORY_FRACTION * avail)}); "
            "lower the resolution or the geometry")
    return total


def film_need(width: int, height: int, light_passes: int = 0) -> tuple[int, str]:
    passes = f", {int(light_passes)} lighting passes" if light_passes else ""
    return film_bytes(width, height, light_passes), f"the film ({int(width)} x {int(height)} px{passes})"


def check_film_memory(width: int, height: int, available: int | None = None, light_passes: int = 0) -> int:
    """Before the export: a film (with ``light_passes`` lighting passes) that alone cannot fit."""
    return check_memory([film_need(width, height, light_passes)], available)


def check_export_memory(triangles: int, local_triangles: int, instances: int, width: int, height: int,
                        available: int | None = None, shared: tuple[int, int, int] | None = None) -> int:
    """Before the export places the instances: their ``triangles`` (``instances`` of meshes
    of ``local_triangles`` in all, each read once), the acceleration structure over them and
    the film.  ``shared``: (rows, local triangles, instances) of the meshes placed more than
    once, which the geometry keeps once (core.scene.Instances) and the acceleration
    structure instances where it can (geometry_accel_bytes)."""
    rows, local, count = shared if shared is not None else (0, 0, 0)
    if instancing_available():
        accel = accel_bytes(int(triangles) - rows, local, count, rows)
    else:
        accel = accel_bytes(triangles) + 36 * int(rows)
    return check_memory([
        (geometry_bytes(int(triangles) - rows, local_triangles, instances, local),
         f"the geometry ({int(triangles):,} triangles)"),
        (accel, "the acceleration structure"),
        film_need(width, height)], available)


def worker_bytes(scene, light_passes: int = 0) -> int:
    """Memory one worker process takes beside its passes' own (core.processes): its
    interpreter and libraries, its copy of the geometry, its own acceleration structure and
    its one-pass films, with ``light_passes`` lighting passes (none of which this process's
    budget counted: it holds its own)."""
    x0, y0, x1, y1 = scene.camera.render_region
    geo = scene.geometry
    inst = geo.instances
    held = (geometry_bytes(geo.flat_count) if inst is None else
            geometry_bytes(geo.flat_count, 0, inst.count, inst.local_triangles))
    return (WORKER_BASE_BYTES + held + geometry_accel_bytes(geo)
            + (x1 - x0) * (y1 - y0) * (WORKER_FILM_BYTES_PER_PIXEL
                                       + int(light_passes) * WORKER_FILM_BYTES_PER_LIGHT_PASS))


def check_render_memory(scene, available: int | None = None, light_passes: int = 0) -> int:
    """Before core.render makes its film (keeping ``light_passes`` lighting passes) and
    Embree scene (the geometry exists already)."""
    x0, y0, x1, y1 = scene.camera.render_region
    triangles = scene.geometry.count
    return check_memory([(geometry_accel_bytes(scene.geometry), f"the acceleration structure ({triangles:,} triangles)"),
                         film_need(x1 - x0, y1 - y0, light_passes)], available)


def max_reflectance(materials) -> float:
    """Largest fraction of a photon's power any material returns (1 for glass / mirrors)."""
    if materials is None or materials.count == 0:
        return 0.0
    # Imported here: the add-on imports this module when Blender registers it (engine.export),
    # and core.bsdf brings the compiled kernels (numba, which imports scipy) into Blender's
    # start-up.
    from .bsdf import material_fresnel_average
    base = np.max(np.asarray(materials.base_color, np.float64), axis=1)
    metal = np.asarray(materials.metallic, np.float64)
    trans = np.asarray(materials.transmission, np.float64)
    # Opaque dielectric: the specular layer's average albedo E plus the base under it.
    e_avg = np.clip(np.asarray(materials.specular, np.float64) * material_fresnel_average(materials), 0.0, 1.0)
    dielectric = e_avg + base * (1.0 - e_avg)
    # Weights as in core/bsdf.py; smooth glass reflects or transmits everything.
    a = (1.0 - metal) * (1.0 - trans) * dielectric + metal * base + (1.0 - metal) * trans * 1.0
    return float(np.clip(np.max(a), 0.0, 1.0))


def stored_per_emitted(albedo: float, max_depth: int) -> float:
    """Expected stores per emitted photon: sum_{j=0}^{D} a^j."""
    d = int(max_depth)
    if albedo >= 1.0:
        return float(d + 1)
    return float((1.0 - albedo ** (d + 1)) / (1.0 - albedo))


def max_medium_albedo(media) -> float:
    """Largest share of a photon's power a scattering event in any medium keeps (sigma_s /
    sigma_t per channel; 0 without media): pm stores a volume photon at every one
    (core.photons), so in a white fog each photon stores about one per bounce."""
    if media is None or getattr(media, "count", 0) == 0:
        return 0.0
    sigma_s = np.asarray(media.sigma_s, np.float64).reshape(-1, 3)
    sigma_t = sigma_s + np.asarray(media.sigma_a, np.float64).reshape(-1, 3)
    albedo = np.divide(sigma_s, sigma_t, out=np.zeros_like(sigma_s), where=sigma_t > 0.0)
    return float(np.clip(albedo.max(), 0.0, 1.0)) if albedo.size else 0.0


def photon_pass_bytes(settings, materials, media=None) -> tuple[int, float]:
    """(estimated peak bytes of one photon pass, stored photons per emitted photon): every
    bounce, off a surface or in a medium (``media``), stores at most one photon, surface or
    volume, of about the same size."""
    albedo = max(max_reflectance(materials), max_medium_albedo(media))
    per = stored_per_emitted(albedo, int(settings.photon_max_depth))
    n_global = int(settings.global_photons)
    n_caustic = int(getattr(settings, "caustic_photons", 0) or 0)
    stored = n_global * per + n_caustic
    return int(stored * BYTES_PER_STORED_PHOTON), per


def _gb(b: float) -> str:
    return f"{b / 1e9:.2f} GB"


def check_photon_budget(settings, scene, available: int | None = None) -> int:
    """Raise SettingsError if one photon pass cannot fit in memory; returns the estimate."""
    materials = getattr(scene, "materials", scene)
    need, per = photon_pass_bytes(settings, materials, getattr(scene, "media", None))
    avail = available_memory() if available is None else available
    if avail is not None and need > MEMORY_FRACTION * avail:
        n_global = int(settings.global_photons)
        n_caustic = int(getattr(settings, "caustic_photons", 0) or 0)
        raise SettingsError(
            f"photon budget too large: {n_global:,} global + {n_caustic:,} caustic photons, "
            f"~{per:.1f} stored per emitted photon x {BYTES_PER_STORED_PHOTON} B = {_gb(need)} per pass, "
            f"but only {_gb(avail)} of memory is available (limit {MEMORY_FRACTION:.0%}: "
            f"{_gb(MEMORY_FRACTION * avail)}); lower global_photons, caustic_photons or photon_max_depth")
    return need
