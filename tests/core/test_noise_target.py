"""The noise target (issue 18 item 5): the film's own relMSE estimate from two halves of the
passes (core.film), and the render that stops once it reaches the target (core.render).

The estimate is checked against what ``kaustika report`` measures: relMSE against a long
reference render of the same algorithm, less the reference's own noise (its own estimate,
so a reference 8x longer than the image still counts only what the image's noise puts in).
"""
import math

import numpy as np
import pytest

from kaustika.core import film as core_film
from kaustika.core.film import Film
from kaustika.core.settings import MIN_NOISE_PASSES
from kaustika.core.render import render, render_film
from kaustika.core.scene import Materials, Scene
from kaustika.core.settings import RenderSettings, SettingsError
from kaustika.engine import metrics

import stats as test_stats
from builders import box, cornell_scene, geometry, quad
from stats import relmse

PHOTONS = 3000      # pppm's photons per pass: cheap passes, the test is about their noise
REFERENCE_FACTOR = 8


def glass_cornell_scene(size=16):
    """cornell_scene's box and area light with a glass block (IOR 1.5) in the middle of the
    room: its caustic on the floor is what pt finds only through rare paths (fireflies)."""
    base = cornell_scene(size=size)
    white, red, green, glass = 0, 1, 2, 3
    parts = [
        (quad((0, 0, 0), (1, 0, 0), (0, 1, 0)), white),          # floor
        (quad((0, 0, 1), (0, 1, 0), (1, 0, 0)), white),          # ceiling
        (quad((0, 1, 0), (1, 0, 0), (0, 0, 1)), white),          # back wall
        (quad((0, 0, 0), (0, 0, 1), (0, 1, 0)), red),
        (quad((1, 0, 0), (0, 1, 0), (0, 0, 1)), green),
        (quad((0, 0, 0), (0, 0, 1), (1, 0, 0))[::-1], white),    # front wall behind the camera
        (box((0.35, 0.45, 0.3), (0.65, 0.75, 0.5)), glass),
    ]
    materials = Materials.from_rows([
        dict(name="white", base_color=(0.73, 0.73, 0.73), specular=0.0),
        dict(name="red", base_color=(0.65, 0.05, 0.05), specular=0.0),
        dict(name="green", base_color=(0.12, 0.45, 0.15), specular=0.0),
        dict(name="glass", base_color=(1, 1, 1), transmission=1.0, roughness=0.0, ior=1.5),
    ])
    return Scene(geometry=geometry(parts), materials=materials, lights=base.lights, camera=base.camera)


SCENES = {
    "cornell": lambda: cornell_scene(size=16),
    "glass": glass_cornell_scene,
    "lamp": lambda: cornell_scene(size=16, light="point"),   # a point lamp under the ceiling
}


def _settings(algorithm, **values):
    return RenderSettings.from_mapping({"algorithm": algorithm, "processes": 1, "photons_per_pass": PHOTONS,
                                        **values})


def _noise_of(image, reference, reference_stats) -> float:
    """relMSE of ``image`` against ``reference``, less the reference's own noise."""
    return relmse(image, reference) - reference_stats.noise_estimate


def test_relmse_epsilon_is_the_reports():
    """The estimate uses the epsilon of the relMSE that ``kaustika report`` measures."""
    assert core_film.RELMSE_EPS == metrics.EPS == test_stats.EPS


