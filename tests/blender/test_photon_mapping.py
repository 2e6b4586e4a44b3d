"""Photon mapping through Blender's pipeline on the generated mirror-caustic and Cornell
scenes: the exact answer, and agreement with Cycles where Cycles can converge."""
import numpy as np

import analytic as A
import stats as S


def test_mirror_caustic_exact(kaustika_render):
    """Floor = light + its mirror image.  pm matches it; pt (and Cycles) cannot sample the
    mirrored point light at all."""
    img, st = kaustika_render("mirror_caustic", seed=1, passes=4, algorithm="pm")
    exact, floor = A.mirror_caustic_image()
    x = S.rgb(img).mean(-1)
    err = S.relmse(x[floor], exact[floor])
    assert err <= 1e-3, err
    assert st["counters"]["photons_stored_caustic"] > 0
    pt, _ = kaustika_render("mirror_caustic", seed=1, passes=8, algorithm="pt")
    assert S.relmse(S.rgb(pt).mean(-1)[floor], exact[floor]) > 10 * err


def test_cornell_pm_matches_cycles(kaustika_render, cycles_reference):
    img, st = kaustika_render("cornell", seed=2, passes=4, algorithm="pm")
    ref = cycles_reference("cornell", samples=1024)
    ratio = S.rgb(img).mean() / S.rgb(ref).mean()
    assert abs(ratio - 1) < 0.02, ratio
    assert st["counters"]["photons_stored_caustic"] == 0   # no specular surface in the box
    assert st["phases"]["photon_tracing"] > 0 and st["phases"]["tree_build"] > 0
