"""Subsurface scattering as a random walk (core.subsurface) in the path tracer.

* A white, non-absorbing subsurface sphere in a furnace of black walls emitting 1: every
  walk that leaves the surface carries its whole weight, so the sphere shows radiance 1
  (grey or chromatic radius, any anisotropy).  Walks are lost only after 256 bounces
  (Cycles' cap), which the radii here make rare.
* The same inside a white scattering medium filling the furnace (the walks' exits keep the
  medium stack of their entry).
* Weight 0 leaves the plain diffuse image exactly, with the walk machinery switched on.
* Radii of 1e-4 and 1e4 (mean free paths 1e-5 and 1e3 times the sphere) stay finite and
  never gain energy.
* pm and the progressive photon mappers walk too (their camera paths end at the exits) and
  keep the furnace's radiance; on a wax slab lit from behind they agree with pt.
* lt, bpt, bpm and vcm render the subsurface share as diffuse and say so.
* The walks' Embree scenes hold their material's triangles alone, as the accelerator's rows
  (instanced and mirrored rows too).
"""
import numpy as np
import pytest

from kaustika.core.render import render
from kaustika.core.scene import Camera, Materials, Media, Scene
from kaustika.core.settings import RenderSettings

from builders import box, geometry, look_at, sphere


def sss_furnace(radius=(4.0, 4.0, 4.0), g=0.0, weight=1.0, size=16, base=(1.0, 1.0, 1.0), extra=()):
    """A sphere of radius 0.5 filling the view inside a black furnace emitting 1."""
    geo = geometry([(box((-2,) * 3, (2,) * 3), 0), (sphere((0, 0, 0), 0.5), 1)])
    mats = Materials.from_rows([dict(name="furnace", base_color=(0, 0, 0), specular=0.0, emission=(1, 1, 1)),
                                dict(name="wax", base_color=base, specular=0.0, roughness=0.0, subsurface=weight,
                                     subsurface_radius=radius, subsurface_scale=1.0, subsurface_anisotropy=g),
                                *extra])
    cam = Camera(to_world=look_at((0, -1.8, 0), (0, 0, 0)), width=size, height=size, frame=(-0.3, -0.3, 0.3, 0.3),
                 clip_start=1e-3)
    return Scene(geometry=geo, materials=mats, camera=cam)


def run(scene, **kw):
    kw.setdefault("algorithm", "pt")
    kw.setdefault("max_depth", 64)
    return render(scene, RenderSettings().replace(**kw))


def sphere_pixels(img):
    """The pixels inside the sphere's outline (its centre 10 x 10 of 16 x 16)."""
    return img[3:13, 3:13, :3].reshape(-1, 3)


@pytest.mark.parametrize("radius,g", [((4.0,) * 3, 0.0), ((4.0, 2.0, 1.0), 0.5), ((4.0,) * 3, 0.9)])
def test_white_subsurface_sphere_in_a_furnace_keeps_its_radiance(radius, g):
    img, stats = run(sss_furnace(radius, g), passes=48, seed=7)
    rgb = sphere_pixels(img)
    assert np.all(np.isfinite(img))
    assert not any("subsurface" in w for w in stats.warnings), stats.warnings
    assert "subsurface" in stats.effects["enabled"] and "'wax'" in stats.effects["reasons"]["subsurface"]
    # Pixels are independent estimates: the standard error of their mean, per channel.
    err = rgb.std(axis=0) / np.sqrt(len(rgb))
    assert np.all(np.abs(rgb.mean(axis=0) - 1.0) < 5 * err + 2e-3), (rgb.mean(axis=0), err)
    assert np.all(err < 0.02), err


def test_white_subsurface_sphere_in_a_white_medium_keeps_the_furnace_radiance():
    scene = sss_furnace()
    mats = scene.materials
    mats.medium = np.array([0, -1], np.int32)          # the furnace box holds the medium
    mats.null_surface = np.zeros(mats.count, bool)
    scene.media = Media.from_rows([dict(sigma_s=(1.0, 1.0, 1.0), g=0.3)])
    img, stats = run(scene, passes=32, seed=11, max_depth=256)
    assert np.all(np.isfinite(img))
    rgb = img[..., :3].reshape(-1, 3)
    err = rgb.std(axis=0) / np.sqrt(len(rgb))
    assert np.all(np.abs(rgb.mean(axis=0) - 1.0) < 5 * err + 2e-3), (rgb.mean(axis=0), err)
    assert np.all(err < 0.02), err


