"""The camera kernel's pixel filter: sub-pixel offsets distributed as the window itself."""
import numpy as np
import pytest
from scipy import integrate, stats

from kaustika.core.camera import CameraRays, blackman_harris
from kaustika.core.scene import Camera


def film_offsets(width: float, n: int, seed: int) -> np.ndarray:
    """x offsets (pixels) of n rays through pixel 0 of a 1x1 orthographic film one unit wide,
    recovered from the ray origins."""
    cam = CameraRays(Camera(kind="ORTHO", frame=(-0.5, -0.5, 0.5, 0.5), width=1, height=1), width)
    u = np.random.default_rng(seed).random((n, 2))
    origins, _, _, _ = cam.generate(np.zeros(n, np.int64), u)
    return origins[:, 0]          # film x in [-0.5, 0.5] per pixel; the pixel centre is 0


@pytest.mark.parametrize("width", [1.5, 0.75, 3.0])
def test_filter_offsets_follow_blackman_harris(width):
    span = 2.0 * width
    x = film_offsets(width, 400_000, seed=int(width * 10))
    assert np.all(np.abs(x) <= 0.5 * span + 1e-12)
    edges = np.linspace(-0.5 * span, 0.5 * span, 41)
    observed, _ = np.histogram(x, edges)
    total = integrate.quad(lambda t: blackman_harris(np.array(t), span), -0.5 * span, 0.5 * span)[0]
    expected = np.array([integrate.quad(lambda t: blackman_harris(np.array(t), span), a, b)[0]
                         for a, b in zip(edges[:-1], edges[1:])]) / total * len(x)
    keep = expected > 5.0       # chi-square needs populated bins; the window's tails are almost empty
    chi2 = np.sum((observed[keep] - expected[keep]) ** 2 / expected[keep])
    assert stats.chi2.sf(chi2, np.count_nonzero(keep) - 1) > 1e-3
    assert abs(np.var(x) / np.sum(expected * ((edges[:-1] + edges[1:]) / 2) ** 2 / len(x)) - 1.0) < 0.01


def test_box_filter_is_uniform_over_the_pixel():
    x = film_offsets(0.0, 100_000, seed=3)
    assert np.all(np.abs(x) <= 0.5)
    observed, _ = np.histogram(x, np.linspace(-0.5, 0.5, 21))
    assert stats.chisquare(observed).pvalue > 1e-3
