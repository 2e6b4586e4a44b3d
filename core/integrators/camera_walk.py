"""Camera paths: the path tracer, and the photon-based integrators' walk to a "diffuse" vertex.

Camera rays follow delta (specular) bounces by recursion.  At a glossy vertex (roughness
below GLOSSY_ROUGHNESS and mostly non-diffuse) the path continues as in a path tracer,
with light sampling and MIS (the lecture's heuristic: density estimation blurs glossy
reflections), and on rough glass at any roughness (``BSDF.rough_glass_only``).  Any other
non-delta vertex is *terminal*: the walk hands it to the
integrator (final gathering in pm, a visible point in ppm/sppm), with the BSDF restricted
to its non-delta lobes and the throughput divided by P_nd, the probability the one-sample
lobe choice gave those lobes.  Emission seen along the way is added to ``radiance``.

In media (core.media) the path tracer scatters on at every medium vertex.  A photon-based
walk (``on_medium``) ends its path at the first one instead: the vertex takes its light
sample (and the equiangular one) without the phase-sampling MIS partner, as the terminal
surface vertices take theirs, and hands the vertex to ``on_medium`` for the rest (pm's volume
photon maps); terminal surface vertices get their medium stack.
"""
from __future__ import annotations

import numpy as np

from ..bsdf import BSDF, LOBE_TRANSLUCENT
from .. import media_kernels as MK
from .. import path_kernels as PK
from .. import qmc
from ..path_categories import SLOTS
from .. import subsurface
from .common import collect_emission, medium_next_event, next_event

GLOSSY_ROUGHNESS = 0.3


