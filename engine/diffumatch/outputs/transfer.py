"""Attribute transfer along a precise map: per-vertex values, vertex groups, per-corner values, UVs.

Two levels:

* Clean level: arrays on the engine's cleaned, triangulated meshes (``PreparedShape.mesh``);
  the precise map indexes clean source triangles and clean target vertices.
* Input level (``*_input``): arrays on the caller's meshes as Blender stores them:
  per-vertex arrays over the *input* vertices, per-corner arrays over *loops* of
  polygons (``loop_vert``, ``loop_start``, ``loop_total``, n-gons allowed). The
  bridge is :class:`InputMesh`; the add-on passes input arrays and gets input
  arrays back.

How per-corner source data reaches the clean triangles: ``prepare_shape`` cleans
the polygon list by fan triangulation (polygon loops l0, li, li+1), vertex merging
and dropping degenerate / duplicate triangles. :func:`clean_triangle_loops`
repeats the fan triangulation on the loop level and matches each clean triangle to
the input triangle with the same (merged) corner vertices, so every clean triangle
corner knows the source loop it came from. The clean mesh must therefore come from
the same polygon list (same polygon order of corners).

Input vertices that cleaning dropped (unreferenced, or only in degenerate faces)
still get a value: they take the landing point of the nearest kept vertex (in
input coordinates).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..mesh import CleanMesh, face_areas
from .precise import PreciseMap, interpolate, project_onto_triangles, project_to_surface


# ----------------------------------------------------------------- polygon layouts


@dataclass
class PolygonLayout:
    """Polygons with per-corner ("loop") storage, Blender style.

    Attributes:
        loop_vert: (n_loops,) int64 vertex of each loop.
        loop_start: (n_polys,) int64 first loop of each polygon.
        loop_total: (n_polys,) int64 number of loops (corners, >= 3) of each polygon.
    Polygon p owns loops ``loop_start[p] + 0 .. loop_total[p]-1`` in corner order.
    """

    loop_vert: np.ndarray
    loop_start: np.ndarray
    loop_total: np.ndarray

    def __post_init__(self):
        self.loop_vert = np.asarray(self.loop_vert, dtype=np.int64).reshape(-1)
        self.loop_start = np.asarray(self.loop_start, dtype=np.int64).reshape(-1)
        self.loop_total = np.asarray(self.loop_total, dtype=np.int64).reshape(-1)
        if self.loop_start.shape != self.loop_total.shape:
            raise ValueError("loop_start and loop_total must have one entry per polygon")
        if self.loop_total.size and self.loop_total.min() < 3:
            raise ValueError("every polygon needs at least 3 corners")

    @classmethod
    def from_faces(cls, faces) -> "PolygonLayout":
        """Layout of an (m, k) face array or a list of index sequences, loops in face order."""
        if isinstance(faces, np.ndarray) and faces.ndim == 2:
            m, k = faces.shape
            return cls(faces.reshape(-1), np.arange(m) * k, np.full(m, k))
        faces = list(faces)
        total = np.fromiter((len(f) for f in faces), dtype=np.int64, count=len(faces))
        flat = np.fromiter((i for f in faces for i in f), dtype=np.int64, count=int(total.sum()))
        return cls(flat, np.concatenate([[0], np.cumsum(total)[:-1]]), total)

    @property
    def n_polys(self) -> int:
        return int(self.loop_start.shape[0])

    @property
    def n_loops(self) -> int:
        return int(self.loop_vert.shape[0])

    def loop_poly(self) -> np.ndarray:
        """(n_loops,) polygon of each loop (-1 for loops that no polygon owns)."""
        out = np.full(self.n_loops, -1, dtype=np.int64)
        out[self.polygon_loops()] = np.repeat(np.arange(self.n_polys), self.loop_total)
        return out

    def polygon_loops(self) -> np.ndarray:
        """(sum(loop_total),) loop indices polygon by polygon, in corner order."""
        local = np.arange(int(self.loop_total.sum())) - np.repeat(np.cumsum(self.loop_total) - self.loop_total,
                                                                  self.loop_total)
        return np.repeat(self.loop_start, self.loop_total) + local

    def fan_triangles(self) -> tuple[np.ndarray, np.ndarray]:
        """Fan triangulation (l0, li, li+1) on the loop level, as :func:`diffumatch.mesh.triangulate`.

        Returns (tri_loops (t, 3) loop indices, tri_poly (t,) polygon of each triangle).
        """
        n_tris = self.loop_total - 2
        tri_poly = np.repeat(np.arange(self.n_polys), n_tris)
        local = np.arange(int(n_tris.sum())) - np.repeat(np.cumsum(n_tris) - n_tris, n_tris) + 1
        base = self.loop_start[tri_poly]
        return np.stack([base, base + local, base + local + 1], axis=1), tri_poly


def _as_layout(polygons) -> PolygonLayout:
    return polygons if isinstance(polygons, PolygonLayout) else PolygonLayout.from_faces(polygons)


@dataclass
class InputMesh:
    """A caller's mesh and its cleaned version, for input-level transfers.

    Attributes:
        clean: the :class:`CleanMesh` the engine matched (``PreparedShape.mesh``).
        verts: (n_input, 3) the caller's vertex coordinates.
        polygons: :class:`PolygonLayout` over input vertex indices.
    """

    clean: CleanMesh
    verts: np.ndarray
    polygons: PolygonLayout

    @classmethod
    def from_arrays(cls, clean: CleanMesh, verts, faces=None, loop_vert=None, loop_start=None,
                    loop_total=None) -> "InputMesh":
        """From ``faces`` (array or list of polygons) or Blender's loop arrays."""
        layout = PolygonLayout.from_faces(faces) if faces is not None else PolygonLayout(loop_vert, loop_start,
                                                                                       loop_total)
        return cls(clean, np.asarray(verts, dtype=np.float64), layout)

    def clean_vertex_of_input(self) -> np.ndarray:
        """(n_input,) clean vertex for every input vertex; dropped ones take the nearest kept vertex."""
        vmap = self.clean.vertex_map
        kept = vmap >= 0
        if kept.all():
            return vmap
        from scipy.spatial import cKDTree

        kept_idx = np.flatnonzero(kept)
        nearest = cKDTree(self.verts[kept_idx]).query(self.verts[~kept])[1]
        out = vmap.copy()
        out[~kept] = vmap[kept_idx[nearest]]
        return out


