"""Visibility culling (core.visibility): photons no lookup can reach are not stored, and the
image does not change."""
import numpy as np
import pytest

from kaustika.core.render import render
from kaustika.core.settings import RenderSettings
from kaustika.core.visibility import VisibleCells

from builders import geometry, mirror_caustic_scene, quad


def test_cells_mark_the_search_disc_of_every_core_point():
    rng = np.random.default_rng(0)
    cells = VisibleCells(cell=0.1, reach=1)
    probe = rng.uniform(-1, 1, (500, 3))
    cells.add(probe)
    # Photons within one cell size of a probe point are kept, whatever the direction.
    d = rng.normal(size=(500, 3))
    d *= (0.0999 * rng.random(500) / np.linalg.norm(d, axis=1))[:, None]
    assert cells.contains(probe + d).all()
    # Far from every probe point: dropped, and a lookup there is outside the core cells.
    assert not cells.contains(probe + np.array([10.0, 0, 0])).any()
    assert not cells.outside(probe).any()
    assert cells.outside(np.array([[5.0, 5.0, 5.0]])).all()
    # Non-finite points are never marked, kept or outside; huge finite ones are fine.
    odd = np.array([[np.nan, 0, 0], [np.inf, 0, 0], [1e308, 0, 0], [0.0, 0.0, 0.0]])
    cells.add(odd)
    kept = cells.contains(odd)
    assert not kept[:2].any() and kept[3]
    assert not cells.outside(odd)[:2].any()


def _photons(rng, n, spread):
    from kaustika.core.photons import PhotonBatch
    normal = np.tile(np.float32([0, 0, 1]), (n, 1))
    position = np.column_stack([rng.uniform(-spread, spread, (n, 2)), np.zeros(n)]).astype(np.float32)
    incoming = rng.normal(size=(n, 3))
    incoming[:, 2] = np.abs(incoming[:, 2])
    incoming /= np.linalg.norm(incoming, axis=1)[:, None]
    return PhotonBatch(position, incoming.astype(np.float32), rng.uniform(0.5, 1.0, (n, 3)).astype(np.float32),
                       normal, np.zeros(n, np.int32))


def test_a_culled_map_answers_every_lookup_as_the_whole_map():
    """Lookups in the probe's core cells read the culled kd-tree; lookups outside them (a
    surface the probe did not see) read the photons kept aside around them: every lookup
    finds what the map of all photons gives it, so nothing depends on earlier lookups."""
    from kaustika.core.bsdf import BSDF
    from kaustika.core.photons import PhotonMap
    from kaustika.core.visibility import CulledPhotonMap
    from kaustika.core.scene import Materials
    rng = np.random.default_rng(3)
    batch = _photons(rng, 40_000, 2.0)
    r = 0.05
    cells = VisibleCells(cell=r, reach=1)
    cells.add(np.column_stack([rng.uniform(-0.5, 0.5, (200, 2)), np.zeros(200)]))
    culled = CulledPhotonMap(batch, cells)
    assert culled.culled > 0.8 * len(batch) and culled.stored + culled.culled == len(batch)
    whole = PhotonMap(batch)
    x = np.column_stack([rng.uniform(-1.0, 1.0, (3000, 2)), np.zeros(3000)])
    inside = ~cells.outside(x)
    assert 0.05 < inside.mean() < 0.5
    mats = Materials.from_rows([{}])           # grey diffuse
    n = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    bsdf = BSDF(mats, np.zeros(len(x), np.int32), n, n, n)
    expected = whole.radiance(bsdf, x, 20, r, min_photons=4, cone_filter=1.0)
    got = culled.radiance(bsdf, x, 20, r, min_photons=4, cone_filter=1.0)
    assert culled.misses == int(np.count_nonzero(~inside))
    assert np.count_nonzero(expected[~inside]) > 100 and np.count_nonzero(expected[inside]) > 100
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=0)
    # Split by lobe (the lighting passes) the same.
    np.testing.assert_allclose(culled.radiance(bsdf, x, 20, r, 4, cone_filter=1.0, lobes=True),
                               whole.radiance(bsdf, x, 20, r, 4, cone_filter=1.0, lobes=True), rtol=1e-12, atol=0)
    # The map of the culled photons alone loses the lookups outside the core cells.
    assert np.abs(culled.map.radiance(bsdf, x, 20, r, 4, cone_filter=1.0) - expected)[~inside].max() > 0.1 * expected.max()
    with pytest.raises(ValueError, match="beyond the cells' reach"):
        culled.radiance(bsdf, x, 20, 2 * r, min_photons=4)


