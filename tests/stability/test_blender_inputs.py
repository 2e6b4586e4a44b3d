"""Bad input and degenerate meshes through Blender (engine/export.py, engine/batch.py and
``kaustika render``): a clear one-line message and a nonzero exit, or a finite image.
What tests/blender/test_export.py already covers (missing / corrupt file, no camera,
unknown setting, passes = time_limit = 0) is not repeated here."""
from __future__ import annotations

import numpy as np
import pytest

bpy_mod = pytest.importorskip("bpy")


@pytest.fixture
def bpy():
    from kaustika.engine import batch
    batch.ensure_registered()
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location = (0, -4, 0.5)
    cam.rotation_euler = (np.radians(85), 0, 0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.engine = "KAUSTIKA"
    scene.render.resolution_x, scene.render.resolution_y = 8, 8
    scene.render.resolution_percentage = 100
    return bpy


def add_mesh(bpy, name, verts, faces, smooth=False):
    me = bpy.data.meshes.new(name)
    me.from_pydata(verts, [], faces)
    me.update()
    me.polygons.foreach_set("use_smooth", [smooth] * len(me.polygons))
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def add_lamp(bpy, power=500.0):
    lamp = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", "POINT"))
    lamp.data.energy = power
    lamp.location = (0, 0, 3)
    bpy.context.scene.collection.objects.link(lamp)


def degenerate_meshes(bpy):
    """A floor, plus: a face whose vertices coincide, a collinear face, a sliver 1e-9 wide,
    a duplicated face, loose vertices and edges, a smooth-shaded 6-sided 'sphere'."""
    add_mesh(bpy, "Floor", [(-5, -5, 0), (5, -5, 0), (5, 5, 0), (-5, 5, 0)], [(0, 1, 2, 3)])
    add_mesh(bpy, "Point", [(0, 0, 1), (0, 0, 1), (0, 0, 1)], [(0, 1, 2)])
    add_mesh(bpy, "Line", [(0, 0, 1), (1, 0, 1), (2, 0, 1)], [(0, 1, 2)])
    add_mesh(bpy, "Sliver", [(0, 0, 0.5), (1, 0, 0.5), (1, 1e-9, 0.5)], [(0, 1, 2)])
    add_mesh(bpy, "Dup", [(-1, 1, 0.2), (1, 1, 0.2), (1, 2, 0.2), (-1, 1, 0.2), (1, 1, 0.2), (1, 2, 0.2)],
             [(0, 1, 2), (3, 4, 5)])
    me = bpy.data.meshes.new("Loose")
    me.from_pydata([(0, 0, 0), (1, 1, 1), (2, 2, 2)], [(0, 1)], [])
    ob = bpy.data.objects.new("Loose", me)
    bpy.context.scene.collection.objects.link(ob)
    octa = [(1, 0, 1), (-1, 0, 1), (0, 1, 1), (0, -1, 1), (0, 0, 2), (0, 0, 0.01)]
    add_mesh(bpy, "Octa", octa, [(0, 2, 4), (2, 1, 4), (1, 3, 4), (3, 0, 4), (2, 0, 5), (1, 2, 5), (3, 1, 5),
                                 (0, 3, 5)], smooth=True)
    add_lamp(bpy)


def test_degenerate_meshes_export_finite(bpy):
    from kaustika.engine import export as ex
    degenerate_meshes(bpy)
    scene = ex.export(bpy.context.evaluated_depsgraph_get())
    assert np.all(np.isfinite(scene.geometry.vertices))
    assert np.all(np.isfinite(scene.geometry.normals)), "export wrote NaN shading normals"


@pytest.mark.parametrize("algorithm", ["pt", "pm"])
def test_degenerate_meshes_render_finite(bpy, tmp_path, algorithm):
    from kaustika.engine import batch
    degenerate_meshes(bpy)
    scene = bpy.context.scene
    batch.apply_overrides(scene, passes=2, time_limit=0.0, algorithm=algorithm, seed=1,
                          sets=["global_photons=5000", "caustic_photons=1000",
                                "final_gather_rays=2"])
    path = batch.set_output(scene, str(tmp_path / "degenerate.exr"))
    batch.render(scene)
    img = batch.read_image(path)
    stats = batch.last_stats()
    assert stats["error"] is None, stats["error"]
    assert np.all(np.isfinite(img)) and img[..., :3].min() >= 0 and img[..., :3].max() > 0
    assert stats["dropped_samples"] == 0


def run_cli(*argv):
    from kaustika.engine.cli import main
    return main(list(argv))


def one_line(capsys):
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("kaustika:")]
    assert len(err) == 1, err
    return err[0]


