"""Vectorised sampling helpers: frames, warps, MIS weights and seeded random streams.

Every function works on batches (leading axis N) so integrators never loop per ray.
"""
from __future__ import annotations

import numpy as np

from . import path_kernels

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
    """Tangent frame around unit normals (Duff et al. 2017, "Building an orthonormal basis,
    revisited"): branch-free and continuous except on one meridian."""
    sign = np.where(n[:, 2] >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1.0 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], axis=1)
    s = np.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], axis=1)
    return t, s


def to_local(v, t, s, n):
    return np.stack([dot(v, t), dot(v, s), dot(v, n)], axis=1)


def to_world(v, t, s, n):
    return v[:, 0:1] * t + v[:, 1:2] * s + v[:, 2:3] * n


def concentric_disk(u: np.ndarray) -> np.ndarray:
    """Shirley-Chiu concentric map of [0,1)^2 onto the unit disk (area preserving)."""
    a = 2.0 * u[:, 0] - 1.0
    b = 2.0 * u[:, 1] - 1.0
    first = np.abs(a) > np.abs(b)
    safe_a = np.where(a == 0.0, 1.0, a)
    safe_b = np.where(b == 0.0, 1.0, b)
    r = np.where(first, a, b)
    phi = np.where(first, (np.pi / 4.0) * (b / safe_a), (np.pi / 2.0) - (np.pi / 4.0) * (a / safe_b))
    zero = (a == 0.0) & (b == 0.0)
    r = np.where(zero, 0.0, r)
    return np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)


def cosine_hemisphere(u: np.ndarray) -> np.ndarray:
    """Local direction with pdf cos(theta)/pi (Malley's method)."""
    d = concentric_disk(u)
    z = np.sqrt(np.maximum(0.0, 1.0 - d[:, 0] ** 2 - d[:, 1] ** 2))
    return np.stack([d[:, 0], d[:, 1], z], axis=1)


def uniform_sphere(u: np.ndarray) -> np.ndarray:
    z = 1.0 - 2.0 * u[:, 0]
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = 2.0 * np.pi * u[:, 1]
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def uniform_cone(u: np.ndarray, cos_max: np.ndarray) -> np.ndarray:
    """Local direction uniformly inside the cone around +z with cos(half angle) = cos_max;
    pdf = 1 / (2 pi (1 - cos_max))."""
    cos_t = 1.0 - u[:, 0] * (1.0 - cos_max)
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
    phi = 2.0 * np.pi * u[:, 1]
    return np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=1)


def uniform_triangle(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Barycentrics (b1, b2) uniform over a triangle (square-root parametrisation)."""
    su = np.sqrt(u[:, 0])
    return 1.0 - su, u[:, 1] * su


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
