"""The code paths that differ by platform, exercised on Linux the way Windows and macOS run
them: processes started with multiprocessing's ``spawn`` method (a fresh interpreter that
inherits nothing but what it is sent; Windows has no fork, macOS defaults to spawn), the
render's own worker processes (core.processes starts them as spawn does, on every system),
and the kernels' disk cache falling back to the user's cache folder where the add-on's
folder cannot be written (core.jit, numba's locators)."""
from __future__ import annotations

import multiprocessing
import os
import re

import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SPAWN = multiprocessing.get_context("spawn")
TIMEOUT = 600


def _in_spawned_process(target, *args):
    """Run ``target(*args)`` in a process started by the spawn method; returns its result."""
    results = SPAWN.Queue()
    proc = SPAWN.Process(target=_run_and_report, args=(results, target, args))
    proc.start()
    try:
        ok, value = results.get(timeout=TIMEOUT)
    finally:
        proc.join(TIMEOUT)
    assert proc.exitcode == 0, proc.exitcode
    assert ok, value
    return value


def _run_and_report(results, target, args):
    import traceback
    try:
        results.put((True, target(*args)))
    except Exception:
        results.put((False, traceback.format_exc()))


# --------------------------------------------------------------------------- workers

def _render_cornell(processes: int):
    import kaustika.core.render as core_render
    from kaustika.core.render import render
    from kaustika.core.settings import RenderSettings
    from builders import cornell_scene
    core_render.MIN_REMAINING_SECONDS = 0.0      # workers start at once, as in test_processes
    image, stats = render(cornell_scene(size=12), RenderSettings.from_mapping(
        {"algorithm": "pt", "passes": 6, "seed": 4, "processes": processes}))
    return image, dict(stats.counters), list(stats.warnings), multiprocessing.get_start_method(allow_none=True)


def test_a_render_with_worker_processes_runs_inside_a_spawned_process():
    """The render's main process itself a spawned child (as a Windows or macOS host would
    start it) starts its worker, and their passes add up to the one-process image."""
    image, counters, warnings, method = _in_spawned_process(_render_cornell, 2)
    assert method == "spawn"
    assert counters.get("processes") == 2, (counters, warnings)
    assert not [w for w in warnings if "render process" in w], warnings
    single, counters_1, _, _ = _in_spawned_process(_render_cornell, 1)
    assert "processes" not in counters_1
    assert np.all(np.isfinite(image)) and image[..., :3].mean() > 0
    np.testing.assert_allclose(image, single, rtol=1e-5, atol=1e-6)


def test_worker_bootstrap_builds_paths_with_os_path():
    """The worker's bootstrap joins the add-on folder with os.path (a '/' literal would be
    a Linux habit in a path given to Windows)."""
    from kaustika.core import processes
    assert 'os.path.join(root, "__init__.py")' in processes.BOOTSTRAP
    assert not re.search(r"""\+\s*["']/""", processes.BOOTSTRAP)


def test_nothing_in_the_add_on_forks_or_reads_proc_unguarded():
    """No fork anywhere (Windows has none; forking Blender copies its threads); /proc only
    in core.budget's Linux branch, behind a check for Linux."""
    offenders = []
    for folder in ("core", "engine", "ui"):
        for root, _, files in os.walk(os.path.join(REPO, folder)):
            for name in files:
                if not name.endswith(".py"):
                    continue
                path = os.path.join(root, name)
                with open(path, encoding="utf-8") as f:
                    text = f.read()
                rel = os.path.relpath(path, REPO)
                if re.search(r"os\.fork\b|get_context\(\s*['\"]fork|set_start_method\(\s*['\"]fork|forkserver", text):
                    offenders.append(f"{rel}: fork")
                if "/proc/" in text and rel != os.path.join("core", "budget.py"):
                    offenders.append(f"{rel}: /proc")
    assert offenders == []
    from kaustika.core import budget
    import inspect
    assert 'sys.platform.startswith("linux")' in inspect.getsource(budget.available_memory)


# --------------------------------------------------------------------------- kernel cache

KERNEL_MODULE = '''
from kaustika.core.jit import kernel


@kernel
def add_one(x):
    for i in range(x.size):
        x[i] += 1.0
'''


def _compile_in(addon_dir: str):
    import sys
    import numpy as np
    from kaustika.core import jit
    sys.path.insert(0, addon_dir)
    import spawn_cache_probe
    x = np.zeros(3)
    spawn_cache_probe.add_one(x)
    probe = [k for k in jit._COMPILED if k.py_func.__module__ == "spawn_cache_probe"]
    hits = sum(sum(k.stats.cache_hits.values()) for k in probe)
    # Only the probe's kernel was made in this process, so the folders are its.
    return float(x.sum()), sorted(jit.cache_folders()), hits


@pytest.fixture
def probe_addon(tmp_path, monkeypatch):
    """A one-kernel module in its own folder, and a user cache folder of this test's."""
    addon = tmp_path / "addon"
    addon.mkdir()
    (addon / "spawn_cache_probe.py").write_text(KERNEL_MODULE)
    cache = tmp_path / "user-cache"
    monkeypatch.setenv("XDG_CACHE_HOME", str(cache))      # numba's user cache on Linux
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    return addon, cache


def _cached_files(folder) -> list[str]:
    return sorted(n for _, _, files in os.walk(folder) for n in files
                  if n.startswith("spawn_cache_probe.add_one") and n.endswith((".nbi", ".nbc")))


def test_kernels_cache_next_to_a_writable_add_on(probe_addon):
    addon, cache = probe_addon
    total, folders, hits = _in_spawned_process(_compile_in, str(addon))
    assert total == 3.0 and hits == 0
    assert folders == [str(addon / "__pycache__")]
    assert _cached_files(addon / "__pycache__") and not os.path.exists(cache)


def test_kernels_cache_in_the_user_folder_when_the_add_on_folder_is_not_writable(probe_addon):
    addon, cache = probe_addon
    # A file where the add-on's __pycache__ folder would go: numba cannot create or write
    # it, as with an add-on installed read-only (mode bits alone would not stop root, who
    # runs these tests here).
    (addon / "__pycache__").write_text("not a folder")
    total, folders, hits = _in_spawned_process(_compile_in, str(addon))
    assert total == 3.0 and hits == 0
    assert len(folders) == 1 and folders[0].startswith(str(cache / "numba")), folders
    assert _cached_files(folders[0])
    # A second spawned process loads it from there (no compile).
    total, again, hits = _in_spawned_process(_compile_in, str(addon))
    assert total == 3.0 and again == folders and hits == 1
