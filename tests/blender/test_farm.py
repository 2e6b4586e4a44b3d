"""The Flamenco job type (farm/flamenco/kaustika_progressive.js), run as a Manager and its
Workers would: the script runs under node with Flamenco's job-authoring API
(flamenco_harness.js), the tasks and dependencies it creates are checked, then its commands
run as subprocesses in dependency order -- ``{blender}`` is tools/blender_launcher.py here
(Blender's command line through bpy), Blender itself on a farm -- and the merged frame is
compared with a one-machine render.  With FLAMENCO_MANAGER and FLAMENCO_WORKER naming
Flamenco's binaries (``make test-farm``), a real Manager and two Workers on loopback render
the job submitted through the Manager's REST API, and the frames are compared the same way."""
import json
import os
import shlex
import shutil
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from kaustika.engine import farm

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
JOB_TYPE = os.path.join(REPO, "farm", "flamenco", "kaustika_progressive.js")
HARNESS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "flamenco_harness.js")
LAUNCHER = os.path.join(REPO, "tools", "blender_launcher.py")
BLENDER_ARGS = "-b -y"          # Flamenco's default {blenderArgs}
PASSES, SEED = 6, 3

needs_node = pytest.mark.skipif(shutil.which("node") is None, reason="node is not installed")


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


def assert_merged_frame_equals_one_machine(blend, render_dir, frame, parts, tmp_path):
    """The job's merged frame against one machine rendering every pass of the same file."""
    from kaustika.engine import batch
    merged = batch.read_image(os.path.join(render_dir, f"{frame:06d}.exr"))
    stats = json.loads(open(os.path.join(render_dir, "parts", f"{frame:06d}-merge.json")).read())
    assert stats["passes"] == PASSES and stats["parts"] == [f"{k}/{parts}" for k in range(1, parts + 1)]
    out = str(tmp_path / f"one-{frame}.exr")
    batch.render_file(blend, out, frame=frame)
    one = batch.read_image(out)
    difference = float(np.max(np.abs(merged - one)))
    print(f"farm job frame {frame} ({parts} parts) vs one machine: max abs difference {difference:.3g}")
    assert difference <= 1e-6 * float(np.max(one))


@needs_node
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


@needs_node
@pytest.mark.parametrize("changes,reason", [
    ({"passes": 0, "time_per_part": 0.0}, "both 0"),
    ({"passes": 2, "parts": 3}, "would render no pass"),
    ({"parts": 0}, "parts must be an integer >= 1"),
    ({"frames": "x"}, "invalid range"),
])
def test_job_type_refuses_bad_settings(shot, tmp_path, changes, reason):
    code, job = compile_job(tmp_path, **job_settings(tmp_path, *shot, **changes))
    assert code == 1 and reason in job["error"], job


@needs_node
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


@needs_node
def test_job_runs_part_tasks_then_the_merge_and_equals_one_machine(shot, tmp_path):
    from kaustika.engine import batch
    blend, scene = shot
    code, job = compile_job(tmp_path, **job_settings(tmp_path, blend, scene))
    assert code == 0, job
    for task in in_dependency_order(job["tasks"]):
        for command in task["commands"]:
            proc = subprocess.run(command_line(command), capture_output=True, text=True, cwd=str(tmp_path))
            assert proc.returncode == 0, (task["name"], proc.stderr[-2000:])
    assert_merged_frame_equals_one_machine(blend, os.path.dirname(job["settings"]["render_output_path"]), 1, 3,
                                           tmp_path)


@needs_node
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


# -- A real Flamenco Manager and two Workers on loopback (make test-farm) -----------------

FLAMENCO_MANAGER = os.environ.get("FLAMENCO_MANAGER", "")
FLAMENCO_WORKER = os.environ.get("FLAMENCO_WORKER", "")
JOB_TIMEOUT = 900.0       # seconds; the job below took about 1 min on 2 busy cores


