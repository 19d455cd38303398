import numpy as np
import torch
import pytest
from scipy.spatial.transform import Rotation

from diffumatch import prepare_shape
from diffumatch.align import (candidate_rotations, estimate_rotation, map_rigidity, orientation_score,
                              plausible_rotations, polish_rotation, probe_rotation, procrustes_rotation,
                              robust_rotation, wide_rotations)


def _angle_deg(A, B):
    return np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1)))


def test_rotated_copy_recovers_the_rotation(creature):
    v, f = creature
    R = Rotation.from_euler("xyz", [50, -120, 25], degrees=True).as_matrix()
    src, tgt = prepare_shape(v, f), prepare_shape(v @ R.T, f)
    al = estimate_rotation(src, tgt)
    assert al.n_candidates in (4, 8, 12, 24)
    assert _angle_deg(al.rotation, R) < 3.0


def test_candidates_are_proper_rotations(small_creature):
    s = prepare_shape(*small_creature)
    for R in candidate_rotations(s, s):
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)


def test_procrustes_is_exact_on_a_rigid_copy():
    rng = np.random.default_rng(0)
    pts = rng.standard_normal((50, 3))
    R = Rotation.random(random_state=1).as_matrix()
    assert np.allclose(procrustes_rotation(pts, pts @ R.T + 2.0, np.ones(50)), R, atol=1e-10)


def test_robust_fit_ignores_pairs_that_moved():
    # a rigid body whose last 30 % of points moved (a limb in another pose): the robust fit
    # recovers the rotation of the rest, the least-squares fit does not
    rng = np.random.default_rng(0)
    pts = rng.standard_normal((400, 3))
    R = Rotation.random(random_state=3).as_matrix()
    tgt = pts @ R.T
    moved = np.arange(280, 400)
    limb = Rotation.from_euler("z", 60, degrees=True).as_matrix()
    centre = tgt[moved].mean(0)
    tgt[moved] = (tgt[moved] - centre) @ limb.T + centre + np.array([1.5, 0.0, 0.0])
    w = np.ones(len(pts))
    assert _angle_deg(procrustes_rotation(pts, tgt, w), R) > 10.0
    assert _angle_deg(robust_rotation(pts, tgt, w), R) < 1.0
    assert np.allclose(robust_rotation(pts, tgt, w, iterations=0), procrustes_rotation(pts, tgt, w))


def test_polish_turns_a_tilted_rotation_onto_the_right_one(small_creature):
    # from a rotation 25 degrees off, the fast map of a rigid copy is still right, so one
    # refit through it finds the rotation; the map from there is settled and not run again
    from diffumatch.pipeline import MatchSettings, ini_zoomout

    v, f = small_creature
    R = Rotation.from_euler("xyz", [50, -120, 25], degrees=True).as_matrix()
    src, tgt = prepare_shape(v, f, k=60), prepare_shape(v @ R.T, f, k=60)
    runs = []

    def run(k, Q):
        runs.append(k)
        return ini_zoomout(src, tgt, "resolvent", MatchSettings(k_final=40), source_rotation=Q)

    tilt = Rotation.from_euler("y", 25, degrees=True).as_matrix() @ R
    kept, polish = polish_rotation(run(0, tilt), tilt, run, src, tgt, rounds=4, min_deg=1.0)
    assert runs == [0, 1] and len(polish) == 2 and kept == 1
    assert abs(polish[0]["turn_deg"] - 25.0) < 1.0 and polish[1]["turn_deg"] < 1.0
    assert _angle_deg(polish[kept]["rotation"], R) < 1.0
    assert polish[kept]["coverage"] >= polish[0]["coverage"]
    runs.clear()
    kept, polish = polish_rotation(run(0, R), R, run, src, tgt, rounds=4, min_deg=1.0)
    assert runs == [0] and kept == 0 and len(polish) == 1


def test_mirrored_copy_is_detected_as_mirrored(small_creature):
    v, f = small_creature
    src = prepare_shape(v, f)
    # mirror x; flip the faces so that the copy is still outward-oriented
    mir = prepare_shape(v * np.array([-1.0, 1.0, 1.0]), f[:, ::-1])
    ident = np.arange(len(v))
    assert orientation_score(src, src, ident) > 0.9
    assert orientation_score(src, mir, ident) < -0.9  # vertex i <-> mirrored vertex i reverses orientation


def test_mirrored_map_of_a_symmetric_shape_is_restored():
    from scipy.spatial import cKDTree

    from diffumatch.align import MIRROR_THRESHOLD, symmetry_map, unmirror
    from diffumatch.demo import bend, creature_radius, icosphere
    from diffumatch.pipeline import MatchSettings

    d, f = icosphere(3)  # its vertex set is symmetric under x -> -x
    flip = np.array([-1.0, 1.0, 1.0])
    v = d * (creature_radius(d) + creature_radius(d * flip))[:, None]  # a left/right symmetric creature
    mirror = cKDTree(v).query(v * flip)[1]
    S, T = prepare_shape(v, f), prepare_shape(bend(v), f)
    settings = MatchSettings()
    assert orientation_score(S, T, mirror) < MIRROR_THRESHOLD
    sigma = symmetry_map(S, settings)
    assert sigma is not None and np.mean(sigma == mirror) > 0.95
    fmap, p2p, score = unmirror(S, T, mirror, settings)  # T is S bent: vertex i <-> vertex i is right
    assert np.mean(p2p == np.arange(len(v))) > 0.95 and orientation_score(S, T, p2p) > 0.9
    assert score == orientation_score(S, T, p2p)
    assert fmap.shape == (settings.k_final, settings.k_final)


def _elongated(small_creature):
    v, f = small_creature
    return v * np.array([2.0, 1.0, 0.7]), f


def _rotated_elongated_pair(small_creature):
    """(source, rotated target, R): the elongated creature and a copy turned by R, k = 60."""
    v, f = _elongated(small_creature)
    R = Rotation.from_euler("xyz", [50, -120, 25], degrees=True).as_matrix()
    return prepare_shape(v, f, k=60), prepare_shape(v @ R.T, f, k=60), R


def test_plausible_candidates_keep_the_long_axis(small_creature):
    src, tgt, R = _rotated_elongated_pair(small_creature)
    cands = plausible_rotations(src, tgt)
    assert len(cands) < 24 and len(cands) % 4 == 0
    assert min(_angle_deg(Q, R) for Q in cands) < 3.0  # the true rotation is still a candidate
    axis = lambda s: np.linalg.eigh(np.cov(s.verts.T))[1][:, -1]  # noqa: E731  longest axis
    for Q in cands:  # each maps the source's long axis onto the target's (up to sign)
        assert abs(abs(axis(tgt) @ (Q @ axis(src))) - 1.0) < 1e-2


def test_wide_candidates_hold_a_swap_of_the_short_axes(small_creature):
    # the target's width and depth trade extents (as arms held forward do): the plausible
    # candidates keep the axes' order and miss the truth by a quarter turn, the wide ones hold it
    v, f = small_creature
    R = Rotation.from_euler("xyz", [50, -120, 25], degrees=True).as_matrix()
    src = prepare_shape(v * [2.0, 1.0, 0.6], f, k=30)
    tgt = prepare_shape((v * [2.0, 0.6, 1.0]) @ R.T, f, k=30)
    truth = procrustes_rotation(src.verts, tgt.verts, np.ones(len(v)))
    plausible, wide = plausible_rotations(src, tgt), wide_rotations(src, tgt)
    assert len(plausible) == 4 and len(wide) == 8
    assert all(np.allclose(P, Q) for P, Q in zip(plausible, wide))  # the plausible ones first, in order
    assert min(_angle_deg(Q, truth) for Q in plausible) > 60.0
    assert min(_angle_deg(Q, truth) for Q in wide) < 15.0
    al = estimate_rotation(src, tgt, candidates="wide")
    assert _angle_deg(al.rotation, truth) < 15.0
    assert al.wide == 0  # the pick is the wide set's own: only it holds the truth
    assert estimate_rotation(src, tgt).wide == -1
    with pytest.raises(ValueError, match="candidate set"):
        estimate_rotation(src, tgt, candidates="all")
    # in the fast mode's race the wide set's racer is marked; with a margin nothing beats, it is no
    # pick (the overrules, turn checks and search off, so the race's criterion alone picks)
    from diffumatch.pipeline import MatchSettings, match

    base = dict(align="auto", align_candidates="wide", k_final=40, align_race_k=30, align_search=0,
                align_polish=0, align_turn_margin=0.0, align_race_mixing_margin=0.0,
                align_race_extremity_margin=0.0)
    free = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base, align_wide_margin=0.0))
    held = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base, align_wide_margin=1.0))
    marked = [k for k, r in enumerate(free.align_race) if r.get("wide")]
    assert len(marked) == 1 and [k for k, r in enumerate(held.align_race) if r.get("wide")] == marked
    coverage = [r["coverage"] for r in free.align_race]
    assert free.align_race_winner == int(np.argmax(coverage)) == marked[0]  # unheld, the wide racer wins
    assert held.align_race_winner != marked[0] and held.align_race[marked[0]]["wide_held"]
    # nor does a held racer overrule the pick, even where every map is far enough to (apart 0)
    judged = MatchSettings(**{**base, "align_race_mixing_margin": 1e-6, "align_race_extremity_margin": 1e-6,
                              "align_race_extremity_fit": 10.0, "align_race_mixing_apart": 0.0},
                           align_wide_margin=1.0)
    assert match(src, tgt, "ini-zoomout-resolvent", judged).align_race_winner != marked[0]


def test_a_near_tie_of_the_wide_racer_goes_to_the_best_plausible_one():
    from diffumatch.pipeline import _hold_plausible

    race = [{"coverage": 0.70, "mixing": 0.8}, {"coverage": 0.705, "mixing": 0.7}, {"coverage": 0.60, "mixing": 0.9}]
    assert _hold_plausible(race, 1, 1, "coverage", 0.01) == 0  # the wide racer by 0.005: held
    assert _hold_plausible(race, 1, 1, "coverage", 0.004) == 1  # by more than the margin
    assert _hold_plausible(race, 1, 1, "coverage", 0.0) == 1  # off
    assert _hold_plausible(race, 0, 1, "coverage", 0.01) == 0  # a plausible pick stays
    assert _hold_plausible(race, 1, -1, "coverage", 0.01) == 1  # no wide racer
    assert _hold_plausible(race, 1, 1, "mixing", 0.2) == 0  # lower is better: 0.1 better, within 0.2
    assert _hold_plausible(race, 1, 1, "mixing", 0.05) == 1
    assert _hold_plausible(race[1:2], 0, 0, "coverage", 0.01) == 0  # alone, nothing to hold it for


def test_wide_candidates_add_half_turns_where_the_short_axes_are_alike():
    from diffumatch.demo import icosphere

    d, f = icosphere(3)
    R = Rotation.from_euler("xyz", [50, -120, 25], degrees=True).as_matrix()
    src, tgt = prepare_shape(d * [2.0, 1.0, 1.1], f, k=30), prepare_shape((d * [2.0, 1.0, 1.1]) @ R.T, f, k=30)
    plausible, wide = plausible_rotations(src, tgt), wide_rotations(src, tgt)
    assert len(plausible) == 8 and len(wide) == 16
    for Q in wide:
        assert np.allclose(Q @ Q.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(Q), 1.0)
    # the 16 are eighth turns about the long axis, up and down: no two closer than 45 degrees
    assert min(_angle_deg(A, B) for i, A in enumerate(wide) for B in wide[i + 1:]) == pytest.approx(45.0)


