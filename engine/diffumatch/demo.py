"""Licence-free demo meshes generated in code: a lumpy asymmetric "creature" and a
bent, differently tessellated copy of it, with the analytic ground-truth map.

The creature is a star-shaped surface r(d) over directions d of the unit sphere;
the source samples d on a subdivided icosahedron, the target on a UV sphere, then
bends the target (a rotation that grows along the body axis), so the two meshes
share no vertex or triangle layout and differ in pose.
"""
from __future__ import annotations

import os

import numpy as np

from .mesh import midpoint_subdivision, save_off

# bump directions, widths and heights: deliberately asymmetric (no intrinsic symmetry)
_BUMPS = [((0.0, 0.0, 1.0), 0.10, 0.9), ((0.9, 0.0, -0.45), 0.06, 0.6), ((-0.7, 0.5, -0.5), 0.05, 0.45),
          ((0.1, -0.95, 0.3), 0.04, 0.35), ((-0.3, 0.3, 0.9), 0.02, 0.25)]


def icosphere(subdivisions: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere: (n, 3) vertices, (m, 3) faces."""
    t = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t],
                  [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], dtype=np.float64)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
                  [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(subdivisions):
        n = len(v)
        v, f = midpoint_subdivision(v, f)
        v[n:] /= np.linalg.norm(v[n:], axis=1, keepdims=True)  # midpoints onto the sphere
    return v, f


def uv_sphere(n_lat: int = 40, n_lon: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Unit UV sphere with poles, quads as two triangles: (n, 3), (m, 3)."""
    theta = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    v = np.concatenate([[[0, 0, 1.0]], ring, [[0, 0, -1.0]]])
    idx = np.arange(len(ring)).reshape(n_lat - 1, n_lon) + 1
    nxt = np.roll(idx, -1, axis=1)
    faces = [np.stack([np.zeros(n_lon, int), idx[0], nxt[0]], 1)]
    for r in range(n_lat - 2):
        faces += [np.stack([idx[r], idx[r + 1], nxt[r + 1]], 1), np.stack([idx[r], nxt[r + 1], nxt[r]], 1)]
    faces.append(np.stack([np.full(n_lon, len(v) - 1), nxt[-1], idx[-1]], 1))
    return v, np.concatenate(faces).astype(np.int64)


def creature_radius(d: np.ndarray) -> np.ndarray:
    """(n,) radius of the creature along unit directions d (n, 3)."""
    r = np.ones(len(d))
    for c, w, h in _BUMPS:
        c = np.asarray(c) / np.linalg.norm(c)
        r += h * np.exp(-((d - c) ** 2).sum(1) / w)
    return r


def bend(points: np.ndarray, angle: float = 0.6) -> np.ndarray:
    """Bend along z: rotate each point about the y axis by an angle growing with z."""
    z = points[:, 2]
    a = angle * (z - z.min()) / np.ptp(z)
    c, s = np.cos(a), np.sin(a)
    x = c * points[:, 0] + s * points[:, 2]
    zz = -s * points[:, 0] + c * points[:, 2]
    return np.stack([x, points[:, 1], zz], 1)


def demo_pair():
    """(source_verts, source_faces, target_verts, target_faces, gt) with gt (n_T,) the analytic
    nearest source vertex (by sphere direction) of each target vertex."""
    ds, fs = icosphere(4)
    dt, ft = uv_sphere(48, 80)
    vs = ds * creature_radius(ds)[:, None]
    vt = bend(dt * creature_radius(dt)[:, None]) * 1.3 + np.array([3.0, 0.5, 0.0])
    from scipy.spatial import cKDTree

    gt = cKDTree(ds).query(dt)[1]
    return vs, fs, vt, ft, gt


def write_demo_pair(out_dir: str) -> tuple[str, str]:
    """Write ``creature_source.off`` and ``creature_target.off`` (+ ground truth) into ``out_dir``."""
    os.makedirs(out_dir, exist_ok=True)
    vs, fs, vt, ft, gt = demo_pair()
    src, tgt = os.path.join(out_dir, "creature_source.off"), os.path.join(out_dir, "creature_target.off")
    save_off(src, vs, fs)
    save_off(tgt, vt, ft)
    np.savetxt(os.path.join(out_dir, "creature_gt_p2p.txt"), gt, fmt="%d")
    return src, tgt