def clean_triangle_loops(mesh: InputMesh) -> np.ndarray:
    """(m_clean, 3) int64: the input loop of every corner of every clean triangle.

    Fan-triangulates the input polygons on the loop level and matches each clean
    triangle to an input triangle with the same merged corner vertices (see the
    module docstring).

    Raises:
        ValueError: when a clean triangle has no input triangle (the clean mesh was not
            built from this polygon list).
    """
    clean = mesh.clean
    tri_loops, _ = mesh.polygons.fan_triangles()
    tri_verts = clean.vertex_map[mesh.polygons.loop_vert[tri_loops]]  # (t, 3) clean ids, -1 dropped
    valid = np.flatnonzero((tri_verts >= 0).all(axis=1))
    m = clean.faces.shape[0]
    keys = np.concatenate([np.sort(clean.faces, axis=1), np.sort(tri_verts[valid], axis=1)])
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    # one input triangle per corner-set (the first, as cleaning keeps the first duplicate)
    first_input = np.full(int(inverse.max()) + 1, -1, dtype=np.int64)
    first_input[inverse[m:][::-1]] = valid[::-1]
    matched = first_input[inverse[:m]]
    if (matched < 0).any():
        raise ValueError(f"{int((matched < 0).sum())} clean triangles have no input polygon: the clean mesh "
                         "was not built from these polygons")
    verts_of_match = tri_verts[matched]  # (m, 3), same set as clean.faces, maybe another order
    slot = np.argmax(clean.faces[:, :, None] == verts_of_match[:, None, :], axis=2)
    return tri_loops[matched][np.arange(m)[:, None], slot]


