"""Mesh input: read OFF/OBJ/PLY files, triangulate polygons, clean, normalise.

Everything downstream (spectral basis, DiffusionNet, matching) works on a
:class:`CleanMesh`: triangles only, no unreferenced / duplicate vertices, no
zero-area faces, centred at the area-weighted centroid and scaled to unit area.
The mapping back to the caller's vertex indexing is kept (``vertex_map``), so
results can be expressed on the original mesh.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np


class MeshError(ValueError):
    """A mesh that cannot be matched; the message names the problem."""


@dataclass(frozen=True)
class CleanMesh:
    """A triangle mesh ready for spectral processing.

    Attributes:
        verts: (n, 3) float64, centred and scaled to unit total area.
        faces: (m, 3) int64 indices into ``verts``.
        vertex_map: (n_input,) int64; input vertex i -> clean vertex ``vertex_map[i]``,
            or -1 for input vertices that were dropped (unreferenced).
        input_index: (n,) int64; one input vertex for each clean vertex (the first
            one merged into it), so clean indices can be reported on the input mesh.
        center: (3,) float64; the input-space centroid that was subtracted.
        scale: float; input-space coordinates = verts / scale + center.
    """

    verts: np.ndarray
    faces: np.ndarray
    vertex_map: np.ndarray
    input_index: np.ndarray
    center: np.ndarray
    scale: float

    @property
    def n_verts(self) -> int:
        return int(self.verts.shape[0])

    def to_input_space(self, points: np.ndarray) -> np.ndarray:
        """(k, 3) normalised coordinates -> (k, 3) coordinates of the input mesh."""
        return points / self.scale + self.center


def triangulate(faces) -> np.ndarray:
    """Fan-triangulate polygons.

    Args:
        faces: an (m, 3) int array, an (m, k) int array of k-gons, or a list of
            index sequences of any length >= 3 (n-gons).
    Returns:
        (t, 3) int64 triangles.
    """
    if isinstance(faces, np.ndarray) and faces.ndim == 2:
        faces = faces.astype(np.int64, copy=False)
        k = faces.shape[1]
        if k < 3:
            raise MeshError(f"faces must have at least 3 corners, got {k}")
        if k == 3:
            return faces
        tris = [np.stack([faces[:, 0], faces[:, i], faces[:, i + 1]], axis=1) for i in range(1, k - 1)]
        return np.concatenate(tris, axis=0)
    faces = list(faces)
    if not faces:
        return np.zeros((0, 3), dtype=np.int64)
    lengths = np.fromiter((len(f) for f in faces), dtype=np.int64, count=len(faces))
    if lengths.min() < 3:
        bad = int(np.argmin(lengths))
        raise MeshError(f"face {bad} has {lengths[bad]} corners; a face needs at least 3")
    flat = np.fromiter((i for f in faces for i in f), dtype=np.int64, count=int(lengths.sum()))
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    # fan triangulation, vectorised: triangle (f0, f_i, f_{i+1}) for i = 1..k-2
    n_tris = lengths - 2
    face_of_tri = np.repeat(np.arange(len(faces)), n_tris)
    local = np.arange(int(n_tris.sum())) - np.repeat(np.cumsum(n_tris) - n_tris, n_tris) + 1
    base = starts[face_of_tri]
    return np.stack([flat[base], flat[base + local], flat[base + local + 1]], axis=1)


def face_areas(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) triangle areas."""
    e1 = verts[faces[:, 1]] - verts[faces[:, 0]]
    e2 = verts[faces[:, 2]] - verts[faces[:, 0]]
    return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)


def mean_edge_length(verts: np.ndarray, faces: np.ndarray) -> float:
    """Mean length of the triangles' edges (interior edges counted once per side)."""
    e = verts[faces[:, [1, 2, 0]]] - verts[faces]
    return float(np.linalg.norm(e, axis=2).mean())


