"""Vectorised sampling helpers: frames, warps, MIS weights and seeded random streams.

Every function works on batches (leading axis N) so integrators never loop per ray.
"""
from __future__ import annotations

import numpy as np

from . import path_kernels
from . import warp_kernels as warps

INV_PI = 1.0 / np.pi
INV_4PI = 1.0 / (4.0 * np.pi)


def rng_for(seed: int, *stream: int) -> np.random.Generator:
    """An independent generator per (seed, pass, purpose): passes can run anywhere and merge."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), *map(int, stream)])))


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def normalize(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0.0, n, 1.0)


def luminance(rgb: np.ndarray) -> np.ndarray:
    # einsum, not @ (see core.camera: OpenBLAS's spinning threads).
    return np.einsum("...j,j->...", rgb, np.array([0.2126, 0.7152, 0.0722]))


def orthonormal_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tangent frames (t, s) around unit normals (core.warp_kernels.orthonormal_basis)."""
    n = _rows(n)
    t, s = np.empty(n.shape), np.empty(n.shape)
    warps.orthonormal_bases(n, t, s)
    return t, s


def to_local(v, t, s, n):
    return np.stack([dot(v, t), dot(v, s), dot(v, n)], axis=1)


def to_world(v, t, s, n):
    """Local directions in the frames (t, s, n) (core.warp_kernels.frame)."""
    out = np.empty((len(v), 3))
    warps.frames(_rows(v), _rows(t), _rows(s), _rows(n), out)
    return out


def concentric_disk(u: np.ndarray) -> np.ndarray:
    """Shirley-Chiu concentric map of [0,1)^2 onto the unit disk (area preserving)."""
    out = np.empty((len(u), 2))
    warps.concentric_disks(_rows(u), out)
    return out


def cosine_hemisphere(u: np.ndarray) -> np.ndarray:
    """Local direction with pdf cos(theta)/pi (Malley's method)."""
    out = np.empty((len(u), 3))
    warps.cosine_hemispheres(_rows(u), out)
    return out


def uniform_sphere(u: np.ndarray) -> np.ndarray:
    out = np.empty((len(u), 3))
    warps.uniform_spheres(_rows(u), out)
    return out


def uniform_cone(u: np.ndarray, cos_max: np.ndarray) -> np.ndarray:
    """Local direction uniformly inside the cone around +z with cos(half angle) = cos_max;
    pdf = 1 / (2 pi (1 - cos_max))."""
    out = np.empty((len(u), 3))
    warps.uniform_cones(_rows(u), np.ascontiguousarray(np.broadcast_to(cos_max, (len(u),)), np.float64), out)
    return out


def uniform_triangle(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Barycentrics (b1, b2) uniform over a triangle (square-root parametrisation)."""
    b1, b2 = np.empty(len(u)), np.empty(len(u))
    warps.uniform_triangles(_rows(u), b1, b2)
    return b1, b2


def _rows(a) -> np.ndarray:
    """A batch as the kernels take it: C-contiguous float64 rows."""
    return np.ascontiguousarray(a, np.float64)


def power_heuristic(pdf_a: np.ndarray, pdf_b: np.ndarray) -> np.ndarray:
    """Veach's power heuristic (beta = 2) of strategy a against b, per element
    (core.path_kernels.power_heuristic)."""
    pdf_a, pdf_b = np.broadcast_arrays(np.asarray(pdf_a, np.float64), np.asarray(pdf_b, np.float64))
    out = np.empty(pdf_a.shape)
    path_kernels.power_heuristics(np.ascontiguousarray(pdf_a).reshape(-1), np.ascontiguousarray(pdf_b).reshape(-1),
                                  out.reshape(-1))
    return out


def sample_discrete(cdf: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Indices drawn from a normalised cumulative distribution (cdf[-1] == 1)."""
    idx = np.searchsorted(cdf, u, side="right")
    return np.minimum(idx, len(cdf) - 1)
