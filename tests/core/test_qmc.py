"""core.qmc: the scrambled Sobol sample vectors of camera paths."""
from __future__ import annotations

import numpy as np
import pytest

from kaustika.core import qmc


def _is_net(u, m):
    """Whether the 2^m points u (2^m, 2) put one point in every elementary interval of
    volume 2^-m (a (0, m, 2)-net in base 2)."""
    n = 1 << m
    for k in range(m + 1):
        a = np.floor(u[:, 0] * (1 << k)).astype(np.int64)
        b = np.floor(u[:, 1] * (1 << (m - k))).astype(np.int64)
        if not np.all(np.bincount(a * (1 << (m - k)) + b, minlength=n) == 1):
            return False
    return True


def test_direction_numbers_are_sobols():
    """The first direction numbers of dimensions 1-3 are Sobol's m_k / 2^k: 1, 3, 5, 15; 1, 3,
    3, 9; 1, 3, 1, 5 (Joe and Kuo's table), dimension 0 the radical inverse."""
    v = qmc.DIRECTIONS[:, :4] / 2.0 ** 32 * 2.0 ** np.arange(1, 5)
    np.testing.assert_array_equal(v, [[1, 1, 1, 1], [1, 3, 5, 15], [1, 3, 3, 9], [1, 3, 1, 5]])


@pytest.mark.parametrize("m", [4, 8, 10])
def test_each_pixels_first_points_are_nets(m):
    """A pixel's first 2^m samples: the camera query's dimensions (0, 1) and a bounce query's
    warp columns (1, 2) are (0, m, 2)-nets, for every pixel and seed (Owen scrambling keeps
    the net, the shuffle picks an aligned block of the sequence)."""
    n = 1 << m
    for pixel, seed in ((0, 1), (12345, 7), (3, 2 ** 31 + 5)):
        s = qmc.PathSampler(np.full(n, pixel), np.arange(n), seed)
        assert _is_net(s.camera(4)[:, :2], m)
        assert _is_net(s.bounce(3, qmc.BSDF, np.arange(n), 3)[:, 1:], m)
        assert _is_net(s.bounce(0, qmc.LIGHT, np.arange(n), 3)[:, 1:], m)


def test_points_are_uniform_and_queries_independent():
    """Over many pixels the numbers are uniform in [0, 1) in every column, and two queries
    of the same paths (a bounce's light and BSDF samples, two bounces) are uncorrelated:
    chi-square of 16 bins, correlations within 4.5 standard errors of 0."""
    n = 1 << 16
    pixels = np.arange(n) % 4096
    index = np.arange(n) // 4096
    s = qmc.PathSampler(pixels, index, 11)
    paths = np.arange(n)
    light = s.bounce(0, qmc.LIGHT, paths, 3)
    bsdf = s.bounce(0, qmc.BSDF, paths, 3)
    later = s.bounce(1, qmc.BSDF, paths, 3)
    cam = s.camera(4)
    for u in (light, bsdf, later, cam):
        assert u.min() >= 0.0 and u.max() < 1.0
        for col in u.T:
            counts = np.bincount(np.floor(col * 16).astype(int), minlength=16)
            chi2 = np.sum((counts - n / 16) ** 2 / (n / 16))
            assert chi2 < 50.0, chi2          # 15 dof: p ~ 1e-5
    bound = 4.5 / np.sqrt(n)
    for a, b in ((light, bsdf), (bsdf, later), (cam[:, :3], bsdf)):
        for i in range(3):
            for j in range(3):
                assert abs(np.corrcoef(a[:, i], b[:, j])[0, 1]) < bound


def test_paths_take_their_own_rows():
    """A query of some paths gives those paths' rows of the query of all of them."""
    s = qmc.PathSampler(np.arange(100), np.arange(100) % 7, 3)
    full = s.bounce(2, qmc.ROULETTE, np.arange(100), 1)
    some = np.array([5, 17, 99, 0])
    np.testing.assert_array_equal(s.bounce(2, qmc.ROULETTE, some, 1), full[some])


def test_stratification_lowers_the_error_of_a_smooth_integral():
    """The point of it: 256 samples of a smooth 2-D integrand (int x y over the unit square
    = 1/4) per pixel have at least 20x less squared error over 512 pixels than independent
    numbers' (an Owen-scrambled net's variance falls as N^-3 for smooth integrands)."""
    pixels, spp = 512, 256
    s = qmc.PathSampler(np.repeat(np.arange(pixels), spp), np.tile(np.arange(spp), pixels), 5)
    u = s.bounce(0, qmc.BSDF, np.arange(pixels * spp), 3)[:, 1:]
    est = (u[:, 0] * u[:, 1]).reshape(pixels, spp).mean(axis=1)
    rng = np.random.default_rng(5)
    v = rng.random((pixels * spp, 2))
    est_mc = (v[:, 0] * v[:, 1]).reshape(pixels, spp).mean(axis=1)
    assert abs(est.mean() - 0.25) < 4 * est.std() / np.sqrt(pixels) + 1e-12
    assert np.mean((est - 0.25) ** 2) * 20 < np.mean((est_mc - 0.25) ** 2)


def test_many_samples_of_a_pixel_are_one_set():
    """A pixel's final-gather rays over its samples (sample s's ray r: point s R + r) are one
    Sobol set: 16 samples of 16 rays make a (0, 8, 2)-net in the warp columns."""
    samples, rays = 16, 16
    s = qmc.PathSampler(np.full(samples, 42), np.arange(samples), 9)
    u = s.many(1, qmc.GATHER, np.arange(samples), rays)
    assert u.shape == (samples * rays, 3)
    assert _is_net(u[:, 1:], 8)
    np.testing.assert_array_equal(s.many(1, qmc.GATHER, np.array([3]), rays), u[3 * rays:4 * rays])
