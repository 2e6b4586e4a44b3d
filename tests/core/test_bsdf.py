"""BSDF sampling against its pdf (Mitsuba's chi-square protocol) and energy bounds."""
import numpy as np
import pytest

from kaustika.core import bsdf_kernels as K
from kaustika.core.bsdf import BSDF, IMPORTANCE, RADIANCE
from kaustika.core.sampling import normalize
from kaustika.core.scene import Materials

from chi2 import chi2_directions

# The kernels' scalar functions over arrays (the tests' own vectorisation).
fresnel_dielectric = np.vectorize(K.fresnel_dielectric)


def beckmann_d(h, a2):
    return np.vectorize(K.beckmann_d)(h[:, 2], a2)


def beckmann_lambda(w, a2):
    return np.vectorize(K.beckmann_lambda)(w[:, 2], a2)


def beckmann_sample(alpha, u):
    return np.array([K.beckmann_sample(a, u1, u2) for a, (u1, u2) in zip(alpha, u)])


def ggx_d(h, a2):
    return np.vectorize(K.ggx_d)(h[:, 2], a2)


def ggx_lambda(w, a2):
    return np.vectorize(K.ggx_lambda)(w[:, 2], a2)


CASES = {
    "diffuse": dict(base_color=(0.8, 0.8, 0.8), specular=0.0),
    "principled_r05": dict(base_color=(0.5, 0.3, 0.2), roughness=0.5, specular=1.0),
    "principled_r03": dict(base_color=(0.1, 0.1, 0.1), roughness=0.3, specular=1.0),
    "metal_r03": dict(base_color=(0.9, 0.6, 0.3), metallic=1.0, roughness=0.3),
    "metal_r035": dict(base_color=(0.9, 0.9, 0.9), metallic=1.0, roughness=0.35),
    "half_metal": dict(base_color=(0.7, 0.7, 0.7), metallic=0.5, roughness=0.4, specular=1.0),
    # Translucent BSDF (diffuse transmission) alone, and under a Principled-style specular
    # layer beside a diffuse base (a Mix of Diffuse / Translucent / Glossy).
    # Glossy BSDF with the Beckmann distribution (metal lobe), and a Beckmann specular layer.
    "beckmann_metal_r04": dict(base_color=(0.9, 0.6, 0.3), metallic=1.0, roughness=0.4, beckmann=1.0),
    "beckmann_metal_r06": dict(base_color=(0.9, 0.9, 0.9), metallic=1.0, roughness=0.6, beckmann=1.0),
    "beckmann_principled_r04": dict(base_color=(0.3, 0.3, 0.3), roughness=0.4, specular=1.0, beckmann=1.0),
    # Principled coat over a dielectric base, and a tinted half coat over a metal.
    "coat_principled": dict(base_color=(0.8, 0.4, 0.1), roughness=0.5, specular=1.0, coat=1.0, coat_roughness=0.4),
    "coat_tinted_metal": dict(base_color=(0.9, 0.6, 0.3), metallic=1.0, roughness=0.5, coat=0.5,
                              coat_roughness=0.35, coat_tint=(0.8, 0.5, 0.3)),
    "translucent": dict(base_color=(0.8, 0.6, 0.4), translucent=1.0),
    "translucent_layered": dict(base_color=(0.5, 0.5, 0.5), translucent_color=(0.2, 0.7, 0.3), translucent=0.4,
                                roughness=0.5, specular=1.0),
}
# Roughness >= 0.3 (alpha >= 0.09): sharper lobes need a finer pdf quadrature than this
# grid's 6x6 points per cell (at alpha = 0.04 and grazing view it overestimates the pdf
# integral by 15%, while a 4M-sample Monte Carlo integral agrees with the sampler).
WO = {"normal": (0.0, 0.2, 1.0), "grazing": (0.8, 0.3, 0.05)}


def make_bsdf(params, wo, n):
    mats = Materials.from_rows([params])
    wo = normalize(np.tile(np.asarray(wo, float), (n, 1)))
    z = np.tile([0.0, 0.0, 1.0], (n, 1))
    return BSDF(mats, np.zeros(n, np.int64), wo, z, z)


