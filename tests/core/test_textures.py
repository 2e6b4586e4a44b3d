"""core/textures.py and the textured / per-lobe-coloured BSDF (no bpy)."""
import numpy as np
import pytest

from kaustika.core.bsdf import BSDF, IMPORTANCE
from kaustika.core.scene import Materials
from kaustika.core.textures import Texture, apply_textures, srgb_to_linear


def checker():
    # top-down 2x2: top row red, green; bottom row blue, white
    img = np.array([[[1, 0, 0], [0, 1, 0]], [[0, 0, 1], [1, 1, 1]]], np.float32)
    return Texture.from_top_down(img, name="checker")


def test_texel_centres_and_orientation():
    t = checker()
    uv = np.array([[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.75, 0.75]])
    assert np.allclose(t.lookup(uv), [[0, 0, 1], [1, 1, 1], [1, 0, 0], [0, 1, 0]])


def test_bilinear_midpoint_and_wrap_modes():
    t = checker()
    assert np.allclose(t.lookup(np.array([[0.5, 0.5]])), [[0.5, 0.5, 0.5]])
    # REPEAT: u = 1.25 is u = 0.25
    assert np.allclose(t.lookup(np.array([[1.25, 0.25]])), t.lookup(np.array([[0.25, 0.25]])))
    t.wrap = "EXTEND"
    assert np.allclose(t.lookup(np.array([[3.0, 0.25]])), [[1, 1, 1]])
    t.wrap = "CLIP"
    assert np.allclose(t.lookup(np.array([[1.5, 0.25]])), 0.0)
    t.wrap = "MIRROR"
    assert np.allclose(t.lookup(np.array([[1.25, 0.25]])), [[1, 1, 1]])
    t.interpolation = "Closest"
    t.wrap = "REPEAT"
    assert np.allclose(t.lookup(np.array([[0.49, 0.49]])), [[0, 0, 1]])


def test_srgb_decode():
    assert np.allclose(srgb_to_linear(np.array([0.0, 0.5, 1.0])), [0.0, 0.21404, 1.0], atol=1e-4)


def test_srgb_texture_is_filtered_encoded_as_cycles():
    """An 8-bit sRGB texture (``srgb``) blends encoded texels and decodes the blend, as
    Cycles' compress_as_srgb images: half-way between black and white is decode(0.5) =
    0.214, not the linear blend 0.5; at texel centres the two agree."""
    from kaustika.core.textures import linear_to_srgb
    encoded = np.array([[[0.0] * 3, [1.0] * 3]], np.float32)
    tex = Texture(srgb_to_linear(encoded), "EXTEND", srgb=True)
    mid, centre = tex.lookup(np.array([[0.5, 0.5], [0.25, 0.5]]))
    np.testing.assert_allclose(mid, srgb_to_linear(np.full(3, 0.5)), rtol=1e-5)
    np.testing.assert_allclose(centre, 0.0, atol=1e-7)
    plain = Texture(srgb_to_linear(encoded), "EXTEND")
    np.testing.assert_allclose(plain.lookup(np.array([[0.5, 0.5]]))[0], 0.5, rtol=1e-6)
    grey = np.linspace(0.0, 1.0, 11, dtype=np.float32)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(grey)), grey, atol=2e-6)


def test_bsdf_uses_texture_only_with_uv():
    mats = Materials.from_rows([dict(base_color=(0.5, 0.5, 0.5), specular=0.0, base_color_tex=0),
                                dict(base_color=(0.3, 0.3, 0.3), specular=0.0)], textures=[checker()])
    n = 2
    z = np.tile([0.0, 0.0, 1.0], (n, 1))
    mat = np.array([0, 1])
    uv = np.array([[0.25, 0.75], [0.25, 0.75]])
    b = BSDF(mats, mat, z, z, z, uv)
    assert np.allclose(b.base, [[0.5, 0, 0], [0.3, 0.3, 0.3]])    # texture x base colour
    b = BSDF(mats, mat, z, z, z)
    assert np.allclose(b.base, [[0.5] * 3, [0.3] * 3])


