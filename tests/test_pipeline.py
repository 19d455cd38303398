import json
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import data_dir, permuted
from diffumatch import Cancelled, MatchSettings, match, p2p_on_input_meshes, prepare_shape
from diffumatch.bench.geodesic import geodesic_errors, geodesic_table
from diffumatch.mesh import save_off


@pytest.mark.parametrize("method,zoomout_samples", [("ini-zoomout-resolvent", 0), ("ini-zoomout-laplacian", 0),
                                                    ("ini-zoomout-resolvent", 500)])
def test_axiomatic_pipeline_recovers_permutation(creature, method, zoomout_samples):
    v, f = creature
    vp, fp, perm = permuted(v, f, seed=1)
    src, tgt = prepare_shape(v, f), prepare_shape(vp, fp)
    corr = match(src, tgt, method, MatchSettings(k_final=60, zoomout_step=2, zoomout_samples=zoomout_samples))
    assert corr.p2p.dtype == np.int64 and corr.p2p.shape == (len(vp),)
    assert (corr.p2p == perm).mean() > 0.99
    assert corr.fmap.shape == (60, 60) and corr.fmap_init.shape == (30, 30)


def test_fixed_seed_reproduces_map(small_creature):
    from diffumatch.demo import bend

    v, f = small_creature
    src, tgt = prepare_shape(v, f), prepare_shape(bend(v), f)
    a = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(seed=3, k_final=50))
    b = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(seed=3, k_final=50))
    assert np.array_equal(a.p2p, b.p2p) and np.array_equal(a.fmap, b.fmap)


def test_cancel_and_progress(small_creature):
    s = prepare_shape(*small_creature)
    seen = []
    match(s, s, "ini-zoomout-resolvent", MatchSettings(k_final=40), progress=lambda st, fr: seen.append(fr))
    assert seen[-1] == 1.0 and all(b >= a for a, b in zip(seen, seen[1:]))
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 2

    with pytest.raises(Cancelled):
        match(s, s, "ini-zoomout-resolvent", MatchSettings(k_final=60, zoomout_step=1), should_cancel=cancel)
    assert len(calls) == 3  # stopped at the first poll that said so


def test_p2p_on_input_meshes_handles_dropped_and_merged_vertices(small_creature):
    v, f = small_creature
    # target: extra unreferenced vertex and a duplicated vertex
    vt = np.vstack([v, v[0] + 1e-3, v[1]])
    ft = f.copy()
    ft[ft == 1] = len(v) + 1  # use the duplicate of vertex 1 instead of vertex 1
    src, tgt = prepare_shape(v, f), prepare_shape(vt, ft)
    corr = match(src, tgt, "spatial-nearest")
    out = p2p_on_input_meshes(corr, src, tgt, vt)
    assert out.shape == (len(vt),)
    assert out[len(v)] == out[0]  # the loose vertex borrows its nearest kept neighbour's match
    with pytest.raises(ValueError, match="unreferenced"):
        p2p_on_input_meshes(corr, src, tgt)


def test_geodesic_error_of_ground_truth_is_zero(small_creature, tmp_path):
    v, f = small_creature
    path = tmp_path / "s.off"
    save_off(path, v, f)
    vts = np.arange(0, len(v), 3)
    table = geodesic_table(str(path), vts)
    errs = geodesic_errors(np.arange(len(v)), vts, vts, table)
    assert np.allclose(errs, 0.0, atol=1e-7)
    shifted = geodesic_errors(np.roll(np.arange(len(v)), 1), vts, vts, table)
    assert shifted.mean() > 0.01


def _write_dataset(root, shapes):
    os.makedirs(root / "shapes")
    os.makedirs(root / "correspondences")
    for name, (v, f, vts) in shapes.items():
        save_off(root / "shapes" / f"{name}.off", v, f)
        np.savetxt(root / "correspondences" / f"{name}.vts", vts + 1, fmt="%d")


