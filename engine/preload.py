"""The compiled kernels, loaded in the background when a file that renders with Kaustika
opens, so that its first F12 does not wait for them.

A render's first second goes to importing numba (with llvmlite and the BLAS bindings it
loads on first use) and to loading every kernel from the disk cache (core.render.
load_kernels); Cycles, whose kernels are part of Blender, has nothing of the kind.  When a
file is opened whose scenes render with Kaustika, one daemon thread does that work while the
user looks at the file.  A final render that starts before it is done waits only for the
group of kernels being loaded (core.render's lock) and loads those it calls itself (core.
render.load_kernels' every=False); the background load pauses until that render has
ended (and a second more, for a render that follows at once), so as not to share the GIL
with it.

Only a warm cache is loaded here: compiling (the first render after installing, minutes of
every core) is left to the first render, which says so in the status line.  The thread never
touches bpy (the handler reads the scenes on Blender's main thread) and is joined when the
add-on unregisters.
"""
from __future__ import annotations

import contextlib
import gc
import threading
import time

_thread: threading.Thread | None = None
_outcome: dict = {}
_rendering: list = []     # one entry per final render under way (engine.final_render)


def start() -> threading.Thread:
    """Start loading the kernels in the background, once per process; returns the thread."""
    global _thread
    if _thread is None:
        _thread = threading.Thread(target=_load, name="kaustika-kernels", daemon=True)
        _thread.start()
    return _thread


def _load() -> None:
    try:
        from ..core import render
        if not render.kernels_cached():
            _outcome["state"] = "skipped: the kernel cache is cold (the first render compiles them)"
            return
        # A render that begins meanwhile loads the kernels it calls itself: the load waits
        # for it to end (and RESUME_AFTER more) before its next group of kernels, rather
        # than share the GIL with it.
        seconds, compiled = render.load_kernels(between=_wait_for_quiet)
        _outcome.update(state="loaded", seconds=seconds, compiled=compiled)
        # Importing numba, scipy and the kernels leaves ~150k new objects in the garbage
        # collector's young generations; the full collection they lead to (~0.15 s here,
        # the whole heap traversed with the GIL held) otherwise falls into the first
        # render.  Collected here, while the user looks at the file, out of any render's way.
        _wait_for_quiet()
        t0 = time.perf_counter()
        gc.collect()
        _outcome["gc_seconds"] = time.perf_counter() - t0
    except Exception as ex:       # the render reports it again, on the main thread
        _outcome["state"] = f"failed: {type(ex).__name__}: {ex}"


# Seconds after a final render ends before the background load goes on: the next render
# often follows at once (an animation's frames, F12 again), and would share the GIL with it.
RESUME_AFTER = 1.0
_last_render_end = [float("-inf")]


def _wait_for_quiet() -> None:
    while _rendering or time.monotonic() - _last_render_end[0] < RESUME_AFTER:
        time.sleep(0.05)


@contextlib.contextmanager
def render_running():
    """Marks a final render under way, for the background load to stay out of its way."""
    _rendering.append(None)
    try:
        yield
    finally:
        _rendering.pop()
        _last_render_end[0] = time.monotonic()


def started() -> bool:
    """Whether this process has started the background load."""
    return _thread is not None


def outcome() -> dict:
    """What the background load did: ``state`` (absent while it runs or before it starts)
    and, once loaded, its ``seconds``."""
    return dict(_outcome)


def wait(timeout: float | None = None) -> bool:
    """Wait for a background load under way; whether none is running any more."""
    if _thread is not None:
        _thread.join(timeout)
        return not _thread.is_alive()
    return True
