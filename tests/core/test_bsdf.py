"""BSDF sampling against its pdf (Mitsuba's chi-square protocol) and energy bounds."""
import numpy as np
import pytest

from kaustika.core.bsdf import BSDF, fresnel_dielectric
from kaustika.core.sampling import normalize
from kaustika.core.scene import Materials

from chi2 import chi2_directions

CASES = {
    "diffuse": dict(base_color=(0.8, 0.8, 0.8), specular=0.0),
    "principled_r05": dict(base_color=(0.5, 0.3, 0.2), roughness=0.5, specular=1.0),
    "principled_r03": dict(base_color=(0.1, 0.1, 0.1), roughness=0.3, specular=1.0),
    "metal_r03": dict(base_color=(0.9, 0.6, 0.3), metallic=1.0, roughness=0.3),
    "metal_r035": dict(base_color=(0.9, 0.9, 0.9), metallic=1.0, roughness=0.35),
    "half_metal": dict(base_color=(0.7, 0.7, 0.7), metallic=0.5, roughness=0.4, specular=1.0),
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


def chi2_test(params, wo, samples=200_000, seed=1):
    """The BSDF's sampled directions (non-delta lobes) against its pdf."""
    rng = np.random.default_rng(seed)
    bsdf = make_bsdf(params, wo, samples)
    wi, weight, pdf, delta = bsdf.sample(rng.random((samples, 3)))
    keep = ~delta & np.any(weight > 0, axis=1)
    return chi2_directions(wi[keep], lambda d: make_bsdf(params, wo, len(d)).eval(d)[1], samples)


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

    def skewed(self, wi, adjoint=False):
        f, p = orig(self, wi, adjoint)
        return f, p * (1.0 / 3.0 + np.abs(self._local(wi)[:, 2]))   # still integrates to 1
    monkeypatch.setattr(mod.BSDF, "eval", skewed)
    assert chi2_test(CASES["diffuse"], WO["normal"]) < 1e-6


@pytest.mark.parametrize("case", sorted(CASES))
def test_sample_weight_is_f_cos_over_pdf(case):
    rng = np.random.default_rng(3)
    n = 4000
    bsdf = make_bsdf(CASES[case], WO["normal"], n)
    wi, weight, pdf, delta = bsdf.sample(rng.random((n, 3)))
    f, p = bsdf.eval(wi)
    ok = ~delta & (pdf > 0)
    expect = f[ok] * (np.abs(wi[ok, 2]) / p[ok])[:, None]
    np.testing.assert_allclose(weight[ok], expect, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(pdf[ok], p[ok], rtol=1e-9)


@pytest.mark.parametrize("params,expect", [
    (dict(base_color=(1, 1, 1), specular=0.0), 1.0),                       # Lambert, albedo 1
    (dict(base_color=(1, 1, 1), transmission=1.0, roughness=0.0, ior=1.5), 1.0),   # clear glass
    (dict(base_color=(1, 1, 1), metallic=1.0, roughness=0.0), 1.0),        # perfect mirror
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