def test_bench_cli_end_to_end(tmp_path, small_creature):
    from diffumatch.demo import bend

    v, f = small_creature
    vp, fp, perm = permuted(bend(v), f, seed=2)
    lm = np.arange(0, len(v), 5)
    inv = np.argsort(perm)
    _write_dataset(tmp_path / "TOY", {"toy0": (v, f, lm), "toy1": (bend(v), f, lm), "toy2": (vp, fp, inv[lm])})
    docs = tmp_path / "docs"
    cmd = [sys.executable, "-m", "diffumatch", "bench", "--data", str(tmp_path / "TOY"), "--method",
           "ini-zoomout-resolvent", "--out", str(tmp_path / "out"), "--docs", str(docs), "-q", "--zoomout-step", "10"]
    subprocess.run(cmd, check=True, timeout=300)
    lines = [json.loads(x) for x in open(tmp_path / "out" / "pairs.jsonl")]
    assert [(r["source"], r["target"]) for r in lines] == [("toy0", "toy1"), ("toy0", "toy2"), ("toy1", "toy2")]
    assert all(set(r) >= {"source", "target", "error_x100", "seconds"} for r in lines)
    summary = json.load(open(tmp_path / "out" / "summary.json"))
    for key in ("dataset", "method", "protocol", "n_pairs", "mean_error_x100", "median_seconds_per_pair",
                "machine", "date", "git_rev"):
        assert key in summary
    assert summary["dataset"] == "TOY" and summary["n_pairs"] == 3 and summary["mean_error_x100"] < 5
    assert (tmp_path / "out" / "pck.png").stat().st_size > 1000
    md = (docs / "BENCHMARKS.md").read_text()
    assert "| TOY | ini-zoomout-resolvent | unordered | 3 |" in md
    assert (docs / "bench" / "TOY__ini-zoomout-resolvent.json").exists()
    # a pair file protocol and a limit
    (tmp_path / "pairs.txt").write_text("toy2 toy0\n")
    cmd2 = cmd[:-2] + ["--pairs", str(tmp_path / "pairs.txt"), "--out", str(tmp_path / "out2"), "--docs", "",
                       "--no-mirror-check"]
    subprocess.run(cmd2, check=True, timeout=300)
    summary2 = json.load(open(tmp_path / "out2" / "summary.json"))
    assert summary2["n_pairs"] == 1 and summary2["settings"]["mirror_check"] is False
    # rotated targets + alignment: each pair records the chosen rotation's angle to the truth
    cmd3 = cmd[:-2] + ["--rotate-target", "0", "--align", "auto", "--limit", "1", "--out", str(tmp_path / "out3")]
    subprocess.run(cmd3, check=True, timeout=300)
    rec = json.loads(open(tmp_path / "out3" / "pairs.jsonl").readline())
    assert 0.0 <= rec["align_error_deg"] <= 180.0
    summary3 = json.load(open(tmp_path / "out3" / "summary.json"))
    assert summary3["align_wrong_pairs"] in (0, 1) and summary3["method"] == "ini-zoomout-resolvent-rotated"
    # a shard runs its own pairs, each with the target rotation of its protocol index
    cmd4 = cmd[:-2] + ["--rotate-target", "0", "--align", "auto", "--shard", "0/2", "--out", str(tmp_path / "out4"),
                       "--docs", ""]
    subprocess.run(cmd4, check=True, timeout=300)
    shard = [json.loads(x) for x in open(tmp_path / "out4" / "pairs.jsonl")]
    assert [(r["source"], r["target"]) for r in shard] == [("toy0", "toy1"), ("toy1", "toy2")]
    assert shard[0]["error_x100"] == rec["error_x100"] and shard[0]["align_error_deg"] == rec["align_error_deg"]
    md = (docs / "BENCHMARKS.md").read_text()
    assert "| TOY | ini-zoomout-resolvent-rotated | unordered | 1 |" in md and "## Alignment: chosen source" in md
    # the ground-truth rigid fit (diagnostic) undoes the target's rotation
    cmd4 = cmd[:-2] + ["--rotate-target", "0", "--gt-align", "--limit", "1", "--out", str(tmp_path / "out4"),
                       "--docs", ""]
    subprocess.run(cmd4, check=True, timeout=300)
    summary4 = json.load(open(tmp_path / "out4" / "summary.json"))
    assert summary4["method"] == "ini-zoomout-resolvent-rotated-gtaligned" and summary4["gt_align"]
    assert summary4["mean_error_x100"] < 5
    # small turns of the target, refined from the ground-truth fit to the target as given
    cmd6 = cmd[:-2] + ["--rotate-target", "0", "--rotate-max-deg", "20", "--gt-align", "--align", "refine",
                       "--align-search", "6", "--limit", "1", "--out", str(tmp_path / "out6"), "--docs", ""]
    subprocess.run(cmd6, check=True, timeout=300)
    summary6 = json.load(open(tmp_path / "out6" / "summary.json"))
    assert summary6["method"] == "ini-zoomout-resolvent-rotated20deg-gtaligned" and summary6["rotate_max_deg"] == 20
    rec = json.loads(open(tmp_path / "out6" / "pairs.jsonl").readline())
    assert 0.0 <= rec["align_error_deg"] <= 180.0 and "align_race" not in rec and len(rec["align_search"]) <= 6
    # the mirror-check probe records the method's, the mirrored and the checked map's errors
    cmd5 = cmd[:-2] + ["--mirror-probe", "--limit", "1", "--out", str(tmp_path / "out5")]
    subprocess.run(cmd5, check=True, timeout=300)
    rec = json.loads(open(tmp_path / "out5" / "pairs.jsonl").readline())
    assert {"mirror_detected", "mirror_restored", "error_mirrored_x100", "error_method_x100"} <= set(rec)
    assert json.load(open(tmp_path / "out5" / "summary.json"))["mirror_probe"]["detected_pairs"] in (0, 1)
    md = (docs / "BENCHMARKS.md").read_text()
    # the probe's row goes to the mirror table only, not to the accuracy table before it
    assert "## Mirror check" in md and "mirrorprobe" not in md.split("## Mirror check")[0]


