"""Memory budget of a photon pass, checked before any photon is traced.

A photon budget larger than memory must be refused with the numbers, not end in an
out-of-memory kill half-way through tracing.  The estimate is deliberately simple:

  bytes = emitted photons x expected stored per emitted photon x bytes per stored photon

* Stored per emitted: a photon is stored at every non-delta hit, at most
  ``photon_max_depth + 1`` times.  Russian roulette keeps a photon alive with probability
  about the albedo a of what it hits, so the expected number of stores is
  sum_{j=0}^{D} a^j with a = the largest reflectance of any material in the scene (glass
  and mirrors count as 1).  Caustic photons end at their first diffuse hit: at most 1.
* Bytes per stored photon (core/photons.py): the float32 working copy while tracing
  (position 12 + incoming 12 + flux 12 + normal 12 + material 4 = 52 B, held twice while
  the per-batch parts are concatenated), the compact record (18 B), its decoded incoming
  direction and flux (24 B) and the kd-tree's index (8 B).
* Available memory: ``MemAvailable`` of /proc/meminfo; on systems without it the check is
  skipped.  A pass may use at most ``MEMORY_FRACTION`` of it.
"""
from __future__ import annotations

import numpy as np

from .settings import SettingsError

FLOAT_COPY_BYTES = 52
BYTES_PER_STORED_PHOTON = 2 * FLOAT_COPY_BYTES + 18 + 24 + 8   # 154 B at the peak
MEMORY_FRACTION = 0.8


def available_memory(meminfo: str = "/proc/meminfo") -> int | None:
    """Bytes the kernel says can be allocated without swapping, or None if unknown."""
    try:
        with open(meminfo) as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def max_reflectance(materials) -> float:
    """Largest fraction of a photon's power any material returns (1 for glass / mirrors)."""
    if materials is None or materials.count == 0:
        return 0.0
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


def photon_pass_bytes(settings, materials) -> tuple[int, float]:
    """(estimated peak bytes of one photon pass, stored photons per emitted photon)."""
    per = stored_per_emitted(max_reflectance(materials), int(settings.photon_max_depth))
    n_global = int(settings.global_photons)
    n_caustic = int(getattr(settings, "caustic_photons", 0) or 0)
    stored = n_global * per + n_caustic
    return int(stored * BYTES_PER_STORED_PHOTON), per


def _gb(b: float) -> str:
    return f"{b / 1e9:.2f} GB"


def check_photon_budget(settings, scene, available: int | None = None) -> int:
    """Raise SettingsError if one photon pass cannot fit in memory; returns the estimate."""
    materials = getattr(scene, "materials", scene)
    need, per = photon_pass_bytes(settings, materials)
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
