"""Guards at the source of non-finite values, tested directly (not through a render that
might never reach the bad point): coincident photons, degenerate triangles, the budget."""
import numpy as np
import pytest

from kaustika.core.bsdf import BSDF
from kaustika.core.photons import PhotonBatch, PhotonMap, PrecomputedRadiance
from kaustika.core.scene import Materials
from kaustika.core.settings import RenderSettings, SettingsError


def _coincident(n=64, at=(0.5, 1.0, 0.5)):
    pos = np.tile(np.float32(at), (n, 1))          # every photon on one point: a lamp on a wall
    inc = np.tile(np.float32([0, -1, 0]), (n, 1))
    return PhotonBatch(pos, inc, np.full((n, 3), 1e-3, np.float32), inc.copy(), np.zeros(n, np.int32))


@pytest.mark.parametrize("at", [(0.5, 1.0, 0.5), (5e3, 1e4, 5e3), (5e-4, 1e-3, 5e-4)])
def test_coincident_photons_give_a_finite_estimate(at):
    """k photons at one position: the k-th distance is 0.  Before the fix pi r^2 underflowed
    (float32 1e-30^2 = 0 in the precomputed radiance, float64 1e-300^2 = 0 in the k-NN
    estimate) and both returned inf; now r is floored at the float32 resolution of the
    positions, eps32 * |x|."""
    mats = Materials.from_rows([dict(base_color=(0.8,) * 3, specular=0.0)])
    b = _coincident(at=at)
    pm = PhotonMap(b)
    pre = PrecomputedRadiance(pm, b, mats, k=16, r_max=0.1 * max(at))
    assert np.all(np.isfinite(pre.radiance)) and pre.radiance.max() > 0
    x = b.position[:1].astype(np.float64)
    nrm = np.array([[0, -1.0, 0]])
    L = pm.radiance(BSDF(mats, np.zeros(1, np.int64), nrm, nrm, nrm), x, 16, 0.1 * max(at), min_photons=4)
    assert np.all(np.isfinite(L)) and L.max() > 0


def test_photon_budget_refused_before_tracing_with_the_numbers():
    from kaustika.core.budget import check_photon_budget, photon_pass_bytes
    from kaustika.core.render import render
    from builders import furnace_scene
    scene = furnace_scene(1.0, size=4)
    s = RenderSettings().replace(algorithm="pm", global_photons=10 ** 9, passes=1)
    need, per = photon_pass_bytes(s, scene.materials)
    assert per == s.photon_max_depth + 1          # albedo 1: every bounce stores
    with pytest.raises(SettingsError, match=r"photon budget too large: 1,000,000,000 global.*GB"):
        check_photon_budget(s, scene, available=need // 2)
    assert check_photon_budget(s, scene, available=2 * need) == need
    # Through the renderer: refused in the constructor, before any photon is traced.
    with pytest.raises(SettingsError, match="photon budget too large"):
        render(scene, s)


def test_photon_budget_counts_the_volume_photons_of_a_white_fog():
    """Black surfaces store one photon per emitted photon; in a white fog (albedo 1) pm
    stores a volume photon at every scattering, about one per bounce: the budget says so."""
    from kaustika.core.budget import photon_pass_bytes
    from kaustika.core.scene import Materials, Media
    from builders import cornell_scene
    scene = cornell_scene(size=4)
    scene.materials = Materials.from_rows([dict(name=name, base_color=(0, 0, 0), specular=0.0)
                                           for name in ("white", "red", "green")])
    s = RenderSettings().replace(algorithm="pm", global_photons=10 ** 6, passes=1)
    clear, per_clear = photon_pass_bytes(s, scene.materials, scene.media)
    scene.media = Media.from_rows([dict(sigma_s=(0.5, 0.5, 0.5), sigma_a=(0.0, 0.0, 0.0))])
    scene.world_medium = 0
    fog, per_fog = photon_pass_bytes(s, scene.materials, scene.media)
    assert per_clear == 1.0 and per_fog == s.photon_max_depth + 1 and fog > 5 * clear
