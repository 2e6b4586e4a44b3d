"""The lighting passes' bookkeeping in the camera walks (core.light_passes: the passes and
how Cycles defines them).

Every contribution of a walk is scatter-added into a row of its radiance array.  With
passes on, each camera sample has SLOTS rows instead of one, and the row a contribution goes
to is its sample's row times SLOTS plus the slot below: the kernels that add contributions
are the same, only the index arrays differ (core.integrators.camera_walk, common.next_event
``lobes``, collect_emission ``world_rows``).  The first bounce's lobe split (per sample,
3 lobes x RGB) and the first hit's albedos are kept beside; :meth:`PathCategories.finish`
turns the slots into the passes.  Without passes nothing of this runs.

The bidirectional algorithms (core.integrators.vcm) file a contribution by the same rule,
decided at its camera-side end: for a light sample, a connection or a merge at a camera
vertex, the camera subpath's first vertex and the lobe it leaves by (the vertex itself, split
by lobe toward the light side, where it is the first: PathCategories.technique_rows); for a
light-tracing splat the light vertex the camera sees is that first vertex.  Direct is a path
with one scattering vertex; the caustic test joins the camera side's state (read from the
camera) with the light side's (read from the light, light_state_after).
"""
from __future__ import annotations

import numpy as np

from . import bsdf_kernels as K, path_kernels as PK
from .bsdf import layer_albedo_table
from .jit import borrowed, kernel
from .light_passes import CAUSTICS, LOBES, VOLUME

# Slots of a camera sample's rows in the walk's radiance array.
EMISSION, ENVIRONMENT = 0, 1            # seen directly (before any scattering)
DIRECT_LIGHT = 2                        # 2, 3, 4: the first vertex's light samples, per lobe
FIRST_BOUNCE_HIT = 5                    # emitters hit by the first vertex's BSDF-sampled ray
LATER = 6                               # everything after that
CAUSTIC = 7                             # ... of it, what came through S+ to the first D vertex
# What a photon mapper's terminal vertex at the first hit estimates per lobe (its final
# gather, its caustic map lookup), with no first bounce to split by: 8-10 and 11-13.
INDIRECT_BY_LOBE, CAUSTIC_BY_LOBE = 8, 11
VOLUME_DIRECT = 14                      # light samples in the medium along the camera ray
SLOTS = 15

# The caustic state of a camera path (the paths E S* D S+ L): before its first D vertex, at
# it (the next bounce decides), after it and specular bounces only, or none of these.
BEFORE_D, AT_D, THROUGH_S, NOT_CAUSTIC = 0, 1, 2, 3
# The same paths read from the light (a light subpath's vertices so far): none yet, S+ only,
# S+ D S* (the D that a caustic ends at), or none of these.
NO_VERTEX, ALL_S, S_THEN_D, LIGHT_NOT_CAUSTIC = 0, 1, 2, 3


def camera_state_after(state, specular):
    """The caustic state of camera paths in ``state`` after one more vertex (``specular``: a
    delta bounce, or rough glass; core.photons' S)."""
    return np.where(state == BEFORE_D, np.where(specular, BEFORE_D, AT_D),
                    np.where((state == NOT_CAUSTIC) | ~specular, NOT_CAUSTIC, THROUGH_S)).astype(np.int8)


def light_state_after(state, specular):
    """The caustic state of light subpaths in ``state`` (read from the light) after one more
    vertex: a D straight after the emitter is no caustic, a second D ends any."""
    return np.select([state == NO_VERTEX, state == ALL_S, state == S_THEN_D],
                     [np.where(specular, ALL_S, LIGHT_NOT_CAUSTIC), np.where(specular, ALL_S, S_THEN_D),
                      np.where(specular, S_THEN_D, LIGHT_NOT_CAUSTIC)], LIGHT_NOT_CAUSTIC).astype(np.int8)


def joined_caustic(camera_state, light_state):
    """True where a camera side in ``camera_state`` (its vertices up to the joint) and a light
    side in ``light_state`` make one path E S* D S+ L: the D on the camera side with S+ from
    there to the light, or the D on the light side with S only from it to the camera."""
    return (((camera_state == BEFORE_D) & (light_state == S_THEN_D))
            | (((camera_state == AT_D) | (camera_state == THROUGH_S)) & (light_state == ALL_S))
            | ((camera_state == THROUGH_S) & (light_state == NO_VERTEX)))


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


