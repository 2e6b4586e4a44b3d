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


TABLES = r"""
import json
import numpy as np
from kaustika.core import bsdf, bsdf_kernels as K
tables = [bsdf.ggx_albedo_table(), bsdf.layer_albedo_table(False), bsdf.layer_albedo_table(True)]
print("RESULT " + json.dumps({"tables": [t.tolist() for t in tables],
                              "computed": [len(K.ggx_albedo_grid.signatures), len(K.layer_albedo_grid.signatures)]}))
"""


def test_the_albedo_tables_come_from_the_disk_cache_as_computed():
    # This process computes them (or reads them); a fresh one reads them from the kernels'
    # cache folder without running their kernels, and they equal the ones computed here.
    from kaustika.core import bsdf
    import numpy as np
    bsdf.ggx_albedo_table(), bsdf.layer_albedo_table(False), bsdf.layer_albedo_table(True)
    out = subprocess.run([sys.executable, "-c", TABLES], capture_output=True, text=True, timeout=600)
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
    assert line, out.stderr[-2000:]
    r = json.loads(line[-1][len("RESULT "):])
    assert r["computed"] == [0, 0], r["computed"]
    n = 32
    ggx = np.empty((n, n))
    bsdf.K.ggx_albedo_grid((np.arange(n) + 0.5) / n, (np.arange(n) + 0.5) / n, 16, bsdf.DELTA_ALPHA, ggx)
    computed = [ggx, bsdf._layer_albedo_table(False, 1024), bsdf._layer_albedo_table(True, 1024)]
    for read, made in zip(r["tables"], computed):
        assert np.array_equal(np.asarray(read), made)
