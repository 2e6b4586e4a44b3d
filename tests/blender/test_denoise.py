"""Denoising (the ``denoise`` setting: Blender's own Open Image Denoise, guided by the
Denoising Albedo / Normal passes) through Blender's pipeline.

* Cornell box: at the same passes and seed, the denoised image is closer to the long Cycles
  reference (test_cornell's cached 2 x 1024 spp) than the noisy one, by relMSE, and the
  noisy one is kept as the "Noisy Image" pass, equal to the image rendered without
  denoising (denoising changes nothing upstream).
* Glass sphere: its silhouette is not smeared: on the pixels along the sphere's outline
  (from the Object Index pass), the denoised image's error against a long render is below
  the noisy one's (a blur that crossed the edge would mix sphere and floor there and lose
  to the noise; a 2-pixel box blur does, tested below).
* The rendered viewport denoises the images of passes 1, 2, 4, 8, ... (each shown until the
  next) and its finished image, closer to the reference than without it.
* ``kaustika report`` renders with denoising off whatever the scene says.
"""
from __future__ import annotations

import os

import numpy as np
import pytest

import stats as S
from layers import multilayer_output, read_layers

CORNELL_REF_SPP = 1024
CORNELL_REF_SEEDS = (1, 2)


def render(blend: str, out: str, passes: int, seed: int, denoise: bool, resolution=None, prepare=None):
    import bpy
    from kaustika.engine import batch
    scene = batch.open_blend(blend)
    batch.apply_overrides(scene, passes=passes, time_limit=0.0, algorithm="pt", seed=seed, resolution=resolution,
                          sets=[("denoise", denoise), ("processes", 1)])
    if prepare is not None:
        prepare(scene)
    multilayer_output(scene, out)
    bpy.ops.render.render(write_still=True, scene=scene.name)
    return read_layers(out), dict(batch.last_stats() or {})


def relmse(x, r):
    return S.relmse(x[..., :3], r[..., :3])


def test_denoised_cornell_is_closer_to_the_reference(scenes, tmp_path, cycles_reference):
    ref = np.mean([cycles_reference("cornell", CORNELL_REF_SPP, s) for s in CORNELL_REF_SEEDS], axis=0)
    blend = os.path.join(scenes, "cornell.blend")
    den, stats = render(blend, str(tmp_path / "d.exr"), 8, 5, True)
    noisy, _ = render(blend, str(tmp_path / "n.exr"), 8, 5, False)
    assert set(den) >= {"Combined", "Noisy Image"} and "Noisy Image" not in noisy
    assert not [w for w in stats["warnings"] if "denois" in w], stats["warnings"]
    np.testing.assert_array_equal(den["Noisy Image"], noisy["Combined"])
    e_noisy, e_den = relmse(noisy["Combined"], ref), relmse(den["Combined"], ref)
    assert np.all(np.isfinite(den["Combined"]))
    assert e_den < 0.5 * e_noisy, (e_den, e_noisy)


def silhouette(index: np.ndarray) -> np.ndarray:
    """Pixels whose 4-neighbourhood holds another object index (both sides of an outline)."""
    i = index[..., 0]
    edge = np.zeros(i.shape, bool)
    edge[:, 1:] |= i[:, 1:] != i[:, :-1]
    edge[:, :-1] |= i[:, 1:] != i[:, :-1]
    edge[1:] |= i[1:] != i[:-1]
    edge[:-1] |= i[1:] != i[:-1]
    return edge


def box_blur(img, r=2):
    p = np.pad(img, ((r, r), (r, r), (0, 0)), mode="edge")
    h, w = img.shape[:2]
    return np.mean([p[dy:dy + h, dx:dx + w] for dy in range(2 * r + 1) for dx in range(2 * r + 1)], axis=0)


@pytest.fixture(scope="module")
def glass(scenes, tmp_path_factory):
    out = tmp_path_factory.mktemp("denoise")
    blend = os.path.join(scenes, "glass_caustic.blend")

    def number(scene):
        scene.objects["GlassBall"].pass_index = 1
        scene.view_layers[0].use_pass_object_index = True
    res = (64, 64)
    den, _ = render(blend, str(out / "d.exr"), 16, 5, True, res, number)
    ref, _ = render(blend, str(out / "r.exr"), 512, 9, False, res, number)
    return den, ref


def test_glass_silhouette_is_not_smeared(glass):
    den, ref = glass
    edge = silhouette(ref["Object Index"])
    assert 40 < edge.sum() < 0.2 * edge.size        # an outline, not the whole image
    noisy = den["Noisy Image"]

    def err(x):
        d = (x[..., :3] - ref["Combined"][..., :3]) ** 2 / (ref["Combined"][..., :3] ** 2 + 0.01)
        return float(d[edge].mean())
    assert err(den["Combined"]) < err(noisy), (err(den["Combined"]), err(noisy))
    # The check can fail: a blur of the noisy image across the outline loses to the noise.
    assert err(box_blur(noisy)) > err(noisy)


def test_without_the_library_the_render_warns_and_stays_noisy(scenes, tmp_path, monkeypatch):
    """A Blender without OIDN: one warning saying so, Combined is the noisy image."""
    from kaustika.engine import denoise as D
    monkeypatch.setattr(D, "_library", None)
    monkeypatch.setattr(D, "_candidates", lambda start: iter(()))
    monkeypatch.setattr(D, "_in_executable", lambda: None)
    layers, stats = render(os.path.join(scenes, "cornell.blend"), str(tmp_path / "d.exr"), 1, 5, True)
    warned = [w for w in stats["warnings"] if "denoising skipped" in w]
    assert len(warned) == 1 and "Open Image Denoise was not found" in warned[0], stats["warnings"]
    np.testing.assert_array_equal(layers["Combined"], layers["Noisy Image"])


