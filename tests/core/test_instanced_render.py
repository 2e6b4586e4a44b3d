"""An instanced scene renders as the same scene with its instances written out as flat
world-space rows (Geometry.flattened): meshes placed more than once are held once, and every
reader places their triangles from the prototype and the instance's transform (hit points,
normals, materials, UVs and the normal map's tangent frame, frames, bounds).  The emissive
mesh's instances are flattened by core.scene.Scene (the light tables read flat rows).

Same seed, same rows in the same order: every path takes the same turns, and the pixels
differ only where Embree's instanced traversal rounds a hit differently from the flat one."""
from __future__ import annotations

import numpy as np
import pytest

from kaustika.core import embree
from kaustika.core.render import render
from kaustika.core.scene import Camera, Geometry, Instances, Lights, Materials, Scene
from kaustika.core.settings import RenderSettings
from kaustika.core.textures import Texture

from builders import look_at, quad
from test_instanced_accel import _rotation, _uv_sphere

pytestmark = pytest.mark.skipif(embree.library() is None, reason=f"no Embree 4 library: {embree.unavailable()}")


def _mesh(triangles, material, uvs=None, normals=None) -> dict:
    v = np.asarray(triangles, np.float32).reshape(-1, 3, 3)
    if normals is None:
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]).astype(np.float64)
        normals = np.repeat((n / np.linalg.norm(n, axis=1, keepdims=True))[:, None], 3, 1)
    return dict(vertices=v, normals=np.asarray(normals, np.float32),
                uvs=np.zeros((len(v), 3, 2), np.float32) if uvs is None else np.asarray(uvs, np.float32),
                material=np.broadcast_to(np.asarray(material, np.int32), (len(v),)).copy())


def instanced_scene(size=48) -> Scene:
    """A floor (flat), a UV sphere of two materials (one normal-mapped and textured) placed 6
    times, a box placed 4 times (one mirrored, glossy), an emissive quad placed twice, a sun."""
    rng = np.random.default_rng(3)
    floor = _mesh(quad((-4, -4, 0), (8, 0, 0), (0, 8, 0)), 0,
                  uvs=[[(0, 0), (1, 0), (1, 1)], [(0, 0), (1, 1), (0, 1)]])
    sphere = _uv_sphere(16, 8).astype(np.float64)
    unit = sphere / np.linalg.norm(sphere, axis=-1, keepdims=True)
    ball_uvs = np.stack([np.arctan2(unit[..., 1], unit[..., 0]) / (2 * np.pi) + 0.5,
                         np.arccos(np.clip(unit[..., 2], -1, 1)) / np.pi], -1)
    ball = _mesh(sphere, np.arange(len(sphere)) % 2 + 1, uvs=ball_uvs, normals=unit)
    cube = [t for face in ((((-1, -1, -1), (2, 0, 0), (0, 2, 0)), ((-1, -1, 1), (0, 2, 0), (2, 0, 0)),
                            ((-1, -1, -1), (0, 0, 2), (2, 0, 0)), ((-1, 1, -1), (2, 0, 0), (0, 0, 2)),
                            ((-1, -1, -1), (0, 2, 0), (0, 0, 2)), ((1, -1, -1), (0, 0, 2), (0, 2, 0))))
            for t in quad(*face)]
    box = _mesh(cube, 3, uvs=np.tile([(0, 0), (1, 0), (1, 1)], (12, 1, 1)))
    lamp = _mesh(quad((-0.5, -0.5, 0), (0, 1, 0), (1, 0, 0)), 4)        # facing -z

    def placements(count, scale, z, mirror=-1):
        out = []
        for k in range(count):
            m = np.eye(4)
            s = rng.uniform(*scale, 3) * np.array([-1.0 if k == mirror else 1.0, 1.0, 1.0])
            m[:3, :3] = _rotation(rng) @ np.diag(s)
            m[:3, 3] = (*rng.uniform(-2.5, 2.5, 2), z)
            out.append((m, k + 1))
        return out

    lamps = [(np.diag([1.0, 1.0, 1.0, 1.0]), 9), (np.diag([1.0, 1.0, 1.0, 1.0]), 9)]
    lamps[0][0][:3, 3], lamps[1][0][:3, 3] = (-1.5, 0.5, 3.5), (1.5, -0.5, 3.0)
    instances = Instances.of_meshes([ball, box, lamp], [placements(6, (0.4, 0.8), 0.8),
                                                        placements(4, (0.2, 0.4), 0.4, mirror=2), lamps],
                                    first_row=2)
    geometry = Geometry(**{k: floor[k] for k in ("vertices", "normals", "uvs", "material")},
                        object_index=np.zeros(2, np.int32), uv_mapped=np.ones(2, bool), instances=instances)
    checker = Texture.from_top_down(np.kron(np.indices((4, 4)).sum(0) % 2, np.ones((8, 8)))[..., None]
                                    * [0.7, 0.5, 0.2] + 0.1)
    bumps = Texture.from_top_down(0.5 + 0.25 * np.stack([np.sin(np.linspace(0, 12, 32))[None].repeat(32, 0),
                                                         np.cos(np.linspace(0, 9, 32))[:, None].repeat(32, 1),
                                                         np.full((32, 32), 1.0)], -1))
    materials = Materials.from_rows([
        dict(name="floor", base_color=(0.6, 0.6, 0.6), base_color_tex=0),
        dict(name="mapped", base_color=(0.8, 0.3, 0.2), normal_tex=1, specular=0.5, roughness=0.4),
        dict(name="plain", base_color=(0.2, 0.5, 0.8)),
        dict(name="glossy", metallic=1.0, roughness=0.3, base_color=(0.9, 0.8, 0.5)),
        dict(name="lamp", base_color=(0.0, 0.0, 0.0), emission=(6.0, 5.0, 4.0)),
    ], [checker, bumps])
    camera = Camera(to_world=look_at((0.0, -7.0, 5.0), (0.0, 0.0, 0.5)), frame=(-0.45, -0.45, 0.45, 0.45),
                    width=size, height=size)
    lights = Lights.from_rows([dict(kind=2, direction=(0.3, 0.2, -1.0), intensity=(1.5, 1.5, 1.5))])
    return Scene(geometry=geometry, materials=materials, lights=lights, camera=camera,
                 world_radiance=np.full(3, 0.05))