@pytest.fixture
def blend(bpy, tmp_path):
    add_mesh(bpy, "Floor", [(-5, -5, 0), (5, -5, 0), (5, 5, 0), (-5, 5, 0)], [(0, 1, 2, 3)])
    add_lamp(bpy)
    path = str(tmp_path / "scene.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    return path


@pytest.mark.parametrize("setting, message", [
    ("max_radius=-1", "below the minimum"),
    ("global_photons=0", "below the minimum"),
    ("photons_per_estimate=0", "below the minimum"),
    ("max_radius=nan", "NaN is not a valid value"),
])
def test_cli_invalid_photon_settings(capsys, blend, tmp_path, setting, message):
    rc = run_cli("render", blend, "-o", str(tmp_path / "o.exr"), "--algorithm", "pm", "--set", setting)
    assert rc == 2
    line = one_line(capsys)
    assert message in line and setting.split("=")[0] in line, line


def test_cli_photon_budget_larger_than_memory(capsys, blend, tmp_path):
    """1e9 photons x 13 stores: refused before tracing with the numbers, nonzero exit."""
    rc = run_cli("render", blend, "-o", str(tmp_path / "o.exr"), "--algorithm", "pm",
                 "--set", "global_photons=1000000000", "--set", "photon_max_depth=12")
    assert rc != 0
    line = one_line(capsys)
    assert "photon budget too large" in line and "GB" in line, line


def test_missing_texture_renders_with_a_warning(bpy, tmp_path):
    """An Image Texture whose file does not exist: a warning naming it, a finite image."""
    from kaustika.engine import batch
    ob = add_mesh(bpy, "Floor", [(-5, -5, 0), (5, -5, 0), (5, 5, 0), (-5, 5, 0)], [(0, 1, 2, 3)])
    add_lamp(bpy)
    mat = bpy.data.materials.new("Textured")
    if mat.node_tree is None:
        mat.use_nodes = True
    nt = mat.node_tree
    tex = nt.nodes.new("ShaderNodeTexImage")
    img = bpy.data.images.new("missing", 4, 4)
    img.source = "FILE"
    img.filepath = str(tmp_path / "missing.png")     # no such file
    tex.image = img
    bsdf = nt.nodes.get("Principled BSDF") or nt.nodes.new("ShaderNodeBsdfPrincipled")
    nt.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    nt.links.new(bsdf.outputs[0], nt.get_output_node("ALL").inputs["Surface"])
    ob.data.materials.append(mat)
    scene = bpy.context.scene
    batch.apply_overrides(scene, passes=1, time_limit=0.0, algorithm="pt", seed=1)
    path = batch.set_output(scene, str(tmp_path / "tex.exr"))
    batch.render(scene)
    stats = batch.last_stats()
    assert stats["error"] is None, stats["error"]
    assert any("missing" in w.lower() or "not found" in w.lower() or "cannot" in w.lower()
               for w in stats["warnings"]), stats["warnings"]
    assert np.all(np.isfinite(batch.read_image(path)))


class BreakAfter:
    """A stand-in for the RenderEngine's test_break(): counts its calls and the mesh
    conversions between them; turns true at call ``at`` (never, by default)."""

    def __init__(self, at=None):
        self.at, self.calls, self.after_true = at, 0, 0
        self.conversions, self.between = 0, []

    def test_break(self):
        self.between.append(self.conversions)
        self.conversions = 0
        self.calls += 1
        if self.at is not None and self.calls >= self.at:
            self.after_true += self.calls > self.at
            return True
        return False


def many_objects(bpy, distinct=20, instances=200):
    """``distinct`` meshes of their own and ``instances`` objects sharing one mesh."""
    for i in range(distinct):
        add_mesh(bpy, f"Own{i}", [(i, 0, 0), (i + 0.5, 0, 0), (i, 0.5, 0)], [(0, 1, 2)])
    shared = bpy.data.meshes.new("Shared")
    shared.from_pydata([(0, 0, 1), (0.5, 0, 1), (0, 0.5, 1)], [], [(0, 1, 2)])
    for i in range(instances):
        ob = bpy.data.objects.new(f"Inst{i}", shared)
        ob.location = (0, i * 0.01, 0)
        bpy.context.scene.collection.objects.link(ob)
    add_lamp(bpy)


def test_export_polls_test_break_after_every_mesh_and_every_64_instances(bpy, monkeypatch):
    from kaustika.engine import export as ex
    many_objects(bpy)
    engine = BreakAfter()
    real = ex.mesh_arrays

    def counted(me):
        engine.conversions += 1
        return real(me)

    monkeypatch.setattr(ex, "mesh_arrays", counted)
    scene = ex.export(bpy.context.evaluated_depsgraph_get(), engine=engine)
    assert scene.geometry.count == 20 + 200
    assert max(engine.between + [engine.conversions]) <= 1, "more than one mesh converted between two polls"
    assert engine.calls >= 21 + 220 // ex.TEST_BREAK_EVERY


@pytest.mark.parametrize("at", [1, 5, 25])
def test_export_cancelled_at_the_next_poll(bpy, at):
    """test_break() turning true ends the export at that poll (ExportCancelled, which the
    engine turns into a cancelled, black result): it is not asked again."""
    from kaustika.engine import export as ex
    many_objects(bpy)
    engine = BreakAfter(at=at)
    with pytest.raises(ex.ExportCancelled):
        ex.export(bpy.context.evaluated_depsgraph_get(), engine=engine)
    assert engine.calls == at and engine.after_true == 0