def chi2_test(params, wo, samples=200_000, seed=1, **grid):
    """The BSDF's sampled directions (non-delta lobes) against its pdf."""
    rng = np.random.default_rng(seed)
    bsdf = make_bsdf(params, wo, samples)
    wi, weight, pdf, delta = bsdf.sample(rng.random((samples, 3)))
    keep = ~delta & np.any(weight > 0, axis=1)
    return chi2_directions(wi[keep], lambda d: make_bsdf(params, wo, len(d)).eval(d)[1], samples, **grid)


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("wo", sorted(WO))
def test_sampling_matches_pdf(case, wo):
    p_value = chi2_test(CASES[case], WO[wo])
    alpha = 1 - (1 - 0.01) ** (1 / (len(CASES) * len(WO)))   # Sidak over all cases
    assert p_value > alpha, f"chi-square p = {p_value:.2e}"


def test_chi2_detects_a_wrong_pdf(monkeypatch):
    """The test above must be able to fail: a pdf that is off by cos^0.3 is caught."""
    import kaustika.core.bsdf as mod
    orig = mod.BSDF.eval

    def skewed(self, wi, context=RADIANCE):
        f, p = orig(self, wi, context)
        return f, p * (1.0 / 3.0 + self.cos_shading(wi))   # still integrates to 1
    monkeypatch.setattr(mod.BSDF, "eval", skewed)
    assert chi2_test(CASES["diffuse"], WO["normal"]) < 1e-6


