"""Precise maps: every query vertex -> (triangle of the other shape, barycentric coordinates).

A vertex-to-vertex map snaps each target vertex to a source vertex; a precise map
(vertex-to-point, Ezuz & Ben-Chen 2017 style) lets it land anywhere on a source
triangle. Here the landing point is found in the aligned spectral embedding of the
final functional map: target vertex j is the point ``Phi_T[j, :k_T]``, source vertex
i is ``(Phi_S[:, :k_S] @ C.T)[i]``, and the source surface in that space is the
piecewise-linear image of the source triangles. Each target point is projected onto
the source triangles around its nearest source vertices in the embedding and the
closest projection is kept.

The same projection in 3D (:func:`project_to_surface`) serves the proxy lift and
the seam-aware UV transfer.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


@dataclass
class PreciseMap:
    """Each query vertex lands on a triangle of the reference shape.

    Attributes:
        face_index: (n_q,) int64 indices into ``faces`` (the reference shape's clean
            triangles: ``source.faces`` for the default direction).
        bary: (n_q, 3) float64 barycentric coordinates w.r.t. ``faces[face_index]``,
            non-negative, rows sum to 1.
        faces: (m, 3) int64 the reference triangles (shared, not copied).
        residual: (n_q,) float64 distance from the query to its landing point in the
            space it was projected in (spectral embedding or 3D); diagnostics only.
    """

    face_index: np.ndarray
    bary: np.ndarray
    faces: np.ndarray
    residual: np.ndarray | None = None

    @property
    def n_query(self) -> int:
        return int(self.face_index.shape[0])

    def corners(self) -> np.ndarray:
        """(n_q, 3) int64 reference vertices of each landing triangle."""
        return self.faces[self.face_index]

    def vertex_map(self) -> np.ndarray:
        """(n_q,) int64 nearest-corner reference vertex (the corner of largest weight)."""
        return self.corners()[np.arange(self.n_query), np.argmax(self.bary, axis=1)]

    def points(self, ref_verts: np.ndarray) -> np.ndarray:
        """(n_q, d) landing points: barycentric interpolation of ``ref_verts`` (n_ref, d)."""
        return interpolate(self, ref_verts)

    def take(self, rows: np.ndarray) -> "PreciseMap":
        """The map restricted / re-indexed to query rows ``rows`` (r,)."""
        res = None if self.residual is None else self.residual[rows]
        return PreciseMap(self.face_index[rows], self.bary[rows], self.faces, res)


def interpolate(pmap: PreciseMap, values: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of per-vertex ``values`` (n_ref,) or (n_ref, c) at the landing points.

    Returns (n_q,) or (n_q, c).
    """
    values = np.asarray(values)
    corner_vals = values[pmap.corners()]  # (n_q, 3) or (n_q, 3, c)
    w = pmap.bary if values.ndim == 1 else pmap.bary[:, :, None]
    return (w * corner_vals).sum(axis=1)