class LoopbackFarm:
    """A Flamenco Manager with the job type in its scripts/ folder (beside a copy of its
    executable: the Manager looks for scripts/ next to itself) and Workers, each in a folder
    of its own with its own FLAMENCO_HOME, all on 127.0.0.1; ``{blender}`` is this Python
    running tools/blender_launcher.py (``{blenderArgs}`` puts the launcher first)."""

    def __init__(self, root: Path, manager_exe: str, worker_exe: str, workers: int = 2):
        self.root, self.processes, self.logs = root, [], []
        with socket.socket() as probe:               # a free port (closed again for the Manager)
            probe.bind(("127.0.0.1", 0))
            self.port = probe.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.shared = root / "shared"
        self.shared.mkdir(parents=True)
        manager_dir = root / "manager"
        (manager_dir / "scripts").mkdir(parents=True)
        manager = manager_dir / Path(manager_exe).name
        shutil.copy2(manager_exe, manager)
        shutil.copy2(JOB_TYPE, manager_dir / "scripts")
        # Flamenco splits blenderArgs with shlex: single quotes keep the path whole, and
        # forward slashes are fine for Python on Windows too.
        (manager_dir / "flamenco-manager.yaml").write_text("\n".join([
            "_meta:", "  version: 3", "manager_name: Kaustika loopback test",
            "database: flamenco-manager.sqlite", f"listen: 127.0.0.1:{self.port}",
            "autodiscoverable: false", "local_manager_storage_path: ./flamenco-manager-storage",
            f"shared_storage_path: '{self.shared.as_posix()}'", "shaman:", "  enabled: false",
            "variables:",
            "  blender:", "    values:", "      - platform: all", f"        value: '{Path(sys.executable).as_posix()}'",
            "  blenderArgs:", "    values:", "      - platform: all",
            f"        value: \"'{Path(LAUNCHER).as_posix()}' {BLENDER_ARGS}\"", ""]))
        self._start([str(manager)], manager_dir, "manager", dict(os.environ))
        self._wait(lambda: self.api("GET", "/api/v3/version"), 60, "the Manager to answer")
        self.worker_names = [f"kaustika-test-{k}" for k in range(1, workers + 1)]
        for name in self.worker_names:
            folder = root / name
            folder.mkdir()
            (folder / "flamenco-worker.yaml").write_text(f"manager_url: {self.url}/\ntask_types: [blender, misc]\n")
            env = dict(os.environ, FLAMENCO_HOME=str(folder / "home"), FLAMENCO_WORKER_NAME=name)
            self._start([worker_exe], folder, name, env)
        self._wait(lambda: set(self.worker_names) <= {
            w["name"] for w in self.api("GET", "/api/v3/worker-mgt/workers")["workers"] if w["status"] == "awake"},
            60, "both Workers to sign on")

    def _start(self, argv, cwd, name, env):
        log = open(self.root / f"{name}.log", "wb")
        self.logs.append(log)
        self.processes.append((name, subprocess.Popen(argv, cwd=str(cwd), env=env, stdout=log,
                                                      stderr=subprocess.STDOUT)))

    def log_tail(self, name, chars=3000) -> str:
        return (self.root / f"{name}.log").read_text(errors="replace")[-chars:]

    def _wait(self, ready, seconds, what):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for name, proc in self.processes:
                assert proc.poll() is None, f"{name} exited ({proc.returncode}):\n{self.log_tail(name)}"
            try:
                if ready():
                    return
            except (OSError, urllib.error.URLError):
                pass
            time.sleep(0.5)
        raise AssertionError(f"timed out waiting for {what}:\n" + "\n".join(
            f"--- {name}\n{self.log_tail(name)}" for name, _ in self.processes))

    def api(self, method, path, body=None):
        data = None if body is None else json.dumps(body).encode()
        request = urllib.request.Request(self.url + path, data=data, method=method,
                                         headers={"Content-Type": "application/json", "Accept": "application/json"})
        with urllib.request.urlopen(request, timeout=10) as response:
            text = response.read().decode()
        return json.loads(text) if text else {}

    def close(self):
        for _, proc in reversed(self.processes):       # the Workers sign off first
            proc.terminate()
        for _, proc in reversed(self.processes):
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for log in self.logs:
            log.close()


@pytest.fixture
def loopback_farm(tmp_path):
    for name, exe in (("FLAMENCO_MANAGER", FLAMENCO_MANAGER), ("FLAMENCO_WORKER", FLAMENCO_WORKER)):
        assert os.path.isfile(exe), f"{name}={exe!r} is not a file"
    farm_ = LoopbackFarm(tmp_path / "farm", FLAMENCO_MANAGER, FLAMENCO_WORKER)
    try:
        yield farm_
    finally:
        farm_.close()


@pytest.mark.skipif(not (FLAMENCO_MANAGER and FLAMENCO_WORKER),
                    reason="set FLAMENCO_MANAGER and FLAMENCO_WORKER to Flamenco's binaries (make test-farm)")
def test_real_flamenco_manager_and_two_workers_render_the_job(shot, loopback_farm, tmp_path):
    farm_ = loopback_farm
    blend, scene = shot
    types = {t["name"]: t for t in farm_.api("GET", "/api/v3/jobs/types")["job_types"]}
    assert "kaustika-progressive" in types, sorted(types)
    assert types["kaustika-progressive"]["label"] == "Kaustika Progressive"
    out = farm_.shared / "out"
    settings = job_settings(tmp_path, blend, scene, frames="1-2", parts=3, render_output_root=str(out),
                            render_output_path=str(out / "job" / "{timestamp}" / "######"))
    job = farm_.api("POST", "/api/v3/jobs", {
        "name": "kaustika loopback test", "type": "kaustika-progressive",
        "type_etag": types["kaustika-progressive"]["etag"], "priority": 50, "submitter_platform": "manager",
        "settings": settings, "metadata": {}})
    end = time.monotonic() + JOB_TIMEOUT
    while True:
        job = farm_.api("GET", f"/api/v3/jobs/{job['id']}")
        if job["status"] in ("completed", "failed", "canceled") or time.monotonic() > end:
            break
        time.sleep(2)
    tasks = farm_.api("GET", f"/api/v3/jobs/{job['id']}/tasks")["tasks"]
    if job["status"] != "completed":
        logs = [f"--- {t['name']} ({t['status']})\n" + urllib.request.urlopen(
            f"{farm_.url}/api/v3/tasks/{t['id']}/logtail", timeout=10).read().decode(errors="replace")
            for t in tasks if t["status"] not in ("completed", "queued")]
        raise AssertionError(f"job {job['status']}: {job.get('activity')}\n" + "\n".join(logs)
                             + "\n" + "\n".join(f"--- {n}\n{farm_.log_tail(n)}" for n in farm_.worker_names))
    by_worker = {}
    for task in tasks:
        assert task["status"] == "completed", task
        by_worker.setdefault(task["worker"]["name"], []).append(task["name"])
    print("tasks per worker:", json.dumps(by_worker))
    assert sorted(t["name"] for t in tasks) == sorted(
        [f"render-{f}-part{k}of3" for f in (1, 2) for k in (1, 2, 3)] + ["merge-1", "merge-2"])
    # Eight tasks of several seconds each, and an idle Worker asks for work every 20 s.
    assert set(by_worker) == set(farm_.worker_names), by_worker
    render_dir = os.path.dirname(job["settings"]["render_output_path"])
    assert render_dir.startswith(str(out)) and "{timestamp}" not in render_dir
    for frame in (1, 2):
        assert_merged_frame_equals_one_machine(blend, render_dir, frame, 3, tmp_path)
