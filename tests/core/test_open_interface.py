"""Light and camera on either side of one dielectric interface (an open water surface).

The radiance BSDF of refraction carries no 1/eta^2 (Cycles' convention): a camera path
that crosses into water and back out sees the factors cancel, one that crosses once does
not, and the path tracer then gives Cycles' answer.  Photons must follow the same
convention -- the adjoint of refraction is the radiance BSDF's transpose, i.e. the
radiance value over eta^2 -- or a floor lit through a water surface and seen through it
reads eta^2 (1.77 for water) brighter in pm / sppm than in pt.  Closed objects (a glass
ball, a slab) are entered and left, so their factors cancel either way.
"""
import functools

import numpy as np
import pytest

from kaustika.core.render import render
from kaustika.core.scene import Camera, Lights, Materials, Scene
from kaustika.core.settings import RenderSettings

from builders import geometry, quad

IOR = 1.33


def open_water_scene(roughness=0.0, size=12):
    """A diffuse floor at z = 0 under a water surface at z = 0.3 (one large quad, normal +z:
    air above, water below, no bottom face), an area light above and an orthographic camera
    looking down.  Light reaches the floor only through the surface and the camera sees it
    only through it; pt finds the light by BSDF sampling through the surface."""
    big = 20.0
    parts = [
        (quad((-big, -big, 0.0), (2 * big, 0, 0), (0, 2 * big, 0)), 0),
        (quad((-big, -big, 0.3), (2 * big, 0, 0), (0, 2 * big, 0)), 1),
    ]
    mats = Materials.from_rows([
        dict(name="floor", base_color=(0.7, 0.7, 0.7), specular=0.0),
        dict(name="water", base_color=(1, 1, 1), transmission=1.0, roughness=roughness, ior=IOR, specular=1.0)])
    lights = Lights.from_rows([dict(kind=3, position=(0.0, 0.0, 1.2), direction=(0, 0, -1),
                                    axis_u=(1.0, 0, 0), axis_v=(0, 1.0, 0), intensity=(5.0,) * 3)])
    to_world = np.eye(4)
    to_world[2, 3] = 3.0
    cam = Camera(kind="ORTHO", to_world=to_world, frame=(-0.4, -0.4, 0.4, 0.4), width=size, height=size,
                 filter_width=0.0)
    return Scene(geometry=geometry(parts), materials=mats, lights=lights, camera=cam)


@functools.lru_cache(maxsize=None)
def path_traced(roughness, passes=64, seed=5):
    """pt's image mean on open_water_scene(roughness) and its standard error from the
    spread of its passes (each pass an independent estimate)."""
    scene = open_water_scene(roughness)
    means = []
    settings = RenderSettings.from_mapping({"algorithm": "pt", "passes": passes, "samples_per_pass": 4,
                                            "seed": seed})
    img, _ = render(scene, settings, on_pass=lambda im, pr: means.append(im[..., :3].mean()))
    per_pass = np.diff(np.asarray(means) * np.arange(1, len(means) + 1), prepend=0.0)
    return img[..., :3].mean(), per_pass.std(ddof=1) / np.sqrt(len(per_pass))


@pytest.mark.parametrize("alg", ["pm", "sppm"])
@pytest.mark.parametrize("roughness", [0.0, 0.4], ids=["smooth", "rough"])
def test_photons_through_an_open_interface_match_the_path_tracer(alg, roughness):
    """Measured before smooth refraction's adjoint had 1/eta^2: smooth pm / pt 1.77
    (= 1.33^2); the rough lobe (already the transpose) agreed."""
    scene = open_water_scene(roughness)
    ref, err = path_traced(roughness)
    settings = {"algorithm": alg, "passes": 2 if alg == "pm" else 6, "seed": 5}
    img, _ = render(scene, RenderSettings.from_mapping(settings))
    mean = img[..., :3].mean()
    # Photon methods: a 3 % allowance for density-estimation bias, plus pt's own noise.
    assert abs(mean - ref) < 0.03 * ref + 4 * err, (alg, roughness, mean, ref, err)
