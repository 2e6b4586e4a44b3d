"""Aimed caustic photons (core.projection) give the same caustic map as unaimed ones.

For each kind of emitter, photons traced caustic-only with and without aiming deposit
flux on the floor; the flux per floor cell must agree within the two estimates' standard
errors (each caustic-only photon stores at most once, so a cell's estimate is a sum of
independent per-photon terms and its variance is estimated from the same photons)."""
import numpy as np
import pytest

from kaustika.core.integrators.common import RenderContext
from kaustika.core.photons import emit, trace_photons
from kaustika.core.projection import SpecularTargets
from kaustika.core.render import RenderStats
from kaustika.core.scene import AREA_ELLIPSE, Camera, Lights, Materials, Scene
from kaustika.core.textures import Texture

from builders import box, geometry, quad

CELLS = 4          # floor cells per side over [-1, 1]^2


def glass_scene(light_rows, world=None, emissive_triangle=False):
    """A floor, a glass box and a chrome box apart from each other (two targets)."""
    parts = [(quad((-3, -3, 0), (6, 0, 0), (0, 6, 0)), 0),
             (box((-0.5, -0.3, 0.4), (-0.1, 0.1, 0.8)), 1),
             (box((0.3, -0.2, 0.3), (0.6, 0.1, 0.6)), 2)]
    mats = [dict(name="floor", base_color=(0.8, 0.8, 0.8), specular=0.0),
            dict(name="glass", base_color=(1, 1, 1), transmission=1.0, roughness=0.0, ior=1.5),
            dict(name="chrome", base_color=(0.9, 0.9, 0.9), metallic=1.0, roughness=0.0)]
    if emissive_triangle:
        parts.append((quad((-0.4, -0.4, 2.0), (0.8, 0, 0), (0, 0.8, 0)), 3))
        mats.append(dict(name="glow", base_color=(0, 0, 0), emission=(3.0, 3.0, 3.0)))
    scene = Scene(geometry=geometry(parts), materials=Materials.from_rows(mats),
                  lights=Lights.from_rows(light_rows), camera=Camera(width=4, height=4))
    if world is not None:
        scene.world_radiance = np.asarray(world[0], float)
        scene.world_texture = world[1]
    return scene


def _env():
    h, w = 16, 32
    img = np.full((h, w, 3), 0.2, np.float32)
    img[2:5, 10:14] = 40.0          # a bright patch high in the sky
    return Texture(img)


CASES = {
    "point": dict(rows=[dict(kind=0, position=(0.1, 0.2, 1.8), intensity=(5.0,) * 3)]),
    "sphere_point": dict(rows=[dict(kind=0, position=(0.1, 0.2, 1.8), radius=0.2, intensity=(5.0,) * 3,
                                    soft_falloff=False)]),
    # Blender's Soft Falloff (its default): lines passing within the radius of the centre.
    "soft_point": dict(rows=[dict(kind=0, position=(0.1, 0.2, 1.8), radius=0.2, intensity=(5.0,) * 3)]),
    "soft_spot": dict(rows=[dict(kind=1, position=(0.0, 0.0, 1.8), direction=(0, 0, -1), spot_half_angle=0.9,
                                 spot_blend=0.3, radius=0.15, intensity=(8.0,) * 3)]),
    "spot": dict(rows=[dict(kind=1, position=(0.0, 0.0, 1.8), direction=(0, 0, -1), spot_half_angle=0.5,
                            spot_blend=0.3, intensity=(8.0,) * 3)]),
    "area_disk": dict(rows=[dict(kind=3, position=(0.0, 0.3, 1.6), direction=(0, 0, -1), shape=AREA_ELLIPSE,
                                 axis_u=(0.3, 0, 0), axis_v=(0, 0.2, 0), intensity=(4.0,) * 3)]),
    "sun_angle": dict(rows=[dict(kind=2, direction=(0.3, 0.2, -1.0), sun_angle=0.2, intensity=(3.0,) * 3)]),
    "emissive_triangles": dict(rows=[], emissive_triangle=True),
    "hdr_world": dict(rows=[], world=True),
}


def caustic_cells(ctx, n, seed, aim, batch=1 << 16):
    """Per floor cell: flux sum and its estimated variance from n caustic-only photons."""
    rng = np.random.default_rng(seed)
    total = np.zeros((CELLS * CELLS, 3))
    square = np.zeros((CELLS * CELLS, 3))
    for lo in range(0, n, batch):
        m = min(batch, n - lo)
        o, d, flux = emit(ctx.lights, m, rng, n_total=n, aim=aim)
        _, caustic = trace_photons(ctx, o, d, flux, rng, 8, caustic_only=True)
        p = caustic.position.astype(np.float64)
        on_floor = (np.abs(p[:, 2]) < 1e-3) & np.all(np.abs(p[:, :2]) < 1.0, axis=1)
        cell = np.floor((p[on_floor, :2] + 1.0) / 2.0 * CELLS).astype(int)
        idx = cell[:, 1] * CELLS + cell[:, 0]
        f = caustic.flux[on_floor].astype(np.float64)
        np.add.at(total, idx, f)
        np.add.at(square, idx, f * f)
    # Var(sum of n iid terms) = n Var(x) ~ sum x^2 - (sum x)^2 / n.
    return total, np.maximum(square - total ** 2 / n, 0.0)


