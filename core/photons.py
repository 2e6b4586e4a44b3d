"""Photons: emission from every emitter, tracing through the scene, compact storage and
the k-nearest-neighbour radiance estimate (Jensen 2001; the lecture's "Fotonové mapy").

Emission.  An emitter is chosen with probability p_e proportional to its power (the table
of core.lights), then origin and direction are drawn proportionally to its emission, so a
photon's flux is Phi_e / (p_e N) = Phi_total / N for every photon (per colour channel the
light's colour rides along).  Tracing.  At each hit the BSDF is importance sampled in the
adjoint direction: flux <- flux f |cos| / pdf, then Russian roulette with survival
q = min(1, max_rgb(new) / max_rgb(old)) and flux <- new / q, so a surviving photon keeps
its power.  No eta^2 at refraction: photons carry flux, not radiance.  Storage.  A photon
is stored at every interaction with a non-delta BSDF (absorbed ones too), in the global map
(L{S|D}*D) and, if every bounce before was specular and there was at least one, the
caustic map (LS+D).

Ray visibility toggles (core.scene.Lights visible_diffuse / glossy / transmission, as
core.bsdf HIDE_* bits; Cycles' rule: the segment from the lamp to the first surface vertex
x counts as the ray type of the closure scattering at x).  A photon carries its lamp's bits
(emit ``with_hidden``) up to its first hit and no further.  Stored there (a direct photon
of the global map) it keeps them (PhotonBatch.hidden, a byte beside the compact record),
and density estimation evaluates f at the photon without the hidden lobes, classified by
the bounce (BSDF.eval ``by_bounce``: the photon leaves towards the gather ray, which is
what pm's camera side and next_event without a corrected walk do too).  Scattered on, the
sampled direction's weight is scaled by the share of f the visible lobes give there
(core.bsdf.visible_share: f_seen / f, Cycles' light_visibility_correction for the
adjoint, a delta bounce glossy on the geometric normal's side, transmission otherwise):
the expected value of dropping the samples of hidden lobes, so a photon whose only lobes
there are hidden dies at the roulette.  Caustic photons are never stored at their first
hit, so their maps need no bits.  None of this runs unless some lamp hides a ray type
(``LightSet.hides_any``).

Participating media (core.media; Jensen and Christensen 1998, "Efficient simulation of light
transport in scenes with participating media using photon maps").  In a scene with media
each photon carries a medium stack (its origin's, MediumTracer.stacks_at) and every flight is
MediumTracer.propagate's distance sampling, as the path tracer's rays: a photon reaching a
surface arrives attenuated (flux <- flux Tr / P(reach), core.media_kernels), one scattering in
a medium at x_p arrives with flux Phi' = Phi sigma_s Tr / pdf(t) and is stored there as a
*volume photon* (VolumeBatch), then goes on in a Henyey-Greenstein direction (f / pdf = 1)
after Russian roulette by the photon rule.  Each volume photon keeps how many times it
scattered before (surface or medium) and whether every one of those was specular, so the
direct ones (0) and the volumetric caustics (L S+ V) can be told apart.  What it stores is
Phi' / sigma_s(x_p) (per channel; core.media_kernels.fluence_flux): with scattering events
of density sigma_s times the photons' fluence, E[sum over a volume V of Phi'_p h(w_p)] =
int_V sigma_s int L(x, w) h(w) dw dx, so the stored sum estimates the phase-weighted
fluence and VolumeMap.radiance's
    L_i(x, w) = int p(w, w') L(x, w') dw' ~= sum_p p(w . w_p) (Phi'_p / sigma_s(x_p)) / ((4/3) pi r^3)
(Jensen and Christensen's eq. 21 with the 1/sigma_s moved to each photon) is what a camera
path's medium vertex multiplies its throughput by -- the throughput there already carries
sigma_s Tr / pdf, as the photon's does.  Keeping 1/sigma_s with the photon makes the estimate
independent of the query point's coefficients (overlapping or neighbouring media).  Light from
emitters at infinity (the world, the sun) does not cross infinite world fog (its transmittance
is 0, as the path tracer's escaped rays and shadow rays find), so their photons are dropped
when the world has a medium.  Emitting media inside meshes are emitters too (core.media.
VolumeEmitters, emit ``volumes``): a photon starts uniform in the medium's volume with a
uniform direction and flux 4 pi L_e V / (p_e N), its stack the medium it starts in, and flies
as any other; light sampling has no such emitter, so its first interaction counts as a
scattering already made (trace_photons ``emitted_in_volume``).

Subsurface scattering (core.subsurface).  A photon stored on a material with subsurface is
stored as on any other (it is the flux arriving there); its lobe choice then picks the
subsurface lobe with the probability the path tracer's does, and such a photon random-walks
inside the mesh (the path tracer's walk, entered along the adjoint's direction) and leaves
from its exit in a cosine direction (the white Lambert exit), flux times the walk's
throughput, Russian roulette by the photon rule over the whole step.  A camera walk that
walks too (pm's) then finds, at its own walk's exit, the photons of the light that entered
there.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from . import path_kernels as PK
from . import subsurface
from .bsdf import BSDF, HIDE_DIFFUSE, HIDE_GLOSSY, IMPORTANCE, RADIANCE, lobe_color, visible_share
from .jit import kernel
from .kdtree import cKDTree
from . import media_kernels as MK
from .media_kernels import hg_pdf
from .path_categories import lobe_split
from .lights import KIND_LAMP, KIND_TRIANGLE, KIND_WORLD, LightSet, spot_mask
from .sampling import (concentric_disk, cosine_hemisphere, dot, normalize, orthonormal_basis, sample_discrete,
                       to_world, uniform_cone, uniform_sphere, uniform_triangle)
from .scene import AREA_ELLIPSE, LIGHT_AREA, LIGHT_SUN
from .textures import apply_textures

# -- emission ----------------------------------------------------------------------------------


@dataclass
class EmissionPdfs:
    """What bidirectional MIS needs of each emitted photon (Georgiev 2012, tech report):
    ``pdf`` is the density of (origin, direction) incl. the emitter's selection
    probability, per area x solid angle (per disc area x solid angle for the sun and the
    world); ``cos`` the cosine at the origin (1 for point, sun and world)."""
    pdf: np.ndarray
    cos: np.ndarray
    delta: np.ndarray
    finite: np.ndarray
    emitter: np.ndarray


def emit(lights: LightSet, n: int, rng: np.random.Generator, n_total: int | None = None, with_pdfs: bool = False,
         aim=None, with_hidden: bool = False, with_infinite: bool = False, volumes=None):
    """n photons from the scene's emitters: origins, unit directions and flux (N,3).
    ``n_total`` is the number of emitted photons the flux is shared over (defaults to n).
    With ``with_pdfs`` an EmissionPdfs record comes fourth.  With ``with_hidden`` the
    photons' HIDE_* bits (uint8, their lamp's ray visibility toggles; trace_photons'
    ``hidden``) come last, or None when no lamp hides any ray type.  With ``aim`` (a
    core.projection.SpecularTargets) directions from finite emitters, and origins of
    emitters at infinity, are drawn towards the targets instead, and the flux carries
    p_emission / p_aimed (see core.projection).  With ``with_infinite`` a bool per photon
    comes after everything else: True for photons of emitters at infinity (the world and
    sun lamps; trace_photons drops them in world fog).  With ``volumes`` (core.media.
    VolumeEmitters, or None) the emitting media join the light set's emitters, chosen by
    power as they are, and a bool per photon comes last: True for photons that start in a
    medium (trace_photons' ``emitted_in_volume``)."""
    if aim is not None and with_pdfs:
        raise ValueError("aimed photons have no bidirectional emission pdfs")
    n_total = n if n_total is None else n_total
    if volumes is not None:
        if with_pdfs:
            raise ValueError("photons from volume emission have no bidirectional emission pdfs")
        return _emit_with_volumes(lights, volumes, n, rng, n_total, aim, with_hidden, with_infinite)
    o = np.zeros((n, 3))
    d = np.zeros((n, 3))
    flux = np.zeros((n, 3))
    epdf = np.zeros(n)
    ecos = np.ones(n)
    if lights.empty or n == 0:
        rec = EmissionPdfs(epdf, ecos, np.zeros(n, bool), np.ones(n, bool), np.zeros(n, np.int64))
        out = (o, d, flux, rec) if with_pdfs else (o, d, flux)
        out = out + (None,) if with_hidden else out
        return out + (np.zeros(n, bool),) if with_infinite else out
    u = rng.random((n, 5))
    u_aim = rng.random((n, 3)) if aim is not None else None
    emitter = sample_discrete(lights.cdf, u[:, 0])
    kind = lights.kind[emitter]
    index = lights.index[emitter]
    sel = lights.prob[emitter]
    lt = lights.lights
    R = lights.scene_radius
    centre = lights.scene_centre

    rows = np.nonzero(kind == KIND_LAMP)[0]
    if len(rows):
        li = index[rows]
        k = lt.kind[li]
        uu = u[rows]
        oo = np.zeros((len(rows), 3))
        dd = np.zeros((len(rows), 3))
        ff = np.zeros((len(rows), 3))
        pp = np.zeros(len(rows))
        cc = np.ones(len(rows))
        point = (k != LIGHT_SUN) & (k != LIGHT_AREA)
        if np.any(point):
            i = np.nonzero(point)[0]
            lj = li[i]
            sphere = lights.lamp_is_sphere[lj]
            disk = lights.lamp_is_disk[lj]
            cos_spot = np.where(lt.kind[lj] == 1, np.cos(np.minimum(lt.spot_half_angle[lj], np.pi)), -1.0)
            # Delta point/spot and Soft Falloff disks: directions uniform in the cone (sphere
            # for a point light).
            axis = normalize(lt.direction[lj])
            t, s = orthonormal_basis(axis)
            local = uniform_cone(uu[i, 1:3], cos_spot)
            w_cone = to_world(local, t, s, axis)
            solid = 2.0 * np.pi * (1.0 - cos_spot)
            # Sphere lamps: a point on the sphere, cosine-weighted outward direction;
            # flux L * 4 pi r^2 * pi = 4 pi I (the spot cone masks it afterwards).
            nrm = uniform_sphere(uu[i, 1:3])
            t2, s2 = orthonormal_basis(nrm)
            local_sph = cosine_hemisphere(uu[i, 3:5])
            w_sph = to_world(local_sph, t2, s2, nrm)
            oo[i] = lt.position[lj] + np.where(sphere[:, None], nrm * lt.radius[lj][:, None], 0.0)
            dd[i] = np.where(sphere[:, None], w_sph, w_cone)
            mask = spot_mask(lt, lj, np.where(sphere[:, None], nrm, w_cone))
            power = np.where(sphere, 4.0 * np.pi, solid)[:, None] * lt.intensity[lj]
            ff[i] = power * mask[:, None]
            r2 = np.where(sphere | disk, lt.radius[lj], 1.0) ** 2
            # Disks: lines per projected area and solid angle, cosine 1 (core.integrators.vcm's
            # emitter_pdfs counts their vertices so).
            pp[i] = np.select([sphere, disk], [local_sph[:, 2] / (np.pi * 4.0 * np.pi * r2),
                                               1.0 / np.maximum(solid * np.pi * r2, 1e-300)],
                              1.0 / np.maximum(solid, 1e-300))
            cc[i] = np.where(sphere, local_sph[:, 2], 1.0)
            if aim is not None:
                w, p_aim = aim.sample_direction(oo[i], u_aim[rows][i])
                # A disk's line passes within r of the centre: aim from the centre at the
                # targets widened by r, so every line that can reach one is drawn; where
                # those cover more than the lamp emits into, its own directions do better.
                for lamp in np.unique(lj[disk]):
                    same = np.nonzero(lj == lamp)[0]
                    widened = aim.widened(lt.radius[lamp])
                    if widened.solid_angle(lt.position[lamp][None])[0] < solid[same[0]]:
                        w[same], p_aim[same] = widened.sample_direction(oo[i][same], u_aim[rows][i][same])
                    else:
                        w[same], p_aim[same] = w_cone[same], 1.0 / solid[same]
                # The lamp's own direction density at w: uniform in the spot cone, or the
                # sphere's cosine lobe about the surface normal.
                p_own = np.where(sphere, np.maximum(dot(w, nrm), 0.0) / np.pi,
                                 (dot(w, axis) >= cos_spot) / np.maximum(solid, 1e-300))
                dd[i] = w
                mask = spot_mask(lt, lj, np.where(sphere[:, None], nrm, w))
                ff[i] = power * (mask * _ratio(p_own, p_aim))[:, None]
            if np.any(disk):
                # The line's closest point to the centre, uniform on the disk across it
                # (core.lights, "Soft Falloff"); kept where the receivers along it see the lamp.
                j = i[disk]
                w = dd[j]
                t3, s3 = orthonormal_basis(w)
                r = lt.radius[li[j]]
                b = concentric_disk(uu[j, 3:5]) * r[:, None]
                q = lt.position[li[j]] + b[:, 0:1] * t3 + b[:, 1:2] * s3
                seen = lights.soft_falloff_lines_visible(q, w, dot(b, b), r * r)
                oo[j] = q
                ff[j] *= seen[:, None]
        sun = k == LIGHT_SUN
        if np.any(sun):
            i = np.nonzero(sun)[0]
            lj = li[i]
            axis = -normalize(lt.direction[lj])      # towards the sun
            t, s = orthonormal_basis(axis)
            wdir = to_world(uniform_cone(uu[i, 1:3], lights.sun_cos[lj]), t, s, axis)
            wdir = np.where(lights.lamp_delta[lj][:, None], axis, wdir)
            t2, s2 = orthonormal_basis(wdir)
            disk = concentric_disk(uu[i, 3:5]) * R
            oo[i] = centre + wdir * R + disk[:, 0:1] * t2 + disk[:, 1:2] * s2
            dd[i] = -wdir
            ff[i] = lt.intensity[lj] * (np.pi * R * R)
            if aim is not None:
                oo[i], factor = _aim_disc(aim, wdir, centre, R, u_aim[rows][i])
                ff[i] *= factor[:, None]
            cone = 1.0 / (2.0 * np.pi * np.maximum(1.0 - lights.sun_cos[lj], 1e-12))
            pp[i] = np.where(lights.lamp_delta[lj], 1.0, cone) / (np.pi * R * R)
        area = k == LIGHT_AREA
        if np.any(area):
            i = np.nonzero(area)[0]
            lj = li[i]
            ell = lt.shape[lj] == AREA_ELLIPSE
            a = np.where(ell[:, None], concentric_disk(uu[i, 1:3]), 2.0 * uu[i, 1:3] - 1.0)
            oo[i] = lt.position[lj] + a[:, 0:1] * lt.axis_u[lj] + a[:, 1:2] * lt.axis_v[lj]
            nrm = lights.area_normal[lj]
            t, s = orthonormal_basis(nrm)
            local = cosine_hemisphere(uu[i, 3:5])
            dd[i] = to_world(local, t, s, nrm)
            ff[i] = lights.lamp_radiance[lj] * (np.pi * lights.area[lj])[:, None]
            pp[i] = local[:, 2] / (np.pi * np.maximum(lights.area[lj], 1e-300))
            cc[i] = local[:, 2]
            if aim is not None:
                w, p_aim = aim.sample_direction(oo[i], u_aim[rows][i])
                dd[i] = w
                ff[i] *= _ratio(np.maximum(dot(w, nrm), 0.0) / np.pi, p_aim)[:, None]
        o[rows], d[rows], flux[rows], epdf[rows], ecos[rows] = oo, dd, ff, pp, cc

    rows = np.nonzero(kind == KIND_TRIANGLE)[0]
    if len(rows):
        tri = index[rows]
        b1, b2 = uniform_triangle(u[rows, 1:3])
        v = lights.accel.vertices[tri].astype(np.float64)
        o[rows] = (1.0 - b1 - b2)[:, None] * v[:, 0] + b1[:, None] * v[:, 1] + b2[:, None] * v[:, 2]
        side = np.where(u[rows, 3] < 0.5, 1.0, -1.0)
        normal, area = lights.accel.frames_of(tri)
        nrm = normal * side[:, None]
        t, s = orthonormal_basis(nrm)
        u2 = np.stack([np.where(side > 0, 2 * u[rows, 3], 2 * u[rows, 3] - 1), u[rows, 4]], axis=1)
        local = cosine_hemisphere(np.clip(u2, 0, 1 - 1e-12))
        d[rows] = to_world(local, t, s, nrm)
        flux[rows] = lights.emission_of(tri) * (2.0 * np.pi * area)[:, None]
        epdf[rows] = local[:, 2] / (2.0 * np.pi * np.maximum(area, 1e-300))
        ecos[rows] = local[:, 2]
        if aim is not None:
            # Both sides emit: the own density is |cos| / (2 pi), on whichever side w leaves.
            w, p_aim = aim.sample_direction(o[rows], u_aim[rows])
            d[rows] = w
            flux[rows] *= _ratio(np.abs(dot(w, nrm)) / (2.0 * np.pi), p_aim)[:, None]
        o[rows] = lights.accel.spawn(o[rows], nrm, d[rows])

    rows = np.nonzero(kind == KIND_WORLD)[0]
    if len(rows):
        env = getattr(lights, "env", None)
        if env is None:
            wdir = uniform_sphere(u[rows, 1:3])          # where the light comes from
            pw = np.full(len(rows), 1.0 / (4.0 * np.pi))
        else:                                            # an HDR map: by its distribution
            wdir, pw = env.sample(u[rows, 1:3])
        t, s = orthonormal_basis(wdir)
        disk = concentric_disk(u[rows, 3:5]) * R
        o[rows] = centre + wdir * R + disk[:, 0:1] * t + disk[:, 1:2] * s
        d[rows] = -wdir
        L_w = lights.world if env is None else env.eval(wdir)
        flux[rows] = L_w * (np.pi * R * R / np.maximum(pw, 1e-300))[:, None]
        epdf[rows] = pw / (np.pi * R * R)
        if aim is not None:
            o[rows], factor = _aim_disc(aim, wdir, centre, R, u_aim[rows])
            flux[rows] *= factor[:, None]
    flux /= (sel * n_total)[:, None]
    hidden = (lights.emitter_hidden(emitter).astype(np.uint8) if lights.hides_any else None,) if with_hidden else ()
    if with_infinite:
        infinite = kind == KIND_WORLD
        lamp_rows = np.nonzero(kind == KIND_LAMP)[0]
        infinite[lamp_rows] = lt.kind[index[lamp_rows]] == LIGHT_SUN
        hidden = hidden + (infinite,)
    if not with_pdfs:
        return (o, d, flux) + hidden
    lamp = kind == KIND_LAMP
    delta = np.zeros(n, bool)
    delta[lamp] = lights.lamp_delta[index[lamp]]
    finite = kind != KIND_WORLD
    finite[lamp] = lt.kind[index[lamp]] != LIGHT_SUN
    return (o, d, flux, EmissionPdfs(epdf * sel, ecos, delta, finite, emitter)) + hidden


def _emit_with_volumes(lights, volumes, n, rng, n_total, aim, with_hidden, with_infinite):
    """emit over the light set and the emitting media: each photon picks the media with
    probability share = Phi_media / (Phi_lights + Phi_media), so a light-set photon's flux is
    emit's divided by 1 - share and a medium photon's is VolumeEmitters.sample's (aimed
    caustic photons: the media's are not aimed, their uniform directions keep their flux)."""
    share = volumes.total_power / (lights.total_power + volumes.total_power)
    n_volume = int(np.count_nonzero(rng.random(n) < share))
    lit = emit(lights, n - n_volume, rng, n_total=n_total, aim=aim, with_hidden=with_hidden,
               with_infinite=with_infinite)
    o, d, flux = volumes.sample(n_volume, rng, share, n_total)
    parts = [np.concatenate([lit[0], o]), np.concatenate([lit[1], d]),
             np.concatenate([lit[2] / max(1.0 - share, 1e-300), flux])]
    extra = lit[3:]
    if with_hidden:
        hidden = extra[0]
        parts.append(None if hidden is None else np.concatenate([hidden, np.zeros(n_volume, np.uint8)]))
    if with_infinite:
        parts.append(np.concatenate([extra[-1], np.zeros(n_volume, bool)]))
    parts.append(np.arange(n) >= n - n_volume)       # the media's photons come last
    return tuple(parts)


def _ratio(p_own, p_aim):
    """Importance weight p_emission / p_aimed of an aimed photon (0 where p_aimed is 0)."""
    return np.where(p_aim > 0.0, p_own / np.where(p_aim > 0.0, p_aim, 1.0), 0.0)


def _aim_disc(aim, wdir, centre, R, u):
    """Origins on the emission disc (radius R, uniform density 1 / (pi R^2)) of a light at
    infinity drawn inside the targets' projections; returns origins and p_own / p_aimed."""
    off, p_aim, t, s = aim.sample_disc_offset(wdir, centre, u)
    on_disc = np.sum(off * off, axis=1) <= R * R
    origin = centre + wdir * R + off[:, 0:1] * t + off[:, 1:2] * s
    return origin, _ratio(on_disc / (np.pi * R * R), p_aim)


# -- compact records -----------------------------------------------------------------------------

def encode_direction(w: np.ndarray) -> np.ndarray:
    """Two bytes per direction: theta and phi quantised to 256 steps (Jensen's encoding)."""
    theta = np.arccos(np.clip(w[:, 2], -1.0, 1.0))
    phi = np.arctan2(w[:, 1], w[:, 0]) % (2.0 * np.pi)
    out = np.empty((len(w), 2), np.uint8)
    out[:, 0] = np.minimum(theta * (256.0 / np.pi), 255).astype(np.uint8)
    out[:, 1] = np.minimum(phi * (256.0 / (2.0 * np.pi)), 255).astype(np.uint8)
    return out


# Jensen's tables: sin and cos of the 256 theta and phi bin centres (float32, as decoded).
_BIN = np.arange(256, dtype=np.float32) + np.float32(0.5)
_THETA, _PHI = _BIN * np.float32(np.pi / 256.0), _BIN * np.float32(2.0 * np.pi / 256.0)
DIRECTION_TABLES = (np.sin(_THETA), np.cos(_THETA), np.sin(_PHI), np.cos(_PHI))


@kernel
def decode_directions(code, idx, sin_theta, cos_theta, sin_phi, cos_phi, out):
    """Unit directions (float32) of records idx[i] from their 2-byte codes."""
    for i in range(len(idx)):
        t, p = code[idx[i], 0], code[idx[i], 1]
        out[i, 0] = sin_theta[t] * cos_phi[p]
        out[i, 1] = sin_theta[t] * sin_phi[p]
        out[i, 2] = cos_theta[t]


@kernel
def decode_fluxes(code, idx, out):
    """RGB (float32) of records idx[i] from their shared-exponent codes (encode_rgbe)."""
    for i in range(len(idx)):
        e = np.int64(code[idx[i], 3])
        f = math.ldexp(1.0, e - (128 + 8)) if e > 0 else 0.0
        for c in range(3):
            out[i, c] = (np.float64(code[idx[i], c]) + 0.5) * f


def decode_direction(code: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray:
    """Directions of codes (rows ``idx``, else all), (len, 3) float32."""
    idx = np.arange(len(code), dtype=np.int64) if idx is None else np.ascontiguousarray(idx, np.int64)
    out = np.empty((len(idx), 3), np.float32)
    decode_directions(code, idx, *DIRECTION_TABLES, out)
    return out


def encode_rgbe(rgb: np.ndarray) -> np.ndarray:
    """Ward's shared-exponent RGBE: four bytes of flux per photon."""
    m = np.max(rgb, axis=1)
    out = np.zeros((len(rgb), 4), np.uint8)
    ok = m > 1e-38
    mant, expo = np.frexp(np.where(ok, m, 1.0))
    scale = np.where(ok, mant * 256.0 / np.where(ok, m, 1.0), 0.0)
    out[:, :3] = np.clip(rgb * scale[:, None], 0, 255).astype(np.uint8)
    out[:, 3] = np.where(ok, np.clip(expo + 128, 0, 255), 0).astype(np.uint8)
    return out


def decode_rgbe(code: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray:
    """Flux of codes (rows ``idx``, else all), (len, 3) float32."""
    idx = np.arange(len(code), dtype=np.int64) if idx is None else np.ascontiguousarray(idx, np.int64)
    out = np.empty((len(idx), 3), np.float32)
    decode_fluxes(code, idx, out)
    return out


def warm_up() -> None:
    """Compile (or load) the record decoders on a one-row call (core.render)."""
    decode_direction(np.zeros((1, 2), np.uint8))
    decode_rgbe(np.zeros((1, 4), np.uint8))
    records = np.zeros(1, PHOTON_RECORD)
    decode_direction(records["direction"])
    decode_rgbe(records["flux"])
    volume_estimates(np.zeros((1, 1)), np.zeros((1, 1), np.int64), np.ones(1), records["direction"],
                     records["flux"], *DIRECTION_TABLES, np.ones((1, 3)), np.zeros(1), 1, np.zeros((1, 3)), np.zeros(1))


# The position is the kd-tree's (PhotonMap).
PHOTON_RECORD = np.dtype([("direction", np.uint8, 2), ("flux", np.uint8, 4)])


# -- tracing -----------------------------------------------------------------------------------

@dataclass
class PhotonBatch:
    """Stored photons in float form (positions, incoming directions, flux, surface normals)."""
    position: np.ndarray
    incoming: np.ndarray   # unit direction towards where the photon came from
    flux: np.ndarray
    normal: np.ndarray     # geometric normal at the hit (for the precomputed radiance)
    material: np.ndarray
    uv: np.ndarray | None = None   # texture coordinates, kept only when the scene has textures
    # HIDE_* bits (uint8) of photons stored at their first hit by a lamp that hides some ray
    # types (0 for the others); None when no stored photon has any.
    hidden: np.ndarray | None = None

    @classmethod
    def concat(cls, parts):
        if not parts:
            z = np.zeros((0, 3), np.float32)
            return cls(z, z, z, z, np.zeros(0, np.int32))
        uv = None if any(p.uv is None for p in parts) else np.concatenate([p.uv for p in parts])
        hidden = None
        if any(p.hidden is not None for p in parts):
            hidden = np.concatenate([np.zeros(len(p), np.uint8) if p.hidden is None else p.hidden for p in parts])
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                     ("position", "incoming", "flux", "normal", "material")), uv, hidden)

    def __len__(self):
        return len(self.position)

    def subset(self, keep) -> "PhotonBatch":
        return PhotonBatch(*(getattr(self, f)[keep] for f in ("position", "incoming", "flux", "normal", "material")),
                           None if self.uv is None else self.uv[keep],
                           None if self.hidden is None else self.hidden[keep])


@dataclass
class VolumeBatch:
    """Volume photons in float form (module docstring): where each scattered in a medium,
    the unit direction towards where it came from, the stored flux Phi' / sigma_s, how many
    times it scattered before (surface or medium; uint8, saturating) and whether there was
    at least one scattering before and every one was specular (L S+ V)."""
    position: np.ndarray
    incoming: np.ndarray
    flux: np.ndarray
    bounces: np.ndarray
    specular: np.ndarray

    FIELDS = ("position", "incoming", "flux", "bounces", "specular")

    @classmethod
    def concat(cls, parts):
        if not parts:
            z = np.zeros((0, 3), np.float32)
            return cls(z, z, z, np.zeros(0, np.uint8), np.zeros(0, bool))
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in cls.FIELDS))

    def __len__(self):
        return len(self.position)

    def subset(self, keep) -> "VolumeBatch":
        return VolumeBatch(*(getattr(self, f)[keep] for f in self.FIELDS))


