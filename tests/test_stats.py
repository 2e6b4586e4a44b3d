"""The statistics the render tests rely on must detect what they claim to detect."""
import numpy as np

import stats as S


def noisy(mean_img, sigma, rng):
    return mean_img + rng.normal(0.0, sigma, mean_img.shape)


def test_metrics_basic():
    r = np.full((4, 4, 3), 2.0)
    x = r + 0.1
    assert np.isclose(S.rmse(x, r), 0.1)
    assert np.isclose(S.mean_difference(x, r), 0.1)
    assert np.isclose(S.relmse(x, r), 0.01 / 4.01)
    # alpha is ignored
    assert np.isclose(S.relmse(np.concatenate([x, np.zeros((4, 4, 1))], -1), r), 0.01 / 4.01)


def test_mean_test_accepts_unbiased_and_rejects_biased():
    rng = np.random.default_rng(0)
    truth = rng.uniform(0.2, 2.0, (64, 64, 3))
    zs = [S.mean_test(noisy(truth, 0.3, rng), noisy(truth, 0.1, rng)).z for _ in range(200)]
    assert 0.8 < np.std(zs) < 1.2 and abs(np.mean(zs)) < 0.25
    biased = S.mean_test(noisy(truth * 1.02, 0.3, rng), noisy(truth, 0.1, rng))
    assert abs(biased.z) > 4 and not biased.ok(rel_tol=0.01)
    assert S.mean_test(noisy(truth, 0.3, rng), noisy(truth, 0.1, rng)).ok(rel_tol=0.01)


def test_constant_test():
    rng = np.random.default_rng(1)
    img = rng.exponential(2.0, (64, 64, 3))
    assert abs(S.constant_test(img, 2.0).z) < 4
    assert abs(S.constant_test(img * 1.1, 2.0).z) > 4


def test_relmse_noise_ratio_detects_pixel_bias():
    rng = np.random.default_rng(2)
    truth = rng.uniform(0.2, 2.0, (64, 64, 3))
    xs = [noisy(truth, 0.2, rng) for _ in range(2)]
    rs = [noisy(truth, 0.05, rng) for _ in range(2)]
    ok = S.relmse_noise_ratio(xs, rs)
    assert 0.9 < ok.ratio < 1.1, ok
    # a +-20 % per-pixel pattern with zero mean: invisible to the mean test, not to this one
    pattern = 1.0 + 0.2 * np.where(rng.random(truth.shape) < 0.5, 1.0, -1.0)
    bad = S.relmse_noise_ratio([noisy(truth * pattern, 0.2, rng) for _ in range(2)], rs)
    assert bad.ratio > 1.5, bad
