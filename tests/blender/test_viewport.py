"""The rendered viewport beneath Blender's drawing (engine/viewport.py), with the real bpy.

Background mode refuses GPU drawing, so what is tested is everything up to the frame that
``view_draw`` hands to ``engine/viewport_draw.py``: the camera read from view matrices, the
session's export / restart decisions on a real depsgraph's updates (delivered by
``depsgraph_update_post``, as Blender delivers them to view_update), the background
thread's frames, and that no thread outlives the session.
"""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

W, H = 48, 36


@pytest.fixture
def bpy(bpy_session):
    """A small lit scene built in code: a floor, a cube, a point lamp and a camera."""
    bpy = bpy_session
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "KAUSTIKA"
    scene.render.resolution_x, scene.render.resolution_y = W, H
    scene.render.resolution_percentage = 100
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location = (0.0, -6.0, 2.0)
    cam.rotation_euler = (1.30, 0.0, 0.0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    mat = bpy.data.materials.new("Grey")
    if bpy.app.version < (5, 0):
        mat.use_nodes = True
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.8, 0.8, 0.8, 1.0)
    for name, verts, faces in (
            ("Floor", [(-5, -5, 0), (5, -5, 0), (5, 5, 0), (-5, 5, 0)], [(0, 1, 2, 3)]),
            ("Cube", [(x, y, z) for z in (0, 1.5) for y in (-0.75, 0.75) for x in (-0.75, 0.75)],
             [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (1, 3, 7, 5), (3, 2, 6, 7), (2, 0, 4, 6)])):
        me = bpy.data.meshes.new(name)
        me.from_pydata(verts, [], faces)
        me.materials.append(mat)
        scene.collection.objects.link(bpy.data.objects.new(name, me))
    lamp = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", "POINT"))
    lamp.data.energy = 500.0
    lamp.location = (2.0, -2.0, 4.0)
    scene.collection.objects.link(lamp)
    scene.world = None
    k = scene.kaustika
    k.algorithm, k.viewport_passes, k.viewport_time, k.max_depth, k.seed = "pt", 4, 0.0, 2, 1
    bpy.context.view_layer.update()
    return bpy


def camera_view(bpy, width=W, height=H):
    """The ViewState of a 3D view looking through the scene camera (its view and projection
    matrices as Blender's region_data holds them in camera view with the frame filling it,
    and the camera's depth of field, as ViewState.from_context reads it there)."""
    from kaustika.engine.viewport import ViewState, camera_lens
    depsgraph = bpy.context.evaluated_depsgraph_get()
    cam = bpy.context.scene.camera.evaluated_get(depsgraph)
    window = cam.calc_matrix_camera(depsgraph, x=width, y=height)
    return ViewState.from_matrices(cam.matrix_world.inverted(), window, width, height,
                                   lens=camera_lens(bpy.context.scene, depsgraph))


@pytest.fixture
def session(bpy):
    """A ViewportSession fed by depsgraph_update_post, as view_update is fed in Blender."""
    from kaustika.engine.viewport import ViewportSession
    session = ViewportSession()

    def on_update(scene, depsgraph):
        session.update(depsgraph)

    bpy.app.handlers.depsgraph_update_post.append(on_update)
    session.update(bpy.context.evaluated_depsgraph_get(), camera_view(bpy))
    yield session
    bpy.app.handlers.depsgraph_update_post.remove(on_update)
    assert session.free()


def finished(session):
    frame = session.renderer.wait()
    assert frame is not None and frame.done and frame.error is None, frame and frame.message
    assert (frame.width, frame.height) == (W, H)
    return frame.pixels.reshape(H, W, 4)


def viewport_threads():
    return [t for t in threading.enumerate() if t.name.startswith("kaustika-viewport")]


