import os

import numpy as np

from diffumatch.demo import icosphere
from diffumatch.spectral import prepare_shape


def test_sphere_eigenvalues_follow_l_l_plus_1(tmp_path):
    v, f = icosphere(4)
    s = prepare_shape(v, f, k=36, cache_dir=str(tmp_path))
    # unit-area sphere has radius 1/sqrt(4 pi): lambda_l = 4 pi l (l + 1), multiplicity 2l+1
    ev = s.evals / (4 * np.pi)
    assert abs(ev[0]) < 1e-6
    start = 1
    for l in range(1, 6):
        block = ev[start:start + 2 * l + 1]
        assert np.allclose(block, l * (l + 1), rtol=0.03), (l, block)
        start += 2 * l + 1


def test_basis_is_mass_orthonormal(small_creature, tmp_path):
    s = prepare_shape(*small_creature, k=50, cache_dir=str(tmp_path))
    gram = s.evecs.T @ (s.mass[:, None] * s.evecs)
    assert np.allclose(gram, np.eye(50), atol=1e-8)
    assert np.isclose(s.area, 1.0, rtol=1e-6)
    assert np.all(np.diff(s.evals) >= -1e-9)


def test_cache_roundtrip_and_corrupt_entry_is_recomputed(small_creature, tmp_path):
    a = prepare_shape(*small_creature, k=40, cache_dir=str(tmp_path))
    path = os.path.join(str(tmp_path), "shapes", a.key + ".npz")
    assert os.path.exists(path)
    b = prepare_shape(*small_creature, k=40, cache_dir=str(tmp_path))
    assert np.array_equal(a.evecs, b.evecs) and (a.grad_x != b.grad_x).nnz == 0
    with open(path, "wb") as fh:
        fh.write(b"this is not an npz file")
    c = prepare_shape(*small_creature, k=40, cache_dir=str(tmp_path))
    assert np.allclose(np.abs(c.evecs), np.abs(a.evecs), atol=1e-8)
    with np.load(path) as d:  # the entry was rewritten with valid content
        assert d["evecs"].shape == a.evecs.shape
    # a truncated entry is also recomputed
    with open(path, "r+b") as fh:
        fh.truncate(100)
    d = prepare_shape(*small_creature, k=40, cache_dir=str(tmp_path))
    assert np.allclose(d.evals, a.evals)


def test_gradient_operator_is_exact_for_linear_functions(small_creature, tmp_path):
    s = prepare_shape(*small_creature, k=20, cache_dir=str(tmp_path))
    g = np.array([0.3, -1.2, 0.7])
    f = s.verts @ g
    gx, gy = s.grad_x @ f, s.grad_y @ f
    # the tangent part of g expressed in each frame
    ex = (s.frames[:, 0] * g).sum(1)
    ey = (s.frames[:, 1] * g).sum(1)
    err = np.hypot(gx - ex, gy - ey)
    assert np.median(err) < 0.05 * np.linalg.norm(g)


def test_non_manifold_mesh_with_loose_parts(tmp_path):
    v1, f1 = icosphere(2)
    v2, f2 = icosphere(1)
    v = np.vstack([v1, v2 * 0.3 + 3.0, [[0, 0, 5], [1, 0, 5], [0, 1, 5], [0, 0, 6]]])
    f = np.vstack([f1, f2 + len(v1)])
    n = len(v1) + len(v2)
    # a fin: three triangles sharing one edge (non-manifold)
    f = np.vstack([f, [[n, n + 1, n + 2], [n, n + 1, n + 3], [n, n + 1, 0]]])
    s = prepare_shape(v, f, k=30, cache_dir=str(tmp_path))
    assert np.isfinite(s.evecs).all() and np.isfinite(s.evals).all()
    assert (s.evals[:2] < 1e-4).all()  # at least two components -> two ~zero eigenvalues


def test_coarse_copy_keeps_the_frame_and_its_basis_matches_its_own(creature, tmp_path):
    from diffumatch.spectral import coarse_copy, eigenbasis

    s = prepare_shape(*creature, k=120, cache_dir=str(tmp_path))
    c = coarse_copy(s, 800)
    assert 700 <= c.n_verts <= 900 and c.evecs.shape == (c.n_verts, 120)
    assert coarse_copy(s, s.n_verts) is s and coarse_copy(s, 800) is c  # memoised
    # the parent's normalised frame, not a new one: the same centre and size
    assert np.allclose(c.mass @ c.verts / c.area, 0.0, atol=2e-3) and abs(c.area - 1.0) < 0.02
    gram = c.evecs.T @ (c.mass[:, None] * c.evecs)
    assert np.allclose(gram, np.eye(120), atol=1e-8)
    # the Ritz basis against the copy's own decomposition: the low eigenvalues within 2 %, and
    # each of its first 60 eigenfunctions inside the span of the copy's own first 70
    evals, evecs = eigenbasis(c.stiffness, c.mass, 120)
    assert np.allclose(c.evals[1:60], evals[1:60], rtol=0.02)
    captured = np.linalg.norm(evecs[:, :70].T @ (c.mass[:, None] * c.evecs[:, :60]), axis=0)
    assert captured.min() > 0.98


def test_wave_kernel_signatures_are_intrinsic(small_creature, tmp_path):
    from scipy.spatial.transform import Rotation

    from diffumatch.spectral import wave_kernel_signatures

    v, f = small_creature
    R = Rotation.from_euler("xyz", [50, -120, 25], degrees=True).as_matrix()
    a = prepare_shape(v, f, k=60, cache_dir=str(tmp_path))
    b = prepare_shape(v @ R.T * 3.0 + 1.0, f, k=60, cache_dir=str(tmp_path))  # moved and scaled: normalised away
    wa, wb = wave_kernel_signatures(a, k=60, n_energies=40), wave_kernel_signatures(b, k=60, n_energies=40)
    assert wa.shape == (len(v), 40) and np.all(wa >= 0.0) and np.isfinite(wa).all()
    assert np.abs(wa - wb).max() < 1e-6 * np.abs(wa).max()  # blind to the sign of each eigenvector too
    # each energy's signature integrates to one: the squared eigenfunctions are mass-normalised
    assert np.allclose(a.mass @ wa, 1.0, atol=1e-6)
    assert wave_kernel_signatures(a, k=60, n_energies=40) is wa  # memoised
