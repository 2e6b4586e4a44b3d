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


MIRROR = dict(light=(0.0, 0.0, 0.5), intensity=5.0, mirror_x=0.5, mirror_y=(-2.0, 2.0), mirror_z=(0.0, 1.5),
              albedo=0.5, view=(-1.3, -0.9, 0.3, 0.9))


def mirror_caustic_scene(size=32, params=MIRROR, pinhole=False, floor=(-20.0, -20.0, 20.0)):
    """A point light (radius 0) over a diffuse floor beside a flat vertical mirror at
    x = mirror_x, seen from above by an orthographic camera.  The view stops 0.2 short of
    the mirror: a gather disc within its radius of the wall is cut by it (boundary bias,
    which falls only as R ~ N^-(1-alpha)/2), a separate matter from the caustic."""
    m = params
    mx = m["mirror_x"]
    y0, y1 = m["mirror_y"]
    z0, z1 = m["mirror_z"]
    fx0, fy0, fy1 = floor      # the floor: x from fx0 up to the mirror, y from fy0 to fy1
    parts = [
        (quad((fx0, fy0, 0), (mx - fx0, 0, 0), (0, fy1 - fy0, 0)), 0),
        (quad((mx, y0, z0), (0, 0, z1 - z0), (0, y1 - y0, 0)), 1),                 # mirror, normal -x
    ]
    mats = Materials.from_rows([
        dict(name="floor", base_color=(m["albedo"],) * 3, specular=0.0),
        dict(name="mirror", base_color=(1.0, 1.0, 1.0), metallic=1.0, roughness=0.0),
    ])
    lights = Lights.from_rows([dict(kind=0, position=m["light"], intensity=(m["intensity"],) * 3)])
    x0, yv0, x1, yv1 = m["view"]
    to_world = np.eye(4)
    to_world[:3, 3] = (0.5 * (x0 + x1), 0.5 * (yv0 + yv1), 3.0)
    half_w, half_h = 0.5 * (x1 - x0), 0.5 * (yv1 - yv0)
    height = to_world[2, 3]
    # A pinhole camera straight above sees the same floor rectangle (frame scaled to z = -1).
    scale = 1.0 / height if pinhole else 1.0
    cam = Camera(kind="PERSP" if pinhole else "ORTHO", to_world=to_world,
                 frame=(-half_w * scale, -half_h * scale, half_w * scale, half_h * scale),
                 width=size, height=int(round(size * half_h / half_w)), filter_width=0.0)
    return Scene(geometry=geometry(parts), materials=mats, lights=lights, camera=cam)


def mirror_floor_radiance(X, Y, params=MIRROR):
    """Exact floor radiance at floor points (X, Y): direct light plus the light's mirror
    image where the segment from the point to the image crosses the mirror rectangle."""
    m = params
    lx, ly, lz = m["light"]
    intensity = m["intensity"]

    def irradiance(sx):
        d2 = (X - sx) ** 2 + (Y - ly) ** 2 + lz ** 2
        return intensity * lz / d2 ** 1.5

    mx = m["mirror_x"]
    image_x = 2 * mx - lx
    t = (mx - X) / (image_x - X)
    yc = Y + t * (ly - Y)
    zc = t * lz
    seen = (t > 0) & (t < 1) & (yc > m["mirror_y"][0]) & (yc < m["mirror_y"][1]) & \
           (zc > m["mirror_z"][0]) & (zc < m["mirror_z"][1]) & (X < mx)
    E = irradiance(lx) + np.where(seen, irradiance(image_x), 0.0)
    return m["albedo"] / np.pi * E


def mirror_caustic_exact(scene, params=MIRROR, ss=4):
    """The exact floor image, box-filtered over each pixel with ss x ss sub-samples."""
    cam = scene.camera
    c = cam.to_world[:3, 3]
    k = c[2] if cam.kind == "PERSP" else 1.0    # looking straight down: floor = frame x height
    fx0, fy0, fx1, fy1 = (f * k for f in cam.frame)
    off = (np.arange(ss) + 0.5) / ss
    px = (np.arange(cam.width)[:, None] + off[None]).ravel() / cam.width
    py = (np.arange(cam.height)[:, None] + off[None]).ravel() / cam.height
    X = c[0] + fx0 + px[None, :] * (fx1 - fx0)
    Y = c[1] + fy1 - py[:, None] * (fy1 - fy0)
    X, Y = np.broadcast_arrays(X, Y)
    L = mirror_floor_radiance(X, Y, params)
    return L.reshape(cam.height, ss, cam.width, ss).mean(axis=(1, 3))


