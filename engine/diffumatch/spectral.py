"""Spectral operators of a mesh: Laplacian, lumped mass, eigenbasis, tangent gradients.

:func:`prepare_shape` turns arrays (V, F) into a :class:`PreparedShape`; the
expensive part (eigen-decomposition, gradient operators) is cached on disk,
keyed by a hash of the cleaned geometry and the settings, so preparing the same
mesh again costs a file read.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from .mesh import CleanMesh, clean_mesh

CACHE_VERSION = 1
DEFAULT_K = 200


@dataclass
class PreparedShape:
    """A cleaned mesh with its spectral operators (all in normalised coordinates).

    Attributes:
        mesh: the :class:`CleanMesh` (n vertices, m triangles).
        stiffness: (n, n) sparse, symmetric positive semi-definite cotangent Laplacian W.
        mass: (n,) lumped (diagonal) vertex areas S; the Laplace-Beltrami operator is S^-1 W.
        evals: (k,) ascending eigenvalues of W phi = lambda S phi.
        evecs: (n, k) S-orthonormal eigenvectors (Phi^T S Phi = I).
        grad_x, grad_y: (n, n) sparse; per-vertex tangent-plane gradient, x / y components
            in the frame ``frames`` (DiffusionNet's spatial gradient features).
        frames: (n, 3, 3) per-vertex [x axis, y axis, normal].
        name: a label for reports.
        memo: derived data memoised by the engine (see :meth:`quadrature_samples`).
        key: the content hash the operators were cached under.
    """

    mesh: CleanMesh
    stiffness: sp.csr_matrix
    mass: np.ndarray
    evals: np.ndarray
    evecs: np.ndarray
    grad_x: sp.csr_matrix
    grad_y: sp.csr_matrix
    frames: np.ndarray
    name: str = ""
    key: str = ""
    _torch_cache: dict = field(default_factory=dict, repr=False, compare=False)
    # derived data the engine memoises per shape (quadrature samples, the symmetry self-map)
    memo: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def verts(self) -> np.ndarray:
        return self.mesh.verts

    @property
    def faces(self) -> np.ndarray:
        return self.mesh.faces

    @property
    def n_verts(self) -> int:
        return self.mesh.n_verts

    @property
    def area(self) -> float:
        return float(self.mass.sum())

    def quadrature_samples(self, m: int) -> tuple[np.ndarray, np.ndarray]:
        """m vertices spread over the shape, each weighted by the area it stands for.

        Farthest-point samples (Euclidean, from vertex 0, so deterministic); each sample's
        weight is the summed lumped mass of the vertices nearest to it (its Voronoi cell),
        so ``sum_i w_i f(x_i)`` approximates the surface integral of a smooth f. Memoised.
        Returns: idx (m,) int64, weights (m,) float64 (summing to the shape's area).
        """
        m = min(int(m), self.n_verts)
        if ("samples", m) not in self.memo:
            from scipy.spatial import cKDTree

            from .mesh import farthest_point_samples

            idx = farthest_point_samples(self.verts, m)
            cell = cKDTree(self.verts[idx]).query(self.verts)[1]
            weights = np.bincount(cell, weights=self.mass, minlength=m)
            self.memo[("samples", m)] = (idx, weights)
        return self.memo[("samples", m)]

    def torch_ops(self, device="cpu", dtype=None):
        """The operators as torch tensors on ``device`` (memoised per device/dtype).

        Returns a dict with verts (n,3), mass (n,), evals (k,), evecs (n,k),
        grad_x / grad_y (sparse COO (n,n)).
        """
        import torch

        dtype = dtype or torch.float32
        key = (str(device), dtype)
        if key not in self._torch_cache:

            def sparse(m):
                m = m.tocoo()
                idx = torch.from_numpy(np.vstack([m.row, m.col]).astype(np.int64))
                return torch.sparse_coo_tensor(idx, torch.from_numpy(m.data), m.shape, check_invariants=False).to(
                    device=device, dtype=dtype).coalesce()

            self._torch_cache[key] = {
                "verts": torch.as_tensor(self.verts, dtype=dtype, device=device),
                "mass": torch.as_tensor(self.mass, dtype=dtype, device=device),
                "evals": torch.as_tensor(self.evals, dtype=dtype, device=device),
                "evecs": torch.as_tensor(self.evecs, dtype=dtype, device=device),
                "grad_x": sparse(self.grad_x),
                "grad_y": sparse(self.grad_y),
            }
        return self._torch_cache[key]


# ------------------------------------------------------------------ operators


def laplacian_and_mass(verts: np.ndarray, faces: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """Cotangent stiffness W (n,n) and lumped mass (n,) robust to non-manifold meshes.

    Uses robust-laplacian (intrinsic Delaunay on a tufted cover, Sharp & Crane 2020):
    it stays positive semi-definite with non-negative weights on non-manifold,
    sliver-ridden input where the plain cotangent formula breaks down.
    """
    import robust_laplacian

    W, M = robust_laplacian.mesh_laplacian(np.ascontiguousarray(verts), np.ascontiguousarray(faces))
    return W.tocsr(), np.asarray(M.diagonal()).astype(np.float64)


def eigenbasis(stiffness: sp.spmatrix, mass: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """First k generalised eigenpairs of W phi = lambda S phi (shift-invert Lanczos).

    Returns:
        evals (k,) ascending, clipped at 0; evecs (n, k), S-orthonormal.
    """
    n = stiffness.shape[0]
    k = min(k, n - 2)
    S = sp.diags(mass)
    # a tiny diagonal shift keeps the factorisation of W - sigma S non-singular
    # on shapes with several connected components (several zero eigenvalues)
    eps = 1e-8
    W = (stiffness + eps * S).tocsc()
    rng = np.random.default_rng(0)  # seeded start vector: deterministic bases
    v0 = rng.standard_normal(n)
    for attempt in range(3):
        try:
            evals, evecs = sla.eigsh(W, k=k, M=S.tocsc(), sigma=-1e-6 * (10 ** attempt), which="LM", v0=v0)
            break
        except (RuntimeError, sla.ArpackNoConvergence):
            if attempt == 2:
                raise
    order = np.argsort(evals)
    evals = np.clip(evals[order] - eps, 0.0, None)
    return evals, _signs_fixed(evecs[:, order])


def _signs_fixed(evecs: np.ndarray) -> np.ndarray:
    """(n, k) eigenvectors, each with its largest-magnitude entry made positive: determinism."""
    idx = np.argmax(np.abs(evecs), axis=0)
    return evecs * np.sign(evecs[idx, np.arange(evecs.shape[1])])[None, :]


def _gradient_operators(mesh: CleanMesh) -> tuple[np.ndarray, sp.csr_matrix, sp.csr_matrix]:
    """The mesh's (n, 3, 3) tangent frames and its x / y gradient operators in them."""
    frames = tangent_frames(vertex_normals(mesh.verts, mesh.faces))
    return (frames, *edge_gradient_operators(mesh.verts, mesh.faces, frames))


def biharmonic_embedding(shape: PreparedShape) -> np.ndarray:
    """(n, k') spectral embedding whose Euclidean distances are biharmonic distances.

    ``d_B(i, j)^2 = sum_k (phi_k(i) - phi_k(j))^2 / lambda_k^2`` over the non-constant
    eigenpairs (Lipman et al. 2010): an intrinsic, smooth stand-in for geodesic distance
    that needs no extra solve. The 1 / lambda^2 decay makes the truncated basis enough.
    Zero eigenvalues (one per connected part) are left out, so distances between loose
    parts are not meaningful.
    """
    keep = shape.evals > 1e-8 * max(float(shape.evals.max()), 1e-30)
    return shape.evecs[:, keep] / shape.evals[keep][None, :]


def wave_kernel_signatures(shape: PreparedShape, k: int = 100, n_energies: int = 100,
                           variance: float = 7.0) -> np.ndarray:
    """(n, n_energies) wave-kernel signatures (Aubry et al. 2011) from the first ``k`` eigenpairs.

    ``WKS(x, e) = sum_j phi_j(x)^2 g_e(lambda_j) / sum_j g_e(lambda_j)`` with Gaussians
    ``g_e`` in log-eigenvalue, centred on ``n_energies`` energies spread evenly between the
    smallest and the largest non-zero log-eigenvalue used, of width ``variance`` energy steps.
    Intrinsic (isometry-invariant) and blind to reflections. Memoised in ``shape.memo``.
    """
    key = ("wks", k, n_energies, variance)
    if key not in shape.memo:
        k = min(k, shape.evals.shape[0])
        keep = shape.evals[:k] > 1e-8 * max(float(shape.evals[:k].max()), 1e-30)  # constants say nothing
        log_ev, phi = np.log(shape.evals[:k][keep]), shape.evecs[:, :k][:, keep]
        energies = np.linspace(log_ev[0], log_ev[-1], n_energies)
        sigma = variance * max(float(energies[1] - energies[0]), 1e-12) if n_energies > 1 else 1.0
        g = np.exp(-((energies[:, None] - log_ev[None, :]) ** 2) / (2.0 * sigma ** 2))  # (n_energies, k')
        shape.memo[key] = (phi ** 2) @ (g / g.sum(1, keepdims=True)).T
    return shape.memo[key]


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n, 3) area-weighted unit vertex normals (isolated cases fall back to +z)."""
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    vn = np.zeros_like(verts)
    for c in range(3):
        np.add.at(vn, faces[:, c], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    bad = norm[:, 0] < 1e-20
    vn[bad] = [0.0, 0.0, 1.0]
    norm[bad] = 1.0
    return vn / norm


def tangent_frames(normals: np.ndarray) -> np.ndarray:
    """(n, 3, 3) frames [x, y, n]; x is any unit vector orthogonal to n.

    The spatial gradient features of DiffusionNet are invariant to the choice of x
    (a rotation of the frame is a complex phase that cancels), so any smooth
    deterministic choice works.
    """
    n = normals
    # pick the global axis least aligned with the normal, project it out
    axis = np.eye(3)[np.argmin(np.abs(n), axis=1)]
    x = axis - (axis * n).sum(1, keepdims=True) * n
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(n, x)
    return np.stack([x, y, n], axis=1)


def edge_gradient_operators(verts: np.ndarray, faces: np.ndarray, frames: np.ndarray,
                            reg: float = 1e-5) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Per-vertex tangent gradient by weighted least squares over the 1-ring edges.

    For vertex i with neighbours j, the edge vectors e_ij projected in i's tangent
    frame give 2D rows E_i (deg x 2); the gradient g_i solves
    min sum_j (e_ij . g - (f_j - f_i))^2 + reg |g|^2, i.e. g_i = (E^T E + reg I)^-1 E^T df.
    Returns (n, n) sparse matrices G_x, G_y with g_i = (G_x f, G_y f)_i.
    """
    n = verts.shape[0]
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], axis=0)
    e = np.unique(np.concatenate([e, e[:, ::-1]], axis=0), axis=0)  # directed, both ways
    i, j = e[:, 0], e[:, 1]
    vec = verts[j] - verts[i]
    ex = (vec * frames[i, 0]).sum(1)
    ey = (vec * frames[i, 1]).sum(1)
    # per-vertex 2x2 normal matrix, scale-aware regulariser
    a = np.bincount(i, ex * ex, n)
    b = np.bincount(i, ex * ey, n)
    c = np.bincount(i, ey * ey, n)
    mean_sq = np.bincount(i, ex * ex + ey * ey, n) / np.maximum(np.bincount(i, minlength=n), 1)
    a = a + reg * mean_sq + 1e-30
    c = c + reg * mean_sq + 1e-30
    det = a * c - b * b
    inv_a, inv_b, inv_c = c / det, -b / det, a / det
    wx = inv_a[i] * ex + inv_b[i] * ey  # weight of (f_j - f_i) in g_x
    wy = inv_b[i] * ex + inv_c[i] * ey
    rows = np.concatenate([i, i])
    cols = np.concatenate([j, i])
    gx = sp.csr_matrix((np.concatenate([wx, -wx]), (rows, cols)), shape=(n, n))
    gy = sp.csr_matrix((np.concatenate([wy, -wy]), (rows, cols)), shape=(n, n))
    return gx, gy