def test_viewport_camera_is_the_exported_render_camera(bpy):
    """Through the camera the viewport's core camera is the F12 one: same frame, clipping,
    position and orientation, so the viewport shows what F12 renders."""
    from kaustika.engine import export
    from kaustika.engine.viewport import viewport_camera
    f12 = export.export(bpy.context.evaluated_depsgraph_get()).camera
    view = viewport_camera(camera_view(bpy))
    assert view.kind == f12.kind == "PERSP"
    assert (view.width, view.height) == (f12.width, f12.height)
    np.testing.assert_allclose(view.frame, f12.frame, rtol=1e-5)
    np.testing.assert_allclose(view.to_world, f12.to_world, atol=1e-5)
    assert view.clip_start == pytest.approx(f12.clip_start, rel=1e-4)
    assert view.clip_end == pytest.approx(f12.clip_end, rel=1e-3)
    coarse = viewport_camera(camera_view(bpy), divisor=4)
    assert (coarse.width, coarse.height) == (W // 4, H // 4) and coarse.frame == view.frame


def test_viewport_through_the_camera_has_its_depth_of_field(bpy):
    """Looking through a camera with depth of field, the viewport's lens is F12's (radius,
    focus, blades, rotation, ratio); a free view (no lens pairs) stays a pinhole, as in
    Cycles."""
    from kaustika.engine import export
    from kaustika.engine.viewport import viewport_camera
    dof = bpy.context.scene.camera.data.dof
    dof.use_dof, dof.aperture_fstop, dof.focus_distance = True, 0.4, 3.5
    dof.aperture_blades, dof.aperture_rotation, dof.aperture_ratio = 6, 0.3, 1.5
    bpy.context.view_layer.update()
    f12 = export.export(bpy.context.evaluated_depsgraph_get()).camera
    view = viewport_camera(camera_view(bpy))
    assert f12.lens_radius > 0
    for name in ("lens_radius", "focus_distance", "aperture_blades", "aperture_rotation", "aperture_ratio"):
        assert getattr(view, name) == pytest.approx(getattr(f12, name)), name
    free = camera_view(bpy)
    free = type(free)(free.view_matrix, free.window_matrix, free.width, free.height)
    assert viewport_camera(free).lens_radius == 0


def test_orthographic_view_reads_its_frame_and_clipping(bpy):
    from kaustika.engine.viewport import viewport_camera
    cam = bpy.context.scene.camera
    cam.data.type, cam.data.ortho_scale, cam.data.clip_start, cam.data.clip_end = "ORTHO", 6.0, 0.5, 40.0
    bpy.context.view_layer.update()
    view = viewport_camera(camera_view(bpy))
    assert view.kind == "ORTHO"
    np.testing.assert_allclose(view.frame, (-3.0, -3.0 * H / W, 3.0, 3.0 * H / W), rtol=1e-5)
    assert (view.clip_start, view.clip_end) == (pytest.approx(0.5), pytest.approx(40.0))


def test_first_frame_is_coarse_then_full_and_matches_f12(bpy, session):
    """The first pass is drawn at a quarter of the resolution, then the viewport's passes at
    full resolution, with F12's core and algorithm: the same seed gives F12's image."""
    from kaustika.core.render import render
    from kaustika.engine import export
    from kaustika.engine.viewport import viewport_settings
    from kaustika.engine.properties import read_settings
    sizes = []
    original = session.renderer._publish

    def spy(generation, image, *args, **kwargs):
        if image is not None:
            sizes.append((generation, image.shape[:2]))
        original(generation, image, *args, **kwargs)

    session.renderer._publish = spy
    session.update_view(camera_view(bpy, W, H + 1))   # a changed view restarts
    session.update_view(camera_view(bpy))
    viewport = finished(session)
    # The last restart's images (the one before may publish its coarse pass before it stops).
    sizes = [size for generation, size in sizes if generation == session.renderer.generation]
    assert sizes[0] == (H // 4, W // 4) and sizes[-1] == (H, W)
    assert len(sizes) == 1 + 4 + 1          # coarse pass, 4 viewport passes, the final frame
    scene = bpy.context.scene
    f12, _ = render(export.export(bpy.context.evaluated_depsgraph_get()),
                    viewport_settings(read_settings(scene)))
    assert viewport.mean() > 0.01
    np.testing.assert_allclose(viewport, f12[::-1], rtol=1e-4, atol=1e-5)


def test_scene_edit_restarts_and_next_frame_shows_it(bpy, session):
    """A lamp four times as strong: the depsgraph update re-exports, restarts, and the next
    frame is four times as bright (same seed: the same paths, so exactly 4x)."""
    before = finished(session)
    exports, restarts = session.exports, session.renderer.restarts
    builds = session.renderer.accelerators.builds
    bpy.data.lights["Lamp"].energy *= 4.0
    bpy.context.view_layer.update()          # -> depsgraph_update_post -> session.update
    assert session.exports == exports + 1 and session.renderer.restarts == restarts + 1
    after = finished(session)
    # No mesh changed: none is read again, and the Embree scene is kept.
    assert session.renderer.accelerators.builds == builds
    # So too when the core scene widens the rows' surface attributes (a rough dielectric
    # needs more than the UV at every hit: core.scene.Scene makes a new Geometry of them).
    nodes = bpy.data.materials["Grey"].node_tree.nodes["Principled BSDF"]
    nodes.inputs["Transmission Weight"].default_value, nodes.inputs["Roughness"].default_value = 1.0, 0.3
    bpy.context.view_layer.update()
    finished(session)
    builds = session.renderer.accelerators.builds
    bpy.data.lights["Lamp"].energy *= 0.5
    bpy.context.view_layer.update()
    finished(session)
    assert session.renderer.accelerators.builds == builds
    assert after[..., :3].mean() / before[..., :3].mean() == pytest.approx(4.0, rel=1e-4)


def test_mesh_edits_read_again_only_what_changed(bpy, session):
    """Moving the cube re-places the meshes without reading them and builds no mesh's BVH;
    editing its vertices reads and builds the cube alone again; each shows in the next
    frame, and matches F12's render of the edited scene (same seed)."""
    from kaustika.core.render import render
    from kaustika.engine import export
    from kaustika.engine.viewport import viewport_settings
    from kaustika.engine.properties import read_settings
    before = finished(session)
    accelerators = session.renderer.accelerators
    reads, builds, mesh_builds = session.meshes.reads, accelerators.builds, accelerators.mesh_builds
    bpy.data.objects["Cube"].location.x += 1.0
    bpy.context.view_layer.update()
    moved = finished(session)
    # A new Embree scene of instances, every mesh's BVH kept (core.embree.InstancedScene).
    assert session.meshes.reads == reads and accelerators.builds == builds + 1
    assert accelerators.mesh_builds == mesh_builds
    assert np.abs(moved - before).mean() > 1e-3
    cube = bpy.data.meshes["Cube"]
    for v in cube.vertices:
        if v.co.z > 1.0:
            v.co.z = 2.5            # a taller cube
    cube.update()
    bpy.context.view_layer.update()
    taller = finished(session)
    assert session.meshes.reads == reads + 1 and accelerators.builds == builds + 2
    assert accelerators.mesh_builds == mesh_builds + 1          # the cube's alone
    assert np.abs(taller - moved).mean() > 1e-3
    f12, _ = render(export.export(bpy.context.evaluated_depsgraph_get()),
                    viewport_settings(read_settings(bpy.context.scene)))
    np.testing.assert_allclose(taller, f12[::-1], rtol=1e-4, atol=1e-5)


def test_material_edit_shows_in_the_next_frame(bpy, session):
    before = finished(session)
    nodes = bpy.data.materials["Grey"].node_tree.nodes
    nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.8, 0.1, 0.1, 1.0)
    bpy.context.view_layer.update()
    after = finished(session)
    red, green = after[..., 0].mean() / before[..., 0].mean(), after[..., 1].mean() / before[..., 1].mean()
    assert green < 0.5 and red > 0.9


def test_view_and_settings_changes_restart_without_export(bpy, session):
    """Orbiting the view and changing a Kaustika setting render again from the exported
    scene; moving the scene camera (not the viewport's camera) changes nothing."""
    import mathutils
    before = finished(session)
    exports, restarts = session.exports, session.renderer.restarts
    builds = session.renderer.accelerators.builds
    view = camera_view(bpy)
    moved = mathutils.Matrix.Translation((0.5, 0.0, 0.0)) @ mathutils.Matrix(
        [view.view_matrix[i:i + 4] for i in (0, 4, 8, 12)])
    session.update_view(type(view).from_matrices(moved, mathutils.Matrix(
        [view.window_matrix[i:i + 4] for i in (0, 4, 8, 12)]), W, H))
    assert session.renderer.restarts == restarts + 1
    assert np.abs(finished(session) - before).mean() > 1e-3
    bpy.context.scene.kaustika.max_depth = 0
    bpy.context.view_layer.update()
    assert session.renderer.restarts == restarts + 2
    direct_only = finished(session)
    bpy.context.scene.camera.location.x += 1.0
    bpy.context.view_layer.update()
    assert session.exports == exports and session.renderer.restarts == restarts + 2
    assert direct_only.mean() > 0.0
    # Neither restart (nor either's two stages) built Embree again (core.accel.AcceleratorCache).
    assert session.renderer.accelerators.builds == builds


def test_restart_mid_render_and_free_leave_no_thread(bpy, session):
    """Restarts while a long render runs stop it (should_stop) without waiting; free()
    joins every thread.  Frames never go back to an older restart's image, and a freed
    session publishes and starts nothing more."""
    bpy.context.scene.kaustika.viewport_passes = 100000
    bpy.context.view_layer.update()
    generations = []
    original = session.renderer._publish

    def spy(generation, *args, **kwargs):
        original(generation, *args, **kwargs)
        frame = session.frame()      # None until a restart's first image (a stopped one's is dropped)
        if frame is not None:
            generations.append(frame.generation)

    session.renderer._publish = spy
    for width in (W + 2, W, W + 2, W):
        session.update_view(camera_view(bpy, width, H))
        time.sleep(0.05)
    assert session.free()
    assert viewport_threads() == []
    assert generations and generations == sorted(generations)
    version = session.frame().version
    session.update_view(camera_view(bpy, W + 4, H))
    assert viewport_threads() == [] and session.frame().version == version


def test_invalid_setting_shows_the_reason_instead(bpy, session):
    finished(session)
    bpy.context.scene.kaustika.algorithm = "lt"
    bpy.context.scene.camera.data.type = "ORTHO"      # lt refuses an orthographic view
    view = camera_view(bpy)
    bpy.context.view_layer.update()
    session.update_view(view)
    frame = session.renderer.wait()
    assert frame.done and frame.error and "orthographic" in frame.message
