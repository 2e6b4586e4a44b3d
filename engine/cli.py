"""The ``kaustika`` command line.

    kaustika render SCENE.blend -o OUT.exr|OUT.png [--algorithm A] [--time SECONDS]
        [--passes N] [--noise-target RELMSE] [--resolution WxH] [--seed N] [--frame N] [--stats FILE.json]
        [--set NAME=VALUE ...] [--part K/N]
    kaustika merge PART.kpart.npz ... -o OUT.exr [--stats FILE.json]
    kaustika report SCENE.blend -o REPORT_DIR [--budgets 2,4,8,16,32] [--resolution WxH]
        [--algorithms pt,pm,cycles] [--reference REF.exr | --reference-algorithm A
        [--reference-time S]] [--seed N] [--set NAME=VALUE ...] [--crop X,Y,W,H]

``render --part K/N -o PART.kpart.npz`` renders the passes K-1, K-1+N, ... of the whole render
and writes the film's sums (core.parts); ``merge`` adds parts up into the image one machine
rendering every pass gives.  ``render`` renders through Blender's own pipeline (``bpy.ops.render.render``) in this process, like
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
    r.add_argument("--noise-target", type=float, metavar="RELMSE",
                   help="also stop once the image's estimated relMSE is at most this (0 = off; "
                        "from the 8th pass on; the estimate and the rule that stopped are in --stats)")
    r.add_argument("--resolution", metavar="WxH", help="override the resolution (percentage becomes 100)")
    r.add_argument("--seed", type=int, metavar="N")
    r.add_argument("--frame", type=int, metavar="N", help="frame to render (default: the file's current frame)")
    r.add_argument("--stats", metavar="FILE.json", help="write timings, passes, rays and warnings as JSON")
    r.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE",
                   help=f"any Kaustika setting ({', '.join(SETTINGS_BY_NAME)}); repeatable")
    r.add_argument("--part", metavar="K/N",
                   help="render part K of N (passes K-1, K-1+N, ... of --passes) and write the film's sums "
                        "to -o PART.kpart.npz for 'kaustika merge'")
    r.set_defaults(func=cmd_render)
    m = sub.add_parser("merge", help="merge part files into one image",
                       description="Add the film sums of parts rendered with 'render --part K/N' (on one "
                                   "machine or many) into the image one machine rendering every pass gives.")
    m.add_argument("parts", nargs="*", metavar="PART.kpart.npz")
    m.add_argument("-o", "--output", required=True, metavar="OUT.exr", help="linear float RGBA EXR")
    m.add_argument("--stats", metavar="FILE.json", help="passes merged, missing parts, the parts' counters summed")
    m.set_defaults(func=cmd_merge)
    _add_report_parser(sub)
    return parser


def cmd_merge(args) -> int:
    """Merge part files (no Blender needed); exit 2 with one line for parts that do not
    belong together."""
    from ..core.parts import PartError, merge_and_write
    try:
        if not args.parts:
            raise PartError("no PART files given (kaustika merge PART.kpart.npz ... -o OUT.exr)")
        merged = merge_and_write(args.parts, args.output, args.stats)
    except PartError as ex:
        _say(str(ex))
        return 2
    except OSError as ex:
        _say(f"cannot write: {ex.strerror or ex}")
        return 1
    for line in merged.report():
        _say(line)
    _say(f"wrote {os.path.abspath(args.output)}")
    return 0


def _add_report_parser(sub) -> None:
    from .report import DEFAULT_BUDGETS, REFERENCE_TIME_FACTOR, available_algorithms
    known = ", ".join(available_algorithms())
    p = sub.add_parser(
        "report", help="error vs. time of every algorithm and Cycles on one scene",
        description="Render SCENE.blend with every available algorithm and with Cycles at a "
                    "ladder of equal wall-clock budgets, measure each image against a reference "
                    "and write errors.csv, convergence.png, crop sheets and index.html into "
                    "REPORT_DIR.")
    p.add_argument("scene", metavar="SCENE.blend")
    p.add_argument("-o", "--output", required=True, metavar="REPORT_DIR")
    p.add_argument("--budgets", default=",".join(f"{b:g}" for b in DEFAULT_BUDGETS),
                   metavar="S1,S2,...", help="wall-clock budgets in seconds (default %(default)s)")
    p.add_argument("--resolution", metavar="WxH",
                   help="override the resolution (default: the file's, or the reference's)")
    p.add_argument("--algorithms", metavar="A,B,...", help=f"restrict to these (available: {known})")
    p.add_argument("--reference", metavar="REF.exr", help="compare against this linear EXR")
    p.add_argument("--reference-algorithm", default="cycles", metavar="A",
                   help=f"else render a reference first with this algorithm ({known}; default cycles)")
    p.add_argument("--reference-time", type=float, metavar="S",
                   help=f"seconds for that reference (default {REFERENCE_TIME_FACTOR:g} x the largest budget)")
    p.add_argument("--seed", type=int, default=0, metavar="N",
                   help="seed of the measured renders (the reference uses another)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE",
                   help="a Kaustika setting for every render (e.g. global_photons=20000); repeatable")
    p.add_argument("--crop", metavar="X,Y,W,H", help="crop of the sheets (default: the centre)")
    p.add_argument("--cycles-threads", type=int, metavar="N", help="Cycles threads (default: automatic)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=cmd_report)


def cmd_report(args) -> int:
    from .inputs import InputError, check_scene_path, parse_resolution, parse_set
    from . import report
    try:
        check_scene_path(args.scene)
        config = report.ReportConfig(
            scene=args.scene, out_dir=args.output, budgets=report.parse_budgets(args.budgets),
            algorithms=report.parse_algorithms(args.algorithms),
            resolution=parse_resolution(args.resolution) if args.resolution else None,
            reference=args.reference, reference_algorithm=(args.reference_algorithm or "").lower(),
            reference_time=args.reference_time, seed=args.seed,
            sets=[parse_set(s) for s in args.sets], crop=report.parse_crop(args.crop),
            threads=args.cycles_threads)
        if config.seed < 0:
            raise report.ReportError("--seed must be >= 0")
        if os.path.exists(args.output) and not os.path.isdir(args.output):
            raise report.ReportError(f"{os.path.abspath(args.output)}: exists and is not a directory")
        report._check_config(config)
    except (InputError, SettingsError, report.ReportError) as ex:
        _say(str(ex))
        return 2
    t0 = time.perf_counter()
    try:
        summary = report.run(config, progress=not args.no_progress)
    except SettingsError as ex:
        _say(str(ex))
        return 2
    except report.ReportError as ex:
        _say(str(ex))
        return ex.code
    except Exception as ex:  # batch.BatchError and anything unexpected
        _say(f"report failed: {ex}")
        return getattr(ex, "code", 1)
    failed = [m for m in summary["measurements"] if m.error]
    _say(f"wrote {summary['files']['html']} ({len(summary['measurements'])} renders, "
         f"{time.perf_counter() - t0:.1f} s)")
    for m in failed:
        _say(f"warning: {m.algorithm} @ {m.budget_seconds:g} s failed: {m.error}")
    return 0


def _precheck(args) -> None:
    """Everything that can be checked without loading Blender (fast, quiet failures)."""
    from .inputs import check_output, check_scene_path
    check_scene_path(args.scene)
    if args.part is None:
        check_output(args.output)
    for name, value in (("algorithm", args.algorithm), ("passes", args.passes),
                        ("time_limit", args.time), ("seed", args.seed), ("noise_target", args.noise_target)):
        if value is not None:
            SETTINGS_BY_NAME[name].check(value)
    from .inputs import parse_resolution, parse_set
    if args.resolution is not None:
        parse_resolution(args.resolution)
    for item in args.sets:
        parse_set(item)
    if args.part is not None:
        from ..core.parts import PART_SUFFIX, PartError, PartSpec
        try:
            PartSpec.parse(args.part)
        except PartError as ex:
            raise InputError(f"--part: {ex}") from None
        if not args.output.endswith(".npz"):
            raise InputError(f"{os.path.abspath(args.output)}: with --part the output is the part file "
                             f"for 'kaustika merge': end it in {PART_SUFFIX}")


def cmd_render(args) -> int:
    from .inputs import InputError
    try:
        _precheck(args)
    except (InputError, SettingsError) as ex:
        _say(str(ex))
        return 2
    t0 = time.perf_counter()
    from . import batch  # loads bpy
    import shutil
    import tempfile
    sets = list(args.sets)
    if args.noise_target is not None:
        sets.append(("noise_target", float(args.noise_target)))
    if args.part is not None:
        from ..core.parts import PartSpec
        part = PartSpec.parse(args.part)
        sets += [("part_count", part.count), ("part_index", part.index)]
    try:
        with tempfile.TemporaryDirectory(prefix="kaustika-part-") as preview_dir:
            batch.ensure_registered()
            scene = batch.open_blend(args.scene)
            batch.apply_overrides(scene, resolution=args.resolution, frame=args.frame, seed=args.seed,
                                  algorithm=args.algorithm, passes=args.passes,
                                  time_limit=args.time, sets=sets)
            if args.part is None:
                out = batch.set_output(scene, args.output)
                batch.render(scene)
            else:
                # Blender writes an image of every render: the part's own average goes to a
                # scratch file, and its part file (written beside it) is what we keep.
                batch.set_output(scene, os.path.join(preview_dir, "part.exr"))
                batch.render(scene)
                out = os.path.abspath(args.output)
                os.makedirs(os.path.dirname(out), exist_ok=True)
                shutil.move(batch.last_stats()["part_file"], out)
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
