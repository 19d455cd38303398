import os
import re

import numpy as np
import pytest
import torch

from diffumatch.distill import distill_mask
from diffumatch.prior.denoiser import DiT, DiTConfig, n_parameters
from diffumatch.prior.precond import build_model, heun_sample

TINY = DiTConfig(width=32, depth=2, heads=2)


def _randomised(model):
    """Break the zero init so the network output is not trivially zero."""
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return model


@pytest.mark.parametrize("precond", ["edm", "vp"])
def test_denoiser_returns_input_as_sigma_goes_to_zero(precond):
    model = _randomised(build_model(TINY, precond)).eval()
    x = torch.rand(4, 1, 30, 30, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        errs = [float((model(x, s) - x).abs().max()) for s in (1e-1, 1e-2, 1e-4)]
    assert errs[2] < 1e-3 and errs[2] < errs[1] < errs[0]


def test_dit_shapes_and_patching():
    net = DiT(TINY)
    x = torch.rand(3, 1, 30, 30)
    assert torch.equal(net.unpatchify(net.patchify(x)), x)
    assert net.patchify(x).shape == (3, 36, 25)
    assert net(x, torch.zeros(3)).shape == x.shape
    assert n_parameters(DiT()) < 3_000_000


def _diag_maps(n, seed=0):
    rng = np.random.default_rng(seed)
    k = 30
    maps = np.zeros((n, k, k), np.float32)
    idx = np.arange(k)
    maps[:, idx, idx] = rng.uniform(0.6, 1.0, (n, k))
    maps[:, idx[1:], idx[:-1]] = rng.uniform(0, 0.3, (n, k - 1))
    return maps


@pytest.mark.parametrize("estimator", ["paper-min", "paper-median", "reference", "reference-sqrt"])
def test_masks_are_finite_nonnegative_and_seeded(estimator):
    model = _randomised(build_model(TINY, "edm")).eval()
    C = torch.as_tensor(_diag_maps(1)[0])
    m1 = distill_mask(model, C, generator=torch.Generator().manual_seed(3), estimator=estimator)
    m2 = distill_mask(model, C, generator=torch.Generator().manual_seed(3), estimator=estimator)
    m3 = distill_mask(model, C, generator=torch.Generator().manual_seed(4), estimator=estimator)
    assert m1.shape == (30, 30) and torch.isfinite(m1).all() and (m1 >= 0).all()
    assert torch.equal(m1, m2) and not torch.equal(m1, m3)
    with pytest.raises(ValueError, match="unknown mask estimator"):
        distill_mask(model, C, estimator="nope")


def test_shipped_prior_mask_favours_the_diagonal_of_a_true_map(small_creature):
    """With the shipped prior, a ground-truth |C| (a shape and its bent copy) gets low weights on its diagonal."""
    from diffumatch.demo import bend
    from diffumatch.prior.data import gt_abs_fmap, shape_basis
    from diffumatch.prior.weights import load_prior

    v, f = small_creature
    ev, _ = shape_basis(v, f, 30)
    ev2, m2 = shape_basis(bend(v, 0.4), f, 30)
    C = torch.as_tensor(gt_abs_fmap(ev, ev2, m2))
    m = distill_mask(load_prior(), C, generator=torch.Generator().manual_seed(0))
    k = torch.arange(30)
    assert m[k, k].mean() < 0.6 * m[(k[:, None] - k[None, :]).abs() > 5].mean()
    batch = distill_mask(load_prior(), torch.stack([C, C]), generator=torch.Generator().manual_seed(3))
    assert batch.shape == (2, 30, 30)


def test_few_training_steps_lower_the_loss(tmp_path):
    from diffumatch.prior.train import TrainConfig, heldout_loss, train

    maps = _diag_maps(512)
    cfg = TrainConfig(steps=150, batch=64, lr=1e-3, warmup=10, log_every=10, checkpoint_every=100, dit=TINY,
                      precond="edm")
    fresh = build_model(TINY, "edm")
    before = heldout_loss(fresh, maps[:64], "edm")
    result = train(maps, str(tmp_path), cfg, progress=False)
    after = heldout_loss(result["ema"], maps[:64], "edm")
    assert after < 0.7 * before
    lines = (tmp_path / "loss.csv").read_text().splitlines()
    assert lines[0] == "step,loss,lr,seconds" and len(lines) == 16
    # resuming a finished run is a no-op that keeps the step count
    again = train(maps, str(tmp_path), cfg, progress=False)
    assert again["stats"]["steps"] == 150


def test_train_prior_cli_records_the_run(tmp_path):
    from diffumatch.cli import main
    from diffumatch.prior.data import atomic_save_npz, dataset_stats

    data = str(tmp_path / "maps.npz")
    atomic_save_npz(data, maps=_diag_maps(64), stat_source=np.asarray("synthetic"), stat_n_maps=np.asarray(64))
    assert dataset_stats(data) == {"source": "synthetic", "n_maps": 64}
    args = ["train-prior", "--data", data, "--out", str(tmp_path / "run"), "--steps", "3", "--batch", "8",
            "--warmup", "1", "--width", "16", "--depth", "1", "--heads", "2", "--docs", str(tmp_path / "docs"),
            "--tag", "tiny", "-q"]
    assert main(args) == 0
    table = (tmp_path / "docs" / "BENCHMARKS.md").read_text()
    assert "<!-- bench:prior-training:start -->" in table and "| synthetic@tiny | 64 | ? |" in table
    # several sets train together; the row and the model card name both, with each licence
    more = str(tmp_path / "more.npz")
    atomic_save_npz(more, maps=_diag_maps(32), stat_source=np.asarray("quadrupeds"), stat_n_maps=np.asarray(32))
    weights = str(tmp_path / "mixed.safetensors")
    args[2:3] = [data, more]
    args[args.index("--out") + 1] = str(tmp_path / "run2")
    assert main(args + ["--export", weights]) == 0
    assert "| synthetic+quadrupeds@tiny | 96 | ? |" in (tmp_path / "docs" / "BENCHMARKS.md").read_text()
    card = open(weights[:-len(".safetensors")] + ".md").read()
    assert "synthetic+quadrupeds: 96 absolute" in card and "procedural animals made by our own code" in card


def test_weights_roundtrip_without_pickle(tmp_path):
    from diffumatch.prior.weights import load_prior, save_weights, sha256_of

    model = _randomised(build_model(TINY, "vp"))
    path = str(tmp_path / "w.safetensors")
    sha = save_weights(model, path, "vp")
    assert sha == sha256_of(path)
    loaded = load_prior(path)
    x = torch.rand(2, 1, 30, 30)
    with torch.no_grad():
        assert torch.allclose(loaded(x, 0.5), model.eval()(x, 0.5))
    with open(path, "rb") as fh:
        assert b"pickle" not in fh.read(200)
    with pytest.raises(FileNotFoundError, match="prior weights not found"):
        load_prior(str(tmp_path / "missing.safetensors"))


def test_heun_sampler_shapes():
    model = build_model(TINY, "edm").eval()
    out = heun_sample(model, (2, 1, 30, 30), steps=4, generator=torch.Generator().manual_seed(0))
    assert out.shape == (2, 1, 30, 30) and torch.isfinite(out).all()


def test_registered_shapes_give_identity_gt_and_right_shapes(small_creature):
    from diffumatch.demo import bend
    from diffumatch.prior.data import gt_abs_fmap, shape_basis

    v, f = small_creature
    ev, m = shape_basis(v, f, 30)
    C_self = gt_abs_fmap(ev, ev, m)
    assert C_self.shape == (30, 30) and C_self.dtype == np.float32
    assert np.allclose(C_self, np.eye(30), atol=1e-5)
    ev2, m2 = shape_basis(bend(v, 0.4), f, 30)
    C = gt_abs_fmap(ev, ev2, m2)
    assert np.trace(C[:6, :6] ** 2) / (C[:6, :6] ** 2).sum() > 0.8  # near-isometry: low block nearly diagonal


def test_anny_generator_is_registered():
    pytest.importorskip("anny", reason="the optional 'anny' package (engine[prior]) is not installed")
    from diffumatch.prior.data import AnnyGenerator

    gen = AnnyGenerator(seed=0)
    people = gen.sample(2)
    assert people.shape == (2, len(gen.keep), 3) and len(gen.keep) == 13348
    assert not np.allclose(people[0], people[1])
    assert gen.faces.max() == len(gen.keep) - 1


def test_anny_generator_respects_phenotype_ranges_and_pose_scale():
    pytest.importorskip("anny", reason="the optional 'anny' package (engine[prior]) is not installed")
    from diffumatch.prior.data import ANNY_PHENOTYPE_RANGES, AnnyGenerator

    still = AnnyGenerator(seed=1, phenotype_ranges={k: (0.5, 0.5) for k in ("gender", *ANNY_PHENOTYPE_RANGES)},
                          pose_scale=0.0)
    a, b = still.sample(2)
    assert np.allclose(a, b, atol=1e-5) and np.allclose(a, still.template(), atol=1e-5)
    posed = AnnyGenerator(seed=1, pose_scale=1.0, phenotype_ranges={"age": (0.9, 1.0)})
    assert posed.max_deg.max() > 0 and np.allclose(AnnyGenerator(seed=1).max_deg, 1.5 * posed.max_deg)
    # given ranges are merged into the defaults, as prior-data --phenotype does
    assert posed.phenotype_ranges == {**ANNY_PHENOTYPE_RANGES, "age": (0.9, 1.0)}


def test_gaussian_prior_is_the_closed_form_posterior_mean(tmp_path):
    from diffumatch.prior.data import atomic_save_npz
    from diffumatch.prior.gaussian import GaussianMapPrior
    from diffumatch.prior.weights import load_prior

    rng = np.random.default_rng(0)
    maps = np.abs(np.eye(30) + 0.1 * rng.standard_normal((200, 30, 30))).astype(np.float32)
    atomic_save_npz(str(tmp_path / "maps.npz"), maps=maps)
    prior = load_prior(str(tmp_path / "maps.npz"))
    assert isinstance(prior, GaussianMapPrior)
    x = torch.rand(3, 1, 30, 30)
    assert torch.allclose(prior(x, 1e-4), x, atol=1e-4)           # no noise: the observation
    assert torch.allclose(prior(x, 1e4), prior.mu.expand_as(x), atol=1e-4)  # all noise: the mean
    w = distill_mask(prior, torch.as_tensor(maps[0]), generator=torch.Generator().manual_seed(0))
    assert w.shape == (30, 30) and torch.isfinite(w).all() and (w >= 0).all()
    assert w.diagonal().mean() < w.mean()  # the prior expects a large diagonal: penalised least


SHIPPED = os.path.join(os.path.dirname(__file__), "..", "engine", "diffumatch", "prior", "weights")


@pytest.mark.parametrize("name", ["people", "people-animals"])
def test_shipped_weights_match_model_card(name):
    from diffumatch.prior.weights import (DEFAULT_PRIOR, DEFAULT_WEIGHTS, SHIPPED_PRIORS, load_prior, prior_file,
                                          sha256_of)

    path = prior_file(name)
    assert path == SHIPPED_PRIORS[name] and prior_file(None) == DEFAULT_WEIGHTS == SHIPPED_PRIORS[DEFAULT_PRIOR]
    if not os.path.exists(path):
        pytest.fail(f"shipped prior weights missing: {path}")
    card = open(os.path.splitext(path)[0] + ".md").read()
    sha = re.search(r"SHA-256 \| `([0-9a-f]{64})`", card).group(1)
    assert sha == sha256_of(path)
    assert os.path.getsize(path) < 20 * 2**20
    assert "anny" in card and "NEVER ship" not in card
    if name == "people-animals":
        assert "quadrupeds" in card and "procedural animals made by our own code" in card
    model = load_prior(name)
    with torch.no_grad():
        out = model(torch.rand(2, 1, 30, 30), 1.0)
    assert out.shape == (2, 1, 30, 30)


def test_marching_tetrahedra_closes_a_sphere_with_outward_normals():
    from diffumatch.mesh import euler_characteristic
    from diffumatch.prior.quadrupeds import marching_tetrahedra

    h = 0.1
    axis = np.arange(-1.5, 1.5 + h / 2, h)
    X, Y, Z = np.meshgrid(axis, axis, axis, indexing="ij")
    verts, faces = marching_tetrahedra(np.sqrt(X ** 2 + Y ** 2 + Z ** 2) - 1.0, np.full(3, -1.5), h)
    assert euler_characteristic(faces) == 2  # closed, no handles
    assert np.allclose(np.linalg.norm(verts, axis=1), 1.0, atol=0.02)
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
    assert abs(volume - 4.0 / 3.0 * np.pi) < 0.1  # positive: every triangle faces outwards


def test_quadruped_species_are_registered_animals():
    from diffumatch.prior.data import gt_abs_fmap, shape_basis
    from diffumatch.mesh import euler_characteristic
    from diffumatch.prior.quadrupeds import QuadrupedGenerator

    gen = QuadrupedGenerator(seed=3, n_verts=600, spacing=0.03)
    rest, faces, draw = gen.species()
    assert euler_characteristic(faces) == 2 and faces.max() == len(rest) - 1
    a, b = draw(), draw()
    assert a.shape == b.shape == rest.shape and not np.allclose(a, b)
    extent = rest.max(0) - rest.min(0)
    assert extent[0] > extent[2] and extent[1] > extent[2]  # long and tall, facing +x, narrow across
    # posing bends the limbs, not the surface: edge lengths stay within a factor of the rest's
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    ratio = np.linalg.norm(a[e[:, 0]] - a[e[:, 1]], axis=1) / np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1)
    assert np.median(ratio) == pytest.approx(1.0, abs=0.1)
    ev, m = shape_basis(rest, faces, 20)
    ev_a, m_a = shape_basis(a, faces, 20)
    assert np.allclose(gt_abs_fmap(ev, ev, m), np.eye(20), atol=1e-5)
    C = gt_abs_fmap(ev, ev_a, m_a)
    # a pose change is near-isometric: each low-frequency function goes to low frequencies
    # (perhaps to another of a near-equal eigenvalue: the legs' functions swap order)
    assert ((C[:5, :10] ** 2).sum(1) > 0.8).all()


def test_quadruped_dataset_pairs_stay_within_species(tmp_path):
    from diffumatch.prior.data import build_dataset, dataset_stats, load_dataset

    out = str(tmp_path / "quad.npz")
    stats = build_dataset("quadrupeds", out, n_shapes=6, n_maps=30, k=10, per_species=3, progress=False,
                          quadruped_options={"spacing": 0.035, "n_verts": 400})
    maps = load_dataset(out)
    # 2 species x 3 shapes: 12 template maps, then all 2 x 3 x 2 ordered pairs within a species
    assert maps.shape == (24, 10, 10) and stats["n_families"] == 2 and stats["n_maps"] == 24
    assert dataset_stats(out)["source"] == "quadrupeds" and np.isfinite(maps).all()