def source_corner_table(mesh: InputMesh, loop_values) -> np.ndarray:
    """Per-loop input values -> (m_clean, 3, c) values at the corners of the clean triangles."""
    loop_values = np.asarray(loop_values)
    vals = loop_values.reshape(loop_values.shape[0], -1)
    return vals[clean_triangle_loops(mesh)]


def target_landing(pmap: PreciseMap, target: InputMesh) -> PreciseMap:
    """The precise map re-indexed to every input target vertex (dropped ones: nearest kept vertex)."""
    return pmap.take(target.clean_vertex_of_input())


# ------------------------------------------------------------- per-vertex values


def _faces_of(pmap: PreciseMap, source_faces) -> PreciseMap:
    if source_faces is None or source_faces is pmap.faces:
        return pmap
    return PreciseMap(pmap.face_index, pmap.bary, np.asarray(source_faces, dtype=np.int64), pmap.residual)


def transfer_vertex_values(pmap: PreciseMap, source_faces, values) -> np.ndarray:
    """Barycentric transfer of per-vertex values (colours, scalars, positions).

    Args:
        pmap: target vertex -> source triangle + barycentric coordinates.
        source_faces: (m_S, 3) the triangles ``pmap.face_index`` indexes (None: ``pmap.faces``).
        values: (n_S,) or (n_S, c).
    Returns:
        (n_T,) or (n_T, c) float64.
    """
    return interpolate(_faces_of(pmap, source_faces), np.asarray(values, dtype=np.float64))


def transfer_vertex_groups(pmap: PreciseMap, source_faces, weights, tol: float = 1e-3) -> np.ndarray:
    """Transfer vertex-group weights (n_S, g) -> (n_T, g), clipped to [0, 1].

    Where all three source corners of the landing triangle carry normalised weights
    (rows summing to 1 within ``tol``: a skinning set), the target row is renormalised
    to sum exactly to 1; elsewhere (independent masks) weights are left as interpolated.
    """
    pmap = _faces_of(pmap, source_faces)
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim == 1:
        weights = weights[:, None]
    out = np.clip(interpolate(pmap, weights), 0.0, 1.0)
    normalised_src = np.abs(weights.sum(axis=1) - 1.0) <= tol  # (n_S,)
    renorm = normalised_src[pmap.corners()].all(axis=1)
    sums = out.sum(axis=1)
    renorm &= sums > 0
    out[renorm] /= sums[renorm, None]
    return out


def transfer_vertex_values_input(pmap: PreciseMap, source: InputMesh, target: InputMesh, values) -> np.ndarray:
    """Input-level :func:`transfer_vertex_values`: (n_S_input[, c]) -> (n_T_input[, c])."""
    values = np.asarray(values, dtype=np.float64)
    return interpolate(target_landing(pmap, target), values[source.clean.input_index])


def transfer_vertex_groups_input(pmap: PreciseMap, source: InputMesh, target: InputMesh, weights,
                                 tol: float = 1e-3) -> np.ndarray:
    """Input-level :func:`transfer_vertex_groups`: (n_S_input, g) -> (n_T_input, g)."""
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim == 1:
        weights = weights[:, None]
    return transfer_vertex_groups(target_landing(pmap, target), None, weights[source.clean.input_index], tol)


# ------------------------------------------------------------- per-corner values


def _corner_interp(face_index: np.ndarray, bary: np.ndarray, corner_values: np.ndarray) -> np.ndarray:
    """(q, c): sum_k bary[:, k] * corner_values[face_index, k]."""
    return (bary[:, :, None] * corner_values[face_index]).sum(axis=1)