# ---------------------------------------------------------------------- cache


def default_cache_dir() -> str:
    return os.environ.get("DIFFUMATCH_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "diffumatch"))


def _content_key(mesh: CleanMesh, k: int) -> str:
    h = hashlib.sha256()
    h.update(f"v{CACHE_VERSION};k={k};".encode())
    h.update(np.ascontiguousarray(mesh.verts, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()[:32]


def atomic_save_npz(path: str, **arrays) -> None:
    """Write an .npz so that readers never see a half-written file."""
    folder = os.path.dirname(path) or "."
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _sparse_to_arrays(prefix: str, m: sp.spmatrix) -> dict:
    m = m.tocoo()
    return {f"{prefix}_row": m.row.astype(np.int32), f"{prefix}_col": m.col.astype(np.int32),
            f"{prefix}_data": m.data, f"{prefix}_shape": np.asarray(m.shape)}


def _sparse_from_arrays(prefix: str, d) -> sp.csr_matrix:
    shape = tuple(int(s) for s in d[f"{prefix}_shape"])
    return sp.csr_matrix((d[f"{prefix}_data"], (d[f"{prefix}_row"], d[f"{prefix}_col"])), shape=shape)


def _load_cached(path: str, n: int, k: int):
    try:
        with np.load(path, allow_pickle=False) as d:
            out = {
                "stiffness": _sparse_from_arrays("W", d), "mass": d["mass"], "evals": d["evals"],
                "evecs": d["evecs"], "grad_x": _sparse_from_arrays("gx", d),
                "grad_y": _sparse_from_arrays("gy", d), "frames": d["frames"],
            }
        ok = (out["evecs"].shape == (n, k) and out["mass"].shape == (n,) and out["frames"].shape == (n, 3, 3)
              and all(np.isfinite(out[x]).all() for x in ("mass", "evals", "evecs")))
        return out if ok else None
    except Exception as exc:  # corrupt / truncated / foreign file: recompute
        warnings.warn(f"ignoring unreadable cache entry {path}: {exc}")
        return None


# ------------------------------------------------------------------ entry point


def prepare_shape(verts, faces, *, k: int = DEFAULT_K, name: str = "", cache_dir: str | None = None,
                  use_cache: bool = True) -> PreparedShape:
    """Clean a mesh and compute (or load from cache) its spectral operators.

    Args:
        verts: (n, 3) coordinates in any units / placement.
        faces: triangles, quads or n-gons.
        k: number of eigenpairs (default 200).
        cache_dir: folder of the on-disk cache (default ``$DIFFUMATCH_CACHE`` or
            ``~/.cache/diffumatch``); ``use_cache=False`` disables it.
    """
    mesh = clean_mesh(verts, faces)
    k = min(k, mesh.n_verts - 2)
    key = _content_key(mesh, k)
    path = os.path.join(cache_dir or default_cache_dir(), "shapes", key + ".npz")
    ops = _load_cached(path, mesh.n_verts, k) if use_cache and os.path.exists(path) else None
    if ops is None:
        W, mass = laplacian_and_mass(mesh.verts, mesh.faces)
        evals, evecs = eigenbasis(W, mass, k)
        frames, gx, gy = _gradient_operators(mesh)
        ops = {"stiffness": W, "mass": mass, "evals": evals, "evecs": evecs,
               "grad_x": gx, "grad_y": gy, "frames": frames}
        if use_cache:
            try:
                atomic_save_npz(path, mass=mass, evals=evals, evecs=evecs, frames=frames,
                                **_sparse_to_arrays("W", W), **_sparse_to_arrays("gx", gx),
                                **_sparse_to_arrays("gy", gy))
            except OSError as exc:  # read-only / full disk: the result is still valid
                warnings.warn(f"could not write shape cache {path}: {exc}")
    return PreparedShape(mesh=mesh, name=name, key=key, **ops)


def prepare_file(path: str, **kwargs) -> PreparedShape:
    """Load a mesh file and prepare it (see :func:`prepare_shape`)."""
    from .mesh import load_mesh

    verts, faces = load_mesh(path)
    kwargs.setdefault("name", os.path.splitext(os.path.basename(path))[0])
    return prepare_shape(verts, faces, **kwargs)


def coarse_copy(shape: PreparedShape, n_verts: int, smoothing: float = 3e-3) -> PreparedShape:
    """A decimated copy of ``shape`` with about ``n_verts`` vertices, in ``shape``'s frame.

    The copy keeps the parent's normalised coordinates (no re-centring or re-scaling), so
    a rigid rotation found on it applies to the parent as it is. Its operators are its own,
    but its basis is not decomposed again. The parent's k eigenfunctions, read at each copy
    vertex's nearest parent vertex and smoothed by one implicit heat step of ``smoothing``
    (unit-area time; the nearest-vertex reading is jagged at the copy's edge scale, which
    raised the Ritz eigenvalues by 9-13 %), span the copy's low frequencies. A Rayleigh-Ritz
    step in that span (a (k, k) generalised eigenproblem with the copy's stiffness and mass)
    gives an S-orthonormal basis and its eigenvalues. On 1000- and 2000-vertex copies of a
    FAUST or SCAPE shape the first 60 eigenvalues are within 1 % of the copy's own and the
    first 150 within 3 %, for a tenth of a shift-invert decomposition's time
    (tests/test_spectral.py checks the agreement). Memoised on ``shape.memo``, not on disk: it
    costs less than a cache read.
    """
    import scipy.linalg as la
    from scipy.spatial import cKDTree

    from .mesh import decimate

    if n_verts >= shape.n_verts:
        return shape
    memo_key = ("coarse_copy", int(n_verts), float(smoothing))
    if memo_key in shape.memo:
        return shape.memo[memo_key]
    mesh = clean_mesh(*decimate(shape.verts, shape.faces, n_verts), normalise=False)
    W, mass = laplacian_and_mass(mesh.verts, mesh.faces)
    k = min(shape.evecs.shape[1], mesh.n_verts - 2)
    sampled = shape.evecs[cKDTree(shape.verts).query(mesh.verts)[1], :k]  # (n_c, k)
    smooth = sla.splu((sp.diags(mass) + smoothing * W).tocsc()).solve(mass[:, None] * sampled)
    evals, coeffs = la.eigh(smooth.T @ (W @ smooth), smooth.T @ (mass[:, None] * smooth))
    evecs = _signs_fixed(smooth @ coeffs)
    frames, gx, gy = _gradient_operators(mesh)
    copy = PreparedShape(mesh=mesh, stiffness=W, mass=mass, evals=np.clip(evals, 0.0, None), evecs=evecs,
                         grad_x=gx, grad_y=gy, frames=frames, name=f"{shape.name} (coarse)",
                         key=_content_key(mesh, k) + "-coarse")
    shape.memo[memo_key] = copy
    return copy
