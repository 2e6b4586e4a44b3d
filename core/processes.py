"""Passes rendered side by side in worker processes.

The passes of pt, pm and the bidirectional family (lt, bpt, bpm, vcm) are independent
estimates, each seeded by its pass index alone (core.sampling.rng_for), so several
processes can each render some of them and their films add up to the film one process
would have made (up to floating-point rounding: the sums are added in another order).
The progressive photon mappers refine one shared estimate pass after pass and stay in one
process.  Processes, not threads: the numpy work between Embree calls holds the GIL, and
two threads rendering camera chunks gained nothing (bench section 7).

The main process keeps its integrator and film and renders passes as before.  A worker is
a fresh Python (the interpreter running us: Blender's own, or the venv's) that imports
this package from the same directory under the same name, receives the core scene and the
settings once, builds its own RenderContext (its own Embree scene) and integrator, and
then renders the pass indices the main process hands it, sending back each pass's film
sums.  Indices are handed out one or two at a time, so a process that is slower (the main
one also serves Blender) simply renders fewer.  State one pass fixes for all (the merging
radius VCM probes in pass 0) travels with the job (Integrator.shared_state), so workers
reproduce the main process's passes exactly (pm's visibility cells too).

**Start method.**  A worker is started the way multiprocessing's ``spawn`` start method
(the only one on Windows, the default on macOS) starts a child, on every system: a new
interpreter that inherits nothing of this process but its environment, its arguments and
what is sent over the pipe; nothing is forked (a fork would copy Blender and its threads,
and does not exist on Windows).  So Linux runs the same start-up path as Windows and macOS
(tests/core/test_spawn.py).

This module imports only the standard library at its top: a worker imports it before it
knows the parent's sys.path (its first message), so what needs numpy or the add-on's
wheels (core.budget, the film, the integrators) is imported inside the functions that use
it, after that.

Messages are pickled tuples over the worker's stdin and a copy of its stdout (its own
prints and C libraries' output go to stderr):
    main -> worker:  ("path", sys.path), ("job", payload), then ("pass", index) ...,
                     ("stop",)
    worker -> main:  ("ready",), ("film", index, complete, arrays), ("done", counters that
                     add up over passes: rays, photons, ...),
                     ("error", text)
"""
from __future__ import annotations

import os
import pickle
import queue
import signal
import subprocess
import sys
import threading
import time
import traceback

# This package's import name and directory (the add-on root): a worker imports it from the
# same place under the same name, so the scene and settings unpickle into the same classes.
PACKAGE = __name__.rsplit(".", 2)[0]
PACKAGE_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A worker is started only when the render still has at least this long to run after the
# first pass: starting one costs about a second (interpreter, imports, Embree build).
MIN_REMAINING_SECONDS = 3.0
# Pass indices queued at a worker, so it never waits for the main process between passes.
QUEUED_PER_WORKER = 2
# How long the end of a render waits for a stopped worker's last (partial) pass.
STOP_TIMEOUT = 10.0

# Run by ``python -c``: recreate the package under its own name from its directory (its
# parents, e.g. Blender's ``bl_ext.user_default``, as empty namespaces), then serve.
BOOTSTRAP = r"""
import importlib, importlib.util, os, sys, types
package, root = sys.argv[1], sys.argv[2]
parts = package.split(".")
for i in range(1, len(parts)):
    name = ".".join(parts[:i])
    if name not in sys.modules:
        try:
            importlib.import_module(name)
        except ImportError:
            module = types.ModuleType(name)
            module.__path__ = []
            sys.modules[name] = module
if package not in sys.modules:
    spec = importlib.util.spec_from_file_location(package, os.path.join(root, "__init__.py"),
                                                  submodule_search_locations=[root])
    module = importlib.util.module_from_spec(spec)
    sys.modules[package] = module
    spec.loader.exec_module(module)
importlib.import_module(package + ".core.processes").serve()
"""