def test_probe_runs_pick_the_rotation_of_a_rotated_copy(small_creature):
    from diffumatch.diffusionnet import FeatureNetSettings
    from diffumatch.pipeline import MatchSettings
    from diffumatch.prior.weights import load_prior
    from diffumatch.zeroshot import ZeroShotSettings

    v, f = _elongated(small_creature)
    R = Rotation.from_euler("xyz", [50, -120, 25], degrees=True).as_matrix()
    from diffumatch.demo import bend

    src, tgt = prepare_shape(v, f, k=60), prepare_shape(bend(v, 0.3) @ R.T, f, k=60)
    settings = MatchSettings(zero_shot=ZeroShotSettings(net=FeatureNetSettings(k_eig=60)))
    al = probe_rotation(src, tgt, load_prior(None, "cpu"), settings, 10)
    assert _angle_deg(al.rotation, R) < 10.0
    n_plausible = len(plausible_rotations(src, tgt))
    assert al.n_candidates == len(al.scores) == n_plausible < 24
    # no probe is good enough: two more candidates, ranked by cheap maps, are probed as well
    wide = probe_rotation(src, tgt, load_prior(None, "cpu"), settings, 10, expand_above=-1.0, n_extra=2)
    assert wide.n_candidates == len(wide.scores) == n_plausible + 2
    assert _angle_deg(wide.rotation, R) < 10.0
    # the close runners-up come back for the caller to race; a ratio of 0 returns none
    assert al.distortion is not None and len(al.runners_up) <= 1
    assert probe_rotation(src, tgt, load_prior(None, "cpu"), settings, 10, n_extra=0,
                          race_ratio=0.0).runners_up == []
    raced = probe_rotation(src, tgt, load_prior(None, "cpu"), settings, 10, n_extra=0, race_ratio=np.inf, n_race=3)
    assert len(raced.runners_up) == 2
    assert all(np.allclose(Q @ Q.T, np.eye(3), atol=1e-6) for Q in raced.runners_up)


def test_full_mode_match_races_the_runner_up(small_creature):
    from diffumatch.diffusionnet import FeatureNetSettings
    from diffumatch.pipeline import MatchSettings, match
    from diffumatch.zeroshot import ZeroShotSettings

    src, tgt, R = _rotated_elongated_pair(small_creature)
    zs = ZeroShotSettings(iterations=2, net=FeatureNetSettings(k_eig=60))
    stages = []
    out = match(src, tgt, "diffumatch",
                MatchSettings(zero_shot=zs, align="auto", align_full="probes", align_race_ratio=np.inf),
                progress=lambda s, fr: stages.append((s, fr)))
    assert len(out.align_race) == 2 and "align_race" in out.timings  # the winner's run and one runner-up
    assert any(s.startswith("runner-up orientation: optimising") for s, _ in stages)
    fractions = [fr for s, fr in stages if s.startswith(("optimising", "runner-up"))]
    assert fractions == sorted(fractions)  # the two runs share the bar
    off = match(src, tgt, "diffumatch", MatchSettings(zero_shot=zs, align="auto", align_full="probes",
                                                      align_race_ratio=0.0))
    assert off.align_race == []


def test_full_mode_polish_reruns_from_the_refit_and_keeps_the_kept_runs_map(small_creature):
    from diffumatch.diffusionnet import FeatureNetSettings
    from diffumatch.pipeline import MatchSettings, match
    from diffumatch.zeroshot import ZeroShotSettings

    src, tgt, R = _rotated_elongated_pair(small_creature)
    zs = ZeroShotSettings(iterations=2, net=FeatureNetSettings(k_eig=60))
    # every refit turns by more than 0 degrees: both rounds run
    settings = MatchSettings(zero_shot=zs, align="auto", align_full="probes", align_race_ratio=0.0,
                             align_polish_full=2, align_polish_full_min_deg=0.0)
    stages = []
    out = match(src, tgt, "diffumatch", settings, progress=lambda s, fr: stages.append((s, fr)))
    assert len(out.align_polish) == 3 and "align_polish" in out.timings
    assert all(r["p2p"].shape == (tgt.n_verts,) for r in out.align_polish)  # each run's map, for the bench
    assert np.array_equal(out.align_polish[out.align_polish_kept]["p2p"], out.p2p)
    # the first run's own map, not the kept one: the method from the first rotation gives it
    first = match(src, tgt, "diffumatch", MatchSettings(zero_shot=zs, align="auto", align_full="probes",
                                                        align_race_ratio=0.0, align_polish_full=0))
    assert np.array_equal(out.align_polish[0]["p2p"], first.p2p)
    assert {s for s, _ in stages if s.startswith("polishing the rotation: ")}  # the polish runs are whole runs
    fractions = [fr for _, fr in stages]
    assert fractions == sorted(fractions) and max(fractions) <= 1.0
    # the first run fills the bar to its one slot of 1.25 (the polish has a quarter slot), after
    # the alignment's 0.1; the two polish rounds fill half and a quarter of that quarter
    main = [fr for s, fr in stages if not s.startswith(("polishing the rotation: ", "done"))]
    polish = [fr for s, fr in stages if s.startswith("polishing the rotation: ")]
    assert max(main) <= 0.1 + 0.9 / 1.25 + 1e-9 < min(polish)
    assert max(polish) <= 0.1 + 0.9 * (1 + 0.25 * 0.75) / 1.25 + 1e-9
    # the result is the kept run's: the method from the kept rotation gives the same map
    again = match(src, tgt, "diffumatch", MatchSettings(zero_shot=zs), source_rotation=out.rotation)
    assert np.array_equal(again.p2p, out.p2p)
    assert first.align_polish == []  # 0 turns it off


def test_full_mode_aligned_by_the_fast_mode_runs_the_optimiser_once_from_its_rotation(small_creature):
    from diffumatch.diffusionnet import FeatureNetSettings
    from diffumatch.pipeline import FAST_ALIGN_METHOD, FAST_ALIGN_SHARE, MatchSettings, match
    from diffumatch.zeroshot import ZeroShotSettings

    src, tgt, R = _rotated_elongated_pair(small_creature)
    zs = ZeroShotSettings(iterations=2, net=FeatureNetSettings(k_eig=60))
    # the fast modes' own candidates and rival set apart from the full mode's (by default the same)
    settings = MatchSettings(zero_shot=zs, align="auto", align_full="fast", align_search=2,
                             align_candidates="plausible", align_rival_weight=0.0)
    stages = []
    out = match(src, tgt, "diffumatch", settings, progress=lambda s, fr: stages.append((s, fr)))
    # the rotation is the fast mode's alignment's (with the full mode's own candidate set and rival
    # weight, not the fast modes'), whose records it keeps
    fast = match(src, tgt, FAST_ALIGN_METHOD, MatchSettings(zero_shot=zs, align="auto", align_search=2,
                                                            mirror_check=False,
                                                            align_candidates=settings.align_full_candidates,
                                                            align_rival_weight=settings.align_full_rival_weight))
    assert np.allclose(out.rotation, fast.rotation)
    assert _angle_deg(out.rotation, R) < 30.0
    assert len(out.align_race) == len(fast.align_race) > 0 and out.align_race_winner == fast.align_race_winner
    assert len(out.align_search) == len(fast.align_search) == 2
    # and the map is one optimisation from that rotation: no probes, no raced or polished runs
    again = match(src, tgt, "diffumatch", MatchSettings(zero_shot=zs), source_rotation=out.rotation)
    assert np.array_equal(again.p2p, out.p2p) and out.method == "diffumatch"
    assert len(out.align_polish) == len(fast.align_polish)  # the fast mode's polish, not whole runs
    assert "align" in out.timings and "align_race" not in out.timings
    aligning = [fr for s, fr in stages if s.startswith("aligning by the fast mode: ")]
    rest = [fr for s, fr in stages if not s.startswith("aligning by the fast mode: ")]
    assert aligning and max(aligning) <= FAST_ALIGN_SHARE + 1e-9 <= min(rest)
    assert [fr for _, fr in stages] == sorted(fr for _, fr in stages)
    with pytest.raises(ValueError, match="align_full"):
        match(src, tgt, "diffumatch", MatchSettings(zero_shot=zs, align="auto", align_full="guess"))


def test_full_mode_aligned_by_the_fast_mode_races_whole_runs_from_close_rivals(small_creature):
    from diffumatch.align import map_coverage
    from diffumatch.diffusionnet import FeatureNetSettings
    from diffumatch.pipeline import MatchSettings, match
    from diffumatch.zeroshot import ZeroShotSettings

    src, tgt, R = _rotated_elongated_pair(small_creature)
    zs = ZeroShotSettings(iterations=2, net=FeatureNetSettings(k_eig=60))
    base = dict(zero_shot=zs, align="auto", align_full="fast", align_search=0, align_polish=0)
    one = match(src, tgt, "diffumatch", MatchSettings(**base))
    assert one.align_full_race == [] and len(one.align_race) > 1  # the fast race's maps were not close
    # every other raced map a rival: each gets a whole run, and the best covering final map is kept
    out = match(src, tgt, "diffumatch", MatchSettings(**base, align_full_race_gap=np.inf, align_race_mixing_apart=0.0))
    assert len(out.align_full_race) == len(out.align_race) and "align_race" in out.timings
    assert np.array_equal(out.align_full_race[0]["p2p"], one.p2p)  # the kept rotation's run comes first
    coverages = [r["coverage"] for r in out.align_full_race]
    assert out.align_full_race_winner == int(np.argmax(coverages))
    assert np.isclose(map_coverage(src, out.p2p), max(coverages))
    assert len(out.align_polish) == len(one.align_polish)  # the fast mode's records; no whole-run polish
    again = match(src, tgt, "diffumatch", MatchSettings(zero_shot=zs), source_rotation=out.rotation)
    assert np.array_equal(again.p2p, out.p2p)


def test_full_mode_refit_starts_the_optimiser_from_a_rigid_fit_through_the_fast_map(monkeypatch, small_creature):
    from dataclasses import replace

    import diffumatch.pipeline as pipeline
    from diffumatch.align import axis_turn, robust_rotation
    from diffumatch.diffusionnet import FeatureNetSettings
    from diffumatch.pipeline import FAST_ALIGN_METHOD, MatchSettings, match
    from diffumatch.zeroshot import ZeroShotSettings

    src, tgt, R = _rotated_elongated_pair(small_creature)
    zs = ZeroShotSettings(iterations=2, net=FeatureNetSettings(k_eig=60))
    base = dict(zero_shot=zs, align="auto", align_full="fast", align_full_race_gap=0.0)
    fast = match(src, tgt, FAST_ALIGN_METHOD, MatchSettings(zero_shot=zs, align="auto", align_search=2,
                                                            mirror_check=False))
    # the fast alignment's rotation left 15 degrees off the rotation its (right) map came from, as its
    # search by coverage can leave it
    tilted = replace(fast, rotation=axis_turn(np.array([1.0, 0.0, 0.0]), 15.0) @ fast.rotation)
    monkeypatch.setattr(pipeline, "_align_by_fast_mode", lambda *args, **kwargs: tilted)
    fit = robust_rotation(src.verts[fast.p2p], tgt.verts, tgt.mass)
    assert _angle_deg(fit, tilted.rotation) > 10.0 and _angle_deg(fit, R) < _angle_deg(tilted.rotation, R)
    out = match(src, tgt, "diffumatch", MatchSettings(**base, align_full_refit=True))
    assert np.allclose(out.rotation, fit)
    again = match(src, tgt, "diffumatch", MatchSettings(zero_shot=zs), source_rotation=fit)
    assert np.array_equal(again.p2p, out.p2p)
    plain = match(src, tgt, "diffumatch", MatchSettings(**base))  # off: the fast alignment's own rotation
    assert np.allclose(plain.rotation, tilted.rotation)


