"""The zip built by ``tools/package.py`` installs into a fresh Blender profile and renders.

The zip is rebuilt unless ``dist/`` holds one newer than every packaged source file (the
pinned wheels are downloaded once into ./wheels/).  Installation runs in a subprocess:
bpy initialises once per process, and ``BLENDER_USER_RESOURCES`` must point at the fresh
profile before it starts.
"""
from __future__ import annotations

import glob
import json
import os
import subprocess
import sys
import textwrap

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PACKAGED = ("__init__.py", "blender_manifest.toml", "core", "engine", "ui")

INSTALL_AND_RENDER = textwrap.dedent(r"""
    import json, os, sys
    import bpy, addon_utils
    zip_path, out = sys.argv[1], sys.argv[2]
    res = bpy.ops.extensions.package_install_files(
        filepath=zip_path, repo="user_default", enable_on_install=True)
    mod_name = "bl_ext.user_default.kaustika"
    if mod_name not in {m.__name__ for m in addon_utils.modules()} or \
            not addon_utils.check(mod_name)[1]:
        addon_utils.enable(mod_name, default_set=True)
    mod = sys.modules[mod_name]
    # In a real Blender the bundled wheels are the only copies; here the venv has them too,
    # so put the extension's site-packages first to exercise the bundled ones.
    local = [p for p in sys.path if p.startswith(os.environ["BLENDER_USER_RESOURCES"])]
    for p in local:
        sys.path.remove(p)
    sys.path[:0] = local
    preloaded = sorted(m for m in ("embreex", "scipy", "OpenImageIO") if m in sys.modules)
    engine = [c for c in bpy.types.RenderEngine.__subclasses__()
              if getattr(c, "bl_idname", None) == "KAUSTIKA"]
    scene = bpy.context.scene
    scene.render.engine = "KAUSTIKA"
    scene.render.resolution_x, scene.render.resolution_y = 24, 16
    scene.render.resolution_percentage = 100
    scene.kaustika.passes = 2
    scene.kaustika.algorithm = "pt"
    im = scene.render.image_settings
    if hasattr(im, "media_type"):
        im.media_type = "IMAGE"
    im.file_format, im.color_mode, im.color_depth = "OPEN_EXR", "RGBA", "32"
    scene.render.filepath = out
    bpy.ops.render.render(write_still=True)
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(out)
    pix = inp.read_image(format="float")
    inp.close()
    import numpy as np
    pix = np.asarray(pix)
    import embreex, scipy
    print("RESULT " + json.dumps({
        "operator": sorted(res),
        "module_file": mod.__file__,
        "engine_module": engine[0].__module__ if engine else None,
        "shape": list(pix.shape),
        "finite": bool(np.all(np.isfinite(pix))),
        "mean": float(pix[..., :3].mean()),
        "wheels": [embreex.__file__, scipy.__file__, oiio.__file__], "preloaded": preloaded,
        "error": getattr(sys.modules[engine[0].__module__], "last_stats", {}).get("error"),
    }))
""")


def _newest_source_mtime() -> float:
    newest = 0.0
    for name in PACKAGED:
        path = os.path.join(REPO, name)
        paths = [path] if os.path.isfile(path) else glob.glob(os.path.join(path, "**", "*.py"), recursive=True)
        for p in paths:
            newest = max(newest, os.path.getmtime(p))
    return newest


def _zip_path() -> str:
    import tomllib
    with open(os.path.join(REPO, "blender_manifest.toml"), "rb") as f:
        m = tomllib.load(f)
    return os.path.join(REPO, "dist", f"{m['id']}-{m['version']}.zip")


@pytest.fixture(scope="module")
def package_zip():
    path = _zip_path()
    if not os.path.exists(path) or os.path.getmtime(path) < _newest_source_mtime():
        proc = subprocess.run([sys.executable, os.path.join(REPO, "tools", "package.py")],
                              capture_output=True, text=True, cwd=REPO)
        if proc.returncode != 0:
            pytest.fail(f"tools/package.py failed: {proc.stderr.strip().splitlines()[-1:]}")
        path = proc.stdout.strip().splitlines()[-1]
    return path


def test_zip_excludes_development_files(package_zip):
    import zipfile
    names = zipfile.ZipFile(package_zip).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names
    assert "engine/render_engine.py" in names and "core/render.py" in names
    assert not [n for n in names if n.startswith(("tests/", "scenes/", "tools/", ".ci/", ".git/", "dist/"))]
    assert not [n for n in names if n.endswith((".blend", ".pyc"))]
    wheels = [n for n in names if n.startswith("wheels/")]
    assert any("cp311" in w for w in wheels) and any("cp313" in w for w in wheels)
    assert not [w for w in wheels if os.path.basename(w).lower().startswith("numpy")]


def test_zip_installs_into_fresh_profile_and_renders(package_zip, tmp_path):
    profile = tmp_path / "profile"
    profile.mkdir()
    out = str(tmp_path / "render.exr")
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(profile))
    # Run outside the repository so the symlinked development package cannot be picked up.
    proc = subprocess.run([sys.executable, "-c", INSTALL_AND_RENDER, package_zip, out],
                          capture_output=True, text=True, env=env, cwd=str(tmp_path), timeout=600)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, (proc.stdout[-2000:], proc.stderr[-2000:])
    r = json.loads(lines[-1][len("RESULT "):])
    assert r["operator"] == ["FINISHED"]
    assert r["module_file"].startswith(str(profile)), r["module_file"]
    assert r["engine_module"].startswith("bl_ext.user_default.kaustika")
    assert r["error"] is None
    assert r["preloaded"] == []
    assert all(w.startswith(str(profile)) for w in r["wheels"]), r["wheels"]   # bundled copies
    assert r["shape"] == [16, 24, 4] and r["finite"] and r["mean"] > 0
