"""Embree instances (core.embree) against the same triangles flat (embreex): a Geometry with
``instances`` is traced through one BVH per mesh and the instances' transforms, and must
report the rows, distances and barycentrics that the flat world-space triangles give, to
float32 rounding, for mirrored instances too (their corners 1 and 2 swap in the rows, so
their barycentrics must swap); without the library it falls back to the flat triangles,
with a warning."""
from __future__ import annotations

import copy
import dataclasses
import sys
import types

import numpy as np
import pytest

from kaustika.core import accel as accel_module
from kaustika.core import embree
from kaustika.core.accel import Accelerator
from kaustika.core.scene import Geometry, Instances

pytestmark = pytest.mark.skipif(embree.library() is None, reason=f"no Embree 4 library: {embree.unavailable()}")

# Hit points and distances agree to this many float32 ulps of the scene radius (measured
# at most ~16: Embree moves the ray into the instance's frame in float32, the flat rows are
# the corners moved in float64 and rounded).
ULPS = 64


def _uv_sphere(u_segments=16, v_segments=8) -> np.ndarray:
    theta = np.linspace(0.0, np.pi, v_segments + 1)[:, None]
    phi = np.linspace(0.0, 2.0 * np.pi, u_segments + 1)[None, :]
    p = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta) + 0.0 * phi], -1)
    triangles = []
    for i in range(v_segments):
        for j in range(u_segments):
            a, b, c, d = p[i, j], p[i + 1, j], p[i + 1, j + 1], p[i, j + 1]
            if i > 0:
                triangles.append((a, b, d))
            if i < v_segments - 1:
                triangles.append((b, c, d))
    return np.asarray(triangles, np.float32)


def _rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def instanced_geometry(seed=1, count=40) -> Geometry:
    """A floor placed once (world-space rows) and a UV sphere placed ``count`` times, rotated,
    scaled non-uniformly, every 7th mirrored: the sphere held once with its instances'
    transforms (core.scene.Instances), as engine.meshes.place_instances makes them."""
    rng = np.random.default_rng(seed)
    floor = np.array([[[-5, -5, -3.5], [5, -5, -3.5], [5, 5, -3.5]],
                      [[-5, -5, -3.5], [5, 5, -3.5], [-5, 5, -3.5]]], np.float32)
    sphere = _uv_sphere()
    to_world = np.tile(np.eye(4), (count, 1, 1))
    for k in range(count):
        scale = rng.uniform(0.2, 0.6, 3) * np.array([-1.0 if k % 7 == 3 else 1.0, 1.0, 1.0])
        to_world[k, :3, :3] = _rotation(rng) @ np.diag(scale)
        to_world[k, :3, 3] = rng.uniform(-3.0, 3.0, 3)
    t = len(sphere)
    local = sphere.astype(np.float64)
    instances = Instances.of_meshes(
        [dict(vertices=sphere, normals=local / np.linalg.norm(local, axis=-1, keepdims=True),
              uvs=np.zeros((t, 3, 2), np.float32), material=np.zeros(t, np.int32))],
        [[(to_world[k], 0) for k in range(count)]], first_row=len(floor))
    normals = np.zeros((2, 3, 3), np.float32)
    normals[..., 2] = 1.0
    return Geometry(vertices=floor, normals=normals, uvs=np.zeros((2, 3, 2), np.float32),
                    material=np.zeros(2, np.int32), instances=instances)


def _flat(geometry: Geometry) -> Geometry:
    return geometry.flattened()


def _rays(seed=2, n=100_000):
    rng = np.random.default_rng(seed)
    o = rng.uniform(-4.0, 4.0, (n, 3))
    d = rng.normal(size=(n, 3))
    return o, d / np.linalg.norm(d, axis=1, keepdims=True), rng.uniform(0.2, 8.0, n)


def _points(geometry, hits) -> np.ndarray:
    v = geometry.world_corners(np.maximum(hits.prim, 0)).astype(np.float64)
    return (1.0 - hits.u - hits.v)[:, None] * v[:, 0] + hits.u[:, None] * v[:, 1] + hits.v[:, None] * v[:, 2]