@pytest.mark.parametrize("adjoint", [False, True])
@pytest.mark.parametrize("case", sorted(CASES))
def test_sample_weight_is_f_cos_over_pdf(case, adjoint):
    """... for radiance and in the adjoint (whose layered diffuse differs: (1 - E(wi)))."""
    rng = np.random.default_rng(3)
    n = 4000
    bsdf = make_bsdf(CASES[case], WO["normal"], n)
    wi, weight, pdf, delta = bsdf.sample(rng.random((n, 3)), IMPORTANCE if adjoint else RADIANCE)
    f, p = bsdf.eval(wi, IMPORTANCE if adjoint else RADIANCE)
    ok = ~delta & (pdf > 0)
    expect = f[ok] * (np.abs(wi[ok, 2]) / p[ok])[:, None]
    np.testing.assert_allclose(weight[ok], expect, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(pdf[ok], p[ok], rtol=1e-9)


@pytest.mark.parametrize("params,expect", [
    (dict(base_color=(1, 1, 1), specular=0.0), 1.0),                       # Lambert, albedo 1
    (dict(base_color=(1, 1, 1), transmission=1.0, roughness=0.0, ior=1.5), 1.0),   # clear glass
    (dict(base_color=(1, 1, 1), metallic=1.0, roughness=0.0), 1.0),        # perfect mirror
    (dict(base_color=(1, 1, 1), translucent=1.0), 1.0),                    # white translucent
    (dict(base_color=(1, 1, 1), translucent=0.3), 1.0),                    # diffuse + translucent
])
def test_white_furnace_lossless(params, expect):
    """Lossless materials return all energy: E[weight] = 1 exactly up to noise."""
    rng = np.random.default_rng(5)
    n = 200_000
    for wo in WO.values():
        bsdf = make_bsdf(params, wo, n)
        _, weight, _, _ = bsdf.sample(rng.random((n, 3)))
        mean, err = weight.mean(axis=0), weight.std(axis=0) / np.sqrt(n)
        assert np.all(np.abs(mean - expect) < 5 * err + 1e-9), (mean, err)


@pytest.mark.parametrize("case", sorted(CASES))
def test_energy_never_gained(case):
    rng = np.random.default_rng(7)
    n = 200_000
    params = dict(CASES[case], base_color=(1, 1, 1))
    for wo in WO.values():
        _, weight, _, _ = make_bsdf(params, wo, n).sample(rng.random((n, 3)))
        mean, err = weight.mean(axis=0), weight.std(axis=0) / np.sqrt(n)
        assert np.all(mean <= 1.0 + 5 * err), (case, wo, mean)


def test_fresnel_limits():
    assert np.allclose(fresnel_dielectric(np.array([1.0]), np.array([1.5])), 0.04)
    assert np.allclose(fresnel_dielectric(np.array([0.3]), np.array([1.0])), 0.0)
    assert np.all(fresnel_dielectric(np.array([0.1]), np.array([1 / 1.5])) == 1.0)   # total internal reflection


# --------------------------------------------------------------------------- rough dielectric

GLASS = {
    "glass_r03": dict(base_color=(1, 1, 1), transmission=1.0, roughness=0.3, ior=1.5, specular=1.0),
    "glass_r06_ior133": dict(base_color=(1, 1, 1), transmission=1.0, roughness=0.6, ior=1.33, specular=1.0),
    "principled_half_transmission": dict(base_color=(0.8, 0.5, 0.3), transmission=0.5, roughness=0.4,
                                         ior=1.45, specular=1.0),
    # Blender's Refraction BSDF: refraction alone, no Fresnel factor.
    "refraction_r03": dict(base_color=(1, 1, 1), transmission=1.0, roughness=0.3, ior=1.5, specular=1.0,
                           refraction_only=1.0),
}
# wo outside (eta = ior) at two angles and inside (eta = 1 / ior, total internal reflection
# beyond the critical angle).
GLASS_WO = {"normal": (0.0, 0.2, 1.0), "oblique": (0.7, 0.2, 0.5), "inside": (0.3, -0.2, -0.8)}


@pytest.mark.parametrize("case", sorted(GLASS))
@pytest.mark.parametrize("wo", sorted(GLASS_WO))
def test_rough_glass_sampling_matches_pdf(case, wo):
    """Reflection and refraction of the GGX dielectric, over the whole sphere.  Refraction
    into the denser side narrows the lobe by ~1/eta: a finer pdf quadrature (12 x 12 points
    per cell; at 6 x 6 it overestimates the refracted lobe's integral by 2 % at roughness 0.3
    and normal incidence, where 2M samples agree with the fine quadrature to 0.02 %)."""
    p_value = chi2_test(GLASS[case], GLASS_WO[wo], ires=12)
    alpha = 1 - (1 - 0.01) ** (1 / (len(GLASS) * len(GLASS_WO)))
    assert p_value > alpha, f"chi-square p = {p_value:.2e}"


@pytest.mark.parametrize("adjoint", [False, True])
@pytest.mark.parametrize("wo", sorted(GLASS_WO))
def test_rough_glass_weight_is_f_cos_over_pdf(wo, adjoint):
    rng = np.random.default_rng(4)
    n = 4000
    bsdf = make_bsdf(GLASS["glass_r03"], GLASS_WO[wo], n)
    wi, weight, pdf, delta = bsdf.sample(rng.random((n, 3)), IMPORTANCE if adjoint else RADIANCE)
    assert not np.any(delta)
    below = wi[:, 2] * np.sign(GLASS_WO[wo][2]) < 0
    assert 0.2 < below.mean() < 1.0 if wo != "inside" else below.mean() > 0.1   # refraction happens
    f, p = bsdf.eval(wi, IMPORTANCE if adjoint else RADIANCE)
    ok = pdf > 0
    np.testing.assert_allclose(weight[ok], f[ok] * (np.abs(wi[ok, 2]) / p[ok])[:, None], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(pdf[ok], p[ok], rtol=1e-9)


@pytest.mark.parametrize("case", ["glass_r03", "refraction_r03"])
def test_rough_glass_adjoint_is_the_transpose(case):
    """f*(wo, wi) built at wo equals f(wi, wo) built at wi: for reflection and for refraction
    in both directions through the interface (ns = ng, so no shading-normal factor)."""
    rng = np.random.default_rng(6)
    n = 2000
    params = GLASS[case]
    for wo in GLASS_WO.values():
        b = make_bsdf(params, wo, n)
        wi, weight, _, _ = b.sample(rng.random((n, 3)))
        ok = np.any(weight > 0, axis=1)
        f_adj, _ = b.eval(wi, IMPORTANCE)
        mats = Materials.from_rows([params])
        z = np.tile([0.0, 0.0, 1.0], (n, 1))
        back = BSDF(mats, np.zeros(n, np.int64), wi, z, z)
        f_rad, _ = back.eval(np.tile(normalize(np.asarray([wo], float)), (n, 1)))
        np.testing.assert_allclose(f_adj[ok], f_rad[ok], rtol=1e-7, atol=1e-12)
        # ... and radiance refraction carries no 1/eta^2 (Cycles): f(wo, wi) = eta^2 f(wi, wo).
        f_fwd, _ = b.eval(wi)
        t = ok & (np.sign(wi[:, 2]) != np.sign(wo[2]))
        eta = np.where(wo[2] > 0, 1.5, 1 / 1.5)
        np.testing.assert_allclose(f_fwd[t], eta ** 2 * f_rad[t], rtol=1e-7)


@pytest.mark.parametrize("rough,least", [(0.1, 0.999), (0.3, 0.98), (0.6, 0.8), (1.0, 0.4)])
def test_rough_glass_furnace(rough, least):
    """White rough glass never gains energy (radiance weight G2 / G1 <= 1) and loses only its
    single-scatter GGX share: measured 0.1 %, 1 %, 16 %, 55 % at roughness 0.1 .. 1 for the
    worst case here (from inside, where facets beyond the critical angle reflect back)."""
    rng = np.random.default_rng(8)
    n = 100_000
    params = dict(GLASS["glass_r03"], roughness=rough)
    for wo in GLASS_WO.values():
        _, weight, _, _ = make_bsdf(params, wo, n).sample(rng.random((n, 3)))
        mean = weight.mean(axis=0)
        assert np.all(mean <= 1.0 + 1e-9) and np.all(mean > least), (rough, wo, mean)


def test_glass_below_delta_roughness_or_at_ior_one_stays_smooth():
    for params in (dict(GLASS["glass_r03"], roughness=0.01), dict(GLASS["glass_r03"], ior=1.0)):
        b = make_bsdf(params, GLASS_WO["normal"], 100)
        _, _, _, delta = b.sample(np.random.default_rng(0).random((100, 3)))
        assert np.all(delta) and np.all(b.delta_only)
    assert not np.any(make_bsdf(GLASS["glass_r03"], GLASS_WO["normal"], 4).delta_only)


def test_rough_glass_rebuilt_from_a_stored_vertex_keeps_its_side():
    """VCM's light vertices and SPPM's visible points rebuild BSDFs from the first BSDF's ng
    and ns, which face wo.  Inside a rough dielectric that alone would look like the outside
    (eta = ior instead of 1 / ior); the scene's surface attributes (the unflipped corner
    normal, present whenever a material is a rough dielectric) keep the side."""
    from kaustika.core.scene import Geometry, Scene
    mats = Materials.from_rows([GLASS["glass_r03"]])
    v = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], np.float32)
    geo = Geometry(vertices=v, normals=np.tile([0, 0, 1], (1, 3, 1)).astype(np.float32),
                   uvs=np.zeros((1, 3, 2), np.float32), material=np.zeros(1, np.int32))
    scene = Scene(geometry=geo, materials=mats)
    from kaustika.core.scene import SURFACE_ATTRS
    assert scene.geometry.uvs.shape == (1, 3, SURFACE_ATTRS)
    attrs = scene.geometry.uvs[0].mean(axis=0, keepdims=True).astype(np.float64)
    rng = np.random.default_rng(9)
    n = 500
    z = np.tile([0.0, 0.0, 1.0], (n, 1))
    a = np.repeat(attrs, n, axis=0)
    for wo in GLASS_WO.values():
        w = np.tile(normalize(np.asarray([wo], float)), (n, 1))
        b = BSDF(scene.materials, np.zeros(n, np.int64), w, z, z, a)
        stored = BSDF(scene.materials, np.zeros(n, np.int64), w, b.ng, b.ns, a)
        assert np.allclose(stored.eta, b.eta)
        wi = normalize(rng.normal(size=(n, 3)))
        for context in (RADIANCE, IMPORTANCE):
            np.testing.assert_allclose(stored.eval(wi, context)[0], b.eval(wi, context)[0], rtol=1e-9, atol=1e-12)
        assert np.allclose(b.eta, 1.5 if wo[2] > 0 else 1 / 1.5)


