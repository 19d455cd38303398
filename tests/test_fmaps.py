import pytest
import torch

from conftest import permuted
from diffumatch import fmaps
from diffumatch.spectral import prepare_shape


def test_nearest_neighbor_chunked_equals_brute_force():
    g = torch.Generator().manual_seed(0)
    q, r = torch.randn(1000, 17, generator=g), torch.randn(777, 17, generator=g)
    brute = torch.cdist(q, r).argmin(1)
    for chunk in (1, 64, 333, 5000):
        assert torch.equal(fmaps.nearest_neighbor(q, r, chunk=chunk), brute)


def test_masked_solve_equals_dense_reference():
    g = torch.Generator().manual_seed(1)
    k_s, k_t, d = 7, 5, 11
    A, B = torch.randn(k_s, d, generator=g, dtype=torch.float64), torch.randn(k_t, d, generator=g, dtype=torch.float64)
    M = torch.rand(k_t, k_s, generator=g, dtype=torch.float64)
    lam = 0.37
    C = fmaps.solve_masked_fmap(A, B, M, lam)
    # dense: vec(C) row-major; ||C A - B||^2 = ||(I kron A^T) vec(C) - vec(B)||^2
    K = torch.kron(torch.eye(k_t, dtype=torch.float64), A.T.contiguous())
    H = K.T @ K + lam * torch.diag(M.reshape(-1))
    ref = torch.linalg.solve(H, K.T @ B.reshape(-1)).reshape(k_t, k_s)
    assert torch.allclose(C, ref, atol=1e-10)
    # no mask -> least squares
    assert torch.allclose(fmaps.solve_masked_fmap(A, B), torch.linalg.lstsq(A.T, B.T).solution.T, atol=1e-10)
    # batched leading dimension
    Cb = fmaps.solve_masked_fmap(torch.stack([A, A]), torch.stack([B, B]), torch.stack([M, M]), lam)
    assert torch.allclose(Cb[1], ref, atol=1e-10)


def test_masks_shapes_and_zero_on_matching_spectra():
    ev = torch.linspace(0, 5, 30)
    for m in (fmaps.laplacian_mask(ev, ev), fmaps.resolvent_mask(ev, ev, 0.5)):
        assert m.shape == (30, 30) and (m >= 0).all() and torch.allclose(m.diagonal(), torch.zeros(30), atol=1e-7)
        assert m[0, -1] > m[0, 1]
    s = fmaps.slanted_mask(20, 30, slope=0.5)
    assert s.shape == (20, 30) and s[0, 0] == 0 and s[10, 20] == 0 and s.max() == 1


@pytest.mark.parametrize("samples,k,step", [(0, 80, 1), (400, 60, 2)])
def test_zoomout_recovers_a_vertex_permutation_exactly(creature, tmp_path, samples, k, step):
    # samples > 0: the sampled variant fits C on that many of the 2562 target vertices; the
    # final point map uses all of them and must still be the exact ground truth
    v, f = creature
    vp, fp, perm = permuted(v, f)
    src = prepare_shape(v, f, k=k, cache_dir=str(tmp_path))
    tgt = prepare_shape(vp, fp, k=k, cache_dir=str(tmp_path))
    ops_s, ops_t = src.torch_ops(dtype=torch.float64), tgt.torch_ops(dtype=torch.float64)
    # ground-truth map: target vertex i is source vertex perm[i]
    gt = torch.as_tensor(perm)
    C_gt = fmaps.p2p_to_fmap(gt, ops_s["evecs"][:, :20], ops_t["evecs"][:, :20], ops_t["mass"])
    noisy = C_gt + 0.05 * torch.randn(C_gt.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    quad = None
    if samples:
        idx, w = tgt.quadrature_samples(samples)
        quad = (torch.as_tensor(idx), torch.as_tensor(w))
    C, p2p = fmaps.zoomout(noisy, ops_s["evecs"], ops_t["evecs"], ops_t["mass"], k, step=step, samples=quad)
    assert torch.equal(p2p, gt)
    assert torch.allclose(C.abs().diagonal(), torch.ones(k, dtype=torch.float64), atol=1e-6)


def test_p2p_fmap_roundtrip_identity(small_creature, tmp_path):
    s = prepare_shape(*small_creature, k=30, cache_dir=str(tmp_path))
    ops = s.torch_ops(dtype=torch.float64)
    ident = torch.arange(s.n_verts)
    C = fmaps.p2p_to_fmap(ident, ops["evecs"], ops["evecs"], ops["mass"])
    assert torch.allclose(C, torch.eye(30, dtype=torch.float64), atol=1e-10)
    assert torch.equal(fmaps.fmap_to_p2p(C, ops["evecs"], ops["evecs"]), ident)


def test_zoomout_schedule():
    assert fmaps.zoomout_schedule(30, 150, 1)[:2] == [31, 32] and fmaps.zoomout_schedule(30, 150, 1)[-1] == 150
    assert fmaps.zoomout_schedule(30, 150, 50) == [80, 130, 150]


def test_quadrature_samples_cover_the_area(small_creature, tmp_path):
    s = prepare_shape(*small_creature, k=30, cache_dir=str(tmp_path))
    idx, w = s.quadrature_samples(100)
    assert idx.shape == (100,) and len(set(idx.tolist())) == 100
    assert (w > 0).all() and abs(w.sum() - s.area) < 1e-9 * s.area
    assert s.quadrature_samples(100)[0] is idx  # memoised


def test_sampled_zoomout_refuses_fewer_samples_than_basis_functions(small_creature, tmp_path):
    s = prepare_shape(*small_creature, k=30, cache_dir=str(tmp_path))
    ops = s.torch_ops()
    idx, w = s.quadrature_samples(25)
    with pytest.raises(ValueError, match="more target samples"):
        fmaps.zoomout(torch.eye(20), ops["evecs"], ops["evecs"], ops["mass"], 30, step=5,
                      samples=(torch.as_tensor(idx), torch.as_tensor(w, dtype=torch.float32)))
