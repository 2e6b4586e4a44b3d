"""Depth of field through Blender (engine/camera.py's thin lens against Cycles on the same
.blend) and the warnings for what the export drops: motion blur, hair, displacement and
volumes, each once and naming the object."""
from __future__ import annotations

import hashlib
import os

import numpy as np
import pytest

import references
import stats as S
from scene_building import empty_file_with_camera


@pytest.fixture
def bpy(bpy_session):
    """A fresh, empty file with a camera (the add-on stays registered)."""
    bpy = bpy_session
    scene = empty_file_with_camera(bpy)
    scene.render.resolution_x, scene.render.resolution_y = 64, 48
    scene.render.resolution_percentage = 100
    return bpy


def export(bpy):
    from kaustika.engine import export as ex
    return ex.export(bpy.context.evaluated_depsgraph_get())


def add_cube(bpy, name, location=(0, 0, 0)):
    me = bpy.data.meshes.new(name)
    v = [(-1, -1, -1), (1, -1, -1), (1, 1, -1), (-1, 1, -1), (-1, -1, 1), (1, -1, 1), (1, 1, 1), (-1, 1, 1)]
    f = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    me.from_pydata(v, [], f)
    me.update()
    ob = bpy.data.objects.new(name, me)
    ob.location = location
    bpy.context.scene.collection.objects.link(ob)
    return ob


# --------------------------------------------------------------------------- export

def test_thin_lens_from_the_f_stop_as_cycles(bpy):
    """Cycles' blender/camera.cpp: radius = lens [mm] 1e-3 / (2 f-stop), ortho 1 / (2 f-stop);
    blades, rotation and ratio as set; without DOF a pinhole."""
    cam = bpy.context.scene.camera
    assert export(bpy).camera.lens_radius == 0.0
    dof = cam.data.dof
    cam.data.lens = 35.0
    dof.use_dof, dof.aperture_fstop, dof.focus_distance = True, 1.4, 4.5
    dof.aperture_blades, dof.aperture_rotation, dof.aperture_ratio = 7, 0.4, 1.6
    c = export(bpy).camera
    assert c.lens_radius == pytest.approx(0.035 / 2.8) and c.focus_distance == pytest.approx(4.5)
    assert (c.aperture_blades, c.aperture_rotation, c.aperture_ratio) == (7, pytest.approx(0.4), pytest.approx(1.6))
    assert not [w for w in export(bpy).warnings if "depth of field" in w]
    cam.data.type = "ORTHO"
    assert export(bpy).camera.lens_radius == pytest.approx(1.0 / 2.8)


def test_focus_object_distance_along_the_view_axis(bpy):
    """Cycles' blender_camera_focal_distance: |view axis . (camera - target)|, so a target
    off the axis focuses at its depth, not its distance."""
    cam = bpy.context.scene.camera
    cam.location, cam.rotation_euler = (0.0, -5.0, 1.0), (np.pi / 2, 0.0, 0.0)   # looks along +y
    target = bpy.data.objects.new("Target", None)
    bpy.context.scene.collection.objects.link(target)
    target.location = (2.0, 1.5, 0.0)
    cam.data.dof.use_dof, cam.data.dof.focus_object = True, target
    assert export(bpy).camera.focus_distance == pytest.approx(6.5, abs=1e-5)


# --------------------------------------------------------------------------- DOF vs Cycles

REF_SPP = 1024
REF_SEEDS = (1, 2)
PASSES = {"pt": 64, "bpt": 16}
SEEDS = (11, 12)
# Defocused variants of scenes/cornell.blend; the tag names the file (bump it when the
# variant changes, so the cached Cycles references are rendered anew).
#   persp: f/0.1 (aperture radius 0.25 m) through a 6-blade anamorphic aperture, focused on
#          an empty 2 m ahead and off the view axis: the box's front edges (2.8 m) blur over
#          ~3 pixels, the back wall (4.8 m) over ~6.
#   ortho: orthographic, f/2 (radius 1 / (2 f-stop) = 0.25, as Cycles), a round aperture,
#          focus distance 2 m.
VARIANTS = {
    "persp": dict(tag="cornell_dof2", fstop=0.1, blades=6, rotation=0.3, ratio=1.3, focus_object=(0.4, 2.0, 0.3)),
    "ortho": dict(tag="cornell_dof_ortho1", fstop=2.0, blades=0, rotation=0.0, ratio=1.0, focus_distance=2.0,
                  ortho_scale=2.4),
}


