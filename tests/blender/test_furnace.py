"""The closed furnace: emission 1, diffuse albedo 0.5 everywhere -> radiance 2.0.

Every pixel has the same expectation, so the standard error of the image mean comes from
the pixels' spread (tests/stats.py `constant_test`).  With 12 bounces (Kaustika's and
Cycles' default, counted as Cycles does) the exact value is 2 (1 - 0.5^14) = 1.99988.
"""
import numpy as np
import pytest

import analytic as A
import stats as S

PASSES = 64


@pytest.fixture(scope="module")
def furnace_render(kaustika_render):
    return kaustika_render("furnace", seed=3, passes=PASSES)


def test_furnace_is_two(furnace_render):
    img, st = furnace_render
    assert np.all(np.isfinite(img))
    assert st.get("dropped_samples", 0) == 0, st.get("warnings")
    expected = A.furnace_value(12)
    t = S.constant_test(img, expected)
    assert t.ok(rel_tol=0.01, z_max=4.0), str(t)
    assert abs(t.mean_x - 2.0) <= 0.02, str(t)


def test_furnace_no_energy_gain(furnace_render):
    """No pixel converges above the untruncated 2.0 by more than its noise allows."""
    img, _ = furnace_render
    blocks = S.block_means(img, 8)
    se = S.rgb(img).mean(-1).std() / 8.0
    assert blocks.max() <= 2.0 + 5 * se, (blocks.max(), se)


def test_furnace_depth_truncation(kaustika_render):
    """Bounces are counted as in Cycles: max_depth = 0 is direct light only, which in the
    furnace is emission + one reflection = 1.5; max_depth = 1 gives 1.75."""
    for depth in (0, 1):
        img, _ = kaustika_render("furnace", seed=4 + depth, passes=16, max_depth=depth)
        t = S.constant_test(img, A.furnace_value(depth))
        assert t.ok(rel_tol=0.01, z_max=4.0), f"max_depth={depth}: {t}"


def test_cycles_recipe_furnace(cycles_reference):
    """The Cycles recipe itself gives 2.0 (checks the reference pipeline, not Kaustika)."""
    ref = cycles_reference("furnace", 256, 0)
    t = S.constant_test(ref, A.furnace_value(12))
    assert abs(t.relative) < 0.01, str(t)
