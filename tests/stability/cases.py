"""Hard-case scenes for the stability suite, generated as core arrays (no Blender).

Every builder returns a :class:`Case`: the scene, the settings it needs (on top of the
suite's per-algorithm defaults) and what is known exactly about its image:

* ``exact``: the value every pixel must converge to (a scalar, or an (H, W) image with
  NaN where nothing is asserted);
* ``bound``: an upper bound no pixel mean may exceed (energy conservation);
* ``lossless``: the case is a "glass furnace" -- black emitters of radiance 1 enclose
  lossless dielectrics, so every camera sample is exactly 1 or (truncated / trapped) 0.

The analytic values are worked out in each builder's docstring.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kaustika.core.scene import Camera, Geometry, Lights, Materials, Scene

from builders import box, cornell_scene, furnace_scene, geometry, look_at, quad

SUN, AREA, POINT, SPOT = 2, 3, 0, 1


@dataclass
class Case:
    name: str
    scene: Scene
    settings: dict = field(default_factory=dict)
    exact: object = None          # float or (H, W) array (NaN = not asserted)
    bound: float | None = None    # no pixel mean above this (energy)
    lossless: bool = False
    # A photon's flux never grows along its path (flat shading, no adjoint correction).
    flux_monotone: bool = True
    notes: str = ""


def _geo(parts, smooth_normals=None):
    g = geometry(parts)
    if smooth_normals is not None:
        g.normals = smooth_normals.astype(np.float32)
    return g


def ortho_down(centre_xy, half, z=5.0, size=8):
    m = np.eye(4)
    m[:3, 3] = (centre_xy[0], centre_xy[1], z)
    return Camera(kind="ORTHO", to_world=m, frame=(-half, -half, half, half), width=size, height=size,
                  filter_width=0.0)


def furnace_terms(albedo: float, terms: int) -> float:
    """sum_{k=0}^{terms-1} a^k."""
    return float(sum(albedo ** k for k in range(terms)))


# --------------------------------------------------------------------------- scale

SCALES = (1e-3, 1.0, 1e3, 1e4)


def cornell(scale: float, size: int = 10) -> Case:
    """The Cornell box at another unit scale: radiance is scale-free (area light radiance
    fixed), so the image must be the same at every scale."""
    return Case(f"cornell_scale_{scale:g}", cornell_scene(scale=scale, size=size),
                bound=20.0 / (np.pi * 0.04) / (1 - 0.73))


# --------------------------------------------------------------------------- furnace

FURNACE_ALBEDOS = (0.0, 0.5, 0.99, 1.0)


def furnace(albedo: float, max_depth: int = 6, size: int = 6, scale: float = 1.0) -> Case:
    """Closed box, emission 1, diffuse albedo a: with D bounces (Cycles' counting) a camera
    path sees sum_{k=0}^{D+1} a^k (emission at the camera hit plus D + 1 scattered
    orders)."""
    value = furnace_terms(albedo, max_depth + 2)
    return Case(f"furnace_a{albedo:g}_d{max_depth}", furnace_scene(albedo, size=size, scale=scale),
                settings=dict(max_depth=max_depth, rr_depth=max_depth + 1), exact=value, bound=value)


# --------------------------------------------------------------------------- grazing

def plane_under_sun(cos_theta: float, albedo: float = 0.8, size: int = 8) -> Case:
    """A large diffuse plane under a delta sun of irradiance 3 at incidence cos_theta,
    seen from straight above: L = a/pi * 3 * cos_theta everywhere (the grazing light)."""
    big = 50.0
    geo = geometry([(quad((-big, -big, 0), (2 * big, 0, 0), (0, 2 * big, 0)), 0)])
    mats = Materials.from_rows([dict(base_color=(albedo,) * 3, specular=0.0)])
    sin = np.sqrt(max(0.0, 1 - cos_theta ** 2))
    lights = Lights.from_rows([dict(kind=SUN, direction=(sin, 0.0, -cos_theta), intensity=(3.0,) * 3)])
    return Case(f"sun_grazing_cos{cos_theta:g}", Scene(geometry=geo, materials=mats, lights=lights,
                                                      camera=ortho_down((0, 0), 1.0, size=size)),
                exact=albedo / np.pi * 3.0 * cos_theta, bound=albedo / np.pi * 3.0 * cos_theta)


def grazing_view(height: float = 1e-3, size: int = 8) -> Case:
    """A camera a hair above a lit plane, looking along it (view rays meet the plane at
    cos ~ 1e-3..1e-1): the plane under an overhead sun reads a/pi * E wherever it is seen,
    the black sky 0; pixels straddling the horizon are not asserted."""
    big = 1e3
    geo = geometry([(quad((-big, -big, 0), (2 * big, 0, 0), (0, 2 * big, 0)), 0)])
    mats = Materials.from_rows([dict(base_color=(0.5,) * 3, specular=0.0)])
    lights = Lights.from_rows([dict(kind=SUN, direction=(0, 0, -1.0), intensity=(2.0,) * 3)])
    eye = np.array([0.0, 0.0, height])
    cam = Camera(to_world=look_at(eye, eye + np.array([0.0, 1.0, -0.05])), frame=(-0.1, -0.1, 0.1, 0.1),
                 width=size, height=size, filter_width=0.0, clip_start=1e-6)
    # The horizon (direction parallel to the plane) is 0.05 above the image centre on the
    # z = -1 plane: rows above it see sky, rows below it the plane.
    value = 0.5 / np.pi * 2.0
    exact = np.full((size, size), np.nan)
    row_y = 0.1 - (np.arange(size) + np.array([[0.0], [1.0]])) * 0.2 / size   # top / bottom of each row
    horizon = 0.05
    exact[(row_y[1] > horizon + 1e-9), :] = 0.0            # whole row above the horizon: sky
    exact[(row_y[0] < horizon - 0.03), :] = value          # well below: plane (rays reach it)
    return Case(f"grazing_view_h{height:g}", Scene(geometry=geo, materials=mats, lights=lights, camera=cam),
                exact=exact, bound=value)


def area_light_touching_plane(size: int = 8) -> Case:
    """An area light standing vertically on a floor (its lower edge on the floor, emitting
    sideways, grazing it).  Finite, non-negative, and below the light's radiance scaled by
    the largest irradiance a diffuse floor can get (pi L): L_floor <= a L."""
    big = 5.0
    geo = geometry([(quad((-big, -big, 0), (2 * big, 0, 0), (0, 2 * big, 0)), 0)])
    mats = Materials.from_rows([dict(base_color=(0.8,) * 3, specular=0.0)])
    L = 10.0
    lights = Lights.from_rows([dict(kind=AREA, position=(0, 0, 0.5), direction=(1, 0, 0),
                                    axis_u=(0, 0.5, 0), axis_v=(0, 0, 0.5), intensity=(L,) * 3)])
    return Case("area_light_grazing_floor", Scene(geometry=geo, materials=mats, lights=lights,
                                                  camera=ortho_down((1.0, 0), 1.0, size=size)),
                bound=0.8 * L * 0.5)   # the light fills at most half the hemisphere: E <= pi L / 2


# --------------------------------------------------------------------------- geometry

def _cornell_plus(extra_parts, name, size=10, flip_walls=False):
    base = cornell_scene(size=size)
    geo = base.geometry
    v = geo.vertices
    if flip_walls:
        v = v[:, ::-1].copy()
    ex = geometry(extra_parts) if extra_parts else None
    if ex is not None:
        v = np.concatenate([v, ex.vertices])
        n_ex = ex.normals
        mat = np.concatenate([geo.material, ex.material])
    else:
        n_ex = np.zeros((0, 3, 3), np.float32)
        mat = geo.material
    normals = np.concatenate([geo.normals if not flip_walls else -geo.normals, n_ex])
    base.geometry = Geometry(vertices=v.astype(np.float32), normals=normals.astype(np.float32),
                             uvs=np.zeros((len(v), 3, 2), np.float32), material=mat.astype(np.int32))
    return Case(name, base, bound=20.0 / (np.pi * 0.04) / (1 - 0.73))


def degenerate_triangles() -> Case:
    """Zero-area (repeated vertex, collinear) and sliver (1e-9 wide) triangles inside the
    Cornell box, including an emissive zero-area one; their normals are NaN-free zeros."""
    p = np.array([0.3, 0.4, 0.2])
    tris = [
        (p, p, p),                                              # a point
        (p, p + (0.2, 0, 0), p + (0.4, 0, 0)),                  # collinear
        (p, p + (0.3, 0.0, 0.3), p + (0.3, 1e-9, 0.3)),         # sliver, 1e-9 wide
        (p + (0, 0.1, 0), p + (0.2, 0.1, 0.5), p + (0.2, 0.1 + 1e-12, 0.5)),
    ]
    case = _cornell_plus([(tris, 0), ([(p, p, p + (0.1, 0, 0))], 3)], "degenerate_triangles")
    m = case.scene.materials
    case.scene.materials = Materials.from_rows(
        [dict(name=m.names[i], base_color=tuple(m.base_color[i]), specular=0.0) for i in range(m.count)] +
        [dict(name="zero_area_emitter", base_color=(0, 0, 0), specular=0.0, emission=(100.0,) * 3)])
    return case


def duplicated_and_coplanar() -> Case:
    """The floor twice (identical triangles) and a coplanar overlapping quad of another
    material on the back wall: z-fighting must not leak light or NaN."""
    dup = quad((0, 0, 0), (1, 0, 0), (0, 1, 0))
    coplanar = quad((0.2, 1.0, 0.2), (0.5, 0, 0), (0, 0, 0.5))
    return _cornell_plus([(dup, 0), (coplanar, 1), (coplanar[::-1], 2)], "duplicated_coplanar_faces")


def inverted_normals() -> Case:
    """Every triangle wound the other way and every shading normal flipped: two-sided
    diffuse surfaces must render the same image."""
    return _cornell_plus([], "inverted_normals", flip_walls=True)


def open_mesh(size: int = 10) -> Case:
    """A box with no ceiling and no front wall under a sun: light enters and leaves;
    single-sided surfaces seen from behind."""
    parts = [
        (quad((0, 0, 0), (1, 0, 0), (0, 1, 0)), 0),
        (quad((0, 1, 0), (1, 0, 0), (0, 0, 1)), 0),
        (quad((0, 0, 0), (0, 0, 1), (0, 1, 0)), 0),
    ]
    mats = Materials.from_rows([dict(base_color=(0.7,) * 3, specular=0.0)])
    lights = Lights.from_rows([dict(kind=SUN, direction=(0.3, 0.4, -0.866), intensity=(2.0,) * 3)])
    cam = Camera(to_world=look_at((0.5, -1.5, 0.8), (0.5, 0.5, 0.3)), frame=(-0.6, -0.6, 0.6, 0.6),
                 width=size, height=size)
    # Three walls under a sun of 2: at most a/pi * 2 direct + the same again per bounce.
    return Case("open_mesh", Scene(geometry=geometry(parts), materials=mats, lights=lights, camera=cam),
                bound=0.7 / np.pi * 2.0 / (1 - 0.7))


def icosphere(level: int = 0, radius: float = 1.0, centre=(0, 0, 0)):
    """Triangles of an icosphere and per-corner smooth normals (the vertex directions)."""
    t = (1 + 5 ** 0.5) / 2
    v = np.array([(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
                  (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)], float)
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2), (10, 7, 6),
         (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10),
         (8, 6, 7), (9, 8, 1)]
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    tris = v[np.array(f)]
    for _ in range(level):
        a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
        ab, bc, ca = [(x + y) / np.linalg.norm(x + y, axis=1, keepdims=True) for x, y in ((a, b), (b, c), (c, a))]
        tris = np.concatenate([np.stack(s, 1) for s in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    normals = tris.copy()
    return tris * radius + np.asarray(centre, float), normals


def smooth_sphere_in_furnace(albedo: float = 1.0, glass: bool = False, size: int = 8) -> Case:
    """A 20-triangle sphere with smooth (vertex) normals inside a black box of emission 1.
    Shading normals differ from the geometric ones by up to ~37 degrees.  A diffuse white
    sphere reflects the uniform radiance 1 at most (a one-sample MC of a BSDF whose
    cosine is taken from the shading normal may exceed it per sample, not on average by
    more than the shading-normal error); glass passes it on."""
    tris, normals = icosphere(0, 0.5)
    room = box((-2, -2, -2), (2, 2, 2))
    parts = [(room, 0), (list(tris), 1)]
    room_n = geometry([(room, 0)]).normals
    smooth = np.concatenate([room_n, normals.astype(np.float32)])
    mats = Materials.from_rows([
        dict(name="emitter", base_color=(0, 0, 0), specular=0.0, emission=(1, 1, 1)),
        dict(name="sphere", base_color=(albedo,) * 3, specular=0.0, transmission=1.0 if glass else 0.0,
             roughness=0.0 if glass else 0.5, ior=1.5),
    ])
    cam = Camera(to_world=look_at((0, -1.8, 0.0), (0, 0, 0)), frame=(-0.3, -0.3, 0.3, 0.3), width=size,
                 height=size, clip_start=1e-3)
    name = f"smooth_sphere_{'glass' if glass else f'diffuse{albedo:g}'}"
    return Case(name, Scene(geometry=_geo(parts, smooth), materials=mats, camera=cam),
                settings=dict(max_depth=8), bound=1.0 if glass else furnace_terms(albedo, 10),
                flux_monotone=False)


# --------------------------------------------------------------------------- lights

def bright_and_dim(size: int = 10) -> Case:
    """Two emissive quads on the back of the Cornell box, radiance 1e4 and 1e-2 (1e6
    ratio), black so they reflect nothing: a pixel wholly inside the dim one reads 1e-2
    exactly (emission seen by the camera has MIS weight 1)."""
    case = cornell_scene(size=size)
    s = case
    geo = s.geometry
    bright = quad((0.05, 0.99, 0.6), (0.3, 0, 0), (0, 0, 0.3))
    dim = quad((0.35, 0.99, 0.05), (0.5, 0, 0), (0, 0, 0.5))
    ex = geometry([(bright, 3), (dim, 4)])
    s.geometry = Geometry(vertices=np.concatenate([geo.vertices, ex.vertices]),
                          normals=np.concatenate([geo.normals, ex.normals]),
                          uvs=np.zeros((geo.count + ex.count, 3, 2), np.float32),
                          material=np.concatenate([geo.material, ex.material]).astype(np.int32))
    m = s.materials
    s.materials = Materials.from_rows(
        [dict(name=m.names[i], base_color=tuple(m.base_color[i]), specular=0.0) for i in range(m.count)] +
        [dict(name="bright", base_color=(0, 0, 0), specular=0.0, emission=(1e4,) * 3),
         dict(name="dim", base_color=(0, 0, 0), specular=0.0, emission=(1e-2,) * 3)])
    s.lights = Lights()          # the emissive quads are the only lights
    return Case("bright_and_dim_1e6", s, bound=1e4 / (1 - 0.73))


def zero_emitters() -> list[Case]:
    """An area light of zero size, a lamp of zero power, an emissive triangle of zero area,
    no lights at all: black images (and no NaN from 0/0)."""
    out = []
    for name, rows in [
        ("area_light_zero_size", [dict(kind=AREA, position=(0.5, 0.5, 0.98), direction=(0, 0, -1),
                                       axis_u=(0, 0, 0), axis_v=(0, 0, 0), intensity=(100.0,) * 3)]),
        ("lamp_zero_power", [dict(kind=POINT, position=(0.5, 0.5, 0.9), intensity=(0.0,) * 3),
                             dict(kind=AREA, position=(0.5, 0.5, 0.98), direction=(0, 0, -1),
                                  intensity=(0.0,) * 3)]),
        ("no_lights", []),
    ]:
        s = cornell_scene(size=8)
        s.lights = Lights.from_rows(rows) if rows else Lights()
        out.append(Case(name, s, exact=0.0, bound=0.0))
    return out


def point_light_on_surface(size: int = 8) -> Case:
    """A point light exactly on the back wall and another on the box's edge (distance 0
    to the surfaces they sit on, cos 0 at the wall): finite, non-negative."""
    s = cornell_scene(size=size)
    s.lights = Lights.from_rows([dict(kind=POINT, position=(0.5, 1.0, 0.5), intensity=(1.0,) * 3),
                                 dict(kind=POINT, position=(0.0, 1.0, 0.0), intensity=(1.0,) * 3)])
    return Case("point_light_on_surface", s)


def soft_falloff_lamps_at_every_distance(size: int = 8) -> Case:
    """Soft Falloff lamps (core.lights: a disk facing the receiver) at every distance from the
    surfaces: centred on the back wall (receivers at distance 0 and inside the radius), a
    radius larger than the box (every surface inside it), a 1e-6 m radius on the floor's
    corner, a spot straddling the left wall, one 10 km above the closed box (its photons all
    end on the ceiling's outside): finite, non-negative."""
    s = cornell_scene(size=size)
    s.lights = Lights.from_rows([
        dict(kind=POINT, position=(0.5, 1.0, 0.5), radius=0.2, intensity=(1.0,) * 3),
        dict(kind=POINT, position=(0.4, 0.5, 0.6), radius=3.0, intensity=(1.0,) * 3),
        dict(kind=POINT, position=(0.0, 0.0, 0.0), radius=1e-6, intensity=(1.0,) * 3),
        dict(kind=SPOT, position=(0.02, 0.5, 0.5), direction=(1.0, 0.0, 0.0), radius=0.3, spot_half_angle=1.0,
             spot_blend=0.5, intensity=(1.0,) * 3),
        dict(kind=POINT, position=(0.5, 0.5, 1e4), radius=0.5, intensity=(1.0,) * 3)])
    return Case("soft_falloff_lamps_at_every_distance", s)


def no_geometry(size: int = 6) -> list[Case]:
    """No triangles: a world of radiance 0.25 is seen as 0.25 by every pixel; with a point
    light only, black."""
    cam = Camera(width=size, height=size)
    world = Scene(camera=cam, world_radiance=np.array([0.25, 0.25, 0.25]))
    lamp = Scene(camera=Camera(width=size, height=size),
                 lights=Lights.from_rows([dict(kind=POINT, position=(0, 0, -2), intensity=(5.0,) * 3)]))
    return [Case("no_geometry_world", world, exact=0.25, bound=0.25),
            Case("no_geometry_point_light", lamp, exact=0.0, bound=0.0)]


# --------------------------------------------------------------------------- dielectrics

def _glass_room(objects, cam, name, max_depth=64, size=None, exact=1.0, extra_mats=()):
    """Black room (emission 1) around ``objects``: list of (triangles, material row)."""
    room = box((-3, -3, -3), (3, 3, 3))
    rows = [dict(name="room", base_color=(0, 0, 0), specular=0.0, emission=(1, 1, 1))]
    parts = [(room, 0)]
    for tris, row in objects:
        rows.append(row)
        parts.append((tris, len(rows) - 1))
    scene = Scene(geometry=geometry(parts), materials=Materials.from_rows(rows), camera=cam)
    return Case(name, scene, settings=dict(max_depth=max_depth, rr_depth=max_depth + 1), exact=exact,
                bound=1.0, lossless=True)


def glass(ior=1.5, name=None):
    return dict(name=f"glass{ior:g}", base_color=(1, 1, 1), transmission=1.0, roughness=0.0, ior=ior)


def _outside_cam(size=8):
    return Camera(to_world=look_at((1.3, -2.2, 0.9), (0, 0, 0)), frame=(-0.35, -0.35, 0.35, 0.35),
                  width=size, height=size)


def glass_furnace_cases(size: int = 8) -> list[Case]:
    """Lossless dielectrics in a uniform black emitter of radiance 1: the radiance is 1 in
    every direction (no eta^2 factor, as Cycles), so every camera sample is exactly 1 unless
    the path is cut at max_depth (64 here: 50+ bounces through glass).  Seen from outside a
    cube a ray cannot be trapped by total internal reflection (refraction leaves it with a
    normal component above cos(theta_c), which mirror bounces keep)."""
    cube = box((-1, -1, -1), (1, 1, 1))
    inner = box((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5))
    emitter_row = dict(name="inner_emitter", base_color=(0, 0, 0), specular=0.0, emission=(1, 1, 1))
    return [
        _glass_room([(cube, glass(1.5))], _outside_cam(size), "glass_cube_ior1.5"),
        _glass_room([(cube, glass(1.0))], _outside_cam(size), "glass_cube_ior1.0"),
        _glass_room([(cube, glass(1.33)), (inner, glass(1.5))], _outside_cam(size), "nested_dielectrics"),
        _glass_room([(cube, glass(1.5)), (inner, emitter_row)], _outside_cam(size), "light_inside_glass"),
    ]


def camera_inside_glass(size: int = 8, ior: float = 1.5) -> Case:
    """The camera at the centre of a glass cube (ior 1.5) in the black emitter: a direction
    d escapes iff max_i |d_i| > cos(theta_c) = sqrt(1 - 1/eta^2) (the first face it meets
    is the one of its largest component; mirror bounces keep |d_i|), else total internal
    reflection traps it forever and it reads 0.  Per pixel: the fraction of its (box
    filtered) directions that escape."""
    cube = box((-1, -1, -1), (1, 1, 1))
    target = np.array([1.0, 1.0, 0.55])
    cam = Camera(to_world=look_at((0, 0, 0), target), frame=(-0.45, -0.45, 0.45, 0.45), width=size, height=size,
                 filter_width=0.0, clip_start=1e-4)
    # Exact escaping fraction per pixel, 16 x 16 sub-samples.
    ss = 16
    off = (np.arange(ss) + 0.5) / ss
    px = (np.arange(size)[:, None] + off[None]).ravel() / size
    sx = -0.45 + px * 0.9
    sy = 0.45 - px * 0.9
    X, Y = np.meshgrid(sx, sy)
    local = np.stack([X, Y, -np.ones_like(X)], -1)
    local /= np.linalg.norm(local, axis=-1, keepdims=True)
    world = local @ cam.to_world[:3, :3].T
    cos_c = np.sqrt(1 - 1 / ior ** 2)
    escape = (np.max(np.abs(world), axis=-1) > cos_c).astype(float)
    exact = escape.reshape(size, ss, size, ss).mean(axis=(1, 3))
    # Only pixels wholly trapped (0) or wholly escaping (1) are asserted: a few samples of
    # a straddling pixel carry no usable variance estimate.
    exact = np.where((exact == 0.0) | (exact == 1.0), exact, np.nan)
    case = _glass_room([(cube, glass(ior))], cam, "camera_inside_glass_tir", exact=exact)
    return case


# --------------------------------------------------------------------------- long paths

def long_paths() -> list[Case]:
    """50+ bounces: the albedo-0.99 furnace with 60 bounces and no roulette before them
    (L = sum_{k=0}^{61} 0.99^k = 46.4), and a white one with 52 (L = 54)."""
    cases = [furnace(0.99, max_depth=60, size=4), furnace(1.0, max_depth=52, size=4)]
    for c in cases:
        c.settings.update(passes=4, global_photons=2_000, photons_per_pass=2_000)
    return cases


# --------------------------------------------------------------------------- photon budgets

def photon_extremes() -> list[Case]:
    """The Cornell box with 1 photon per map, and search radii at the float floor (the
    smallest subnormal, 5e-324) and huge (1e30): finite, non-negative, within the bound.
    (1e7 photons: :func:`photons_1e7`, a test of its own.)"""
    out = []
    for name, st in [("photons_1", dict(global_photons=1, caustic_photons=1, photons_per_pass=1)),
                     ("radius_float_floor", dict(max_radius=5e-324, initial_radius=5e-324)),
                     ("radius_huge", dict(max_radius=1e30, initial_radius=1e30))]:
        c = cornell(1.0, size=8)
        c.name, c.settings = name, st
        out.append(c)
    return out


def photons_1e7(size: int = 8) -> Case:
    """The other end of the photon budget: 1e7 global photons in one pass (``pm`` only --
    tracing them takes ~15 s here, too slow for every algorithm).  The albedo-0.5 furnace
    with one bounce (photon_max_depth 0 by the suite's depth rule: photons stored at their
    first hit): L = 1 + 0.5 + 0.25 = 1.75.  No caustic map (nothing specular); the
    precomputed radiance is off (k-NN at 1/4 of ~4e6 stored photons would add a minute)."""
    case = furnace(0.5, max_depth=1, size=size)
    case.name = "photons_1e7"
    case.settings.update(passes=1, global_photons=10 ** 7, caustic_photons=0, samples_per_pass=16,
                         precompute_radiance=False)
    return case


# --------------------------------------------------------------------------- everything

def all_cases() -> list[Case]:
    cases = [furnace(a) for a in FURNACE_ALBEDOS]   # Cornell at SCALES: test_scale_invariance
    cases += [plane_under_sun(c) for c in (1.0, 1e-2, 1e-4)]
    cases += [grazing_view(), area_light_touching_plane()]
    cases += [degenerate_triangles(), duplicated_and_coplanar(), inverted_normals(), open_mesh()]
    cases += [smooth_sphere_in_furnace(1.0), smooth_sphere_in_furnace(glass=True)]
    cases += [bright_and_dim()]
    cases += zero_emitters() + no_geometry() + [point_light_on_surface(), soft_falloff_lamps_at_every_distance()]
    cases += glass_furnace_cases() + [camera_inside_glass()]
    cases += long_paths()
    cases += photon_extremes()
    return cases


def cases_by_name() -> dict:
    return {c.name: c for c in all_cases()}