def defocused_cornell(bpy_session, kind: str) -> str:
    """The variant's .blend, written once per source file (its digest in the name) so the
    cached Cycles references stay valid; returns its path without .blend (an absolute
    scene name, as references.cycles_reference takes)."""
    bpy = bpy_session
    from kaustika.engine import batch
    v = VARIANTS[kind]
    source = references.blend_path("cornell")
    digest = hashlib.sha256(open(source, "rb").read()).hexdigest()[:12]
    folder = os.path.join(references.REPO, ".cache", "scenes")
    name = os.path.join(folder, f"{v['tag']}-{digest}")
    if not os.path.exists(name + ".blend"):
        os.makedirs(folder, exist_ok=True)
        scene = batch.open_blend(source)
        cam = scene.camera
        dof = cam.data.dof
        dof.use_dof, dof.aperture_fstop = True, v["fstop"]
        dof.aperture_blades, dof.aperture_rotation, dof.aperture_ratio = v["blades"], v["rotation"], v["ratio"]
        if "focus_object" in v:
            focus = bpy.data.objects.new("Focus", None)
            scene.collection.objects.link(focus)
            focus.location = cam.location + type(cam.location)(v["focus_object"])
            dof.focus_object = focus
        else:
            dof.focus_distance = v["focus_distance"]
        if "ortho_scale" in v:
            cam.data.type, cam.data.ortho_scale = "ORTHO", v["ortho_scale"]
        tmp = name + ".tmp.blend"
        bpy.ops.wm.save_as_mainfile(filepath=tmp, copy=True)
        os.replace(tmp, name + ".blend")
    return name


@pytest.fixture(scope="module")
def dof_renders(request, scenes, bpy_session, tmp_path_factory, cycles_reference):
    from kaustika.engine import batch
    kind, algorithm = request.param
    name = defocused_cornell(bpy_session, kind)
    refs = [cycles_reference(name, REF_SPP, s) for s in REF_SEEDS]
    out = tmp_path_factory.mktemp(f"dof-{kind}-{algorithm}")
    xs, all_stats = [], []
    for seed in SEEDS:
        path = str(out / f"{seed}.exr")
        all_stats.append(batch.render_file(name + ".blend", path, seed=seed, passes=PASSES[algorithm],
                                           time_limit=0.0, algorithm=algorithm, sets=[], resolution=None))
        xs.append(batch.read_image(path))
    return kind, algorithm, xs, refs, all_stats


# bpt also connects light vertices to the lens; lt refuses orthographic cameras and bpt skips
# the connection there, so the orthographic lens is pt's.
CASES = [("persp", "pt"), ("persp", "bpt"), ("ortho", "pt")]


@pytest.mark.parametrize("dof_renders", CASES, indirect=True, ids=[f"{k}-{a}" for k, a in CASES])
def test_defocused_cornell_box_matches_cycles(dof_renders):
    """Mean within 2 % (and 4 standard errors) and per-pixel relMSE at the noise level."""
    kind, algorithm, xs, refs, all_stats = dof_renders
    assert all(not [w for w in st.get("warnings", []) if "Camera" in w] for st in all_stats)
    t = S.mean_test(np.mean(xs, axis=0), np.mean(refs, axis=0))
    r = S.relmse_noise_ratio(xs, refs)
    print(f"{kind} {algorithm}: {t}; {r}")
    assert t.ok(rel_tol=0.02, z_max=4.0), str(t)
    assert r.ratio < 1.3, str(r)


@pytest.mark.parametrize("dof_renders", [("persp", "pt")], indirect=True, ids=["persp-pt"])
def test_the_cycles_reference_is_defocused(dof_renders, cycles_reference):
    """The check can fail: the pinhole Cornell box (same camera, no DOF) differs from the
    defocused Cycles reference by far more than the noise."""
    _, _, _, refs, _ = dof_renders
    sharp = [cycles_reference("cornell", REF_SPP, s) for s in REF_SEEDS]
    assert S.relmse_noise_ratio(sharp, refs).ratio > 3


# --------------------------------------------------------------------------- dropped features

def warnings_naming(scene, name):
    return [w for w in scene.warnings if f"'{name}'" in w]


def material_with_output(bpy, name, socket, node_type):
    mat = bpy.data.materials.new(name)
    if bpy.app.version < (5, 0, 0):
        mat.use_nodes = True
    tree = mat.node_tree
    out = next(n for n in tree.nodes if n.type == "OUTPUT_MATERIAL")
    node = tree.nodes.new(node_type)
    tree.links.new(node.outputs[0], out.inputs[socket])
    return mat


def instance_twice(bpy, ob):
    """Two collection instances of ``ob``: the object is exported three times."""
    coll = bpy.data.collections.new(ob.name + "Coll")
    coll.objects.link(ob)
    for k in range(2):
        empty = bpy.data.objects.new(f"{ob.name}Inst{k}", None)
        empty.instance_type, empty.instance_collection = "COLLECTION", coll
        empty.location = (3.0 * (k + 1), 0.0, 0.0)
        bpy.context.scene.collection.objects.link(empty)