def test_lobe_colours_override_base():
    mats = Materials.from_rows([dict(base_color=(0.5, 0.5, 0.5), metallic=0.5, roughness=0.0, specular=0.0,
                                     metal_color=(1.0, 0.0, 0.0))])
    z = np.tile([0.0, 0.0, 1.0], (1, 1))
    b = BSDF(mats, np.zeros(1, np.int64), z, z, z)
    assert np.allclose(b.metal_color, [[1, 0, 0]]) and np.allclose(b.base, 0.5)
    # Materials built without the optional columns still work.
    m2 = Materials(names=["a"], base_color=np.full((1, 3), 0.5, np.float32), metallic=np.zeros(1, np.float32),
                   roughness=np.zeros(1, np.float32), transmission=np.zeros(1, np.float32),
                   ior=np.full(1, 1.5, np.float32), specular=np.zeros(1, np.float32),
                   emission=np.zeros((1, 3), np.float32))
    b = BSDF(m2, np.zeros(1, np.int64), z, z, z, np.zeros((1, 2)))
    assert np.allclose(b.metal_color, 0.5)
    base = np.zeros((1, 3))
    assert apply_textures(m2, np.zeros(1, np.int64), np.zeros((1, 2)), base, np.zeros(1), np.zeros(1))[0] is base


def _env():
    from kaustika.core.lights import EnvironmentMap
    rng = np.random.default_rng(3)
    img = rng.random((16, 32, 3)).astype(np.float32) * 0.2
    img[3:5, 20:23] = 50.0          # a bright patch (top-down rows: near the zenith)
    return EnvironmentMap(Texture.from_top_down(img, "REPEAT")), img


def test_environment_pdf_matches_sampling_and_integrates_to_one():
    env, _ = _env()
    rng = np.random.default_rng(0)
    d, pdf = env.sample(rng.random((200000, 2)))
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    assert np.allclose(env.pdf(d), pdf, rtol=1e-6)
    # int pdf dw = 1, by the midpoint rule on a grid 8x finer than the texels
    from kaustika.core.sampling import uniform_sphere
    H, W = 16 * 8, 32 * 8
    th = (np.arange(H) + 0.5) / H * np.pi
    ph = (np.arange(W) + 0.5) / W * 2 * np.pi
    T, P = np.meshgrid(th, ph, indexing="ij")
    g = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    integral = np.sum(env.pdf(g) * (np.sin(T) * (np.pi / H) * (2 * np.pi / W)).reshape(-1))
    assert abs(integral - 1.0) < 1e-3, integral
    w = uniform_sphere(rng.random((400000, 2)))
    # E_pdf[L / pdf] = int L dw = luminance_integral (importance-sampled estimate)
    from kaustika.core.sampling import luminance
    est = np.mean(luminance(env.eval(d)) / pdf)
    ref = np.mean(luminance(env.eval(w))) * 4 * np.pi
    assert abs(est / ref - 1.0) < 0.02, (est, ref)
    assert abs(env.luminance_integral / ref - 1.0) < 0.05


def test_environment_mapping_follows_cycles():
    env, img = _env()
    # u = 0.5 - atan2(y, x) / 2pi, v = 1 - acos(z) / pi: +X looks at the image centre column,
    # +Z at the top row.
    top = env.eval(np.array([[0.0, 0.0, 1.0]]))[0]
    assert np.allclose(top, img[0].mean(axis=0), atol=0.1)
    c = env.eval(np.array([[1.0, 0.0, 0.0]]))[0]
    assert np.allclose(c, 0.25 * (img[7, 15] + img[7, 16] + img[8, 15] + img[8, 16]), atol=1e-4)


def test_precomputed_radiance_albedo_sees_textures_and_lobe_colours():
    from kaustika.core.photons import PrecomputedRadiance
    mats = Materials.from_rows([dict(base_color=(1.0, 1.0, 1.0), specular=0.0, base_color_tex=0),
                                dict(base_color=(0.5, 0.5, 0.5), metallic=0.5, metal_color=(1.0, 0.0, 0.0))],
                               textures=[checker()])
    a = PrecomputedRadiance._diffuse_albedo(mats, np.array([0, 1]), np.array([[0.25, 0.75], [0.0, 0.0]]))
    assert np.allclose(a[0], (1, 0, 0))                       # the texture, not the constant
    assert np.allclose(a[1], 0.5 * 0.5 + 0.5 * np.array([1, 0, 0]))