def transfer_corner_values(pmap: PreciseMap, source_corner_values, target_corner_verts=None) -> np.ndarray:
    """Per-corner values (corner colours, ...) by interpolation inside the landing triangle.

    Each target corner takes the values of the source triangle its vertex lands in,
    interpolated with the landing barycentric coordinates (no seam handling: use
    :func:`transfer_uvs` for UVs).

    Args:
        source_corner_values: (m_S, 3, c) values at the corners of the source clean
            triangles (see :func:`source_corner_table`).
        target_corner_verts: (n_c,) target vertex of each target corner (clean
            indexing); None: one value per target vertex.
    Returns:
        (n_c, c) or (n_T, c).
    """
    cv = np.asarray(source_corner_values, dtype=np.float64)
    cv = cv.reshape(cv.shape[0], 3, -1)
    rows = np.arange(pmap.n_query) if target_corner_verts is None else np.asarray(target_corner_verts, np.int64)
    return _corner_interp(pmap.face_index[rows], pmap.bary[rows], cv)


def transfer_corner_values_input(pmap: PreciseMap, source: InputMesh, target: InputMesh, loop_values,
                                 seam_aware: bool = False) -> np.ndarray:
    """Input-level corner transfer: (n_S_loops, c) -> (n_T_loops, c).

    ``seam_aware``: treat the regions where the corner values are continuous as
    islands and apply the UV island rule of :func:`transfer_uvs` (for corner data
    with hard discontinuities, e.g. per-face colours).
    """
    table = source_corner_table(source, loop_values)
    tgt = target.polygons
    layout = PolygonLayout(target.clean_vertex_of_input()[tgt.loop_vert], tgt.loop_start, tgt.loop_total)
    face_index, bary = pmap.face_index[layout.loop_vert], pmap.bary[layout.loop_vert]
    if seam_aware:
        faces = source.clean.faces
        islands = uv_islands(faces, table)
        face_index, bary = seam_aware_landing(face_index, bary, layout, source.clean.verts, faces, islands)
    return _corner_interp(face_index, bary, table.reshape(table.shape[0], 3, -1).astype(np.float64))


# ------------------------------------------------------------------------ UVs