# A floor of the mirror's width: the scene sphere, which VCM's merge radius is a fraction
# of, then measures the scene rather than a 40 m ground plane.
SDS_FLOOR = (-2.5, -2.0, 2.0)


def mirror_sds_scene(size=32, params=MIRROR):
    """SDS with an exact answer: the mirror caustic scene seen *in the mirror* by a pinhole
    camera in front of it.  The point light's mirror image lights the floor (L S D), and
    the camera sees most of that floor only via the mirror (D S E): paths L S D S E, which
    neither a path tracer nor bidirectional connections can sample with a point light;
    the rest of the frame sees the floor directly (L S D E and L D E)."""
    scene = mirror_caustic_scene(size, params, pinhole=True, floor=SDS_FLOOR)
    cam = Camera(kind="PERSP", to_world=look_at((-1.2, 0.0, 1.0), (params["mirror_x"], 0.0, 0.3)),
                 frame=(-0.5, -0.5, 0.5, 0.5), width=size, height=size, filter_width=0.0)
    return Scene(geometry=scene.geometry, materials=scene.materials, lights=scene.lights, camera=cam)


def mirror_sds_exact(scene, params=MIRROR, ss=4, with_mirror_share=False, radiance=None):
    """Exact image of mirror_sds_scene, box-filtered over ss x ss stratified sub-pixel rays
    (the core camera's own ray generation): each ray is followed analytically to the floor,
    via the mirror rectangle when it hits that first (reflectance 1), and the floor's exact
    radiance (mirror_floor_radiance, or ``radiance(X, Y)``: a part of it) is taken there.
    With ``with_mirror_share`` also the share of each pixel's sub-pixel rays that see the
    floor via the mirror."""
    from kaustika.core.camera import CameraRays
    cam = scene.camera
    rays = CameraRays(cam, filter_width=0.0)
    n_pix = cam.width * cam.height
    off = (np.arange(ss) + 0.5) / ss
    u = np.stack(np.meshgrid(off, off, indexing="ij"), axis=-1).reshape(-1, 2)
    pixel = np.repeat(np.arange(n_pix), len(u))
    o, d, _ = rays.primary(pixel, np.tile(u, (n_pix, 1)))
    m = params
    mx = m["mirror_x"]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_m = np.where(d[:, 0] > 0, (mx - o[:, 0]) / d[:, 0], np.inf)
        hm = o + d * np.where(np.isfinite(t_m), t_m, 0.0)[:, None]
        t_f = np.where(d[:, 2] < 0, -o[:, 2] / d[:, 2], np.inf)
        on_mirror = np.isfinite(t_m) & (t_m < t_f) & (hm[:, 1] > m["mirror_y"][0]) & (hm[:, 1] < m["mirror_y"][1]) \
            & (hm[:, 2] > m["mirror_z"][0]) & (hm[:, 2] < m["mirror_z"][1])
        d2 = np.where(on_mirror[:, None], d * np.array([-1.0, 1.0, 1.0]), d)
        o2 = np.where(on_mirror[:, None], hm, o)
        t2 = np.where(d2[:, 2] < 0, -o2[:, 2] / d2[:, 2], np.inf)
        floor = o2 + d2 * np.where(np.isfinite(t2), t2, 0.0)[:, None]
    fx0, fy0, fy1 = SDS_FLOOR
    on_floor = np.isfinite(t2) & (floor[:, 0] < mx) & (floor[:, 0] > fx0) & (floor[:, 1] > fy0) & (floor[:, 1] < fy1)
    radiance = radiance or (lambda X, Y: mirror_floor_radiance(X, Y, params))
    L = np.where(on_floor, radiance(floor[:, 0], floor[:, 1]), 0.0)
    image = L.reshape(cam.height, cam.width, len(u)).mean(axis=-1)
    if with_mirror_share:
        return image, (on_mirror & on_floor).reshape(cam.height, cam.width, len(u)).mean(axis=-1)
    return image


