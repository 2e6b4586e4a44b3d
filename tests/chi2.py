"""Mitsuba's chi-square protocol for a sampler of directions against its pdf.

Samples are histogrammed over (cos theta, phi) -- an equal-area map of the sphere -- and
compared with the pdf integrated over each cell by an ires x ires midpoint rule; cells with
small expectation are pooled (Mitsuba pools until > 5), and the p-value of the statistic
is returned (testing_anchors.md, section 1.1).
"""
from __future__ import annotations

import numpy as np
from scipy import stats


def sphere_grid(res_theta: int, res_phi: int, ires: int) -> np.ndarray:
    """Sub-cell midpoints as unit directions, shape (res_theta*ires*res_phi*ires, 3)."""
    ct_edges = np.linspace(-1, 1, res_theta + 1)
    ph_edges = np.linspace(-np.pi, np.pi, res_phi + 1)
    sub = (np.arange(ires) + 0.5) / ires
    cc = (ct_edges[:-1, None] + np.diff(ct_edges)[:, None] * sub[None]).ravel()
    pp = (ph_edges[:-1, None] + np.diff(ph_edges)[:, None] * sub[None]).ravel()
    C, P = np.meshgrid(cc, pp, indexing="ij")
    st = np.sqrt(np.maximum(0, 1 - C ** 2))
    return np.stack([st * np.cos(P), st * np.sin(P), C], axis=-1).reshape(-1, 3)


def chi2_directions(samples: np.ndarray, pdf_fn, n_drawn: int, res_theta: int = 50, res_phi: int = 101,
                    ires: int = 6, sharp_edges: bool = False) -> float:
    """p-value of ``samples`` (unit directions, the valid ones of ``n_drawn`` draws) against
    ``pdf_fn(directions) -> solid-angle pdf`` (which may integrate to less than 1 where
    draws fail).  ``sharp_edges``: the pdf has compact support with hard borders (a lamp's
    outline), where a cell can hold samples although its sub-cell midpoints all miss the
    support; such cells join the pooled term instead of failing outright."""
    phi = np.arctan2(samples[:, 1], samples[:, 0])
    hist, _, _ = np.histogram2d(samples[:, 2], phi, bins=[res_theta, res_phi], range=[[-1, 1], [-np.pi, np.pi]])
    p = pdf_fn(sphere_grid(res_theta, res_phi, ires))
    cell = (2.0 / res_theta) * (2 * np.pi / res_phi) / (ires * ires)   # dcos dphi = solid angle
    expected = p.reshape(res_theta, ires, res_phi, ires).sum(axis=(1, 3)) * cell * n_drawn
    assert expected.sum() <= 1.01 * n_drawn, "the pdf integrates to more than 1"
    if not sharp_edges:
        assert not np.any((expected == 0) & (hist > 0)), "samples where the pdf is zero"
    order = np.argsort(expected.ravel())
    e, o = expected.ravel()[order], hist.ravel()[order]
    small = np.cumsum(e) < 5.0 * 20
    terms_e = np.concatenate([[e[small].sum()], e[~small]]) if small.any() else e
    terms_o = np.concatenate([[o[small].sum()], o[~small]]) if small.any() else o
    if sharp_edges and small.any():
        terms_o[0] += o[~small][e[~small] == 0].sum()
    terms_e, terms_o = terms_e[terms_e > 0], terms_o[terms_e > 0]
    terms_e = terms_e * (terms_o.sum() / terms_e.sum())
    statistic = np.sum((terms_o - terms_e) ** 2 / terms_e)
    return float(stats.chi2.sf(statistic, len(terms_e) - 1))
