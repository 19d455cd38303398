"""ARAP reconstruction of the target in the source's pose (paper supplement).

Given a guide ``G = Pi X`` (the source positions pulled back to the target vertices
through the map) the target mesh is deformed to

    Y = argmin_Y  w * sum_i a_i |Y_i - G_i|^2
                  + 1/2 sum_i sum_(j in N(i)) w_ij |(Y_i - Y_j) - R_i (P_i - P_j)|^2

with P the target's own rest positions, w_ij cotangent edge weights, R_i per-vertex
rotations and a_i the target's lumped vertex areas normalised to mean 1 (so the data
weight ``w`` does not depend on the resolution or the units). Local-global
iterations (Sorkine & Alexa 2007): rotations by batched 3x3 SVD, then one sparse
solve with the matrix ``w A + L``, factorised once (SuperLU) and reused.

Default ``data_weight = 1.0``: a vertex's pull to its guide weighs about as much as
the stiffness of one of its edges, so noise and fold-overs of a vertex-to-vertex
guide at the scale of an edge are smoothed out while the guide's pose is kept.
Larger values follow the guide more closely (raw ``Pi X`` in the limit), smaller
ones keep the target's own shape more rigidly.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from ..mesh import face_areas


def cotangent_weights(verts: np.ndarray, faces: np.ndarray, max_weight: float = 1e3):
    """Symmetric cotangent edge weights, clipped to ``[0, max_weight]``.

    Each triangle adds cot(angle)/2 to the edge opposite that angle. Degenerate
    triangles (zero area) contribute nothing, negative sums (obtuse pairs) are
    clipped to 0 so that the ARAP matrix stays positive definite.

    Returns: (edges (E, 2) int64 with i < j, weights (E,) float64).
    """
    v = verts[faces]  # (m, 3, 3)
    # angle at corner c is opposite the edge (c+1, c+2)
    u = v[:, [1, 2, 0]] - v  # corner -> next
    w = v[:, [2, 0, 1]] - v  # corner -> previous
    dot = (u * w).sum(axis=2)
    cross = np.linalg.norm(np.cross(u, w), axis=2)
    scale = (u * u).sum(axis=2) + (w * w).sum(axis=2)
    good = cross > 1e-12 * np.maximum(scale, 1e-300)
    cot = np.where(good, dot / np.where(good, cross, 1.0), 0.0)
    i = faces[:, [1, 2, 0]].ravel()
    j = faces[:, [2, 0, 1]].ravel()
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    n = verts.shape[0]
    key = lo * n + hi
    uniq, inv = np.unique(key, return_inverse=True)
    wsum = np.bincount(inv.reshape(-1), 0.5 * cot.ravel(), minlength=uniq.size)
    edges = np.stack([uniq // n, uniq % n], axis=1)
    return edges, np.clip(wsum, 0.0, max_weight)


def vertex_areas(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n,) barycentric lumped areas (a third of each incident triangle)."""
    a = face_areas(verts, faces) / 3.0
    return np.bincount(faces.ravel(), np.repeat(a, 3), minlength=verts.shape[0])