def test_match_cli(tmp_path):
    from diffumatch.demo import write_demo_pair

    src, tgt = write_demo_pair(str(tmp_path))
    out = tmp_path / "m.npz"
    r = subprocess.run([sys.executable, "-m", "diffumatch", "match", src, tgt, "-o", str(out), "-q"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    d = np.load(out)
    gt = np.loadtxt(tmp_path / "creature_gt_p2p.txt", dtype=int)
    assert d["p2p"].dtype == np.int64 and d["p2p"].shape == gt.shape and d["fmap"].shape == (150, 150)
    bad = subprocess.run([sys.executable, "-m", "diffumatch", "match", src, str(tmp_path / "nope.off"), "-o",
                          str(out)], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "no such mesh file" in bad.stderr


def test_search_options_reach_the_settings():
    import argparse

    from diffumatch.cli import _degrees_list, _settings, build_parser

    args = build_parser().parse_args(["match", "a.off", "b.off", "-o", "m.npz", "--align-search", "6",
                                      "--align-search-deg", "30,15", "--align-search-samples", "0",
                                      "--align-turn-each", "0", "--align-race-by", "distortion",
                                      "--align-race-samples", "1500", "--align-rival-blind-fit", "0",
                                      "--align-rival-blind-margin", "0.05", "--align-lean-gap", "0.06",
                                      "--align-lean-distortion", "0.2", "--align-full-refit", "1"])
    s = _settings(args)
    assert (s.align_search, s.align_search_deg, s.align_search_samples) == (6, (30.0, 15.0), 0)
    assert (s.align_rival_blind_fit, s.align_rival_blind_margin) == (0.0, 0.05)
    assert (s.align_lean_gap, s.align_lean_distortion) == (0.06, 0.2)
    assert s.align_turn_each is False and s.align_race_by == "distortion" and s.align_race_samples == 1500
    assert s.align_full_refit is True
    untouched = _settings(build_parser().parse_args(["match", "a.off", "b.off", "-o", "m.npz"]))
    assert untouched == MatchSettings(align=untouched.align)  # no option given: the settings' defaults
    for bad in ("20,x", "0,10", ""):
        with pytest.raises(argparse.ArgumentTypeError):
            _degrees_list(bad)


def test_faust_pair_spatial_nearest_matches_protocol_check():
    """A harness check on real data: one FAUST pair under spatial-nearest (skips without data)."""
    from diffumatch.bench.datasets import Dataset
    from diffumatch.spectral import prepare_file

    ds = Dataset.from_folder(data_dir("FAUST_r"))
    S, T = prepare_file(ds.shapes["080"]), prepare_file(ds.shapes["081"])
    corr = match(S, T, "spatial-nearest")
    errs = geodesic_errors(p2p_on_input_meshes(corr, S, T), ds.vts("080"), ds.vts("081"),
                           geodesic_table(ds.shapes["080"], ds.vts("080")))
    assert 3 < errs.mean() * 100 < 40


def test_a_registered_set_without_vts_files_gets_shared_landmarks(tmp_path, small_creature):
    """SCAPE_fullres-style sets (vertex i <-> vertex i, no correspondences/): every shape shares
    one landmark set, so the identity is the ground truth and scores 0."""
    from diffumatch.bench.datasets import Dataset
    from diffumatch.pipeline import Correspondence
    from diffumatch.spectral import prepare_file

    v, f = small_creature
    (tmp_path / "shapes").mkdir()
    for i in range(3):
        save_off(tmp_path / "shapes" / f"pose{i}.off", v * (1.0 + 0.1 * i), np.asarray(f))
    ds = Dataset.from_folder(str(tmp_path))
    lm = ds.vts("pose0")
    assert ds.has_ground_truth("pose2") and np.array_equal(lm, ds.vts("pose2"))
    assert len(lm) == min(1000, len(v)) == len(np.unique(lm))
    S, T = prepare_file(ds.shapes["pose0"]), prepare_file(ds.shapes["pose1"])
    ident = Correspondence(np.arange(T.n_verts), np.zeros((0, 0)), np.zeros((0, 0)), "identity")
    errs = geodesic_errors(p2p_on_input_meshes(ident, S, T), lm, ds.vts("pose1"), geodesic_table(ds.shapes["pose0"], lm))
    assert errs.max() < 1e-6
    # a set whose shapes differ in vertex count has no shared landmarks
    save_off(tmp_path / "shapes" / "other.off", v[:-1], np.asarray(f)[np.all(np.asarray(f) < len(v) - 1, axis=1)])
    assert Dataset.from_folder(str(tmp_path)).registered_landmarks is None


def test_bench_target_turns_are_uniform_rotations_or_bounded_turns():
    from diffumatch.align import rotation_angle_deg
    from diffumatch.bench.run import random_rotation

    angle = lambda R: rotation_angle_deg(np.eye(3), R)  # noqa: E731
    full = [random_rotation(0, i) for i in range(40)]
    small = [random_rotation(0, i, max_deg=30.0) for i in range(40)]
    assert np.allclose(random_rotation(0, 3), full[3]) and np.allclose(random_rotation(0, 3, 30.0), small[3])
    for R in small:
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
    assert max(angle(R) for R in small) <= 30.0 + 1e-6 and max(angle(R) for R in full) > 90.0
