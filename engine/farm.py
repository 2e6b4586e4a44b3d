"""The add-on's side of a render farm: Blender's own command line splitting one frame.

A part task (Flamenco's ``blender-render`` command, or any shell) runs

    blender -b FILE.blend -E KAUSTIKA --python-exit-code 1 --python-expr "CHECK; E.farm_setup()" \\
        -o OUT/######-part2of3 -f 1 -- --part 2/3 [--passes P] [--time S] [--set NAME=VALUE ...]

and the merge task, once every part is done,

    blender -b --python-exit-code 1 --python-expr "CHECK; E.farm_merge()" \\
        -- --merge OUT/000001.exr OUT/000001-part1of3.kpart.npz ... [--stats FILE.json]

CHECK finds the registered KAUSTIKA engine class E, or exits non-zero with a message: an
unregistered engine is not an error to Blender, which silently renders with EEVEE instead.
Everything else lives here, so the expression on the command line stays short
(:data:`PYTHON_EXPR_CHECK`; the Flamenco job type carries the same text).

``farm_setup`` reads the arguments after ``--`` into the scene's Kaustika settings (so a
part is an ordinary render with part_count / part_index set, and the engine writes its part
file next to the output image, core.parts.part_file_for).  Bad arguments end Blender with
one line ``kaustika: <reason>`` and exit status 1 (``SystemExit``).
"""
from __future__ import annotations

import argparse
import sys

from ..core.parts import PartError, PartSpec, merge_and_write
from ..core.settings import SettingsError

# The check every farm command line starts with (names kept short: it is a CLI argument).
PYTHON_EXPR_CHECK = (
    "import bpy,sys;E=[c for c in bpy.types.RenderEngine.__subclasses__() if getattr(c,'bl_idname',0)=='KAUSTIKA'];"
    "E or sys.exit('kaustika: the KAUSTIKA render engine is not registered on this machine: install and "
    "enable the Kaustika extension in this Blender (without it Blender would render with EEVEE)');E=E[0]")
SETUP_EXPR = PYTHON_EXPR_CHECK + ";E.farm_setup()"
MERGE_EXPR = PYTHON_EXPR_CHECK + ";E.farm_merge()"


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise SystemExit(f"kaustika: {message}")


def script_args(argv=None) -> list[str]:
    """The arguments after ``--`` (Blender ignores them)."""
    argv = list(sys.argv if argv is None else argv)
    return argv[argv.index("--") + 1:] if "--" in argv else []


def setup(scene=None, argv=None) -> None:
    """Apply ``--part K/N``, ``--passes``, ``--time`` and ``--set`` from after ``--`` to
    ``scene`` (default: the current one)."""
    import bpy
    from . import batch
    parser = _Parser(prog="kaustika (after --)", add_help=False)
    parser.add_argument("--part", metavar="K/N")
    parser.add_argument("--passes", type=int)
    parser.add_argument("--time", type=float)
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE")
    args = parser.parse_args(script_args(argv))
    scene = scene or bpy.context.scene
    # Flamenco's own job types set these (3.9 moved them there from its add-on): a task that
    # runs again skips the images already written.  Every part has its own file name, so
    # no part skips another's.
    scene.render.use_file_extension = True
    scene.render.use_overwrite = False
    scene.render.use_placeholder = False
    sets = list(args.sets)
    try:
        if args.part is not None:
            part = PartSpec.parse(args.part)
            sets += [("part_count", part.count), ("part_index", part.index)]
        batch.apply_overrides(scene, passes=args.passes, time_limit=args.time, sets=sets)
    except (PartError, SettingsError, batch.BatchError) as ex:
        raise SystemExit(f"kaustika: {ex}") from None
    k = scene.kaustika
    if k.part_count:
        share = PartSpec(k.part_index, k.part_count).share(k.passes)
        what = f"{share} of {k.passes} passes" if k.passes else f"passes for {k.time_limit:g} s"
        print(f"kaustika: part {k.part_index}/{k.part_count}: {what}", flush=True)


def merge(argv=None) -> None:
    """``--merge OUT.exr PART... [--stats FILE]`` from after ``--``: core.parts' merge."""
    parser = _Parser(prog="kaustika (after --)", add_help=False)
    parser.add_argument("--merge", nargs="+", required=True, metavar="OUT.exr PART")
    parser.add_argument("--stats", metavar="FILE.json")
    args = parser.parse_args(script_args(argv))
    output, paths = args.merge[0], args.merge[1:]
    try:
        if not paths:
            raise PartError("--merge OUT.exr PART...: no part files given")
        merged = merge_and_write(paths, output, args.stats)
    except (PartError, OSError) as ex:
        raise SystemExit(f"kaustika: {ex}") from None
    for line in merged.report():
        print(f"kaustika: {line}", flush=True)
    print(f"kaustika: wrote {output}", flush=True)