def test_estimate_is_unbiased_against_a_long_reference():
    """Eight 16-pass pt renders of a closed box against a 512-pass reference.  The film's
    variance (its halves' difference) over the reference's r^2 + eps has the expectation of
    the relMSE measured against the reference less the reference's own noise: z <= 4 from the
    per-seed spread of the difference.  The estimate itself, whose denominator stands in for
    r^2 (core.film), is within 15 % of the measured relMSE."""
    scene = cornell_scene(size=16)
    reference_film, _ = render_film(scene, _settings("pt", passes=512, seed=1000))
    reference = reference_film.image()
    denominator = test_stats.rgb(reference).reshape(-1, 3) ** 2 + test_stats.EPS
    reference_noise = float(np.mean(reference_film.variance_estimate() / denominator))
    with_reference, estimated, measured = [], [], []
    for seed in range(8):
        film, st = render_film(scene, _settings("pt", passes=16, seed=seed))
        with_reference.append(float(np.mean(film.variance_estimate() / denominator)))
        estimated.append(st.noise_estimate)
        measured.append(relmse(film.image(), reference) - reference_noise)
    with_reference, estimated, measured = np.array(with_reference), np.array(estimated), np.array(measured)
    difference = with_reference - measured
    z = difference.mean() / (difference.std(ddof=1) / math.sqrt(difference.size))
    print(f"variance / (r^2 + eps) {with_reference.mean():.5f}, estimate {estimated.mean():.5f}, measured "
          f"{measured.mean():.5f} (reference noise {reference_noise:.2g}), z = {z:+.2f}")
    assert abs(z) <= 4.0
    assert abs(estimated.mean() / measured.mean() - 1.0) <= 0.15


def test_halves_of_worker_passes_and_parts_add_up():
    """A pass rendered elsewhere (a worker's one-pass film) goes to the half with fewer
    passes; films with halves (a part) add theirs.  Both give the estimate of one film that
    rendered every pass itself: the halves are the same sums either way."""
    rng = np.random.default_rng(5)
    pixel = np.arange(16)
    passes = [rng.exponential(1.0, (16, 3)) for _ in range(6)]
    one = Film(4, 4)
    for radiance in passes:
        one.begin_pass()
        one.add_samples(pixel, radiance)
        one.end_pass()
    from_workers = Film(4, 4)
    for radiance in passes:
        worker = Film(4, 4)
        worker.add_samples(pixel, radiance)
        from_workers.add_sums(worker.sums())
    # Parts of passes 0, 1 | 2, 3 | 4, 5 each deal their first to A: the one film's halves.
    parts = []
    for share in (passes[0:2], passes[2:4], passes[4:6]):
        part = Film(4, 4)
        for radiance in share:
            part.begin_pass()
            part.add_samples(pixel, radiance)
            part.end_pass()
        parts.append(part)
    merged = Film(4, 4)
    for part in parts:
        merged.add_sums(part.sums())
    assert one.half_passes == from_workers.half_passes == [3, 3]
    assert merged.half_passes == [3, 3]
    assert one.relmse_estimate() == pytest.approx(from_workers.relmse_estimate(), rel=1e-12)
    assert one.relmse_estimate() == pytest.approx(merged.relmse_estimate(), rel=1e-12)


def test_worker_processes_fill_both_halves(monkeypatch):
    """Passes rendered by worker processes (core.processes) are dealt to the halves as they
    arrive: the halves stay within one pass of each other and the estimate is that of one
    process up to which passes went where (4 standard deviations of a 256-pixel estimate)."""
    import kaustika.core.render as core_render
    monkeypatch.setattr(core_render, "MIN_REMAINING_SECONDS", 0.0)
    scene = cornell_scene(size=16)
    one, one_stats = render_film(scene, _settings("pt", passes=12, seed=3))
    two, two_stats = render_film(scene, _settings("pt", passes=12, seed=3, processes=2))
    assert two_stats.counters.get("worker_passes", 0) >= 1
    assert sum(two.half_passes) == 12 and abs(two.half_passes[0] - two.half_passes[1]) <= 1
    print(f"one process {one_stats.noise_estimate:.4f}, two {two_stats.noise_estimate:.4f}")
    assert two_stats.noise_estimate == pytest.approx(one_stats.noise_estimate, rel=4 * math.sqrt(2 / 256))