def test_displacement_warns_once_naming_the_object(bpy):
    ob = add_cube(bpy, "Rock")
    ob.data.materials.append(material_with_output(bpy, "Bumpy", "Displacement", "ShaderNodeDisplacement"))
    instance_twice(bpy, ob)
    s = export(bpy)
    ws = warnings_naming(s, "Rock")
    assert len(ws) == 1 and "displacement" in ws[0] and "'Bumpy'" in ws[0], s.warnings
    add_cube(bpy, "Plain", (0, 5, 0)).data.materials.append(bpy.data.materials.new("Flat"))
    assert warnings_naming(export(bpy), "Plain") == []


def test_volume_material_is_read_and_volume_object_warns_once(bpy):
    """A material's Volume is a medium (issue 19, engine.volumes), with no warning; a linked
    Density is named; a volume object (OpenVDB grid) is skipped with one warning."""
    ob = add_cube(bpy, "Fog")
    haze = material_with_output(bpy, "Haze", "Volume", "ShaderNodeVolumePrincipled")
    ob.data.materials.append(haze)
    vol = bpy.data.objects.new("Cloud", bpy.data.volumes.new("Cloud"))
    bpy.context.scene.collection.objects.link(vol)
    s = export(bpy)
    assert warnings_naming(s, "Fog") == [] and not [w for w in s.warnings if "Haze" in w], s.warnings
    i = s.materials.names.index("Haze")
    m = s.materials.medium[i]
    assert m >= 0 and not s.materials.null_surface[i] and s.has_media
    # Principled Volume defaults: Color 0.5, Density 1, Absorption Color black.
    assert np.allclose(s.media.sigma_s[m], 0.5) and np.allclose(s.media.sigma_a[m], 0.5)
    ws = warnings_naming(s, "Cloud")
    assert len(ws) == 1 and "volume" in ws[0], s.warnings
    tree = haze.node_tree
    noise = tree.nodes.new("ShaderNodeTexNoise")
    tree.links.new(noise.outputs["Fac"], next(n for n in tree.nodes if n.type == "PRINCIPLED_VOLUME").inputs["Density"])
    s = export(bpy)
    assert any("Haze" in w and "Density" in w for w in s.warnings), s.warnings


def test_hair_particles_and_curves_warn_once_naming_the_object(bpy):
    ob = add_cube(bpy, "Furry")
    ob.modifiers.new("Fur", "PARTICLE_SYSTEM")
    ob.particle_systems[0].settings.type = "HAIR"
    curves = bpy.data.hair_curves.new("Strands")
    curves.add_curves([4])
    strands = bpy.data.objects.new("Strands", curves)
    bpy.context.scene.collection.objects.link(strands)
    s = export(bpy)
    ws = warnings_naming(s, "Furry")
    assert len(ws) == 1 and "hair" in ws[0], s.warnings
    ws = warnings_naming(s, "Strands")
    assert len(ws) == 1 and "hair" in ws[0], s.warnings
    assert s.geometry.count == 12                       # the emitter is still rendered


def test_motion_blur_warns_once_naming_the_moving_object(bpy):
    scene = bpy.context.scene
    ob = add_cube(bpy, "Mover")
    add_cube(bpy, "Still", (0, 4, 0))
    ob.keyframe_insert("location", frame=1)
    ob.location = (2, 0, 0)
    ob.keyframe_insert("location", frame=10)
    instance_twice(bpy, ob)
    assert warnings_naming(export(bpy), "Mover") == []           # motion blur off: nothing
    scene.render.use_motion_blur = True
    s = export(bpy)
    ws = warnings_naming(s, "Mover")
    assert len(ws) == 1 and "motion blur" in ws[0], s.warnings
    assert warnings_naming(s, "Still") == [] and not [w for w in s.warnings if w.startswith("Scene")]
    ob.animation_data_clear()
    s = export(bpy)                                              # nothing moves: one for the scene
    assert [w for w in s.warnings if "motion blur" in w] == [
        f"Scene '{scene.name}': motion blur is not supported; rendering the frame's time"], s.warnings


def test_dropped_features_reach_the_render_report(bpy, tmp_path):
    """Through Blender's pipeline: the render's stats (the engine's report) carry the
    export's warning, once."""
    from kaustika.engine import batch
    scene = bpy.context.scene
    scene.render.engine = batch.ENGINE_ID
    ob = add_cube(bpy, "Furry")
    ob.modifiers.new("Fur", "PARTICLE_SYSTEM")
    ob.particle_systems[0].settings.type = "HAIR"
    scene.camera.location = (0.0, -6.0, 0.0)
    scene.camera.rotation_euler = (np.pi / 2, 0.0, 0.0)
    path = str(tmp_path / "furry.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path, copy=True)
    stats = batch.render_file(path, str(tmp_path / "furry.exr"), seed=1, passes=1, time_limit=0.0,
                              algorithm="pt", sets=[], resolution="16x12")
    ws = [w for w in stats.get("warnings", []) if "'Furry'" in w]
    assert len(ws) == 1 and "hair particle system 'Fur'" in ws[0], stats.get("warnings")