def test_weight_zero_is_the_plain_diffuse_image():
    # Another material of the scene (on no triangle) has subsurface, so the path tracer splits
    # every BSDF; a weight of 0 must leave the image bit for bit.
    lit = dict(name="unused walker", subsurface=1.0)
    plain = sss_furnace(weight=0.0, base=(0.6, 0.5, 0.4))
    plain.materials.emission[0] = (0.0, 0.0, 0.0)
    plain.materials.emission[0, 2] = 1.0
    walking = sss_furnace(weight=0.0, base=(0.6, 0.5, 0.4), extra=(lit,))
    walking.materials.emission[0] = plain.materials.emission[0]
    a, _ = run(plain, passes=2, seed=3)
    b, _ = run(walking, passes=2, seed=3)
    assert np.array_equal(a, b)
    assert a[..., :3].mean() > 0.0


@pytest.mark.parametrize("radius", [1e-4, 1e4])
def test_extreme_radii_stay_finite_without_gain(radius):
    img, _ = run(sss_furnace((radius,) * 3, g=0.5), passes=8, seed=5, max_depth=128)
    assert np.all(np.isfinite(img))
    rgb = sphere_pixels(img)
    assert np.all(rgb >= 0.0)
    err = rgb.std(axis=0) / np.sqrt(len(rgb))
    # Never above the furnace (walks lost after 256 bounces only lose energy: at 1e-4 the
    # walk is a half-space one starting a ray offset deep, ~15 % of them lost).
    assert np.all(rgb.mean(axis=0) < 1.0 + 5 * err + 2e-3), (rgb.mean(axis=0), err)
    assert np.all(rgb.mean(axis=0) > 0.7), rgb.mean(axis=0)


def test_other_algorithms_render_subsurface_as_diffuse_with_a_warning():
    _, stats = run(sss_furnace(size=8), algorithm="bpt", passes=1)
    assert any("subsurface scattering is rendered as diffuse: bpt" in w for w in stats.warnings), stats.warnings


def test_pm_walks_and_keeps_the_furnace_radiance():
    """pm's camera paths walk as pt's, their exits are terminal vertices (direct light and
    final gathering there): the white sphere in the furnace shows radiance 1."""
    img, stats = run(sss_furnace(), algorithm="pm", passes=8, seed=3, global_photons=20000, caustic_photons=20000)
    assert not any("subsurface" in w for w in stats.warnings), stats.warnings
    rgb = sphere_pixels(img)
    err = rgb.std(axis=0) / np.sqrt(len(rgb))
    assert np.all(np.abs(rgb.mean(axis=0) - 1.0) < 5 * err + 2e-3), (rgb.mean(axis=0), err)


@pytest.mark.parametrize("algorithm", ["ppm", "sppm", "pppm"])
def test_progressive_photon_mappers_walk_and_keep_the_furnace_radiance(algorithm):
    """The progressive photon mappers' camera paths walk as pm's: at weight 0.5 half of the
    white sphere's visible points are the walks' exits (white Lambert BSDFs: direct light and
    the photons gathered there), the others keep the diffuse base without the walks' share
    (core.subsurface.split; with the whole base the sphere reads 1.48-1.52), and the sphere
    in the furnace shows radiance 1 (the photons add nothing here: the walls are black)."""
    img, stats = run(sss_furnace(weight=0.5), algorithm=algorithm, passes=64, seed=3, photons_per_pass=2000)
    assert not any("subsurface" in w for w in stats.warnings), stats.warnings
    rgb = sphere_pixels(img)
    err = rgb.std(axis=0) / np.sqrt(len(rgb))
    assert np.all(np.abs(rgb.mean(axis=0) - 1.0) < 5 * err + 2e-3), (rgb.mean(axis=0), err)


