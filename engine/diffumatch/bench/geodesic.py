"""Geodesic error per the benchmark protocol (data README / DiffuMatch Table 1).

Distances: heat method (potpourri3d ``MeshHeatMethodDistanceSolver``) on the
unscaled shape, from every landmark vertex of the source; the rows are cached
on disk per (file content, landmark set).
"""
from __future__ import annotations

import hashlib
import os

import numpy as np

from ..mesh import face_areas, load_mesh, triangulate
from ..spectral import atomic_save_npz, default_cache_dir


class GeodesicTable:
    """Geodesic distances from a set of source vertices to all vertices of a shape.

    Attributes:
        sources: (s,) sorted unique vertex indices; dist: (s, n) float32; area: total surface area.
    """

    def __init__(self, sources: np.ndarray, dist: np.ndarray, area: float):
        self.sources, self.dist, self.area = sources, dist, area
        self._row = {int(v): i for i, v in enumerate(sources)}

    def between(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(L,) distances d(a_l, b_l); ``b`` must be among ``sources``."""
        rows = np.fromiter((self._row[int(v)] for v in b), dtype=np.int64, count=len(b))
        return self.dist[rows, a]


def _file_key(path: str, sources: np.ndarray) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        h.update(fh.read())
    h.update(np.ascontiguousarray(sources, dtype=np.int64).tobytes())
    return h.hexdigest()[:32]


def geodesic_table(mesh_path: str, sources: np.ndarray, cache_dir: str | None = None) -> GeodesicTable:
    """Heat-method distances from ``sources`` on the mesh file, cached on disk."""
    import potpourri3d as pp3d

    sources = np.unique(np.asarray(sources, dtype=np.int64))
    path = os.path.join(cache_dir or default_cache_dir(), "geodesics", _file_key(mesh_path, sources) + ".npz")
    if os.path.exists(path):
        try:
            with np.load(path, allow_pickle=False) as d:
                return GeodesicTable(d["sources"], d["dist"], float(d["area"]))
        except Exception:
            pass  # corrupt entry: recompute below
    verts, faces = load_mesh(mesh_path)
    faces = triangulate(faces)
    solver = pp3d.MeshHeatMethodDistanceSolver(verts, faces)
    dist = np.empty((len(sources), len(verts)), dtype=np.float32)
    for i, v in enumerate(sources):
        dist[i] = solver.compute_distance(int(v))
    area = float(face_areas(verts, faces).sum())
    atomic_save_npz(path, sources=sources, dist=dist, area=np.float64(area))
    return GeodesicTable(sources, dist, area)


def geodesic_errors(p2p: np.ndarray, vts_src: np.ndarray, vts_tgt: np.ndarray, table: GeodesicTable) -> np.ndarray:
    """(L,) per-landmark error: d_S(p2p[vts_T[k]], vts_S[k]) / sqrt(area_S).

    Args:
        p2p: (n_T,) target -> source vertex indices (on the files' own indexing).
    """
    return table.between(p2p[vts_tgt], vts_src) / np.sqrt(table.area)


def pck_curve(errors: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Fraction of landmarks with error <= t for each threshold t."""
    errors = np.sort(np.asarray(errors).ravel())
    return np.searchsorted(errors, thresholds, side="right") / max(len(errors), 1)
