"""The path tracer against analytic answers, on scenes built as core arrays."""
import numpy as np
import pytest

from kaustika.core.render import render
from kaustika.core.scene import Camera, Lights, Materials, Scene
from kaustika.core.settings import RenderSettings

from builders import cornell_scene, furnace_scene, geometry, quad


def run(scene, **kw):
    kw.setdefault("algorithm", "pt")
    return render(scene, RenderSettings().replace(**kw))


def test_furnace_converges_to_geometric_series():
    """Closed box, albedo 0.5, emission 1: L = sum_k 0.5^k over max_depth + 1 bounces."""
    img, stats = run(furnace_scene(0.5), passes=16, max_depth=12)
    expect = 2.0 - 0.5 ** 14
    rgb = img[..., :3]
    # Per-pixel estimates are i.i.d. over pixels: standard error of the image mean.
    err = rgb.std() / np.sqrt(rgb.size / 3)
    assert abs(rgb.mean() - expect) < 5 * err + 1e-4, (rgb.mean(), err)
    assert abs(rgb.mean() - expect) < 0.01 * expect
    assert stats.dropped_samples == 0


@pytest.mark.parametrize("albedo", [0.0, 0.99, 1.0])
def test_furnace_albedo_extremes(albedo):
    depth = 6
    img, stats = run(furnace_scene(albedo), passes=4, max_depth=depth)
    expect = sum(albedo ** k for k in range(depth + 2))
    rgb = img[..., :3]
    assert np.all(np.isfinite(rgb))
    assert abs(rgb.mean() - expect) < 0.01 * expect + 5 * rgb.std() / np.sqrt(rgb.size)


def plane_scene(light_row, size=24):
    big = 50.0
    geo = geometry([(quad((-big, -big, 0), (2 * big, 0, 0), (0, 2 * big, 0)), 0)])
    mats = Materials.from_rows([dict(base_color=(0.8, 0.8, 0.8), specular=0.0)])
    m = np.eye(4)
    m[2, 3] = 5.0
    cam = Camera(kind="ORTHO", to_world=m, frame=(-1, -1, 1, 1), width=size, height=size, filter_width=0.0)
    return Scene(geometry=geo, materials=mats, lights=Lights.from_rows([light_row]), camera=cam)


def plane_points(size=24):
    y, x = np.mgrid[0:size, 0:size]
    return -1 + (x + 0.5) * 2 / size, 1 - (y + 0.5) * 2 / size


LIGHTS = {
    "point": (dict(kind=0, position=(0, 0, 1), intensity=(8.0,) * 3),
              lambda x, y: 0.8 / np.pi * 8.0 / (x * x + y * y + 1) ** 1.5),
    "sphere": (dict(kind=0, position=(0, 0, 1), radius=0.1, intensity=(8.0,) * 3, soft_falloff=False),
               lambda x, y: 0.8 / np.pi * 8.0 / (x * x + y * y + 1) ** 1.5),
    # Soft Falloff (Blender's default): I cos(theta) / (d^2 + r^2) wherever the disk's cone
    # is above the horizon, here everywhere (tests/core/test_soft_falloff.py).
    "soft_sphere": (dict(kind=0, position=(0, 0, 1), radius=0.1, intensity=(8.0,) * 3),
                    lambda x, y: 0.8 / np.pi * 8.0 / (np.sqrt(x * x + y * y + 1) * (x * x + y * y + 1 + 0.01))),
    "spot": (dict(kind=1, position=(0, 0, 1), direction=(0, 0, -1), spot_half_angle=np.radians(30),
                  intensity=(8.0,) * 3),
             lambda x, y: 0.8 / np.pi * 8.0 / (x * x + y * y + 1) ** 1.5 * (np.hypot(x, y) < np.tan(np.radians(30)))),
    "sun": (dict(kind=2, direction=(0.5, 0, -np.sqrt(0.75)), intensity=(3.0,) * 3),
            lambda x, y: 0.8 / np.pi * 3.0 * np.sqrt(0.75) + 0 * x),
    "sun_disk": (dict(kind=2, direction=(0, 0, -1), sun_angle=0.2, intensity=(3.0,) * 3),
                 lambda x, y: 0.8 / np.pi * 3.0 + 0 * x),
}