def uv_islands(faces: np.ndarray, corner_uvs: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """(m,) island id of each triangle: triangles are joined across an edge when both
    shared vertices carry the same UV (within ``tol``) on both sides.

    Args: faces (m, 3) triangles; corner_uvs (m, 3, 2) (or (m, 3, c): any per-corner field).
    """
    faces = np.asarray(faces, dtype=np.int64)
    m = faces.shape[0]
    q = np.round(np.asarray(corner_uvs, dtype=np.float64).reshape(m, 3, -1) / tol).astype(np.int64)  # (m, 3, c)
    c = q.shape[2]
    a_slot = np.array([0, 1, 2])
    b_slot = np.array([1, 2, 0])
    va, vb = faces[:, a_slot].ravel(), faces[:, b_slot].ravel()  # (3m,) half-edges
    qa, qb = q[:, a_slot].reshape(-1, c), q[:, b_slot].reshape(-1, c)
    swap = va > vb  # orient each edge by vertex id so both sides give one key
    lo_v, hi_v = np.where(swap, vb, va), np.where(swap, va, vb)
    lo_q, hi_q = np.where(swap[:, None], qb, qa), np.where(swap[:, None], qa, qb)
    keys = np.column_stack([lo_v, hi_v, lo_q, hi_q])
    _, edge_id = np.unique(keys, axis=0, return_inverse=True)
    edge_id = edge_id.reshape(-1)
    n_edges = int(edge_id.max()) + 1
    face_of = np.repeat(np.arange(m), 3)
    # bipartite graph triangles <-> edge keys: a shared key joins two triangles
    g = sp.csr_matrix((np.ones(3 * m), (face_of, m + edge_id)), shape=(m + n_edges, m + n_edges))
    _, labels = connected_components(g, directed=False)
    _, island = np.unique(labels[:m], return_inverse=True)
    return island.reshape(-1).astype(np.int64)


def _islands_at_landing(face_index: np.ndarray, bary: np.ndarray, faces: np.ndarray, islands: np.ndarray,
                        eps: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Islands whose closure contains each landing point, as (query, island) pairs.

    A point inside a triangle belongs to that triangle's island; a point on an edge
    to the islands of the triangles sharing the edge; a point on a vertex to the
    islands of all triangles around it (a landing exactly on a seam is in both
    islands, so it does not vote against either).

    Args: face_index (q,), bary (q, 3), faces (m, 3), islands (m,).
    Returns: (query (p,), island (p,)) unique pairs.
    """
    n_isl = int(islands.max()) + 1
    n = int(faces.max()) + 1
    small = bary <= eps
    n_small = small.sum(axis=1)
    on_vertex = n_small >= 2
    on_edge = n_small == 1
    inside = n_small == 0
    queries = [np.flatnonzero(inside)]
    found = [islands[face_index[inside]]]
    # vertex landings: every triangle around the vertex
    vq = np.flatnonzero(on_vertex)
    if vq.size:
        v = faces[face_index[vq], np.argmax(bary[vq], axis=1)]
        order = np.argsort(faces.ravel(), kind="stable")
        sorted_v = faces.ravel()[order]
        lo, hi = np.searchsorted(sorted_v, v, "left"), np.searchsorted(sorted_v, v, "right")
        cnt = hi - lo
        pos = np.repeat(lo, cnt) + np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        queries.append(np.repeat(vq, cnt))
        found.append(islands[order[pos] // 3])
    # edge landings: the triangles sharing the edge opposite the zero weight
    eq = np.flatnonzero(on_edge)
    if eq.size:
        k = np.argmax(small[eq], axis=1)
        tri = faces[face_index[eq]]
        a, b = tri[np.arange(eq.size), (k + 1) % 3], tri[np.arange(eq.size), (k + 2) % 3]
        he_a = faces[:, [0, 1, 2]].ravel()
        he_b = faces[:, [1, 2, 0]].ravel()
        he_key = np.minimum(he_a, he_b) * n + np.maximum(he_a, he_b)
        order = np.argsort(he_key, kind="stable")
        sorted_key = he_key[order]
        key = np.minimum(a, b) * n + np.maximum(a, b)
        lo, hi = np.searchsorted(sorted_key, key, "left"), np.searchsorted(sorted_key, key, "right")
        cnt = hi - lo
        pos = np.repeat(lo, cnt) + np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        queries.append(np.repeat(eq, cnt))
        found.append(islands[order[pos] // 3])
    pair = np.unique(np.concatenate(queries) * n_isl + np.concatenate(found))
    return pair // n_isl, pair % n_isl


def _majority_island(poly_of_corner: np.ndarray, corner_of_pair: np.ndarray, island_of_pair: np.ndarray,
                     landing_island: np.ndarray, n_polys: int, n_islands: int) -> np.ndarray:
    """(n_polys,) the island most corners of each polygon land in.

    Args:
        poly_of_corner: (n_c,) polygon of each corner.
        corner_of_pair, island_of_pair: (p,) the islands each corner's landing point lies in.
        landing_island: (n_c,) island of each corner's landing triangle.
    Ties go to the island of more landing triangles, then to the earliest corner's.
    """
    key = poly_of_corner[corner_of_pair] * n_islands + island_of_pair
    uniq, counts = np.unique(key, return_counts=True)
    # secondary keys per (polygon, island): landing-triangle votes and earliest such corner
    lkey = poly_of_corner * n_islands + landing_island
    at = np.searchsorted(uniq, lkey)
    at = np.minimum(at, uniq.size - 1)
    valid = uniq[at] == lkey
    face_votes = np.bincount(at[valid], minlength=uniq.size)
    earliest = np.full(uniq.size, np.iinfo(np.int64).max)
    np.minimum.at(earliest, at[valid], np.flatnonzero(valid))
    poly, isl = uniq // n_islands, uniq % n_islands
    order = np.lexsort((earliest, -face_votes, -counts, poly))
    head = order[np.r_[True, poly[order][1:] != poly[order][:-1]]]
    chosen = np.full(n_polys, -1, dtype=np.int64)
    chosen[poly[head]] = isl[head]
    return chosen


def seam_aware_landing(face_index: np.ndarray, bary: np.ndarray, layout: PolygonLayout, source_verts: np.ndarray,
                       source_faces: np.ndarray, islands: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Re-land target corners so that each target polygon uses one source island.

    Args:
        face_index (n_c,), bary (n_c, 3): each target corner's landing (per loop of ``layout``).
        layout: target polygons; source_verts (n_S, 3); source_faces (m_S, 3); islands (m_S,).
    Returns:
        (face_index (n_c,), bary (n_c, 3)) with every corner of polygon p on a triangle of
        its chosen island (corners already on such a triangle unchanged).
    """
    face_index, bary = face_index.copy(), bary.copy()
    poly_of = layout.loop_poly()
    owned = np.flatnonzero(poly_of >= 0)
    if owned.size == 0:
        return face_index, bary
    n_isl = int(islands.max()) + 1
    c_pair, i_pair = _islands_at_landing(face_index[owned], bary[owned], source_faces, islands)
    chosen = _majority_island(poly_of[owned], c_pair, i_pair, islands[face_index[owned]], layout.n_polys, n_isl)
    want = chosen[poly_of[owned]]
    redo = owned[islands[face_index[owned]] != want]
    verts = np.asarray(source_verts, dtype=np.float64)
    landing = (bary[redo, :, None] * verts[source_faces[face_index[redo]]]).sum(axis=1)
    f_new, b_new = nearest_in_islands(landing, chosen[poly_of[redo]], verts, source_faces, islands)
    face_index[redo] = f_new
    bary[redo] = b_new
    return face_index, bary


def nearest_in_islands(points: np.ndarray, wanted_island: np.ndarray, verts: np.ndarray, faces: np.ndarray,
                       islands: np.ndarray, k: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Nearest point of a given island for each query.

    Tries the triangles of the wanted island among the ``k`` with the nearest centroids;
    queries with none of them in the island fall back to an exact search over that
    island's triangles (one KD-tree per such island).

    Args: points (q, 3), wanted_island (q,), verts (n, 3), faces (m, 3), islands (m,).
    Returns: (face_index (q,), bary (q, 3)).
    """
    from scipy.spatial import cKDTree

    q = points.shape[0]
    face_index = np.full(q, -1, dtype=np.int64)
    bary = np.zeros((q, 3))
    if q == 0:
        return face_index, bary
    centroids = verts[faces].mean(axis=1)
    k = min(k, faces.shape[0])
    _, cand = cKDTree(centroids).query(points, k=k, workers=-1)
    cand = cand.reshape(q, k)
    ok = islands[cand] == wanted_island[:, None]
    rows, cols = np.nonzero(ok)
    if rows.size:
        b, d2 = project_onto_triangles(points, verts, faces, rows, cand[rows, cols])
        order = np.lexsort((d2, rows))
        r_sorted = rows[order]
        head = order[np.r_[True, r_sorted[1:] != r_sorted[:-1]]]
        face_index[rows[head]] = cand[rows[head], cols[head]]
        bary[rows[head]] = b[head]
    missing = np.flatnonzero(face_index < 0)
    # rare: far from the wanted island; one exact search per island involved
    for isl in np.unique(wanted_island[missing]):
        sel = missing[wanted_island[missing] == isl]
        sub = np.flatnonzero(islands == isl)
        pm = project_to_surface(points[sel], verts, faces[sub], n_seeds=8)
        face_index[sel] = sub[pm.face_index]
        bary[sel] = pm.bary
    return face_index, bary


def transfer_uvs(pmap: PreciseMap, source_verts, source_faces, source_corner_uvs, target_polygons,
                 seam_aware: bool = True, islands: np.ndarray | None = None) -> np.ndarray:
    """Transfer a UV layout (per-corner) from the source to the target's corners.

    Naive (``seam_aware=False``): each target corner takes the UV interpolated in the
    source triangle its vertex lands in. Across a source seam the corners of one
    target face then come from different UV islands and the face's UV triangle spans
    the gap between them.

    Seam-aware (default): each target polygon takes all its corner UVs from one
    source island, the one most of its corners land in (ties: the earliest corner's);
    a corner that lands in another island is re-expressed in the chosen island by the
    nearest point (in 3D, on the source surface) of that island's triangles.

    Args:
        pmap: target vertex -> source triangle (clean indexing).
        source_verts: (n_S, 3); source_faces: (m_S, 3) (None: ``pmap.faces``).
        source_corner_uvs: (m_S, 3, 2) UV of each corner of each source triangle.
        target_polygons: :class:`PolygonLayout` over target vertices (clean indexing), or
            an (m_T, k) face array.
        islands: optional (m_S,) precomputed :func:`uv_islands`.
    Returns:
        (n_loops, 2) UV per target corner, in loop order of ``target_polygons``.
    """
    layout = _as_layout(target_polygons)
    faces = pmap.faces if source_faces is None else np.asarray(source_faces, dtype=np.int64)
    uvs = np.asarray(source_corner_uvs, dtype=np.float64).reshape(faces.shape[0], 3, 2)
    face_index = pmap.face_index[layout.loop_vert]
    bary = pmap.bary[layout.loop_vert]
    if seam_aware:
        islands = uv_islands(faces, uvs) if islands is None else np.asarray(islands, dtype=np.int64)
        face_index, bary = seam_aware_landing(face_index, bary, layout, source_verts, faces, islands)
    return _corner_interp(face_index, bary, uvs)


def transfer_uvs_input(pmap: PreciseMap, source: InputMesh, target: InputMesh, loop_uvs,
                       seam_aware: bool = True) -> np.ndarray:
    """Input-level :func:`transfer_uvs`: source loop UVs (n_S_loops, 2) -> target loop UVs (n_T_loops, 2)."""
    table = source_corner_table(source, loop_uvs)
    tgt = target.polygons
    clean_layout = PolygonLayout(target.clean_vertex_of_input()[tgt.loop_vert], tgt.loop_start, tgt.loop_total)
    return transfer_uvs(pmap, source.clean.verts, source.clean.faces, table, clean_layout, seam_aware)


# ----------------------------------------------------------------- seam measure


def polygon_areas(points: np.ndarray, layout: PolygonLayout, corner_points: bool = False) -> np.ndarray:
    """(n_polys,) polygon areas as the sum of fan-triangle areas (2D or 3D points).

    ``corner_points``: ``points`` are per loop (e.g. UVs) instead of per vertex.
    """
    tri_loops, tri_poly = layout.fan_triangles()
    idx = tri_loops if corner_points else layout.loop_vert[tri_loops]
    p = np.asarray(points, dtype=np.float64)[idx]  # (t, 3, d)
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    if p.shape[2] == 2:
        tri_area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    else:
        tri_area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    return np.bincount(tri_poly, tri_area, minlength=layout.n_polys)


def seam_stretch_fraction(target_verts, target_polygons, target_corner_uvs, factor: float = 10.0,
                          reference_ratio: float | None = None) -> float:
    """Fraction of target faces whose UV area exceeds ``factor`` x what their 3D area implies.

    The implied UV area of a face is ``ratio * area_3d`` with ``ratio`` the texel
    density of the layout: ``reference_ratio`` if given (e.g. the source's total UV
    area / total 3D area), else the median UV/3D area ratio over the target's faces
    (robust to the few stretched ones). Faces of zero 3D area are not counted.

    Args: target_verts (n_T, 3); target_polygons layout or (m_T, k) faces;
    target_corner_uvs (n_loops, 2) in loop order.
    """
    layout = _as_layout(target_polygons)
    a3 = polygon_areas(target_verts, layout)
    auv = polygon_areas(target_corner_uvs, layout, corner_points=True)
    valid = a3 > 1e-14 * max(a3.max(), 1e-300)
    if not valid.any():
        return 0.0
    ratio = reference_ratio if reference_ratio is not None else float(np.median(auv[valid] / a3[valid]))
    return float(np.mean(auv[valid] > factor * ratio * a3[valid]))


def uv_density(verts, faces, corner_uvs) -> float:
    """Total UV area / total 3D area of a triangle mesh with (m, 3, 2) corner UVs."""
    uv = np.asarray(corner_uvs, dtype=np.float64)
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    auv = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    return float(auv / face_areas(np.asarray(verts, dtype=np.float64), np.asarray(faces)).sum())