def test_pooled_full_mode_alignment_races_the_fast_modes_rotation_against_the_probes(small_creature):
    from diffumatch.diffusionnet import FeatureNetSettings
    from diffumatch.pipeline import FAST_ALIGN_METHOD, POOL_PROBE_SHARE, MatchSettings, match
    from diffumatch.zeroshot import ZeroShotSettings

    src, tgt, R = _rotated_elongated_pair(small_creature)
    zs = ZeroShotSettings(iterations=2, net=FeatureNetSettings(k_eig=60))
    base = dict(zero_shot=zs, align="auto", align_search=0, align_polish=0, align_polish_full=0, align_probe_steps=2)
    probes = match(src, tgt, "diffumatch", MatchSettings(**base, align_full="probes"))
    fast = match(src, tgt, FAST_ALIGN_METHOD, MatchSettings(**base, mirror_check=False, align_candidates="plausible",
                                                            align_rival_weight=0.0))  # the full mode's own
    # the fast mode's rotation always joins: its whole run is the race's last, judged with the probes' runs
    stages = []
    out = match(src, tgt, "diffumatch", MatchSettings(**base, align_full="pooled", align_full_pool_deg=-1.0),
                progress=lambda s, fr: stages.append((s, fr)))
    assert np.allclose(out.align_pool["rotation"], fast.rotation)
    assert out.align_pool["race_index"] == len(out.align_race) - 1 == max(len(probes.align_race) - 1, 0) + 1
    assert np.allclose(out.align_race[-1]["rotation"], fast.rotation)
    assert np.array_equal(out.align_race[0]["p2p"], probes.p2p if not probes.align_race
                          else probes.align_race[0]["p2p"])  # the probes' winner runs first
    coverages = [r["coverage"] for r in out.align_race]
    assert out.align_race_winner == int(np.argmax(coverages))
    # the extremity judge saw the whole runs (their distances from the pick) and did not overrule
    assert out.align_race[out.align_race_winner]["apart"] == 0.0 and all("apart" in r for r in out.align_race)
    again = match(src, tgt, "diffumatch", MatchSettings(zero_shot=zs),
                  source_rotation=out.align_race[-1]["rotation"])
    assert np.array_equal(again.p2p, out.align_race[-1]["p2p"])  # a whole run from the fast mode's rotation
    aligning = [fr for s, fr in stages if s.startswith("aligning by the fast mode: ")]
    assert aligning and POOL_PROBE_SHARE - 1e-9 <= min(aligning) and max(aligning) <= 0.1 + 1e-9
    assert [fr for _, fr in stages] == sorted(fr for _, fr in stages)
    # never that far: the probes' result, with the fast mode's angle to it recorded
    near = match(src, tgt, "diffumatch", MatchSettings(**base, align_full="pooled", align_full_pool_deg=180.0))
    assert near.align_pool["race_index"] == -1 and 0.0 <= near.align_pool["degrees"] <= 180.0
    assert np.array_equal(near.p2p, probes.p2p) and len(near.align_race) == len(probes.align_race)


def test_fast_rivals_are_close_swaps_of_a_race_its_criterion_decided(small_creature):
    from diffumatch.pipeline import Correspondence, MatchSettings, _fast_rivals

    src, tgt, _ = _rotated_elongated_pair(small_creature)
    far = int(np.argmax(np.linalg.norm(src.verts - src.verts[0], axis=1)))
    maps = [np.zeros(tgt.n_verts, np.int64), np.full(tgt.n_verts, far, np.int64)]  # far apart
    turns = [np.eye(3), np.diag([-1.0, -1.0, 1.0])]

    def rivals(winner, gap=0.01):
        race = [{"coverage": c, "p2p": p, "rotation": R} for c, p, R in zip((0.700, 0.705), maps, turns)]
        fast = Correspondence(maps[winner], np.zeros((0, 0)), np.zeros((0, 0)), "ini-zoomout-diffmask",
                              align_race=race, align_race_winner=winner)
        return _fast_rivals(fast, src, tgt, MatchSettings(align_full="fast", align_full_race_gap=gap))

    assert len(rivals(1)) == 1 and np.array_equal(rivals(1)[0], turns[0])  # within the gap, far apart
    assert rivals(1, gap=0.001) == []  # not close enough
    assert rivals(0) == []  # an overrule kept the less covering map: coverage does not judge it again
    assert rivals(1, gap=0.0) == []  # off


def test_fast_mode_races_distinct_candidates_and_keeps_the_winners_rotation(small_creature):
    from diffumatch.pipeline import MatchSettings, match

    src, tgt, R = _rotated_elongated_pair(small_creature)
    al = estimate_rotation(src, tgt, n_race=3)
    assert 1 <= len(al.runners_up) <= 2 and al.distortion is not None
    kept = [al.rotation] + al.runners_up
    assert all(_angle_deg(A, B) > 30.0 for i, A in enumerate(kept) for B in kept[i + 1:])  # no orientation twice
    assert estimate_rotation(src, tgt).runners_up == []  # n_race = 1: no race
    settings = MatchSettings(align="auto", k_final=50, align_race_k=40)
    stages = []
    out = match(src, tgt, "ini-zoomout-resolvent", settings, progress=lambda s, fr: stages.append((s, fr)))
    raced = estimate_rotation(src, tgt, n_race=3, candidates=settings.align_candidates)
    assert len(out.align_race) == 1 + len(raced.runners_up) >= 1 + len(al.runners_up)
    assert _angle_deg(out.rotation, R) < 3.0
    # every candidate was polished before the race; the polish records are the winner's own
    assert all(r["polish_runs"] >= 0 and r["rigidity"] >= 0.0 for r in out.align_race)
    assert out.align_race[out.align_race_winner]["polish_runs"] == len(out.align_polish) - 1
    assert np.array_equal(out.align_polish[out.align_polish_kept]["p2p"], out.align_race[out.align_race_winner]["p2p"])
    # the race compares maps at align_race_k; the winner's ZoomOut then goes on to k_final
    assert out.fmap.shape == (50, 50) and out.p2p.shape == (tgt.n_verts,)
    fractions = [fr for _, fr in stages]
    assert fractions == sorted(fractions) and any(s.startswith("runner-up orientation") for s, _ in stages)
    assert max(fractions) <= 1.0
    # the kept map is the method's own map from the winning rotation, refined by the settings' ZoomOut
    again = match(src, tgt, "ini-zoomout-resolvent", settings, source_rotation=out.rotation)
    assert np.array_equal(again.p2p, out.p2p) and np.allclose(again.fmap, out.fmap)
    # without the race the same rotation and map come out
    solo = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(align="auto", k_final=50, align_fast_race=1))
    assert solo.align_race == [] and np.allclose(solo.rotation, out.rotation)
    assert np.array_equal(solo.p2p, out.p2p)


def test_the_race_can_judge_the_mean_over_several_networks(small_creature):
    from diffumatch.align import map_coverage
    from diffumatch.pipeline import MatchSettings, ini_zoomout, match, target_descriptor_coefficients

    src, tgt, R = _rotated_elongated_pair(small_creature)
    base = dict(align="auto", k_final=50, align_race_k=40)
    one = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base))
    stages = []
    two = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base, align_race_draws=2),
                progress=lambda s, fr: stages.append(fr))
    assert len(two.align_race) == len(one.align_race) >= 2
    assert all(r["draws"] == [] for r in one.align_race)
    for a, b in zip(one.align_race, two.align_race):  # the same candidates, each with one more draw
        assert np.array_equal(a["p2p"], b["p2p"]) and len(b["draws"]) == 1
    # a draw is the map of the next seed's network from the candidate's polished rotation
    # (the first candidate's: the same rotation as without a race)
    s1 = MatchSettings(k_final=40, seed=1)
    first = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base, align_fast_race=1))
    m = ini_zoomout(src, tgt, "resolvent", s1, source_rotation=first.rotation,
                    target_coefficients=target_descriptor_coefficients(tgt, s1))
    assert np.isclose(two.align_race[0]["draws"][0], map_coverage(src, m.p2p))
    means = [np.mean([r["coverage"]] + r["draws"]) for r in two.align_race]
    assert two.align_race_winner == int(np.argmax(means)) and _angle_deg(two.rotation, R) < 3.0
    assert stages == sorted(stages) and max(stages) <= 1.0


def test_a_race_under_another_mask_gives_the_methods_own_map_from_its_winner(small_creature):
    from dataclasses import replace

    from diffumatch.pipeline import MatchSettings, match

    src, tgt, R = _rotated_elongated_pair(small_creature)
    settings = MatchSettings(align="auto", k_final=50, align_race_k=40, align_race_mask="laplacian")
    out = match(src, tgt, "ini-zoomout-resolvent", settings)
    assert out.method == "ini-zoomout-resolvent" and _angle_deg(out.rotation, R) < 3.0
    # the race's maps are the race mask's: the same race as the Laplacian-masked method runs
    lap = match(src, tgt, "ini-zoomout-laplacian", MatchSettings(align="auto", k_final=50, align_race_k=40))
    assert np.allclose(lap.rotation, out.rotation)
    assert all(np.array_equal(a["p2p"], b["p2p"]) for a, b in zip(out.align_race, lap.align_race))
    # the kept map is the method's own from the winning rotation, whole
    again = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(k_final=50), source_rotation=out.rotation)
    assert np.array_equal(again.p2p, out.p2p) and np.allclose(again.fmap, out.fmap)
    assert out.fmap.shape == (50, 50) and out.timings["align_race"] > 0.0
    with pytest.raises(ValueError, match="race mask"):
        match(src, tgt, "ini-zoomout-resolvent", MatchSettings(align="auto", align_race_mask="gaussian"))
    # a race under the learned mask loads the prior even when the method needs none
    learned = match(src, tgt, "ini-zoomout-resolvent", replace(settings, align_race_mask="diffmask"))
    assert learned.method == "ini-zoomout-resolvent" and len(learned.align_race) == len(out.align_race)


