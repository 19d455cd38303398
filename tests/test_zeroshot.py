import numpy as np
import pytest
import torch

from diffumatch import Cancelled, MatchSettings, match, prepare_shape
from diffumatch.diffusionnet import FeatureNetSettings
from diffumatch.prior.denoiser import DiTConfig
from diffumatch.prior.precond import build_model
from diffumatch.zeroshot import ZeroShotSettings, optimise_pair


@pytest.fixture(scope="module")
def pair(small_creature):
    from diffumatch.demo import bend

    v, f = small_creature
    return prepare_shape(v, f, k=60), prepare_shape(bend(v, 0.5), f, k=60)


@pytest.fixture(scope="module")
def prior():
    model = build_model(DiTConfig(width=32, depth=2, heads=2), "edm")
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.02 * torch.randn(p.shape, generator=g))
    return model.eval()


def small(**kw):
    base = dict(iterations=2, net=FeatureNetSettings(width=32, out=32, blocks=2, k_eig=60), mask_samples=16,
                k_proper=40)
    base.update(kw)
    return ZeroShotSettings(**base)


def test_one_step_lowers_the_loss(pair, prior):
    res = optimise_pair(*pair, prior, small(losses=("proper",), mask_every=100, lr=1e-4))
    assert res.history[1]["proper"] < res.history[0]["proper"]


def test_prior_and_masks_get_no_gradient(pair, prior):
    prior.requires_grad_(True)
    try:
        optimise_pair(*pair, prior, small(iterations=3))
        assert all(p.grad is None for p in prior.parameters())
    finally:
        prior.requires_grad_(False)


def test_cancel_stops_within_one_step(pair, prior):
    steps = []
    with pytest.raises(Cancelled):
        optimise_pair(*pair, prior, small(iterations=50), progress=lambda i, n, l: steps.append(i),
                      should_cancel=lambda: len(steps) >= 1)
    assert steps == [1]


def test_fixed_seed_reproduces_the_map(pair, prior):
    s = MatchSettings(k_final=50, seed=4, zero_shot=small(iterations=3))
    a = match(*pair, "full", s, prior=prior)
    b = match(*pair, "full", MatchSettings(k_final=50, seed=4, zero_shot=small(iterations=3)), prior=prior)
    assert np.array_equal(a.p2p, b.p2p) and np.array_equal(a.fmap_init, b.fmap_init)
    assert a.method == "diffumatch" and a.fmap.shape == (50, 50)