def test_walk_scenes_see_their_material_alone_with_the_accelerators_rows():
    """The walks trace their own material's triangles (core.subsurface.WalkScenes: an Embree
    scene per subsurface material, instanced rows placed in world space): where the
    accelerator's first hit is a row of the subsurface material, the walk scene reports the
    same row and barycentrics (mirrored instances too); the floor of another material has
    no scene."""
    import dataclasses

    from test_instanced_accel import instanced_geometry

    from kaustika.core import embree, subsurface
    from kaustika.core.accel import Accelerator
    if embree.library() is None:
        pytest.skip(f"no Embree 4 library: {embree.unavailable()}")
    geo = instanced_geometry()
    geo = dataclasses.replace(geo, material=np.ones(2, np.int32))     # the floor: material 1
    mats = Materials.from_rows([dict(name="wax", base_color=(0.8, 0.8, 0.8), subsurface=1.0,
                                     subsurface_radius=(1.0, 1.0, 1.0), subsurface_scale=1.0),
                                dict(name="floor", base_color=(0.5, 0.5, 0.5))])
    scenes = subsurface.WalkScenes(geo, mats)
    assert scenes.handles[0] != 0 and scenes.handles[1] == 0
    assert len(scenes.prim_rows) == geo.count - 2 and np.all(geo.material_of(scenes.prim_rows) == 0)
    rng = np.random.default_rng(4)
    n = 20_000
    o = rng.uniform(-4.0, 4.0, (n, 3)).astype(np.float32)
    d = rng.normal(size=(n, 3))
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    accel = Accelerator(geo, 8.0)
    h = accel.intersect(o, d)
    prim, t, u, v = np.empty(n, np.int64), np.empty(n, np.float32), np.empty(n, np.float32), np.empty(n, np.float32)
    embree.intersect_rays(scenes.intersect1, int(scenes.handles[0]), o, d, np.full(n, np.inf, np.float32),
                          np.zeros(1, np.int64), np.zeros(1, np.bool_), prim, t, u, v)
    on_wax = h.prim >= 2
    rows = np.where(prim >= 0, scenes.prim_rows[scenes.first[0] + np.maximum(prim, 0)], -1)
    mirrored_rows = np.concatenate([geo.instances.first_row[k] + np.arange(len(geo.instances.vertices))
                                    for k in np.nonzero(geo.instances.mirrored)[0]])
    assert on_wax.sum() > 1000 and np.isin(h.prim[on_wax], mirrored_rows).sum() > 20
    assert np.all(rows[on_wax] == h.prim[on_wax])
    assert np.allclose(u[on_wax], h.u[on_wax], atol=1e-3) and np.allclose(v[on_wax], h.v[on_wax], atol=1e-3)
    # Rays that meet the floor first go on to the wax behind it, or miss.
    floor = h.prim >= 0
    floor[h.prim >= 2] = False
    assert np.all((rows[floor] >= 2) | (rows[floor] == -1)) and np.any(rows[floor] >= 2)
    scenes.close()
    accel.close()


def test_walk_scenes_follow_a_material_edit_on_the_same_geometry():
    """The rendered viewport keeps the accelerator and the Geometry object across material
    edits (core.accel.AcceleratorCache): a material that gains subsurface gets its walk
    scene, and the walks reach its surface (the furnace sphere keeps radiance 1)."""
    from kaustika.core.accel import AcceleratorCache
    scene = sss_furnace(weight=0.0, size=8)
    cache = AcceleratorCache()
    try:
        render(scene, RenderSettings().replace(algorithm="pt", max_depth=64, passes=2, seed=3), accelerators=cache)
        mats = scene.materials
        edited = Materials.from_rows([dict(name="furnace", base_color=(0, 0, 0), specular=0.0, emission=(1, 1, 1)),
                                      dict(name="wax", base_color=(1, 1, 1), specular=0.0, roughness=0.0,
                                           subsurface=1.0, subsurface_radius=(4.0, 4.0, 4.0), subsurface_scale=1.0)])
        assert mats.subsurface[1] == 0.0
        scene2 = Scene(geometry=scene.geometry, materials=edited, camera=scene.camera)
        img, stats = render(scene2, RenderSettings().replace(algorithm="pt", max_depth=64, passes=16, seed=3),
                            accelerators=cache)
        assert cache.builds == 1
        rgb = img[2:6, 2:6, :3].reshape(-1, 3)
        err = rgb.std(axis=0) / np.sqrt(len(rgb))
        assert np.all(np.abs(rgb.mean(axis=0) - 1.0) < 5 * err + 2e-3), (rgb.mean(axis=0), err)
    finally:
        cache.close()