def test_merged_parts_keep_their_halves(tmp_path):
    """A part file carries its film's halves (core.parts), so the merge of parts 1/3..3/3
    has both halves full and estimates as one machine rendering every pass does (up to
    which passes went where: 4 standard deviations of a 256-pixel estimate)."""
    from kaustika.core.parts import merge_parts, write_part
    scene = cornell_scene(size=16)
    _, one = render_film(scene, _settings("pt", passes=12, seed=3))
    paths = []
    for k in (1, 2, 3):
        settings = _settings("pt", passes=12, seed=3, part_count=3, part_index=k)
        film, st = render_film(scene, settings)
        paths.append(write_part(str(tmp_path / f"p{k}.kpart.npz"), film, scene, settings, st))
    merged = merge_parts(paths)
    assert merged.film.half_passes == [6, 6]
    estimate = merged.stats()["noise_estimate"]
    print(f"merged {estimate:.4f}, one machine {one.noise_estimate:.4f}")
    assert estimate == pytest.approx(one.noise_estimate, rel=4 * math.sqrt(2 / 256))


def test_splat_passes_count_in_their_half():
    """Light tracing adds splat passes to the film directly (film.splat_passes += 1): they
    count in the half of the pass that added them, so the halves normalise correctly."""
    rng = np.random.default_rng(6)
    pixel = np.arange(16)
    film = Film(4, 4)
    for _ in range(5):
        film.begin_pass()
        film.add_splats(pixel, rng.exponential(1.0, (16, 3)))
        film.splat_passes += 1
        film.end_pass()
    assert film.half_passes == [3, 2]
    assert film.sums()["b_splat_passes"] == 2
    # Identical passes: both halves equal the image, so there is no noise to estimate.
    same = Film(4, 4)
    radiance = rng.exponential(1.0, (16, 3))
    for _ in range(4):
        same.begin_pass()
        same.add_splats(pixel, radiance)
        same.splat_passes += 1
        same.end_pass()
    assert same.relmse_estimate() == pytest.approx(0.0, abs=1e-12)


def test_render_stops_at_the_target():
    scene = cornell_scene(size=16)
    # Reached after the minimum passes, so that one pass fewer tells (16 passes at seed 2).
    TARGET = 0.01
    reports = []
    image, st = render(scene, _settings("pt", passes=4096, noise_target=TARGET, seed=2),
                       on_pass=lambda image, progress: reports.append(progress))
    print(f"stopped after {st.passes} passes at relMSE {st.noise_estimate:.4f}; status '{reports[-1].message}'")
    assert st.stopped_by == "noise_target"
    assert st.noise_estimate <= TARGET
    assert MIN_NOISE_PASSES < st.passes < 4096
    # The status line has the estimate after every pass that has one (both halves filled).
    assert reports[0].noise_estimate is None and reports[-1].noise_estimate == pytest.approx(st.noise_estimate)
    assert f"relMSE {st.noise_estimate:.3g} (target {TARGET:.3g})" in reports[-1].message
    # One pass fewer is above the target: it stopped at the first pass that reached it.
    _, fewer = render(scene, _settings("pt", passes=st.passes - 1, seed=2))
    assert fewer.noise_estimate > TARGET
    assert fewer.stopped_by == "passes"
    assert fewer.as_dict()["stopped_by"] == "passes" and "noise_estimate" in fewer.as_dict()


def test_a_loose_target_still_renders_the_minimum_passes():
    """A few passes' estimate misses the rare paths that no pass found yet (core.film)."""
    _, st = render(cornell_scene(size=12), _settings("pt", passes=64, noise_target=100.0, seed=1))
    assert st.passes == MIN_NOISE_PASSES and st.stopped_by == "noise_target"