def trace_photons(ctx, o, d, flux, rng, max_depth: int, caustic_only: bool = False, on_bounce=None,
                  skip_direct: bool = False, hidden=None, flag_caustic: bool = False, volume=None, infinite=None,
                  emitted_in_volume=None):
    """Trace a batch of photons.  Returns (global photons, caustic photons) as PhotonBatch;
    with ``flag_caustic`` the second is instead a bool per global photon, True for the L S+ D
    ones (those the caustic batch would copy apart: the lighting passes' Caustics).
    With ``caustic_only`` paths end at their first non-delta hit and only LS+D photons are
    kept (the caustic map's dedicated photons).  ``skip_direct`` stores nothing at the
    first hit (progressive photon mapping samples direct light at its visible points).
    ``hidden`` (HIDE_* bits per photon, from emit ``with_hidden``; None: every ray type sees
    every lamp) applies the lamps' ray visibility at the first hit (module docstring).
    In scenes with media (module docstring) photons fly through them; ``volume`` (a list)
    receives the VolumeBatch of the photons that scattered in a medium (with
    ``caustic_only``: the L S+ V ones, whose paths end there), and ``infinite`` (emit's
    ``with_infinite``) marks the photons of emitters at infinity, dropped in world fog.
    ``emitted_in_volume`` (emit's last output with ``volumes``) marks photons that start in
    an emitting medium: no light sample reaches such an emitter, so their first interaction
    is stored even with ``skip_direct`` and counts as having scattered once (the volume
    maps' "direct" photons are those light sampling stands in for)."""
    assert not (flag_caustic and caustic_only)
    mats = ctx.scene.materials
    accel = ctx.accel
    media = ctx.media
    global_parts, caustic_parts = [], []
    n = len(o)
    specular_so_far = np.zeros(n, bool)   # at least one bounce and every bounce specular
    tmax = np.full(n, np.inf)
    if media is not None:
        if infinite is not None and media.world_medium >= 0 and np.any(infinite):
            keep = np.nonzero(~np.asarray(infinite, bool))[0]
            o, d, flux, specular_so_far, tmax = o[keep], d[keep], flux[keep], specular_so_far[keep], tmax[keep]
            hidden = None if hidden is None else np.asarray(hidden)[keep]
            emitted_in_volume = None if emitted_in_volume is None else np.asarray(emitted_in_volume)[keep]
        stack = media.stacks_at(o)
        bounces = np.zeros(len(o), np.int64)     # scatterings so far, surface or medium
        if emitted_in_volume is not None:
            bounces[emitted_in_volume] = 1
        no_emission = np.zeros((1, 3))           # photons gather no volume emission
    for depth in range(max_depth + 1):
        if len(o) == 0:
            break
        if on_bounce is not None:
            on_bounce()
        hits = accel.intersect(o, d, tmax)
        medium_next = None
        if media is not None:
            # Distance sampling (core.media): flux becomes the flux arriving at the next
            # vertex; flux_out (leaving the last one) is what Russian roulette compares with.
            flux_out = flux
            prop = media.propagate(o, d, tmax, hits, stack, flux, np.zeros(len(o), np.int64), no_emission, rng)
            hits, flux = prop.hits, prop.beta
            scat = np.nonzero(prop.scattered)[0]
            if len(scat):
                medium_next = _scatter_in_medium(media, scat, o, d, hits.t, flux, flux_out, prop.phase_g, stack,
                                                 bounces, specular_so_far, rng, depth, max_depth, caustic_only,
                                                 skip_direct, volume, emitted_in_volume)
        h = np.nonzero(hits.hit)[0]
        if len(h) == 0 and medium_next is None:
            break
        if len(h):
            surface_next = _scatter_on_surface(ctx, mats, accel, h, hits, o, d, flux, specular_so_far, depth,
                                               max_depth, hidden, caustic_only, skip_direct, flag_caustic,
                                               global_parts, caustic_parts, rng,
                                               None if media is None else (flux_out, stack, bounces),
                                               emitted_in_volume)
        else:
            surface_next = None
        parts = [x for x in (surface_next, medium_next) if x is not None and len(x[0])]
        if not parts:
            break
        o, d, flux, specular_so_far = (np.concatenate([x[i] for x in parts]) for i in range(4))
        if media is not None:
            stack = np.concatenate([x[4] for x in parts])
            bounces = np.concatenate([x[5] for x in parts])
        tmax = np.full(len(o), np.inf)
    if flag_caustic:
        return PhotonBatch.concat(global_parts), np.concatenate(caustic_parts) if caustic_parts else np.zeros(0, bool)
    return PhotonBatch.concat(global_parts), PhotonBatch.concat(caustic_parts)