@pytest.mark.parametrize("name", sorted(LIGHTS))
def test_light_on_plane_matches_analytic(name):
    row, exact = LIGHTS[name]
    img, _ = run(plane_scene(row), passes=32, max_depth=0)
    x, y = plane_points()
    ref = exact(x, y)
    mask = ref > 0
    if name == "spot":   # the cone's edge falls inside pixels; compare inside it
        mask = np.hypot(x, y) < 0.9 * np.tan(np.radians(30))
    ratio = img[..., 0][mask].mean() / ref[mask].mean()
    assert abs(ratio - 1) < 0.01, ratio


def test_area_light_irradiance_matches_form_factor():
    """A small square area light straight above: E at the centre = L * form factor."""
    h, a = 1.0, 0.05   # half-size of the light
    L = 100.0
    row = dict(kind=3, position=(0, 0, h), direction=(0, 0, -1), axis_u=(a, 0, 0), axis_v=(0, a, 0),
               intensity=(L,) * 3)
    scene = plane_scene(row, size=2)
    scene.camera.frame = (-0.01, -0.01, 0.01, 0.01)
    img, _ = run(scene, passes=256, max_depth=0)
    # Form factor of a square of side 2a from a point below its centre (closed form).
    s = a / np.sqrt(a * a + h * h)
    ff = (4 / np.pi) * s * np.arctan(a / np.sqrt(a * a + h * h)) * 1.0
    ff = 2 / np.pi * (2 * a / np.sqrt(a * a + h * h) * np.arctan(a / np.sqrt(a * a + h * h)))
    expect = 0.8 / np.pi * L * np.pi * ff
    assert abs(img[..., 0].mean() / expect - 1) < 0.01


@pytest.mark.parametrize("scale", [1e-3, 1e3, 1e4])
def test_cornell_box_is_scale_invariant(scale):
    """The same box scaled: light intensity scales with s^2 so the image is identical."""
    base, _ = run(cornell_scene(1.0), passes=2, seed=3)
    img, stats = run(cornell_scene(scale), passes=2, seed=3)
    assert np.all(np.isfinite(img))
    assert stats.dropped_samples == 0
    diff = np.abs(img[..., :3] - base[..., :3]).mean() / base[..., :3].mean()
    assert diff < 1e-4, diff   # same seed; only float32 rounding of the geometry differs


def test_no_lights_renders_black_with_warning():
    scene = cornell_scene()
    scene.lights = Lights()
    img, stats = run(scene, passes=1)
    assert np.all(img[..., :3] == 0)
    assert any("no lights" in w for w in stats.warnings)


def test_empty_scene_renders_world():
    scene = Scene(world_radiance=np.array([0.25, 0.5, 1.0]), camera=Camera(width=8, height=8))
    img, _ = run(scene, passes=1)
    assert np.allclose(img[..., :3], [0.25, 0.5, 1.0])


def test_cancel_stops_within_the_pass_and_keeps_the_image():
    calls = []

    def should_stop():
        calls.append(1)
        return len(calls) > 3   # let a couple of passes finish, then stop mid-pass

    scene = cornell_scene(size=64)
    from kaustika.core.render import render as core_render
    img, stats = core_render(scene, RenderSettings().replace(algorithm="pt", passes=100, samples_per_pass=4),
                             should_stop=should_stop)
    assert stats.cancelled
    assert 0 < stats.passes < 100
    assert img[..., :3].mean() > 0


def test_seed_reproducible_and_distinct():
    a, _ = run(cornell_scene(), passes=1, seed=1)
    b, _ = run(cornell_scene(), passes=1, seed=1)
    c, _ = run(cornell_scene(), passes=1, seed=2)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