def from_vertex_map(p2p: np.ndarray, faces: np.ndarray, n_ref: int) -> PreciseMap:
    """A vertex-to-vertex map as a precise map: each query lands on a corner of an incident triangle.

    Args: p2p (n_q,) reference vertex per query; faces (m, 3); n_ref: reference vertex count.
    """
    p2p = np.asarray(p2p, dtype=np.int64)
    faces = np.asarray(faces, dtype=np.int64)
    # one incident triangle and the corner slot of the vertex in it, for every reference vertex
    face_of = np.full(n_ref, -1, dtype=np.int64)
    slot_of = np.zeros(n_ref, dtype=np.int64)
    flat = faces.ravel()
    face_of[flat[::-1]] = (np.arange(flat.size) // 3)[::-1]
    slot_of[flat[::-1]] = (np.arange(flat.size) % 3)[::-1]
    if (face_of[p2p] < 0).any():
        raise ValueError("p2p references vertices that no triangle uses")
    bary = np.zeros((p2p.size, 3))
    bary[np.arange(p2p.size), slot_of[p2p]] = 1.0
    return PreciseMap(face_of[p2p], bary, faces, np.zeros(p2p.size))


# ------------------------------------------------------------- point-triangle projection


def _closest_on_triangles(e11, e12, e22, d1, d2):
    """Closest point of a triangle (a, b, c) to q, from inner products only (any dimension).

    With e1 = b - a, e2 = c - a, d = q - a: e11 = e1.e1, e12 = e1.e2, e22 = e2.e2,
    d1 = e1.d, d2 = e2.d (all (P,)). The squared distance is |d|^2 + f(s, t) with
    f = s^2 e11 + 2 s t e12 + t^2 e22 - 2 (s d1 + t d2) for the point a + s e1 + t e2.
    The minimiser is the unconstrained one when it lies inside, otherwise on an edge
    (convex problem), so we evaluate the interior candidate and the three clamped edge
    projections and keep the best: no case analysis, and degenerate triangles (zero
    Gram determinant) fall back to their edges.

    Returns (bary (P, 3) weights of (a, b, c), f (P,)).
    """
    tiny = 1e-300
    det = e11 * e22 - e12 * e12
    scale = np.maximum(e11 * e22, tiny)
    ok = det > 1e-12 * scale
    safe_det = np.where(ok, det, 1.0)
    s_in = (e22 * d1 - e12 * d2) / safe_det
    t_in = (e11 * d2 - e12 * d1) / safe_det
    inside = ok & (s_in >= 0) & (t_in >= 0) & (s_in + t_in <= 1)
    # edge a-b (t = 0), edge a-c (s = 0), edge b-c (s = 1 - u, t = u)
    s_ab = np.clip(d1 / np.maximum(e11, tiny), 0.0, 1.0)
    t_ac = np.clip(d2 / np.maximum(e22, tiny), 0.0, 1.0)
    e_bc = e11 - 2 * e12 + e22
    u_bc = np.clip((d2 - d1 - e12 + e11) / np.maximum(e_bc, tiny), 0.0, 1.0)
    cand_s = np.stack([np.where(inside, s_in, 0.0), s_ab, np.zeros_like(t_ac), 1 - u_bc])
    cand_t = np.stack([np.where(inside, t_in, 0.0), np.zeros_like(s_ab), t_ac, u_bc])
    f = cand_s ** 2 * e11 + 2 * cand_s * cand_t * e12 + cand_t ** 2 * e22 - 2 * (cand_s * d1 + cand_t * d2)
    f[0, ~inside] = np.inf
    best = np.argmin(f, axis=0)
    cols = np.arange(best.size)
    s, t = cand_s[best, cols], cand_t[best, cols]
    bary = np.stack([1 - s - t, s, t], axis=1)
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    return bary, f[best, cols]


def project_onto_triangles(points: np.ndarray, verts: np.ndarray, faces: np.ndarray,
                           query_rows: np.ndarray, cand_faces: np.ndarray):
    """Project ``points[query_rows[p]]`` onto triangle ``cand_faces[p]`` for every pair p.

    Args:
        points: (n_q, d) query points; verts: (n_ref, d); faces: (m, 3).
        query_rows, cand_faces: (P,) int64 pairs.
    Returns:
        bary (P, 3), squared distance (P,).
    """
    tri = faces[cand_faces]
    a = verts[tri[:, 0]]
    e1 = verts[tri[:, 1]] - a
    e2 = verts[tri[:, 2]] - a
    d = points[query_rows] - a
    bary, f = _closest_on_triangles((e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1),
                                    (e1 * d).sum(1), (e2 * d).sum(1))
    return bary, np.maximum((d * d).sum(1) + f, 0.0)


def vertex_face_incidence(faces: np.ndarray, n_verts: int) -> sp.csr_matrix:
    """(n_verts, m) CSR matrix with a 1 where vertex i is a corner of face f."""
    m = faces.shape[0]
    rows = faces.ravel()
    cols = np.repeat(np.arange(m), 3)
    inc = sp.csr_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n_verts, m))
    inc.sum_duplicates()
    return inc


def project_to_seed_faces(points: np.ndarray, verts: np.ndarray, faces: np.ndarray, seeds: np.ndarray,
                          incidence: sp.csr_matrix | None = None, chunk: int = 4096) -> PreciseMap:
    """Closest point of the triangles incident to each query's seed vertices.

    Args:
        points: (n_q, d) queries; verts: (n_ref, d) reference vertex positions (same space);
        faces: (m, 3) reference triangles; seeds: (n_q, s) reference vertex indices per query
            (e.g. its s nearest reference vertices).
        incidence: optional precomputed :func:`vertex_face_incidence`.
        chunk: queries per batch (bounds the memory of the (pairs, d) temporaries).
    Returns:
        :class:`PreciseMap` with ``residual`` = Euclidean distance to the landing point.
    """
    points = np.asarray(points, dtype=np.float64)
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    seeds = np.asarray(seeds, dtype=np.int64).reshape(points.shape[0], -1)
    inc = incidence if incidence is not None else vertex_face_incidence(faces, verts.shape[0])
    indptr, indices = inc.indptr, inc.indices.astype(np.int64)
    degree = np.diff(indptr)
    n_q = points.shape[0]
    face_index = np.empty(n_q, dtype=np.int64)
    bary = np.empty((n_q, 3))
    dist2 = np.empty(n_q)
    # pairs per query grow with the seed valence; size the chunk for ~chunk*18 pairs
    for start in range(0, n_q, chunk):
        rows = np.arange(start, min(start + chunk, n_q))
        s = seeds[rows]  # (r, s)
        counts = degree[s].ravel()
        total = int(counts.sum())
        query_rows = np.repeat(np.repeat(rows, s.shape[1]), counts)
        # position inside each seed's incidence list: 0..count-1
        offsets = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
        cand = indices[np.repeat(indptr[s.ravel()], counts) + offsets]
        b, d2 = project_onto_triangles(points, verts, faces, query_rows, cand)
        # pairs are grouped by query (contiguous): per-group minimum, then its first position
        group_size = counts.reshape(s.shape).sum(axis=1)
        starts = np.cumsum(group_size) - group_size
        gmin = np.minimum.reduceat(d2, starts)
        hits = np.flatnonzero(d2 <= np.repeat(gmin, group_size))
        hit_rows = query_rows[hits]
        pick = hits[np.r_[True, hit_rows[1:] != hit_rows[:-1]]]
        face_index[rows] = cand[pick]
        bary[rows] = b[pick]
        dist2[rows] = d2[pick]
    return PreciseMap(face_index, bary, faces, np.sqrt(dist2))


