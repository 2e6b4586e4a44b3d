"""The zips built by ``tools/package.py``: one per platform, each holding exactly its
platform's wheels for both Pythons; the Linux one installs into a fresh Blender profile and
renders.

The zips are rebuilt unless ``dist/`` holds them newer than every packaged source file
(the pinned wheels are downloaded once into ./wheels/).  Installation runs in a
subprocess: bpy initialises once per process, and ``BLENDER_USER_RESOURCES`` must point at
the fresh profile before it starts.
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
PACKAGED = ("__init__.py", "blender_manifest.toml", "core", "engine", "ui",
            os.path.join("tools", "package.py"), os.path.join("tools", "wheels.txt"))
PYTHONS = ("cp311", "cp313")          # Blender 4.2 - 5.0 and 5.1+
BUNDLED = ("embreex", "scipy", "openimageio", "numba", "llvmlite")
sys.path.insert(0, os.path.join(REPO, "tools"))
import package as packaging           # noqa: E402  (tools/package.py)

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


def wheel_fits(platform: str, wheel: str) -> bool:
    """Whether the platform tag of a wheel's file name (PEP 427: the last field) runs on a
    Blender platform; written from the tags' meaning, not from Blender's tool."""
    tags = os.path.basename(wheel)[:-len(".whl")].split("-")[-1].split(".")
    system, machine = platform.split("-")
    for tag in tags:
        if system == "linux" and tag.startswith("manylinux") and tag.endswith("_x86_64") and machine == "x64":
            return True
        if system == "windows" and tag == {"x64": "win_amd64", "arm64": "win_arm64"}[machine]:
            return True
        if system == "macos" and tag.startswith("macosx_") and (
                tag.endswith({"x64": "_x86_64", "arm64": "_arm64"}[machine]) or tag.endswith("_universal2")):
            return True
    return False


def _manifest_of(zip_path: str) -> dict:
    import tomllib
    import zipfile
    return tomllib.loads(zipfile.ZipFile(zip_path).read("blender_manifest.toml").decode("utf-8"))


@pytest.fixture(scope="module")
def package_zips() -> dict:
    """{Blender platform: zip path} for every platform of blender_manifest.toml."""
    zips = {p: os.path.join(REPO, "dist", packaging.zip_name(p)) for p in packaging.manifest()["platforms"]}
    newest = _newest_source_mtime()
    if any(not os.path.exists(z) or os.path.getmtime(z) < newest for z in zips.values()):
        proc = subprocess.run([sys.executable, os.path.join(REPO, "tools", "package.py")],
                              capture_output=True, text=True, cwd=REPO)
        if proc.returncode != 0:
            pytest.fail(f"tools/package.py failed: {proc.stderr.strip().splitlines()[-1:]}")
        assert sorted(proc.stdout.split()) == sorted(zips.values())
    return zips


@pytest.fixture(scope="module")
def package_zip(package_zips):
    """The zip of this machine's platform (Linux x64 here)."""
    return package_zips["linux-x64"]


def test_every_platform_has_a_zip_and_macos_x64_is_left_out_for_want_of_wheels(package_zips):
    assert sorted(package_zips) == ["linux-x64", "macos-arm64", "windows-x64"]
    assert sorted(p for p, _ in packaging.read_pins()[2]) == sorted(package_zips)
    # The reason macos-x64 is absent: numba / llvmlite publish no x86_64 macOS wheel, so no
    # downloaded wheel of theirs fits it.
    wheels = packaging.manifest_wheels()
    for name in ("numba", "llvmlite"):
        assert not [w for w in wheels if w.startswith(name + "-") and wheel_fits("macos-x64", w)]


@pytest.mark.parametrize("platform", ["linux-x64", "windows-x64", "macos-arm64"])
def test_zip_holds_exactly_its_platforms_wheels_for_both_pythons(package_zips, platform):
    import zipfile
    path = package_zips[platform]
    names = zipfile.ZipFile(path).namelist()
    wheels = sorted(os.path.basename(n) for n in names if n.startswith("wheels/"))
    assert all(w.endswith(".whl") for w in wheels), wheels
    assert wheels and all(wheel_fits(platform, w) for w in wheels), wheels
    assert wheels == sorted(w for w in packaging.manifest_wheels() if wheel_fits(platform, w))
    # One wheel per bundled package and Python, nothing else (numpy comes with Blender).
    found = sorted((w.split("-")[0].lower(), w.split("-")[2]) for w in wheels)
    assert found == sorted((p, py) for p in BUNDLED for py in PYTHONS), found
    # The manifest inside says which platform the zip is for and lists its wheels.
    generated = _manifest_of(path)["build"]["generated"]
    assert generated["platforms"] == [platform]
    assert sorted(os.path.basename(w) for w in generated["wheels"]) == wheels
    # Same add-on in every zip: only the wheels differ.
    linux = zipfile.ZipFile(package_zips["linux-x64"]).namelist()
    assert sorted(n for n in names if not n.startswith("wheels/")) == \
        sorted(n for n in linux if not n.startswith("wheels/"))
    assert os.path.getsize(path) < 260 * 2**20        # README gives each zip's size