@kernel
def lobe_shares(params, rows, wi, table_ggx, table_beckmann, out):
    """out[j] (3 lobes x RGB): the shares of f(wo, wi[j]) of hit rows[j] (its non-delta
    lobes) that its diffuse, glossy and transmission lobes give (lobe_split)."""
    params, table_ggx, table_beckmann = borrowed(params), borrowed(table_ggx), borrowed(table_beckmann)
    for j in range(len(rows)):
        r = params[rows[j]]
        w = (wi[j, 0], wi[j, 1], wi[j, 2])
        f = K.eval_row(r, w, False, False, 0, False, table_ggx, table_beckmann)
        # By closure, hiding glossy and transmission leaves the diffuse and translucent
        # lobes; by bounce, hiding diffuse and transmission leaves every reflection but the
        # diffuse one.
        fd = K.eval_row(r, w, False, False, K.HIDE_GLOSSY | K.HIDE_TRANSMISSION, False, table_ggx, table_beckmann)
        fg = K.eval_row(r, w, False, False, K.HIDE_DIFFUSE | K.HIDE_TRANSMISSION, True, table_ggx, table_beckmann)
        for c in range(3):
            if f[c] > 0.0:
                out[j, 0, c] = fd[c] / f[c]
                out[j, 1, c] = fg[c] / f[c]
                out[j, 2, c] = 1.0 - out[j, 0, c] - out[j, 1, c]
            else:
                out[j, 0, c], out[j, 1, c], out[j, 2, c] = 1.0, 0.0, 0.0


