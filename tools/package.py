#!/usr/bin/env python3
"""Build the installable Kaustika extension zip.

    python tools/package.py [--output-dir dist] [--offline] [--skip-validate]

1. Downloads the pinned wheels of tools/wheels.txt (for every Python version and every
   platform named there) into ./wheels/ with ``pip download`` (files already present are
   reused; ./wheels/ is gitignored and never committed).
2. Checks that the downloaded files are exactly the ``wheels = [...]`` of
   blender_manifest.toml, and its ``platforms`` those of tools/wheels.txt.
3. Builds one zip per platform, ``dist/kaustika-<version>-<platform>.zip`` (e.g.
   ``linux_x64``), with Blender's own extension tool (``bl_pkg/cli/blender_ext.py``,
   shipped inside the ``bpy`` module; ``build --split-platforms`` puts into each zip only
   the wheels of its platform and writes the platform into its manifest), and validates
   every zip with the same tool.

Prints the path of each zip, one a line, on stdout; exits nonzero with a one-line reason
on failure.
"""
from __future__ import annotations

import argparse
import glob
import importlib.util
import os
import subprocess
import sys

try:
    import tomllib
except ImportError:  # Python < 3.11
    tomllib = None

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WHEELS_TXT = os.path.join(ROOT, "tools", "wheels.txt")
MANIFEST = os.path.join(ROOT, "blender_manifest.toml")


class PackageError(RuntimeError):
    pass


def log(msg: str) -> None:
    print(f"package: {msg}", file=sys.stderr, flush=True)


def read_pins(path: str = WHEELS_TXT) -> tuple[list[str], list[str], list[tuple[str, str]]]:
    """(requirements, python versions, [(Blender platform, pip platform tag), ...]) from
    tools/wheels.txt."""
    reqs, pythons, platforms = [], [], []
    with open(path, encoding="utf-8") as f:
        for raw in f:
            line = raw.strip()
            if line.startswith("#"):
                body = line.lstrip("#").strip()
                if body.startswith("python:"):
                    pythons = body.split(":", 1)[1].split()
                elif body.startswith("platform:"):
                    fields = body.split(":", 1)[1].split()
                    if len(fields) != 2:
                        raise PackageError(f"{path}: '{line}' is not '# platform: <Blender platform> <pip tag>'")
                    platforms.append((fields[0], fields[1]))
                continue
            if line:
                if "==" not in line:
                    raise PackageError(f"{path}: '{line}' is not pinned with ==")
                reqs.append(line)
    if not pythons:
        raise PackageError(f"{path}: no '# python: ...' line")
    if not platforms:
        raise PackageError(f"{path}: no '# platform: ...' line")
    return reqs, pythons, platforms


def manifest() -> dict:
    if tomllib is None:
        raise PackageError("Python 3.11+ is needed (tomllib)")
    with open(MANIFEST, "rb") as f:
        return tomllib.load(f)


def manifest_wheels() -> list[str]:
    return [os.path.basename(w) for w in manifest().get("wheels", [])]


def zip_name(platform: str) -> str:
    """File name Blender's ``build --split-platforms`` gives the zip of ``platform``."""
    m = manifest()
    return f"{m['id']}-{m['version']}-{platform.replace('-', '_')}.zip"


def check_platforms() -> list[str]:
    """The Blender platforms of tools/wheels.txt, which the manifest must declare too."""
    pinned = [p for p, _ in read_pins()[2]]
    declared = list(manifest().get("platforms", []))
    if sorted(pinned) != sorted(declared):
        raise PackageError(f"blender_manifest.toml platforms {declared} differ from tools/wheels.txt's {pinned}")
    return pinned


