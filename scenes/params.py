"""The parameters of every generated test/demo scene, and the analytic answer where one
exists.  Pure Python (no bpy, no numpy): ``scenes/build.py`` builds the .blend files from
this table and ``tests/analytic.py`` evaluates the expected images from the same numbers,
so the two can never drift apart.

Coordinates are Blender world space (Z up, metres).  Units follow SPEC.md, "Blender's light
units": point/spot I = P/(4 pi) W/sr, sun E = S W/m^2, area L = P/(pi A), emission
L = color * strength.
"""
from __future__ import annotations

import math

# --- the Cornell box shared by demo / cornell / cornell_emissive -------------------------
# Open at the front (y = -1); camera outside looking along +Y.
BOX = {
    "x": (-1.0, 1.0), "y": (-1.0, 1.0), "z": (0.0, 2.0),
    "white": (0.73, 0.73, 0.73), "red": (0.63, 0.065, 0.05), "green": (0.14, 0.45, 0.091),
    "camera": {"location": (0.0, -3.8, 1.0), "rotation": (math.pi / 2, 0.0, 0.0),
               "type": "PERSP", "angle_deg": 39.3},
    # Square area light just under the ceiling, facing down (-Z is Blender's default).
    "area_light": {"location": (0.0, 0.0, 1.98), "size": 0.5, "power": 50.0},
    # The same light as an emissive quad: L = P/(pi A) = 50/(pi 0.25) = 63.7; strength 10
    # with a colour of 1 is dimmer, so the quad is made larger (size 0.8, L = 10).
    "emissive_quad": {"location": (0.0, 0.0, 1.99), "size": 0.8, "strength": 10.0},
    "tall_block": {"location": (-0.33, 0.3, 0.6), "size": (0.55, 0.55, 1.2), "rotation_z_deg": 17.0},
    "short_block": {"location": (0.35, -0.3, 0.3), "size": (0.55, 0.55, 0.6), "rotation_z_deg": -17.0},
    "glass_sphere": {"location": (-0.4, -0.25, 0.38), "radius": 0.38, "ior": 1.5},
    # cornell_spheres (SmallVCM's test scene, issue 5): the box with its ceiling lamp, no
    # blocks, a mirror ball at the back left and a glass ball at the front right.  The glass
    # ball's caustic on the floor is seen directly (L S S D E), in the mirror ball
    # (L S S D S E) and through the glass (L S S D S S E): specular-diffuse-specular paths
    # beside ordinary diffuse interreflection.
    "spheres": {"mirror": {"location": (-0.45, 0.35, 0.4), "radius": 0.4},
                "glass": {"location": (0.45, -0.3, 0.4), "radius": 0.4, "ior": 1.5},
                "segments": 64, "rings": 32},
}

# --- instances_10k (issue 20 item 2): 10,209 instances of one 960-triangle UV sphere -----
# (32 segments x 16 rings: 2 x 32 cap triangles + 14 x 32 quads = 960), placed by geometry
# nodes on a 123 x 83 grid of points (9.8 M triangles flattened), over a floor, lit by a
# sun, seen from above at an angle.
INSTANCES = {
    "grid": (123, 83), "spacing": 0.25, "radius": 0.1, "segments": 32, "rings": 16,
    "sphere": (0.8, 0.3, 0.2), "floor": (0.6, 0.6, 0.6),
    "sun": {"tilt_deg": 35.0, "strength": 3.0},
    "camera": {"location": (0.0, -22.0, 14.0), "rotation": (math.radians(58.0), 0.0, 0.0),
               "type": "PERSP", "angle_deg": 50.0},
}

# --- the lit-plane scenes --------------------------------------------------------------
PLANE = {
    # Square plane centred on the origin, z = 0, larger than the camera's view (4 x 4), so
    # the lamps are tested without image-border / pixel-filter effects.
    "size": 6.0,
    "albedo": 0.8,          # Diffuse BSDF colour (grey)
    # Orthographic camera straight down: pixel (row i, column j), row 0 at the top, sees
    # x = -s/2 + (j + 0.5) s / W, y = +s/2 - (i + 0.5) s / H.
    "camera": {"location": (0.0, 0.0, 5.0), "type": "ORTHO", "ortho_scale": 4.0},
}

LIGHT_SCENES = {
    "light_point": {"kind": "POINT", "location": (0.0, 0.0, 1.0), "power": 100.0, "radius": 0.0},
    "light_spot": {"kind": "SPOT", "location": (0.0, 0.0, 1.0), "power": 100.0, "radius": 0.0,
                   "spot_size_deg": 60.0, "spot_blend": 0.15},
    # Sun tilted 30 degrees from vertical (rotation about +X): it travels towards +Y and down.
    "light_sun": {"kind": "SUN", "strength": 3.0, "tilt_deg": 30.0, "angle": 0.0},
    "light_area": {"kind": "AREA", "location": (0.0, 0.0, 1.0), "power": 100.0, "size": 1.0},
}