def test_the_emissive_mesh_is_flattened_and_the_others_stay_instances():
    scene = instanced_scene()
    geo = scene.geometry
    assert geo.instances.count == 6 + 4 and geo.flat_count == 2 + 2 * 2
    assert geo.instances.meshes == 2 and geo.instances.local_triangles == len(_uv_sphere(16, 8)) + 12
    assert np.all(scene.materials.emission[geo.material[2:]] > 0)
    assert geo.count == 2 + 6 * len(_uv_sphere(16, 8)) + 4 * 12 + 4
    assert geo.uvs.shape[-1] == 11            # the normal map's tangent frame (flat rows)


@pytest.mark.parametrize("algorithm", ["pt", "vcm"])
def test_an_instanced_scene_renders_as_its_flattened_scene(algorithm):
    scene = instanced_scene()
    flat = Scene(geometry=scene.geometry.flattened(), materials=scene.materials, lights=scene.lights,
                 camera=scene.camera, world_radiance=scene.world_radiance)
    assert flat.geometry.instances is None and flat.geometry.count == scene.geometry.count
    settings = RenderSettings().replace(algorithm=algorithm, passes=2, seed=11, processes=1)
    image_i, stats_i = render(scene, settings)
    image_f, stats_f = render(flat, settings)
    assert stats_i.counters["embree_instances"] == 10 and stats_f.counters["embree_instances"] == 0
    rgb_i, rgb_f = image_i[..., :3], image_f[..., :3]
    assert np.all(np.isfinite(rgb_i)) and rgb_f.mean() > 0.02
    # Every pixel's paths take the same turns but where a hit rounds to the other side of
    # an edge; a missing, misplaced or mis-shaded instance moves whole regions.
    differ = np.abs(rgb_i - rgb_f) > 1e-4 * (rgb_f + 0.01)
    assert differ.any(axis=-1).mean() < 0.01, differ.any(axis=-1).mean()
    assert abs(rgb_i.mean() - rgb_f.mean()) < 1e-3 * rgb_f.mean()