def test_instances_hit_what_the_flat_triangles_hit():
    geometry = instanced_geometry()
    inst = geometry.instances
    assert inst.count == 40 and inst.mirrored.sum() == 6 and inst.placed_triangles == geometry.count - 2
    radius = 8.0
    traced, flat = Accelerator(geometry, radius), Accelerator(_flat(geometry), radius)
    try:
        assert traced.instanced and not flat.instanced and traced.warnings == []
        o, d, tmax = _rays()
        a, b = traced.intersect(o, d), flat.intersect(o, d)
        # The same rows: a ray may pick the other side of a shared edge by rounding, which
        # these rays (none aimed at an edge) do not (measured: 0 of 100,000 differ).
        assert b.hit.sum() > 20_000
        differ = a.prim != b.prim
        assert differ.sum() <= 2, np.nonzero(differ)[0]
        same = ~differ & b.hit
        tolerance = ULPS * np.finfo(np.float32).eps * radius
        assert np.abs(a.t[same] - b.t[same]).max() < tolerance
        gap = np.linalg.norm(_points(geometry, a) - _points(geometry, b), axis=1)[same]
        assert gap.max() < tolerance, gap.max()
        # Every flat row and every instance is hit, the mirrored ones too, and there the
        # barycentrics are swapped back (unswapped, their points land a triangle away).
        rows_of = np.searchsorted(inst.first_row, b.prim[same], side="right") - 1
        assert np.any(b.prim[same] < 2)
        assert set(rows_of[rows_of >= 0]) == set(range(inst.count))
        on_mirrored = np.zeros(len(rows_of), bool)
        on_mirrored[rows_of >= 0] = inst.mirrored[rows_of[rows_of >= 0]]
        assert on_mirrored.sum() > 1000
        hit_m = copy.copy(a)
        hit_m.u, hit_m.v = a.v, a.u
        unswapped = np.linalg.norm(_points(geometry, hit_m) - _points(geometry, b), axis=1)[same]
        assert np.median(unswapped[on_mirrored]) > 100 * tolerance
        # Shadow rays: the same answers.
        blocked_a, blocked_b = traced.occluded(o, d, tmax), flat.occluded(o, d, tmax)
        assert 10_000 < blocked_b.sum() < len(o) - 10_000
        assert (blocked_a != blocked_b).sum() <= 2
    finally:
        traced.close()
        flat.close()


def test_without_the_library_the_flat_triangles_are_traced_with_a_warning(monkeypatch):
    geometry = instanced_geometry(count=8)
    monkeypatch.setattr(embree, "library", lambda: None)
    monkeypatch.setattr(embree, "unavailable", lambda: "embreex's wheel holds no Embree 4 library")
    fallback = Accelerator(geometry, 8.0)
    flat = Accelerator(_flat(geometry), 8.0)
    try:
        assert not fallback.instanced and len(fallback.warnings) == 1
        assert "no Embree 4 library" in fallback.warnings[0] and "8 instances" in fallback.warnings[0]
        o, d, _ = _rays(n=5000)
        a, b = fallback.intersect(o, d), flat.intersect(o, d)
        np.testing.assert_array_equal(a.prim, b.prim)
        np.testing.assert_array_equal(a.t, b.t)
    finally:
        fallback.close()
        flat.close()


@pytest.mark.parametrize("files, expected", [
    (["embreex.libs/libembree4-4aef3270.so.4", "embreex.libs/libtbb-dcf63f8c.so.12"],
     "embreex.libs/libembree4-4aef3270.so.4"),                                     # Linux, auditwheel
    (["embreex.libs/embree4.dll", "embreex.libs/tbb12.dll", "embreex.libs/.load-order-embreex-4.4.0.post1"],
     "embreex.libs/embree4.dll"),                                                  # Windows, delvewheel
    (["embreex/.dylibs/libembree4.4.dylib", "embreex/.dylibs/libtbb.12.dylib"],
     "embreex/.dylibs/libembree4.4.dylib"),                                        # macOS, delocate
    (["embreex/rtcore.cpython-311-x86_64-linux-gnu.so"], None),                    # built against a system Embree
])
def test_the_library_is_found_where_each_platforms_wheel_puts_it(tmp_path, monkeypatch, files, expected):
    for name in ["embreex/__init__.py"] + files:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("")
    fake = types.ModuleType("embreex")
    fake.__file__ = str(tmp_path / "embreex" / "__init__.py")
    monkeypatch.setitem(sys.modules, "embreex", fake)
    found = embree.library_path()
    assert found == (None if expected is None else str(tmp_path / expected))


