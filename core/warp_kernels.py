"""Warps of uniform numbers onto disks, hemispheres, spheres, cones and triangles, and the
tangent frame around a normal: the device functions every kernel samples with, and their
batch forms, which core.sampling hands to numpy callers (one implementation of each)."""
from __future__ import annotations

import math

import numpy as np

from .jit import device, kernel


@device
def concentric_disk(u1, u2):
    """Shirley-Chiu concentric map of [0,1)^2 onto the unit disk (area preserving)."""
    a = 2.0 * u1 - 1.0
    b = 2.0 * u2 - 1.0
    if a == 0.0 and b == 0.0:
        return 0.0, 0.0
    if abs(a) > abs(b):
        r, phi = a, (math.pi / 4.0) * (b / a)
    else:
        r, phi = b, (math.pi / 2.0) - (math.pi / 4.0) * (a / b)
    return r * math.cos(phi), r * math.sin(phi)


@device
def cosine_hemisphere(u1, u2):
    """Local direction of pdf cos / pi (Malley: the concentric disk lifted to the hemisphere)."""
    x, y = concentric_disk(u1, u2)
    return (x, y, math.sqrt(max(0.0, 1.0 - x * x - y * y)))


@device
def uniform_sphere(u1, u2):
    """Direction uniform on the unit sphere (pdf 1 / (4 pi))."""
    z = 1.0 - 2.0 * u1
    r = math.sqrt(max(0.0, 1.0 - z * z))
    phi = 2.0 * math.pi * u2
    return (r * math.cos(phi), r * math.sin(phi), z)


@device
def uniform_cone(u1, u2, cos_max):
    """Local direction uniform in the cone around +z of cos(half angle) cos_max;
    pdf 1 / (2 pi (1 - cos_max))."""
    cos_t = 1.0 - u1 * (1.0 - cos_max)
    sin_t = math.sqrt(max(0.0, 1.0 - cos_t * cos_t))
    phi = 2.0 * math.pi * u2
    return (sin_t * math.cos(phi), sin_t * math.sin(phi), cos_t)


@device
def uniform_triangle(u1, u2):
    """Barycentrics (b1, b2) uniform over a triangle (square-root parametrisation)."""
    su = math.sqrt(u1)
    return 1.0 - su, u2 * su


@device
def orthonormal_basis(n):
    """Tangent frame (t, s) around a unit normal (Duff et al. 2017, "Building an
    orthonormal basis, revisited"): branch-free and continuous except on one meridian."""
    s = 1.0 if n[2] >= 0.0 else -1.0
    a = -1.0 / (s + n[2])
    b = n[0] * n[1] * a
    return (1.0 + s * n[0] * n[0] * a, s * b, -s * n[0]), (b, s + n[1] * n[1] * a, -n[1])


@device
def frame(local, t, s, n):
    """The local direction (x along t, y along s, z along n) in world space."""
    return (local[0] * t[0] + local[1] * s[0] + local[2] * n[0], local[0] * t[1] + local[1] * s[1] + local[2] * n[1],
            local[0] * t[2] + local[1] * s[2] + local[2] * n[2])


# -- batch forms (core.sampling) -----------------------------------------------------------------
@kernel
def concentric_disks(u, out):
    for i in range(len(u)):
        out[i, 0], out[i, 1] = concentric_disk(u[i, 0], u[i, 1])


@kernel
def cosine_hemispheres(u, out):
    for i in range(len(u)):
        out[i, 0], out[i, 1], out[i, 2] = cosine_hemisphere(u[i, 0], u[i, 1])


@kernel
def uniform_spheres(u, out):
    for i in range(len(u)):
        out[i, 0], out[i, 1], out[i, 2] = uniform_sphere(u[i, 0], u[i, 1])


@kernel
def uniform_cones(u, cos_max, out):
    for i in range(len(u)):
        out[i, 0], out[i, 1], out[i, 2] = uniform_cone(u[i, 0], u[i, 1], cos_max[i])


@kernel
def uniform_triangles(u, b1, b2):
    for i in range(len(u)):
        b1[i], b2[i] = uniform_triangle(u[i, 0], u[i, 1])


@kernel
def orthonormal_bases(n, t, s):
    for i in range(len(n)):
        ti, si = orthonormal_basis((n[i, 0], n[i, 1], n[i, 2]))
        for k in range(3):
            t[i, k], s[i, k] = ti[k], si[k]


@kernel
def frames(local, t, s, n, out):
    for i in range(len(local)):
        w = frame((local[i, 0], local[i, 1], local[i, 2]), (t[i, 0], t[i, 1], t[i, 2]), (s[i, 0], s[i, 1], s[i, 2]),
                  (n[i, 0], n[i, 1], n[i, 2]))
        out[i, 0], out[i, 1], out[i, 2] = w[0], w[1], w[2]


def warm_up() -> None:
    """Compile (or load) the batch forms on one-element calls."""
    u, one = np.full((1, 2), 0.5), np.ones((1, 3))
    concentric_disks(u, np.empty((1, 2)))
    cosine_hemispheres(u, np.empty((1, 3)))
    uniform_spheres(u, np.empty((1, 3)))
    uniform_cones(u, np.zeros(1), np.empty((1, 3)))
    uniform_triangles(u, np.empty(1), np.empty(1))
    orthonormal_bases(one, np.empty((1, 3)), np.empty((1, 3)))
    frames(one, one, one, one, np.empty((1, 3)))
