"""pytest plugin for `make test-compat` (loaded by tools/compat.sh with ``-p compat_pytest``).

bpy 4.2 (measured on 4.2.23) crashes with SIGSEGV while the interpreter exits if any
Python-defined ``bpy.types.Panel`` is still registered -- a bare one-panel script does it,
Kaustika is not needed.  Blender itself unregisters add-ons before quitting, so the plugin
does the same at the end of the session; the exit status is then pytest's own.
"""
from __future__ import annotations

import sys


def unregister_addon_classes() -> list[str]:
    """Unregister Kaustika (in-tree package and any installed extension copy)."""
    done = []
    if "bpy" not in sys.modules:
        return done
    for name in ("kaustika",) + tuple(m for m in list(sys.modules) if m.startswith("bl_ext.")
                                      and m.count(".") == 2):
        mod = sys.modules.get(name)
        if mod is None or not hasattr(mod, "unregister"):
            continue
        try:
            mod.unregister()
            done.append(name)
        except Exception:  # not registered (RuntimeError) or half registered
            pass
    return done


def pytest_unconfigure(config):
    unregister_addon_classes()