def fetch_wheels(wheels_dir: str, offline: bool = False) -> list[str]:
    reqs, pythons, platforms = read_pins()
    want = manifest_wheels()
    os.makedirs(wheels_dir, exist_ok=True)
    missing = [w for w in want if not os.path.exists(os.path.join(wheels_dir, w))]
    if missing and offline:
        raise PackageError(f"--offline and missing wheels in {wheels_dir}: {', '.join(missing)}")
    if missing:
        for _, platform in platforms:
            for py in pythons:
                log(f"pip download {' '.join(reqs)} for CPython {py} / {platform}")
                cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
                       "--python-version", py, "--platform", platform, "-d", wheels_dir,
                       "--disable-pip-version-check", "--quiet", *reqs]
                proc = subprocess.run(cmd, capture_output=True, text=True)
                if proc.returncode != 0:
                    tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["(no output)"]
                    raise PackageError(f"pip download failed for CPython {py} / {platform}: {tail[0]}")
    # Blender's build zips every file under ./wheels/, so stale downloads (an older pin)
    # would ship too: remove what the manifest does not list.
    for path in glob.glob(os.path.join(wheels_dir, "*")):
        if os.path.basename(path) not in want and os.path.isfile(path):
            log(f"removing {os.path.basename(path)} (not in blender_manifest.toml)")
            os.remove(path)
    still = [w for w in want if not os.path.exists(os.path.join(wheels_dir, w))]
    if still:
        have = sorted(os.path.basename(p) for p in glob.glob(os.path.join(wheels_dir, "*.whl")))
        raise PackageError("blender_manifest.toml lists wheels that tools/wheels.txt did not produce: "
                           f"{', '.join(still)} (downloaded: {', '.join(have)})")
    return [os.path.join(wheels_dir, w) for w in want]


def blender_ext_tool() -> str:
    """Path of Blender's extension CLI inside the installed bpy module (no bpy import)."""
    spec = importlib.util.find_spec("bpy")
    if spec is None:
        raise PackageError(f"the bpy module is not installed for {sys.executable}")
    roots = list(spec.submodule_search_locations or []) or [os.path.dirname(spec.origin)]
    for root in roots:
        hits = sorted(glob.glob(os.path.join(root, "*", "scripts", "addons_core", "bl_pkg", "cli",
                                             "blender_ext.py")))
        if hits:
            return hits[-1]
    raise PackageError(f"blender_ext.py not found inside the bpy module at {roots}")


def run_tool(tool: str, *args: str) -> str:
    cmd = [sys.executable, tool, *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    out = (proc.stdout + proc.stderr).strip()
    if proc.returncode != 0 or "FATAL_ERROR" in out or "Error" in out.split("\n")[-1]:
        last = [ln for ln in out.splitlines() if ln.strip()][-1:] or ["(no output)"]
        raise PackageError(f"blender_ext {args[0]} failed: {last[0]}")
    return out


def build(output_dir: str, offline: bool = False, validate: bool = True) -> list[str]:
    """Build (and validate) one zip per platform; returns their paths."""
    platforms = check_platforms()
    fetch_wheels(os.path.join(ROOT, "wheels"), offline=offline)
    tool = blender_ext_tool()
    m = manifest()
    output_dir = os.path.abspath(output_dir)
    os.makedirs(output_dir, exist_ok=True)
    zips = [os.path.join(output_dir, zip_name(p)) for p in platforms]
    if validate:
        log("validating the source tree")
        run_tool(tool, "validate", ROOT, "--valid-tags=")
    for path in zips:
        if os.path.exists(path):
            os.remove(path)
    log(f"building {', '.join(os.path.basename(z) for z in zips)} in {output_dir}")
    # --output-filepath names the zips: Blender inserts "-<platform>" before ".zip".
    run_tool(tool, "build", "--source-dir", ROOT, "--split-platforms", "--valid-tags=",
             "--output-filepath", os.path.join(output_dir, f"{m['id']}-{m['version']}.zip"))
    for path in zips:
        if not os.path.exists(path):
            raise PackageError(f"blender_ext build did not write {path}")
        if validate:
            log(f"validating {os.path.basename(path)}")
            run_tool(tool, "validate", path, "--valid-tags=")
        log(f"{os.path.basename(path)}: {os.path.getsize(path) / 2**20:.1f} MiB")
    return zips


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--output-dir", default=os.path.join(ROOT, "dist"))
    ap.add_argument("--offline", action="store_true", help="do not download; use ./wheels/ as is")
    ap.add_argument("--skip-validate", action="store_true")
    args = ap.parse_args(argv)
    try:
        paths = build(args.output_dir, offline=args.offline, validate=not args.skip_validate)
    except PackageError as ex:
        print(f"package: error: {ex}", file=sys.stderr)
        return 1
    print("\n".join(paths))
    return 0


if __name__ == "__main__":
    sys.exit(main())