def test_sampled_cheap_maps_score_the_distortion_samples_and_find_the_rotation(small_creature):
    from diffumatch.align import MapDistortion, _CheapScorer
    from diffumatch.pipeline import MatchSettings

    src, tgt, R = _rotated_elongated_pair(small_creature)
    distortion = MapDistortion(src, tgt, n_samples=50)
    m = tgt.n_verts // 2
    scorer = _CheapScorer(src, tgt, MatchSettings(), "resolvent", None, distortion, n_samples=m)
    value, p2p = scorer(R)
    idx, _ = tgt.quadrature_samples(m)
    points, weights = scorer.fit_points()
    assert p2p.shape == (m,) and points.shape == (m, 3) and np.isclose(weights.sum(), tgt.mass.sum())
    full = np.zeros(tgt.n_verts, dtype=np.int64)
    full[idx] = p2p  # the sampled images placed back: the distortion samples are among them
    assert np.isclose(distortion(full), value)
    threads = torch.get_num_threads()
    al = estimate_rotation(src, tgt, cheap_samples=m)
    assert _angle_deg(al.rotation, R) < 3.0
    assert torch.get_num_threads() == threads  # the alignment's single-threaded block restores the count


def test_the_race_judges_the_final_maps(small_creature):
    from types import SimpleNamespace

    from scipy.spatial import cKDTree

    from diffumatch.align import Alignment, MapDistortion, race_runners_up

    v, f = small_creature
    src, tgt = prepare_shape(v, f, k=60), prepare_shape(v, f, k=60)
    w, axes = np.linalg.eigh(np.cov(src.verts.T))
    turn = Rotation.from_rotvec(np.pi * axes[:, 0]).as_matrix()
    swapped = cKDTree(src.verts).query(src.verts @ turn.T)[1]  # head <-> tail
    flip = np.eye(3) - 2.0 * np.outer(axes[:, 1], axes[:, 1])
    mirrored = cKDTree(src.verts).query(src.verts @ flip.T)[1]  # reflected through a principal plane
    right = SimpleNamespace(p2p=np.arange(len(v)))
    al = Alignment(np.eye(3), 0.1, [0.1, 0.11], 2, [turn], MapDistortion(src, tgt, n_samples=100))
    # the first run ends head <-> tail, the runner-up's is right: the distortion tells them apart
    winner, runs = race_runners_up(SimpleNamespace(p2p=swapped), al, lambda k, Q: right, src, tgt, by="distortion")
    assert winner == 1 and np.allclose(runs[1]["rotation"], turn) and runs[1]["result"] is right
    assert runs[1]["distortion"] < 1e-6 < runs[0]["distortion"]
    # a mirrored first run loses on orientation, whatever its distortion
    winner, runs = race_runners_up(SimpleNamespace(p2p=mirrored), al, lambda k, Q: right, src, tgt,
                                  by="orientation")
    assert winner == 1 and runs[0]["orientation"] < 0 < runs[1]["orientation"]
    # a map that folds one half of the shape onto the other reaches only that half of the source
    folded = np.where(src.verts @ axes[:, 1] > 0, np.arange(len(v)), mirrored)
    winner, runs = race_runners_up(SimpleNamespace(p2p=folded), al, lambda k, Q: right, src, tgt, by="coverage")
    assert winner == 1 and runs[0]["coverage"] < 0.7 and runs[1]["coverage"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="criterion"):
        race_runners_up(right, al, lambda k, Q: right, src, tgt, by="luck")


def test_distortion_tells_an_isometry_from_a_front_back_swap(small_creature):
    from scipy.spatial import cKDTree

    from diffumatch.align import MapDistortion

    v, f = small_creature
    R = Rotation.from_euler("xyz", [50, -120, 25], degrees=True).as_matrix()
    src, tgt = prepare_shape(v, f, k=60), prepare_shape(v @ R.T, f, k=60)
    distortion = MapDistortion(src, tgt, n_samples=100)
    ident = np.arange(len(v))
    assert distortion(ident) < 1e-6  # intrinsic: the rigid motion does not count
    # the map a 180-degree turn about the shortest principal axis gives (head <-> tail)
    w, axes = np.linalg.eigh(np.cov(src.verts.T))
    turn = Rotation.from_rotvec(np.pi * axes[:, 0]).as_matrix()
    swapped = cKDTree(src.verts).query(src.verts @ turn.T)[1]
    scrambled = np.random.default_rng(0).permutation(len(v))
    assert distortion(swapped) > 0.07 and distortion(scrambled) > 0.2  # measured: 0.106, 0.311
    assert distortion(swapped) < distortion(scrambled)


def _rigid_copy_and_maps(small_creature):
    """(source, its rotated copy, and maps from the copy onto the source: the identity, each vertex
    to a neighbour, head <-> tail (a 180-degree turn about the shortest principal axis, no
    isometry of this creature), a scramble), k = 60."""
    from scipy.spatial import cKDTree

    v, f = small_creature
    R = Rotation.from_euler("xyz", [50, -120, 25], degrees=True).as_matrix()
    src, tgt = prepare_shape(v, f, k=60), prepare_shape(v @ R.T, f, k=60)
    w, axes = np.linalg.eigh(np.cov(src.verts.T))
    turn = Rotation.from_rotvec(np.pi * axes[:, 0]).as_matrix()
    swapped = cKDTree(src.verts).query(src.verts @ turn.T)[1]
    near = cKDTree(src.verts).query(src.verts, 4)[1]
    jittered = near[np.arange(len(v)), np.random.default_rng(1).integers(1, 4, len(v))]
    scrambled = np.random.default_rng(0).permutation(len(v))
    return src, tgt, np.arange(len(v)), jittered, swapped, scrambled


def test_rigidity_tells_a_rigid_map_from_a_swap_and_a_scramble(small_creature):
    src, tgt, ident, jittered, swapped, scrambled = _rigid_copy_and_maps(small_creature)
    assert map_rigidity(src, tgt, ident) < 1e-9  # a rigid motion of the whole shape moves every patch rigidly
    values = [map_rigidity(src, tgt, m) for m in (swapped, jittered, scrambled)]  # a swap's patches land bent
    assert 0.2 < values[0] < values[1] < values[2] and values[2] > 2.0  # measured: 0.384, 0.828, 5.81
    assert map_rigidity(src, src, swapped) == pytest.approx(values[0])  # the target's pose does not count


def test_signatures_tell_an_isometry_from_a_swap_and_a_scramble(small_creature):
    from diffumatch.align import map_signature_discrepancy

    src, tgt, ident, jittered, swapped, scrambled = _rigid_copy_and_maps(small_creature)
    values = [map_signature_discrepancy(src, tgt, m) for m in (ident, jittered, swapped, scrambled)]
    assert values[0] < 1e-5  # a rigid copy: every vertex keeps its signature
    assert values[0] < values[1] < values[2] < values[3]  # measured: 0, 1.12, 2.85, 3.22
    assert map_signature_discrepancy(src, src, swapped) == pytest.approx(values[2], rel=1e-5)  # the pose does not count


def _two_handed_figure():
    """(verts, faces) of a star-shaped figure (10,242 vertices) with an arm along +x and -x, each
    hand with a thumb to the front (+y) and a finger up (+z): mirror-symmetric in x, so its right
    hand is the mirror image of its left; a head with a nose in front and a leg below."""
    from diffumatch.demo import icosphere

    d, f = icosphere(5)
    bumps = [((1, 0, 0), 0.05, 1.2), ((-1, 0, 0), 0.05, 1.2),        # arms
             ((1, 0.25, 0), 0.006, 0.9), ((-1, 0.25, 0), 0.006, 0.9),  # thumbs
             ((1, 0, 0.2), 0.004, 1.3), ((-1, 0, 0.2), 0.004, 1.3),    # fingers
             ((0, 0, 1), 0.08, 0.6), ((0, 0.5, 1), 0.02, 0.4), ((0, 0, -1), 0.1, 0.9)]  # head, nose, leg
    r = np.ones(len(d))
    for c, w, h in bumps:
        c = np.asarray(c, float) / np.linalg.norm(c)
        r += h * np.exp(-((d - c) ** 2).sum(1) / w)
    return d * r[:, None], f


def test_extremity_misfit_tells_a_rough_right_map_from_a_clean_front_back_swap():
    # the swap (a 180-degree turn about the height axis z) lays each hand on the other: a
    # near-isometry that covers the source and moves patches more rigidly than a rough right
    # map (each vertex to a neighbour), but a turned left hand is no right hand
    from scipy.spatial import cKDTree
    from diffumatch.align import map_coverage, map_extremity_misfit, overrule_pick

    v, f = _two_handed_figure()
    R = Rotation.from_euler("xyz", [50, -120, 25], degrees=True).as_matrix()
    src, tgt = prepare_shape(v, f, k=60), prepare_shape(v @ R.T, f, k=60)
    tree = cKDTree(src.verts)
    swapped = tree.query(src.verts @ Rotation.from_rotvec([0, 0, np.pi]).as_matrix().T)[1]
    near = tree.query(src.verts, 4)[1]
    rough = near[np.arange(len(v)), np.random.default_rng(1).integers(1, 4, len(v))]
    mirrored = tree.query(src.verts * np.array([-1.0, 1.0, 1.0]))[1]
    ident = np.arange(len(v))
    values = {name: map_extremity_misfit(src, tgt, m)
              for name, m in (("ident", ident), ("rough", rough), ("swapped", swapped), ("mirrored", mirrored))}
    # measured: 0.013 (4 of 300 centres on the finger tips have under 8 vertices within reach), 0.077, 0.105, 0.219
    assert values["ident"] < 0.02 < values["rough"] < values["swapped"] - 0.015 < values["mirrored"]
    assert map_coverage(src, swapped) > map_coverage(src, rough) + 0.1  # the judge the race picks by
    assert map_rigidity(src, tgt, swapped) < map_rigidity(src, tgt, rough)
    assert map_extremity_misfit(src, tgt, swapped) == values["swapped"]  # seeded: the same centres each time
    # as the race's second judge: the swap, picked by coverage, gives way to the rough right map
    race = [{"extremity": values["swapped"], "apart": 0.0}, {"extremity": values["rough"], "apart": 0.3}]
    assert overrule_pick(race, 0, by="extremity", margin=0.01, apart=0.15) == 1
    assert overrule_pick(race, 0, by="extremity", margin=0.05, apart=0.15) == 0  # not by more than the margin
    assert overrule_pick(race, 0, by="extremity", margin=0.01, apart=0.15, below=0.05) == 0  # fits too badly itself
    assert overrule_pick(race, 0, by="extremity", margin=0.01, apart=0.15, below=0.1) == 1
    race[1]["apart"] = 0.1
    assert overrule_pick(race, 0, by="extremity", margin=0.01, apart=0.15) == 0  # too near the pick
    with pytest.raises(ValueError, match="lower-is-better"):
        overrule_pick(race, 0, by="coverage", margin=0.01, apart=0.15)
    # the full mode's race of whole runs: the same judge, each run's distance from the pick measured
    from types import SimpleNamespace
    from dataclasses import replace
    from diffumatch.align import maps_apart
    from diffumatch.pipeline import MatchSettings, _overrule_whole_run

    def whole_runs():
        return [{"result": SimpleNamespace(p2p=m), "extremity": values[name]}
                for name, m in (("swapped", swapped), ("rough", rough))]

    settings = MatchSettings(align_race_extremity_fit=0.1)
    runs = whole_runs()
    assert _overrule_whole_run(runs, 0, src, tgt, settings) == 1
    assert runs[0]["apart"] == 0.0 and np.isclose(runs[1]["apart"], maps_apart(src, tgt, swapped, rough))
    assert runs[1]["apart"] >= settings.align_race_mixing_apart  # a swap is far from the right map
    assert _overrule_whole_run(whole_runs(), 0, src, tgt, replace(settings, align_full_extremity_margin=0.05)) == 0
    assert _overrule_whole_run(whole_runs(), 0, src, tgt, replace(settings, align_race_extremity_fit=0.05)) == 0