def test_multiscatter_metal_is_a_white_furnace():
    """Metal with F0 = 1 and Blender's Multiscatter GGX keeps all energy at any roughness
    (single-scatter GGX loses up to ~50 % at roughness 1)."""
    from kaustika.core.sampling import cosine_hemisphere
    rng = np.random.default_rng(0)
    for mu, rough in ((0.9, 0.5), (0.5, 0.8), (0.2, 1.0)):
        albedo = []
        for ms in (0.0, 1.0):
            m = Materials.from_rows([dict(base_color=(1, 1, 1), metallic=1.0, roughness=rough, specular=0.0,
                                          multiscatter=ms)])
            n = 200000
            wo = np.tile([np.sqrt(1 - mu * mu), 0.0, mu], (n, 1))
            z = np.tile([0.0, 0.0, 1.0], (n, 1))
            f, _ = BSDF(m, np.zeros(n, np.int64), wo, z, z).eval(cosine_hemisphere(rng.random((n, 2))))
            albedo.append(float(np.mean(f[:, 0]) * np.pi))
        assert albedo[0] < 0.97 and abs(albedo[1] - 1.0) < 0.02, (mu, rough, albedo)


# --------------------------------------------------------------------------- normal / bump maps

from kaustika.core.bsdf import valid_specular_normal   # noqa: E402
from kaustika.core.sampling import dot, normalize   # noqa: E402
from kaustika.core.scene import SURFACE_ATTRS, Camera, Geometry, Lights, Scene   # noqa: E402
from kaustika.core.textures import perturb_normals   # noqa: E402


def _plane_geometry(uv_corners=((0, 0), (1, 0), (1, 1), (0, 1)), size=2.0):
    """A square z = 0 of side ``size`` centred at the origin, two triangles, UVs per corner
    (default: u along +x, v along +y)."""
    h = size / 2
    p = np.array([(-h, -h, 0), (h, -h, 0), (h, h, 0), (-h, h, 0)], np.float32)
    uv = np.asarray(uv_corners, np.float32)
    tris = [(0, 1, 2), (0, 2, 3)]
    return Geometry(vertices=p[np.array(tris)], normals=np.tile([0, 0, 1], (2, 3, 1)).astype(np.float32),
                    uvs=uv[np.array(tris)], material=np.zeros(2, np.int32))


def _normal_colour(n):
    n = np.asarray(n, float) / np.linalg.norm(n)
    return Texture.constant(0.5 * n + 0.5)


def _attrs(scene, uv=(0.3, 0.6)):
    """The surface attributes a hit at ``uv`` on the plane's first triangle interpolates."""
    a = scene.geometry.uvs[0].astype(np.float64)
    # barycentrics of uv on triangle 0 (uv corners (0,0), (1,0), (1,1) by default)
    A = np.array([[a[1, 0] - a[0, 0], a[2, 0] - a[0, 0]], [a[1, 1] - a[0, 1], a[2, 1] - a[0, 1]]])
    b1, b2 = np.linalg.solve(A, np.asarray(uv, float) - a[0, :2])
    return ((1 - b1 - b2) * a[0] + b1 * a[1] + b2 * a[2])[None]


def _mapped_scene(rows, textures, geometry=None):
    return Scene(geometry=geometry or _plane_geometry(), materials=Materials.from_rows(rows, textures))


def test_surface_attributes_only_when_a_material_perturbs_normals():
    plain = Scene(geometry=_plane_geometry(), materials=Materials.from_rows([dict()]))
    assert plain.geometry.uvs.shape == (2, 3, 2)
    geo = _plane_geometry(size=2.0)
    s = _mapped_scene([dict(normal_tex=0)], [_normal_colour((0, 0, 1))], geo)
    assert s.geometry.uvs.shape == (2, 3, SURFACE_ATTRS) and geo.uvs.shape == (2, 3, 2)   # caller's left alone
    a = s.geometry.uvs
    assert np.allclose(a[..., :2], geo.uvs)
    assert np.allclose(a[..., 2:5], [2, 0, 0]) and np.allclose(a[..., 5:8], [0, 2, 0])   # dP/du, dP/dv
    assert np.allclose(a[..., 8:11], [0, 0, 1])
    # Degenerate UVs: no frame.
    s = _mapped_scene([dict(normal_tex=0)], [_normal_colour((0, 0, 1))], _plane_geometry(((0, 0),) * 4))
    assert np.all(s.geometry.uvs[..., 2:8] == 0)


