"""The bidirectional family through Blender's pipeline: bpt and vcm on the Cornell box
against Cycles on the same .blend (the references are the cached ones of test_cornell)."""
import os
import sys

import numpy as np
import pytest

import references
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


def build_open_cornell(path, camera_distance=0.8, lamp_size=(0.13, 0.105)):
    """Cornell's measured box (0.556 x 0.559 x 0.549 m, open front) as a new Blender user
    builds it: Principled walls, a small rectangular area lamp 1 mm under the ceiling, a
    camera with Blender's default 0.1 m near clip ``camera_distance`` in front of the
    opening, vertical sensor fit, 39.3 degrees."""
    import math

    import bpy
    sys.path.insert(0, os.path.join(references.REPO, "scenes"))
    import build as B
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.resolution_x = scene.render.resolution_y = 24
    scene.render.resolution_percentage = 100
    scene.render.engine = "KAUSTIKA"
    scene.view_settings.view_transform = "Standard"
    scene.world = bpy.data.worlds.new("World")
    scene.world.color = (0.0, 0.0, 0.0)
    W, D, H = 0.556, 0.559, 0.549
    white = B.material("White", "PRINCIPLED", (0.73, 0.73, 0.73))
    red = B.material("Red", "PRINCIPLED", (0.63, 0.065, 0.05))
    green = B.material("Green", "PRINCIPLED", (0.14, 0.45, 0.091))
    B.quad("Floor", [(0, 0, 0), (W, 0, 0), (W, D, 0), (0, D, 0)], white)
    B.quad("Ceiling", [(0, 0, H), (0, D, H), (W, D, H), (W, 0, H)], white)
    B.quad("Back", [(0, D, 0), (W, D, 0), (W, D, H), (0, D, H)], white)
    B.quad("Left", [(0, 0, 0), (0, D, 0), (0, D, H), (0, 0, H)], red)
    B.quad("Right", [(W, 0, 0), (W, 0, H), (W, D, H), (W, D, 0)], green)
    B.box_object("ShortBlock", (0.186, 0.169, 0.0825), (0.165, 0.165, 0.165), -17.0, white)
    B.lamp("Lamp", "AREA", (W / 2, D / 2, H - 0.001), shape="RECTANGLE", size=lamp_size[0], size_y=lamp_size[1],
           energy=10.0)
    cam = bpy.data.cameras.new("Camera")          # Blender's default clip_start, 0.1 m
    cam.sensor_fit = "VERTICAL"
    cam.angle_y = math.radians(39.3)
    ob = bpy.data.objects.new("Camera", cam)
    ob.location = (W / 2, -camera_distance, H / 2)
    ob.rotation_euler = (math.pi / 2, 0.0, 0.0)
    scene.collection.objects.link(ob)
    scene.camera = ob
    bpy.ops.wm.save_as_mainfile(filepath=str(path))


@pytest.fixture(scope="module")
def open_cornell(bpy_session, tmp_path_factory):
    """The two open-box .blend files and each one's pt render (128 passes)."""
    from kaustika.engine import batch
    out = tmp_path_factory.mktemp("open_cornell")
    files = {}
    for name, kw in OPEN_CORNELL.items():
        path = out / f"{name}.blend"
        build_open_cornell(path, **kw)
        files[name] = str(path)

    def render(name, algorithm, passes, seed):
        exr = str(out / f"{name}-{algorithm}-{seed}.exr")
        st = batch.render_file(files[name], exr, seed=seed, passes=passes, time_limit=0.0, algorithm=algorithm,
                               sets=[("processes", 1)])
        return batch.read_image(exr), st
    refs = {name: render(name, "pt", 128, 1)[0] for name in OPEN_CORNELL}
    return render, refs


# Issue 15: bpt and vcm were +3.0 % on such a box (the first camera segment measured from
# the near clip plane); the 2 m test box with its 0.01 m clip never showed it.
OPEN_CORNELL = {"measured": dict(), "close_square_lamp": dict(camera_distance=0.35, lamp_size=(0.2, 0.2))}


@pytest.mark.parametrize("algorithm", ["lt", "bpt", "bpm", "vcm"])
@pytest.mark.parametrize("case", sorted(OPEN_CORNELL))
def test_open_cornell_box_modes_match_path_tracer(case, algorithm, open_cornell):
    render, refs = open_cornell
    img, st = render(case, algorithm, 32, 2)
    assert np.all(np.isfinite(img)) and st.get("dropped_samples", 0) == 0
    t = S.mean_test(img, refs[case])
    assert t.ok(rel_tol=0.03, z_max=4.0), f"{case} {algorithm}: {t}"
