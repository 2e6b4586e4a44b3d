"""The kernels load in the background when a file that renders with Kaustika opens
(engine.preload), in a fresh process as a user's Blender session is: a file rendering with
another engine starts nothing, one rendering with Kaustika starts one load, which ends with
the kernels loaded from a warm cache (or skipped on a cold one, leaving the compile to the
first render)."""
from __future__ import annotations

import json
import subprocess
import sys

SESSION = r"""
import json, os, sys, tempfile
import bpy
from kaustika.engine import batch, preload
batch.ensure_registered()
folder = tempfile.mkdtemp()
out = {}
for engine in ("CYCLES", "KAUSTIKA"):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.scene.render.engine = engine
    path = os.path.join(folder, engine + ".blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=path)
    out[engine] = preload.started()
out["finished"] = preload.wait(600)
out.update(preload.outcome())
from kaustika.core import render
out["cached"] = render.kernels_cached()
print("RESULT " + json.dumps(out))
"""


def test_kernels_load_in_the_background_when_a_kaustika_file_opens():
    proc = subprocess.run([sys.executable, "-c", SESSION], capture_output=True, text=True, timeout=900)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and line, proc.stderr[-2000:]
    out = json.loads(line[-1][len("RESULT "):])
    assert out["CYCLES"] is False, out          # a Cycles file starts nothing
    assert out["KAUSTIKA"] is True and out["finished"], out
    if out["cached"]:
        assert out["state"] == "loaded" and out["compiled"] is False, out
    else:
        assert out["state"].startswith("skipped: the kernel cache is cold"), out
