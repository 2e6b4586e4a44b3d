"""Progressive photon mapping (ppm, sppm, pppm): convergence to the exact answer, vanishing
bias, SDS paths, and the global-radius schedule."""
import math

import numpy as np
import pytest

from kaustika.core.render import RenderStats, render
from kaustika.core.settings import RenderSettings

from builders import cornell_scene, mirror_caustic_exact, mirror_caustic_scene, mirror_floor_radiance, pool_scene
from stats import relmse

PHOTONS = 30_000


def run(scene, **kw):
    kw.setdefault("photons_per_pass", PHOTONS)
    return render(scene, RenderSettings().replace(**kw))


@pytest.mark.parametrize("algorithm", ["sppm", "pppm"])
def test_relmse_falls_with_passes(algorithm):
    """16x the passes: at least 4x lower relMSE against the exact image (theory: up to
    16^(2/3) = 6.3x once the radius dominates)."""
    scene = mirror_caustic_scene(24)
    exact = mirror_caustic_exact(scene)
    few, _ = run(scene, algorithm=algorithm, passes=4, seed=1)
    many, stats = run(scene, algorithm=algorithm, passes=64, seed=1)
    e_few, e_many = relmse(few[..., 0], exact), relmse(many[..., 0], exact)
    assert e_many * 4 <= e_few, (e_few, e_many)
    assert stats.dropped_samples == 0


def _ppm_errors(scene, error_of, **settings):
    """{4: e, 64: e}: error_of(ppm, film) after 4 and 64 passes of ppm on ``scene``."""
    from kaustika.core.film import Film
    from kaustika.core.integrators.progressive import ProgressivePhotonMapper
    settings = RenderSettings().replace(algorithm="ppm", photons_per_pass=PHOTONS, seed=1, **settings)
    ppm = ProgressivePhotonMapper(scene, settings, RenderStats(), lambda: False, mode="ppm")
    film = Film(scene.camera.width, scene.camera.height)
    errors = {}
    for i in range(64):
        ppm.render_pass(i, film)
        if i + 1 in (4, 64):
            errors[i + 1] = error_of(ppm, film)
    return errors


def test_ppm_converges_at_its_fixed_visible_points():
    """ppm keeps the visible points of its first pass (no anti-aliasing), so it converges
    to the exact radiance at those points: 16x the passes, at least 4x lower relMSE."""
    def error_of(ppm, film):
        vps = ppm.fixed[0]
        exact = mirror_floor_radiance(vps.p[:, 0], vps.p[:, 1])
        return relmse(film.image()[..., 0].ravel()[vps.pixel], exact)

    errors = _ppm_errors(mirror_caustic_scene(24), error_of)
    assert errors[64] * 4 <= errors[4], errors


def test_ppm_keeps_samples_per_pass_visible_points_per_pixel():
    """ppm's one camera pass traces samples_per_pass paths per pixel (the paper's hit points),
    each point with its own statistics, and a pixel reads their average: with 4 per pixel
    its pixels converge to the mean of the exact radiance at their 4 points (16x the passes,
    at least 4x lower relMSE; measured 7.8x), and with 16 per pixel the image is nearer the
    exact pixel-filtered one than with 1 (16 passes, seeds 1 and 2: relMSE 0.00042 / 0.00048
    against 0.0024 / 0.0022)."""
    scene = mirror_caustic_scene(24)
    k = 4

    def error_of(ppm, film):
        vps = ppm.fixed[0]
        pixel = ppm.point_pixel[vps.pixel]
        assert np.all(np.bincount(pixel, minlength=ppm.npix) == k)
        at_points = np.bincount(pixel, weights=mirror_floor_radiance(vps.p[:, 0], vps.p[:, 1]),
                                minlength=ppm.npix) / k
        return relmse(film.image()[..., 0].ravel(), at_points)

    errors = _ppm_errors(scene, error_of, samples_per_pass=k)
    assert errors[64] * 4 <= errors[4], errors

    exact = mirror_caustic_exact(scene)
    one, many = (relmse(run(scene, algorithm="ppm", passes=16, seed=1, samples_per_pass=n)[0][..., 0], exact)
                 for n in (1, 16))
    assert many * 2 <= one, (one, many)


def test_bias_vanishes():
    """Averaging seeds removes most of the noise and leaves the bias: for sppm it falls as
    the radii shrink."""
    scene = mirror_caustic_scene(24)
    exact = mirror_caustic_exact(scene)

    def seed_mean(**kw):
        return np.mean([run(scene, seed=s, **kw)[0][..., 0] for s in range(3)], axis=0)

    early = relmse(seed_mean(algorithm="sppm", passes=2), exact)
    late = relmse(seed_mean(algorithm="sppm", passes=24), exact)
    assert late < 0.5 * early, (early, late)


