"""The ``kaustika`` command line.

    kaustika render SCENE.blend -o OUT.exr|OUT.png [--algorithm A] [--time SECONDS]
        [--passes N] [--resolution WxH] [--seed N] [--frame N] [--stats FILE.json]
        [--set NAME=VALUE ...]

Renders through Blender's own pipeline (``bpy.ops.render.render``) in this process, like
``blender -b SCENE.blend -E KAUSTIKA -o OUT -f N``.  Exit status: 0 done, 1 the render
failed, 2 bad input (usage, missing or corrupt file, no camera, unknown setting, invalid
value) -- always with ONE line ``kaustika: <reason>`` on stderr.  Entry point: :func:`main`.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

from ..core.settings import SETTINGS_BY_NAME, SettingsError

PROG = "kaustika"


class UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line instead of usage + message
        raise UsageError(message)


def _say(message: str) -> None:
    print(f"{PROG}: {message}", file=sys.stderr, flush=True)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Kaustika: render Blender scenes headlessly.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    r = sub.add_parser("render", help="render one frame of a .blend with Kaustika",
                       description="Render one frame of SCENE.blend with the Kaustika engine "
                                   "through Blender's render pipeline.")
    r.add_argument("scene", metavar="SCENE.blend")
    r.add_argument("-o", "--output", required=True, metavar="OUT.exr|OUT.png",
                   help=".exr: linear float RGBA of the Combined pass; .png: 8-bit RGBA (view transform applied)")
    algos = ", ".join(i[0] for i in SETTINGS_BY_NAME["algorithm"].items)
    r.add_argument("--algorithm", help=f"one of: {algos}")
    r.add_argument("--time", type=float, metavar="SECONDS", help="wall-clock budget (0 = none)")
    r.add_argument("--passes", type=int, metavar="N", help="number of passes (0 = until --time)")
    r.add_argument("--resolution", metavar="WxH", help="override the resolution (percentage becomes 100)")
    r.add_argument("--seed", type=int, metavar="N")
    r.add_argument("--frame", type=int, metavar="N", help="frame to render (default: the file's current frame)")
    r.add_argument("--stats", metavar="FILE.json", help="write timings, passes, rays and warnings as JSON")
    r.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE",
                   help=f"any Kaustika setting ({', '.join(SETTINGS_BY_NAME)}); repeatable")
    r.set_defaults(func=cmd_render)
    return parser


def _precheck(args) -> None:
    """Everything that can be checked without loading Blender (fast, quiet failures)."""
    from .inputs import check_output, check_scene_path
    check_scene_path(args.scene)
    check_output(args.output)
    for name, value in (("algorithm", args.algorithm), ("passes", args.passes),
                        ("time_limit", args.time), ("seed", args.seed)):
        if value is not None:
            SETTINGS_BY_NAME[name].check(value)
    from .inputs import parse_resolution, parse_set
    if args.resolution is not None:
        parse_resolution(args.resolution)
    for item in args.sets:
        parse_set(item)


def cmd_render(args) -> int:
    from .inputs import InputError
    try:
        _precheck(args)
    except (InputError, SettingsError) as ex:
        _say(str(ex))
        return 2
    t0 = time.perf_counter()
    from . import batch  # loads bpy
    try:
        batch.ensure_registered()
        scene = batch.open_blend(args.scene)
        batch.apply_overrides(scene, resolution=args.resolution, frame=args.frame, seed=args.seed,
                              algorithm=args.algorithm, passes=args.passes,
                              time_limit=args.time, sets=args.sets)
        out = batch.set_output(scene, args.output)
        batch.render(scene)
    except SettingsError as ex:
        _say(str(ex))
        return 2
    except batch.BatchError as ex:
        _say(str(ex))
        _write_stats(args, batch.last_stats(), time.perf_counter() - t0, error=str(ex))
        return ex.code
    wall = time.perf_counter() - t0
    stats = batch.last_stats() or {}
    if args.stats:
        try:
            _write_stats(args, stats, wall)
        except OSError as ex:
            _say(f"{args.stats}: cannot write stats: {ex.strerror or ex}")
            return 1
    passes = stats.get("passes", "?")
    _say(f"wrote {out} ({stats.get('width', '?')}x{stats.get('height', '?')}, {passes} passes, "
         f"{stats.get('algorithm', '?')}, {wall:.2f} s)")
    for w in stats.get("warnings", []):
        _say(f"warning: {w}")
    return 0


def _write_stats(args, stats, wall: float, error: str | None = None) -> None:
    if not args.stats:
        return
    data = {"scene": os.path.abspath(args.scene), "output": os.path.abspath(args.output),
            "wall_seconds": round(wall, 6)}
    data.update(stats or {})
    if error is not None:
        data["error"] = error
    path = os.path.abspath(args.stats)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2, sort_keys=True, default=_json_default)
        f.write("\n")


def _json_default(obj):
    try:
        import numpy as np
        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
    except ImportError:
        pass
    return str(obj)


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as ex:
        _say(str(ex))
        return 2
    except SystemExit as ex:  # --help
        return int(ex.code or 0)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
