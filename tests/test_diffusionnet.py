import torch

from conftest import permuted
from diffumatch.diffusionnet import DiffusionNet, seeded_diffusionnet
from diffumatch.spectral import prepare_shape


def test_permutation_equivariance(small_creature, tmp_path):
    v, f = small_creature
    vp, fp, perm = permuted(v, f, seed=3)
    a = prepare_shape(v, f, k=64, cache_dir=str(tmp_path))
    b = prepare_shape(vp, fp, k=64, cache_dir=str(tmp_path))
    net = seeded_diffusionnet(5, out_channels=16, width=32, n_blocks=2, k_eig=64).double()
    # non-zero diffusion times so that diffusion and gradients are exercised
    with torch.no_grad():
        for blk in net.blocks:
            blk.diffusion.diffusion_time.uniform_(1e-3, 1e-2)
        ops_a, ops_b = a.torch_ops(dtype=torch.float64), b.torch_ops(dtype=torch.float64)
        fa = net(ops_a["verts"], ops_a)
        fb = net(ops_b["verts"], ops_b)
    assert torch.allclose(fb, fa[torch.as_tensor(perm)], atol=1e-6 * fa.abs().max())


def test_seeded_and_deterministic(small_creature, tmp_path):
    s = prepare_shape(*small_creature, k=64, cache_dir=str(tmp_path))
    ops = s.torch_ops()
    n1, n2, n3 = seeded_diffusionnet(1), seeded_diffusionnet(1), seeded_diffusionnet(2)
    with torch.no_grad():
        f1, f2, f3 = (n(ops["verts"], ops) for n in (n1, n2, n3))
    assert torch.equal(f1, f2) and not torch.allclose(f1, f3)
    assert f1.shape == (s.n_verts, 128)
    # seeding does not disturb the global RNG stream
    torch.manual_seed(0)
    x = torch.rand(3)
    torch.manual_seed(0)
    seeded_diffusionnet(7)
    assert torch.equal(torch.rand(3), x)


def test_default_architecture():
    net = DiffusionNet()
    assert len(net.blocks) == 4 and net.first.out_features == 128 and net.k_eig == 128
    net.train()
    assert all(not isinstance(m, torch.nn.Dropout) for m in net.modules())