def test_walk_scenes_are_kept_per_geometry_and_rebuilt_for_other_subsurface_materials():
    from kaustika.core import subsurface
    scene = sss_furnace(size=8)
    geo, mats = scene.geometry, scene.materials
    a = subsurface.walk_scenes(geo, mats)
    assert subsurface.walk_scenes(geo, Materials.from_rows([dict(name="furnace"), dict(name="wax", subsurface=0.5)])) is a
    assert a.handles[0] == 0 and a.handles[1] != 0
    both = Materials.from_rows([dict(name="furnace", subsurface=1.0), dict(name="wax", subsurface=1.0)])
    b = subsurface.walk_scenes(geo, both)
    assert b is not a and b.handles[0] != 0 and b.handles[1] != 0


def backlit_slab(size=12):
    """A 10 cm wax slab lit from above by a sphere lamp, seen from below against a grey
    floor's bounce light: what the camera sees of the slab is mostly light that crossed it."""
    from kaustika.core.scene import Lights
    geo = geometry([(box((-0.6, -0.6, -0.05), (0.6, 0.6, 0.05)), 1), (box((-3, -3, -1.0), (3, 3, -0.9)), 0)])
    mats = Materials.from_rows([dict(name="floor", base_color=(0.5, 0.5, 0.5), specular=0.0),
                                dict(name="wax", base_color=(0.9, 0.8, 0.6), specular=0.0, roughness=0.5,
                                     subsurface=1.0, subsurface_radius=(0.3, 0.2, 0.1), subsurface_scale=1.0)])
    lights = Lights.from_rows([dict(kind=0, position=(0.0, 0.0, 1.2), radius=0.1, intensity=(30.0,) * 3)])
    cam = Camera(to_world=look_at((0, -0.05, -0.85), (0, 0, 0), up=(0, 1, 0)), width=size, height=size,
                 frame=(-0.4, -0.4, 0.4, 0.4), clip_start=1e-3)
    return Scene(geometry=geo, materials=mats, lights=lights, camera=cam)


def test_photon_mappers_match_pt_on_a_backlit_wax_slab():
    """pm's and sppm's walking camera paths reach the slab's lit top (direct light and
    gathering, or the visible point's photons, at their exits), so they agree with pt where
    the slab drawn diffuse (bpt) shows almost nothing.  Compared in the channels' sum: blue,
    little of which crosses the slab, is mostly the floor's bounce light, where pm's density
    estimate blurs the slab's shadow (+12 % of a small share, 3.4 sigma, at 64 pm passes
    against 512 pt passes; red +1.3 %, green +0.6 %)."""
    scene = backlit_slab()
    totals = {}
    for alg, extra in (("pt", dict(passes=128)), ("pm", dict(passes=16, global_photons=20000, caustic_photons=0)),
                       ("sppm", dict(passes=32, photons_per_pass=20000))):
        img, stats = run(scene, algorithm=alg, seed=5, max_depth=16, **extra)
        assert not any("subsurface" in w for w in stats.warnings), stats.warnings
        totals[alg] = img[..., :3].sum(axis=2).reshape(-1)
    pt = totals["pt"]
    for alg in ("pm", "sppm"):
        x = totals[alg]
        err = np.sqrt(pt.var() / len(pt) + x.var() / len(x))
        assert abs(x.mean() - pt.mean()) < 4 * err + 0.04 * pt.mean(), (alg, x.mean(), pt.mean(), err)
    diffuse, _ = run(scene, algorithm="bpt", seed=5, passes=4)
    assert diffuse[..., :3].sum(axis=2).mean() < 0.25 * pt.mean()
