"""Memory checked before work, through Blender's pipeline (core.budget): a film that cannot
fit is refused before the export, and instanced geometry that cannot fit is refused
before the export flattens its instances, each naming what it needs and what the machine
has.  The machine's available memory is set small (core.budget.available_memory) so the
refusals happen at sizes this shared machine could still allocate if a check were missing.
"""
from __future__ import annotations

import tracemalloc

import pytest

from scene_building import empty_file_with_camera

GiB, MiB = 2**30, 2**20


@pytest.fixture
def bpy(bpy_session):
    """A fresh file with a camera, a lamp and Kaustika as the engine."""
    bpy = bpy_session
    scene = empty_file_with_camera(bpy, (0.0, -30.0, 10.0), (1.25, 0.0, 0.0))
    lamp = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", "POINT"))
    lamp.location = (0.0, 0.0, 10.0)
    scene.collection.objects.link(lamp)
    scene.render.engine = "KAUSTIKA"
    scene.kaustika.algorithm = "pt"
    scene.kaustika.passes = 1
    return bpy


def _render(bpy, tmp_path, width, height):
    from kaustika.engine import batch
    scene = bpy.context.scene
    batch.apply_overrides(scene, resolution=(width, height))
    tracemalloc.start()
    try:
        with pytest.raises(batch.BatchError) as refused:
            batch.render(scene, str(tmp_path / "out.exr"))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return str(refused.value), batch.last_stats(), peak


def test_a_film_that_cannot_fit_is_refused_before_the_export(bpy, tmp_path, monkeypatch):
    from kaustika.core import budget
    monkeypatch.setattr(budget, "available_memory", lambda: 1 * GiB)
    bpy.ops.mesh.primitive_cube_add()
    message, stats, peak = _render(bpy, tmp_path, 4000, 3000)
    # 4000 x 3000 px x 272 B = 3.0 GiB > 80 % of 1 GiB.
    assert "3.0 GiB for the film (4000 x 3000 px)" in message, message
    assert "this machine has 1.0 GiB available" in message
    assert stats["error"] == message and stats["error_kind"] == "settings"
    assert stats["export"] == {}                       # the scene was never exported
    assert peak < 64 * MiB, peak                       # nor the film (or a black image) made



def test_the_lighting_passes_count_in_the_film_refusal(bpy, tmp_path, monkeypatch):
    """A film that fits alone is refused once the view layer's lighting passes are on, and
    the message says so (core.budget.FILM_BYTES_PER_LIGHT_PASS per pass and pixel)."""
    from kaustika.core import budget
    monkeypatch.setattr(budget, "available_memory", lambda: 1 * GiB)
    bpy.ops.mesh.primitive_cube_add()
    layer = bpy.context.scene.view_layers[0]
    # 1000 x 1000 px: 272 MB alone fits in 80 % of 1 GiB; with the three Diffuse passes
    # and Glossy Direct (which brings Glossy Color) 5 x 120 B more per pixel does not.
    for prop in ("use_pass_diffuse_direct", "use_pass_diffuse_indirect", "use_pass_diffuse_color",
                 "use_pass_glossy_direct"):
        setattr(layer, prop, True)
    message, stats, peak = _render(bpy, tmp_path, 1000, 1000)
    assert "for the film (1000 x 1000 px, 5 lighting passes)" in message, message
    assert stats["export"] == {} and peak < 64 * MiB, peak

def _instanced_grids(bpy, instances: int) -> int:
    """``instances`` linked duplicates of one ~20,000-triangle grid (one mesh, exported once
    and placed ``instances`` times); returns the triangles of all of them."""
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=100, y_subdivisions=100, size=2.0)
    grid = bpy.context.active_object
    grid.data.calc_loop_triangles()
    for i in range(1, instances):
        ob = bpy.data.objects.new(f"Grid.{i:03d}", grid.data)
        ob.location = ((i % 10) * 2.5 - 12.0, (i // 10) * 2.5, 0.0)
        bpy.context.scene.collection.objects.link(ob)
    return len(grid.data.loop_triangles) * instances


def test_instanced_geometry_that_cannot_fit_is_refused_before_flattening(bpy, tmp_path, monkeypatch):
    from kaustika.core import budget
    total = _instanced_grids(bpy, 100)                                  # ~2,000,000
    # The grid is kept once with its 100 transforms (core.scene.Instances) and traced as
    # Embree instances (core.embree): its BVH once, 100 instances (~13 MiB with the film).
    local = total // 100
    need = budget.geometry_bytes(0, local, 100, local) + budget.accel_bytes(0, local, 100, total)
    monkeypatch.setattr(budget, "available_memory", lambda: 8 * MiB)
    message, stats, peak = _render(bpy, tmp_path, 64, 48)
    assert f"for the geometry ({total:,} triangles)" in message, message
    assert "for the acceleration structure" in message and "for the film (64 x 48 px)" in message
    assert f"= {(need + budget.film_bytes(64, 48)) / MiB:.1f} MiB" in message
    assert "this machine has 8.0 MiB available" in message
    # The one grid was read (its ~20,000 local triangles), nothing was placed: its
    # ~2,000,000 world-space copies alone would be 2,000,000 x 105 B = 200 MiB.
    assert peak < 64 * MiB, peak


def test_geometry_figure_bounds_what_the_export_allocates(bpy):
    """Peak numpy memory of the export (tracemalloc) of 50 instances of one grid is within
    core.budget's figure for the one grid read and kept once with its 50 transforms (no
    world-space rows are written)."""
    from kaustika.core import budget
    from kaustika.engine import export
    total = _instanced_grids(bpy, 50)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    export.export(depsgraph)     # loads the placing kernel: numba's first load is not the scene's
    tracemalloc.start()
    try:
        scene = export.export(depsgraph)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert scene.geometry.count == total and scene.geometry.flat_count == 0
    figure = budget.geometry_bytes(0, total // 50, 50, total // 50)
    assert peak <= figure, (peak / total, figure / total)
    assert peak >= 0.5 * figure