def test_the_instanced_kernels_are_warmed_up_without_the_library(monkeypatch):
    """warm_up compiles (or loads) them on no rays with a stand-in pointer of their type, so
    the first render compiles nothing and the cache is warm where the library is missing; the
    real functions then find the same compiled code."""
    monkeypatch.setattr(embree, "library", lambda: None)
    accel_module.warm_up()
    assert len(embree.intersect_rays.signatures) == len(embree.occluded_rays.signatures) == 1
    monkeypatch.undo()
    geometry = instanced_geometry(count=2)
    traced = Accelerator(geometry, 8.0)
    try:
        o, d, _ = _rays(n=100)
        traced.intersect(o, d)
        traced.occluded(o, d, np.full(100, 1.0))
    finally:
        traced.close()
    assert len(embree.intersect_rays.signatures) == len(embree.occluded_rays.signatures) == 1


def test_instance_rows_read_as_their_flattened_rows():
    """Every per-hit reader places an instance's prototype triangle with the arithmetic that
    writes the flattened rows, so hit points, normals, attributes (the tangent frame of
    normal-mapped materials too), frames, corners and bounds are the flattened scene's
    exactly, on the same (row, u, v)."""
    from kaustika.core.scene import SURFACE_ATTRS
    geometry = instanced_geometry(count=12)
    rng = np.random.default_rng(4)
    inst = geometry.instances
    inst.uvs[:] = rng.random(inst.uvs.shape).astype(np.float32)
    inst.material[:] = np.arange(len(inst.material)) % 3
    geometry.instances = dataclasses.replace(inst, object_index=np.arange(inst.count, dtype=np.int32) + 5)
    flat = geometry.flattened()
    assert flat.instances is None and flat.count == geometry.count == flat.flat_count
    for g in (geometry, flat):      # the tangent frame, as core.scene.Scene widens it
        g.uvs = g.surface_attributes()
        assert g.uvs.shape[-1] == SURFACE_ATTRS
    rows = rng.integers(0, geometry.count, 5000)
    u, v = rng.random(5000) * 0.5, rng.random(5000) * 0.5
    a, b = Accelerator(geometry, 8.0), Accelerator(flat, 8.0)
    try:
        for x, y in zip(a.surface(rows, u, v, with_attrs=True), b.surface(rows, u, v, with_attrs=True)):
            np.testing.assert_array_equal(x, y)
        for x, y in zip(a.frames_of(rows), b.frames_of(rows)):
            np.testing.assert_array_equal(x, y)
    finally:
        a.close()
        b.close()
    np.testing.assert_array_equal(geometry.world_corners(rows), flat.vertices[rows])
    np.testing.assert_array_equal(geometry.material_of(rows), flat.material[rows])
    np.testing.assert_array_equal(geometry.object_index_of(rows), flat.object_index[rows])
    for x, y in zip(geometry.corner_bounds(), flat.corner_bounds()):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(geometry.used_materials(), np.unique(flat.material))


def _with_tokens(geometry: Geometry, tokens: tuple) -> Geometry:
    return dataclasses.replace(geometry, instances=dataclasses.replace(geometry.instances, mesh_tokens=tokens))


def test_a_mesh_bvh_of_equal_token_is_kept_for_the_next_embree_scene():
    """The rendered viewport after an object moved (core.accel.AcceleratorCache): the next
    Embree scene takes over the mesh BVHs of equal token from the one before (retained: that
    one may be closed first) and builds only the top-level scene, and traces exactly what a
    scene built from nothing traces; a mesh of another token is built."""
    before = _with_tokens(instanced_geometry(seed=1), ("sphere",))
    moved = _with_tokens(instanced_geometry(seed=5), ("sphere",))     # the same sphere, other transforms
    first = Accelerator(before, 8.0)
    kept = Accelerator(moved, 8.0, reuse=first)
    assert first.meshes_built == 1 and kept.meshes_built == 0
    first.close()                 # the kept BVH lives on in `kept`
    fresh = Accelerator(moved, 8.0)
    try:
        assert fresh.meshes_built == 1
        o, d, tmax = _rays()
        a, b = kept.intersect(o, d, tmax), fresh.intersect(o, d, tmax)
        assert b.hit.sum() > 10_000
        np.testing.assert_array_equal(a.prim, b.prim)
        np.testing.assert_array_equal(a.t, b.t)
        np.testing.assert_array_equal(a.u, b.u)
        other = Accelerator(_with_tokens(moved, ("edited sphere",)), 8.0, reuse=kept)
        assert other.meshes_built == 1
        other.close()
    finally:
        kept.close()
        fresh.close()