def project_to_surface(points: np.ndarray, verts: np.ndarray, faces: np.ndarray, n_seeds: int = 4,
                       chunk: int = 4096) -> PreciseMap:
    """Closest point on a triangle mesh in low dimension (3D, 2D): seeds by KD-tree.

    Args: points (n_q, d), verts (n_ref, d), faces (m, 3); n_seeds: nearest reference
    vertices whose incident triangles are tried.
    """
    from scipy.spatial import cKDTree

    verts = np.asarray(verts, dtype=np.float64)
    used = np.unique(np.asarray(faces).ravel())  # seeds must have incident triangles
    n_seeds = min(n_seeds, used.size)
    _, nn = cKDTree(verts[used]).query(np.asarray(points, dtype=np.float64), k=n_seeds, workers=-1)
    return project_to_seed_faces(points, verts, faces, used[nn.reshape(len(points), -1)], chunk=chunk)


def nearest_rows(query: np.ndarray, ref: np.ndarray, k: int, chunk: int = 2048) -> np.ndarray:
    """(n_q, k) indices of the k nearest rows of ``ref`` (n_r, d) for each row of ``query`` (n_q, d).

    Brute force by chunked matrix products (torch): KD-trees do not help in the
    ~150-dimensional spectral embedding.
    """
    import torch

    q_all = torch.as_tensor(np.ascontiguousarray(query), dtype=torch.float32)
    r = torch.as_tensor(np.ascontiguousarray(ref), dtype=torch.float32)
    r_sq = (r * r).sum(1)
    k = min(k, r.shape[0])
    out = np.empty((q_all.shape[0], k), dtype=np.int64)
    for start in range(0, q_all.shape[0], chunk):
        q = q_all[start:start + chunk]
        d2 = torch.addmm(r_sq[None, :], q, r.T, beta=1.0, alpha=-2.0)  # |q|^2 is constant per row
        out[start:start + chunk] = torch.topk(d2, k, dim=1, largest=False).indices.numpy()
    return out


# ------------------------------------------------------------------ the precise map


def spectral_embeddings(source, target, fmap: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Aligned embeddings of the final map: (Phi_S[:, :k_S] @ C.T (n_S, k_T), Phi_T[:, :k_T] (n_T, k_T))."""
    C = np.asarray(fmap, dtype=np.float64)
    if C.ndim != 2 or C.size == 0:
        raise ValueError("precise_map needs a functional map (k_T, k_S); this correspondence has none")
    k_t, k_s = C.shape
    if k_s > source.evecs.shape[1] or k_t > target.evecs.shape[1]:
        raise ValueError(f"fmap {C.shape} is larger than the bases ({source.evecs.shape[1]}, {target.evecs.shape[1]})")
    return source.evecs[:, :k_s] @ C.T, np.ascontiguousarray(target.evecs[:, :k_t])


def precise_map(source, target, fmap: np.ndarray, reverse: bool = False, n_seeds: int = 3) -> PreciseMap:
    """Vertex-to-point map from the aligned spectral embedding of the functional map ``fmap``.

    Args:
        source, target: :class:`~diffumatch.spectral.PreparedShape`.
        fmap: (k_T, k_S) functional map, source coefficients -> target coefficients
            (``Correspondence.fmap``).
        reverse: False: every target vertex -> a point on a source triangle (faces =
            ``source.faces``). True: every source vertex -> a point on a target triangle
            (faces = ``target.faces``), in the same embedding (the source points
            ``Phi_S C^T`` queried against the target's ``Phi_T`` surface).
        n_seeds: nearest vertices (in the embedding) whose incident triangles are tried.
    Returns:
        :class:`PreciseMap`; ``residual`` is the embedding distance.
    """
    emb_src, emb_tgt = spectral_embeddings(source, target, fmap)
    if reverse:
        query, ref, faces = emb_src, emb_tgt, target.faces
    else:
        query, ref, faces = emb_tgt, emb_src, source.faces
    seeds = nearest_rows(query, ref, n_seeds)
    # keep the (pairs x k) temporaries near 50 MB whatever k is
    chunk = max(64, int(50e6 / (8 * 3 * 6 * n_seeds * ref.shape[1])))
    return project_to_seed_faces(query, ref, faces, seeds, chunk=chunk)