@pytest.mark.parametrize("uvs,expect", [
    (((0, 0), (1, 0), (1, 1), (0, 1)), (0.3, 0.2, 0.9)),      # u = +x, v = +y
    (((0, 1), (1, 1), (1, 0), (0, 0)), (0.3, -0.2, 0.9)),     # v mirrored: bitangent sign flips
    (((0, 0), (0, 1), (-1, 1), (-1, 0)), (0.2, -0.3, 0.9)),   # u = -y, v = +x (UVs rotated 90 degrees)
])
def test_tangent_space_normal_map_frame(uvs, expect):
    scene = _mapped_scene([dict(normal_tex=0)], [_normal_colour((0.3, 0.2, 0.9))], _plane_geometry(uvs))
    a = scene.geometry.uvs[0].mean(axis=0, keepdims=True).astype(np.float64)
    z = np.array([[0.0, 0.0, 1.0]])
    ns, base, rows = perturb_normals(scene.materials, np.zeros(1, np.int64), a, z)
    assert rows[0] and np.allclose(base, z)
    assert np.allclose(ns[0], normalize(np.array([expect]))[0], atol=1e-2), ns   # 8-bit-free: (constant colour, float32)


def test_normal_map_strength_world_space_and_flat_map():
    n = (0.4, -0.3, 0.8)
    tex = [_normal_colour(n), _normal_colour((0, 0, 1))]
    from kaustika.core.scene import NORMAL_BLENDER_WORLD, NORMAL_WORLD
    rows = [dict(normal_tex=0, normal_strength=0.0), dict(normal_tex=0, normal_strength=0.5),
            dict(normal_tex=1), dict(normal_tex=0, normal_space=NORMAL_WORLD),
            dict(normal_tex=0, normal_space=NORMAL_BLENDER_WORLD), dict()]
    scene = _mapped_scene(rows, tex)
    a = np.repeat(_attrs(scene), len(rows), axis=0)
    z = np.tile([0.0, 0.0, 1.0], (len(rows), 1))
    ns, _, mapped = perturb_normals(scene.materials, np.arange(len(rows)), a, z)
    nn = normalize(np.array([n]))[0]
    assert np.allclose(ns[0], z[0]) and np.allclose(ns[2], z[0], atol=1e-6)
    assert np.allclose(ns[1], normalize(np.array([z[0] + 0.5 * (nn - z[0])]))[0])
    assert np.allclose(ns[3], nn) and np.allclose(ns[4], nn * [1, -1, -1])
    assert list(mapped) == [True] * 5 + [False]


def test_bump_of_a_linear_ramp_tilts_by_its_slope():
    """h = u on a plane where u = x / 2 + 1/2: grad h = (1/2, 0, 0) per metre, so
    n = normalize((0, 0, 1) - d (1/2, 0, 0))."""
    w = 16
    ramp = np.tile(((np.arange(w) + 0.5) / w)[None, :, None], (4, 1, 3)).astype(np.float32)
    tex = Texture.from_top_down(ramp, "EXTEND")
    d = 0.8
    rows = [dict(bump_tex=0, bump_distance=d), dict(bump_tex=0, bump_distance=-d),
            dict(bump_tex=0, bump_distance=d, bump_strength=0.0)]
    scene = _mapped_scene(rows, [tex])
    a = np.repeat(_attrs(scene, (0.4, 0.3)), 3, axis=0)
    z = np.tile([0.0, 0.0, 1.0], (3, 1))
    ns, _, _ = perturb_normals(scene.materials, np.arange(3), a, z)
    assert np.allclose(ns[0], normalize(np.array([[-d / 2, 0, 1]]))[0], atol=1e-4), ns
    assert np.allclose(ns[1], normalize(np.array([[d / 2, 0, 1]]))[0], atol=1e-4)    # Invert
    assert np.allclose(ns[2], z[0])


def test_bump_on_a_normal_map_perturbs_the_mapped_normal():
    w = 16
    ramp = np.tile(((np.arange(w) + 0.5) / w)[None, :, None], (4, 1, 3)).astype(np.float32)
    tex = [_normal_colour((0, 0.5, 1)), Texture.from_top_down(ramp, "EXTEND")]
    scene = _mapped_scene([dict(normal_tex=0, bump_tex=1, bump_distance=0.0),
                           dict(normal_tex=0, bump_tex=1, bump_distance=0.5)], tex)
    a = np.repeat(_attrs(scene, (0.4, 0.3)), 2, axis=0)
    ns, _, _ = perturb_normals(scene.materials, np.arange(2), a, np.tile([0.0, 0.0, 1.0], (2, 1)))
    assert np.allclose(ns[0], normalize(np.array([[0, 0.5, 1]]))[0], atol=1e-2)
    assert ns[1, 0] < -0.1 and ns[1, 1] > 0.3      # tilted against the ramp, keeps the map's tilt


