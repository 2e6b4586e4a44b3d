"""Small scenes built directly as core arrays (no Blender), for the core tests."""
from __future__ import annotations

import numpy as np

from kaustika.core.scene import Camera, Geometry, Lights, Materials, Scene


def quad(corner, edge_u, edge_v):
    """Two triangles of the parallelogram corner + [0,1] edge_u + [0,1] edge_v
    (normal = edge_u x edge_v)."""
    c = np.asarray(corner, float)
    u = np.asarray(edge_u, float)
    v = np.asarray(edge_v, float)
    return [(c, c + u, c + u + v), (c, c + u + v, c + v)]


def box(lo, hi, inward=False):
    """The six faces of an axis-aligned box, normals outward (or inward)."""
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    s = hi - lo
    ex, ey, ez = np.diag(s)
    faces = [
        quad(lo, ey, ex),                   # bottom, -z
        quad(lo + ez, ex, ey),              # top, +z
        quad(lo, ex, ez),                   # front, -y
        quad(lo + ey, ez, ex),              # back, +y
        quad(lo, ez, ey),                   # left, -x
        quad(lo + ex, ey, ez),              # right, +x
    ]
    tris = [t for f in faces for t in f]
    if inward:
        tris = [(a, c, b) for a, b, c in tris]
    return tris


def geometry(parts):
    """parts: list of (triangles, material_index)."""
    verts, mats = [], []
    for tris, m in parts:
        verts.extend(tris)
        mats.extend([m] * len(tris))
    v = np.asarray(verts, np.float32).reshape(-1, 3, 3)
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    return Geometry(vertices=v, normals=np.repeat(n[:, None], 3, 1).astype(np.float32),
                    uvs=np.zeros((len(v), 3, 2), np.float32), material=np.asarray(mats, np.int32))


def look_at(eye, target, up=(0, 0, 1)):
    """Camera-to-world matrix for a camera at eye looking at target (camera looks down -Z)."""
    eye, target, up = (np.asarray(x, float) for x in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = r, u, -f, eye
    return m


def furnace_scene(albedo=0.5, emission=1.0, size=16, scale=1.0):
    geo = geometry([(box((-scale,) * 3, (scale,) * 3), 0)])
    mats = Materials.from_rows([dict(name="furnace", base_color=(albedo,) * 3, specular=0.0,
                                     emission=(emission,) * 3)])
    cam = Camera(width=size, height=size, frame=(-0.5, -0.5, 0.5, 0.5), clip_start=1e-3 * scale)
    return Scene(geometry=geo, materials=mats, camera=cam)


def cornell_scene(scale=1.0, size=24, light="area"):
    """A closed Cornell-style box (1 x 1 x 1 scaled) with a square area light under the
    ceiling; the camera sits inside near the front wall."""
    s = scale
    white, red, green = 0, 1, 2
    parts = [
        (quad((0, 0, 0), (s, 0, 0), (0, s, 0)), white),          # floor, +z
        (quad((0, 0, s), (0, s, 0), (s, 0, 0)), white),          # ceiling, -z
        (quad((0, s, 0), (s, 0, 0), (0, 0, s)), white),          # back wall, -y
        (quad((0, 0, 0), (0, 0, s), (0, s, 0)), red),            # left wall, +x
        (quad((s, 0, 0), (0, s, 0), (0, 0, s)), green),          # right wall, -x
        (quad((0, 0, 0), (0, 0, s), (s, 0, 0))[::-1], white),    # front wall behind the camera
        (box((0.55 * s, 0.5 * s, 0), (0.8 * s, 0.75 * s, 0.35 * s)), white),
    ]
    geo = geometry(parts)
    mats = Materials.from_rows([
        dict(name="white", base_color=(0.73, 0.73, 0.73), specular=0.0),
        dict(name="red", base_color=(0.65, 0.05, 0.05), specular=0.0),
        dict(name="green", base_color=(0.12, 0.45, 0.15), specular=0.0),
    ])
    rows = []
    if light == "area":
        rows.append(dict(kind=3, position=(0.5 * s, 0.5 * s, 0.98 * s), direction=(0, 0, -1),
                         axis_u=(0.1 * s, 0, 0), axis_v=(0, 0.1 * s, 0),
                         intensity=(20.0 / (np.pi * 0.04),) * 3))   # radiance: scale-free
    else:
        rows.append(dict(kind=0, position=(0.5 * s, 0.5 * s, 0.9 * s), intensity=(2.0 * s * s,) * 3))
    cam = Camera(to_world=look_at((0.5 * s, 0.02 * s, 0.5 * s), (0.5 * s, 1.0 * s, 0.5 * s)),
                 frame=(-0.45, -0.45, 0.45, 0.45), width=size, height=size, clip_start=1e-3 * s)
    return Scene(geometry=geo, materials=mats, lights=Lights.from_rows(rows), camera=cam)