def lobe_split(bsdf, wi) -> np.ndarray:
    """(N, 3 lobes, RGB): the shares of f(wo, wi) (the non-delta lobes) that are diffuse,
    glossy and transmission at wi, Cycles' pass weights (core.light_passes); transmission is
    the rest, so the three add up to 1 (all diffuse where f = 0).  A caller whose f leaves
    out a lamp's hidden lobes splits that f by these shares too: it still adds up."""
    out = np.empty((bsdf.n, 3, 3))
    params, rows = bsdf.parameter_rows()
    lobe_shares(params, rows, np.ascontiguousarray(wi, np.float64), layer_albedo_table(False),
                layer_albedo_table(True), out)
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
        # Paths whose first scattering vertex is in a medium (their split is 0: the Volume
        # passes take what the split would share out).
        self.volume_first = np.zeros(n, np.bool_)
        # Light-tracing splats (core.integrators.vcm): the light vertices each pixel saw.
        self.vertices_seen = np.zeros(n)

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

    def medium_light_rows(self, k: int, path: np.ndarray) -> np.ndarray:
        """Rows for the light samples at the k-th vertices of ``path`` where those are in a
        medium: Volume Direct at the first, later light otherwise."""
        return self.rows(path, VOLUME_DIRECT if k == 0 else LATER)

    def medium_bounce(self, k: int, path: np.ndarray) -> None:
        """The k-th vertices of ``path`` scattered in a medium (a non-specular vertex, D for
        the caustic state); at the first the path is the Volume passes'."""
        if k == 0:
            self.split[path] = 0.0
            self.volume_first[path] = True
        self.state[path] = camera_state_after(self.state[path], np.zeros(len(path), bool))

    def first_hit(self, path: np.ndarray, bsdf) -> None:
        albedo = np.empty((len(path), 3, 3))
        lobe_albedos(*bsdf.parameter_rows(), albedo)
        self.albedo[path] = albedo

    def add_seen(self, pixel: np.ndarray, bsdf) -> None:
        """Light vertices ``bsdf`` (built towards the camera) splatted into ``pixel``: their
        lobe albedos are summed into the albedo and counted, the Color of pixels whose camera
        samples saw none (core.film.Film.light_pass_images)."""
        albedo = np.empty((len(pixel), 3, 3))
        lobe_albedos(*bsdf.parameter_rows(), albedo)
        np.add.at(self.albedo, pixel, albedo)
        np.add.at(self.vertices_seen, pixel, 1.0)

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
        self.state[path] = camera_state_after(self.state[path], delta | bsdf.rough_glass_only)

    def technique_rows(self, first, path, specular, light_state, direct):
        """(rows, lobe slots or None) for contributions of the bidirectional techniques joined
        at camera vertices of paths ``path`` (module docstring): ``first`` where that vertex
        is the first hit, ``specular`` its S flag as the technique evaluates it (rough glass:
        its non-delta lobes only), ``light_state`` the light side's caustic state from the
        joint (NO_VERTEX for a light sample), ``direct`` (with ``first``) where the path has
        no other scattering vertex.  At the first vertex the rows are the path's base row and
        the slots, one per contribution, the first of three per-lobe slots (add_split);
        elsewhere the rows are the later light's or the caustic's."""
        caustic = joined_caustic(camera_state_after(self.state[path], specular), light_state)
        if first:
            slot = np.where(direct, DIRECT_LIGHT, np.where(caustic, CAUSTIC_BY_LOBE, INDIRECT_BY_LOBE))
            return self.rows(path, 0), slot
        return self.rows(path, np.where(caustic, CAUSTIC, LATER)), None

    @staticmethod
    def add_split(radiance, rows, slots, contrib, split) -> None:
        """Contributions ``contrib`` into technique_rows' ``rows`` (and per-lobe ``slots``, by
        the lobe shares ``split`` (m, 3 lobes, 3) of the first vertex's BSDF)."""
        if slots is None:
            PK.add_rows(radiance, rows, contrib)
            return
        for lobe in range(3):
            PK.add_rows(radiance, rows + slots + lobe, contrib * split[:, lobe])

    def add_terminal(self, radiance, path, first, scale, direct, gathered=None, caustic=None) -> None:
        """A photon mapper's estimates at terminal vertices (core.integrators.camera_walk) of
        paths ``path``, times their throughput ``scale`` (m,3): light samples, the photon
        estimate without the caustic photons (final gather) and the caustic photons' (None:
        none).  Where ``first`` (a bool, or one per row) the terminal is the first hit, they
        are per lobe (m, 3 lobes, 3) and go to its lobes' slots; elsewhere, totals (m,3) or
        per lobe (summed here), to the path's later light, the caustic photons' to caustic
        where the terminal is the path's first D vertex."""
        def total(value, rows):
            return value[rows].sum(axis=1) if value.ndim == 3 else value[rows]

        first = np.broadcast_to(np.asarray(first, bool), (len(path),))
        estimates = [(slot, value) for slot, value in ((DIRECT_LIGHT, direct), (INDIRECT_BY_LOBE, gathered),
                                                       (CAUSTIC_BY_LOBE, caustic)) if value is not None]
        f = np.nonzero(first)[0]
        if len(f):
            for slot, value in estimates:
                for lobe in range(3):
                    PK.add_rows(radiance, self.rows(path[f], slot + lobe), scale[f] * value[f, lobe])
        rest = np.nonzero(~first)[0]
        if len(rest):
            rows = path[rest]
            later = sum(total(value, rest) for slot, value in estimates if slot != CAUSTIC_BY_LOBE)
            PK.add_rows(radiance, self.rows(rows, LATER), scale[rest] * later)
            if caustic is not None:
                first_d = self.state[rows] == BEFORE_D
                PK.add_rows(radiance, self.rows(rows, np.where(first_d, CAUSTIC, LATER)),
                            scale[rest] * total(caustic, rest))

    def add_settled(self, out, path, first, scale, gathered, caustic) -> None:
        """As add_terminal for photon estimates alone, into ``out`` (n, 6, 3): per lobe the
        light that is not caustic, then the caustic light (settled_passes), with the first
        bounce's split applied now: a running estimate that sums the paths of many passes
        (sppm's and ppm's tau) has no split of its own left to apply."""
        first = np.broadcast_to(np.asarray(first, bool), (len(path),))
        # Caustic photons are caustic light where the terminal is the path's first D vertex
        # (the first hit is), other light otherwise.
        own = (first | (self.state[path] == BEFORE_D))[:, None]
        flat = out.reshape(-1, 3)
        whole_g, whole_c = gathered.sum(axis=1), caustic.sum(axis=1)
        for lobe in range(3):
            share = self.split[path, lobe]
            g = np.where(first[:, None], gathered[:, lobe], share * whole_g)
            c = np.where(first[:, None], caustic[:, lobe], share * whole_c)
            PK.add_rows(flat, path * 6 + lobe, scale * np.where(own, g, g + c))
            PK.add_rows(flat, path * 6 + 3 + lobe, scale * np.where(own, c, 0.0))

    def finish(self, radiance: np.ndarray, names) -> tuple[np.ndarray, np.ndarray]:
        """(Combined (n,3), the passes ``names`` (n, len(names), 3)) from the slot rows
        (passes_from_slots).  The Direct and Indirect passes are the light itself here: the
        film averages them, and core.light_passes.images divides by Color after."""
        combined = np.empty((self.n, 3))
        out = np.empty((self.n, len(names), 3))
        passes_from_slots(radiance.reshape(self.n, SLOTS, 3), self.split, self.albedo, self.volume_first,
                          pass_codes(names), combined, out)
        return combined, out


