"""The compiled kernels at render start (core.jit): compiled once, then loaded from numba's
disk cache, and the status line says 'Compiling kernels' only when they must be compiled."""
import json
import subprocess
import sys

from kaustika.core.render import render
from kaustika.core.settings import RenderSettings

from builders import cornell_scene

RENDER = r"""
import json
from kaustika.core.render import render
from kaustika.core.scene import Camera, Materials, Scene
from kaustika.core.settings import RenderSettings
messages = []
scene = Scene(materials=Materials.from_rows([dict(base_color=(0.5, 0.5, 0.5))]), camera=Camera(width=4, height=4))
_, stats = render(scene, RenderSettings().replace(algorithm="pt", passes=1, processes=1), on_status=messages.append)
print("RESULT " + json.dumps({"compiled": stats.counters["kernels_compiled"], "status": messages,
                              "seconds": stats.phases["kernels"]}))
"""


def test_a_warm_render_says_nothing_of_compiling():
    settings = RenderSettings().replace(algorithm="pt", passes=1, processes=1)
    render(cornell_scene(size=8), settings)                  # compiles or loads, whichever is due
    messages = []
    _, stats = render(cornell_scene(size=8), settings, on_status=messages.append)
    assert messages == [] and stats.counters["kernels_compiled"] == 0
    assert "kernels" in stats.phases


def test_a_fresh_process_loads_the_kernels_from_the_cache():
    render(cornell_scene(size=8), RenderSettings().replace(algorithm="pt", passes=1, processes=1))
    out = subprocess.run([sys.executable, "-c", RENDER], capture_output=True, text=True, timeout=600)
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
    assert line, out.stderr[-2000:]
    r = json.loads(line[-1][len("RESULT "):])
    assert r["compiled"] == 0 and r["status"] == [], r