@pytest.mark.parametrize("name, algorithm, target", [
    ("cornell", "pt", 0.02), ("lamp", "pt", 0.05),
    ("cornell", "pppm", 0.01), ("glass", "pppm", 0.01), ("lamp", "pppm", 0.01),
])
def test_stopped_image_is_within_1_5x_of_the_target(name, algorithm, target):
    """The issue's test: the image a noise target stopped has its target's relMSE (factor
    1.5) against a reference of the same algorithm 8x as long.  pppm's own reference still
    has a smaller radius, so its bias is in the measured relMSE too.  pt on the glass scene
    is left out: its caustic is found by chance, too rarely for the first passes' halves to
    hold it (core.film), so a loose target stops it early."""
    scene = SCENES[name]()
    image, st = render(scene, _settings(algorithm, passes=4096, noise_target=target, seed=1))
    assert st.stopped_by == "noise_target"
    reference, reference_stats = render(scene, _settings(algorithm, passes=REFERENCE_FACTOR * st.passes, seed=1000))
    measured = _noise_of(image, reference, reference_stats)
    print(f"{algorithm} {name}: {st.passes} passes, estimate {st.noise_estimate:.4g}, measured {measured:.4g}, "
          f"target {target} (ratio {measured / target:.2f}; reference noise {reference_stats.noise_estimate:.2g})")
    assert target / 1.5 <= measured <= 1.5 * target


def test_sppm_warns_and_ignores_the_target():
    """sppm's photon estimate is one running estimate of all passes: no halves, no estimate."""
    _, st = render(cornell_scene(size=12), _settings("sppm", passes=5, noise_target=0.5, seed=1))
    assert st.noise_estimate is None and st.stopped_by == "passes" and st.passes == 5
    assert any(w.startswith("noise target not applied: sppm") for w in st.warnings)


@pytest.mark.parametrize("value, reason", [(-0.01, "below the minimum"), (float("nan"), "NaN"),
                                           (float("inf"), "above the maximum")])
def test_invalid_targets_are_refused(value, reason):
    with pytest.raises(SettingsError, match=f"noise_target.*{reason}"):
        RenderSettings.from_mapping({"noise_target": value})


def test_a_target_alone_does_not_bound_a_render():
    with pytest.raises(SettingsError, match="noise target alone may never be reached"):
        RenderSettings.from_mapping({"noise_target": 0.01, "passes": 0, "time_limit": 0.0})


def test_time_left_toward_the_target():
    """The status line's time left: relMSE of independent passes falls as 1/passes, so 10
    passes at 0.04 reach 0.01 after 40; the smallest rule wins."""
    from kaustika.core.render import Progress
    from kaustika.engine.status import TimeLeft
    left = TimeLeft()
    left.seconds(Progress(1, 1000, 2.0, 0.0, 0.0, ""))                       # first pass ends at 2 s
    assert left.seconds(Progress(10, 1000, 11.0, 0.0, 0.01, "", 0.04, 0.01)) == pytest.approx(30.0)
    assert left.seconds(Progress(10, 12, 11.0, 0.0, 0.8, "", 0.04, 0.01)) == pytest.approx(2.0)   # passes first
    assert left.seconds(Progress(10, 1000, 11.0, 0.0, 0.01, "", None, 0.01)) == pytest.approx(990.0)
    early = TimeLeft()
    early.seconds(Progress(1, 1000, 1.0, 0.0, 0.0, ""))
    # Below the target after 2 passes: still MIN_NOISE_PASSES to go.
    assert early.seconds(Progress(2, 1000, 2.0, 0.0, 0.0, "", 0.001, 0.01)) == pytest.approx(MIN_NOISE_PASSES - 2)


def test_the_stats_name_the_rule_that_stopped():
    scene = cornell_scene(size=12)
    _, by_time = render(scene, _settings("pt", passes=0, time_limit=0.2, noise_target=1e-9, seed=1))
    _, by_user = render(scene, _settings("pt", passes=50, seed=1), should_stop=lambda: True)
    _, by_passes = render(scene, _settings("pt", passes=3, seed=1))
    assert (by_time.stopped_by, by_user.stopped_by, by_passes.stopped_by) == ("time", "cancelled", "passes")
    assert by_time.noise_estimate is not None and by_time.noise_estimate > 1e-9
