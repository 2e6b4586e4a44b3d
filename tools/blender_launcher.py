"""``blender`` for a machine with the bpy module but no Blender executable (this one).

Runs the part of Blender's command line a farm uses, through bpy, left to right as Blender
does (creator_args.cc "Argument Order"), so the Flamenco job type's commands
(farm/flamenco/kaustika_progressive.js) can be executed here as a worker would:

    python tools/blender_launcher.py [-b] [-y] [FILE.blend] [-E ENGINE] [-t N]
        [--python-exit-code N] [--python-expr CODE] [-S SCENE] [-o PATH] [-F FORMAT]
        [-f FRAME[..FRAME][,...]] [-- ARGS FOR SCRIPTS]

``sys.argv`` is the whole command line, as in Blender, so a script reads what follows
``--``.  A frame renders as ``-f`` does (``render.render(animation=True)`` over that one
frame: the output path's ``#`` become the frame number, and an existing file is skipped
unless the scene overwrites).  The Kaustika add-on is registered before any file is opened,
as an enabled add-on is; ``KAUSTIKA_LAUNCHER_ADDON=0`` leaves it out (a worker without the
extension: ``-E KAUSTIKA`` then reports the engine missing and goes on, as Blender's own
command line does not stop there either).  On a real farm ``{blender}`` is Blender itself.
"""
from __future__ import annotations

import os
import sys
import traceback

FORMATS = {"EXR": "OPEN_EXR", "MULTILAYER": "OPEN_EXR_MULTILAYER", "PNG": "PNG", "JPEG": "JPEG",
           "OPEN_EXR": "OPEN_EXR", "OPEN_EXR_MULTILAYER": "OPEN_EXR_MULTILAYER"}
IGNORED_FLAGS = {"-b", "--background", "-y", "--enable-autoexec", "-Y", "--disable-autoexec", "--factory-startup"}


def frames_of(text: str) -> list[int]:
    """Blender's -f: 'N', 'A..B', or comma-separated lists of them."""
    frames = []
    for item in text.split(","):
        lo, _, hi = item.partition("..")
        frames.extend(range(int(lo), int(hi or lo) + 1))
    return frames


class Launcher:
    def __init__(self, argv: list[str]):
        self.argv = argv
        self.python_exit_code = 0
        self.threads = None
        self.scene_name = None

    def scene(self):
        import bpy
        return bpy.data.scenes[self.scene_name] if self.scene_name else bpy.context.scene

    def run_python(self, code: str) -> None:
        try:
            exec(compile(code, "<string>", "exec"), {"__name__": "__main__"})
        except SystemExit as ex:            # sys.exit in a script ends Blender
            if isinstance(ex.code, str):
                print(ex.code, file=sys.stderr, flush=True)
            raise SystemExit(ex.code if isinstance(ex.code, int) else 1)
        except Exception:
            traceback.print_exc()
            if self.python_exit_code:
                raise SystemExit(self.python_exit_code)

    def set_engine(self, name: str) -> None:
        import bpy
        known = {"BLENDER_EEVEE", "BLENDER_EEVEE_NEXT", "BLENDER_WORKBENCH", "CYCLES"} | {
            getattr(c, "bl_idname", "") for c in bpy.types.RenderEngine.__subclasses__()}
        if name not in known:
            print(f"\nError: engine not found '{name}'", file=sys.stderr, flush=True)
            return
        self.scene().render.engine = name

    def set_format(self, name: str) -> None:
        settings = self.scene().render.image_settings
        if hasattr(settings, "media_type"):
            settings.media_type = "IMAGE"
        settings.file_format = FORMATS.get(name.upper(), name.upper())

    def render_frames(self, text: str) -> None:
        import bpy
        scene = self.scene()
        if self.threads:
            scene.render.threads_mode = "FIXED"
            scene.render.threads = self.threads
        start, end = scene.frame_start, scene.frame_end
        try:
            for frame in frames_of(text):
                scene.frame_start = scene.frame_end = frame
                scene.frame_set(frame)
                try:
                    bpy.ops.render.render(animation=True, scene=scene.name)
                except RuntimeError as ex:
                    print(f"Error: {ex}", file=sys.stderr, flush=True)
        finally:
            scene.frame_start, scene.frame_end = start, end

    def run(self) -> int:
        import bpy
        if os.environ.get("KAUSTIKA_LAUNCHER_ADDON", "1") != "0":
            from kaustika.engine import batch
            batch.ensure_registered()
        args = self.argv[:self.argv.index("--")] if "--" in self.argv else list(self.argv)
        i = 0

        def value():
            nonlocal i
            i += 1
            if i >= len(args):
                raise SystemExit(f"blender_launcher: {args[i - 1]} needs a value")
            return args[i]

        while i < len(args):
            arg = args[i]
            if arg in IGNORED_FLAGS:
                pass
            elif arg in ("-t", "--threads"):
                self.threads = int(value())
            elif arg == "--python-exit-code":
                self.python_exit_code = int(value())
            elif arg == "--python-expr":
                self.run_python(value())
            elif arg in ("-E", "--engine"):
                self.set_engine(value())
            elif arg in ("-S", "--scene"):
                self.scene_name = value()
                if self.scene_name not in bpy.data.scenes:
                    raise SystemExit(f"Error: scene '{self.scene_name}' not found")
            elif arg in ("-o", "--render-output"):
                self.scene().render.filepath = value()
            elif arg in ("-F", "--render-format"):
                self.set_format(value())
            elif arg in ("-f", "--render-frame"):
                self.render_frames(value())
            elif not arg.startswith("-"):
                bpy.ops.wm.open_mainfile(filepath=os.path.abspath(arg), load_ui=False)
            else:
                raise SystemExit(f"blender_launcher: {arg} is not emulated")
            i += 1
        return 0


def main() -> int:
    argv = sys.argv[1:]
    sys.argv = [sys.argv[0], *argv]      # Blender's sys.argv: the whole command line
    return Launcher(argv).run()


if __name__ == "__main__":
    sys.exit(main())
