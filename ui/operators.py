""""Measure accuracy vs. time": ``kaustika report`` on the current scene, in the background.

The operator saves a copy of the current .blend into a report directory and starts the
report in another process (:func:`launch_report`), so the UI never blocks:

* in a real Blender (``bpy.app.binary_path`` set): ``blender --background --python-expr``
  running this add-on's command line (``engine/cli.py``);
* in the bpy module (``binary_path`` is empty): the same bootstrap through
  ``sys.executable``, a Python that has bpy.

A modal timer polls the process (:class:`ReportJob`, which reads the report's
``progress.json``) and shows the progress in the status bar; Esc or the Cancel button
kills the process.  At the end ``convergence.png`` is loaded into ``bpy.data.images`` and
shown in an Image Editor (when there is a window; in background mode it is only loaded,
and the operator waits for the report instead of running modally).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time

import bpy

ADDON_PACKAGE = __package__.rpartition(".")[0]          # "kaustika" or "bl_ext.<repo>.kaustika"
ADDON_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
IMAGE_NAME = "Kaustika convergence"
DEFAULT_BUDGETS = "2,4,8,16,32"

# Imports this add-on's engine/cli.py in the child (by package name if the add-on is
# loaded there, e.g. an enabled extension; else from its directory) and runs it with the
# arguments after "--".
_BOOTSTRAP = """
import importlib, importlib.util, os, sys
pkg, root = {pkg!r}, {root!r}
try:
    cli = importlib.import_module(pkg + '.engine.cli')
except ImportError:
    spec = importlib.util.spec_from_file_location(
        pkg, os.path.join(root, '__init__.py'), submodule_search_locations=[root])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[pkg] = mod
    spec.loader.exec_module(mod)
    cli = importlib.import_module(pkg + '.engine.cli')