def _scatter_in_medium(media, scat, o, d, t, flux, flux_out, phase_g, stack, bounces, specular_so_far, rng, depth,
                       max_depth, caustic_only, skip_direct, volume, emitted_in_volume=None):
    """Photons ``scat`` scattered in a medium at distance t: store them as volume photons
    (module docstring), then Russian roulette by the photon rule against the flux that left
    the last vertex, and a Henyey-Greenstein direction (f / pdf = 1, flux unchanged).  Returns
    the survivors (origin, direction, flux, specular so far, stack, bounces), or None."""
    x = o[scat] + d[scat] * t[scat, None]
    store = specular_so_far[scat] if caustic_only else np.ones(len(scat), bool)
    if skip_direct and depth == 0:
        store = np.zeros(len(scat), bool) if emitted_in_volume is None else store & emitted_in_volume[scat]
    if volume is not None and np.any(store):
        rows = scat[store].astype(np.int64)
        stored = np.empty((len(rows), 3))
        MK.fluence_flux(rows, stack, *media._table(), np.ascontiguousarray(flux), stored)
        volume.append(VolumeBatch(x[store].astype(np.float32), (-d[rows]).astype(np.float32),
                                  stored.astype(np.float32), np.minimum(bounces[rows], 255).astype(np.uint8),
                                  specular_so_far[rows].copy()))
    if caustic_only or depth == max_depth:
        return None
    beta = np.array(flux[scat], np.float64, order="C")
    alive = np.ones(len(scat), np.bool_)
    PK.russian_roulette(beta, rng.random(len(scat)), np.ascontiguousarray(flux_out[scat], np.float64), True, alive)
    a = np.nonzero(alive & np.all(np.isfinite(beta), axis=1))[0]
    if len(a) == 0:
        return None
    rows = scat[a]
    wi, pdf = np.empty((len(a), 3)), np.empty(len(a))
    MK.sample_phase(np.ascontiguousarray(d[rows]), np.ascontiguousarray(phase_g[rows]), rng.random((len(a), 2)), wi,
                    pdf)
    return x[a], wi, beta[a], np.zeros(len(a), bool), stack[rows], bounces[rows] + 1