@pytest.mark.parametrize("wo", sorted(GLASS_WO))
def test_smooth_glass_adjoint_refraction_is_the_transpose(wo):
    """Smooth refraction: radiance weight (1 - F) / P(refract) x tint without 1/eta^2 (as
    Cycles), adjoint weight that over eta^2 (eta = n on wi's side / n on wo's side), as the
    rough lobe's transpose; reflection is the same both ways."""
    params = dict(GLASS["glass_r03"], roughness=0.0)
    n = 4000
    u = np.random.default_rng(10).random((n, 3))
    b = make_bsdf(params, GLASS_WO[wo], n)
    wi, w_rad, _, delta = b.sample(u)
    wi_adj, w_adj, _, _ = b.sample(u, IMPORTANCE)
    assert np.all(delta) and np.allclose(wi, wi_adj)
    refracted = np.sign(wi[:, 2]) != np.sign(GLASS_WO[wo][2])
    eta = 1.5 if GLASS_WO[wo][2] > 0 else 1 / 1.5
    assert refracted.any() or wo == "inside"
    np.testing.assert_allclose(w_adj[refracted], w_rad[refracted] / eta ** 2, rtol=1e-12)
    np.testing.assert_allclose(w_adj[~refracted], w_rad[~refracted], rtol=1e-12)