@pytest.mark.parametrize("platform", ["linux-x64", "windows-x64", "macos-arm64"])
def test_blenders_validator_accepts_each_zip(package_zips, platform):
    try:
        tool = packaging.blender_ext_tool()
    except packaging.PackageError as ex:
        pytest.skip(str(ex))
    proc = subprocess.run([sys.executable, tool, "validate", package_zips[platform], "--valid-tags="],
                          capture_output=True, text=True)
    assert proc.returncode == 0 and "FATAL_ERROR" not in proc.stdout + proc.stderr, proc.stdout + proc.stderr


def _oldest_system(wheel: str) -> tuple[int, int]:
    """(major, minor) of the newest system version a wheel's platform tags require at least:
    manylinux_2_28 -> glibc (2, 28), macosx_13_0 -> macOS (13, 0); win: (0, 0)."""
    oldest = None
    for tag in os.path.basename(wheel)[:-len(".whl")].split("-")[-1].split("."):
        parts = tag.split("_")
        if parts[0] in ("manylinux", "macosx") and parts[1].isdigit() and parts[2].isdigit():
            version = (int(parts[1]), int(parts[2]))
            oldest = version if oldest is None else min(oldest, version)
    return oldest or (0, 0)


def test_wheels_run_on_the_oldest_system_the_pins_promise(package_zips):
    """tools/wheels.txt's pip tag per platform (manylinux_2_28, macosx_13_0) is the oldest
    system its zip runs on (README says macOS 13): no bundled wheel needs a newer one."""
    import zipfile
    for platform, pip_tag in packaging.read_pins()[2]:
        promised = _oldest_system("x-1-cp311-cp311-" + pip_tag + ".whl")
        names = zipfile.ZipFile(package_zips[platform]).namelist()
        wheels = [n for n in names if n.startswith("wheels/")]
        assert wheels and all(_oldest_system(w) <= promised for w in wheels), (platform, wheels)
    assert _oldest_system("scipy-1.17.1-cp311-cp311-macosx_14_0_arm64.whl") > (13, 0)   # would be caught


REFUSE_FOREIGN = textwrap.dedent(r"""
    import os, sys
    import bpy
    for zip_path in sys.argv[1:]:
        bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    root = os.path.join(os.environ["BLENDER_USER_RESOURCES"], "extensions", "user_default")
    print("INSTALLED", sorted(n for n in os.listdir(root) if not n.startswith(".")) if os.path.isdir(root) else [])
""")


def test_blender_refuses_the_zips_of_other_platforms(package_zips, tmp_path):
    """The platform written into each zip's manifest is the one Blender checks: on this
    Linux machine the Windows and macOS zips do not install."""
    profile = tmp_path / "profile"
    profile.mkdir()
    foreign = [package_zips["windows-x64"], package_zips["macos-arm64"]]
    proc = subprocess.run([sys.executable, "-c", REFUSE_FOREIGN, *foreign], capture_output=True, text=True,
                          env=dict(os.environ, BLENDER_USER_RESOURCES=str(profile)), cwd=str(tmp_path), timeout=600)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-2000:]
    assert "INSTALLED []" in out, out[-2000:]
    assert "isn't one of (windows-x64)" in out and "isn't one of (macos-arm64)" in out, out[-2000:]


def test_wheel_fits_reads_platform_tags():
    """The checker above must be able to fail: foreign tags are refused."""
    linux = "scipy-1.17.1-cp311-cp311-manylinux_2_27_x86_64.manylinux_2_28_x86_64.whl"
    assert wheel_fits("linux-x64", linux) and not wheel_fits("windows-x64", linux)
    assert not wheel_fits("macos-arm64", "numba-0.68.1-cp311-cp311-win_amd64.whl")
    assert wheel_fits("macos-arm64", "x-1-cp311-cp311-macosx_10_9_universal2.whl")
    assert not wheel_fits("macos-x64", "llvmlite-0.50.0-cp311-cp311-macosx_12_0_arm64.whl")
    assert not wheel_fits("linux-x64", "x-1-cp311-cp311-manylinux_2_28_aarch64.whl")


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