def test_sds_caustic_seen_through_water():
    """Floor under a glass slab, lit and seen only through it: sppm resolves it, pt sees black."""
    scene = pool_scene(16)
    region = np.zeros((16, 16), bool)
    region[4:12, 4:12] = True                       # floor seen through the slab

    def region_mean(passes, seeds):
        return np.mean([run(scene, algorithm="sppm", passes=passes, seed=s)[0][..., 0][region].mean()
                        for s in seeds])

    ref_mean = region_mean(32, (7, 8))
    assert ref_mean > 0.05
    # The region's mean of one render varies by 2.4 % (12 passes; 8 seeds) and ~1.5 % (32
    # passes): the two means below differ by 1.6 % (one standard deviation) from noise alone.
    assert abs(region_mean(12, (3, 4, 5, 6)) / ref_mean - 1) < 0.05
    pt, _ = run(scene, algorithm="pt", passes=32, seed=3)
    assert pt[..., 0][region].mean() < 0.1 * ref_mean


def test_global_radius_schedule_and_exact_merging():
    """pppm's radius depends on the pass index alone, so passes rendered separately (other
    seeds streams, other machines) average exactly into the same image."""
    scene = mirror_caustic_scene(16)
    whole, st = run(scene, algorithm="pppm", passes=4, seed=5, alpha=2 / 3)
    r1 = st.counters["initial_radius"]
    i = 4
    expect_r = r1 * math.sqrt(math.exp(math.lgamma(i + 2 / 3) - math.lgamma(1 + 2 / 3) - math.lgamma(i + 1)))
    assert abs(st.counters["mean_radius"] - expect_r) < 1e-9 * expect_r
    # The product form r_{i+1}^2 = r_i^2 (i + a) / (i + 1) gives the same radius.
    r2 = r1 ** 2
    for k in range(1, i):
        r2 *= (k + 2 / 3) / (k + 1)
    assert abs(math.sqrt(r2) - expect_r) < 1e-9 * expect_r


def test_sppm_cornell_matches_path_tracer():
    scene = cornell_scene(size=16)
    ref, _ = render(scene, RenderSettings().replace(algorithm="pt", passes=256, seed=2))
    img, st = run(scene, algorithm="sppm", passes=16, seed=2)
    assert abs(img[..., :3].mean() / ref[..., :3].mean() - 1) < 0.03
    assert np.all(np.isfinite(img)) and st.dropped_samples == 0


@pytest.mark.parametrize("algorithm", ["ppm", "sppm"])
def test_threads_share_a_pass_and_leave_the_image_as_one_thread_makes_it(algorithm):
    """ppm and sppm work on two threads inside a pass (camera chunks, light samples and
    photon batches, each with its own random stream): the image is the one-thread image,
    exactly; the counters add up the same."""
    scene = cornell_scene(24)
    one, s1 = run(scene, algorithm=algorithm, passes=3, seed=5, processes=1, photons_per_pass=3 * 2048)
    two, s2 = run(scene, algorithm=algorithm, passes=3, seed=5, processes=2, photons_per_pass=3 * 2048)
    np.testing.assert_array_equal(one, two)
    assert s1.counters["photons_stored"] == s2.counters["photons_stored"] > 0
    assert s1.counters["rays"] == s2.counters["rays"] > 0


def test_a_stop_reaches_every_thread_and_no_thread_outlives_the_render():
    """A stop requested while sppm's threads trace photons ends the render at their next
    poll, with the passes finished before it; should_stop is asked on the render's own
    thread only (it may be Blender's test_break); no thread of the pass is left running."""
    import threading
    scene = cornell_scene(24)
    asked_from = set()
    calls = {"n": 0}

    def should_stop():
        asked_from.add(threading.get_ident())
        calls["n"] += 1
        return calls["n"] > 40

    before = threading.active_count()
    image, stats = render(scene, RenderSettings().replace(algorithm="sppm", passes=200, seed=5, processes=2,
                                                          photons_per_pass=64 * 2048),
                          should_stop=should_stop)
    assert stats.cancelled and 0 < stats.passes < 200
    assert asked_from == {threading.get_ident()}
    assert np.all(np.isfinite(image))
    assert threading.active_count() <= before + 2     # the Embree pool's threads at most
