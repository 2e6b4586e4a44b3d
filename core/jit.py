"""Compiled kernels: how the core compiles its per-element work (numba).

Every kernel is compiled once per machine and cached on disk (numba's ``cache=True``):
next to its source file where the add-on's folder is writable, otherwise in the user's
cache folder (numba's user-wide cache locator, e.g. ~/.cache/numba, %LOCALAPPDATA%\\numba,
~/Library/Caches/numba).  Kernels release the GIL (``nogil``), so threads of one process
can run them side by side, and use numpy's error model: a division by zero gives inf or
NaN as numpy does, which the kernels guard against as the numpy code did, instead of
raising.
"""
from __future__ import annotations

import hashlib
import os
import platform
import time

import numpy as np
import numba
from numba.core import cgutils, types
from numba.extending import intrinsic

_COMPILED = []      # every kernel made here, for warm_up


def kernel(fn):
    """A compiled, cached, GIL-free kernel: a loop over the elements of a batch."""
    compiled = numba.njit(cache=True, nogil=True, error_model="numpy")(fn)
    _COMPILED.append(compiled)
    return compiled


def device(fn):
    """A function of one element, called from kernels and inlined into them: a call
    between compiled functions that passes arrays costs reference counting (measured
    ~65 ns a call, more than the work of most of them)."""
    return numba.njit(inline="always", nogil=True, error_model="numpy")(fn)


def called(fn):
    """A large function of one element that several kernels call: compiled once and called,
    not inlined (an inlined copy is typed and compiled again in every kernel that calls it:
    core.bsdf_kernels' eval_row took ~20 s a copy on a cold cache).  Numba compiles it again
    for every signature, a literal argument's too: pass constants through :func:`plain`.
    Pass it borrowed arrays (:func:`borrowed`; the call's reference counting of others
    costs as :func:`device` says)."""
    return numba.njit(nogil=True, error_model="numpy")(fn)


@intrinsic
def plain(typingctx, value):
    """``value`` typed as its plain type: a literal (the constant False, 0) as bool, int64."""
    plain_type = types.unliteral(value)

    def codegen(context, builder, signature, args):
        return context.cast(builder, args[0], value, plain_type)
    return plain_type(value), codegen


def _borrowed_array(context, builder, array_type, value):
    src = context.make_array(array_type)(context, builder, value=value)
    out = context.make_array(array_type)(context, builder)
    for field in ("parent", "nitems", "itemsize", "data", "shape", "strides"):
        setattr(out, field, getattr(src, field))
    out.meminfo = cgutils.get_null_value(out.meminfo.type)
    return out._getvalue()


@intrinsic
def borrowed(typingctx, value):
    """The array (or tuple of arrays) itself without its reference count, for a kernel's
    array arguments (the caller holds them for the whole call).  Numba counts references to
    an array passed on into inlined functions, and where such a function reads it only on
    some branch the counting stays in the loop as two atomic operations per element, which
    LLVM's reference-count pruning does not remove (measured: a BSDF evaluation of a diffuse
    row 90 ns instead of ~10).  A borrowed array (and every view of it) has no meminfo, so
    there is nothing to count.  Only for arrays that outlive the kernel: never for one the
    kernel allocates."""
    if isinstance(value, types.Array):
        def codegen(context, builder, signature, args):
            return _borrowed_array(context, builder, value, args[0])
        return value(value), codegen
    if isinstance(value, types.BaseTuple) and all(isinstance(t, types.Array) for t in value.types):
        def codegen(context, builder, signature, args):
            out = args[0]
            for i, t in enumerate(value.types):
                item = builder.extract_value(args[0], i)
                out = builder.insert_value(out, _borrowed_array(context, builder, t, item), i)
            return out
        return value(value), codegen
    return None


def row_layout(names) -> tuple[dict, int]:
    """Column offsets of a parameter row that kernels read: [(name, width), ...] ->
    ({name: (first column, width)}, row width)."""
    columns, at = {}, 0
    for name, width in names:
        columns[name] = (at, width)
        at += width
    return columns, at


def compile_state() -> dict:
    """Cache hits and misses of the kernels compiled so far (numba's dispatcher stats)."""
    hits = misses = 0
    for k in _COMPILED:
        s = k.stats
        hits += sum(s.cache_hits.values())
        misses += sum(s.cache_misses.values())
    return {"cache_hits": hits, "cache_misses": misses}


def cache_folders() -> set[str]:
    """Folders the kernels made so far are cached in (numba's cache locator chose them):
    the add-on's own ``__pycache__`` folders where it can write there, otherwise numba's
    user-wide cache folder (appdirs' user cache: ~/.cache/numba, %LOCALAPPDATA%\\numba\\Cache,
    ~/Library/Caches/numba).  Empty when numba's layout is not as expected."""
    try:
        return {str(k._cache._cache_path) for k in _COMPILED}
    except AttributeError:     # numba's cache layout is not public API
        return set()


def cache_is_warm(skip_modules=()) -> bool:
    """Whether every kernel made so far (but those of ``skip_modules``, module names) has
    compiled code in the disk cache for its current source (numba's cache index, read
    without loading the code); False when unsure."""
    try:
        return all(bool(k._cache._cache_file._load_index()) for k in _COMPILED
                   if k.py_func.__module__ not in skip_modules)
    except Exception:     # numba's cache layout is not public API
        return False


def cached_array(kernel, name: str, sources, compute) -> np.ndarray:
    """``compute()`` (an array that ``kernel`` computes, the same in every process: a
    table of fixed seed), kept in ``kernel``'s disk-cache folder next to its compiled code,
    under a key of the ``sources`` (paths of the files whose code decides the result) and
    the numpy / numba versions and machine.  Read back only while ``kernel`` itself is in
    the disk cache, so that a cold cache still compiles it (the status line's "Compiling
    kernels" goes by every kernel's cache index); computed without keeping it when the
    cache's layout is not as expected or its folder cannot be written."""
    try:
        folder = str(kernel._cache._cache_path)
        warm = bool(kernel._cache._cache_file._load_index())
    except Exception:        # numba's cache layout is not public API
        return compute()
    digest = hashlib.sha256(f"{name} {np.__version__} {numba.__version__} {platform.machine()}".encode())
    for source in sources:
        with open(source, "rb") as f:
            digest.update(f.read())
    path = os.path.join(folder, f"{name}-{digest.hexdigest()[:20]}.npy")
    if warm:
        try:
            return np.load(path, allow_pickle=False)
        except (OSError, ValueError):
            pass
    table = compute()
    try:
        os.makedirs(folder, exist_ok=True)
        partial = f"{path}.{os.getpid()}.tmp"
        with open(partial, "wb") as f:
            np.save(f, table, allow_pickle=False)
        os.replace(partial, path)     # whole or not at all, whoever writes it at the same time
    except OSError:
        pass
    return table


def timed_warm_up(warm) -> tuple[float, bool]:
    """Run ``warm`` (a call that uses every kernel once on tiny inputs); returns its
    seconds and whether anything had to be compiled (not found in the disk cache)."""
    before = compile_state()["cache_misses"]
    t0 = time.perf_counter()
    warm()
    return time.perf_counter() - t0, compile_state()["cache_misses"] > before
