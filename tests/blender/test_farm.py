"""The Flamenco job type (farm/flamenco/kaustika_progressive.js), run as a Manager and its
Workers would: the script runs under node with Flamenco's job-authoring API
(flamenco_harness.js), the tasks and dependencies it creates are checked, then its commands
run as subprocesses in dependency order -- ``{blender}`` is tools/blender_launcher.py here
(Blender's command line through bpy), Blender itself on a farm -- and the merged frame is
compared with a one-machine render."""
import json
import os
import shlex
import shutil
import subprocess
import sys

import numpy as np
import pytest

from kaustika.engine import farm

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
JOB_TYPE = os.path.join(REPO, "farm", "flamenco", "kaustika_progressive.js")
HARNESS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "flamenco_harness.js")
LAUNCHER = os.path.join(REPO, "tools", "blender_launcher.py")
BLENDER_ARGS = "-b -y"          # Flamenco's default {blenderArgs}
PASSES, SEED = 6, 3

pytestmark = pytest.mark.skipif(shutil.which("node") is None, reason="node is not installed")


@pytest.fixture(scope="module")
def shot(scenes, tmp_path_factory):
    """A tiny .blend as an artist would submit it: Kaustika settings saved in the file."""
    import bpy
    from kaustika.engine import batch
    scene = batch.open_blend(os.path.join(scenes, "cornell.blend"))
    batch.apply_overrides(scene, seed=SEED, passes=PASSES, time_limit=0.0, algorithm="vcm",
                          resolution=(16, 16), sets=[("processes", 1)])
    path = str(tmp_path_factory.mktemp("farm") / "shot.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    return path, scene.name


def compile_job(tmp_path, **settings):
    settings_file = tmp_path / "settings.json"
    settings_file.write_text(json.dumps(settings))
    proc = subprocess.run(["node", HARNESS, JOB_TYPE, str(settings_file)], capture_output=True, text=True)
    result = json.loads(proc.stdout)
    return proc.returncode, result


def job_settings(tmp_path, blendfile, scene, **changes):
    return {"frames": "1", "parts": 3, "passes": PASSES, "time_per_part": 0.0,
            "render_output_root": str(tmp_path / "out"), "add_path_components": 0,
            "render_output_path": str(tmp_path / "out" / "job" / "{timestamp}" / "######"),
            "blendfile": blendfile, "scene": scene, **changes}


def command_line(command) -> list[str]:
    """A blender-render command as a Worker builds it (Flamenco: command_blender.go):
    {exe} {exeArgs} {argsBefore} {blendfile} {args}, variables expanded."""
    p = command["parameters"]
    assert command["name"] == "blender-render" and p["exe"] == "{blender}" and p["exeArgs"] == "{blenderArgs}"
    return ([sys.executable, LAUNCHER] + shlex.split(BLENDER_ARGS) + p["argsBefore"]
            + ([p["blendfile"]] if p["blendfile"] else []) + p["args"])


def in_dependency_order(tasks):
    done, order = set(), []
    while len(order) < len(tasks):
        ready = [t for t in tasks if t["name"] not in done and set(t["dependencies"]) <= done]
        assert ready, "a dependency cycle"
        for t in ready:
            done.add(t["name"])
            order.append(t)
    return order


def arg_after(args, flag):
    return args[args.index(flag) + 1]


def test_job_type_authors_part_tasks_and_a_dependent_merge_per_frame(shot, tmp_path):
    blend, scene = shot
    code, job = compile_job(tmp_path, **job_settings(tmp_path, blend, scene, frames="1-2", parts=3))
    assert code == 0, job
    assert {"frames", "parts", "passes", "time_per_part", "render_output_path", "blendfile"} <= {
        s["key"] for s in job["job_type"]["settings"]}
    tasks = {t["name"]: t for t in job["tasks"]}
    assert len(tasks) == 2 * (3 + 1)
    outputs = set()
    for frame in (1, 2):
        parts = [tasks[f"render-{frame}-part{k}of3"] for k in (1, 2, 3)]
        merge = tasks[f"merge-{frame}"]
        assert sorted(merge["dependencies"]) == sorted(t["name"] for t in parts)
        for k, task in enumerate(parts, 1):
            assert task["type"] == "blender" and not task["dependencies"]
            args = task["commands"][0]["parameters"]["args"]
            assert arg_after(args, "--python-expr") == farm.SETUP_EXPR
            assert arg_after(args, "--python-exit-code") == "1" and arg_after(args, "--engine") == "KAUSTIKA"
            assert args[args.index("--"):] == ["--", "--part", f"{k}/3", "--passes", str(PASSES), "--time", "0"]
            assert arg_after(args, "--render-frame") == str(frame)
            outputs.add((frame, arg_after(args, "--render-output")))
        margs = merge["commands"][0]["parameters"]["args"]
        assert arg_after(margs, "--python-expr") == farm.MERGE_EXPR
        assert merge["commands"][0]["parameters"]["blendfile"] == ""
        assert arg_after(margs, "--merge").endswith(f"{frame:06d}.exr")
    # Each part writes files of its own name (Flamenco's render settings skip existing files).
    assert len({o for _, o in outputs}) == 3 and len(outputs) == 6
    # The timestamp is filled in and recorded in the job's settings.
    assert "{timestamp}" not in job["settings"]["render_output_path"]
    # The command line's Python stays short: the logic ships in the add-on.
    assert len(farm.SETUP_EXPR) < 400 and len(farm.MERGE_EXPR) < 400


@pytest.mark.parametrize("changes,reason", [
    ({"passes": 0, "time_per_part": 0.0}, "both 0"),
    ({"passes": 2, "parts": 3}, "would render no pass"),
    ({"parts": 0}, "parts must be an integer >= 1"),
    ({"frames": "x"}, "invalid range"),
])
def test_job_type_refuses_bad_settings(shot, tmp_path, changes, reason):
    code, job = compile_job(tmp_path, **job_settings(tmp_path, *shot, **changes))
    assert code == 1 and reason in job["error"], job


def test_job_type_settings_evaluate_in_blender(shot):
    """The add-on evaluates each setting's ``eval`` with these names at submission."""
    import tempfile
    from pathlib import Path
    import bpy
    settings = job_settings(Path("/tmp"), *shot)
    names = {"C": bpy.context, "bpy": bpy, "Path": Path, "abspath": os.path.abspath, "jobname": "job",
             "last_n_dir_parts": lambda n: Path(), "settings": type("Settings", (), settings)}
    bpy.ops.wm.open_mainfile(filepath=shot[0], load_ui=False)
    with tempfile.TemporaryDirectory() as tmp:    # node prints the authored JOB_TYPE
        code, job = compile_job(Path(tmp), **settings)
    assert code == 0
    evals = {s["key"]: s["eval"] for s in job["job_type"]["settings"] if "eval" in s}
    values = {key: eval(expr, dict(names)) for key, expr in evals.items()}
    scene = bpy.context.scene
    assert values["passes"] == scene.kaustika.passes == PASSES
    assert values["time_per_part"] == scene.kaustika.time_limit
    assert values["scene"] == scene.name
    assert values["frames"] == f"{scene.frame_start}-{scene.frame_end}"
    assert values["render_output_path"].endswith(os.path.join("job", "{timestamp}", "######"))


def test_job_runs_part_tasks_then_the_merge_and_equals_one_machine(shot, tmp_path):
    from kaustika.engine import batch
    blend, scene = shot
    code, job = compile_job(tmp_path, **job_settings(tmp_path, blend, scene))
    assert code == 0, job
    for task in in_dependency_order(job["tasks"]):
        for command in task["commands"]:
            proc = subprocess.run(command_line(command), capture_output=True, text=True, cwd=str(tmp_path))
            assert proc.returncode == 0, (task["name"], proc.stderr[-2000:])
    render_dir = os.path.dirname(job["settings"]["render_output_path"])
    merged = batch.read_image(os.path.join(render_dir, "000001.exr"))
    stats = json.loads(open(os.path.join(render_dir, "parts", "000001-merge.json")).read())
    assert stats["passes"] == PASSES and stats["parts"] == ["1/3", "2/3", "3/3"]
    # One machine, every pass, the same file.
    out = str(tmp_path / "one.exr")
    batch.render_file(blend, out, frame=1)
    one = batch.read_image(out)
    difference = float(np.max(np.abs(merged - one)))
    print(f"farm job (3 parts) vs one machine: max abs difference {difference:.3g}")
    assert difference <= 1e-6 * float(np.max(one))


def test_a_worker_without_the_addon_fails_the_task_with_a_clear_message(shot, tmp_path):
    """Blender renders an unregistered engine's scene with EEVEE, silently: the task's
    Python must fail it instead."""
    blend, scene = shot
    code, job = compile_job(tmp_path, **job_settings(tmp_path, blend, scene))
    task = job["tasks"][0]
    env = dict(os.environ, KAUSTIKA_LAUNCHER_ADDON="0")
    proc = subprocess.run(command_line(task["commands"][0]), capture_output=True, text=True, env=env)
    assert proc.returncode != 0
    assert "the KAUSTIKA render engine is not registered on this machine" in proc.stderr
    assert not os.path.exists(os.path.dirname(job["settings"]["render_output_path"])), "something was rendered"


def test_bad_arguments_after_the_dashes_fail_with_one_line(shot, tmp_path):
    blend, _ = shot
    argv = [sys.executable, LAUNCHER, "-b", blend, "-E", "KAUSTIKA", "--python-exit-code", "1",
            "--python-expr", farm.SETUP_EXPR, "-o", str(tmp_path / "x_####"), "-f", "1", "--", "--part", "4/3"]
    proc = subprocess.run(argv, capture_output=True, text=True)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines()[-1] == "kaustika: part '4/3': K must be 1..N"
    assert not list(tmp_path.iterdir())