@pytest.mark.parametrize("name", list(CASES))
def test_aimed_caustic_photons_match_unaimed(name):
    case = CASES[name]
    world = (np.full(3, 0.5), _env()) if case.get("world") else None
    scene = glass_scene(case["rows"], world=world, emissive_triangle=case.get("emissive_triangle", False))
    ctx = RenderContext(scene, RenderStats())
    targets = SpecularTargets.from_scene(scene)
    assert targets.count == 2, "the glass and the chrome box are separate surfaces"
    n_plain, n_aimed = 1_000_000, 100_000
    plain, var_plain = caustic_cells(ctx, n_plain, 1, aim=None)
    aimed, var_aimed = caustic_cells(ctx, n_aimed, 2, aim=targets)
    assert plain.sum() > 0 and np.all(np.isfinite(aimed))
    z = (aimed - plain) / np.sqrt(var_plain + var_aimed + 1e-30)
    # 48 comparisons (16 cells x 3 channels): |z| < 4.5 holds for all with probability > 99.9%.
    worst = np.unravel_index(np.argmax(np.abs(z)), z.shape)
    assert np.all(np.abs(z) < 4.5), f"cell {worst}: aimed {aimed[worst]:.4g} vs {plain[worst]:.4g}, z = {z[worst]:.2f}"
    # The total over the cells is the sharpest check (a few per cent here).
    z_total = (aimed.sum() - plain.sum()) / np.sqrt(var_plain.sum() + var_aimed.sum())
    assert abs(z_total) < 4.0, f"total caustic flux: aimed {aimed.sum():.5g} vs {plain.sum():.5g}, z = {z_total:.2f}"
    # Aiming is the point: per photon traced, the estimate is tighter.
    assert var_aimed.sum() * n_aimed < var_plain.sum() * n_plain, (var_aimed.sum(), var_plain.sum())


def test_targets_merge_many_components():
    """Hundreds of separate glass beads are bounded by at most MAX_TARGETS spheres."""
    from kaustika.core.projection import MAX_TARGETS
    rng = np.random.default_rng(0)
    parts = [(quad((-3, -3, 0), (6, 0, 0), (0, 6, 0)), 0)]
    for c in rng.uniform(-1, 1, (300, 3)) + (0, 0, 1.5):
        parts.append((box(c - 0.01, c + 0.01), 1))
    mats = Materials.from_rows([dict(name="floor"), dict(name="glass", transmission=1.0, roughness=0.0)])
    scene = Scene(geometry=geometry(parts), materials=mats, lights=Lights.from_rows([]), camera=Camera())
    targets = SpecularTargets.from_scene(scene)
    assert 1 < targets.count <= MAX_TARGETS
    # Every bead's vertices lie inside some sphere.
    v = scene.geometry.vertices[scene.geometry.material == 1].reshape(-1, 3)
    inside = np.linalg.norm(v[:, None, :] - targets.centre[None], axis=2) <= targets.radius[None]
    assert inside.any(axis=1).all()


@pytest.mark.parametrize("count", [5, 300])
def test_instanced_beads_are_enclosed_without_placing_them(count):
    """Glass beads as instances of one box (rotated, scaled, one mirrored): every placed
    vertex lies inside some target sphere, one sphere per bead while they fit in
    MAX_TARGETS, grid cells' enclosing spheres beyond."""
    from kaustika.core.projection import MAX_TARGETS
    from kaustika.core.scene import Geometry, Instances
    rng = np.random.default_rng(1)
    floor = geometry([(quad((-3, -3, 0), (6, 0, 0), (0, 6, 0)), 0)])
    bead = geometry([(box((-0.01, -0.01, -0.01), (0.01, 0.01, 0.01)), 1)])
    placements = []
    for k, c in enumerate(rng.uniform(-1, 1, (count, 3)) + (0, 0, 1.5)):
        m = np.eye(4)
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        m[:3, :3] = q @ np.diag(rng.uniform(0.5, 3.0, 3) * (-1.0 if k == 1 else 1.0))
        m[:3, 3] = c
        placements.append((m, 0))
    geo = Geometry(vertices=floor.vertices, normals=floor.normals, uvs=floor.uvs, material=floor.material,
                   instances=Instances.of_meshes([dict(vertices=bead.vertices, normals=bead.normals, uvs=bead.uvs,
                                                       material=bead.material)], [placements], first_row=2))
    mats = Materials.from_rows([dict(name="floor"), dict(name="glass", transmission=1.0, roughness=0.0)])
    scene = Scene(geometry=geo, materials=mats, lights=Lights.from_rows([]), camera=Camera())
    targets = SpecularTargets.from_scene(scene)
    assert targets.count == (count if count <= MAX_TARGETS else targets.count) and targets.count <= MAX_TARGETS
    flat = scene.geometry.flattened()
    v = flat.vertices[flat.material == 1].reshape(-1, 3).astype(np.float64)
    inside = np.linalg.norm(v[:, None, :] - targets.centre[None], axis=2) <= targets.radius[None]
    assert inside.any(axis=1).all()