def walk(ctx, settings, pixels, rng, on_terminal=None, categories=None, on_medium=None, terminal_walks=False,
         sampler=None):
    """Trace one camera path per entry of ``pixels``.  ``on_terminal(bsdf, p, ng, beta, rows,
    depth)`` receives the terminal vertices (``rows`` index the returned radiance array,
    ``beta`` already includes 1 / P_nd).  Without ``on_terminal`` no vertex is terminal:
    every non-delta vertex samples a light and the path goes on, which is the path tracer.
    Russian roulette from rr_depth on (survival min(1, sqrt(max_rgb(throughput))),
    core.path_kernels.continue_paths).  Returns the
    radiance the walk itself gathered; with ``categories`` (core.light_passes.PathCategories,
    the lighting passes) its rows are those of the categories' slots, SLOTS per path.
    ``on_medium(d, g, x, beta, rows, stack)`` (with ``on_terminal``, in scenes with media)
    receives the medium vertices (x reached along d, anisotropy g, throughput beta, medium
    stacks), where the paths end; ``on_terminal`` then also gets ``stack=`` (the terminal
    vertices' medium stacks).  ``terminal_walks`` (with ``on_terminal``): rows whose lobe
    choice picks a subsurface lobe random-walk as in the path tracer, and their exits are
    terminal vertices (white Lambert BSDFs, core.subsurface.exit_bsdf), handed to
    ``on_terminal`` with ``walk_exit=True`` (a caller that keeps the vertices and rebuilds
    their BSDFs later needs to tell them apart: ppm's visible points).  ``sampler`` (core.
    qmc.PathSampler of these paths) gives the camera sample, every surface vertex's light
    and BSDF numbers and every vertex's roulette number (medium vertices' and walk exits'
    too); the rest (media's distances, phase and light samples, subsurface walks) and a walk
    without one draw from ``rng``."""
    mats = ctx.scene.materials
    max_depth = int(settings.max_depth)
    rr_depth = int(settings.rr_depth)
    n = len(pixels)
    dims = ctx.camera.sample_dimensions
    o, d, tmax = ctx.camera.primary(pixels, sampler.camera(dims) if sampler is not None else rng.random((n, dims)))
    radiance = np.zeros((n if categories is None else n * SLOTS, 3))
    beta = np.ones((n, 3))
    path = np.arange(n)
    prev_pdf = np.zeros(n)
    prev_delta = np.ones(n, bool)     # the camera ray counts as a delta "bounce"
    prev_p = o.copy()
    # The previous vertex's BSDF, for lamps hidden from some ray types (collect_emission
    # classifies the bounce that reached the lamp); kept only when some lamp is.
    prev_bsdf = None
    # In scenes with media (core.media) every path carries its medium stack, and vertices in a
    # medium (scattering events) join the surface vertices after the BSDF sampling below.
    media = ctx.media
    stack = media.camera_stacks(n) if media is not None else None
    # With the lighting passes a medium vertex is a scattering vertex of its own kind: the
    # first one makes the path the Volume passes' (core.path_categories).  pm's walks, which
    # end at medium vertices, do not split their light there (core.render).
    assert on_medium is None or categories is None, "pm's lighting passes are not split in media (core.render)"
    # Subsurface random walks (core.subsurface) in the path tracer and, with terminal_walks,
    # in a photon-based walk, whose walks end at their exits; the other walks render the
    # subsurface share as diffuse (core.render warns).  In the lighting passes a walk is a
    # Diffuse bounce, as in Cycles: its exit's light samples are Diffuse Direct at the first
    # hit, what follows Diffuse Indirect.
    walks = ((on_terminal is None or terminal_walks) and subsurface.has_subsurface(mats)
             and subsurface.available())
    for k in range(max_depth + 2):
        if len(path) == 0:
            break
        hits = ctx.accel.intersect(o, d, tmax)
        rows, world_rows = (path, None) if categories is None else categories.emission_rows(k, path)
        # Volume emission on the way is filed as emitters hit by this bounce's rays are.
        medium = media.propagate(o, d, tmax, hits, stack, beta, rows, radiance, rng) if media is not None else None
        if medium is not None:
            hits, beta = medium.hits, medium.beta
        surf = np.nonzero(collect_emission(ctx, k, o, d, hits, rows, beta, prev_pdf, prev_delta, prev_p,
                                           radiance, prev_bsdf, world_rows, medium))[0]
        if medium is not None and k <= max_depth:
            # The equiangular point's light sample (core.media_kernels), MIS-weighted already.
            eq = np.nonzero(np.isfinite(medium.t_equiangular))[0]
            if len(eq):
                eq_rows = path[eq] if categories is None else categories.medium_light_rows(k, path[eq])
                medium_next_event(ctx, d[eq], medium.equiangular_g[eq], o[eq] + d[eq] * medium.t_equiangular[eq, None],
                                  medium.equiangular_beta[eq], eq_rows, medium.equiangular_stack[eq], radiance, rng,
                                  choice=medium.equiangular_choice[eq], mis=on_medium is None)
        if k > max_depth or (len(surf) == 0 and (medium is None or not np.any(medium.scattered))):
            break
        p, ng, ns, mat, uv = ctx.surface(hits.prim[surf], hits.u[surf], hits.v[surf], with_uv=True)
        b = beta[surf]
        pid = path[surf]
        bsdf = BSDF(mats, mat, -d[surf], ng, ns, uv)
        rows, lobes = (pid, None) if categories is None else categories.light_rows(k, pid, bsdf)
        if categories is not None and k == 0:
            categories.first_hit(pid, bsdf)
        corrected = media is None
        if walks:
            # The subsurface lobe leaves the BSDF; rows whose lobe choice picks it walk
            # (below) instead of continuing from here.
            bsdf, q_subsurface, entry_weight = subsurface.split(bsdf, mats)
            # The walks' exits join the next bounce without a BSDF of the surface rows': lamps
            # hidden from some ray types are then left to light sampling, as in media.
            corrected = corrected and not (ctx.lights.hides_any and np.any(q_subsurface > 0.0))
        if on_terminal is None:
            next_event(ctx, bsdf, p, ng, b, rows, radiance, rng, visibility_corrected=corrected, lobes=lobes,
                       stack=stack[surf] if media is not None else None,
                       u_light=sampler.bounce(k, qmc.LIGHT, pid, 3) if sampler is not None else None)
        u_bsdf = sampler.bounce(k, qmc.BSDF, pid, 3) if sampler is not None else rng.random((len(surf), 3))
        wi, weight, pdf, delta = bsdf.sample(u_bsdf)
        # The rows that walk (none without subsurface).
        entering = subsurface.entering(q_subsurface, u_bsdf[:, 0]) if walks else np.zeros(0, np.int64)
        walked = len(entering) > 0
        if on_terminal is None:
            terminal = np.zeros(len(surf), bool)
        else:
            # Diffuse-like share: the diffuse and the translucent lobe.  The rows that walk
            # (below) are neither glossy nor terminal here.
            diffuse_like = bsdf.p[:, 0] + bsdf.p[:, LOBE_TRANSLUCENT]
            scattered = ~delta
            scattered[entering] = False
            glossy = scattered & (((mats.roughness[mat] < GLOSSY_ROUGHNESS) & (diffuse_like < 0.5))
                                  | bsdf.rough_glass_only)
            terminal = scattered & ~glossy
            if np.any(glossy):
                g = np.nonzero(glossy)[0]
                next_event(ctx, bsdf.view(g), p[g], ng[g], b[g], rows[g], radiance, rng,
                           visibility_corrected=corrected, lobes=lobes,
                           stack=stack[surf[g]] if media is not None else None)
            if np.any(terminal):
                t = np.nonzero(terminal)[0]
                nd, p_nd = bsdf.view(t).nondelta()
                scale = b[t] / np.where(p_nd > 0, p_nd, 1.0)[:, None]
                if media is None:
                    on_terminal(nd, p[t], ng[t], scale, pid[t], k)
                else:
                    on_terminal(nd, p[t], ng[t], scale, pid[t], k, stack=stack[surf[t]])
        if categories is not None:
            # The rows that walk bounce at their exits (below), not by the sampled wi.
            bounced = np.setdiff1d(np.arange(len(surf)), entering) if walked else slice(None)
            categories.bounce(k, pid[bounced], bsdf.view(bounced) if walked else bsdf,
                              wi[bounced], delta[bounced])
        terminal[entering] = True
        cont = np.nonzero(~terminal)[0]
        if medium is not None:
            # Surface rows first, then the medium vertices (ng 0: no ray offset there).
            vertex_stack = stack[surf]
            entry_stack = vertex_stack[entering] if walked else None
            media.cross_bounces(vertex_stack, np.arange(len(surf)), mat, ng, -d[surf], wi)
            scat = np.nonzero(medium.scattered)[0]
            if len(scat):
                pm_ = o[scat] + d[scat] * hits.t[scat, None]
                scat_rows = path[scat] if categories is None else categories.medium_light_rows(k, path[scat])
                medium_next_event(ctx, d[scat], medium.phase_g[scat], pm_, beta[scat], scat_rows, stack[scat], radiance,
                                  rng, distance_weight=lambda emitter: medium.light_weight(scat, emitter),
                                  mis=on_medium is None)
                if categories is not None:
                    categories.medium_bounce(k, path[scat])
            if len(scat) and on_medium is not None:
                on_medium(d[scat], medium.phase_g[scat], pm_, beta[scat], path[scat], stack[scat])
            elif len(scat):
                wi_m, pdf_m = np.empty((len(scat), 3)), np.empty(len(scat))
                MK.sample_phase(np.ascontiguousarray(d[scat]), np.ascontiguousarray(medium.phase_g[scat]),
                                rng.random((len(scat), 2)), wi_m, pdf_m)
                cont = np.concatenate([cont, len(surf) + np.arange(len(scat))])
                b = np.concatenate([b, beta[scat]])
                weight = np.concatenate([weight, np.ones((len(scat), 3))])
                wi = np.concatenate([wi, wi_m])
                p = np.concatenate([p, pm_])
                ng = np.concatenate([ng, np.zeros((len(scat), 3))])
                pid = np.concatenate([pid, path[scat]])
                pdf = np.concatenate([pdf, pdf_m])
                delta = np.concatenate([delta, np.zeros(len(scat), bool)])
                vertex_stack = np.concatenate([vertex_stack, stack[scat]])
        if walked:
            # The walks' exits join as diffuse vertices: light sampling there, then the next
            # bounce (in a photon-based walk: terminal vertices, white Lambert BSDFs whose
            # lobes are all non-delta).  Their medium stack is the entry's (the path is
            # outside again).
            left, px, exit_bsdf, x_beta = subsurface.walk(ctx.accel, mats, bsdf.view(entering), p[entering],
                                                          b[entering] * entry_weight[entering], rng)
            if len(left):
                ngx = exit_bsdf.ng
                pid_x = pid[entering[left]]
                x_stack = entry_stack[left] if medium is not None else None
            if len(left) and on_terminal is not None:
                if medium is None:
                    on_terminal(exit_bsdf, px, ngx, x_beta, pid_x, k, walk_exit=True)
                else:
                    on_terminal(exit_bsdf, px, ngx, x_beta, pid_x, k, stack=x_stack, walk_exit=True)
            elif len(left):
                rows_x, lobes_x = (pid_x, None) if categories is None else categories.light_rows(k, pid_x, exit_bsdf)
                next_event(ctx, exit_bsdf, px, ngx, x_beta, rows_x, radiance, rng, visibility_corrected=corrected,
                           stack=x_stack, lobes=lobes_x)
                wi_x, weight_x, pdf_x, delta_x = exit_bsdf.sample(rng.random((len(left), 3)))
                if categories is not None:
                    categories.bounce(k, pid_x, exit_bsdf, wi_x, delta_x)
                start = len(b)
                cont = np.concatenate([cont, start + np.arange(len(left))])
                b = np.concatenate([b, x_beta])
                weight = np.concatenate([weight, weight_x])
                wi = np.concatenate([wi, wi_x])
                p = np.concatenate([p, px])
                ng = np.concatenate([ng, ngx])
                pid = np.concatenate([pid, pid_x])
                pdf = np.concatenate([pdf, pdf_x])
                delta = np.concatenate([delta, delta_x])
                if medium is not None:
                    vertex_stack = np.concatenate([vertex_stack, x_stack])
        roulette = k + 1 >= rr_depth
        if not roulette:
            u_rr = np.zeros(0)
        else:
            u_rr = sampler.bounce(k, qmc.ROULETTE, pid[cont], 1)[:, 0] if sampler is not None else rng.random(len(cont))
        idx = np.empty(len(cont), np.int64)
        beta = np.empty((len(cont), 3))
        o = np.empty((len(cont), 3))
        alive = PK.continue_paths(cont, b, weight, wi, p, ng, roulette, u_rr, ctx.accel.rel_offset,
                                  ctx.accel.offset_floor, idx, beta, o)
        idx, beta, o = idx[:alive], beta[:alive], o[:alive]
        path = pid[idx]
        d = wi[idx]
        tmax = np.full(len(idx), np.inf)
        prev_pdf = pdf[idx]
        prev_delta = delta[idx]
        prev_p = p[idx]
        if medium is not None:
            stack = vertex_stack[idx]
        # With media or subsurface exits, lamps hidden from some ray types are left to light
        # sampling (the medium vertices and the exits have no BSDF row here to classify their
        # bounce by).
        prev_bsdf = bsdf.view(idx) if ctx.lights.hides_any and corrected else None
    return radiance
