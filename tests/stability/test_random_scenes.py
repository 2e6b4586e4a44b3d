"""Property tests: random small scenes (random triangles, materials, lights and camera)
never crash and never produce a non-finite, negative or dropped sample, for every
algorithm.  Derandomized (fixed seed database-free examples) so CI is reproducible."""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kaustika.core.scene import Camera, Geometry, Lights, Materials, Scene
from kaustika.core.settings import SettingsError

from builders import look_at
from harness import ALGORITHM_NAMES, assert_sane, render_passes, settings_for

finite = dict(allow_nan=False, allow_infinity=False)
coord = st.floats(-2.0, 2.0, **finite)
unit = st.floats(0.0, 1.0, **finite)
vec3 = st.tuples(coord, coord, coord)


@st.composite
def material(draw):
    return dict(base_color=(draw(unit), draw(unit), draw(unit)), metallic=draw(st.sampled_from([0.0, 1.0, draw(unit)])),
                roughness=draw(st.sampled_from([0.0, 1e-4, 0.05, 0.5, 1.0])), transmission=draw(st.sampled_from([0.0, 1.0])),
                ior=draw(st.sampled_from([1.0, 1.0001, 1.5, 2.4, 0.7])), specular=draw(st.sampled_from([0.0, 1.0])),
                emission=draw(st.sampled_from([(0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (50.0, 0.0, 3.0)])))


@st.composite
def light(draw):
    kind = draw(st.sampled_from([0, 1, 2, 3]))
    d = np.array(draw(vec3), float)
    if np.linalg.norm(d) < 1e-3:
        d = np.array([0.0, 0.0, -1.0])
    return dict(kind=kind, position=draw(vec3), direction=tuple(d), axis_u=(draw(unit), 0.0, 0.0),
                axis_v=(0.0, draw(unit), 0.0), radius=draw(st.sampled_from([0.0, 1e-6, 0.3])),
                soft_falloff=draw(st.booleans()),
                intensity=(draw(st.floats(0.0, 100.0, **finite)),) * 3,
                spot_half_angle=draw(st.floats(1e-4, np.pi / 2, **finite)), spot_blend=draw(unit),
                sun_angle=draw(st.sampled_from([0.0, 0.1])), shape=draw(st.sampled_from([0, 1])))


@st.composite
def scenes(draw):
    n_tri = draw(st.integers(0, 12))
    verts = np.array(draw(st.lists(st.tuples(vec3, vec3, vec3), min_size=n_tri, max_size=n_tri)), float).reshape(-1, 3, 3)
    # Some triangles are made degenerate on purpose (a repeated vertex).
    if n_tri and draw(st.booleans()):
        verts[0, 2] = verts[0, 1]
    n_mat = draw(st.integers(1, 3))
    mats = Materials.from_rows([draw(material()) for _ in range(n_mat)])
    mat_ids = np.array(draw(st.lists(st.integers(0, n_mat - 1), min_size=n_tri, max_size=n_tri)), np.int32)
    smooth = draw(st.booleans())
    ng = np.cross(verts[:, 1] - verts[:, 0], verts[:, 2] - verts[:, 0]) if n_tri else np.zeros((0, 3))
    if smooth and n_tri:
        normals = np.array(draw(st.lists(vec3, min_size=3 * n_tri, max_size=3 * n_tri)), float).reshape(-1, 3, 3)
    else:
        nrm = ng / np.maximum(np.linalg.norm(ng, axis=1, keepdims=True), 1e-30)
        normals = np.repeat(nrm[:, None], 3, 1)
    geo = Geometry(vertices=verts.astype(np.float32), normals=normals.astype(np.float32),
                   uvs=np.zeros((n_tri, 3, 2), np.float32), material=mat_ids)
    lights = Lights.from_rows([draw(light()) for _ in range(draw(st.integers(0, 2)))])
    eye = np.array(draw(vec3)) * 2
    target = np.array(draw(vec3))
    if np.linalg.norm(target - eye) < 1e-3 or np.linalg.norm(np.cross(target - eye, (0, 0, 1))) < 1e-6:
        target = eye + np.array([0.3, 1.0, 0.1])
    cam = Camera(kind=draw(st.sampled_from(["PERSP", "ORTHO"])), to_world=look_at(eye, target),
                 frame=(-0.6, -0.6, 0.6, 0.6), width=4, height=4, filter_width=draw(st.sampled_from([0.0, 1.5])))
    world = np.array([draw(st.sampled_from([0.0, 0.3]))] * 3)
    return Scene(geometry=geo, materials=mats, lights=lights, camera=cam, world_radiance=world)


def _check(scene, alg):
    s = settings_for(alg, dict(passes=1, max_depth=6, global_photons=500, caustic_photons=500,
                               photons_per_estimate=8, final_gather_rays=2))
    if alg == "lt" and scene.camera.kind == "ORTHO":
        with pytest.raises(SettingsError, match="orthographic camera"):   # refused with the reason
            render_passes(scene, s)
        return
    img, _, stats = render_passes(scene, s)
    assert_sane(img, stats, alg)


def _make(alg):
    @settings(max_examples=12, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(scenes())
    def test(scene):
        _check(scene, alg)
    test.__name__ = f"test_random_scene_{alg}"
    return test


for _alg in ALGORITHM_NAMES:
    globals()[f"test_random_scene_{_alg}"] = _make(_alg)
