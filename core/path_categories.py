"""The lighting passes' bookkeeping in the camera walks (core.light_passes: the passes and
how Cycles defines them).

Every contribution of a walk is scatter-added into a row of its radiance array.  With
passes on, each camera sample has SLOTS rows instead of one, and the row a contribution goes
to is its sample's row times SLOTS plus the slot below: the kernels that add contributions
are the same, only the index arrays differ (core.integrators.camera_walk, common.next_event
``lobes``, collect_emission ``world_rows``).  The first bounce's lobe split (per sample,
3 lobes x RGB) and the first hit's albedos are kept beside; :meth:`PathCategories.finish`
turns the slots into the passes.  Without passes nothing of this runs.
"""
from __future__ import annotations

import numpy as np

from . import bsdf_kernels as K, path_kernels as PK
from .jit import kernel
from .light_passes import CAUSTICS, LOBES

# Slots of a camera sample's rows in the walk's radiance array.
EMISSION, ENVIRONMENT = 0, 1            # seen directly (before any scattering)
DIRECT_LIGHT = 2                        # 2, 3, 4: the first vertex's light samples, per lobe
FIRST_BOUNCE_HIT = 5                    # emitters hit by the first vertex's BSDF-sampled ray
LATER = 6                               # everything after that
CAUSTIC = 7                             # ... of it, what came through S+ to the first D vertex
# What a photon mapper's terminal vertex at the first hit estimates per lobe (its final
# gather, its caustic map lookup), with no first bounce to split by: 8-10 and 11-13.
INDIRECT_BY_LOBE, CAUSTIC_BY_LOBE = 8, 11
SLOTS = 14

# The caustic state of a camera path (the paths E S* D S+ L): before its first D vertex, at
# it (the next bounce decides), after it and specular bounces only, or none of these.
BEFORE_D, AT_D, THROUGH_S, NOT_CAUSTIC = 0, 1, 2, 3


@kernel
def lobe_albedos(params, rows, out):
    """out[j] (3 lobes x RGB): the albedos of hit rows[j]'s diffuse-like lobes (diffuse,
    translucent), glossy ones (specular layer, metal, coat, glass reflection) and
    transmission (glass refraction), the coat's attenuation on those under it (Cycles'
    closure_albedo summed per pass type; glass split by the Fresnel factor of the view)."""
    for j in range(len(rows)):
        r = params[rows[j]]
        cos = min(max(r[K.WOL + 2], 0.0), 1.0)
        coat = r[K.W_COAT] * K.fresnel_dielectric(cos, r[K.COAT_IOR]) if r[K.W_COAT] > 0.0 else 0.0
        fr = 0.0 if r[K.REFRACTION_ONLY] > 0.0 else K.fresnel_dielectric(cos, r[K.ETA])
        for c in range(3):
            under = r[K.COAT_WO + c]
            out[j, 0, c] = (r[K.DIFFUSE_COLOR + c] + r[K.W_TRANSLUCENT] * r[K.TRANSLUCENT_COLOR + c]) * under
            out[j, 1, c] = (r[K.W_SPEC] * r[K.E_WO] + r[K.W_METAL] * r[K.METAL_COLOR + c]
                            + r[K.W_GLASS] * fr) * under + coat
            out[j, 2, c] = r[K.W_GLASS] * (1.0 - fr) * r[K.GLASS_COLOR + c] * under


def lobe_split(bsdf, wi, f=None):
    """(N, 3 lobes, RGB): the shares of f(wo, wi) (the non-delta lobes) that are diffuse,
    glossy and transmission at wi, Cycles' pass weights (module docstring); transmission is
    the rest, so the three add up to 1 where f > 0 (all diffuse where f = 0)."""
    n = bsdf.n
    if f is None:
        f, _ = bsdf.eval(wi)
    # By closure, hiding glossy and transmission leaves the diffuse and translucent lobes;
    # by bounce, hiding diffuse and transmission leaves every reflection but the diffuse one.
    f_d, _ = bsdf.eval(wi, hidden=np.full(n, K.HIDE_GLOSSY | K.HIDE_TRANSMISSION, np.int64))
    f_g, _ = bsdf.eval(wi, hidden=np.full(n, K.HIDE_DIFFUSE | K.HIDE_TRANSMISSION, np.int64), by_bounce=True)
    out = np.zeros((n, 3, 3))
    ok = f > 0.0
    np.divide(f_d, f, out=out[:, 0], where=ok)
    np.divide(f_g, f, out=out[:, 1], where=ok)
    out[:, 2] = np.where(ok, 1.0 - out[:, 0] - out[:, 1], 0.0)
    out[:, 0] = np.where(ok, out[:, 0], 1.0)
    return out