def pool_scene(size=24):
    """SDS: a point light above a glass slab (a "water surface") over a diffuse floor, seen
    from above through the slab.  Light reaches the floor only through the glass (LSSD) and
    the camera sees the floor only through it (DSSE), so pt cannot sample it at all."""
    parts = [
        (quad((-20, -20, 0), (40, 0, 0), (0, 40, 0)), 0),
        (box((-1.0, -1.0, 0.1), (1.0, 1.0, 0.4)), 1),
    ]
    mats = Materials.from_rows([
        dict(name="floor", base_color=(0.7, 0.7, 0.7), specular=0.0),
        dict(name="water", base_color=(1, 1, 1), transmission=1.0, roughness=0.0, ior=1.33),
    ])
    lights = Lights.from_rows([dict(kind=0, position=(0.2, 0.1, 1.5), intensity=(10.0,) * 3)])
    to_world = np.eye(4)
    to_world[2, 3] = 3.0
    cam = Camera(kind="ORTHO", to_world=to_world, frame=(-0.8, -0.8, 0.8, 0.8), width=size, height=size,
                 filter_width=0.0)
    return Scene(geometry=geometry(parts), materials=mats, lights=lights, camera=cam)


def open_cornell_scene(size=32, camera_distance=0.8, scale=1.0, lamp=(0.13, 0.105), clip_start=0.1, vfov=39.3):
    """Cornell's measured box (0.556 x 0.559 x 0.549 m, open front) seen from outside
    through its opening, as Blender users build it: camera ``camera_distance`` in front of
    the opening with vertical field of view ``vfov`` degrees and Blender's default near clip
    of 0.1 m; a small area lamp just under the ceiling (``lamp`` its edges, m), or a point
    lamp of radius 0 there (``lamp="point"``).  Everything but the clip start scales with
    ``scale``."""
    s = scale
    W, D, H = 0.556 * s, 0.559 * s, 0.549 * s
    white, red, green = 0, 1, 2
    parts = [
        (quad((0, 0, 0), (W, 0, 0), (0, D, 0)), white),          # floor
        (quad((0, 0, H), (0, D, 0), (W, 0, 0)), white),          # ceiling
        (quad((0, D, 0), (W, 0, 0), (0, 0, H)), white),          # back wall
        (quad((0, 0, 0), (0, 0, H), (0, D, 0)), red),            # left wall
        (quad((W, 0, 0), (0, D, 0), (0, 0, H)), green),          # right wall
        (box((0.13 * s, 0.07 * s, 0), (0.29 * s, 0.23 * s, 0.165 * s)), white),
    ]
    mats = Materials.from_rows([
        dict(name="white", base_color=(0.73, 0.73, 0.73), specular=0.0),
        dict(name="red", base_color=(0.65, 0.05, 0.05), specular=0.0),
        dict(name="green", base_color=(0.12, 0.45, 0.15), specular=0.0),
    ])
    if lamp == "point":
        rows = [dict(kind=0, position=(0.5 * W, 0.5 * D, 0.9 * H), intensity=(0.3 * s * s,) * 3)]
    else:
        area = lamp[0] * lamp[1] * s * s
        rows = [dict(kind=3, position=(0.5 * W, 0.5 * D, H - 0.001 * s), direction=(0, 0, -1),
                     axis_u=(0.5 * lamp[0] * s, 0, 0), axis_v=(0, 0.5 * lamp[1] * s, 0),
                     intensity=(10.0 / (np.pi * area),) * 3)]
    t = np.tan(np.radians(vfov) / 2)
    cam = Camera(to_world=look_at((0.5 * W, -camera_distance * s, 0.5 * H), (0.5 * W, D, 0.5 * H)),
                 frame=(-t, -t, t, t), width=size, height=size, clip_start=clip_start)
    return Scene(geometry=geometry(parts), materials=mats, lights=Lights.from_rows(rows), camera=cam)


def sphere(centre, radius, rings=24, segments=48):
    """A closed UV sphere (flat triangles, normals outward)."""
    c = np.asarray(centre, float)
    th = np.linspace(0.0, np.pi, rings + 1)
    ph = np.linspace(0.0, 2.0 * np.pi, segments + 1)

    def point(i, j):
        return c + radius * np.array([np.sin(th[i]) * np.cos(ph[j]), np.sin(th[i]) * np.sin(ph[j]), np.cos(th[i])])
    tris = []
    for i in range(rings):
        for j in range(segments):
            a, b, d, e = point(i, j), point(i + 1, j), point(i + 1, j + 1), point(i, j + 1)
            if i > 0:
                tris.append((a, b, e))
            if i < rings - 1:
                tris.append((b, d, e))
    return tris