def test_mixing_tells_an_isometry_from_a_swap_and_a_scramble(small_creature):
    from diffumatch.align import map_frequency_mixing

    src, tgt, ident, jittered, swapped, scrambled = _rigid_copy_and_maps(small_creature)
    values = [map_frequency_mixing(src, tgt, m, 30, 60) for m in (ident, jittered, swapped, scrambled)]
    # an isometry keeps each eigenfunction's frequency, and ZoomOut turns a jittered copy of it back
    # into it; a swap and a scramble spread over other frequencies (measured: 0, 0, 0.758, 0.947)
    assert values[0] < 1e-3 and values[1] < 1e-3
    assert 0.5 < values[2] < values[3]
    assert map_frequency_mixing(src, tgt, swapped, 30, 500) == pytest.approx(values[2])  # sizes clamp to the bases
    # a coarser ZoomOut tells them apart as well (measured: 0, 0.769 with steps of 15)
    coarse = [map_frequency_mixing(src, tgt, m, 30, 60, 15) for m in (ident, swapped)]
    assert coarse[0] < 1e-3 and coarse[1] > 0.5


def _identity_neighbour_and_swap_maps(shape):
    """Three maps of ``shape`` onto itself: the identity, each vertex to a neighbour, and head <-> tail."""
    from scipy.spatial import cKDTree

    tree = cKDTree(shape.verts)
    return (np.arange(shape.n_verts), tree.query(shape.verts, 4)[1][:, 1],
            tree.query(shape.verts * np.array([-1.0, -1.0, 1.0]))[1])


def test_maps_apart_tells_a_swap_from_a_neighbouring_map(small_creature):
    from diffumatch.align import maps_apart

    v, f = _elongated(small_creature)
    src = prepare_shape(v, f, k=20)
    tgt = prepare_shape(v * 1.7, f, k=20)  # its own scale: the distance is measured on the source
    ident, near, swapped = _identity_neighbour_and_swap_maps(src)
    assert maps_apart(src, tgt, ident, ident) == 0.0
    assert maps_apart(src, tgt, ident, swapped) == pytest.approx(maps_apart(src, tgt, swapped, ident))
    # a neighbour is a few edges away, a head/tail swap most of the body (measured: 0.035, 0.50)
    assert maps_apart(src, tgt, ident, near) < 0.05 < 0.2 < maps_apart(src, tgt, ident, swapped)


def test_only_a_clearly_less_mixing_swap_overrules_the_race(small_creature):
    from diffumatch.align import maps_apart, overrule_pick

    v, f = _elongated(small_creature)
    src = prepare_shape(v, f, k=20)
    maps = dict(zip(("pick", "near", "swap"), _identity_neighbour_and_swap_maps(src)))

    def race(**mixing):
        return [{"mixing": m, "apart": maps_apart(src, src, maps["pick"], maps[name])} for name, m in mixing.items()]

    def kept(runs, margin=0.01, apart=0.15):
        return overrule_pick(runs, 0, by="mixing", margin=margin, apart=apart)

    assert kept(race(pick=0.80, near=0.70, swap=0.85)) == 0  # the less mixing map is the pick's neighbour
    assert kept(race(pick=0.80, near=0.70, swap=0.75)) == 2  # the swap mixes clearly less
    assert kept(race(pick=0.80, near=0.70, swap=0.795)) == 0  # ... by less than the margin
    assert kept(race(pick=0.80, near=0.70, swap=0.85), apart=0.0) == 1  # every map may overrule
    assert kept(race(pick=0.80, near=0.70, swap=0.75), apart=1e9) == 0


def test_the_fast_race_can_judge_by_signatures(small_creature):
    from diffumatch.align import map_signature_discrepancy
    from diffumatch.pipeline import MatchSettings, match

    src, tgt, R = _rotated_elongated_pair(small_creature)
    settings = MatchSettings(align="auto", k_final=50, align_race_k=40, align_fast_race_by="signatures",
                             align_race_mixing_margin=0.0, align_turn_margin=0.0, align_search=0)
    out = match(src, tgt, "ini-zoomout-resolvent", settings)
    assert len(out.align_race) >= 2 and _angle_deg(out.rotation, R) < 3.0
    values = [r["signatures"] for r in out.align_race]  # every raced map's, lower is better
    assert out.align_race_winner == int(np.argmin(values))
    assert values[0] == pytest.approx(map_signature_discrepancy(src, tgt, out.align_race[0]["p2p"]))


def test_the_fast_race_can_judge_by_mixing(small_creature):
    from diffumatch.align import map_frequency_mixing, maps_apart, overrule_pick
    from diffumatch.pipeline import MatchSettings, match

    src, tgt, R = _rotated_elongated_pair(small_creature)
    # the turn check, which judges every raced map by mixing too, is off: test_the_turn_check_runs_on_every_raced_map
    settings = MatchSettings(align="auto", k_final=50, align_race_k=40, align_fast_race_by="mixing",
                             align_turn_margin=0.0)
    out = match(src, tgt, "ini-zoomout-resolvent", settings)
    assert len(out.align_race) >= 2 and _angle_deg(out.rotation, R) < 3.0
    # each raced map is judged refined from the race's size to the final one; the least mixing wins
    values = [r["mixing"] for r in out.align_race]
    assert out.align_race_winner == int(np.argmin(values))
    step = settings.align_race_mixing_step
    assert values[0] == pytest.approx(map_frequency_mixing(src, tgt, out.align_race[0]["p2p"], 40, 50, step))
    # the polish still keeps each candidate's refit by coverage
    cov = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(align="auto", k_final=50, align_race_k=40,
                                                                 align_turn_margin=0.0, align_race_mixing_margin=0.0))
    assert [r["polish_runs"] for r in cov.align_race] == [r["polish_runs"] for r in out.align_race]
    assert all("mixing" not in r for r in cov.align_race)
    # with a margin, coverage picks and a clearly less mixing map far enough from its map overrules it
    for margin, apart in ((0.01, 0.0), (0.01, 0.15), (0.01, 1e9), (2.0, 0.0)):
        both = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(
            align="auto", k_final=50, align_race_k=40, align_race_mixing_margin=margin, align_race_mixing_apart=apart,
            align_turn_margin=0.0))
        assert [r["mixing"] for r in both.align_race] == pytest.approx(values)
        by_cov = int(np.argmax([r["coverage"] for r in both.align_race]))
        assert [r["apart"] for r in both.align_race] == pytest.approx(
            [maps_apart(src, tgt, both.align_race[by_cov]["p2p"], r["p2p"]) for r in both.align_race])
        # the pipeline applies the rule that test_only_a_clearly_less_mixing_swap_overrules_the_race checks
        assert both.align_race_winner == overrule_pick(both.align_race, by_cov, by="mixing", margin=margin, apart=apart)
        if apart > 1e8 or margin > 1.0:  # no candidate can overrule: coverage's map
            assert both.align_race_winner == cov.align_race_winner and np.array_equal(both.p2p, cov.p2p)


def test_self_turns_are_the_half_turns_about_the_principal_axes():
    from diffumatch.align import principal_axes, refined_self_turn, self_turns
    from diffumatch.demo import icosphere
    from diffumatch.pipeline import MatchSettings

    d, f = icosphere(3)
    shape = prepare_shape(d * np.array([2.0, 1.0, 0.7]), f, k=40)  # an ellipsoid: each half-turn maps it onto itself
    axes = principal_axes(shape)
    for k, (H, sigma) in enumerate(self_turns(shape)):
        assert np.allclose(H @ H, np.eye(3), atol=1e-9) and np.linalg.det(H) == pytest.approx(1.0)
        assert np.allclose(H @ axes[:, k], axes[:, k])  # the turn's axis stays, the others flip
        assert np.allclose(shape.verts[sigma], shape.verts @ H.T, atol=1e-6)  # the icosphere is symmetric
        # refined as a self-map by ZoomOut, the turn stays the turn on most of the shape
        refined = refined_self_turn(shape, k, MatchSettings(), 30)
        assert np.linalg.norm(shape.verts[refined] - shape.verts[sigma], axis=1).mean() < 0.05
    assert self_turns(shape) is self_turns(shape)  # memoised


def test_the_turned_partner_of_a_swapped_map_is_the_right_map(small_creature):
    from diffumatch.align import maps_apart, self_turns, turned_partner
    from diffumatch.pipeline import MatchSettings

    v, f = _elongated(small_creature)
    src, tgt = prepare_shape(v, f, k=40), prepare_shape(v, f, k=40)  # vertex i <-> vertex i is right
    right = np.arange(src.n_verts)
    settings = MatchSettings()
    for axis, (H, swap) in enumerate(self_turns(src)):
        partner = turned_partner(src, tgt, swap, settings, 40)
        assert partner["axis"] == axis and np.array_equal(partner["turn"], H)  # the turn that undoes the swap
        assert maps_apart(src, tgt, partner["p2p"], right) < 0.05 < 0.2 < maps_apart(src, tgt, swap, right)
        assert partner["fmap"].shape == (40, 40) and partner["fmap_init"].shape == (30, 30)
    # the right map's partner is a swap, which covers less of the source
    assert turned_partner(src, tgt, right, settings, 40)["coverage"] < 0.9


def test_the_fast_race_pick_gives_way_to_a_map_whose_extremities_fit_clearly_better(small_creature, monkeypatch):
    import diffumatch.align as align
    from diffumatch.align import map_extremity_misfit, maps_apart, overrule_pick
    from diffumatch.pipeline import MatchSettings, match

    src, tgt, _ = _rotated_elongated_pair(small_creature)
    base = dict(align="auto", k_final=50, align_race_k=40, align_race_mixing_margin=0.0, align_turn_margin=0.0,
                align_search=0)
    cov = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base, align_race_extremity_margin=0.0))
    assert len(cov.align_race) >= 2 and all("apart" not in r for r in cov.align_race)
    values = [r["extremity"] for r in cov.align_race]  # recorded for every raced map, judged or not
    assert values[1] == pytest.approx(map_extremity_misfit(src, tgt, cov.align_race[1]["p2p"]))
    by_cov = int(np.argmax([r["coverage"] for r in cov.align_race]))
    assert cov.align_race_winner == by_cov
    for margin, apart in ((1e-6, 0.0), (1e-6, 1e9), (10.0, 0.0)):
        out = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(
            **base, align_race_extremity_margin=margin, align_race_mixing_apart=apart))
        assert [r["extremity"] for r in out.align_race] == pytest.approx(values)
        assert [r["apart"] for r in out.align_race] == pytest.approx(
            [maps_apart(src, tgt, out.align_race[by_cov]["p2p"], r["p2p"]) for r in out.align_race])
        assert out.align_race_winner == overrule_pick(out.align_race, by_cov, by="extremity", margin=margin,
                                                      apart=apart, below=MatchSettings.align_race_extremity_fit)
        if margin == 1e-6 and apart == 0.0:  # any map whose extremities fit better takes the pick's place
            assert out.align_race_winner == int(np.argmin(values))
        else:  # none may: coverage's map
            assert out.align_race_winner == by_cov and np.array_equal(out.p2p, cov.p2p)
    # here the right map's extremities fit best too (measured: 0.063 against 0.32); a judge that
    # prefers the least covering map shows that the overrule's pick is the map the match returns
    monkeypatch.setattr(align, "map_extremity_misfit", lambda s, t, p2p: align.map_coverage(s, p2p))
    out = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(
        **base, align_race_extremity_margin=0.01, align_race_mixing_apart=0.0, align_race_extremity_fit=2.0))
    least = int(np.argmin([r["coverage"] for r in out.align_race]))
    assert least != by_cov and out.align_race_winner == least
    assert not np.array_equal(out.p2p, cov.p2p) and _angle_deg(out.rotation, cov.rotation) > 20.0