def settled_passes(settled: np.ndarray, names) -> np.ndarray:
    """The passes ``names`` (n, len(names), 3) of a running photon estimate that
    PathCategories.add_settled filled (n, 6, 3): no split left to apply, no albedo (its
    Color entries are 0), through passes_from_slots."""
    n = len(settled)
    slots = np.zeros((n, SLOTS, 3))
    slots[:, INDIRECT_BY_LOBE:INDIRECT_BY_LOBE + 3] = settled[:, :3]
    slots[:, CAUSTIC_BY_LOBE:CAUSTIC_BY_LOBE + 3] = settled[:, 3:]
    out = np.empty((n, len(names), 3))
    none = np.zeros((n, 3, 3))
    passes_from_slots(slots, none, none, np.zeros(n, np.bool_), pass_codes(names), np.empty((n, 3)), out)
    return out


# What passes_from_slots computes for a pass: (kind, lobe); the Volume passes' lobe.
_EMISSION, _ENVIRONMENT, _CAUSTICS, _COLOR, _DIRECT, _INDIRECT = range(6)
_VOLUME_LOBE = 3


def pass_codes(names) -> np.ndarray:
    codes = np.zeros((len(names), 2), np.int64)
    for i, name in enumerate(names):
        simple = {"Emission": _EMISSION, "Environment": _ENVIRONMENT, CAUSTICS: _CAUSTICS}
        if name in simple:
            codes[i, 0] = simple[name]
        else:
            lobe, kind = name.split(" ")
            codes[i] = ({"Color": _COLOR, "Direct": _DIRECT, "Indirect": _INDIRECT}[kind],
                        _VOLUME_LOBE if lobe == VOLUME else LOBES.index(lobe))
    return codes


@kernel
def passes_from_slots(slots, split, albedo, volume_first, codes, combined, out):
    """Per sample i: Combined = the sum of its slots, and for each pass j (codes[j] = kind,
    lobe): Emission / Environment their slots; Caustics the caustic slot and the per-lobe
    caustic slots; Color the first hit's lobe albedo; Direct the lobe's light-sample slot plus
    its split share of the first BSDF ray's emitter hits; Indirect its split share of the
    later light plus its per-lobe gather and caustic slots.  A sample whose first vertex was
    in a medium (``volume_first``, its split 0) gives those two to Volume Direct and Volume
    Indirect; the light samples in the medium along a camera ray are Volume Direct."""
    for i in range(slots.shape[0]):
        for c in range(3):
            total = 0.0
            for k in range(SLOTS):
                total += slots[i, k, c]
            combined[i, c] = total
            later = slots[i, LATER, c] + slots[i, CAUSTIC, c]
            for j in range(codes.shape[0]):
                kind, lobe = codes[j, 0], codes[j, 1]
                if kind == 0:
                    v = slots[i, EMISSION, c]
                elif kind == 1:
                    v = slots[i, ENVIRONMENT, c]
                elif kind == 2:
                    v = slots[i, CAUSTIC, c]
                    for m in range(3):
                        v += slots[i, CAUSTIC_BY_LOBE + m, c]
                elif lobe == _VOLUME_LOBE:
                    # The first segment's medium light samples are Volume Direct whatever the
                    # path does next (the equiangular ones are taken on every camera ray).
                    v = slots[i, VOLUME_DIRECT, c] if kind == 4 else 0.0
                    if volume_first[i]:
                        v += slots[i, FIRST_BOUNCE_HIT, c] if kind == 4 else later
                elif kind == 3:
                    v = albedo[i, lobe, c]
                elif kind == 4:
                    v = slots[i, DIRECT_LIGHT + lobe, c] + split[i, lobe, c] * slots[i, FIRST_BOUNCE_HIT, c]
                else:
                    v = (split[i, lobe, c] * later + slots[i, INDIRECT_BY_LOBE + lobe, c]
                         + slots[i, CAUSTIC_BY_LOBE + lobe, c])
                out[i, j, c] = v


def warm_up() -> None:
    """Compile (or load) this module's kernel on a one-row call (core.render, when a render
    keeps lighting passes)."""
    lobe_albedos(np.zeros((1, K.WIDTH)), np.zeros(1, np.int64), np.zeros((1, 3, 3)))
    lobe_shares(np.zeros((1, K.WIDTH)), np.zeros(1, np.int64), np.ones((1, 3)), layer_albedo_table(False),
                layer_albedo_table(True), np.zeros((1, 3, 3)))
    passes_from_slots(np.zeros((1, SLOTS, 3)), np.zeros((1, 3, 3)), np.zeros((1, 3, 3)), np.zeros(1, np.bool_),
                      pass_codes(("Emission",)), np.zeros((1, 3)), np.zeros((1, 1, 3)))