@pytest.mark.parametrize("wo", sorted(GLASS_WO))
def test_translucent_albedo_and_side(wo):
    """Translucent of colour c: everything leaves on the other side with mean weight c
    (Cycles: albedo = colour), from either side; the adjoint equals the radiance BSDF
    (diffuse transmission is symmetric) with flat normals."""
    rng = np.random.default_rng(11)
    n = 100_000
    color = np.array([0.8, 0.6, 0.4], np.float32).astype(np.float64)   # Materials holds float32
    b = make_bsdf(dict(base_color=tuple(color), translucent=1.0), GLASS_WO[wo], n)
    wi, weight, pdf, delta = b.sample(rng.random((n, 3)))
    assert not np.any(delta) and np.all(pdf > 0)
    assert np.all(np.sign(wi[:, 2]) != np.sign(GLASS_WO[wo][2]))
    np.testing.assert_allclose(weight, np.tile(color, (n, 1)), rtol=1e-9)
    f, p = b.eval(wi)
    f_adj, _ = b.eval(wi, IMPORTANCE)
    np.testing.assert_allclose(f, np.tile(color / np.pi, (n, 1)), rtol=1e-9)
    np.testing.assert_allclose(f_adj, f, rtol=1e-9)
    np.testing.assert_allclose(p, np.abs(wi[:, 2]) / np.pi, rtol=1e-9)
    # Nothing on wo's side.
    f_same, p_same = b.eval(wi * np.array([1.0, 1.0, -1.0]))
    assert np.all(f_same == 0) and np.all(p_same == 0)


@pytest.mark.parametrize("wo", sorted(GLASS_WO))
@pytest.mark.parametrize("roughness", [0.0, 0.3])
def test_refraction_bsdf_only_refracts_without_fresnel(wo, roughness):
    """Refraction BSDF (Cycles' refraction closure, Fresnel NONE): every sample leaves on the
    other side; a smooth one carries weight 1 (no 1 - F) except at total internal
    reflection, where it has nothing; a rough one never gains energy, and refracts more
    than the Glass BSDF's refracted part."""
    params = dict(GLASS["refraction_r03"], roughness=roughness)
    n = 100_000
    u = np.random.default_rng(12).random((n, 3))
    b = make_bsdf(params, GLASS_WO[wo], n)
    wi, weight, pdf, delta = b.sample(u)
    ok = np.any(weight > 0, axis=1)
    assert np.all(np.sign(wi[ok, 2]) != np.sign(GLASS_WO[wo][2]))
    cos_o = abs(normalize(np.asarray([GLASS_WO[wo]], float))[0, 2])
    tir = GLASS_WO[wo][2] < 0 and 1.5 ** 2 * (1 - cos_o ** 2) >= 1
    mean = weight.mean(axis=0)
    if roughness == 0.0:
        assert np.all(delta)
        np.testing.assert_allclose(weight, 0.0 if tir else 1.0, atol=1e-6)
    else:
        assert not np.any(delta) and np.all(mean <= 1.0 + 1e-9)
        glass = make_bsdf(dict(params, refraction_only=0.0), GLASS_WO[wo], n)
        wi_g, w_g, _, _ = glass.sample(u)
        through = np.sign(wi_g[:, 2]) != np.sign(GLASS_WO[wo][2])
        assert np.all(mean > w_g[through].sum(axis=0) / n)
    # Nothing is reflected: f = 0 on wo's side.
    same = normalize(np.random.default_rng(13).normal(size=(n, 3)))
    same[:, 2] = np.abs(same[:, 2]) * np.sign(GLASS_WO[wo][2])
    assert np.all(b.eval(same)[0] == 0)


@pytest.mark.parametrize("case", ["translucent", "translucent_layered", "beckmann_metal_r04",
                                  "beckmann_principled_r04", "coat_principled", "coat_tinted_metal"])
def test_reverse_pdf_is_the_swapped_pdf(case):
    """eval(reverse=True) (VCM's reverse pdf) equals the pdf of a BSDF built with wo and wi
    swapped, across the surface too (flat normals)."""
    rng = np.random.default_rng(14)
    n = 5000
    mats = Materials.from_rows([CASES[case]])
    z = np.tile([0.0, 0.0, 1.0], (n, 1))
    wo = normalize(rng.normal(size=(n, 3)))
    wi = normalize(rng.normal(size=(n, 3)))
    _, _, rev = BSDF(mats, np.zeros(n, np.int64), wo, z, z).eval(wi, reverse=True)
    _, swapped = BSDF(mats, np.zeros(n, np.int64), wi, z, z).eval(wo)
    np.testing.assert_allclose(rev, swapped, rtol=1e-9, atol=1e-12)
    if case.startswith("translucent"):
        assert np.any((np.sign(wo[:, 2]) != np.sign(wi[:, 2])) & (rev > 0))