def test_the_turn_check_keeps_a_right_map_and_takes_a_clearly_less_mixing_partner(small_creature):
    from diffumatch.align import map_frequency_mixing, maps_apart
    from diffumatch.pipeline import Correspondence, MatchSettings, _turn_check, match

    src, tgt, R = _rotated_elongated_pair(small_creature)
    settings = MatchSettings(align="auto", k_final=50, align_race_k=40, align_turn_coverage_gap=1.0)
    out = match(src, tgt, "ini-zoomout-resolvent", settings)
    turn = out.align_turn
    assert _angle_deg(out.rotation, R) < 3.0 and not turn["turned"]  # the right map mixes least
    assert turn["kept_coverage"] == out.align_race[out.align_race_winner]["coverage"] > turn["coverage"]
    assert turn["mixing"] > turn["kept_mixing"] + settings.align_turn_margin
    race_map = out.align_race[out.align_race_winner]["p2p"]
    step = settings.align_race_mixing_step
    assert turn["kept_mixing"] == pytest.approx(map_frequency_mixing(src, tgt, race_map, 40, 50, step))
    assert maps_apart(src, tgt, turn["p2p"], race_map) > 0.2  # the partner is a swap
    assert "align_turn" in out.timings
    off = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(align="auto", k_final=50, align_race_k=40,
                                                                 align_turn_margin=0.0))
    assert off.align_turn == {} and np.array_equal(off.p2p, out.p2p)
    # a partner that covers too much less is not judged: no mixing, no turn, the same map
    unjudged = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(align="auto", k_final=50, align_race_k=40,
                                                                      align_turn_coverage_gap=-1.0))
    assert np.isnan(unjudged.align_turn["mixing"]) and not unjudged.align_turn["turned"]
    assert np.array_equal(unjudged.p2p, out.p2p)
    # a margin below zero makes any partner win (with no extremity hold, which would keep the right map):
    # the map, its fmaps and the rotation become the partner's
    kept = Correspondence(race_map, np.zeros((40, 40), np.float32), np.zeros((30, 30), np.float32), "x",
                          rotation=out.rotation)
    _turn_check(kept, src, tgt, MatchSettings(k_final=40, align_turn_margin=-1.0, align_turn_coverage_gap=1.0,
                                              align_extremity_hold_margin=0.0), (40, 50, 10), None)
    assert kept.align_turn["turned"] and np.array_equal(kept.p2p, kept.align_turn["p2p"])
    assert kept.fmap.shape == (40, 40) and np.abs(kept.fmap).sum() > 0 and kept.fmap_init.shape == (30, 30)
    assert _angle_deg(kept.rotation, out.rotation) == pytest.approx(180.0, abs=1e-3)


def test_the_extremity_hold_keeps_a_map_that_lands_its_extremities_from_a_worse_landing_trade():
    from diffumatch.pipeline import MatchSettings, _extremity_holds

    on = MatchSettings(align_extremity_hold_margin=0.05, align_extremity_hold_fit=0.15)
    assert _extremity_holds(0.10, 0.19, on)          # rotated SCAPE_a mesh054 -> mesh056's right map and its swap
    assert not _extremity_holds(0.10, 0.14, on)      # not worse by more than the margin
    assert not _extremity_holds(0.19, 0.40, on)      # the kept map lands its extremities badly itself (a cat's)
    assert not _extremity_holds(0.19, 0.07, on)      # a swap traded for the right map
    assert _extremity_holds(0.10, 0.19, MatchSettings())      # on by default
    assert not _extremity_holds(0.10, 0.19, MatchSettings(align_extremity_hold_margin=0.0))  # 0: off


def test_the_extremity_hold_keeps_the_pick_from_a_less_mixing_map_that_lands_worse():
    from diffumatch.pipeline import MatchSettings, _overrule_by_mixing

    def race(pick):  # mesh054 -> mesh056's race: a swap mixes least, and the right map (2) lands best
        runs = [{"mixing": 0.565, "extremity": 0.275}, {"mixing": 0.881, "extremity": 0.146},
                {"mixing": 0.801, "extremity": 0.100}]
        return [{**r, "apart": 0.0 if k == pick else 0.3} for k, r in enumerate(runs)]

    hold = MatchSettings(align_extremity_hold_margin=0.05)
    assert _overrule_by_mixing(race(2), 2, MatchSettings(align_extremity_hold_margin=0.0)) == 0
    held = race(2)
    assert _overrule_by_mixing(held, 2, hold) == 2
    assert held[0]["overrule_held"] and "overrule_held" not in held[2]
    swapped = race(1)  # a pick that lands worse still gives way to the least mixing map
    swapped[2]["mixing"] = 0.5
    assert _overrule_by_mixing(swapped, 1, hold) == 2


def test_the_extremity_hold_keeps_a_right_map_from_its_turned_partner(small_creature):
    from diffumatch.align import map_extremity_misfit
    from diffumatch.pipeline import Correspondence, MatchSettings, _turn_check

    v, f = _elongated(small_creature)
    src, tgt = prepare_shape(v, f, k=60), prepare_shape(v, f, k=60)  # vertex i <-> vertex i is right
    right = np.arange(src.n_verts)

    def checked(**hold):
        kept = Correspondence(right.copy(), np.zeros((40, 40), np.float32), np.zeros((30, 30), np.float32), "x")
        _turn_check(kept, src, tgt, MatchSettings(k_final=40, align_turn_margin=-1.0, align_turn_coverage_gap=1.0,
                                                  **hold), (40, 50, 10), None)
        return kept

    turned = checked(align_extremity_hold_margin=0.0)  # no hold, and a margin below zero: any partner wins by mixing
    assert turned.align_turn["turned"] and not turned.align_turn["held"]
    assert np.isnan(turned.align_turn["extremity"])  # not judged without a hold margin
    partner_misfit = map_extremity_misfit(src, tgt, turned.align_turn["p2p"])
    assert map_extremity_misfit(src, tgt, right) < partner_misfit - 0.01
    held = checked(align_extremity_hold_margin=0.01, align_extremity_hold_fit=2.0)
    assert held.align_turn["held"] and not held.align_turn["turned"]
    assert np.array_equal(held.p2p, right) and np.allclose(held.rotation, np.eye(3))
    assert held.align_turn["extremity"] == pytest.approx(partner_misfit)
    # a kept map whose misfit is not below the fit is turned as before
    unheld = checked(align_extremity_hold_margin=0.01, align_extremity_hold_fit=-1.0)
    assert unheld.align_turn["turned"] and np.array_equal(unheld.p2p, turned.p2p)


def test_the_turn_check_runs_on_every_raced_map(small_creature):
    from diffumatch.align import Alignment, MapDistortion, map_coverage, map_frequency_mixing, self_turns
    from diffumatch.pipeline import Correspondence, MatchSettings, _turn_race, match

    # a right run and a swapped one: the swap's partner is the right map, the right map's a swap
    v, f = _elongated(small_creature)
    src, tgt = prepare_shape(v, f, k=60), prepare_shape(v, f, k=60)  # vertex i <-> vertex i is right
    right = np.arange(src.n_verts)
    H, swap = self_turns(src)[0]
    mixing_k = (40, 50, 10)

    def run(p2p):
        result = Correspondence(p2p, np.zeros((40, 40), np.float32), np.zeros((30, 30), np.float32), "x")
        return {"result": result, "rotation": result.rotation, "coverage": map_coverage(src, p2p),
                "mixing": map_frequency_mixing(src, tgt, p2p, *mixing_k)}

    race = [run(right), run(swap)]
    alignment = Alignment(np.eye(3), 0.1, [0.1], 2, [H], MapDistortion(src, tgt, n_samples=100))
    _turn_race(race, alignment, src, tgt, MatchSettings(k_final=40, align_turn_coverage_gap=1.0), mixing_k, None)
    assert [r["turned"] for r in race] == [False, True]
    assert np.array_equal(race[0]["result"].p2p, right)
    turned = race[1]["result"]
    assert np.mean(turned.p2p == right) > 0.9
    assert np.allclose(turned.rotation, H) and np.allclose(race[1]["rotation"], H)
    # the turned run is judged as its new map: the race compares the partner, not the swap
    assert race[1]["coverage"] == pytest.approx(map_coverage(src, turned.p2p))
    assert race[1]["coverage"] > 0.9
    assert race[1]["mixing"] == turned.align_turn["mixing"] < race[0]["mixing"] + 0.01
    assert {"distortion", "orientation", "rigidity"} <= set(race[1])

    # in the pipeline: every raced map is checked and recorded; with only the kept map checked, none is
    src, tgt, R = _rotated_elongated_pair(small_creature)
    base = dict(align="auto", k_final=50, align_race_k=40, align_turn_coverage_gap=1.0)
    each = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base))
    kept_only = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base, align_turn_each=False))
    assert len(each.align_race) >= 2 and _angle_deg(each.rotation, R) < 3.0
    assert all(isinstance(r["turned"], bool) and "mixing" in r for r in each.align_race)
    assert all("turned" not in r for r in kept_only.align_race)
    assert each.align_turn["kept_coverage"] == kept_only.align_turn["kept_coverage"]
    assert np.array_equal(each.p2p, kept_only.p2p)  # the right map mixes least either way


def test_axis_turns_are_the_rotations_about_the_axes():
    from diffumatch.align import SEARCH_AXES, axis_turn

    for axis in SEARCH_AXES:
        assert np.allclose(axis_turn(axis, 20.0), Rotation.from_rotvec(np.radians(20.0) * axis).as_matrix())
    assert np.allclose(axis_turn(SEARCH_AXES[0], 0.0), np.eye(3))