def _scatter_on_surface(ctx, mats, accel, h, hits, o, d, flux, specular_so_far, depth, max_depth, hidden,
                        caustic_only, skip_direct, flag_caustic, global_parts, caustic_parts, rng, medium,
                        emitted_in_volume=None):
    """Photons ``h`` reached a surface: store them where the BSDF is not delta, then the
    adjoint BSDF bounce with Russian roulette (core.path_kernels.continue_photons).  With
    ``medium`` (flux leaving the last vertex, stacks, bounces; scenes with media) the
    roulette compares with the flux that left the last vertex, so the attenuation on the
    way counts, and the stacks cross the surface where the photon passes through it.
    Returns the survivors (origin, direction, flux, specular so far[, stack, bounces]), or None."""
    flux_arrived = flux[h]
    d, specular_so_far = d[h], specular_so_far[h]
    flux = flux_arrived
    # The lamp's bits matter up to the first hit only, and only for photons with some.
    first_hidden = None
    if depth == 0 and hidden is not None:
        first_hidden = np.asarray(hidden)[h]
        if not np.any(first_hidden):
            first_hidden = None
    prim = hits.prim[h]
    p, ng, ns, mat, uv = ctx.surface(prim, hits.u[h], hits.v[h], with_uv=True)
    wo = -d
    bsdf = BSDF(mats, mat, wo, ng, ns, uv)
    # Rough glass is passed through like a specular surface (BSDF.rough_glass_only):
    # nothing stored on it, and a path through it can still be a caustic.
    through = bsdf.rough_glass_only
    store = ~bsdf.delta_only & ~through
    if skip_direct and depth == 0:
        # Light sampling at the visible points stands in for the first hits, except those of
        # photons from emitting media, which no light sample reaches.
        store = np.zeros_like(store) if emitted_in_volume is None else store & emitted_in_volume[h]
    if np.any(store):
        # The normal is kept facing the side the photon arrived from, so the two sides
        # of a thin surface keep separate radiance.
        batch = PhotonBatch(p[store].astype(np.float32), wo[store].astype(np.float32),
                            flux[store].astype(np.float32), bsdf.ng[store].astype(np.float32),
                            mat[store].astype(np.int32),
                            uv[store].astype(np.float32) if mats.textures else None,
                            None if first_hidden is None else first_hidden[store].astype(np.uint8))
        if not caustic_only:
            global_parts.append(batch)
        c = specular_so_far[store]
        if flag_caustic:
            caustic_parts.append(c)
        elif np.any(c):
            caustic_parts.append(batch.subset(c))
    if depth == max_depth:
        return None
    # Photons whose lobe choice picks a subsurface lobe random-walk inside the mesh and leave
    # from their exits (core.subsurface); caustic-only paths end at the first non-delta hit.
    walks = not caustic_only and subsurface.has_subsurface(mats) and subsurface.available()
    if walks:
        bsdf, q_subsurface, entry_weight = subsurface.split(bsdf, mats)
    u_bsdf = rng.random((len(h), 3))
    wi, weight, _, delta = bsdf.sample(u_bsdf, IMPORTANCE)
    entering = subsurface.entering(q_subsurface, u_bsdf[:, 0]) if walks else np.zeros(0, np.int64)
    weight[entering] = 0.0          # they go on from their exits (below)
    if first_hidden is not None:
        # The first bounce's lobe decides whether a lamp hiding its ray type lights on.
        r = np.nonzero(first_hidden)[0]
        weight[r] = weight[r] * visible_share(bsdf.view(r), wi[r], delta[r], first_hidden[r], IMPORTANCE)
    flux_in = flux
    if medium is not None:
        # flux_in leaving the last vertex and weight times the attenuation since: the same
        # new flux, the roulette's q by the photon rule over the whole step.
        flux_out = medium[0][h]
        ok = flux_out > 0.0
        weight = weight * np.where(ok, flux_arrived / np.where(ok, flux_out, 1.0), 0.0)
        flux_in = np.ascontiguousarray(flux_out, np.float64)
    u_rr = rng.random(len(h))
    flux = np.empty((len(h), 3))
    keep = np.empty(len(h), np.int64)
    o = np.empty((len(h), 3))
    next_specular = np.empty(len(h), bool)
    alive = PK.continue_photons(flux_in, weight, wi, delta, through, *bsdf.parameter_rows(), p, ng,
                                specular_so_far, depth == 0, caustic_only, u_rr, accel.rel_offset,
                                accel.offset_floor, keep, flux, o, next_specular)
    k = keep[:alive]
    out = (o[:alive], wi[k], flux[:alive], next_specular[:alive])
    if medium is not None:
        stack = medium[1][h][k]
        ctx.media.cross_bounces(stack, np.arange(alive), mat[k], ng[k], wo[k], wi[k])
        out = out + (stack, medium[2][h][k] + 1)
    if len(entering) == 0:
        return out
    walked = _walk_out(ctx, bsdf.view(entering), p[entering], flux_arrived[entering] * entry_weight[entering],
                       flux_in[entering], None if first_hidden is None else first_hidden[entering], rng)
    if walked is None:
        return out
    x_rows, x_out = walked
    if medium is not None:
        # The exit's stack is the entry's: the photon is outside again.
        x_out = x_out + (medium[1][h][entering[x_rows]], medium[2][h][entering[x_rows]] + 1)
    return tuple(np.concatenate([a, b]) for a, b in zip(out, x_out))