@pytest.mark.parametrize("alpha", [0.1, 0.3, 0.6, 1.0])
def test_beckmann_distribution_and_smith_lambda(alpha):
    """The Beckmann D is a distribution of normals (int D cos = 1); Cycles' rational Lambda
    (Walter et al. 2007, eq. 27 as 1 / G1 - 1) is within 0.5 % of the exact erf form in G1;
    and with it the visible normals of a direction integrate to ~1 (int G1 (wo.h)+ D / wo.z)."""
    from scipy.special import erf
    a2 = np.full(1, alpha * alpha)
    theta = (np.arange(20000) + 0.5) / 20000 * (np.pi / 2)
    h = np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], axis=1)
    d = beckmann_d(h, np.full(len(h), alpha * alpha))
    total = np.sum(d * np.cos(theta) * np.sin(theta)) * 2 * np.pi * (np.pi / 2) / len(theta)
    assert abs(total - 1.0) < 1e-4, total
    cos_o = np.linspace(0.05, 1.0, 40)
    w = np.stack([np.sqrt(1 - cos_o ** 2), np.zeros_like(cos_o), cos_o], axis=1)
    a = cos_o / (alpha * np.sqrt(np.maximum(1 - cos_o ** 2, 1e-30)))
    exact = 0.5 * (erf(a) - 1.0) + np.exp(-a * a) / (2.0 * a * np.sqrt(np.pi))
    g1_exact, g1 = 1 / (1 + exact), 1 / (1 + beckmann_lambda(w, np.full(len(w), alpha * alpha)))
    assert np.all(np.abs(g1 / g1_exact - 1) < 5e-3), np.max(np.abs(g1 / g1_exact - 1))
    # Visible-normal normalisation for one grazing and one steep direction (MC over h ~ D cos).
    u = np.random.default_rng(15).random((400_000, 2))
    m = beckmann_sample(np.full(len(u), alpha), u)       # density D(h) h.z
    for wo in ((0.9, 0.0, np.sqrt(1 - 0.81)), (0.3, 0.0, np.sqrt(1 - 0.09))):
        wo = np.asarray(wo)
        lam = beckmann_lambda(wo[None], a2)[0]
        proj = np.maximum(m @ wo, 0.0) / m[:, 2]         # (wo.h)+ / h.z, to integrate against D h.z
        assert abs(proj.mean() / ((1 + lam) * wo[2]) - 1) < 0.01


def test_beckmann_is_not_ggx():
    """At the same roughness Beckmann's highlight is narrower in the tails than GGX's: the
    two lobes differ (the conformance highlight was 11x the noise when Beckmann was GGX)."""
    n = 2000
    wi = normalize(np.random.default_rng(16).normal(size=(n, 3)) * [1, 1, 0.2] + [0, 0, 1])
    params = CASES["beckmann_metal_r04"]
    fb = make_bsdf(params, WO["normal"], n).eval(wi)[0]
    fg = make_bsdf(dict(params, beckmann=0.0), WO["normal"], n).eval(wi)[0]
    assert np.max(np.abs(fb - fg) / np.maximum(fg, 1e-12)) > 0.3


