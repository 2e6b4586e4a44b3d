"""The bidirectional family through Blender's pipeline: bpt and vcm on the Cornell box
against Cycles on the same .blend (the references are the cached ones of test_cornell)."""
import numpy as np
import pytest

import stats as S

REF_SPP = 1024
REF_SEEDS = (1, 2)


@pytest.mark.parametrize("algorithm", ["bpt", "vcm"])
def test_cornell_matches_cycles(algorithm, kaustika_render, cycles_reference):
    refs = [cycles_reference("cornell", REF_SPP, s) for s in REF_SEEDS]
    img, st = kaustika_render("cornell", seed=21, passes=16, algorithm=algorithm)
    assert np.all(np.isfinite(img)) and st.get("dropped_samples", 0) == 0
    t = S.mean_test(img, np.mean(refs, axis=0))
    assert t.ok(rel_tol=0.015, z_max=4.0), f"{algorithm}: {t}"
    assert st["algorithm"] == algorithm
    if algorithm == "vcm":   # a diffuse box has no SDS path: merging is skipped, and said so
        assert "merging" in st["effects"]["skipped"]