def test_the_search_climbs_to_the_best_covering_rotation(small_creature):
    from diffumatch.align import map_coverage, search_rotation

    # a stand-in run whose map covers more of the source the nearer its rotation is to R:
    # vertex i maps to itself when the rotation is R and to fewer distinct vertices the
    # further off it is; the search must walk there in 20- and 10-degree steps
    src = prepare_shape(*small_creature)
    R = Rotation.from_euler("xyz", [10, -50, 0], degrees=True).as_matrix()
    calls = []

    class Result:
        def __init__(self, p2p):
            self.p2p = p2p

    def run(k, Q):
        calls.append(k)
        keep = max(1, int(src.n_verts * (1.0 - _angle_deg(Q, R) / 180.0) ** 4))
        return Result(np.arange(src.n_verts) % keep)

    start = Rotation.from_euler("xyz", [10, -10, 0], degrees=True).as_matrix()  # 40 degrees about y off R
    kept, runs = search_rotation(start, map_coverage(src, run(0, start).p2p), run, src, degrees=(20.0, 10.0),
                                 max_runs=30)
    assert calls == list(range(len(runs) + 1)) and len(runs) <= 30
    assert kept >= 0 and _angle_deg(runs[kept]["rotation"], R) < 1e-6  # two 20-degree turns about -y
    assert runs[kept]["coverage"] == max(r["coverage"] for r in runs)
    assert {r["degrees"] for r in runs} == {20.0, 10.0}  # after the 20-degree steps stop helping, the 10s try
    # no rotation is run twice: after a move the turn straight back is skipped
    tried = [start] + [r["rotation"] for r in runs]
    assert min(_angle_deg(a, b) for i, a in enumerate(tried) for b in tried[:i]) > 1.0
    # from the best rotation itself nothing covers more: the start is kept, within the budget
    calls.clear()
    kept, runs = search_rotation(R, map_coverage(src, run(0, R).p2p), run, src, degrees=(20.0, 10.0), max_runs=8)
    assert kept == -1 and len(runs) == 8 and [r["degrees"] for r in runs] == [20.0] * 6 + [10.0] * 2


def test_the_fast_mode_searches_the_kept_rotation(small_creature):
    from diffumatch.pipeline import MatchSettings, match

    src, tgt, R = _rotated_elongated_pair(small_creature)
    base = dict(align="auto", k_final=50, align_race_k=40, align_search_samples=0)
    off = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base, align_search=0))
    on = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base, align_search=8))
    assert off.align_search == [] and "align_search" not in off.timings
    assert 6 <= len(on.align_search) <= 8 and "align_search" in on.timings
    assert all(set(r) == {"coverage", "degrees", "p2p"} for r in on.align_search)
    # the rotation found is right either way; a run the search keeps covers more than the race's map
    assert _angle_deg(on.rotation, R) < 12.0 and on.p2p.shape == (tgt.n_verts,)
    if on.align_search_kept >= 0:
        kept = on.align_search[on.align_search_kept]
        assert kept["coverage"] > on.align_race[on.align_race_winner]["coverage"]
    else:
        assert np.array_equal(on.p2p, off.p2p) and np.allclose(on.rotation, off.rotation)
    # searching every raced run: each run records its search, and the race judges the searched maps
    each = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base, align_search=8, align_search_each=True))
    assert len(each.align_race) >= 2 and all("search_kept" in r for r in each.align_race)
    winner = each.align_race[each.align_race_winner]
    assert winner["search_kept"] == each.align_search_kept and 6 <= len(each.align_search) <= 8
    assert _angle_deg(each.rotation, R) < 12.0


def test_refine_turns_a_slightly_turned_copy_back_and_never_half_turns(small_creature):
    # align="refine" starts from the orientation given: no candidates, no race and no turn check,
    # only the polish refits and the search's small turns
    from diffumatch.align import self_turns
    from diffumatch.pipeline import MatchSettings, match

    v, f = _elongated(small_creature)
    R = Rotation.from_euler("xyz", [15, -20, 10], degrees=True).as_matrix()
    src, tgt = prepare_shape(v, f, k=60), prepare_shape(v @ R.T, f, k=60)
    s = MatchSettings(align="refine", k_final=50, align_race_k=40, align_search=8, align_search_samples=0)
    out = match(src, tgt, "ini-zoomout-resolvent", s)
    assert out.align_race == [] and out.align_turn == {} and len(out.align_polish) >= 1
    assert "align_search" in out.timings and _angle_deg(out.rotation, R) < 8.0
    # started from the source turned front to back, it refines that orientation and keeps it
    H = self_turns(src)[0][0]
    swapped = match(src, tgt, "ini-zoomout-resolvent", s, source_rotation=R @ H)
    assert _angle_deg(swapped.rotation, R @ H) < 45.0 and _angle_deg(swapped.rotation, R) > 120.0
    with pytest.raises(ValueError, match="refine"):
        match(src, tgt, "ini-zoomout-resolvent", MatchSettings(align="sideways"))


def test_the_alignment_can_run_on_coarse_copies(creature, monkeypatch):
    from diffumatch import pipeline
    from diffumatch.pipeline import MatchSettings, match

    v, f = _elongated(creature)
    R = Rotation.from_euler("xyz", [50, -120, 25], degrees=True).as_matrix()
    src, tgt = prepare_shape(v, f, k=60), prepare_shape(v @ R.T, f, k=60)
    sizes, ini_zoomout = [], pipeline.ini_zoomout

    def spy(source, target, *args, **kwargs):
        sizes.append((source.n_verts, target.n_verts))
        return ini_zoomout(source, target, *args, **kwargs)

    monkeypatch.setattr(pipeline, "ini_zoomout", spy)
    base = dict(align="auto", k_final=50, align_race_k=40, align_search=4, align_search_samples=0)
    out = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base, align_proxy=600))
    assert _angle_deg(out.rotation, R) < 12.0 and out.p2p.shape == (tgt.n_verts,)
    # every run of the alignment is on the copies, and the shapes get one map, from its rotation
    assert len(sizes) > 3 and sizes[-1] == (src.n_verts, tgt.n_verts)
    assert all(max(n) <= 700 for n in sizes[:-1])
    assert max(out.align_proxy["verts"]) <= 700 and 1 <= out.align_proxy["search_runs"] <= 4
    assert out.align_race == [] and out.align_search == [] and out.timings["align"] > 0
    # shapes within the budget are aligned on themselves
    sizes.clear()
    whole = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base, align_proxy=src.n_verts))
    assert whole.align_proxy == {} and whole.align_search and all(n == sizes[0] for n in sizes)


def test_the_race_can_run_on_target_samples(small_creature, monkeypatch):
    from diffumatch import pipeline
    from diffumatch.pipeline import MatchSettings, match

    src, tgt, R = _rotated_elongated_pair(small_creature)
    calls, ini_zoomout = [], pipeline.ini_zoomout

    def spy(source, target, kind, settings, *args, **kwargs):
        calls.append((settings.k_final, settings.zoomout_samples))
        return ini_zoomout(source, target, kind, settings, *args, **kwargs)

    monkeypatch.setattr(pipeline, "ini_zoomout", spy)
    base = dict(align="auto", k_final=50, align_race_k=40, align_search=0)
    sampled = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base, align_race_samples=300))
    # every race and polish run is a race-size map on the samples; the final map covers every vertex
    assert len(calls) >= 2 and set(calls) == {(40, 300)}
    assert sampled.p2p.shape == (tgt.n_verts,) and sampled.fmap.shape == (50, 50)
    assert _angle_deg(sampled.rotation, R) < 12.0
    calls.clear()
    match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base))
    assert set(calls) == {(40, 0)}


def test_polish_can_keep_the_most_rigid_run(small_creature):
    from diffumatch.pipeline import MatchSettings, ini_zoomout

    v, f = small_creature
    R = Rotation.from_euler("xyz", [50, -120, 25], degrees=True).as_matrix()
    src, tgt = prepare_shape(v, f, k=60), prepare_shape(v @ R.T, f, k=60)

    def run(k, Q):
        return ini_zoomout(src, tgt, "resolvent", MatchSettings(k_final=40), source_rotation=Q)

    tilt = Rotation.from_euler("y", 25, degrees=True).as_matrix() @ R
    kept, polish = polish_rotation(run(0, tilt), tilt, run, src, tgt, rounds=4, min_deg=1.0, keep_by="rigidity")
    # both maps are right, so both move every patch rigidly: a tie, which goes to the later fit
    assert len(polish) == 2 and kept == 1 and polish[1]["rigidity"] == min(r["rigidity"] for r in polish)
    assert all("coverage" in r for r in polish)  # both judges are recorded whichever keeps
    with pytest.raises(ValueError, match="polish criterion"):
        polish_rotation(run(0, R), R, run, src, tgt, rounds=1, min_deg=1.0, keep_by="luck")


def test_other_candidates_are_scored_when_no_plausible_map_is_good(small_creature):
    src, tgt, R = _rotated_elongated_pair(small_creature)
    n_plausible = len(plausible_rotations(src, tgt))
    assert estimate_rotation(src, tgt, expand_above=np.inf).n_candidates == n_plausible < 24
    al = estimate_rotation(src, tgt, expand_above=-1.0)
    assert al.n_candidates == len(al.scores) == 24
    assert _angle_deg(al.rotation, R) < 3.0


def test_alignment_ranks_with_any_mask(small_creature):
    from diffumatch.pipeline import MatchSettings
    from diffumatch.prior.weights import load_prior

    src, tgt, R = _rotated_elongated_pair(small_creature)
    for kind, prior in (("laplacian", None), ("diffmask", load_prior(None, "cpu"))):
        al = estimate_rotation(src, tgt, settings=MatchSettings(), prior=prior, mask_kind=kind)
        assert _angle_deg(al.rotation, R) < 3.0, kind


def test_alignment_can_be_cancelled(small_creature):
    import pytest

    from diffumatch.pipeline import Cancelled

    src = prepare_shape(*small_creature, k=60)
    with pytest.raises(Cancelled):
        estimate_rotation(src, src, should_cancel=lambda: True)


def test_farthest_point_samples_spread_and_repeat(small_creature):
    from diffumatch.mesh import farthest_point_samples

    v, _ = small_creature
    idx = farthest_point_samples(v, 50, start=3)
    assert idx[0] == 3 and len(np.unique(idx)) == 50
    assert np.array_equal(idx, farthest_point_samples(v, 50, start=3))
    assert len(farthest_point_samples(v[:10], 50)) == 10


def test_biharmonic_embedding_skips_the_constant_modes_of_loose_parts(small_creature):
    from diffumatch.spectral import biharmonic_embedding

    v, f = small_creature
    two = prepare_shape(np.concatenate([v, v + 5.0]), np.concatenate([f, f + len(v)]), k=40)
    emb = biharmonic_embedding(two)
    assert np.isfinite(emb).all() and emb.shape == (2 * len(v), 38)


def test_candidate_bench_on_real_pairs(tmp_path):
    """bench-candidates on two rotated FAUST_r pairs (skips without the data): the wide set and the
    24 hold the plausible one, so they come at least as near the truth (the wide set's half turns
    are not among the 24), and the table and JSON are written."""
    import json

    from conftest import data_dir
    from diffumatch.bench.candidates_bench import run_candidates_bench

    summary = run_candidates_bench(data_dir("FAUST_r"), rotate_target=0, limit=2, cache_dir=str(tmp_path / "cache"),
                                   docs=str(tmp_path / "docs"), command="test", log=lambda *a: None)
    assert summary["n_pairs"] == 2
    for rec in summary["pairs"]:
        p, w, a = rec["plausible"], rec["wide"], rec["all 24"]
        assert p["n"] <= w["n"] <= a["n"] == 24
        assert max(a["nearest_deg"], w["nearest_deg"]) <= p["nearest_deg"]
        assert a["nearest_deg"] < 30.0  # a pose change tilts the axes, it does not turn the body
    saved = json.loads((tmp_path / "docs" / "bench" / "FAUST_r__align-candidates-rotated-limit2.json").read_text())
    assert saved["sets"] == summary["sets"]
    table = (tmp_path / "docs" / "BENCHMARKS.md").read_text()
    assert table.count("| FAUST_r | unordered | 2 |") == 3