def test_coat_layers_as_cycles():
    """At normal view: the coat's share of the lobe choice follows c F(1) and everything
    under it is times A = (1 - c F(1)) (1 - c + c tint^1) (no refraction at normal view);
    a smooth coat (roughness < sqrt(DELTA_ALPHA)) is a delta lobe of weight c F(cos)."""
    n = 200_000
    rng = np.random.default_rng(18)
    plain = dict(base_color=(0.5, 0.5, 0.5), specular=0.0)
    tint = np.array([0.8, 0.5, 0.3])
    coated = dict(plain, coat=0.6, coat_roughness=0.0, coat_ior=1.5, coat_tint=tuple(tint))
    f0 = 0.04
    u = rng.random((n, 3))
    b = make_bsdf(coated, (0.0, 0.0, 1.0), n)
    wi, w, pdf, delta = b.sample(u)
    a = (1 - 0.6 * f0) * (1 - 0.6 + 0.6 * tint)
    expect = 0.6 * f0 + 0.5 * a                      # coat mirror + attenuated Lambert
    mean, err = w.mean(axis=0), w.std(axis=0) / np.sqrt(n)
    assert np.all(np.abs(mean - expect) < 5 * err + 1e-6), (mean, expect)      # float32 colours
    assert np.any(delta) and np.allclose(w[delta], 0.6 * f0 / b.p[0, 5], rtol=1e-6)
    assert not np.all(b.delta_only)
    f_plain, _ = make_bsdf(plain, (0.0, 0.0, 1.0), 10).eval(wi[~delta][:10])
    f_coated, _ = make_bsdf(coated, (0.0, 0.0, 1.0), 10).eval(wi[~delta][:10])
    np.testing.assert_allclose(f_coated, f_plain * a, rtol=1e-5)


@pytest.mark.parametrize("case", ["glass_r03", "refraction_r03"])
@pytest.mark.parametrize("wo", sorted(GLASS_WO))
def test_beckmann_glass_sampling_matches_pdf(case, wo):
    """Glass / Refraction BSDF with the Beckmann distribution (facets drawn with density
    D h.z, which can face away from wo: those samples fail).  At normal incidence the
    refracted lobe is narrow (Beckmann has short tails): a 24 x 24 quadrature per cell."""
    params = dict(GLASS[case], beckmann=1.0, roughness=0.4)
    p_value = chi2_test(params, GLASS_WO[wo], ires=24 if wo == "normal" else 12)
    alpha = 1 - (1 - 0.01) ** (1 / 6)
    assert p_value > alpha, f"chi-square p = {p_value:.2e}"


@pytest.mark.parametrize("case", ["principled_r05", "principled_r03", "beckmann_principled_r04",
                                  "translucent_layered", "coat_principled", "coat_tinted_metal"])
def test_layered_adjoint_is_the_transpose(case):
    """The diffuse base under the specular layer, and the base under a coat, are attenuated
    for the camera-side direction only, as Cycles' Principled BSDF (closure_layering_weight
    of the layer's albedo at the view): not reciprocal, and the adjoint (photons, light
    subpaths), built at wo, equals the radiance BSDF built at wi with the roles swapped (flat
    normals)."""
    rng = np.random.default_rng(19)
    n = 5000
    mats = Materials.from_rows([CASES[case]])
    z = np.tile([0.0, 0.0, 1.0], (n, 1))
    wo = normalize(rng.normal(size=(n, 3)) * [1, 1, 0.3] + [0, 0, 0.5])
    wi = normalize(rng.normal(size=(n, 3)) * [1, 1, 0.3] + [0, 0, 0.5])
    f_adj, _ = BSDF(mats, np.zeros(n, np.int64), wo, z, z).eval(wi, IMPORTANCE)
    f_rad, _ = BSDF(mats, np.zeros(n, np.int64), wi, z, z).eval(wo)
    np.testing.assert_allclose(f_adj, f_rad, rtol=1e-9, atol=1e-12)
    f_fwd, _ = BSDF(mats, np.zeros(n, np.int64), wo, z, z).eval(wi)
    assert np.max(np.abs(f_fwd - f_rad)) > 1e-3          # ... and it is not symmetric


@pytest.mark.parametrize("wo", sorted(WO))
def test_layered_diffuse_as_cycles(wo):
    """Under a smooth specular layer (a mirror: eval is the diffuse base alone) the base is
    Lambertian in wi with weight base (1 - s F(wo)) for radiance, and base (1 - s F(wi)) in the
    adjoint: Cycles' Principled diffuse closure, weighted once for the view."""
    params = dict(base_color=(0.5, 0.3, 0.2), roughness=0.0, specular=1.0, ior=1.5)
    n = 2000
    b = make_bsdf(params, WO[wo], n)
    wi = normalize(np.random.default_rng(20).normal(size=(n, 3)) * [1, 1, 0.5])
    wi[:, 2] = np.abs(wi[:, 2]) + 1e-3
    wi = normalize(wi)
    base = np.array([0.5, 0.3, 0.2], np.float32).astype(np.float64)
    cos_o = normalize(np.asarray([WO[wo]], float))[0, 2]
    f, _ = b.eval(wi)
    expect = base / np.pi * (1.0 - fresnel_dielectric(np.array([cos_o]), np.array([1.5])))[0]
    np.testing.assert_allclose(f, np.tile(expect, (n, 1)), rtol=1e-9)
    f_adj, _ = b.eval(wi, IMPORTANCE)
    expect_adj = base[None] / np.pi * (1.0 - fresnel_dielectric(wi[:, 2], np.full(n, 1.5)))[:, None]
    np.testing.assert_allclose(f_adj, expect_adj, rtol=1e-9)