def test_bsdf_shades_with_the_mapped_normal_and_rebuilds_identically():
    """The BSDF uses the perturbed normal (diffuse: f cos over the mapped normal), and a BSDF
    rebuilt from a stored vertex (ns = the first BSDF's normal, ng flipped to the viewer's
    side, as VCM's light vertices and SPPM's visible points store them) has the same normal."""
    n = normalize(np.array([[0.5, 0.0, 1.0]]))[0]
    for extra in (dict(specular=0.0), dict(specular=1.0, roughness=0.4)):
        scene = _mapped_scene([dict(normal_tex=0, base_color=(0.8, 0.8, 0.8), **extra)], [_normal_colour(n)])
        a = _attrs(scene)
        z = np.array([[0.0, 0.0, 1.0]])
        wo = normalize(np.array([[-0.1, 0.2, 1.0]]))
        b = BSDF(scene.materials, np.zeros(1, np.int64), wo, z, z, a)
        assert np.allclose(b.ns[0], n, atol=1e-2)
        b2 = BSDF(scene.materials, np.zeros(1, np.int64), wo, b.ng, b.ns, a)
        assert np.allclose(b2.ns, b.ns)
        # Seen from below (back face): the mapped normal is mirrored with the surface.
        wb = -wo
        bb = BSDF(scene.materials, np.zeros(1, np.int64), wb, z, z, a)
        assert np.allclose(bb.ns[0], -n, atol=1e-2)
        # Plain UVs (no tangent frame): unperturbed.
        assert np.allclose(BSDF(scene.materials, np.zeros(1, np.int64), wo, z, z, a[:, :2]).ns, z)


def test_valid_specular_normal():
    rng = np.random.default_rng(2)
    m = 20000
    ng = np.tile([0.0, 0.0, 1.0], (m, 1))
    wo = normalize(rng.normal(size=(m, 3)))
    wo[:, 2] = np.abs(wo[:, 2])
    n = normalize(rng.normal(size=(m, 3)) * [1, 1, 0.6] + [0, 0, 0.3])
    n[:, 2] = np.abs(n[:, 2]) + 1e-3
    n = normalize(n)
    out = valid_specular_normal(ng, wo, n)
    assert np.allclose(np.linalg.norm(out, axis=1), 1.0)
    t = np.minimum(0.9 * wo[:, 2], 0.01)
    r = -wo + 2 * dot(wo, out)[:, None] * out
    assert np.all(r[:, 2] >= t - 1e-6)
    ok = (-wo + 2 * dot(wo, n)[:, None] * n)[:, 2] >= t
    assert np.array_equal(out[ok], n[ok])
    # Corrected normals sit on the threshold, between n and ng (in their plane).
    bad = ~ok
    assert np.allclose(r[bad, 2], t[bad], atol=1e-6)
    assert np.all(out[bad, 2] >= n[bad, 2] - 1e-9)
    assert np.allclose(dot(np.cross(n[bad], ng[bad]), out[bad]), 0.0, atol=1e-9)


@pytest.mark.parametrize("algorithm", ["pt", "bpt", "vcm", "pm", "sppm"])
def test_every_algorithm_shades_with_the_normal_map(algorithm):
    """A diffuse plane with a constant tilted normal map under a sun: the sun is sampled at
    the visible point by every algorithm, so each image is L = albedo / pi E (n'.l) (+15 %
    over the flat plane's l.z, times 0.997 of bump shadowing), which only the perturbed
    normal gives."""
    from kaustika.core.render import render
    from kaustika.core.settings import RenderSettings
    n = normalize(np.array([[0.5, 0.0, 1.0]]))[0]
    geo = _plane_geometry(size=10.0)
    mats = Materials.from_rows([dict(base_color=(0.8,) * 3, specular=0.0, normal_tex=0)], [_normal_colour(n)])
    d = np.array([-0.5, 0.0, -np.sqrt(0.75)])
    m = np.eye(4)
    m[2, 3] = 5.0
    cam = Camera(kind="ORTHO", to_world=m, frame=(-1, -1, 1, 1), width=4, height=4, filter_width=0.0)
    scene = Scene(geometry=geo, materials=mats, camera=cam,
                  lights=Lights.from_rows([dict(kind=2, direction=d, intensity=(3.0,) * 3)]))
    settings = RenderSettings().replace(algorithm=algorithm, passes=1, max_depth=1, global_photons=2000,
                                        caustic_photons=2000, photons_per_pass=2000, final_gather_rays=4)
    img, _ = render(scene, settings)
    # Times Cycles' bump shadowing: G1_GGX(alpha^2 = tan^2(tilt) / 8) at the light's angle.
    alpha2 = 0.125 * (1 / n[2] ** 2 - 1)
    tan2 = 1 / d[2] ** 2 - 1
    expect = 0.8 / np.pi * 3.0 * float(n @ -d) * 2 / (1 + np.sqrt(1 + alpha2 * tan2))
    assert np.allclose(img[..., 0], expect, rtol=1e-4), (img[..., 0].mean() / expect)