def cpu_count() -> int:
    """CPUs this process may run on (a container's or taskset's limit, not the machine's)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def process_count(requested: int) -> int:
    """The ``processes`` setting: 0 = one per CPU."""
    return cpu_count() if int(requested) <= 0 else int(requested)


def affordable_workers(wanted: int, pass_bytes: int, available: int | None = None,
                       process_bytes: int = 0) -> int:
    """How many of ``wanted`` workers fit in memory beside this process when a pass takes
    ``pass_bytes`` at its peak and a worker ``process_bytes`` more of its own (its scene,
    Embree scene and films: core.budget.worker_bytes), within core.budget's limit
    (MEMORY_FRACTION of what the system says is available), with one pass left for this
    process."""
    from .budget import MEMORY_FRACTION, available_memory
    per_worker = int(pass_bytes) + int(process_bytes)
    if per_worker <= 0:
        return wanted
    avail = available_memory() if available is None else available
    if avail is None:
        return wanted
    return max(0, min(wanted, int((MEMORY_FRACTION * avail - max(int(pass_bytes), 0)) // per_worker)))


def python_executable() -> str | None:
    """The interpreter a worker runs in, or None when there is none to run (an embedding
    program whose sys.executable is not a Python, e.g. an old Blender's own binary)."""
    exe = sys.executable
    if not exe or not os.path.isfile(exe) or not os.path.basename(exe).lower().startswith("python"):
        return None
    return exe


def _send(stream, message) -> None:
    pickle.dump(message, stream, protocol=pickle.HIGHEST_PROTOCOL)
    stream.flush()


def worker_payload(scene, settings, integrator, light_passes=()) -> dict:
    """The job of a worker: the scene, the settings with the algorithm resolved (``auto``
    was decided by this process's analysis, which travels along), the integrator's shared
    state and the lighting passes its films keep (core.light_passes)."""
    return {"scene": scene, "settings": settings.replace(algorithm=integrator.name, processes=1),
            "effects": integrator.scene_effects, "state": integrator.shared_state(),
            "light_passes": tuple(light_passes)}


class Worker:
    """One worker process, seen from the main process.  Messages to it go through a queue
    and a writer thread, so the main process never waits for a pipe (the job alone, with
    the scene, is written while the worker is still importing numpy)."""

    def __init__(self, exe: str, payload: dict, inbox: "queue.Queue", number: int):
        env = dict(os.environ)
        # One BLAS thread: the cores are the processes' (numpy's matmul would spin more).
        env.update(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        self.number = number
        self.queued: list[int] = []           # pass indices handed out, not yet returned
        self.alive = True
        self.ready = False                    # built its integrator, renders what it is given
        self.proc = subprocess.Popen([exe, "-c", BOOTSTRAP, PACKAGE, PACKAGE_DIR], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=None, env=env)
        self.outbox: queue.Queue = queue.Queue()
        # sys.path first, on its own: unpickling the job needs numpy, which an embedding
        # program (Blender) may have put where the bare interpreter does not look.
        self.outbox.put(("path", list(sys.path)))
        self.outbox.put(("job", payload))
        threading.Thread(target=self._write, daemon=True).start()
        threading.Thread(target=self._read, args=(inbox,), daemon=True).start()

    def _write(self) -> None:
        try:
            while True:
                message = self.outbox.get()
                if message is None:
                    break
                _send(self.proc.stdin, message)
        except (OSError, ValueError):
            pass          # the worker is gone: its reader reports it
        try:
            self.proc.stdin.close()
        except OSError:
            pass

    def _read(self, inbox) -> None:
        try:
            while True:
                message = pickle.load(self.proc.stdout)
                inbox.put((self, message))
                if message[0] in ("done", "error"):
                    break
        except (EOFError, OSError, pickle.UnpicklingError) as ex:
            inbox.put((self, ("eof", f"it exited ({type(ex).__name__})")))

    def give(self, pass_index: int) -> None:
        if self.alive:
            self.outbox.put(("pass", pass_index))
            self.queued.append(pass_index)

    def stop(self) -> None:
        self.outbox.put(("stop",))
        self.outbox.put(None)

    def kill(self) -> None:
        self.alive = False
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()


class PassWorkers:
    """The worker processes of one render (see the module docstring)."""

    def __init__(self, count: int, payload: dict):
        self.inbox: queue.Queue = queue.Queue()
        exe = python_executable()
        self.interpreter = exe
        self.failures: list[str] = []
        self.counters: dict = {}
        self.workers = []
        for number in range(1, count + 1 if exe else 1):
            try:
                self.workers.append(Worker(exe, payload, self.inbox, number))
            except OSError as ex:
                self.failures.append(f"render process {number} could not be started ({ex}): rendered without it")

    @property
    def outstanding(self) -> int:
        return sum(len(w.queued) for w in self.workers if w.alive)

    def wanting(self):
        """Workers with room in their queue of pass indices."""
        return [w for w in self.workers if w.alive and len(w.queued) < QUEUED_PER_WORKER]

    def collect(self, film, timeout: float = 0.0) -> list[tuple[int, bool]]:
        """Add the films that arrived to ``film`` (each as its pass, core.film.Film.add_sums);
        waits up to ``timeout`` s for the first.
        Returns (pass index, complete) per film added."""
        added = []
        while True:
            try:
                worker, message = self.inbox.get(timeout=timeout) if timeout > 0 else self.inbox.get_nowait()
            except queue.Empty:
                return added
            timeout = 0.0
            kind = message[0]
            if kind == "ready":
                worker.ready = True
            elif kind == "film":
                _, index, complete, arrays = message
                film.add_sums(arrays, pass_index=index)
                if index in worker.queued:
                    worker.queued.remove(index)
                added.append((index, bool(complete)))
            elif kind == "done":
                for name, value in message[1].items():
                    self.counters[name] = self.counters.get(name, 0) + value
                worker.alive = False
            elif kind in ("error", "eof") and worker.alive:
                self.failures.append(f"render process {worker.number} failed, the render went on without it: "
                                     f"{message[1].strip()}")
                worker.alive = False

    def lost_passes(self) -> list[int]:
        """Pass indices handed to workers that died before returning them."""
        lost = []
        for w in self.workers:
            if not w.alive and w.queued:
                lost.extend(w.queued)
                w.queued = []
        return lost

    def close(self, film, wait: bool = True, timeout: float = STOP_TIMEOUT) -> list[tuple[int, bool]]:
        """Stop the workers and end their processes.  With ``wait`` (the render ran to its
        end) their last passes, possibly partial, are added first; a worker still starting
        has none and is not waited for.  Without it (the user cancelled) they just end."""
        for w in self.workers:
            w.stop()
        added = self.collect(film)
        if wait:
            for w in self.workers:
                if not w.ready:
                    w.kill()
            deadline = time.perf_counter() + timeout
            while any(w.alive for w in self.workers) and time.perf_counter() < deadline:
                added += self.collect(film, timeout=0.05)
            added += self.collect(film)
            for w in self.workers:
                if w.alive:
                    self.failures.append(f"render process {w.number} did not stop within {timeout:.0f} s "
                                         "and was ended")
        for w in self.workers:
            w.kill()
        return added


# --------------------------------------------------------------------------- worker side

def serve() -> None:
    """A worker's life: the job, then one film per pass index until told to stop."""
    # Ctrl-C in a terminal reaches the whole process group: the main process decides.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)                   # C libraries' and our own prints go to stderr
    sys.stdout = sys.stderr
    inp = sys.stdin.buffer
    try:
        _, path = pickle.load(inp)
        sys.path[:] = path
        _, payload = pickle.load(inp)
    except Exception:
        _send(out, ("error", traceback.format_exc(limit=3)))
        return
    # Only now: these need numpy and the add-on's wheels (module docstring).
    from .film import Film
    from .integrators import make_integrator
    from .progress import Cancelled, RenderStats

    stop = threading.Event()
    passes: queue.Queue = queue.Queue()

    def read():
        try:
            while True:
                message = pickle.load(inp)
                if message[0] == "pass":
                    passes.put(message[1])
                elif message[0] == "stop":
                    break
        except (EOFError, OSError, pickle.UnpicklingError):
            pass
        stop.set()
        passes.put(None)

    try:
        scene, settings = payload["scene"], payload["settings"]
        stats = RenderStats()
        integrator = make_integrator(scene, settings, stats, stop.is_set, effects=payload["effects"])
        integrator.adopt_shared_state(payload["state"])
        integrator.ctx.accel.share_cores(payload.get("processes", 2))
        threading.Thread(target=read, daemon=True).start()
        _send(out, ("ready",))
        x0, y0, x1, y1 = scene.camera.render_region
        while not stop.is_set():
            index = passes.get()
            if index is None:
                break
            film = Film(x1 - x0, y1 - y0, payload.get("light_passes", ()))
            try:
                integrator.render_pass(index, film)
                complete = True
            except Cancelled:
                complete = False      # the chunks it finished are kept, as in the main process
            _send(out, ("film", index, complete, film.sums()))
        _send(out, ("done", {**stats.summed_counters(), "rays": int(integrator.ctx.accel.rays_traced)}))
    except Exception:
        _send(out, ("error", traceback.format_exc(limit=4)))