def viewport_image(bpy, denoise: bool, passes: int = 8, published: list | None = None):
    """The finished rendered-viewport frame (top-down RGBA) looking through the camera of
    the open scene, and its status message; ``published`` collects every (image, message)
    the render thread hands to the drawing."""
    from kaustika.engine.viewport import ViewportSession, ViewState
    scene = bpy.context.scene
    scene.kaustika.denoise, scene.kaustika.viewport_passes, scene.kaustika.seed = denoise, passes, 5
    scene.kaustika.algorithm, scene.kaustika.viewport_time = "pt", 0.0
    w, h = scene.render.resolution_x, scene.render.resolution_y
    depsgraph = bpy.context.evaluated_depsgraph_get()
    cam = scene.camera.evaluated_get(depsgraph)
    view = ViewState.from_matrices(cam.matrix_world.inverted(), cam.calc_matrix_camera(depsgraph, x=w, y=h), w, h)
    session = ViewportSession()
    if published is not None:
        original = session.renderer._publish

        def spy(generation, image, message, *args, **kwargs):
            published.append((None if image is None else np.array(image), message))
            original(generation, image, message, *args, **kwargs)
        session.renderer._publish = spy
    try:
        session.update(depsgraph, view)
        frame = session.renderer.wait(timeout=300)
        assert frame is not None and frame.done and frame.error is None, frame and frame.message
        return frame.pixels.reshape(h, w, 4)[::-1], frame.message
    finally:
        assert session.free()


def test_rendered_viewport_denoises_its_finished_image(scenes, bpy_session, cycles_reference):
    from kaustika.engine import batch
    ref = np.mean([cycles_reference("cornell", CORNELL_REF_SPP, s) for s in CORNELL_REF_SEEDS], axis=0)
    batch.open_blend(os.path.join(scenes, "cornell.blend"))
    noisy, message_noisy = viewport_image(bpy_session, False)
    published = []
    den, message = viewport_image(bpy_session, True, published=published)
    assert message.endswith("| denoised") and "denois" not in message_noisy
    # While refining: the images of passes 1, 2, 4, 8 denoised, each shown until the next.
    fine = [(img, msg) for img, msg in published if img is not None and "resolution" not in msg]
    notes = [msg.split("| denoised at pass ")[-1] for _, msg in fine[:-1]]
    assert notes == ["1", "2", "2", "4", "4", "4", "4", "8"], [m for _, m in fine]
    np.testing.assert_array_equal(fine[2][0], fine[1][0])     # pass 3 shows pass 2's
    assert not np.array_equal(fine[3][0], fine[2][0])
    assert np.all(np.isfinite(den))
    assert relmse(den, ref) < 0.5 * relmse(noisy, ref), (relmse(den, ref), relmse(noisy, ref))


def test_report_never_denoises(scenes, tmp_path):
    """kaustika report's Kaustika renders run with denoise off, even when its --set asks."""
    from kaustika.engine import report
    config = report.ReportConfig(scene=os.path.join(scenes, "cornell.blend"), out_dir=str(tmp_path),
                                 resolution=(16, 16), sets=[("denoise", True), ("processes", 1)])
    image, stats, _ = report.render_kaustika(config, "pt", 0.5, 0, str(tmp_path / "r.exr"))
    assert stats["settings"]["denoise"] is False and np.all(np.isfinite(image))


@pytest.mark.parametrize("layout, library", [
    ("linux", "lib/libOpenImageDenoise.so.2"),          # also the bpy module's layout
    ("windows", "blender.shared/OpenImageDenoise.dll"),
    ("macos", "lib/libOpenImageDenoise.2.dylib"),
])
def test_finds_blenders_oidn_in_each_platforms_layout(tmp_path, layout, library):
    """Where each Blender keeps OIDN beside its own libraries (core and device libraries
    beside it are not the API library), found from bpy's file in the version folder."""
    from kaustika.engine.denoise import _candidates
    root = tmp_path / ("Blender.app/Contents/Resources" if layout == "macos" else "blender")
    folder = (root / library).parent
    folder.mkdir(parents=True)
    stem = library.rsplit("/", 1)[1]
    for name in (stem, stem.replace("OpenImageDenoise", "OpenImageDenoise_core"),
                 stem.replace("OpenImageDenoise", "OpenImageDenoise_device_cpu"), "libtbb.so.12"):
        (folder / name).write_bytes(b"")
    bpy_file = root / "5.0" / "scripts" / "modules" / "bpy" / "__init__.py"
    bpy_file.parent.mkdir(parents=True)
    bpy_file.write_text("")
    found = list(_candidates(str(bpy_file)))
    assert found and found[0] == str(root / library), found
    assert all("_core" not in f and "_device" not in f and "tbb" not in f for f in found)


def test_non_finite_input_is_refused_not_hidden(bpy_session):
    """An image with a NaN (which the film never holds) is refused with the count, so the
    caller keeps the noisy image and warns, instead of denoising a silently zeroed pixel."""
    from kaustika.engine.denoise import DenoiserUnavailable, denoise
    img = np.full((8, 8, 4), 0.5, np.float32)
    img[3, 4, 1] = np.nan
    with pytest.raises(DenoiserUnavailable, match="color image to denoise holds 1 non-finite"):
        denoise(img, np.full((8, 8, 3), 0.5, np.float32), np.zeros((8, 8, 3), np.float32))