class PathCategories:
    """The bookkeeping of one walk's camera samples (module docstring): slot rows for the
    contributions, the first bounce's lobe split, the first hit's albedos and each path's
    caustic state (one path per sample: the walk's ``path`` ids index them all)."""

    def __init__(self, n: int):
        self.n = n
        self.split = np.zeros((n, 3, 3))
        self.split[:, 0] = 1.0                  # paths that never scatter: nothing to split
        self.albedo = np.zeros((n, 3, 3))
        self.state = np.zeros(n, np.int8)

    @staticmethod
    def rows(path, slot):
        return path * SLOTS + slot

    def emission_rows(self, k: int, path: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(rows for emitters hit by the rays of bounce k, rows for the world they reach)."""
        if k == 0:
            return self.rows(path, EMISSION), self.rows(path, ENVIRONMENT)
        if k == 1:
            return self.rows(path, FIRST_BOUNCE_HIT), None
        return self.rows(path, np.where(self.state[path] == THROUGH_S, CAUSTIC, LATER)), None

    def light_rows(self, k: int, path: np.ndarray, bsdf) -> tuple[np.ndarray, tuple | None]:
        """(rows, lobe slot offsets or None) for the light samples at the k-th hits: split by
        lobe at the first hit; later, caustic where the hit is rough glass after the first D
        vertex (light samples through a delta lobe add nothing)."""
        if k == 0:
            return self.rows(path, 0), (DIRECT_LIGHT, DIRECT_LIGHT + 1, DIRECT_LIGHT + 2)
        state = self.state[path]
        caustic = (state != BEFORE_D) & (state != NOT_CAUSTIC) & bsdf.rough_glass_only
        return self.rows(path, np.where(caustic, CAUSTIC, LATER)), None

    def first_hit(self, path: np.ndarray, bsdf) -> None:
        albedo = np.empty((len(path), 3, 3))
        lobe_albedos(*bsdf.parameter_rows(), albedo)
        self.albedo[path] = albedo

    def bounce(self, k: int, path: np.ndarray, bsdf, wi, delta) -> None:
        """The k-th hits scattered into wi (``delta`` their flags): the first bounce's lobe
        split, and the paths' caustic state."""
        if k == 0:
            split = np.zeros((len(path), 3, 3))
            nd = np.nonzero(~delta)[0]
            if len(nd):
                split[nd] = lobe_split(bsdf.view(nd), wi[nd])
            dl = np.nonzero(delta)[0]
            if len(dl):
                front = np.einsum("ij,ij->i", wi[dl], bsdf.ng[dl]) > 0.0
                split[dl, 1] = front[:, None]
                split[dl, 2] = ~front[:, None]
            self.split[path] = split
        specular = delta | bsdf.rough_glass_only
        s = self.state[path]
        self.state[path] = np.where(s == BEFORE_D, np.where(specular, BEFORE_D, AT_D),
                                    np.where((s == NOT_CAUSTIC) | ~specular, NOT_CAUSTIC, THROUGH_S))

    def add_terminal(self, radiance, path, depth: int, scale, direct, gathered, caustic) -> None:
        """A photon mapper's estimates at terminal vertices (core.integrators.camera_walk)
        of paths ``path`` at bounce ``depth``, times their throughput ``scale`` (m,3): at the
        first hit per lobe (m, 3 lobes, 3): light samples, final gather, caustic map; later,
        (m,3) each, filed as the path's later light (the caustic map's as caustic where the
        terminal vertex is the path's first D vertex)."""
        if depth == 0:
            for lobe in range(3):
                PK.add_rows(radiance, self.rows(path, DIRECT_LIGHT + lobe), scale * direct[:, lobe])
                PK.add_rows(radiance, self.rows(path, INDIRECT_BY_LOBE + lobe), scale * gathered[:, lobe])
                PK.add_rows(radiance, self.rows(path, CAUSTIC_BY_LOBE + lobe), scale * caustic[:, lobe])
            return
        PK.add_rows(radiance, self.rows(path, LATER), scale * (direct + gathered))
        first_d = self.state[path] == BEFORE_D
        PK.add_rows(radiance, self.rows(path, np.where(first_d, CAUSTIC, LATER)), scale * caustic)

    def finish(self, radiance: np.ndarray, names) -> tuple[np.ndarray, np.ndarray]:
        """(Combined (n,3), the passes ``names`` (n, len(names), 3)) from the slot rows. The
        Direct and Indirect passes are the light itself here: the film averages them, and
        core.light_passes.images divides by Color after."""
        slots = radiance.reshape(self.n, SLOTS, 3)
        combined = slots.sum(axis=1)
        bounced = slots[:, FIRST_BOUNCE_HIT]
        later = slots[:, LATER] + slots[:, CAUSTIC]
        out = np.empty((self.n, len(names), 3))
        for i, name in enumerate(names):
            if name == "Emission":
                out[:, i] = slots[:, EMISSION]
            elif name == "Environment":
                out[:, i] = slots[:, ENVIRONMENT]
            elif name == CAUSTICS:
                out[:, i] = slots[:, CAUSTIC] + slots[:, CAUSTIC_BY_LOBE:CAUSTIC_BY_LOBE + 3].sum(axis=1)
            else:
                lobe_name, kind = name.split(" ")
                lobe = LOBES.index(lobe_name)
                if kind == "Color":
                    out[:, i] = self.albedo[:, lobe]
                elif kind == "Direct":
                    out[:, i] = slots[:, DIRECT_LIGHT + lobe] + self.split[:, lobe] * bounced
                else:
                    out[:, i] = (self.split[:, lobe] * later + slots[:, INDIRECT_BY_LOBE + lobe]
                                 + slots[:, CAUSTIC_BY_LOBE + lobe])
        return combined, out


def warm_up() -> None:
    """Compile (or load) this module's kernel on a one-row call (core.render, when a render
    keeps lighting passes)."""
    lobe_albedos(np.zeros((1, K.WIDTH)), np.zeros(1, np.int64), np.zeros((1, 3, 3)))