def farthest_point_samples(verts: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    """(min(n, len(verts)),) vertex indices spread over the shape by greedy farthest-point
    sampling in Euclidean distance, starting at vertex ``start`` (deterministic)."""
    n = min(int(n), len(verts))
    v = np.asarray(verts, dtype=np.float64)
    sq = np.einsum("ij,ij->i", v, v)
    idx = np.empty(n, dtype=np.int64)
    idx[0] = start
    # squared distances as |v|^2 - 2 v.p + |p|^2: one mat-vec per sample instead of a
    # (n, 3) difference array (the greedy order only needs the ranking, so no square root)
    dist = sq - 2.0 * (v @ v[start]) + sq[start]
    for i in range(1, n):
        j = int(np.argmax(dist))
        idx[i] = j
        np.minimum(dist, sq - 2.0 * (v @ v[j]) + sq[j], out=dist)
    return idx


def unique_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The undirected edges of triangles (m, 3): (edges (e, 2) sorted pairs, inverse (3m,)): the
    edge of each face's sides (01, 12, 20), all first sides first."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, inv = np.unique(edges, axis=0, return_inverse=True)
    return uniq, inv.reshape(-1)


def euler_characteristic(faces: np.ndarray) -> int:
    """V - E + F of a triangle mesh's used vertices: 2 for a closed surface without handles."""
    return int(len(np.unique(faces)) - len(unique_edges(faces)[0]) + len(faces))


def midpoint_subdivision(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """1-to-4 split of every triangle at its edge midpoints (new points lie on the surface).

    Returns (verts (n + e, 3): the input vertices, then one midpoint per unique edge;
    faces (4m, 3), consistently oriented with the input).
    """
    uniq, inv = unique_edges(faces)
    m = inv.reshape(3, -1) + len(verts)  # midpoints of the edges (01, 12, 20) of each face
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    new_f = np.concatenate([np.stack([a, m[0], m[2]], 1), np.stack([b, m[1], m[0]], 1),
                            np.stack([c, m[2], m[1]], 1), np.stack([m[0], m[1], m[2]], 1)])
    return np.concatenate([verts, verts[uniq].mean(axis=1)]), new_f


def decimate(verts: np.ndarray, faces: np.ndarray, n_target_verts: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric-error decimation to about ``n_target_verts`` vertices (copies; inputs untouched).

    Uses fast-simplification (Garland-Heckbert quadrics with a fast edge-collapse
    scheduler). Returns (verts (k, 3) float64, faces (f, 3) int64).
    """
    import fast_simplification

    verts = np.ascontiguousarray(verts, dtype=np.float64).copy()
    faces = np.ascontiguousarray(faces, dtype=np.int64).copy()
    # closed surfaces have about twice as many triangles as vertices (Euler)
    target_faces = int(min(faces.shape[0], max(8, 2 * n_target_verts)))
    pv, pf = fast_simplification.simplify(verts, faces, target_count=target_faces)
    return np.asarray(pv, dtype=np.float64), np.asarray(pf, dtype=np.int64)


def clean_mesh(verts, faces, *, normalise: bool = True, area_eps: float = 1e-12) -> CleanMesh:
    """Validate, triangulate and clean a mesh; optionally centre and scale to unit area.

    Drops duplicate vertices (exactly equal coordinates are merged), faces that
    collapse or have (relative) zero area, duplicate faces, and unreferenced vertices.

    Args:
        verts: (n, 3) coordinates.
        faces: triangles, quads or n-gons (see :func:`triangulate`).
    Raises:
        MeshError: naming the problem (empty, NaN/inf coordinates, bad indices,
            all faces degenerate, ...).
    """
    verts = np.asarray(verts, dtype=np.float64)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise MeshError(f"vertices must be an (n, 3) array, got shape {verts.shape}")
    if verts.shape[0] == 0:
        raise MeshError("mesh is empty: it has no vertices")
    if not np.isfinite(verts).all():
        bad = np.flatnonzero(~np.isfinite(verts).all(axis=1))
        raise MeshError(f"mesh has {len(bad)} vertices with NaN or infinite coordinates (first: {bad[0]})")
    tris = triangulate(faces)
    if tris.shape[0] == 0:
        raise MeshError("mesh has no faces")
    if tris.min() < 0 or tris.max() >= verts.shape[0]:
        raise MeshError(
            f"face indices out of range: they span [{tris.min()}, {tris.max()}] "
            f"but the mesh has {verts.shape[0]} vertices"
        )
    n_input = verts.shape[0]
    # merge exactly coincident vertices, keeping the input order (first occurrence)
    _, first_idx, inverse = np.unique(verts, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(first_idx)
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    uniq = verts[first_idx[order]]
    inverse = rank[inverse]
    tris = inverse[tris]
    # drop faces with repeated corners, then (near-)zero-area faces
    keep = (tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])
    tris = tris[keep]
    if tris.shape[0]:
        areas = face_areas(uniq, tris)
        extent = float(np.ptp(uniq, axis=0).max())
        tris = tris[areas > area_eps * max(extent, 1e-300) ** 2]
    if tris.shape[0] == 0:
        raise MeshError("all faces are degenerate (zero area or repeated corners)")
    # drop duplicate faces (same corner set)
    _, first = np.unique(np.sort(tris, axis=1), axis=0, return_index=True)
    tris = tris[np.sort(first)]
    # drop unreferenced vertices
    used = np.zeros(uniq.shape[0], dtype=bool)
    used[tris.ravel()] = True
    new_index = np.full(uniq.shape[0], -1, dtype=np.int64)
    new_index[used] = np.arange(int(used.sum()))
    clean_v = uniq[used]
    clean_f = new_index[tris]
    if clean_v.shape[0] < 4:
        raise MeshError(f"mesh is too small to match: {clean_v.shape[0]} usable vertices (need at least 4)")
    vertex_map = new_index[inverse]
    assert vertex_map.shape[0] == n_input
    input_index = np.full(clean_v.shape[0], -1, dtype=np.int64)
    referenced = np.flatnonzero(vertex_map >= 0)
    input_index[vertex_map[referenced[::-1]]] = referenced[::-1]  # first input vertex wins

    center = np.zeros(3)
    scale = 1.0
    if normalise:
        areas = face_areas(clean_v, clean_f)
        total = float(areas.sum())
        centroids = clean_v[clean_f].mean(axis=1)
        center = (areas[:, None] * centroids).sum(axis=0) / total
        scale = 1.0 / np.sqrt(total)
        clean_v = (clean_v - center) * scale
    return CleanMesh(clean_v, clean_f.astype(np.int64), vertex_map, input_index, center, float(scale))


# ---------------------------------------------------------------- file formats


def load_mesh(path: str | os.PathLike) -> tuple[np.ndarray, list | np.ndarray]:
    """Read an OFF, OBJ or PLY (ascii or binary) file.

    Returns:
        verts (n, 3) float64 and faces (an (m, k) int array, or a list of
        index lists when polygon sizes vary).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MeshError(f"no such mesh file: {path}")
    ext = os.path.splitext(path)[1].lower()
    readers = {".off": _read_off, ".obj": _read_obj, ".ply": _read_ply}
    if ext not in readers:
        raise MeshError(f"unsupported mesh format '{ext}' ({path}); use .off, .obj or .ply")
    try:
        return readers[ext](path)
    except MeshError:
        raise
    except Exception as exc:  # malformed file: say which and why
        raise MeshError(f"could not read {path}: {exc}") from exc


def _faces_array(faces: list) -> list | np.ndarray:
    if faces and all(len(f) == len(faces[0]) for f in faces):
        return np.asarray(faces, dtype=np.int64)
    return faces


def _read_off(path: str):
    with open(path, "r") as fh:
        lines = [ln.split("#")[0].strip() for ln in fh]
    lines = [ln for ln in lines if ln]
    head = lines[0]
    if not head.upper().endswith("OFF"):
        raise MeshError(f"{path} is not an OFF file (header '{head[:20]}')")
    counts_line = 1
    if len(head.split()) > 1:  # "OFF n m e" on one line
        counts = head.split()[1:]
        counts_line = 0
    else:
        counts = lines[1].split()
    nv, nf = int(counts[0]), int(counts[1])
    start = counts_line + 1
    verts = np.array([ln.split()[:3] for ln in lines[start:start + nv]], dtype=np.float64)
    faces = []
    for ln in lines[start + nv:start + nv + nf]:
        parts = ln.split()
        k = int(parts[0])
        faces.append([int(x) for x in parts[1:1 + k]])
    if verts.shape[0] != nv or len(faces) != nf:
        raise MeshError(f"{path} is truncated: expected {nv} vertices and {nf} faces")
    return verts.reshape(-1, 3), _faces_array(faces)


def _read_obj(path: str):
    verts, faces = [], []
    with open(path, "r") as fh:
        for ln in fh:
            if ln.startswith("v "):
                verts.append([float(x) for x in ln.split()[1:4]])
            elif ln.startswith("f "):
                idx = []
                for tok in ln.split()[1:]:
                    i = int(tok.split("/")[0])
                    idx.append(i - 1 if i > 0 else len(verts) + i)
                faces.append(idx)
    return np.asarray(verts, dtype=np.float64).reshape(-1, 3), _faces_array(faces)


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _read_ply(path: str):
    with open(path, "rb") as fh:
        if fh.readline().strip() != b"ply":
            raise MeshError(f"{path} is not a PLY file")
        fmt = None
        elements = []  # (name, count, [(prop_name, dtype | (count_dtype, item_dtype))])
        while True:
            line = fh.readline()
            if not line:
                raise MeshError(f"{path}: PLY header has no end_header")
            parts = line.decode("ascii", "replace").split()
            if not parts:
                continue
            if parts[0] == "format":
                fmt = parts[1]
            elif parts[0] == "element":
                elements.append((parts[1], int(parts[2]), []))
            elif parts[0] == "property":
                if parts[1] == "list":
                    elements[-1][2].append((parts[4], (_PLY_TYPES[parts[2]], _PLY_TYPES[parts[3]])))
                else:
                    elements[-1][2].append((parts[2], _PLY_TYPES[parts[1]]))
            elif parts[0] == "end_header":
                break
        body = fh.read()
    verts, faces = None, []
    if fmt == "ascii":
        rows = body.decode("ascii").split("\n")
        pos = 0
        for name, count, props in elements:
            chunk = rows[pos:pos + count]
            pos += count
            if name == "vertex":
                names = [p[0] for p in props]
                cols = [names.index(c) for c in ("x", "y", "z")]
                arr = np.array([r.split() for r in chunk], dtype=np.float64)
                verts = arr[:, cols]
            elif name == "face":
                for r in chunk:
                    vals = r.split()
                    k = int(vals[0])
                    faces.append([int(x) for x in vals[1:1 + k]])
        return verts, _faces_array(faces)
    if fmt not in ("binary_little_endian", "binary_big_endian"):
        raise MeshError(f"{path}: unsupported PLY format {fmt}")
    endian = "<" if fmt == "binary_little_endian" else ">"
    offset = 0
    for name, count, props in elements:
        if all(not isinstance(t, tuple) for _, t in props):
            dt = np.dtype([(p, endian + t) for p, t in props])
            arr = np.frombuffer(body, dtype=dt, count=count, offset=offset)
            offset += dt.itemsize * count
            if name == "vertex":
                verts = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
            continue
        if name != "face" or len(props) != 1:
            raise MeshError(f"{path}: unsupported PLY element layout for '{name}'")
        cnt_t, item_t = props[0][1]
        cnt_dt, item_dt = np.dtype(endian + cnt_t), np.dtype(endian + item_t)
        # fast path: all faces have the same size (checked from the first one)
        k = int(np.frombuffer(body, dtype=cnt_dt, count=1, offset=offset)[0])
        dt = np.dtype([("n", cnt_dt), ("idx", item_dt, (k,))])
        arr = np.frombuffer(body, dtype=dt, count=count, offset=offset)
        if (arr["n"] == k).all():
            faces = arr["idx"].astype(np.int64)
            offset += dt.itemsize * count
        else:
            faces = []
            for _ in range(count):
                kk = int(np.frombuffer(body, dtype=cnt_dt, count=1, offset=offset)[0])
                offset += cnt_dt.itemsize
                faces.append(np.frombuffer(body, dtype=item_dt, count=kk, offset=offset).tolist())
                offset += item_dt.itemsize * kk
    return verts, faces if isinstance(faces, np.ndarray) else _faces_array(faces)


def save_off(path: str | os.PathLike, verts: np.ndarray, faces: np.ndarray) -> None:
    """Write a triangle/polygon mesh as ascii OFF."""
    with open(path, "w") as fh:
        fh.write(f"OFF\n{len(verts)} {len(faces)} 0\n")
        np.savetxt(fh, np.asarray(verts), fmt="%.9g")
        f = np.asarray(faces)
        np.savetxt(fh, np.hstack([np.full((len(f), 1), f.shape[1]), f]), fmt="%d")