@pytest.mark.parametrize("params", [CASES["principled_r05"], CASES["beckmann_principled_r04"],
                                    dict(CASES["principled_r03"], ior=1.33)])
def test_layer_albedo_is_the_rough_lobes(params):
    """E(v), the layer albedo the base is attenuated by, is the rough lobe's Fresnel-weighted
    albedo over its albedo with F = 1 (Cycles' estimate for an energy-preserving lobe): within
    0.3 % of a 400k-sample estimate at a steep view and 2 % at a grazing one (the table's
    interpolation: +1.1 % at cos 0.16, roughness 0.5), and never below the single-scatter
    lobe's own albedo (so a white base never gains energy)."""
    rng = np.random.default_rng(21)
    n = 400_000
    for wo in ((0.3, 0.0, 0.95), (0.95, 0.0, 0.15)):
        lobe = make_bsdf(dict(params, base_color=(0, 0, 0)), wo, n)
        _, w, _, _ = lobe.sample(rng.random((n, 3)))
        white = make_bsdf(dict(params, base_color=(0, 0, 0), ior=1e6), wo, n)     # F = 1
        _, w1, _, _ = white.sample(rng.random((n, 3)))
        e_ss, e_1 = w[:, 0].mean() * 1.0, w1[:, 0].mean()
        expect = e_ss / min(e_1, 1.0)
        tol = 3e-3 if wo[2] > 0.5 else 2e-2
        assert abs(lobe.e_wo[0] / expect - 1.0) < tol, (wo, lobe.e_wo[0], expect)
        assert lobe.e_wo[0] >= e_ss - 4.0 * w[:, 0].std() / np.sqrt(n)     # (equal where e_1 >= 1)


def test_default_coat_is_a_sharp_ggx_lobe():
    """Blender's default coat roughness 0.03 (alpha 9e-4, below DELTA_ALPHA) is a GGX lobe, as
    in Cycles (only alpha^2 <= 1e-7 is singular there): light sampling sees its highlight of a
    point lamp, c F D G2 / (4 cos_o cos_i) at the mirror direction, where a mirror had nothing;
    and it reflects what the mirror did (c F(cos), within 0.5 %) for the light it samples."""
    from kaustika.core.bsdf import COAT_DELTA_ALPHA, DELTA_ALPHA
    alpha = 0.03 ** 2
    assert COAT_DELTA_ALPHA < alpha < DELTA_ALPHA
    coated = dict(base_color=(0.0, 0.0, 0.0), specular=0.0, coat=1.0, coat_roughness=0.03, coat_ior=1.5)
    n = 200_000
    for wo in ((0.0, 0.0, 1.0), (0.6, 0.0, 0.8)):
        wo = normalize(np.asarray([wo], float))
        b = make_bsdf(coated, wo[0], n)
        assert not np.any(b.coat_delta) and not np.any(b.delta_only)
        mirror = wo * [-1.0, -1.0, 1.0]
        f, pdf = b.view(np.arange(1)).eval(mirror)
        c = wo[0, 2]
        h = np.array([[0.0, 0.0, 1.0]])
        lam = ggx_lambda(wo, np.array([alpha * alpha]))
        peak = (fresnel_dielectric(np.array([c]), np.array([1.5])) * ggx_d(h, np.array([alpha * alpha]))
                / ((1.0 + 2.0 * lam) * 4.0 * c * c))[0]
        np.testing.assert_allclose(f[0], peak, rtol=1e-6)
        assert peak > 1e3 and pdf[0] > 1e4
        _, w, _, delta = b.sample(np.random.default_rng(22).random((n, 3)))
        assert not np.any(delta)
        expect = fresnel_dielectric(np.array([c]), np.array([1.5]))[0]
        assert abs(w[:, 0].mean() / expect - 1.0) < 5e-3, (w[:, 0].mean(), expect)
    # A coat below COAT_DELTA_ALPHA stays a mirror.
    smooth = make_bsdf(dict(coated, coat_roughness=0.01), (0.0, 0.0, 1.0), 10)
    assert np.all(smooth.coat_delta)