def test_the_kept_map_races_its_searched_rival_by_coverage_and_extremity_fit():
    # the kept map is a clean front/back swap, its rival a rough right map far from it: by
    # coverage the swap stays, and weighing the extremity misfit enough the right map wins
    from dataclasses import replace
    from scipy.spatial import cKDTree
    from diffumatch.align import map_coverage, map_extremity_misfit
    from diffumatch.pipeline import Correspondence, MatchSettings, _race_rival, _rival

    v, f = _two_handed_figure()
    src, tgt = prepare_shape(v, f, k=60), prepare_shape(v, f, k=60)
    tree = cKDTree(src.verts)
    swapped = tree.query(src.verts @ Rotation.from_rotvec([0, 0, np.pi]).as_matrix().T)[1]
    near = tree.query(src.verts, 4)[1]
    rough = near[np.arange(len(v)), np.random.default_rng(1).integers(1, 4, len(v))]
    nudged = swapped.copy()
    nudged[:20] = rough[:20]  # a map next to the kept one

    def result(p2p, R=np.eye(3)):
        return Correspondence(p2p, np.zeros((40, 40), np.float32), np.zeros((30, 30), np.float32), "x",
                              rotation=R)

    R_rough = Rotation.from_euler("z", 5, degrees=True).as_matrix()
    race = [{"result": result(m, R), "coverage": map_coverage(src, m)}
            for m, R in ((swapped, np.eye(3)), (nudged, np.eye(3)), (rough, R_rough))]
    kept = race[0]["result"]
    settings = MatchSettings(align_search=4, align_rival_weight=10.0, align_rival_fit=0.1)
    label, rival = _rival(kept, race, 0, src, tgt, settings)
    assert label == "race 2" and np.array_equal(rival.p2p, rough) and np.allclose(rival.rotation, R_rough)
    assert rival is not race[2]["result"] and rival.timings == {}  # a copy: the race's records stay
    assert _rival(kept, race[:2], 0, src, tgt, settings) is None  # only a map near the kept one

    def search_run(k, R):  # every search run covers less: the search keeps the map it starts from
        return result(np.zeros(tgt.n_verts, dtype=np.int64), R)

    cov = {name: map_coverage(src, m) for name, m in (("swapped", swapped), ("rough", rough))}
    ext = {name: map_extremity_misfit(src, tgt, m) for name, m in (("swapped", swapped), ("rough", rough))}
    assert cov["swapped"] > cov["rough"] + 0.1 and ext["swapped"] > ext["rough"] + 0.015
    won = replace(kept, timings={})
    _race_rival(won, (label, rival), search_run, src, tgt, settings)
    record = won.align_rival
    assert record["won"] and record["from"] == "race 2" and record["search_runs"] == 4
    assert np.array_equal(won.p2p, rough) and np.allclose(won.rotation, R_rough)
    assert record["coverage"] == pytest.approx(cov["rough"]) and record["kept_extremity"] == pytest.approx(
        ext["swapped"])
    assert "align_rival" in won.timings
    # by coverage alone (a weight too small for the misfit to tell) the kept swap stays
    lost = replace(kept, timings={})
    _race_rival(lost, _rival(kept, race, 0, src, tgt, settings), search_run, src, tgt,
                replace(settings, align_rival_weight=1e-3))
    assert not lost.align_rival["won"] and np.array_equal(lost.p2p, swapped)
    # nor where the rival's own misfit is not below the fit
    unfit = replace(kept, timings={})
    _race_rival(unfit, _rival(kept, race, 0, src, tgt, settings), search_run, src, tgt,
                replace(settings, align_rival_fit=ext["rough"]))
    assert not unfit.align_rival["won"] and np.array_equal(unfit.p2p, swapped)
    assert not record["blind"] and not unfit.align_rival["blind"]
    # where both misfits are at least the blind fit, the misfit tells nothing and coverage alone
    # judges: the kept swap covers more, so it stays at any weight
    blind = replace(settings, align_rival_blind_fit=min(ext.values()))
    stays = replace(kept, timings={})
    _race_rival(stays, _rival(kept, race, 0, src, tgt, settings), search_run, src, tgt, blind)
    assert stays.align_rival["blind"] and not stays.align_rival["won"] and np.array_equal(stays.p2p, swapped)
    # and a rival that covers more by more than the blind margin wins though its misfit is high
    rough_kept = result(rough, R_rough)
    swap_wins = replace(rough_kept, timings={})
    _race_rival(swap_wins, ("race 0", result(swapped)), search_run, src, tgt, blind)
    assert swap_wins.align_rival["blind"] and swap_wins.align_rival["won"] and np.array_equal(swap_wins.p2p, swapped)
    # not by a margin it does not clear, nor with the blind judge off (the weighted rule and fit hold it)
    for unconvinced in (replace(blind, align_rival_blind_margin=cov["swapped"] - cov["rough"] + 0.01),
                        replace(blind, align_rival_blind_fit=0.0)):
        held = replace(rough_kept, timings={})
        _race_rival(held, ("race 0", result(swapped)), search_run, src, tgt, unconvinced)
        assert not held.align_rival["won"] and np.array_equal(held.p2p, rough)
    # the kept map's turned partner is a rival too, from the kept rotation turned; a turned map's is not
    turn = {"turned": False, "turn": Rotation.from_rotvec([0, 0, np.pi]).as_matrix(), "p2p": rough,
            "fmap": np.ones((40, 40), np.float32), "fmap_init": np.ones((30, 30), np.float32), "coverage": 1.0}
    kept.align_turn = turn
    label, partner = _rival(kept, race, 0, src, tgt, settings)
    assert label == "turned partner" and np.array_equal(partner.p2p, rough)
    assert np.allclose(partner.rotation, turn["turn"]) and partner.fmap is turn["fmap"]
    kept.align_turn = {**turn, "turned": True}
    assert _rival(kept, race, 0, src, tgt, settings)[0] == "race 2"


def test_the_fast_mode_races_the_kept_map_against_its_searched_rival(small_creature):
    from diffumatch.pipeline import MatchSettings, match

    src, tgt, R = _rotated_elongated_pair(small_creature)
    base = dict(align="auto", k_final=50, align_race_k=40, align_search=4, align_search_samples=0)
    off = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base, align_rival_weight=0.0))
    on = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base, align_rival_weight=3.0,
                                                                 align_race_mixing_apart=0.0))
    assert off.align_rival == {} and "align_rival" not in off.timings
    # with every other map a rival, the best covering one is searched and judged
    record = on.align_rival
    assert record["from"].startswith("race") or record["from"] == "turned partner"
    assert 1 <= record["search_runs"] <= 4 and "align_rival" in on.timings
    assert record["won"] == (record["coverage"] - 3.0 * record["extremity"]
                             > record["kept_coverage"] - 3.0 * record["kept_extremity"] + 0.01
                             and record["extremity"] < 0.08)
    assert _angle_deg(on.rotation, R) < 12.0 and on.p2p.shape == (tgt.n_verts,)
    if not record["won"]:
        assert np.array_equal(on.p2p, off.p2p)


def test_the_lean_pass_keeps_a_clear_first_map_and_otherwise_changes_nothing(small_creature):
    from diffumatch.pipeline import MatchSettings, ini_zoomout, match

    src, tgt, R = _rotated_elongated_pair(small_creature)
    base = dict(align="auto", k_final=50, align_race_k=40, align_search=4, align_search_samples=0)
    off = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base))
    assert off.align_lean == {} and "align_lean" not in off.timings
    # a clear first map: kept, and nothing else of the alignment runs
    kept = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base, align_lean_gap=1e-6,
                                                                   align_lean_distortion=10.0))
    record = kept.align_lean
    assert record["kept"] and len(record["turned_coverage"]) == 3 and "align_lean" in kept.timings
    assert record["coverage"] > max(record["turned_coverage"]) + 1e-6
    assert len(record["turned_extremity"]) == 3 and record["extremity"] < min(record["turned_extremity"])
    assert kept.align_race == [] and kept.align_polish == [] and kept.align_search == [] and kept.align_rival == {}
    assert _angle_deg(kept.rotation, R) < 12.0
    # the kept map is the method's own map from that rotation, refined on to k_final
    own = ini_zoomout(src, tgt, "resolvent", MatchSettings(**base), source_rotation=kept.rotation)
    assert kept.mirror_fixed or np.array_equal(kept.p2p, own.p2p)
    # a gap no map clears: the whole alignment runs, from the same first map, to the same answer
    escalated = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base, align_lean_gap=10.0,
                                                                        align_lean_distortion=10.0))
    assert not escalated.align_lean["kept"] and len(escalated.align_lean["turned_coverage"]) == 3
    assert np.array_equal(escalated.p2p, off.p2p) and np.allclose(escalated.rotation, off.rotation)
    assert [r["coverage"] for r in escalated.align_search] == [r["coverage"] for r in off.align_search]
    # a distorted first map escalates without its turned maps
    distorted = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**base, align_lean_gap=1e-6,
                                                                        align_lean_distortion=0.0))
    assert distorted.align_lean["turned_coverage"] == [] and not distorted.align_lean["kept"]
    assert np.array_equal(distorted.p2p, off.p2p)
    # refine starts from the orientation given: no lean pass
    refined = match(src, tgt, "ini-zoomout-resolvent", MatchSettings(**{**base, "align": "refine"},
                                                                      align_lean_gap=1e-6))
    assert refined.align_lean == {}


def test_the_full_modes_fast_alignment_takes_its_own_candidates_and_rival(monkeypatch, small_creature):
    # the full mode's candidates and rival are its own settings (by default the fast modes' wide set and
    # rival; its rows before 2026-12-25 used the plausible set and none): the fast modes' choice of
    # both reaches neither its fast-mode alignment nor its cheap score without probes
    import diffumatch.align as align
    import diffumatch.pipeline as pipeline

    class Ranked(Exception):
        pass

    def ranked(*args, candidates, **kwargs):
        raise Ranked(candidates)

    monkeypatch.setattr(align, "estimate_rotation", ranked)
    src, tgt, _ = _rotated_elongated_pair(small_creature)
    for method, settings, expected in (
            ("diffumatch", pipeline.MatchSettings(align="auto", align_probe_steps=0, align_candidates="plausible"),
             "wide"),
            ("diffumatch", pipeline.MatchSettings(align="auto", align_probe_steps=0, align_full_candidates="plausible"),
             "plausible"),
            ("ini-zoomout-resolvent", pipeline.MatchSettings(align="auto", align_full_candidates="plausible"), "wide")):
        with pytest.raises(Ranked, match=expected):
            pipeline.match(src, tgt, method, settings)

    seen = {}
    monkeypatch.setattr(pipeline, "match", lambda source, target, method, settings, *rest: seen.setdefault(
        "settings", settings))
    fast = pipeline.MatchSettings(align_candidates="plausible", align_rival_weight=0.0)
    pipeline._align_by_fast_mode(None, None, fast, None, None, None)
    assert seen["settings"].align_candidates == "wide" and seen["settings"].align_rival_weight == 3.0
    assert not seen["settings"].mirror_check
    seen.clear()
    pipeline._align_by_fast_mode(None, None, pipeline.MatchSettings(align_full_candidates="plausible",
                                                                    align_full_rival_weight=2.0), None, None, None)
    assert seen["settings"].align_candidates == "plausible" and seen["settings"].align_rival_weight == 2.0
