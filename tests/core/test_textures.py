"""core/textures.py and the textured / per-lobe-coloured BSDF (no bpy)."""
import numpy as np

from kaustika.core.bsdf import BSDF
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
