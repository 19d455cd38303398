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


def test_snapshots_do_not_change_the_optimisation(pair, prior):
    plain = optimise_pair(*pair, prior, small(iterations=3))
    snap = optimise_pair(*pair, prior, small(iterations=3, snapshots=(1, 2)))
    assert sorted(snap.snapshots) == [1, 2, 3] and sorted(plain.snapshots) == [3]
    assert torch.equal(plain.C12, snap.C12)
    assert [h["total"] for h in plain.history] == [h["total"] for h in snap.history]


def test_final_map_raw_is_the_unregularised_solve(pair, prior):
    res = optimise_pair(*pair, prior, small(iterations=2, final_map="raw"))
    raw, masked = res.snapshots[2]
    assert torch.equal(res.C12, raw) and not torch.equal(raw, masked)


@pytest.mark.parametrize("kw", [dict(sds_style="reference", sds_batch=4), dict(proper_from="raw"),
                                dict(losses=("sds",))])
def test_loss_variants_run_and_leave_the_prior_alone(pair, prior, kw):
    prior.requires_grad_(True)
    try:
        res = optimise_pair(*pair, prior, small(iterations=2, **kw))
        assert all(p.grad is None for p in prior.parameters())
        assert np.isfinite([h["total"] for h in res.history]).all()
    finally:
        prior.requires_grad_(False)


def test_reference_sds_pulls_negative_coefficients_to_zero(prior):
    """The official release's SDS compares |C| with the signed map: negative entries get a large gradient."""
    from diffumatch.zeroshot import _sds_loss

    C = torch.tensor([[0.5, -0.5], [0.5, 0.5]]).repeat(2, 1, 1).requires_grad_(True)
    s = ZeroShotSettings(sds_style="reference", sds_batch=8, lr=1e-3)
    tiny = DiTConfig(width=16, depth=1, heads=2)
    model = build_model(tiny, "edm").eval()
    _sds_loss(C, lambda x, sig: model(torch.nn.functional.pad(x, (0, 28, 0, 28)), sig)[..., :2, :2],
              s, torch.Generator().manual_seed(0)).backward()
    g = C.grad[0]
    assert g[0, 1] < -0.5 and abs(g[0, 0]) < 0.05


def test_cli_zero_shot_overrides():
    from diffumatch.cli import set_zero_shot_option

    zs = ZeroShotSettings()
    for item in ("iterations=7", "losses=proper", "snapshots=1,5", "net.width=16", "lr=0.01", "final_map=raw"):
        set_zero_shot_option(zs, item)
    assert (zs.iterations, zs.losses, zs.snapshots, zs.net.width, zs.lr, zs.final_map) == \
        (7, ("proper",), (1, 5), 16, 0.01, "raw")
    with pytest.raises(SystemExit):
        set_zero_shot_option(zs, "no_such=1")


def test_early_stop_on_a_calm_map(pair, prior):
    seen = []
    # lr 0: the map never changes, so the run stops after min_iterations
    res = optimise_pair(*pair, prior, small(iterations=40, lr=0.0, mask_every=2, stop_tol=1e-6, stop_patience=2,
                                            min_iterations=6), progress=lambda i, n, l: seen.append(i))
    assert res.steps == 6 and len(res.history) == 6 and seen[-1] == 40
    assert [h.get("map_change") for h in res.history][2::2] == [0.0, 0.0]
    moving = optimise_pair(*pair, prior, small(iterations=8, lr=1e-2, mask_every=2, stop_tol=1e-9, min_iterations=2))
    assert moving.steps == 8 and sorted(moving.snapshots) == [8]


def test_float64_loop_runs_the_same_network_in_double(pair, prior):
    """The double-precision ablation starts from the same network (its descriptors agree with
    float32's to float32 precision) and hands float32 maps to the pipeline. The maps themselves
    are not compared: the unregularised solve and ZoomOut's nearest neighbours amplify rounding."""
    from diffumatch.diffusionnet import xyz_features
    from diffumatch.zeroshot import _coefficients

    S, T = pair
    s = small()
    A = {}
    for name in ("float32", "float64"):
        dt = getattr(torch, name)
        net = s.net.build(s.seed).to("cpu", dt)
        with torch.no_grad():
            A[name] = _coefficients(net, xyz_features(S, "cpu", None, dt), xyz_features(T, "cpu", None, dt),
                                    S.torch_ops("cpu", dt), T.torch_ops("cpu", dt), s.k)[0]
    assert A["float64"].dtype == torch.float64
    assert float((A["float64"].float() - A["float32"]).norm() / A["float32"].norm()) < 1e-4
    double = optimise_pair(*pair, prior, small(iterations=2, dtype="float64"))
    assert double.C12.dtype == torch.float32 and double.A_src.dtype == torch.float32
    assert all(r.dtype == torch.float32 for r, _ in double.snapshots.values())
    assert np.isfinite([h["total"] for h in double.history]).all()
    with pytest.raises(ValueError, match="dtype"):
        optimise_pair(*pair, prior, small(dtype="float16"))


def test_per_direction_denoiser_calls_see_one_map_each(pair, prior):
    calls = []

    def counting(x, sigma):
        calls.append(x.shape[0])
        return prior(x, sigma)

    optimise_pair(*pair, counting, small(iterations=1, mask_samples=16))
    batched, calls[:] = list(calls), []
    res = optimise_pair(*pair, counting, small(iterations=1, mask_samples=16, batch_directions=False))
    # masks: 16 noisy copies of both maps; SDS: one draw of each; then the final masked map's mask
    assert batched == [32, 2, 16]
    assert calls == [16, 16, 1, 1, 16] and np.isfinite(res.history[0]["total"])
