"""Scene analysis: the effects found, what each algorithm skips, and auto's choice."""
import numpy as np

from kaustika.core.render import render
from kaustika.core.settings import RenderSettings

from builders import MIRROR, cornell_scene, geometry, mirror_caustic_exact, mirror_caustic_scene, pool_scene, quad


def run(scene, **kw):
    return render(scene, RenderSettings().replace(**kw))


def test_diffuse_scene_skips_caustics_and_auto_picks_path_tracing():
    _, st = run(cornell_scene(size=8), passes=1)
    fx = st.effects
    assert "caustics" in fx["skipped"] and "sds" in fx["skipped"]
    assert "indirect" in fx["enabled"] and "direct_area" in fx["enabled"]
    assert all(name in fx["reasons"] for name in fx["enabled"] + fx["skipped"])
    assert st.algorithm == "pt" and "no caustics" in st.auto_choice["reason"]
    _, st = run(cornell_scene(size=8), passes=1, algorithm="pm")     # pm there skips its caustic map
    assert st.counters["photons_stored_caustic"] == 0 and "caustics" in st.effects["skipped"]


def test_auto_picks_path_tracing_for_emissive_surfaces_and_direct_light():
    from kaustika.core.scene import Lights, Materials
    scene = cornell_scene(size=8)
    scene.lights = Lights.from_rows([])
    glow = quad((0.4, 0.4, 0.97), (0, 0.2, 0), (0.2, 0, 0))          # facing down
    extra = geometry([(glow, 3)])
    g = scene.geometry
    for f in ("vertices", "normals", "uvs", "material"):
        setattr(g, f, np.concatenate([getattr(g, f), getattr(extra, f)]))
    rows = [dict(name=n, base_color=c, specular=0.0) for n, c in
            (("white", (0.73,) * 3), ("red", (0.65, 0.05, 0.05)), ("green", (0.12, 0.45, 0.15)))]
    scene.materials = Materials.from_rows(rows + [dict(name="glow", base_color=(0, 0, 0), emission=(5, 5, 5))])
    _, st = run(scene, passes=1)
    assert "emissive_meshes" in st.effects["enabled"]
    assert st.algorithm == "pt" and "no caustics" in st.auto_choice["reason"]
    _, st = run(cornell_scene(size=8), passes=1, max_depth=0)     # direct light only
    assert st.algorithm == "pt" and "direct light only" in st.auto_choice["reason"]


def test_skipping_caustics_changes_nothing_where_there_are_none():
    """Same seed, caustic map forced on (analysis off) vs skipped: identical images, zero
    caustic photons either way."""
    scene = cornell_scene(size=12)
    kw = dict(algorithm="pm", passes=1, seed=4, global_photons=20_000, caustic_photons=20_000)
    on, st_on = run(scene, scene_analysis=True, **kw)
    off, st_off = run(scene, scene_analysis=False, **kw)
    assert st_on.counters["photons_stored_caustic"] == 0 == st_off.counters["photons_stored_caustic"]
    assert st_on.counters["photons_emitted_caustic"] == 0 < st_off.counters["photons_emitted_caustic"]
    assert np.array_equal(on, off)


def test_mirror_caustic_auto_keeps_caustics_and_turning_them_off_loses_the_mirror_image():
    scene = mirror_caustic_scene(16)
    exact = mirror_caustic_exact(scene)
    img, st = run(scene, passes=2, seed=1)
    assert st.algorithm == "pm" and "caustics" in st.effects["enabled"]
    no_caustics, _ = run(scene, algorithm="pm", passes=2, seed=1, caustic_photons=0)
    direct_only = mirror_caustic_exact(scene, params=dict(MIRROR, mirror_z=(0.0, 0.0)))
    mirrored = exact - direct_only
    lost = img[..., 0] - no_caustics[..., 0]
    assert abs(lost.sum() / mirrored.sum() - 1) < 0.05


def test_sds_scene_is_recognised():
    _, st = run(pool_scene(8), passes=1, photons_per_pass=5_000)
    assert "sds" in st.effects["enabled"], st.effects
    assert st.algorithm == "sppm" and "SDS" in st.auto_choice["reason"]


def test_vcm_skips_merging_without_sds():
    _, st = run(cornell_scene(size=8), algorithm="vcm", passes=1)
    assert "merging" in st.effects["skipped"]