# --- furnace -----------------------------------------------------------------------------
FURNACE = {
    "radius": 1.0, "subdivisions": 3,       # ico sphere, camera at its centre
    "albedo": 0.5, "emission": 1.0,
    "expected": 2.0,                        # Le / (1 - a); 12 bounces: 2 (1 - 0.5^13)
}

# --- mirror caustic (issue 3) --------------------------------------------------------------
# Diffuse floor on x in [-2, 1] beside a vertical mirror in the plane x = 1 (facing -X),
# point light in front of the mirror.  An orthographic camera straight down sees only the
# floor (the mirror is edge-on).  The floor receives the light plus its mirror image at
# (2 * 1 - 0.4, 0, 1.0) = (1.6, 0, 1), wherever the segment floor->image crosses the mirror.
MIRROR = {
    "floor": {"x": (-2.0, 1.0), "y": (-1.5, 1.5), "albedo": 0.8},
    "mirror": {"x": 1.0, "y": (-1.0, 1.0), "z": (0.0, 1.5)},
    "light": {"location": (0.4, 0.0, 1.0), "power": 100.0},
    "camera": {"location": (-0.5, 0.0, 5.0), "type": "ORTHO", "ortho_scale": 3.0},
}

# --- glass caustic (benchmark scene, issue 3) -----------------------------------------------
# A smooth glass ball (IOR 1.5, roughness 0) floating over a diffuse floor, lit by a small
# sphere light behind and above it: the ball focuses the light ~1.5 r beyond its centre
# (paraxial ball-lens focus n r / (2 (n - 1))), so the floor in front of the ball carries a
# bright caustic disc.  Light reaches that disc only along L S S D paths through a light of
# radius 0.08 m: Cycles finds them only when a BSDF-sampled ray from the floor happens to
# hit the lamp through the ball, photon mapping traces them directly.  No analytic answer;
# the reference is a long Cycles render (tools/bench.py).
GLASS_CAUSTIC = {
    "floor": {"size": 6.0, "albedo": 0.8},
    "sphere": {"location": (0.0, 0.0, 0.9), "radius": 0.35, "ior": 1.5, "segments": 64, "rings": 32},
    "light": {"location": (0.0, 1.0, 3.0), "power": 300.0, "radius": 0.08},
    # Perspective camera in front, 56.7 degrees from straight down, aimed at (0, 0, 0.3).
    "camera": {"location": (0.0, -3.2, 2.4), "rotation": (math.radians(56.7), 0.0, 0.0),
               "type": "PERSP", "angle_deg": 40.0},
}

# --- fog_caustic (issue 19): the glass caustic scene in world fog, lit by a spot lamp whose
# cone the ball focuses: a volumetric caustic (L S S V E) below the ball, the surface caustic
# (L S S D E) on the floor, and the lamp's shaft through the fog around them.
FOG_CAUSTIC = {
    "spot": {"location": (0.0, 0.35, 3.0), "rotation": (math.radians(-6.7), 0.0, 0.0), "power": 800.0,
             "radius": 0.05, "spot_size_deg": 30.0, "spot_blend": 0.1},
    "fog": {"density": 0.12, "anisotropy": 0.3},
}

# --- resolutions ---------------------------------------------------------------------------
RESOLUTION = {
    "demo": (256, 256),
    "cornell": (64, 64),
    "cornell_emissive": (64, 64),
    "furnace": (32, 32),
    "light_point": (64, 64),
    "light_spot": (64, 64),
    "light_sun": (64, 64),
    "light_area": (64, 64),
    "mirror_caustic": (64, 64),
    "glass_caustic": (128, 128),
    "fog_caustic": (128, 128),
    "cornell_spheres": (128, 128),
    "instances_10k": (160, 120),
}

# Human-readable statement of the exact answer per scene (tests/analytic.py implements it).
ANALYTIC = {
    "furnace": "L = Le / (1 - a) = 2.0 everywhere (12 bounces: 2 (1 - 0.5^13) = 1.99976)",
    "light_point": "L = a/pi * I cos(theta) / d^2, I = P / (4 pi)",
    "light_spot": "L = a/pi * I cos(theta) / d^2 * smoothstep((cos(phi) - cos(h)) / ((1 - cos(h)) blend)), "
                  "h = spot_size/2, phi = angle from the spot axis",
    "light_sun": "L = a/pi * S cos(30 deg)  (uniform)",
    "light_area": "L = a/pi * E, E = L_e * sum_i (gamma_i / 2) n.(r_i x r_{i+1})/|r_i x r_{i+1}| "
                  "(Lambert's polygon formula), L_e = P / (pi A)",
    "mirror_caustic": "L = a/pi * (I cos/d^2 to the light + I cos/d^2 to its mirror image when the "
                      "reflected segment crosses the mirror rectangle)",
}

SCENE_NAMES = tuple(RESOLUTION)
