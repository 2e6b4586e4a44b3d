"""Aiming caustic photons at the surfaces that can make caustics (Jensen's projection maps).

A caustic photon (LS+D) must hit a specular surface first; a photon whose first hit is
diffuse is traced and thrown away.  With a small glass object under a point light that is
~99% of the work.  Jensen (2001, section 5.2, "projection maps") emits caustic photons
only in the directions of specular objects.  We do it with bounding spheres:

  * ``SpecularTargets.from_scene`` groups the triangles whose material can scatter
    specularly (a superset: anything with a delta lobe somewhere) into connected surfaces
    and bounds each by a sphere (at most MAX_TARGETS; more components share grid cells);
  * from an emission point x, a direction is drawn by choosing sphere j with probability
    Omega_j / sum Omega and a direction uniformly in the cone it subtends (Omega_j its
    solid angle).  The cones may overlap, so the density is the mixture
        p(w | x) = (number of cones containing w) / sum_j Omega_j(x);
  * for emitters at infinity (sun, world), the direction keeps its law and the origin on
    the emission disc is drawn inside the spheres' projections onto the disc, with
        p(o) = (number of projected discs containing o) / (pi sum_j r_j^2).

The photon's flux is the emission's own flux times p_emission / p_aimed (importance
sampling, so the caustic map stays unbiased).  Every direction that can reach a specular
surface first lies inside some cone, so nothing is lost: the aimed photons only skip the
directions whose first hit cannot start a caustic path.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .bsdf import DELTA_ALPHA
from .sampling import orthonormal_basis, to_world, uniform_cone

MAX_TARGETS = 32
ROW_CHUNK = 1 << 14        # photons per block: (block, targets, 3) arrays stay small


def may_scatter_specularly(materials) -> np.ndarray:
    """Materials that have a delta lobe for some texture value: glass, and smooth metal or
    specular layers (textured roughness or metallic counts as possibly smooth / metallic).
    A superset is safe (it only aims some photons at surfaces that end up diffuse)."""
    n = len(materials.roughness)

    def textured(name):
        col = getattr(materials, name, None)
        return np.zeros(n, bool) if col is None or len(col) != n else col >= 0

    rough = materials.roughness.astype(np.float64)
    smooth = (rough * rough < DELTA_ALPHA) | textured("roughness_tex")
    layered = (materials.metallic > 0) | (materials.specular > 0) | textured("metallic_tex")
    return (materials.transmission > 0) | (smooth & layered)


@dataclass
class SpecularTargets:
    centre: np.ndarray   # (M, 3)
    radius: np.ndarray   # (M,)

    @property
    def count(self) -> int:
        return len(self.radius)

    @classmethod
    def from_scene(cls, scene) -> "SpecularTargets":
        geo = scene.geometry
        if geo.count == 0:
            return cls(np.zeros((0, 3)), np.zeros(0))
        specular = may_scatter_specularly(scene.materials)
        verts = geo.vertices[specular[geo.material]].astype(np.float64)          # (S, 3, 3)
        placed = cls._placed_spheres(geo, specular)
        if placed is None:
            if len(verts) == 0:
                return cls(np.zeros((0, 3)), np.zeros(0))
            return cls._of_triangles(verts)
        # Instanced specular meshes: each instance's spheres placed from its mesh's, beside
        # the flat rows' own; too many share a grid cell's enclosing sphere.
        flat = cls._of_triangles(verts, merge=False) if len(verts) else cls(np.zeros((0, 3)), np.zeros(0))
        centre = np.concatenate([flat.centre, placed.centre])
        radius = np.concatenate([flat.radius, placed.radius])
        if len(radius) > MAX_TARGETS:
            return cls._enclosing(centre, radius, cls._merge_by_grid(centre, np.arange(len(radius))))
        return cls(centre, radius)

    @classmethod
    def _of_triangles(cls, verts, merge=True) -> "SpecularTargets":
        """Spheres around the connected surfaces of world-space triangles (S,3,3) float64:
        triangles sharing a vertex position belong together; more than MAX_TARGETS share
        grid cells (unless ``merge`` is False)."""
        # scipy.sparse here, not at the top: a render that targets no photons imports none of it.
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components
        _, vid = np.unique(verts.reshape(-1, 3), axis=0, return_inverse=True)
        vid = vid.reshape(-1)
        tri = np.repeat(np.arange(len(verts)), 3)
        n_tri, n_vert = len(verts), int(vid.max()) + 1
        graph = coo_matrix((np.ones(len(tri)), (tri, n_tri + vid)), shape=(n_tri + n_vert,) * 2)
        n_comp, label = connected_components(graph, directed=False)
        comp = label[:n_tri]
        _, comp = np.unique(comp, return_inverse=True)
        if merge and comp.max() + 1 > MAX_TARGETS:
            comp = cls._merge_by_grid(verts.mean(axis=1), comp)
        return cls._spheres(verts, comp)

    @classmethod
    def _placed_spheres(cls, geo, specular):
        """The spheres of the instances of meshes with specular triangles (None: the geometry
        has none): each mesh's connected surfaces bounded once in local space, every instance's
        sphere its centre through the matrix and its radius times the matrix's largest
        stretch (its spectral norm), so it encloses the placed surface without placing it."""
        inst = geo.instances
        if inst is None or not inst.count:
            return None
        centres, radii = [], []
        for m in range(inst.meshes):
            a, b = int(inst.mesh_first[m]), int(inst.mesh_first[m + 1])
            rows = np.nonzero(specular[inst.material[a:b]])[0]
            which = np.nonzero(inst.mesh == m)[0]
            if not len(rows) or not len(which):
                continue
            local = cls._of_triangles(inst.vertices[a:b][rows].astype(np.float64), merge=False)
            matrices = inst.to_world[which]
            centre = np.einsum("kij,cj->kci", matrices[:, :3, :3], local.centre) + matrices[:, None, :3, 3]
            stretch = np.linalg.norm(matrices[:, :3, :3], ord=2, axis=(1, 2))
            radius = stretch[:, None] * local.radius[None, :]
            # The placed corners are rounded to float32: the same slack as _spheres'.
            radius = radius * (1.0 + 1e-4) + 1e-6 * (np.abs(centre).max(axis=2) + radius)
            centres.append(centre.reshape(-1, 3))
            radii.append(radius.reshape(-1))
        if not centres:
            return None
        return cls(np.concatenate(centres), np.concatenate(radii))

    @classmethod
    def _enclosing(cls, centre, radius, group) -> "SpecularTargets":
        """One sphere per group enclosing the group's spheres."""
        m = group.max() + 1
        lo, hi = np.full((m, 3), np.inf), np.full((m, 3), -np.inf)
        np.minimum.at(lo, group, centre - radius[:, None])
        np.maximum.at(hi, group, centre + radius[:, None])
        middle = 0.5 * (lo + hi)
        reach = np.linalg.norm(centre - middle[group], axis=1) + radius
        out = np.zeros(m)
        np.maximum.at(out, group, reach)
        return cls(middle, out * (1.0 + 1e-9))

    @staticmethod
    def _merge_by_grid(centroids, comp):
        """Too many components: group them by the grid cell of their centre."""
        per_comp = np.zeros((comp.max() + 1, 3))
        np.add.at(per_comp, comp, centroids)
        per_comp /= np.bincount(comp)[:, None]
        lo, hi = per_comp.min(axis=0), per_comp.max(axis=0)
        cells = max(1, int(np.floor(MAX_TARGETS ** (1 / 3))))
        cell = np.clip(((per_comp - lo) / np.maximum(hi - lo, 1e-300) * cells).astype(np.int64), 0, cells - 1)
        key = (cell[:, 0] * cells + cell[:, 1]) * cells + cell[:, 2]
        _, group = np.unique(key, return_inverse=True)
        return group.reshape(-1)[comp]

    @classmethod
    def _spheres(cls, verts, comp):
        m = comp.max() + 1
        pts = verts.reshape(-1, 3)
        owner = np.repeat(comp, 3)
        lo = np.full((m, 3), np.inf)
        hi = np.full((m, 3), -np.inf)
        np.minimum.at(lo, owner, pts)
        np.maximum.at(hi, owner, pts)
        centre = 0.5 * (lo + hi)
        dist = np.linalg.norm(pts - centre[owner], axis=1)
        radius = np.zeros(m)
        np.maximum.at(radius, owner, dist)
        # A little slack: float32 vertices, and the tracer's ray offsets.
        radius = radius * (1.0 + 1e-4) + 1e-6 * (np.abs(centre).max(axis=1) + radius)
        return cls(centre, radius)

    def widened(self, margin: float) -> "SpecularTargets":
        """The same spheres, each radius grown by ``margin``: every line passing within
        ``margin`` of a point x that reaches a sphere has its direction inside the cone of
        the widened sphere seen from x (aiming the lines of Soft Falloff lamps, core.photons)."""
        return SpecularTargets(self.centre, self.radius + float(margin))

    # -- directions from points at finite distance --------------------------------------------
    def _cones(self, x):
        axis = self.centre[None, :, :] - x[:, None, :]
        dist = np.linalg.norm(axis, axis=2)
        inside = dist <= self.radius[None, :]
        axis = axis / np.where(dist > 0, dist, 1.0)[:, :, None]
        sin2 = np.minimum(1.0, (self.radius[None, :] / np.where(dist > 0, dist, 1.0)) ** 2)
        cos_max = np.where(inside, -1.0, np.sqrt(1.0 - sin2))
        return axis, cos_max, 2.0 * np.pi * (1.0 - cos_max)

    def solid_angle(self, x: np.ndarray) -> np.ndarray:
        """The sum over the spheres of the solid angle each subtends from points x (N,3):
        the measure aimed directions are spread over (an upper bound of their union's)."""
        return self._cones(x)[2].sum(axis=1)

    def sample_direction(self, x: np.ndarray, u: np.ndarray):
        """Directions from points x (N,3) towards the spheres with u (N,3): (w, pdf)."""
        w = np.zeros((len(x), 3))
        pdf = np.zeros(len(x))
        for lo in range(0, len(x), ROW_CHUNK):
            hi = min(lo + ROW_CHUNK, len(x))
            axis, cos_max, omega = self._cones(x[lo:hi])
            total = omega.sum(axis=1)
            cdf = np.cumsum(omega, axis=1) / total[:, None]
            j = np.minimum((cdf < u[lo:hi, 0:1]).sum(axis=1), self.count - 1)
            rows = np.arange(hi - lo)
            a = axis[rows, j]
            t, s = orthonormal_basis(a)
            wj = to_world(uniform_cone(u[lo:hi, 1:3], cos_max[rows, j]), t, s, a)
            inside = np.einsum("nmc,nc->nm", axis, wj) >= cos_max
            inside[rows, j] = True          # its own cone, whatever the rounding says
            w[lo:hi] = wj
            pdf[lo:hi] = inside.sum(axis=1) / total
        return w, pdf

    # -- origins on the emission disc of a light at infinity ----------------------------------
    def sample_disc_offset(self, wdir: np.ndarray, centre: np.ndarray, u: np.ndarray):
        """For photons travelling along -wdir from the disc through ``centre`` (normal
        wdir, basis orthonormal_basis(wdir)): 2-D offsets on the disc inside the spheres'
        projections, and their density per unit disc area."""
        t, s = orthonormal_basis(wdir)
        off = np.zeros((len(wdir), 2))
        pdf = np.zeros(len(wdir))
        area = np.pi * np.sum(self.radius ** 2)
        cdf = np.cumsum(self.radius ** 2) / np.sum(self.radius ** 2)
        for lo in range(0, len(wdir), ROW_CHUNK):
            hi = min(lo + ROW_CHUNK, len(wdir))
            rel = self.centre[None, :, :] - centre[None, None, :]
            proj = np.stack([np.einsum("nmc,nc->nm", rel, t[lo:hi]),
                             np.einsum("nmc,nc->nm", rel, s[lo:hi])], axis=2)   # (n, M, 2)
            j = np.minimum(np.searchsorted(cdf, u[lo:hi, 0], side="right"), self.count - 1)
            rows = np.arange(hi - lo)
            r = self.radius[j] * np.sqrt(u[lo:hi, 1])
            phi = 2.0 * np.pi * u[lo:hi, 2]
            o = proj[rows, j] + np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)
            covered = np.sum((o[:, None, :] - proj) ** 2, axis=2) <= self.radius[None, :] ** 2
            covered[rows, j] = True
            off[lo:hi] = o
            pdf[lo:hi] = covered.sum(axis=1) / area
        return off, pdf, t, s