def _walk_out(ctx, bsdf, p, beta, flux_before, first_hidden, rng):
    """Random walks of photons entering a subsurface material at p (``bsdf`` the entry's rows,
    ``beta`` the flux times the entry's weight): each leaves from its exit along a cosine
    direction (the white Lambert exit, core.subsurface.exit_bsdf, sampled as the adjoint),
    with Russian roulette by the photon rule against ``flux_before``, the flux that left the
    last vertex.  A first bounce from a lamp hidden from diffuse rays ends there (the walk
    is a Diffuse bounce, as in Cycles).  Returns (the rows that go on, (origin, direction,
    flux, specular so far)) or None."""
    accel = ctx.accel
    exits = subsurface.walk(accel, ctx.scene.materials, bsdf, p, beta, rng)
    left, px, exit_bsdf, x_flux = exits
    if first_hidden is not None and len(left):
        seen = np.nonzero((first_hidden[left] & HIDE_DIFFUSE) == 0)[0]
        left, px, exit_bsdf, x_flux = left[seen], px[seen], exit_bsdf.view(seen), x_flux[seen]
    if len(left) == 0:
        return None
    wi, weight, _, delta = exit_bsdf.sample(rng.random((len(left), 3)), IMPORTANCE)
    before = np.ascontiguousarray(flux_before[left], np.float64)
    ok = before > 0.0
    weight = weight * np.where(ok, x_flux / np.where(ok, before, 1.0), 0.0)
    m = len(left)
    flux, keep, o = np.empty((m, 3)), np.empty(m, np.int64), np.empty((m, 3))
    next_specular = np.empty(m, bool)
    alive = PK.continue_photons(before, weight, wi, delta, np.zeros(m, bool), *exit_bsdf.parameter_rows(), px,
                                exit_bsdf.ng, np.zeros(m, bool), False, False, rng.random(m), accel.rel_offset,
                                accel.offset_floor, keep, flux, o, next_specular)
    k = keep[:alive]
    return left[k], (o[:alive], wi[k], flux[:alive], next_specular[:alive])


