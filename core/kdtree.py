"""scipy's balanced kd-tree (``scipy.spatial.cKDTree``), imported when the first tree is
made: scipy.spatial, with the scipy.sparse it brings, is ~0.08 s of a fresh process's first
render beyond the part of scipy numba loads itself (scipy.linalg's BLAS bindings), and a
path-traced render makes no tree."""
from __future__ import annotations


def cKDTree(points, *args, **kwargs):  # noqa: N802  (scipy's name, called as it is)
    """``scipy.spatial.cKDTree(points, *args, **kwargs)``."""
    from scipy.spatial import cKDTree as tree
    return tree(points, *args, **kwargs)
