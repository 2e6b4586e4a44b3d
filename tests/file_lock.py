"""A lock between the test processes of one run (`make test` runs pytest-xdist workers) on
a file shared by all of them: a scene build or a Cycles reference that the first worker to
need it makes while the others wait, instead of two processes writing one file.

The operating system's advisory lock on an open file (fcntl.flock on POSIX, msvcrt.locking
on Windows) is released when its process ends, so a run that was killed leaves no stale lock.
"""
from __future__ import annotations

import contextlib
import os

try:
    import fcntl
except ImportError:       # Windows
    fcntl = None
    import msvcrt


@contextlib.contextmanager
def file_lock(path: str):
    """Hold the lock on ``path`` (created if missing) for the ``with`` block; blocks while
    another process holds it."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "a+b") as f:
        if fcntl is not None:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        else:
            f.seek(0)
            while True:
                try:
                    msvcrt.locking(f.fileno(), msvcrt.LK_LOCK, 1)
                    break
                except OSError:       # LK_LOCK gives up after 10 s: keep waiting
                    continue
        try:
            yield
        finally:
            if fcntl is not None:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)
            else:
                f.seek(0)
                msvcrt.locking(f.fileno(), msvcrt.LK_UNLCK, 1)