# -- the map -----------------------------------------------------------------------------------

def build_tree(points, poll=None, leafsize: int = 16, interval: float = 0.05):
    """A balanced cKDTree (median splits: Jensen's balanced kd-tree) over ``points``.  With
    ``poll`` (the caller's stop check, which raises to cancel) the build runs in a worker
    thread -- scipy releases the GIL while it builds -- and ``poll`` is called every
    ``interval`` seconds, so a stop is honoured while a 1e7-photon tree (~13 s here) is
    being built; the abandoned build finishes in the background and is dropped."""
    def build():
        return cKDTree(points, leafsize=leafsize, balanced_tree=True, compact_nodes=True)

    if poll is None:
        return build()
    result = {}
    worker = threading.Thread(target=lambda: result.setdefault("tree", build()), daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(interval)
        poll()
    if "tree" not in result:          # the build raised (e.g. out of memory): say so here
        return build()
    return result["tree"]


class PhotonMap:
    """Photons in compact records plus a balanced kd-tree over their positions.

    ``records`` hold what the lecture's record holds besides the position (2-byte
    direction, 4-byte RGBE flux: 6 bytes per photon); the positions are the kd-tree's own
    float64 copy (scipy's cKDTree keeps one whatever it is given), so they are not held
    twice.  Lookups decode the records of the photons they find."""

    def __init__(self, batch: PhotonBatch, leafsize: int = 16, poll=None):
        self.count = len(batch)
        self.records = np.empty(self.count, PHOTON_RECORD)
        self.records["direction"] = encode_direction(batch.incoming)
        self.records["flux"] = encode_rgbe(batch.flux)
        # Direct photons' lamp visibility bits beside the record (a byte, only when some
        # stored photon has any; see the module docstring).
        hidden = batch.hidden
        self.hidden = hidden if hidden is not None and len(hidden) == self.count and np.any(hidden) else None
        # balanced_tree: median splits (Jensen's balanced kd-tree).
        self.tree = build_tree(batch.position, poll, leafsize=leafsize) if self.count else None

    @property
    def bytes_per_photon(self) -> float:
        """What the map holds per photon: the records, the hidden-ray bits where kept, and
        the kd-tree's positions and index (its node array, ~1/leafsize of that, aside)."""
        held = self.records.nbytes + (self.hidden.nbytes if self.hidden is not None else 0)
        if self.tree is not None:
            held += self.tree.data.nbytes + self.tree.indices.nbytes
        return held / max(self.count, 1)

    def incoming_at(self, idx: np.ndarray) -> np.ndarray:
        """Unit directions (idx.shape + (3,), float32) towards where photons idx came from."""
        return decode_direction(self.records["direction"], idx.reshape(-1)).reshape(idx.shape + (3,))

    def flux_at(self, idx: np.ndarray) -> np.ndarray:
        """The flux (idx.shape + (3,), float32) of photons idx."""
        return decode_rgbe(self.records["flux"], idx.reshape(-1)).reshape(idx.shape + (3,))

    def query(self, x: np.ndarray, k: int, r_max: float, workers: int = 2):
        """k nearest photons within r_max: (distances (Q,k), indices (Q,k), missing = count)."""
        k = max(1, min(k, self.count))
        dist, idx = self.tree.query(x, k=k, distance_upper_bound=r_max, workers=workers)
        if k == 1:
            dist, idx = dist[:, None], idx[:, None]
        return dist, idx

    def radiance(self, bsdf: BSDF, x: np.ndarray, k: int, r_max: float, min_photons: int,
                 cone_filter: float = 0.0, chunk: int = 1 << 14, lobes: bool = False) -> np.ndarray:
        """L(x, wo) = sum_p f(x, wo, w_p) Phi_p / (pi r^2) over the k nearest photons within
        r_max that arrive from the front of the surface; r is the k-th distance (r_max when
        fewer were found).  Fewer than ``min_photons`` gives 0.  ``cone_filter`` = kc > 0
        applies Jensen's cone filter w = 1 - d / (kc r), normalised by 1 - 2 / (3 kc).
        With ``lobes`` (q, 3, 3): L split into what the diffuse, glossy and transmission
        lobes reflect of each photon (core.path_categories.lobe_split, the lighting passes)."""
        q = len(x)
        out = np.zeros((q, 3, 3) if lobes else (q, 3))
        if self.count == 0 or q == 0:
            return out
        for lo in range(0, q, chunk):
            hi = min(lo + chunk, q)
            dist, idx = self.query(x[lo:hi], k, r_max)
            found = np.isfinite(dist)
            nfound = found.sum(axis=1)
            r = np.where(nfound >= dist.shape[1], dist[:, -1], r_max)
            # With k photons found, r is the k-th distance: that photon sits on the disc's
            # rim and the open disc holds k - 1, so it is left out.  (Keeping it makes the
            # Poisson-density estimate E[k / (pi r_k^2)] = density * k / (k - 1), a +2%
            # bias at k = 50 measured on the Cornell box.)
            full = nfound >= dist.shape[1]
            if dist.shape[1] > 1:
                found[:, -1] &= ~full
            safe_idx = np.where(found, idx, 0)
            kk = dist.shape[1]
            w_in = self.incoming_at(safe_idx).reshape(-1, 3).astype(np.float64)
            sub = bsdf.view(np.repeat(np.arange(lo, hi), kk))
            if self.hidden is None:
                f, _ = sub.eval(w_in)
            else:
                # A direct photon from a lamp hiding some ray types lights through the other
                # lobes only, classified by the bounce it makes here towards wo.
                f, _ = sub.eval(w_in, RADIANCE.hiding(self.hidden[safe_idx].reshape(-1)))
            split = lobe_split(sub, w_in) if lobes else None
            f = f * sub.density_cos_ratio(w_in)[:, None]
            # Photons from behind the surface count only where light passes through it
            # diffusely (Translucent); elsewhere the BSDF is 0 there anyway, but they would
            # count towards min_photons.
            front = (dot(w_in, sub.ng) > 0.0) | (sub.w_translucent > 0.0)
            weight = found.reshape(-1) & front
            if cone_filter > 0:
                kc = cone_filter
                wcone = 1.0 - dist / (kc * r[:, None])
                weight = weight * np.clip(np.where(found, wcone, 0.0), 0.0, 1.0).reshape(-1) / (1.0 - 2.0 / (3.0 * kc))
            contrib = f * self.flux_at(safe_idx).reshape(-1, 3) * weight[:, None]
            if lobes:
                total = (split * contrib[:, None, :]).reshape(hi - lo, kk, 3, 3).sum(axis=1)
            else:
                total = contrib.reshape(hi - lo, kk, 3).sum(axis=1)
            area = np.pi * np.maximum(r, np.finfo(np.float32).eps * np.abs(x[lo:hi]).max(axis=1) + 1e-150) ** 2  # float32 positions: no finer radius
            enough = (found & front.reshape(hi - lo, kk)).sum(axis=1) >= min_photons
            shape = (-1,) + (1,) * (total.ndim - 1)
            out[lo:hi] = np.where(enough.reshape(shape), total / area.reshape(shape), 0.0)
        return out


@kernel
def volume_estimates(dist, idx, r, direction_code, flux_code, sin_theta, cos_theta, sin_phi, cos_phi, d, g,
                     min_photons, out, radius_out):
    """Jensen and Christensen's volume radiance estimate (module docstring) at query q from
    its k nearest photons (dist ascending, inf: none; idx their records): r[q] is the
    search radius, replaced by the k-th distance when all k were found (that photon, on the
    sphere's rim, is then left out, as in PhotonMap.radiance); out[q] = sum of
    p_HG(g[q], mu) Phi'_p / ((4/3) pi r^3), mu the cosine between the direction towards the
    photon's origin and the query ray's propagation direction d[q] (core.media_kernels'
    convention), 0 with fewer than min_photons; radius_out[q] the radius used (0: none)."""
    k = dist.shape[1]
    for q in range(dist.shape[0]):
        out[q, 0] = out[q, 1] = out[q, 2] = 0.0
        radius_out[q] = 0.0
        found = 0
        for j in range(k):
            if math.isfinite(dist[q, j]):
                found += 1
        full = found >= k
        radius = dist[q, k - 1] if full else r[q]
        use = found - 1 if (full and k > 1) else found
        if use < min_photons or use <= 0:
            continue
        s0 = s1 = s2 = 0.0
        for j in range(use):
            i = idx[q, j]
            t, p = direction_code[i, 0], direction_code[i, 1]
            w0 = sin_theta[t] * cos_phi[p]
            w1 = sin_theta[t] * sin_phi[p]
            w2 = cos_theta[t]
            f = hg_pdf(g[q], w0 * d[q, 0] + w1 * d[q, 1] + w2 * d[q, 2])
            e = np.int64(flux_code[i, 3])
            scale = f * math.ldexp(1.0, e - (128 + 8)) if e > 0 else 0.0
            s0 += (np.float64(flux_code[i, 0]) + 0.5) * scale
            s1 += (np.float64(flux_code[i, 1]) + 0.5) * scale
            s2 += (np.float64(flux_code[i, 2]) + 0.5) * scale
        volume = 4.0 / 3.0 * math.pi * radius * radius * radius
        if volume > 0.0 and math.isfinite(volume):
            out[q, 0], out[q, 1], out[q, 2] = s0 / volume, s1 / volume, s2 / volume
            radius_out[q] = radius


# Rays per volume estimate that measure the share of its sphere open around the query point
# (open_sphere_fraction): a spherical Fibonacci set, turned at random per point.
OPEN_SPHERE_RAYS = 16
_FIBONACCI = np.array([(math.sqrt(1.0 - z * z) * math.cos(2.399963229728653 * i),
                        math.sqrt(1.0 - z * z) * math.sin(2.399963229728653 * i), z)
                       for i, z in enumerate(1.0 - (2.0 * np.arange(OPEN_SPHERE_RAYS) + 1.0) / OPEN_SPHERE_RAYS)])
# The smallest share a point in a medium keeps of its sphere (a cube's corner keeps 1/8).
MIN_OPEN_FRACTION = 1.0 / 16.0


def open_sphere_fraction(accel, x, radius, rng) -> np.ndarray:
    """The share of the spheres (centres x in a medium, radii ``radius``) that no surface
    cuts off from the centre: mean over OPEN_SPHERE_RAYS directions (a Fibonacci set in a
    random orientation per point) of (t / r)^3, t the distance to the first surface within r.
    A volume estimate divides by this share of (4/3) pi r^3: near a wall, the floor or a
    medium's boundary the photons fill only the part of the sphere on the medium's side
    (the boundary bias of Jensen and Christensen's estimate)."""
    n = len(x)
    if n == 0:
        return np.ones(0)
    # Uniformly random rotations from unit quaternions (Shoemake 1992).
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    a, b, c, e = q.T
    rot = np.stack([np.stack([1 - 2 * (c * c + e * e), 2 * (b * c - a * e), 2 * (b * e + a * c)], axis=1),
                    np.stack([2 * (b * c + a * e), 1 - 2 * (b * b + e * e), 2 * (c * e - a * b)], axis=1),
                    np.stack([2 * (b * e - a * c), 2 * (c * e + a * b), 1 - 2 * (b * b + c * c)], axis=1)], axis=1)
    dirs = np.einsum("nij,mj->nmi", rot, _FIBONACCI).reshape(-1, 3)
    r = np.repeat(np.asarray(radius, np.float64), OPEN_SPHERE_RAYS)
    hits = accel.intersect(np.repeat(np.asarray(x, np.float64), OPEN_SPHERE_RAYS, axis=0), dirs, r)
    t = np.minimum(np.where(hits.hit, hits.t, r), r) / np.where(r > 0, r, 1.0)
    return np.maximum((t ** 3).reshape(n, OPEN_SPHERE_RAYS).mean(axis=1), MIN_OPEN_FRACTION)


class VolumeMap:
    """Volume photons (VolumeBatch) in the surface map's compact records (2-byte direction,
    4-byte RGBE of the stored Phi' / sigma_s) plus a balanced kd-tree over their positions."""

    def __init__(self, batch: VolumeBatch, leafsize: int = 16, poll=None):
        self.count = len(batch)
        self.records = np.empty(self.count, PHOTON_RECORD)
        self.records["direction"] = encode_direction(batch.incoming)
        self.records["flux"] = encode_rgbe(batch.flux)
        self.tree = build_tree(batch.position, poll, leafsize=leafsize) if self.count else None

    @property
    def bytes_per_photon(self) -> float:
        held = self.records.nbytes
        if self.tree is not None:
            held += self.tree.data.nbytes + self.tree.indices.nbytes
        return held / max(self.count, 1)

    def radiance(self, x, d, g, k: int, r_max: float, min_photons: int = 4, chunk: int = 1 << 14,
                 open_fraction=None) -> np.ndarray:
        """L_i(x, -d) = int p(d, w') L(x, w') dw' (module docstring) at points x in a medium
        reached along propagation directions d, phase anisotropy g: the k nearest volume
        photons within r_max.  ``open_fraction(x, r)``: the share of each sphere the medium
        fills (open_sphere_fraction), which the estimate's volume is scaled by."""
        q = len(x)
        out = np.zeros((q, 3))
        if self.count == 0 or q == 0:
            return out
        k = max(1, min(int(k), self.count))
        x = np.ascontiguousarray(x, np.float64)
        d = np.ascontiguousarray(d, np.float64)
        g = np.ascontiguousarray(np.broadcast_to(g, (q,)), np.float64)
        for lo in range(0, q, chunk):
            hi = min(lo + chunk, q)
            dist, idx = self.tree.query(x[lo:hi], k=k, distance_upper_bound=r_max, workers=2)
            if k == 1:
                dist, idx = dist[:, None], idx[:, None]
            idx = np.where(np.isfinite(dist), idx, 0).astype(np.int64)
            # float32 positions: no radius finer than their spacing.
            r = np.full(hi - lo, float(r_max))
            floor = np.finfo(np.float32).eps * np.abs(x[lo:hi]).max(axis=1) + 1e-100
            dist = np.where(np.isfinite(dist), np.maximum(dist, floor[:, None]), np.inf)
            used = np.empty(hi - lo)
            volume_estimates(np.ascontiguousarray(dist), idx, r, self.records["direction"], self.records["flux"],
                             *DIRECTION_TABLES, d[lo:hi], g[lo:hi], 4 if min_photons is None else int(min_photons),
                             out[lo:hi], used)
            rows = np.nonzero(used > 0.0)[0]
            if open_fraction is not None and len(rows):
                out[lo + rows] /= open_fraction(x[lo + rows], used[rows])[:, None]
        return out


class PrecomputedRadiance:
    """Christensen's (1999) speed-up: outgoing diffuse radiance precomputed at a subset of
    photon positions, in its own kd-tree; a final-gather ray then needs one nearest lookup.
    Every 8th photon (Christensen used every 4th): each value averages k ~ 50 photons over a
    disc whose radius is ~2.5x the spacing of every 8th photon, so the coarser subset keeps
    the lookups' neighbourhood below the estimate's own blur and halves the k-NN work."""

    def __init__(self, pmap: PhotonMap, batch: PhotonBatch, materials, k: int, r_max: float,
                 stride: int = 8, min_photons: int = 4, chunk: int = 1 << 14, poll=None):
        sel = np.arange(0, len(batch), stride)
        self.position = batch.position[sel]
        self.normal = batch.normal[sel].astype(np.float64)
        self.radiance = np.zeros((len(sel), 3), np.float32)
        # Each value's own estimate radius: a lookup farther away than that (a dark region
        # with no photons nearby) must not borrow a bright neighbour's value.
        self.coverage = np.zeros(len(sel), np.float32)
        self.tree = None
        if len(sel) == 0 or pmap.count == 0:
            return
        uv = None if batch.uv is None else batch.uv[sel]
        if pmap.hidden is None:
            albedo = self._diffuse_albedo(materials, batch.material[sel], uv).astype(np.float32)
        else:
            # Direct photons from lamps hidden from diffuse (glossy) rays light only the
            # glossy (diffuse) part: irradiance summed per part.
            albedo_d, albedo_g = (a.astype(np.float32) for a in self._albedo_parts(materials, batch.material[sel], uv))
            see_d = ((pmap.hidden & HIDE_DIFFUSE) == 0).astype(np.float32)
            see_g = ((pmap.hidden & HIDE_GLOSSY) == 0).astype(np.float32)
        normal32 = self.normal.astype(np.float32)
        for lo in range(0, len(sel), chunk):
            if poll is not None:
                poll()          # the caller's stop check (raises to cancel) between chunks
            hi = min(lo + chunk, len(sel))
            dist, idx = pmap.query(self.position[lo:hi], k, r_max)
            found = np.isfinite(dist)
            safe = np.where(found, idx, 0)
            # Irradiance from photons arriving on the front side of the stored surface.
            cosp = np.einsum("qkc,qc->qk", pmap.incoming_at(safe), normal32[lo:hi])
            r = np.where(found[:, -1], dist[:, -1], r_max).astype(np.float32)
            if dist.shape[1] > 1:   # the k-th photon lies on the rim (see PhotonMap.radiance)
                found[:, -1] = False
            use = found & (cosp > 0.0)
            area = (np.pi * np.maximum(r.astype(np.float64), np.finfo(np.float32).eps * np.abs(self.position[lo:hi]).max(axis=1) + 1e-19) ** 2)[:, None]
            enough = use.sum(axis=1) >= min_photons
            flux = pmap.flux_at(safe)
            if pmap.hidden is None:
                e = np.einsum("qkc,qk->qc", flux, use.astype(np.float32)) / area
                value = albedo[lo:hi] * e
            else:
                e_d = np.einsum("qkc,qk->qc", flux, use * see_d[safe]) / area
                e_g = np.einsum("qkc,qk->qc", flux, use * see_g[safe]) / area
                value = albedo_d[lo:hi] * e_d + albedo_g[lo:hi] * e_g
            self.radiance[lo:hi] = np.where(enough[:, None], value / np.pi, 0.0)
            self.coverage[lo:hi] = r
        self.tree = build_tree(self.position, poll)

    @staticmethod
    def _diffuse_albedo(materials, mat, uv=None):
        diffuse, glossy = PrecomputedRadiance._albedo_parts(materials, mat, uv)
        return diffuse + glossy

    @staticmethod
    def _albedo_parts(materials, mat, uv=None):
        """The albedo the precomputed value uses, as its diffuse part and its glossy (metal)
        part."""
        base = materials.base_color[mat].astype(np.float64)
        metallic = materials.metallic[mat].astype(np.float64)
        base, _, metallic = apply_textures(materials, mat, uv, base, np.zeros(len(mat)), metallic)
        opaque = (1.0 - metallic) * (1.0 - materials.transmission[mat])
        # Glossy lobes are folded in as their reflectance (the estimate is diffuse-only).
        metal = metallic[:, None] * lobe_color(materials, "metal_color", mat, base)
        return base * opaque[:, None], metal

    def lookup(self, x: np.ndarray, n: np.ndarray, r_max: float, k: int = 4):
        """Radiance of the nearest precomputed point whose normal faces the same way and
        whose own estimate disc reaches x, and the mask of the points that had one (the
        others need the photon map itself)."""
        out = np.zeros((len(x), 3))
        if self.tree is None or len(x) == 0:
            return out, np.zeros(len(x), bool)
        k = min(k, len(self.position))
        dist, idx = self.tree.query(x, k=k, distance_upper_bound=r_max, workers=2)
        if k == 1:
            dist, idx = dist[:, None], idx[:, None]
        found = np.isfinite(dist)
        safe = np.where(found, idx, 0)
        agree = found & (np.einsum("qkc,qc->qk", self.normal[safe], n) > 0.9) & (dist <= self.coverage[safe])
        first = np.argmax(agree, axis=1)
        any_ok = agree[np.arange(len(x)), first]
        pick = safe[np.arange(len(x)), first]
        return np.where(any_ok[:, None], self.radiance[pick], 0.0), any_ok
