"""Fixtures for tests against the real ``bpy`` module (one Blender per pytest process).

* ``bpy_session`` (session): ``import bpy`` with the Kaustika add-on registered, the engine
  through ``engine.batch`` and the UI beside it (before any .blend is opened: a file opened
  while the engine is missing loses its engine setting).
* ``scenes``: the directory of generated scenes (``scenes/build.py`` runs if they are
  missing; ``KAUSTIKA_SCENES_DIR`` overrides, e.g. for the compat runs).
* ``cycles_reference(scene, samples, seed=0)``: the cached Cycles reference (recipe in
  ``tests/references.py``).
* ``kaustika_render(scene, seed=0, passes=.., samples_per_pass=.., **settings)``: renders
  with Kaustika through Blender's own pipeline (``engine/batch.py``); returns
  ``(image, stats)``.
"""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

import references
from file_lock import file_lock

REPO = references.REPO


def _ensure_scenes(directory: str) -> None:
    stamp = os.path.join(directory, ".build-stamp")
    build = os.path.join(REPO, "scenes", "build.py")
    # build.py itself decides whether anything changed; it is cheap when up to date.
    with file_lock(os.path.join(directory, ".build-lock")):     # one test process builds
        if not os.path.exists(stamp) or os.path.getmtime(stamp) < max(
                os.path.getmtime(build), os.path.getmtime(os.path.join(REPO, "scenes", "params.py"))):
            subprocess.run([sys.executable, build, "--out", directory], check=True,
                           stdout=subprocess.DEVNULL)


@pytest.fixture(scope="session")
def bpy_session():
    import bpy
    from kaustika.engine import batch
    from kaustika.ui import panels
    batch.ensure_registered()     # the engine and its settings (what a headless render registers)
    panels.register()             # the add-on's UI too (panels, presets, operators), as Blender has it
    yield bpy
    # Before the interpreter exits: bpy 4.2 crashes at exit while a Python Panel is registered.
    panels.unregister()


@pytest.fixture(scope="session")
def scenes(bpy_session):
    directory = references.scenes_dir()
    _ensure_scenes(directory)
    return directory


@pytest.fixture(scope="session")
def conformance_scenes(scenes):
    """scenes/conformance/*.blend, built by scenes/conformance.py (which skips an
    up-to-date build): the conformance cases and the tests that render one of them."""
    out = os.path.join(references.scenes_dir(), "conformance")
    with file_lock(out + ".build-lock"):
        subprocess.run([sys.executable, os.path.join(REPO, "scenes", "conformance.py"), "--out", out],
                       check=True, stdout=subprocess.DEVNULL)
    return out


@pytest.fixture(scope="session")
def cycles_reference(scenes):
    def get(scene: str, samples: int, seed: int = 0, overrides: dict | None = None):
        return references.cycles_reference(scene, samples, seed, overrides)
    return get


@pytest.fixture(scope="session")
def kaustika_render(scenes, tmp_path_factory):
    from kaustika.engine import batch
    out_dir = tmp_path_factory.mktemp("kaustika")
    counter = [0]

    def render(scene: str, seed: int = 0, passes: int = 16, samples_per_pass: int = 1,
               resolution=None, algorithm: str = "pt", **settings):
        counter[0] += 1
        out = str(out_dir / f"{scene}-{seed}-{counter[0]}.exr")
        sets = list(dict(settings, samples_per_pass=samples_per_pass).items())
        stats = batch.render_file(os.path.join(scenes, f"{scene}.blend"), out, seed=seed,
                                  passes=passes, time_limit=0.0, algorithm=algorithm,
                                  sets=sets, resolution=resolution)
        return batch.read_image(out), stats
    return render