@pytest.mark.parametrize("tilt,light,cycles", [
    (20, 0, 1.0), (20, 40, 0.9971), (20, 85, 0.7198), (40, 60, 0.9415), (40, 80, 0.6763), (30, -50, 0.9856)])
def test_bump_shadowing_matches_cycles(tilt, light, cycles):
    """Diffuse (albedo 1) under a constant tangent-space normal map tilted by ``tilt``
    degrees towards +x, light from ``light`` degrees off the zenith in the xz plane:
    pi f / 1 is Cycles' bump shadowing factor, measured with Cycles 5.0 (sun lamp, plane,
    Normal Map with a constant colour).  Importance transport uses the same factor for the
    light's side (wo)."""
    d, t = np.radians(tilt), np.radians(light)
    n = np.array([np.sin(d), 0.0, np.cos(d)])
    scene = _mapped_scene([dict(normal_tex=0, base_color=(1, 1, 1), specular=0.0)], [_normal_colour(n)])
    a = _attrs(scene)
    z = np.array([[0.0, 0.0, 1.0]])
    wo = np.array([[0.0, 0.0, 1.0]])
    l = np.array([[np.sin(t), 0.0, np.cos(t)]])
    b = BSDF(scene.materials, np.zeros(1, np.int64), wo, z, z, a)
    f, _ = b.eval(l)
    assert abs(f[0, 0] * np.pi - cycles) < 2e-3, f[0, 0] * np.pi
    fa, _ = BSDF(scene.materials, np.zeros(1, np.int64), l, z, z, a).eval(wo, IMPORTANCE)
    # the adjoint's shading-normal factor |wo.ns||wi.ng| / (|wo.ng||wi.ns|) with wo = l, wi = view
    adj = abs(dot(l, b.ns)[0]) * abs(wo[0, 2]) / (abs(l[0, 2]) * abs(dot(wo, b.ns)[0]))
    assert abs(fa[0, 0] * np.pi / adj - cycles) < 2e-3
    # Bump Map Correction off: no softening.
    scene.materials.bump_correction[:] = 0.0
    f, _ = BSDF(scene.materials, np.zeros(1, np.int64), wo, z, z, a).eval(l)
    assert abs(f[0, 0] * np.pi - 1.0) < 1e-9


def test_edges_and_bad_coordinates():
    """CLIP keeps the edge texels at u or v = 1 (Cycles clamps once inside [0, 1]^2) and is
    black just outside; non-finite coordinates give black in every mode."""
    t = checker()
    t.wrap, t.interpolation = "CLIP", "Closest"
    assert np.allclose(t.lookup(np.array([[1.0, 1.0], [1.0001, 0.5], [0.0, 0.0]])), [[0, 1, 0], [0, 0, 0], [0, 0, 1]])
    for wrap in ("REPEAT", "EXTEND", "CLIP", "MIRROR"):
        for interpolation in ("Linear", "Closest"):
            t.wrap, t.interpolation = wrap, interpolation
            assert np.all(t.lookup(np.array([[np.nan, 0.5], [0.5, np.inf], [-np.inf, 0.2]])) == 0.0)
    t.wrap, t.interpolation = "MIRROR", "Linear"       # mirrored: u = -0.25 is u = 0.25
    assert np.allclose(t.lookup(np.array([[-0.25, 0.25]])), t.lookup(np.array([[0.25, 0.25]])))