sys.exit(cli.main(sys.argv[sys.argv.index('--') + 1:]))
"""


def bootstrap_code() -> str:
    return _BOOTSTRAP.format(pkg=ADDON_PACKAGE, root=ADDON_ROOT)


def report_arguments(blend: str, out_dir: str, budgets: str = DEFAULT_BUDGETS,
                     resolution: str = "", algorithms: str = "", reference_time: float = 0.0,
                     reference_algorithm: str = "", sets=()) -> list[str]:
    """The ``kaustika report`` arguments (what follows the program name)."""
    args = ["report", blend, "-o", out_dir, "--budgets", budgets]
    if resolution:
        args += ["--resolution", resolution]
    if algorithms:
        args += ["--algorithms", algorithms]
    if reference_algorithm:
        args += ["--reference-algorithm", reference_algorithm]
    if reference_time and reference_time > 0:
        args += ["--reference-time", f"{reference_time:g}"]
    for name, value in sets:
        args += ["--set", f"{name}={value}"]
    return args


def report_command(cli_args: list[str], binary_path: str | None = None,
                   python: str | None = None) -> list[str]:
    """The child's command line: Blender in background mode when ``binary_path`` (default
    ``bpy.app.binary_path``) is set, else ``python`` (default ``sys.executable``)."""
    binary = bpy.app.binary_path if binary_path is None else binary_path
    code = bootstrap_code()
    if binary:
        return [binary, "--background", "--python-exit-code", "1",
                "--python-expr", code, "--", *cli_args]
    return [python or sys.executable, "-c", code, "--", *cli_args]


class ReportJob:
    """A running ``kaustika report`` child process and where it writes."""

    def __init__(self, process: subprocess.Popen, out_dir: str, log_path: str, command: list):
        self.process = process
        self.out_dir = out_dir
        self.log_path = log_path
        self.command = command
        self.cancelled = False
        self.started = time.monotonic()

    @property
    def convergence_png(self) -> str:
        return os.path.join(self.out_dir, "convergence.png")

    @property
    def index_html(self) -> str:
        return os.path.join(self.out_dir, "index.html")

    def progress(self) -> dict:
        try:
            with open(os.path.join(self.out_dir, "progress.json"), encoding="utf-8") as f:
                return json.load(f)
        except (OSError, ValueError):
            return {}

    def poll(self) -> dict:
        """{"state": running|done|failed|cancelled, "fraction": 0..1, "message": str}."""
        code = self.process.poll()
        p = self.progress()
        if code is None:
            return {"state": "running", "fraction": float(p.get("fraction", 0.0)),
                    "message": str(p.get("message", "starting"))}
        if self.cancelled:
            return {"state": "cancelled", "fraction": float(p.get("fraction", 0.0)),
                    "message": "cancelled"}
        if code == 0 and os.path.exists(self.convergence_png):
            return {"state": "done", "fraction": 1.0, "message": f"wrote {self.index_html}"}
        return {"state": "failed", "fraction": float(p.get("fraction", 0.0)),
                "message": self.failure_reason(code)}

    def failure_reason(self, code=None) -> str:
        """The child's last ``kaustika: ...`` line (its one-line reason), else its exit code."""
        try:
            with open(self.log_path, encoding="utf-8", errors="replace") as f:
                lines = [l.strip() for l in f if l.strip()]
        except OSError:
            lines = []
        for line in reversed(lines):
            if line.startswith("kaustika:"):
                return line.removeprefix("kaustika:").strip()
        return f"the report process exited with status {code}" + (f": {lines[-1]}" if lines else "")

    def running(self) -> bool:
        return self.process.poll() is None

    def cancel(self, grace: float = 3.0) -> None:
        """Stop the child (and anything it started): SIGTERM, then SIGKILL after ``grace``."""
        if self.process.poll() is not None:
            return
        self.cancelled = True
        try:
            os.killpg(self.process.pid, signal.SIGTERM)
        except (ProcessLookupError, PermissionError, AttributeError):
            self.process.terminate()
        try:
            self.process.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(self.process.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError, AttributeError):
                self.process.kill()
            self.process.wait()

    def wait(self, timeout: float | None = None, interval: float = 0.25, on_poll=None) -> dict:
        """Poll until the child ends (or ``timeout``: then cancel it); the final poll()."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            state = self.poll()
            if on_poll is not None:
                on_poll(state)
            if state["state"] != "running":
                return state
            if deadline is not None and time.monotonic() > deadline:
                self.cancel()
                return self.poll()
            time.sleep(interval)


def save_copy(out_dir: str) -> str:
    """Save the current .blend as a copy in ``out_dir`` (the session keeps its own file)."""
    name = bpy.path.basename(bpy.data.filepath) or "untitled.blend"
    path = os.path.join(out_dir, "scene-" + name)
    bpy.ops.wm.save_as_mainfile(filepath=path, copy=True, check_existing=False)
    if not os.path.exists(path):
        raise RuntimeError(f"could not save a copy of the scene to {path}")
    return path


def launch_report(blend: str, out_dir: str, cli_args: list | None = None, **options) -> ReportJob:
    """Start ``kaustika report`` on ``blend`` in a child process writing ``out_dir``;
    never waits.  ``options`` go to :func:`report_arguments`."""
    os.makedirs(out_dir, exist_ok=True)
    if cli_args is None:
        cli_args = report_arguments(blend, out_dir, **options)
    command = report_command(cli_args)
    log_path = os.path.join(out_dir, "report.log")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(log_path, "wb") as log:
        process = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=log,
                                   stderr=subprocess.STDOUT, env=env, cwd=out_dir,
                                   start_new_session=True)
    return ReportJob(process, out_dir, log_path, command)


def start_for_current_file(out_dir: str | None = None, **options) -> ReportJob:
    """Save a copy of the open .blend into a (new temporary) report directory and launch."""
    if not out_dir:
        out_dir = tempfile.mkdtemp(prefix="kaustika-report-")
    os.makedirs(out_dir, exist_ok=True)
    blend = save_copy(out_dir)
    return launch_report(blend, out_dir, **options)


def load_result(path: str):
    """convergence.png as the image IMAGE_NAME in bpy.data.images (reloaded if it exists)."""
    image = bpy.data.images.get(IMAGE_NAME)
    if image is not None and bpy.path.abspath(image.filepath) != path:
        bpy.data.images.remove(image)
        image = None
    if image is None:
        image = bpy.data.images.load(path, check_existing=False)
        image.name = IMAGE_NAME
    else:
        image.reload()
    return image


def show_image(context, image) -> bool:
    """Show ``image`` in an Image Editor: an open one, else the render view, else a new
    window.  False without a window (background mode)."""
    wm = context.window_manager
    if bpy.app.background or not wm.windows:
        return False

    def find():
        for win in wm.windows:
            for area in win.screen.areas:
                if area.type == "IMAGE_EDITOR":
                    return area
        return None

    area = find()
    if area is None:
        try:
            bpy.ops.render.view_show("INVOKE_DEFAULT")   # opens as the user's render display
        except RuntimeError:
            pass
        area = find()
    if area is None:
        try:
            bpy.ops.wm.window_new()
            area = wm.windows[-1].screen.areas[0]
            area.type = "IMAGE_EDITOR"
        except (RuntimeError, IndexError):
            return False
    area.spaces.active.image = image
    area.tag_redraw()
    return True


# --------------------------------------------------------------------------- state for the panel

_job: ReportJob | None = None
_status: dict = {}          # last poll of the current / last job
last_report_dir: str = ""


def active_job() -> ReportJob | None:
    return _job if _job is not None and _job.running() else None


def _status_text(state: dict) -> str:
    return (f"Kaustika report: {100 * state.get('fraction', 0):.0f}% | {state.get('message', '')}"
            " | Esc to cancel")


def _redraw_properties(context) -> None:
    for win in context.window_manager.windows:
        for area in win.screen.areas:
            if area.type in ("PROPERTIES", "STATUSBAR"):
                area.tag_redraw()


class KAUSTIKA_OT_measure_accuracy(bpy.types.Operator):
    """Render the current scene with every Kaustika algorithm and Cycles at equal time
    budgets in a background process, and plot the error against time"""
    bl_idname = "kaustika.measure_accuracy"
    bl_label = "Measure accuracy vs. time"
    bl_options = {"REGISTER"}

    budgets: bpy.props.StringProperty(
        name="Budgets (s)", default=DEFAULT_BUDGETS,
        description="Wall-clock budgets in seconds, separated by commas")
    resolution: bpy.props.StringProperty(
        name="Resolution", default="",
        description="WIDTHxHEIGHT of the measured renders (empty: the scene's)")
    algorithms: bpy.props.StringProperty(
        name="Algorithms", default="",
        description="Algorithms to measure, separated by commas (empty: all, and Cycles)")
    reference_time: bpy.props.FloatProperty(
        name="Reference Time (s)", default=0.0, min=0.0,
        description="Seconds of the Cycles reference render (0: 8 x the largest budget)")
    directory: bpy.props.StringProperty(
        name="Report Directory", default="", subtype="DIR_PATH",
        description="Where to write the report (empty: a new temporary directory)")
    settings: bpy.props.StringProperty(
        name="Settings", default="",
        description="Kaustika settings for every render, NAME=VALUE separated by spaces")

    _timer = None

    @classmethod
    def poll(cls, context):
        return active_job() is None

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self)

    def _options(self) -> dict:
        from ..engine.inputs import parse_set
        sets = [parse_set(s) for s in self.settings.split()]
        return {"budgets": self.budgets.replace(" ", ""), "resolution": self.resolution.strip(),
                "algorithms": self.algorithms.replace(" ", ""),
                "reference_time": float(self.reference_time), "sets": sets}

    def execute(self, context):
        global _job, _status, last_report_dir
        if active_job() is not None:
            self.report({"WARNING"}, "a report is already running")
            return {"CANCELLED"}
        try:
            from ..engine.report import parse_budgets
            parse_budgets(self.budgets)
            options = self._options()
            out_dir = bpy.path.abspath(self.directory) if self.directory else None
            _job = start_for_current_file(out_dir, **options)
        except Exception as ex:
            self.report({"ERROR"}, f"Kaustika report: {ex}")
            return {"CANCELLED"}
        last_report_dir = _job.out_dir
        _status = {"state": "running", "fraction": 0.0, "message": "starting"}
        if bpy.app.background or context.window is None:
            # No event loop: wait here (nothing to block) and just load the plot.
            final = _job.wait(on_poll=lambda s: _status.update(s))
            return self._finish(context, final)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.5, window=context.window)
        wm.modal_handler_add(self)
        context.workspace.status_text_set(_status_text(_status))
        self.report({"INFO"}, f"Kaustika report started in {_job.out_dir}")
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        global _status
        if _job is None:
            return self._finish(context, {"state": "cancelled", "message": "cancelled"})
        if event.type == "ESC" and event.value == "PRESS":
            _job.cancel(grace=1.0)
        if event.type in ("TIMER", "ESC") or not _job.running():
            state = _job.poll()
            _status = state
            if state["state"] != "running":
                return self._finish(context, state)
            context.workspace.status_text_set(_status_text(state))
            _redraw_properties(context)
        return {"PASS_THROUGH"}

    def cancel(self, context):   # Blender cancels the operator (e.g. the window closes)
        if _job is not None:
            _job.cancel()
        self._cleanup(context)

    def _cleanup(self, context):
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        if context.workspace is not None and not bpy.app.background:
            context.workspace.status_text_set(None)

    def _finish(self, context, state):
        global _status
        _status = dict(state)
        self._cleanup(context)
        if not bpy.app.background:
            _redraw_properties(context)
        if state["state"] == "done":
            image = load_result(_job.convergence_png)
            shown = show_image(context, image)
            where = "" if shown else f" (image '{image.name}')"
            self.report({"INFO"}, f"Kaustika report: {_job.index_html}{where}")
            return {"FINISHED"}
        if state["state"] == "cancelled":
            self.report({"WARNING"}, "Kaustika report cancelled")
        else:
            self.report({"ERROR"}, f"Kaustika report failed: {state.get('message', '')}")
        return {"CANCELLED"}


class KAUSTIKA_OT_measure_accuracy_cancel(bpy.types.Operator):
    """Stop the running accuracy measurement"""
    bl_idname = "kaustika.measure_accuracy_cancel"
    bl_label = "Cancel Measurement"

    @classmethod
    def poll(cls, context):
        return active_job() is not None

    def execute(self, context):
        if _job is not None:
            _job.cancel(grace=1.0)   # the modal operator sees it at its next timer tick
        return {"FINISHED"}


def draw_report_controls(layout) -> None:
    """The panel's part: the button, or the progress and a cancel button while running."""
    box = layout.column(align=True)
    if active_job() is not None:
        row = box.row(align=True)
        row.label(text=f"{100 * _status.get('fraction', 0):.0f}% {_status.get('message', '')}",
                  icon="TIME")
        row.operator(KAUSTIKA_OT_measure_accuracy_cancel.bl_idname, text="", icon="CANCEL")
    else:
        box.operator(KAUSTIKA_OT_measure_accuracy.bl_idname, icon="GRAPH")
        if last_report_dir:
            state = _status.get("state", "")
            box.label(text=f"Last report ({state}): {last_report_dir}", icon="FILE_FOLDER")


CLASSES = (KAUSTIKA_OT_measure_accuracy, KAUSTIKA_OT_measure_accuracy_cancel)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)


def unregister():
    global _job
    if _job is not None and _job.running():
        _job.cancel()
    _job = None
    for cls in reversed(CLASSES):
        try:
            bpy.utils.unregister_class(cls)
        except RuntimeError:
            pass