def with_wall(scene):
    """A diffuse wall beside the view (y = 1.2, facing -y), so gather rays read the global map."""
    wall = geometry([(quad((-3, 1.2, 0), (0, 0, 2), (3.5, 0, 0)), 0)])
    g = scene.geometry
    for f in ("vertices", "normals", "uvs", "material"):
        setattr(g, f, np.concatenate([getattr(g, f), getattr(wall, f)]))
    return scene


def test_pm_culls_photons_outside_the_view_and_keeps_the_image():
    """A point light over a 40 x 40 floor seen in a 1.6 x 1.8 window beside a wall:
    many caustic photons land where the camera's lookups cannot reach them."""
    scene = with_wall(mirror_caustic_scene(24))
    base = {"algorithm": "pm", "passes": 3, "seed": 4, "global_photons": 60_000, "caustic_photons": 30_000,
            "max_radius": 0.25}
    on, st_on = render(scene, RenderSettings.from_mapping({**base, "visibility_culling": True}))
    off, st_off = render(scene, RenderSettings.from_mapping({**base, "visibility_culling": False}))
    c_on, c_off = st_on.counters, st_off.counters
    # The caustic map is culled; the global map keeps every photon (see core.visibility).
    assert c_on["photons_culled_caustic"] > 0.3 * c_off["photons_stored_caustic"], (c_on, c_off)
    assert c_on["photons_stored_caustic"] + c_on["photons_culled_caustic"] == c_off["photons_stored_caustic"]
    assert c_on["photons_stored_global"] == c_off["photons_stored_global"] and "photons_culled_global" not in c_on
    # Lookups outside the probe's cells are rare (the probe sees what the passes see).
    assert c_on["visibility_misses_caustic"] < 0.01 * 3 * on.shape[0] * on.shape[1]
    assert "visibility_culling" in st_on.effects["enabled"]
    a, b = on[..., :3], off[..., :3]
    # Same photons and camera samples, and no lookup finds a culled photon: the same image.
    assert np.abs(a - b).max() <= 1e-6 * b.max(), np.abs(a - b).max()


def test_a_pm_pass_does_not_depend_on_the_passes_before_it():
    """Pass 3 rendered after passes 0-2 equals pass 3 rendered first by a fresh integrator
    (another process, or another part on another machine): the cells are the probe's and
    the lookups outside them read the pass's own photons.  Growing the cells with the
    misses of earlier passes, as pm once did, changed pass 3 here by 0.0088 of 3.64 (max)."""
    from kaustika.core.film import Film
    from kaustika.core.integrators import make_integrator
    from kaustika.core.render import RenderStats
    from builders import mirror_sds_scene
    scene = mirror_sds_scene(size=16)
    settings = RenderSettings.from_mapping({"algorithm": "pm", "passes": 1, "seed": 4, "global_photons": 6000,
                                            "caustic_photons": 30_000, "max_radius": 0.25, "processes": 1,
                                            "scene_analysis": False})

    def last_pass(indices):
        stats = RenderStats()
        integrator = make_integrator(scene, settings, stats, lambda: False)
        for index in indices:
            film = Film(integrator.ctx.camera.region_width, integrator.ctx.camera.region_height)
            integrator.render_pass(index, film)
        return film.image(), stats.counters

    after, counters = last_pass([0, 1, 2, 3])
    alone, _ = last_pass([3])
    assert counters["visibility_misses_caustic"] > 0 and counters["photons_culled_caustic"] > 0
    np.testing.assert_array_equal(after, alone)
