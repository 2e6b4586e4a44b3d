"""Bidirectional path tracing and vertex connection and merging (VCM).

Georgiev, Krivanek, Davidovic, Slusallek 2012, "Light transport simulation with vertex
connection and merging", and Georgiev's tech report "Implementing vertex connection and
merging" (equation numbers below are the report's); SmallVCM's structure, in wavefront form.

Per pass i: N_L light subpaths (one per pixel by default) are traced and their non-delta
vertices stored; each is connected to the camera (light tracing, splatted); then one camera
subpath per pixel, where every non-delta vertex does next-event estimation, connects to the
vertices of the light subpath with the same index, and merges with all light vertices
within r_i = r_0 i^((alpha-1)/2) (r_0 = radius_factor x the radius of the sphere around the
geometry, as SmallVCM's scene sphere).  MIS weights follow
from three running quantities per subpath vertex (eqs. 31-36):
    dVCM, dVC, dVM,   with eta_VCM = pi r_i^2 N_L,
    mis_vm = Mis(eta_VCM) (if merging), mis_vc = Mis(1 / eta_VCM) (if connecting),
so each weight costs O(1) per vertex; Mis(x) = x (balance) or x^2 (power heuristic).
Delta lights and specular vertices are never connected or merged.  Modes from the same
code: lt (light tracing only), bpt (connections), bpm (merging), vcm (both).

Blender's per-lamp ray visibility (visible_diffuse / glossy / transmission) by Cycles'
bounce rule: the segment from a lamp to a vertex counts as the type of the scattering
there.  A light subpath's first bounce keeps only its visible share (as a photon's,
core.bsdf.visible_share), the first light vertex's BSDF (camera connections,
connections) or the camera BSDF merging with it leave the hidden lobes out, light sampling
at camera vertices does the same and camera rays that hit such a lamp are corrected by their
last bounce; pdfs and MIS weights stay those of the whole BSDFs.

Lighting passes (core.path_categories): every technique's contribution is filed by its
camera-side end, as Cycles files a path by its first vertex; a light-tracing splat's first
vertex is the light vertex the camera sees.

Russian roulette is not folded into the pdfs of the weights: the weights of all techniques
of a path are still computed from the same pdfs and sum to one, so the estimate stays
unbiased (only slightly less well weighted).  Camera importance assumes a uniformly
sampled pixel (the light-tracing splat is box-filtered).
"""
from __future__ import annotations

import time

import numpy as np

from .. import path_kernels as PK
from ..bsdf import BSDF, IMPORTANCE, RADIANCE, visible_share
from ..kdtree import cKDTree
from ..lights import KIND_LAMP, KIND_TRIANGLE, KIND_WORLD
from ..path_categories import NO_VERTEX, SLOTS, PathCategories, light_state_after, lobe_split
from .. import qmc
from ..photons import emit
from ..rangesearch import pairs_within
from ..sampling import dot, normalize, rng_for
from ..scene import LIGHT_AREA, LIGHT_SUN
from ..settings import SettingsError
from .camera_walk import walk
from .common import Integrator, lamp_visibility, russian_roulette

MODES = {  # use_vc, use_vm, light_trace_only
    "lt": (False, False, True),
    "bpt": (True, False, False),
    "bpm": (False, True, False),
    "vcm": (True, True, False),
}


class LightVertices:
    """Stored light-subpath vertices (struct of arrays), sorted by subpath."""

    # ``hidden``: the HIDE_* bits of the lamp that lit a first vertex (0 on later vertices);
    # ``light_state``: the caustic state of the subpath's vertices before this one, read from
    # the light, and ``rough``: this vertex is rough glass, an S vertex where it is joined
    # (core.path_categories; the lighting passes').
    FIELDS = ("p", "beta", "length", "dvcm", "dvc", "dvm", "path", "mat", "wo", "ng", "ns", "uv", "hidden",
              "light_state", "rough")

    def __init__(self, parts, n_paths):
        for f in self.FIELDS:
            width = {"p": 3, "beta": 3, "wo": 3, "ng": 3, "ns": 3, "uv": 2}.get(f)
            empty = np.zeros((0, width) if width else 0, {"length": np.int64, "path": np.int64, "mat": np.int64,
                                                          "hidden": np.int64, "light_state": np.int8,
                                                          "rough": bool}.get(f, float))
            setattr(self, f, np.concatenate([q[f] for q in parts]) if parts else empty)
        order = np.argsort(self.path, kind="stable")
        for f in self.FIELDS:
            setattr(self, f, getattr(self, f)[order])
        self.count = np.bincount(self.path, minlength=n_paths) if len(self.path) else np.zeros(n_paths, np.int64)
        self.start = np.concatenate([[0], np.cumsum(self.count)[:-1]]).astype(np.int64)
        self._tree = None
        self._bsdf = {}

    def __len__(self):
        return len(self.path)

    @property
    def tree(self):
        """The kd-tree of the vertex positions (merging and the radius probe), built when
        first asked for: connections alone never need it."""
        if self._tree is None and len(self.p):
            self._tree = cKDTree(self.p)
        return self._tree

    BSDF_ROWS = 1 << 16

    def bsdf_views(self, materials, rows, poll=None):
        """(positions in ``rows``, a BSDF view of those vertices) per block of BSDF_ROWS
        stored vertices.  Each block's BSDF is built once per pass, when first needed, with
        a stop check before: one BSDF over all vertices (723k at 512^2) took ~0.9 s
        without one (bench section 8)."""
        block = rows // self.BSDF_ROWS
        for b in np.unique(block):
            sel = np.nonzero(block == b)[0]
            if b not in self._bsdf:
                if poll is not None:
                    poll()
                lo, hi = b * self.BSDF_ROWS, min((b + 1) * self.BSDF_ROWS, len(self))
                self._bsdf[b] = BSDF(materials, self.mat[lo:hi], self.wo[lo:hi], self.ng[lo:hi], self.ns[lo:hi],
                                     self.uv[lo:hi])
            yield sel, self._bsdf[b].view(rows[sel] - b * self.BSDF_ROWS)


