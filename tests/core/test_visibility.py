"""Visibility culling (core.visibility): photons no lookup can reach are not stored, and the
image does not change."""
import numpy as np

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
    # Far from every probe point: dropped.
    assert not cells.contains(probe + np.array([10.0, 0, 0])).any()
    cells.note_lookups(probe[:10])
    assert cells.misses == 0
    cells.note_lookups(np.array([[5.0, 5.0, 5.0]]))
    assert cells.misses == 1 and cells.contains(np.array([[5.05, 5.0, 5.0]])).all()
    # Non-finite points are counted, never marked and never kept; huge finite ones are fine.
    odd = np.array([[np.nan, 0, 0], [np.inf, 0, 0], [1e308, 0, 0], [0.0, 0.0, 0.0]])
    cells.add(odd)
    cells.note_lookups(odd)
    kept = cells.contains(odd)
    assert not kept[:2].any() and kept[3] and cells.non_finite == 6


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