def _best_rotations(cov: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations R maximising tr(R^T cov) per vertex (orthogonal Procrustes, det +1)."""
    U, _, Vt = np.linalg.svd(cov)
    R = U @ Vt
    flip = np.linalg.det(R) < 0
    if flip.any():  # reflect the least significant singular direction
        U[flip, :, 2] *= -1
        R[flip] = U[flip] @ Vt[flip]
    return R


class ArapSolver:
    """ARAP with a data term on a fixed mesh; the factorisation is reused across guides.

    Args:
        rest_verts: (n, 3) rest positions P; faces (m, 3).
        data_weight: w of the data term (see the module docstring).
    """

    def __init__(self, rest_verts, faces, data_weight: float = 1.0):
        self.rest = np.asarray(rest_verts, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        n = self.rest.shape[0]
        self.edges, self.weights = cotangent_weights(self.rest, self.faces)
        areas = vertex_areas(self.rest, self.faces)
        mean_area = areas[areas > 0].mean() if (areas > 0).any() else 1.0
        # isolated / degenerate-only vertices still get a small pull so the system is definite
        self.data = data_weight * np.maximum(areas / mean_area, 1e-3)
        i, j = self.edges[:, 0], self.edges[:, 1]
        w = self.weights
        L = sp.coo_matrix((np.concatenate([-w, -w, w, w]), (np.concatenate([i, j, i, j]),
                                                           np.concatenate([j, i, i, j]))), shape=(n, n))
        A = (L + sp.diags(self.data)).tocsc()
        self._lu = sla.splu(A)

    def _rhs_arap(self, R: np.ndarray, rest: np.ndarray) -> np.ndarray:
        """(n, 3) sum_j w_ij (R_i + R_j)/2 (P_i - P_j) for both edge directions."""
        i, j = self.edges[:, 0], self.edges[:, 1]
        e = rest[i] - rest[j]  # (E, 3)
        re = 0.5 * self.weights[:, None] * np.einsum("eab,eb->ea", R[i] + R[j], e)
        n = rest.shape[0]
        out = np.zeros((n, 3))
        for c in range(3):  # three columns, not a loop over vertices
            out[:, c] = np.bincount(i, re[:, c], minlength=n) - np.bincount(j, re[:, c], minlength=n)
        return out

    def _rotations(self, Y: np.ndarray, rest: np.ndarray) -> np.ndarray:
        i, j = self.edges[:, 0], self.edges[:, 1]
        ep = rest[i] - rest[j]
        ey = Y[i] - Y[j]
        outer = self.weights[:, None, None] * ey[:, :, None] * ep[:, None, :]  # (E, 3, 3): ey ep^T
        n = rest.shape[0]
        cov = np.zeros((n, 9))
        flat = outer.reshape(-1, 9)
        for c in range(9):  # both endpoints accumulate the (symmetric) edge term
            cov[:, c] = np.bincount(i, flat[:, c], minlength=n) + np.bincount(j, flat[:, c], minlength=n)
        return _best_rotations(cov.reshape(n, 3, 3))

    def solve(self, guide, iterations: int = 20, match_scale: bool = True, tol: float = 0.0) -> np.ndarray:
        """Deform the rest mesh towards ``guide`` (n, 3); returns Y (n, 3).

        Args:
            iterations: local-global iterations (each: rotations, then one back-substitution).
            match_scale: scale the rest shape by the RMS-radius ratio of guide and rest
                first, so that a unit or size difference between the shapes is not
                fought by the rigidity term.
            tol: stop early when no vertex moved more than ``tol`` (0: run all iterations).
        """
        G = np.asarray(guide, dtype=np.float64)
        rest = self.rest
        if match_scale:
            m = self.data / self.data.sum()
            r_rest = np.sqrt((m * ((rest - m @ rest) ** 2).sum(1)).sum())
            r_guide = np.sqrt((m * ((G - m @ G) ** 2).sum(1)).sum())
            if r_rest > 0 and r_guide > 0:
                rest = rest * (r_guide / r_rest)
        dG = self.data[:, None] * G
        Y = G.copy()
        for _ in range(iterations):
            R = self._rotations(Y, rest)
            Y_new = self._lu.solve(dG + self._rhs_arap(R, rest))
            moved = np.abs(Y_new - Y).max()
            Y = Y_new
            if tol > 0 and moved <= tol:
                break
        return Y


def arap_reconstruct(target_verts, target_faces, guide, iterations: int = 20, data_weight: float = 1.0,
                     match_scale: bool = True) -> np.ndarray:
    """Target-topology vertices in the source's pose and place: ARAP fit of the target to ``guide``.

    Args:
        target_verts: (n_T, 3) the target's rest positions; target_faces: (m_T, 3).
        guide: (n_T, 3) source positions pulled back through the map (``Pi X``, e.g.
            ``pmap.points(source.verts)`` or ``source.verts[p2p]``).
        iterations: local-global iterations (default 20).
        data_weight: weight of ``|Y - guide|^2`` against the ARAP energy (default 1, see
            the module docstring).
        match_scale: see :meth:`ArapSolver.solve`.
    Returns:
        (n_T, 3) float64.
    """
    return ArapSolver(target_verts, target_faces, data_weight).solve(guide, iterations, match_scale)


def flipped_faces(verts: np.ndarray, faces: np.ndarray, reference_normals: np.ndarray,
                  area_eps: float = 1e-12) -> tuple[int, int]:
    """Count faces whose normal opposes the reference and faces that collapsed.

    Args:
        verts: (n, 3) the reconstruction; faces (m, 3).
        reference_normals: (m, 3) the expected orientation per face (e.g. the source
            normal at the face's mapped location).
    Returns:
        (flipped, degenerate): faces with normal . reference < 0 and non-zero area, and
        faces of (relative) zero area.
    """
    e1 = verts[faces[:, 1]] - verts[faces[:, 0]]
    e2 = verts[faces[:, 2]] - verts[faces[:, 0]]
    n = np.cross(e1, e2)
    area2 = np.linalg.norm(n, axis=1)
    extent = float(np.ptp(verts, axis=0).max()) if len(verts) else 1.0
    degenerate = area2 <= 2 * area_eps * extent ** 2
    flipped = ((n * reference_normals).sum(1) < 0) & ~degenerate
    return int(flipped.sum()), int(degenerate.sum())


def arap_reconstruct_input(pmap, source, target, iterations: int = 20, data_weight: float = 1.0) -> np.ndarray:
    """Input-level reconstruction: every input target vertex in the source's input space.

    Args:
        pmap: clean target vertex -> clean source triangle (:class:`~.precise.PreciseMap`).
        source, target: :class:`~.transfer.InputMesh` (clean mesh + input arrays).
    Returns:
        (n_T_input, 3) positions in the source's input coordinates (its units and place).
        Input target vertices that cleaning dropped follow their nearest kept vertex,
        keeping their input offset (converted to the source's units).
    """
    guide = pmap.points(source.clean.verts)
    Y = arap_reconstruct(target.clean.verts, target.clean.faces, guide, iterations, data_weight)
    Y_in = source.clean.to_input_space(Y)
    vmap = target.clean.vertex_map
    kept = vmap >= 0
    out = np.empty((vmap.shape[0], 3))
    out[kept] = Y_in[vmap[kept]]
    if not kept.all():
        from scipy.spatial import cKDTree

        kept_idx = np.flatnonzero(kept)
        pts = np.asarray(target.verts, dtype=np.float64)
        nearest = kept_idx[cKDTree(pts[kept_idx]).query(pts[~kept])[1]]
        # target input units -> target normalised (= source normalised) -> source input units
        units = target.clean.scale / source.clean.scale
        out[~kept] = out[nearest] + (pts[~kept] - pts[nearest]) * units
    return out