def geometry_radius(scene, fallback: float, extremes=False) -> float:
    """Radius of the sphere around the scene's geometry: SmallVCM's scene sphere, which the
    merge radius is a fraction of.  The camera and lamps stay out (core.scene.bounds has
    them): the merge radius must not grow when the camera steps back.  ``extremes``: the
    geometry's (Geometry.corner_bounds), if already known."""
    if extremes is False:
        extremes = scene.geometry.corner_bounds()
    if extremes is None:
        return fallback
    r = 0.5 * float(np.linalg.norm(extremes[1] - extremes[0]))
    return r if r > 0 else fallback


def ragged_pairs(owner_count: np.ndarray, starts: np.ndarray):
    """For owners with counts c_i and first indices s_i: (owner index, s_i + j) pairs."""
    total = int(owner_count.sum())
    owner = np.repeat(np.arange(len(owner_count)), owner_count)
    offset = np.arange(total) - np.repeat(np.cumsum(owner_count) - owner_count, owner_count)
    return owner, np.repeat(starts, owner_count) + offset


# The automatic merge radius (radius_factor = 0): light vertices within it per camera vertex.
RADIUS_PROBE_NEIGHBOURS = 3
RADIUS_PROBE_PIXELS = 1 << 14


class VertexMerging(Integrator):
    CHUNK = 1 << 13
    independent_passes = True     # r_i depends on the pass index alone, r_0 on pass 0's probe
    splits_light = True

    def __init__(self, scene, settings, stats, should_stop, mode="vcm", ctx=None, effects=None):
        super().__init__(scene, settings, stats, should_stop, ctx)
        cam = self.ctx.camera
        self.name = mode
        self.use_vc, self.use_vm, self.lt_only = MODES[mode]
        self.n_light = int(settings.light_paths) or self.npix
        self.alpha = float(settings.vcm_alpha)
        self.geometry_radius = geometry_radius(scene, self.ctx.radius, self.ctx.geometry_bounds)
        factor = float(settings.radius_factor)
        self.r0 = factor * self.geometry_radius if factor > 0 else None     # None: probed in pass 0
        self.max_len = int(settings.max_depth) + 2          # segments, as SmallVCM counts them
        self.power = settings.mis_heuristic == "power"
        self.pinhole = cam.is_pinhole
        if mode == "vcm" and effects is not None and not effects.on("sds"):
            # Merging pays where connections fail: specular-diffuse-specular paths.
            self.use_vm = False
            effects.skipped["merging"] = "no SDS paths: vcm connects only (bidirectional path tracing)"
            stats.effects = effects.as_dict()
        if not self.pinhole and self.lt_only:
            raise SettingsError("lt (light tracing) cannot render through an orthographic camera: its aperture is "
                                "a delta (one direction per image point), so a light vertex connects to it with "
                                "probability 0 and the image would hold only the emitters seen directly; "
                                "use bpt or vcm (or pt), or a perspective camera")
        if not self.pinhole and self.use_vc:
            stats.warnings.append(f"{mode}: an orthographic camera cannot be connected to; "
                                  "light tracing to the camera is skipped")

    def shared_state(self) -> dict:
        return {"r0": self.r0}

    def mis(self, x):
        return x * x if self.power else x

    @staticmethod
    def _hiding(hidden, context=RADIANCE):
        """``context`` leaving out the lobes lamps hide (HIDE_* bits per row), by the bounce
        rule for every technique (camera BSDF-sampled hits use the same rule, see
        core.bsdf.visible_share), so all techniques of a path agree on its value; the pdfs,
        and so the MIS weights, stay those of the whole BSDF."""
        if hidden is None or not np.any(hidden):
            return context
        return context.hiding(hidden)

    # -- emitter pdfs ---------------------------------------------------------------------------
    def emitter_pdfs(self, emitter, y, w_out, x_from):
        """For emitter points y radiating along w_out towards x_from: the NEE pdf of
        picking y from x_from (area measure for finite emitters, solid angle for the sun and
        world; delta lamps: the selection probability), the emission pdf of (y, w_out),
        the cosine at the emitter, and the delta / finite flags.  All incl. selection."""
        L = self.ctx.lights
        lt = L.lights
        kind = L.kind[emitter]
        index = L.index[emitter]
        sel = L.prob[emitter]
        n = len(emitter)
        direct = np.zeros(n)
        epdf = np.zeros(n)
        cos_l = np.ones(n)
        delta = np.zeros(n, bool)
        finite = kind != KIND_WORLD
        R = L.scene_radius
        tri = kind == KIND_TRIANGLE
        if np.any(tri):
            t = index[tri]
            normal, area = self.ctx.accel.frames_of(t)
            area = np.maximum(area, 1e-300)
            c = np.abs(dot(w_out[tri], normal))
            direct[tri], epdf[tri], cos_l[tri] = 1.0 / area, c / (2.0 * np.pi * area), c
        world = kind == KIND_WORLD
        if np.any(world):   # uniform, or the environment map's importance pdf (core.lights)
            pw = L.world_pdf(-w_out[world])
            direct[world] = pw
            epdf[world] = pw / (np.pi * R * R)
        lamp = kind == KIND_LAMP
        if np.any(lamp):
            i = np.nonzero(lamp)[0]
            li = index[i]
            k = lt.kind[li]
            sun = k == LIGHT_SUN
            area = k == LIGHT_AREA
            sphere = L.lamp_is_sphere[li]
            disk = L.lamp_is_disk[li]
            dl = L.lamp_delta[li]
            finite[i] = ~sun
            delta[i] = dl
            cone_sun = 1.0 / (2.0 * np.pi * np.maximum(1.0 - L.sun_cos[li], 1e-12))
            cos_spot = np.where(k == 1, np.cos(np.minimum(lt.spot_half_angle[li], np.pi)), -1.0)
            solid = 2.0 * np.pi * (1.0 - cos_spot)
            # area lamps
            a = np.maximum(L.area[li], 1e-300)
            c_area = np.maximum(dot(w_out[i], L.area_normal[li]), 0.0)
            # sphere lamps: NEE samples the cone the sphere subtends from x_from
            r = np.where(sphere, lt.radius[li], 1.0)
            nrm = normalize(y[i] - lt.position[li])
            c_sph = np.maximum(dot(w_out[i], nrm), 0.0)
            dc = np.linalg.norm(lt.position[li] - x_from[i], axis=1)
            inside = dc <= r
            ratio = np.minimum(r / np.maximum(dc, 1e-300), 1.0)
            cos_max = np.where(inside, -1.0, np.sqrt(np.maximum(0.0, 1.0 - ratio * ratio)))
            pdf_cone = 1.0 / (2.0 * np.pi * np.maximum(1.0 - cos_max, 1e-12))
            d2 = np.maximum(np.sum((y[i] - x_from[i]) ** 2, axis=1), 1e-300)
            # Soft Falloff disks face x_from, so their vertex y is counted as a point of
            # cosine 1 (core.photons' emission pdf is per projected area): NEE's solid-angle
            # pdf over |y - x_from|^2, whichever point of the emitted line y is.
            r_disk = np.where(disk, lt.radius[li], 1.0)
            pdf_disk = L.disk_pdf(li, x_from[i], -w_out[i]) / d2
            direct[i] = np.select([sun, area, sphere, disk, dl], [np.where(dl, 1.0, cone_sun), 1.0 / a,
                                                                 pdf_cone * c_sph / d2, pdf_disk, 1.0], 1.0)
            epdf[i] = np.select([sun, area, sphere, disk, dl],
                                [np.where(dl, 1.0, cone_sun) / (np.pi * R * R), c_area / (np.pi * a),
                                 c_sph / (4.0 * np.pi * np.pi * r * r),
                                 1.0 / np.maximum(solid * np.pi * r_disk ** 2, 1e-300), 1.0 / np.maximum(solid, 1e-300)],
                                0.0)
            cos_l[i] = np.select([area, sphere], [c_area, c_sph], 1.0)
        return direct * sel, epdf * sel, cos_l, delta, finite

    # -- a pass -------------------------------------------------------------------------------
    def probe_radius(self) -> float:
        """The automatic initial radius: the median, over the first diffuse camera vertices of
        a strided pixel subset, of the distance to the RADIUS_PROBE_NEIGHBOURS-th nearest
        light vertex of one probe pass of light subpaths; seeded by the seed alone, so every
        machine gets the same radius.  A fixed fraction of the scene (SmallVCM's rule) is
        too small at preview resolutions (fewer light paths per pass) and too large for a
        scene with a huge ground plane; this follows the light vertices' actual density.
        Capped at 5 % of the geometry's radius, as sppm's."""
        cap = 0.05 * self.geometry_radius
        self.r0 = 0.003 * self.geometry_radius      # provisional, for the probe's MIS quantities
        self.begin_pass(0)
        rng = rng_for(self.settings.seed, 2**20, 11)
        lv = self.trace_light_paths(rng, None, keep_all=True)
        points = []
        pixels = np.arange(0, self.npix, max(1, self.npix // RADIUS_PROBE_PIXELS), dtype=np.int64)
        for lo in range(0, len(pixels), self.CHUNK):
            self.poll()
            walk(self.ctx, self.settings, pixels[lo:lo + self.CHUNK], rng,
                 lambda nd, p, ng, beta, rows, depth: points.append(p))
        if lv.tree is None or not points or len(lv) < RADIUS_PROBE_NEIGHBOURS:
            return cap
        dist = lv.tree.query(np.concatenate(points), k=RADIUS_PROBE_NEIGHBOURS, distance_upper_bound=cap)[0]
        kth = dist.reshape(len(dist), -1)[:, -1]
        kth = kth[np.isfinite(kth)]
        return float(np.median(kth)) if len(kth) else cap

    def begin_pass(self, pass_index):
        """Pass radius r_i = r_0 i^((alpha-1)/2) and the MIS factors that depend on it."""
        if self.r0 is None:
            t0 = time.perf_counter()
            self.r0 = self.probe_radius() if self.use_vm else 0.003 * self.geometry_radius
            self.stats.add_time("radius_probe", time.perf_counter() - t0)
            self.stats.counters["initial_radius"] = self.r0
        radius = max(self.r0 * (pass_index + 1) ** ((self.alpha - 1.0) / 2.0), 1e-30)
        eta = np.pi * radius * radius * self.n_light
        self.mis_vm = self.mis(eta) if self.use_vm else 0.0
        self.mis_vc = self.mis(1.0 / eta) if self.use_vc else 0.0
        self.vm_norm = 1.0 / eta
        self.radius = radius
        return radius

    # -- the recursive MIS quantities (tech. report eqs. 31-36) ----------------------------------
    def light_start(self, rec):
        """dVC, dVM of a light subpath at its emission (dVCM is set at the first hit)."""
        safe = np.where(rec.pdf > 0, rec.pdf, 1.0)
        dvc = np.where(rec.delta, 0.0, self.mis(np.where(rec.finite, rec.cos, 1.0) / safe))
        return dvc, dvc * self.mis_vc

    def light_first_hit(self, emitter, origin, d, p, t, e_pdf, finite, cos_in, dvc, dvm):
        """eq. 31 at the first vertex: dVCM = Mis(p_direct_A d^2 / (p_emit cos_in)) (no d^2
        for the sun and the world); for area-like emitters p_direct_A d^2 = p_direct_W cos_l."""
        direct = self.emitter_pdfs(emitter, origin, d, p)[0]
        num = np.where(finite, direct * t * t, direct)
        c = self.mis(cos_in)
        return self.mis(num / e_pdf) / c, dvc / c, dvm / c

    def first_camera_vertex(self, o, d, t, cos_in):
        """MIS quantities at the first vertex of camera subpaths whose rays start at o (on the
        near clip plane) along d and hit after t: eq. 31's dVCM = Mis(N_L / p_cam_W) carried
        over the whole segment from the aperture, where the camera's solid-angle pdf (and
        light tracing's image_to_surface) is defined, not over the part after the clip
        plane (Blender's default clip start is 0.1 m).  With a thin lens the segment starts
        at the ray's lens point, and p_cam_W is the pinhole's (core.camera: the lens point's
        density cancels against light tracing's)."""
        n = len(d)
        zero = np.zeros(n)
        if not self.pinhole:
            return zero, zero, zero.copy()
        cam = self.ctx.camera
        dvcm = self.mis(self.n_light / cam.pdf_solid_angle(dot(d, np.tile(cam.forward, (n, 1)))))
        aperture = cam.lens_plane_distance(o, d)
        return self.arrive(dvcm, zero, zero.copy(), t + aperture, cos_in)

    def arrive(self, dvcm, dvc, dvm, t, cos_in):
        """eqs. 32-33: a subpath reaches its next vertex over distance t."""
        c = self.mis(cos_in)
        return dvcm * self.mis(t * t) / c, dvc / c, dvm / c

    def nee_weight(self, pdf_dir, pdf_rev, light_pdf, direct_pdf_w, emission_pdf, cos_x, cos_l, delta, dvcm, dvc):
        """eq. 44: 1 / (w_light + 1 + w_camera) for light sampling at a camera vertex."""
        w_light = np.where(delta, 0.0, self.mis(pdf_dir / light_pdf))
        w_cam = self.mis(emission_pdf * cos_x / (direct_pdf_w * np.maximum(cos_l, 1e-12))) * \
            (self.mis_vm + dvcm + dvc * self.mis(pdf_rev))
        return 1.0 / (w_light + 1.0 + w_cam)

    def camera_connection_weight(self, image_to_surface, dvcm, dvc, pdf_rev):
        """eq. 46: light tracing, 1 / (w_light + 1)."""
        if self.lt_only:
            return np.ones(len(dvcm))
        w_light = self.mis(image_to_surface / self.n_light) * (self.mis_vm + dvcm + dvc * self.mis(pdf_rev))
        return 1.0 / (w_light + 1.0)

    def connection_weight(self, pdf_c_a, pdf_l_a, pdf_c_rev, pdf_l_rev, l_dvcm, l_dvc, c_dvcm, c_dvc):
        """eq. 40: vertex connection of a camera and a light vertex (area-measure pdfs;
        core.path_kernels.connection_weight, which connect uses)."""
        args = np.broadcast_arrays(*(np.asarray(a, np.float64) for a in (pdf_c_a, pdf_l_a, pdf_c_rev, pdf_l_rev,
                                                                           l_dvcm, l_dvc, c_dvcm, c_dvc)))
        out = np.empty(args[0].shape)
        PK.connection_weights(*(np.ascontiguousarray(a).reshape(-1) for a in args), self.power, self.mis_vm,
                              out.reshape(-1))
        return out

    def merge_weight(self, l_dvcm, l_dvm, pdf_c, c_dvcm, c_dvm, pdf_c_rev):
        """eqs. 37-39: vertex merging (core.path_kernels.merge_weight, which merge uses)."""
        args = np.broadcast_arrays(*(np.asarray(a, np.float64) for a in (l_dvcm, l_dvm, pdf_c, c_dvcm, c_dvm,
                                                                           pdf_c_rev)))
        out = np.empty(args[0].shape)
        PK.merge_weights(*(np.ascontiguousarray(a).reshape(-1) for a in args), self.power, self.mis_vc,
                         out.reshape(-1))
        return out

    # -- a pass -------------------------------------------------------------------------------
    def render_pass(self, pass_index, film):
        st = self.stats
        radius = self.begin_pass(pass_index)
        rng = rng_for(self.settings.seed, pass_index, 0)
        t0 = time.perf_counter()
        names = film.light_passes if self.splits_light else ()
        # With lighting passes the splats go to the slots of core.path_categories, one
        # "camera path" per pixel, whose first vertex is the light vertex the camera sees.
        seen = PathCategories(self.npix) if names else None
        splat = np.zeros((self.npix * (SLOTS if names else 1), 3))
        lv = self.trace_light_paths(rng, splat, splat_categories=seen)
        st.add_time("light_paths", time.perf_counter() - t0)
        if names:
            combined, passes = seen.finish(splat, names)
            film.add_splats(np.arange(self.npix), combined, passes, seen.vertices_seen)
        else:
            film.add_splats(np.arange(self.npix), splat)
        film.splat_passes += 1
        t0 = time.perf_counter()
        pixels = np.arange(self.npix, dtype=np.int64)
        for lo in range(0, self.npix, self.CHUNK):
            self.poll()
            chunk = pixels[lo:lo + self.CHUNK]
            sampler = qmc.PathSampler.for_pass(chunk, np.zeros(len(chunk), np.int64), pass_index, 1, self.settings)
            if names:
                film.add_samples(chunk, *self.trace_camera(chunk, rng, lv, names, sampler))
            else:
                film.add_samples(chunk, self.trace_camera(chunk, rng, lv, sampler=sampler))
        st.add_time("camera_paths", time.perf_counter() - t0)
        st.counters["rays"] = self.ctx.accel.rays_traced
        st.counters["light_vertices"] = len(lv)
        st.counters["merge_radius"] = radius

    # -- light subpaths --------------------------------------------------------------------------
    def trace_light_paths(self, rng, splat, keep_all=False, splat_categories=None):
        """Light subpaths of one pass: their stored vertices, and the light-tracing splats into
        ``splat`` (None: no camera connections; ``keep_all``: store the vertices whatever
        the mode, for the radius probe; ``splat_categories``: the lighting passes' splats,
        ``splat`` has their slot rows, connect_to_camera)."""
        ctx = self.ctx
        mats = self.scene.materials
        parts = []
        for base in range(0, self.n_light, self.CHUNK * 4):
            self.poll()
            m = min(self.CHUNK * 4, self.n_light - base)
            o, d, beta, rec = emit(ctx.lights, m, rng, n_total=1, with_pdfs=True)
            path = base + np.arange(m)
            safe_e = np.where(rec.pdf > 0, rec.pdf, 1.0)
            dvc, dvm = self.light_start(rec)
            dvcm = np.zeros(m)
            light_state = np.full(m, NO_VERTEX, np.int8)
            origin, emitter, e_pdf, finite = o.copy(), rec.emitter, safe_e, rec.finite
            ok = np.any(beta > 0, axis=1) & (rec.pdf > 0)
            keep = np.nonzero(ok)[0]
            o, d, beta, path, dvc, dvm, dvcm = o[keep], d[keep], beta[keep], path[keep], dvc[keep], dvm[keep], dvcm[keep]
            light_state = light_state[keep]
            origin, emitter, e_pdf, finite = origin[keep], emitter[keep], e_pdf[keep], finite[keep]
            length = 1
            while len(o):
                self.poll()
                hits = ctx.accel.intersect(o, d)
                h = np.nonzero(hits.hit)[0]
                if len(h) == 0:
                    break
                o, d, beta, path, dvc, dvm, dvcm = o[h], d[h], beta[h], path[h], dvc[h], dvm[h], dvcm[h]
                light_state = light_state[h]
                p, ng, ns, mat, uv = ctx.surface(hits.prim[h], hits.u[h], hits.v[h], with_uv=True)
                t = hits.t[h]
                wo = -d
                bsdf = BSDF(mats, mat, wo, ng, ns, uv)
                cos_in = np.maximum(bsdf.cos_shading(wo), 1e-12)
                if length == 1:
                    origin, emitter, e_pdf, finite = origin[h], emitter[h], e_pdf[h], finite[h]
                    dvcm, dvc, dvm = self.light_first_hit(emitter, origin, d, p, t, e_pdf, finite, cos_in, dvc, dvm)
                    hidden = (ctx.lights.emitter_hidden(emitter).astype(np.int64) if ctx.lights.hides_any
                              else np.zeros(len(h), np.int64))
                else:
                    dvcm, dvc, dvm = self.arrive(dvcm, dvc, dvm, t, cos_in)
                store = ~bsdf.delta_only
                if np.any(store):
                    s = np.nonzero(store)[0]
                    rec_v = dict(p=p[s], beta=beta[s], length=np.full(len(s), length), dvcm=dvcm[s], dvc=dvc[s],
                                 dvm=dvm[s], path=path[s], mat=mat[s], wo=wo[s], ng=bsdf.ng[s], ns=bsdf.ns[s], uv=uv[s],
                                 hidden=hidden[s] if length == 1 else np.zeros(len(s), np.int64),
                                 light_state=light_state[s], rough=bsdf.rough_glass_only[s])
                    if self.use_vc or self.use_vm or keep_all:
                        parts.append(rec_v)
                    if (self.use_vc or self.lt_only) and self.pinhole and splat is not None:
                        self.connect_to_camera(rec_v, bsdf.view(s), splat, rng, splat_categories)
                if length + 2 > self.max_len:
                    break
                wi, weight, pdf_dir, delta = bsdf.sample(rng.random((len(h), 3)), IMPORTANCE)
                dvcm, dvc, dvm = self.scatter_update(bsdf, wi, pdf_dir, delta, dvcm, dvc, dvm)
                light_state = light_state_after(light_state, delta | bsdf.rough_glass_only)
                previous = beta
                beta = beta * weight
                if length == 1 and np.any(hidden):
                    # The lamp-to-here segment is of the type of the bounce taken here
                    # (Cycles' rule), as for a photon's first scattering.
                    hv = np.nonzero(hidden)[0]
                    beta[hv] *= visible_share(bsdf.view(hv), wi[hv], delta[hv], hidden[hv], IMPORTANCE)
                alive = np.any(beta > 0, axis=1) & np.all(np.isfinite(beta), axis=1)
                if length >= int(self.settings.rr_depth):
                    # The photon rule (SPEC): a light path's throughput is a flux.  Survival
                    # as if refraction conserved it (BSDF.refraction_flux_ratio, as core.photons):
                    # the adjoint's 1/eta^2 into glass is a convention, not a loss.
                    ratio = bsdf.refraction_flux_ratio(wi)[:, None]
                    beta, alive = russian_roulette(beta, rng, alive, previous / ratio)
                a = np.nonzero(alive)[0]
                o = ctx.accel.spawn(p[a], ng[a], wi[a])
                d, beta, path, dvc, dvm, dvcm = wi[a], beta[a], path[a], dvc[a], dvm[a], dvcm[a]
                light_state = light_state[a]
                length += 1
        return LightVertices(parts, self.n_light)

    def scatter_update(self, bsdf, wi, pdf_dir, delta, dvcm, dvc, dvm):
        """eqs. 34-36 (non-delta) and the specular case (dVCM = 0, dVC, dVM *= Mis(cos_out))."""
        cos_out = bsdf.cos_shading(wi)
        pdf_rev = np.zeros(len(wi))
        nd = np.nonzero(~delta)[0]
        if len(nd):
            pdf_rev[nd] = bsdf.view(nd).eval(wi[nd], reverse=True)[2]
        safe = np.where(pdf_dir > 0, pdf_dir, 1.0)
        g = self.mis(cos_out / safe)
        new_dvc = np.where(delta, dvc * self.mis(cos_out), g * (dvc * self.mis(pdf_rev) + dvcm + self.mis_vm))
        new_dvm = np.where(delta, dvm * self.mis(cos_out), g * (dvm * self.mis(pdf_rev) + dvcm * self.mis_vc + 1.0))
        new_dvcm = np.where(delta, 0.0, self.mis(1.0 / safe))
        return new_dvcm, new_dvc, new_dvm

    def connect_to_camera(self, v, bsdf, splat, rng, categories=None):
        """Light tracing (t = 1): the light vertex seen by the pinhole camera, or connected
        to a point sampled on its thin lens (core.camera.CameraRays.project).  With
        ``categories`` (the lighting passes) the vertex is the first one of its path as the
        camera sees it: its BSDF towards the camera splits the splat by lobe and gives the
        albedos of the splats' Color (core.film)."""
        cam = self.ctx.camera
        lens_u = rng.random((len(v["p"]), 2)) if cam.has_lens else None
        pixel, w, dist, cos_cam = cam.project(v["p"], lens_u)
        ok = pixel >= 0
        if not np.any(ok):
            return
        i = np.nonzero(ok)[0]
        sub = bsdf.view(i)
        f, _, pdf_rev, cos_to_cam = sub.eval(w[i], self._hiding(v["hidden"][i], IMPORTANCE), reverse=True,
                                             with_cos=True)
        image_to_surface = cam.pdf_solid_angle(cos_cam[i]) * cos_to_cam / np.maximum(dist[i] ** 2, 1e-300)
        weight = self.camera_connection_weight(image_to_surface, v["dvcm"][i], v["dvc"][i], pdf_rev)
        contrib = v["beta"][i] * f * (weight * image_to_surface / self.n_light)[:, None]
        useful = np.any(contrib > 0, axis=1)
        j = np.nonzero(useful)[0]
        if len(j) == 0:
            return
        vis = self.ctx.shadow_rays_visible(v["p"][i[j]], sub.ng[j], w[i[j]], dist[i[j]])
        if categories is None:
            PK.add_rows(splat, pixel[i[j]][vis], contrib[j][vis])
            return
        k = i[j[vis]]
        seen = BSDF(self.scene.materials, v["mat"][k], w[k], v["ng"][k], v["ns"][k], v["uv"][k])
        rows, slots = categories.technique_rows(True, pixel[k], v["rough"][k], v["light_state"][k], v["length"][k] == 1)
        categories.add_split(splat, rows, slots, contrib[j[vis]], lobe_split(seen, v["wo"][k]))
        categories.add_seen(pixel[k], seen)

    # -- camera subpaths ---------------------------------------------------------------------------
    def emission_weight(self, emitter, y, w_out, x_prev, t, dvcm, dvc, length, specular):
        """MIS weight of a camera subpath that hits an emitter (eq. 50): 1 / (1 + w_camera).
        Seen directly it is 1.  With merging but no connections (bpm) only purely specular
        camera paths keep it (merging handles the rest, as in SmallVCM); light tracing alone
        keeps only the directly visible emitters."""
        if self.lt_only:
            return np.where(length == 1, 1.0, 0.0)
        if self.use_vm and not self.use_vc:
            return np.where((length == 1) | specular, 1.0, 0.0)
        direct, epdf, cos_l, _, finite = self.emitter_pdfs(emitter, y, w_out, x_prev)
        c = self.mis(np.maximum(cos_l, 1e-12))
        dvcm_hit = np.where(finite, dvcm * self.mis(t * t) / c, dvcm)
        dvc_hit = np.where(finite, dvc / c, dvc)
        w_cam = self.mis(direct) * dvcm_hit + self.mis(epdf) * dvc_hit
        return np.where(length == 1, 1.0, 1.0 / (1.0 + w_cam))

    def trace_camera(self, pixels, rng, lv, names=(), sampler=None):
        """One camera subpath per entry of ``pixels``: its radiance, or with lighting passes
        ``names`` (Combined, the passes), each contribution filed by its camera-side end
        (core.path_categories).  ``sampler`` (core.qmc.PathSampler, row i the pass's sample
        of ``pixels[i]``): the camera, light, BSDF and roulette numbers of the subpath's
        vertices, as the path tracer's; without it they come from ``rng``."""
        ctx = self.ctx
        L = ctx.lights
        lt = L.lights
        mats = self.scene.materials
        n = len(pixels)
        dims = ctx.camera.sample_dimensions
        o, d, tmax = ctx.camera.primary(pixels, sampler.camera(dims) if sampler is not None else rng.random((n, dims)))
        categories = PathCategories(n) if names else None
        radiance = np.zeros((n if categories is None else n * SLOTS, 3))
        beta = np.ones((n, 3))
        path = np.arange(n)
        light_path = pixels % self.n_light
        ray_o, ray_d = o, d
        dvcm, dvc, dvm = np.zeros(n), np.zeros(n), np.zeros(n)    # set at the first hit (first_camera_vertex)
        prev = o.copy()
        spec = np.ones(n, bool)       # every bounce so far was specular
        # The previous vertex's BSDF and delta flag, for lamps hidden from some ray types.
        hides = L.hides_any
        prev_bsdf, prev_delta = None, np.ones(n, bool)
        length = 1
        while len(path) and length <= self.max_len:
            # A stop check per bounce: with merging, one bounce of a chunk can take ~0.5 s
            # (bench section 8 measured 1.8 s to stop with one check per chunk).
            self.poll()
            lens = np.full(len(path), length)
            # The rows of what this segment sees of the emitters (and of the world).
            if categories is None:
                emission_rows = world_rows = path
            else:
                emission_rows, world_rows = categories.emission_rows(length - 1, path)
                world_rows = emission_rows if world_rows is None else world_rows
            hits = ctx.accel.intersect(o, d, tmax)
            # Lamps along the segment (they do not block rays, as in Cycles).
            lamp, t_lamp, lamp_rad, _ = L.intersect_lamps(o, d, hits.t)
            if length == 1 and lt.count:
                lamp = np.where((lamp >= 0) & lt.visible_camera[np.maximum(lamp, 0)], lamp, -1)
            on = np.nonzero(lamp >= 0)[0]
            if len(on):
                y = o[on] + d[on] * t_lamp[on][:, None]
                w = self.emission_weight(lamp[on], y, -d[on], prev[on], t_lamp[on], dvcm[on], dvc[on], lens[on],
                                         spec[on])
                contrib = beta[on] * lamp_rad[on] * w[:, None]
                if hides and length > 1:
                    contrib *= lamp_visibility(L, lamp[on], on, d, prev_bsdf, prev_delta)
                PK.add_rows(radiance, emission_rows[on], contrib)
            esc = np.nonzero(~hits.hit)[0]
            if len(esc):
                rad, _, suns = L.escaped(d[esc])
                contrib = np.zeros((len(esc), 3))
                if L.has_world:
                    em = np.full(len(esc), len(L.prob) - 1)
                    w = self.emission_weight(em, o[esc], -d[esc], prev[esc], np.ones(len(esc)), dvcm[esc], dvc[esc],
                                             lens[esc], spec[esc])
                    contrib += rad * w[:, None]
                for li, (inside, sun_rad, _) in zip(np.nonzero((lt.kind == LIGHT_SUN) & ~L.lamp_delta)[0], suns):
                    em = np.full(len(esc), li)
                    w = self.emission_weight(em, o[esc], -d[esc], prev[esc], np.ones(len(esc)), dvcm[esc], dvc[esc],
                                             lens[esc], spec[esc])
                    sun = np.where(inside[:, None], sun_rad[None, :] * w[:, None], 0.0)
                    if hides and length > 1 and L.lamp_hidden[li]:
                        sun *= lamp_visibility(L, em, esc, d, prev_bsdf, prev_delta)
                    contrib += sun
                PK.add_rows(radiance, world_rows[esc], beta[esc] * contrib)
            s = np.nonzero(hits.hit)[0]
            if len(s) == 0:
                break
            o, d, beta, path, light_path = o[s], d[s], beta[s], path[s], light_path[s]
            dvcm, dvc, dvm, prev, lens, spec = dvcm[s], dvc[s], dvm[s], prev[s], lens[s], spec[s]
            emission_rows = emission_rows[s]
            prim = hits.prim[s]
            t = hits.t[s]
            p, ng, ns, mat, uv = ctx.surface(prim, hits.u[s], hits.v[s], with_uv=True)
            wo = -d
            bsdf = BSDF(mats, mat, wo, ng, ns, uv)
            cos_in = np.maximum(bsdf.cos_shading(wo), 1e-12)
            # Emissive triangles (before the vertex update: the weight applies its own).
            emission = L.emission_of(prim)
            e = np.nonzero(np.any(emission > 0, axis=1))[0]
            if len(e):
                em = len(lt.names) + np.searchsorted(L.tri_ids, prim[e])
                w = self.emission_weight(em, p[e], wo[e], prev[e], t[e], dvcm[e], dvc[e], lens[e], spec[e])
                PK.add_rows(radiance, emission_rows[e], beta[e] * emission[e] * w[:, None])
            if categories is not None and length == 1:
                categories.first_hit(path, bsdf)
            if self.lt_only or length >= self.max_len:
                break
            if length == 1:
                dvcm, dvc, dvm = self.first_camera_vertex(ray_o[s], ray_d[s], t, cos_in)
            else:
                dvcm, dvc, dvm = self.arrive(dvcm, dvc, dvm, t, cos_in)
            nd = np.nonzero(~bsdf.delta_only)[0]
            if len(nd):
                if self.use_vc:
                    u_light = (sampler.bounce(length - 1, qmc.LIGHT, path[nd], 3) if sampler is not None
                               else rng.random((len(nd), 3)))
                    self.next_event(bsdf, nd, p, ng, beta, path, dvcm, dvc, radiance, u_light, length, categories)
                    self.connect(bsdf, nd, p, ng, beta, path, light_path, dvcm, dvc, length, lv,
                                 radiance, categories)
                if self.use_vm and len(lv):
                    self.merge(bsdf, nd, p, beta, path, dvcm, dvm, length, lv, radiance, categories)
            u_bsdf = sampler.bounce(length - 1, qmc.BSDF, path, 3) if sampler is not None else rng.random((len(s), 3))
            wi, weight, pdf_dir, delta = bsdf.sample(u_bsdf)
            if categories is not None:
                categories.bounce(length - 1, path, bsdf, wi, delta)
            dvcm, dvc, dvm = self.scatter_update(bsdf, wi, pdf_dir, delta, dvcm, dvc, dvm)
            beta = beta * weight
            alive = np.any(beta > 0, axis=1) & np.all(np.isfinite(beta), axis=1)
            if length >= int(self.settings.rr_depth):
                u_rr = sampler.bounce(length - 1, qmc.ROULETTE, path, 1)[:, 0] if sampler is not None else None
                beta, alive = russian_roulette(beta, rng, alive, u=u_rr)
            a = np.nonzero(alive)[0]
            o = ctx.accel.spawn(p[a], ng[a], wi[a])
            d, beta, path, light_path = wi[a], beta[a], path[a], light_path[a]
            dvcm, dvc, dvm, prev, spec = dvcm[a], dvc[a], dvm[a], p[a], spec[a] & delta[a]
            prev_bsdf, prev_delta = (bsdf.view(a) if hides else None), delta[a]
            tmax = np.full(len(a), np.inf)
            length += 1
        return radiance if categories is None else categories.finish(radiance, names)

    def next_event(self, bsdf, rows, p, ng, beta, path, dvcm, dvc, radiance, u_light, length=1, categories=None):
        """eq. 44: light sampling at a camera vertex, weighted against BSDF sampling (w_light)
        and against all techniques that end the light subpath here (w_camera); ``u_light``:
        the rows' light-sample numbers (len(rows), 3).  ``length``:
        the camera vertices' index (1: the first hit), for ``categories`` (the lighting
        passes, core.path_categories)."""
        L = self.ctx.lights
        if L.empty or self.max_len < 2:
            return
        ls = L.sample(p[rows], u_light)
        sub = bsdf.view(rows)
        hidden = L.emitter_hidden(ls.emitter) if L.hides_any else None
        f, pdf_dir, pdf_rev, cos_x = sub.eval(ls.wi, self._hiding(hidden), reverse=True, with_cos=True)
        ok = (ls.pdf > 0) & np.any(f > 0, axis=1) & np.any(ls.radiance > 0, axis=1)
        i = np.nonzero(ok)[0]
        if len(i) == 0:
            return
        r = rows[i]
        wi = ls.wi[i]
        y = p[r] + wi * np.where(np.isfinite(ls.dist[i]), ls.dist[i], 0.0)[:, None]
        _, epdf, cos_l, delta, finite = self.emitter_pdfs(ls.emitter[i], y, -wi, p[r])
        pdf_rev = pdf_rev[i]
        # SmallVCM's directPdfW of a delta point light is d^2 (our radiance holds the 1/d^2).
        d_pdf = np.where(delta & finite, ls.pdf[i] * ls.dist[i] ** 2, ls.pdf[i])
        w = self.nee_weight(pdf_dir[i], pdf_rev, ls.pdf[i], d_pdf, epdf, cos_x[i], cos_l, delta, dvcm[r], dvc[r])
        contrib = beta[r] * f[i] * ls.radiance[i] * (w * cos_x[i] / ls.pdf[i])[:, None]
        vis = self.ctx.light_samples_visible(p[r], ng[r], wi, ls.dist[i], ls.emitter[i])
        if categories is None:
            PK.add_rows(radiance, path[r][vis], contrib[vis])
            return
        v = np.nonzero(vis)[0]
        at = sub.view(i[v])
        out, slots = categories.technique_rows(length == 1, path[r[v]], at.rough_glass_only, NO_VERTEX, True)
        categories.add_split(radiance, out, slots, contrib[v], lobe_split(at, wi[v]) if slots is not None else None)

    def connect(self, bsdf, rows, p, ng, beta, path, light_path, dvcm, dvc, length, lv, radiance, categories=None):
        """eq. 40: connect camera vertices to every vertex of their light subpath (with
        ``categories``, filed as next_event's)."""
        if len(lv) == 0:
            return
        lp = light_path[rows]
        owner, j = ragged_pairs(lv.count[lp], lv.start[lp])
        keep = lv.length[j] + 1 + length <= self.max_len
        owner, j = owner[keep], j[keep]
        if len(j) == 0:
            return
        mats = self.scene.materials
        to_surface, no_dist = np.ones(len(lv), bool), np.zeros(len(lv))
        for lo in range(0, len(j), 1 << 18):
            oi, lj = owner[lo:lo + (1 << 18)], j[lo:lo + (1 << 18)]
            r = rows[oi]
            w, dist2 = np.empty((len(lj), 3)), np.empty(len(lj))
            PK.unit_directions(p, r, lv.p, lj, w, dist2)
            cam = bsdf.view(r)
            f_c, pdf_c, pdf_c_rev, cos_c = cam.eval(w, reverse=True, with_cos=True)
            f_l = np.zeros((len(lj), 3))
            pdf_l, pdf_l_rev, cos_l = np.zeros(len(lj)), np.zeros(len(lj)), np.zeros(len(lj))
            for sel, lb in lv.bsdf_views(mats, lj, self.poll):
                f_l[sel], pdf_l[sel], pdf_l_rev[sel], cos_l[sel] = lb.eval(
                    -w[sel], self._hiding(lv.hidden[lj[sel]], IMPORTANCE), reverse=True, with_cos=True)
            contrib, ok = np.empty((len(lj), 3)), np.empty(len(lj), bool)
            PK.connection_terms(r, lj, beta, lv.beta, f_c, f_l, pdf_c, pdf_l, pdf_c_rev, pdf_l_rev, cos_c, cos_l,
                                dist2, lv.dvcm, lv.dvc, dvcm, dvc, self.power, self.mis_vm, contrib, ok)
            k = np.nonzero(ok)[0]
            if len(k) == 0:
                continue
            vis = self.ctx.accel.segments_visible(p, ng, r[k], lv.p, no_dist, lv.p, lv.ng, to_surface, lj[k])
            if categories is None:
                PK.add_rows(radiance, path[r[k]][vis], contrib[k][vis])
                continue
            k = k[vis]
            at = cam.view(k)
            light_side = light_state_after(lv.light_state[lj[k]], lv.rough[lj[k]])
            out, slots = categories.technique_rows(length == 1, path[r[k]], at.rough_glass_only, light_side, False)
            categories.add_split(radiance, out, slots, contrib[k], lobe_split(at, w[k]) if slots is not None else None)

    def merge(self, bsdf, rows, p, beta, path, dvcm, dvm, length, lv, radiance, categories=None):
        """eq. 47: merge camera vertices with the light vertices within the pass radius.  With
        ``categories`` (the lighting passes) the merged path is the camera subpath and the
        light vertices before the one merged with (core.path_categories)."""
        qi, lj, _ = pairs_within(p[rows], self.radius, lv.p, lv.tree)
        keep = lv.length[lj] + length <= self.max_len
        qi, lj = qi[keep], lj[keep]
        if len(qi) == 0:
            return
        r = rows[qi]
        cam = bsdf.view(r)
        w_in = lv.wo[lj]
        f_c, pdf_c, pdf_c_rev = cam.eval(w_in, self._hiding(lv.hidden[lj]), reverse=True)
        cos_ratio = cam.density_cos_ratio(w_in)
        if categories is None:
            PK.add_merges(radiance, path, r, lj, beta, lv.beta, f_c, pdf_c, pdf_c_rev, cos_ratio, lv.dvcm, lv.dvm,
                          dvcm, dvm, self.power, self.mis_vc, self.vm_norm)
            return
        out, slots = categories.technique_rows(length == 1, path[r], cam.rough_glass_only, lv.light_state[lj],
                                               lv.length[lj] == 1)
        # add_merges adds pair k into target[rows[k]]: with one row of camera quantities per
        # pair, each pair goes to its own slot.
        pair = np.arange(len(r))
        if slots is None:
            shares = [(out, f_c)]
        else:
            split = lobe_split(cam, w_in)
            shares = [(out + slots + lobe, np.ascontiguousarray(f_c * split[:, lobe])) for lobe in range(3)]
        camera_beta, camera_dvcm, camera_dvm = beta[r], dvcm[r], dvm[r]
        for target, f in shares:
            PK.add_merges(radiance, target, pair, lj, camera_beta, lv.beta, f, pdf_c, pdf_c_rev, cos_ratio, lv.dvcm,
                          lv.dvm, camera_dvcm, camera_dvm, self.power, self.mis_vc, self.vm_norm)
