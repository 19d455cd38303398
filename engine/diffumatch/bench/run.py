"""Run a method over a dataset's pairs and score it per the protocol."""
from __future__ import annotations

import dataclasses
import json
import os
import statistics
import time

import numpy as np

from ..align import MIRROR_THRESHOLD
from ..pipeline import MODE_ALIASES, NEEDS_PRIOR, MatchSettings, match, p2p_on_input_meshes
from ..spectral import prepare_file
from .datasets import Dataset, make_pairs
from .geodesic import geodesic_errors, geodesic_table, pck_curve
from .report import git_revision, machine_description, peak_rss_mb, plot_pck, today, write_json

PCK_THRESHOLDS = np.linspace(0.0, 0.25, 101)


def random_rotation(seed: int, index: int, max_deg: float | None = None) -> np.ndarray:
    """(3, 3) uniform random rotation on SO(3) for pair ``index`` of a run seeded ``seed``; with
    ``max_deg``, a turn about a uniformly random axis by an angle uniform in [0, max_deg] degrees."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng([seed, index])
    if max_deg is None:
        return Rotation.random(random_state=rng).as_matrix()
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return Rotation.from_rotvec(axis * np.radians(rng.uniform(0.0, max_deg))).as_matrix()


def rotated_copy(path: str, rotation: np.ndarray, cache_dir: str | None):
    """The mesh file rotated by ``rotation`` (about the origin), prepared (own cache entry)."""
    from ..mesh import load_mesh
    from ..spectral import prepare_shape

    verts, faces = load_mesh(path)
    return prepare_shape(verts @ rotation.T, faces, cache_dir=cache_dir,
                         name=os.path.splitext(os.path.basename(path))[0] + "-rotated")


def ground_truth_rotation(S, T, vts_s: np.ndarray, vts_t: np.ndarray) -> np.ndarray:
    """(3, 3) the proper rotation best aligning the source's landmarks with the target's.

    Kabsch on the ground-truth landmark pairs of the prepared (centred, unit-area) shapes:
    the shapes' true relative orientation, as far as one rigid motion can express it.
    """
    from ..align import procrustes_rotation

    vs, vt = S.mesh.vertex_map[vts_s], T.mesh.vertex_map[vts_t]
    keep = (vs >= 0) & (vt >= 0)
    return procrustes_rotation(S.verts[vs[keep]], T.verts[vt[keep]], np.ones(int(keep.sum())))


def alignment_error_deg(rotation: np.ndarray, S, T, vts_s: np.ndarray, vts_t: np.ndarray) -> float:
    """Angle (degrees) between a chosen source rotation and :func:`ground_truth_rotation`."""
    from ..align import rotation_angle_deg

    return rotation_angle_deg(np.asarray(rotation), ground_truth_rotation(S, T, vts_s, vts_t))


def _rounded_or_none(value: float):
    """A recorded judge's value rounded to 4 places, or None where it is NaN (not computed)."""
    value = float(value)
    return round(value, 4) if np.isfinite(value) else None


def _mirror_probe(corr, S, T, settings: MatchSettings) -> tuple[dict, np.ndarray, np.ndarray]:
    """The method's map made mirrored (composed with the source's symmetry), then checked.

    Returns (flags ``mirror_detected`` / ``mirror_restored``, the mirrored (n_T,) map, the
    map the check returns for it); without a symmetry both maps are the method's own.
    """
    from ..align import orientation_score, symmetry_map, unmirror

    sigma = symmetry_map(S, settings)
    if sigma is None:
        return {"mirror_detected": False, "mirror_restored": False}, corr.p2p, corr.p2p
    mirrored = sigma[corr.p2p]
    detected = orientation_score(S, T, mirrored) < MIRROR_THRESHOLD
    fixed = unmirror(S, T, mirrored, settings, sigma=sigma) if detected else None
    return ({"mirror_detected": bool(detected), "mirror_restored": fixed is not None}, mirrored,
            mirrored if fixed is None else fixed[1])


def _snapshot_errors(corr, S, T, settings: MatchSettings, vts_s, vts_t, geo, final_error: float) -> dict:
    """Errors x100 of the snapshot maps of a full-mode match, each refined by ZoomOut.

    The snapshot that is the final map itself takes ``final_error`` (the same refinement
    was already scored).
    """
    import torch

    from .. import fmaps

    ops_s, ops_t = S.torch_ops(settings.device), T.torch_ops(settings.device)

    def err(C, k_end):
        if k_end == settings.k_final and np.array_equal(C, corr.fmap_init):
            return round(final_error, 4)
        _, p2p = fmaps.zoomout(torch.as_tensor(C, device=settings.device), ops_s["evecs"], ops_t["evecs"],
                               ops_t["mass"], k_end, settings.zoomout_step)
        p2p_in = p2p_on_input_meshes(dataclasses.replace(corr, p2p=p2p.cpu().numpy()), S, T)
        return round(float(geodesic_errors(p2p_in, vts_s, vts_t, geo).mean() * 100), 4)

    snaps = {f"{n}-{kind}": err(C, settings.k_final) for n, maps in sorted(corr.snapshots.items())
             for kind, C in maps.items()}
    return {"snapshots": snaps, "final_k128": err(corr.fmap_init, 128)}


def run_benchmark(data_dir: str, method: str, out_dir: str, protocol: str | None = None,
                  limit: int | None = None, settings: MatchSettings | None = None,
                  cache_dir: str | None = None, resume: bool = False, show_progress: bool = True,
                  rotate_target: int | None = None, snapshot_eval: bool = False,
                  gt_align: bool = False, mirror_probe: bool = False, shard: tuple[int, int] | None = None,
                  rotate_max_deg: float | None = None) -> dict:
    """Match every pair, write ``out_dir/pairs.jsonl``, ``summary.json`` and ``pck.png``.

    ``rotate_target``: a seed; each pair's target is rotated by a uniform random rotation
    (seeded by the seed and the pair's index) before matching. Geodesic errors do not
    depend on it (intrinsic), so the protocol is unchanged. ``rotate_max_deg``: turns of at most
    that many degrees instead (:func:`random_rotation`), for meshes that face roughly alike.

    ``snapshot_eval`` (full mode): each pair's record also gets ``snapshots``, the error of
    the raw and the masked map after each recorded step count, refined like the final map,
    and ``final_k128``, the final map refined to 128 instead of k_final (the reference's size).

    ``gt_align`` (a diagnostic, never a method): the source is rotated by the ground-truth
    rigid fit (:func:`ground_truth_rotation`) before matching, as the reference code does for
    non-isometric pairs; it measures what orientation alone costs a method. With
    ``settings.align`` = "refine" it is where the refinement starts
    (:func:`~diffumatch.pipeline.match`), and with ``rotate_target`` too it is the fit to the
    target before the target is rotated, so the target's turn is left for the refinement to find.

    ``mirror_probe`` (a test of the mirror check on real shapes): each pair's map is
    composed with the source's reflective symmetry, which makes it a mirrored map, and then
    put through the check (:func:`~diffumatch.align.unmirror`); the record's error is that
    of the check's output, ``error_method_x100`` the method's own and ``error_mirrored_x100``
    the mirrored map's.

    ``shard`` (k, n): only the pairs whose index in protocol order is k modulo n, so that n
    processes can share a run (each with its own ``out_dir``; their ``pairs.jsonl`` files
    concatenated and run again with ``resume`` give the whole run's summary). A pair's target
    rotation depends on its protocol index, not on the shard.

    ``seconds`` per pair is the matching time with both shapes already prepared
    (bases come from the cache after a shape's first use; preparation is timed separately).
    """
    from tqdm import tqdm

    # the code that runs is the code at the start (commits made during a long run don't count)
    git_rev = git_revision(os.path.dirname(os.path.abspath(__file__)))
    ds = Dataset.from_folder(data_dir)
    protocol_name, pairs = make_pairs(ds, protocol)
    if limit:
        pairs = pairs[:limit]
    settings = settings or MatchSettings()
    prior = None
    if MODE_ALIASES.get(method, method) in NEEDS_PRIOR:  # load the denoiser once for all pairs
        from ..prior.weights import load_prior

        prior = load_prior(settings.prior_path, settings.device)
    os.makedirs(out_dir, exist_ok=True)
    jsonl = os.path.join(out_dir, "pairs.jsonl")
    done = {}
    if resume and os.path.exists(jsonl):
        with open(jsonl) as fh:
            for ln in fh:
                rec = json.loads(ln)
                done[(rec["source"], rec["target"])] = rec
    shapes, prep_seconds = {}, {}

    def shape(name):
        if name not in shapes:
            t0 = time.perf_counter()
            shapes[name] = prepare_file(ds.shapes[name], cache_dir=cache_dir)
            prep_seconds[name] = time.perf_counter() - t0
        return shapes[name]

    records = []
    mode = "a" if resume else "w"
    with open(jsonl, mode) as out:
        for index, (src, tgt) in enumerate(tqdm(pairs, desc=f"{ds.name} {method}", disable=not show_progress,
                                                unit="pair")):
            if shard is not None and index % shard[1] != shard[0]:
                continue
            if (src, tgt) in done:
                rec = done[(src, tgt)]
                records.append(rec)
                continue
            S, T = shape(src), shape(tgt)
            vts_s, vts_t = ds.vts(src), ds.vts(tgt)
            if rotate_target is not None:
                T = rotated_copy(ds.shapes[tgt], random_rotation(rotate_target, index, rotate_max_deg), cache_dir)
            # refine starts from the fit to the target as given and is left the target's turn to find
            fit_to = shape(tgt) if settings.align == "refine" else T
            R_gt = ground_truth_rotation(S, fit_to, vts_s, vts_t) if gt_align else None
            t0 = time.perf_counter()
            corr = match(S, T, method, settings, prior=prior, source_rotation=R_gt)
            seconds = time.perf_counter() - t0
            geo = geodesic_table(ds.shapes[src], vts_s, cache_dir)

            def landmark_errors(p2p_clean):
                p2p_in = p2p_on_input_meshes(dataclasses.replace(corr, p2p=p2p_clean), S, T)
                return geodesic_errors(p2p_in, vts_s, vts_t, geo)

            def error_x100(p2p_clean):  # a recorded map's mean error, as the records round it
                return round(float(landmark_errors(p2p_clean).mean() * 100), 4)

            scored, probe = corr.p2p, {}
            if mirror_probe:  # score the check's answer for a mirrored version of the map
                probe, mirrored, scored = _mirror_probe(corr, S, T, settings)
                probe["error_mirrored_x100"] = error_x100(mirrored)
                probe["error_method_x100"] = error_x100(corr.p2p)
            errs = landmark_errors(scored)
            error = float(errs.mean() * 100)
            rec = {"source": src, "target": tgt, "error_x100": error, "seconds": seconds,
                   **(_snapshot_errors(corr, S, T, settings, vts_s, vts_t, geo, error) if snapshot_eval else {}),
                   "orientation": corr.orientation, "mirror_fixed": corr.mirror_fixed,
                   **({"align_error_deg": round(alignment_error_deg(corr.rotation, S, T, vts_s, vts_t), 2)}
                      if (settings.align == "auto" and not gt_align)
                      or (settings.align == "refine" and rotate_target is not None) else {}),
                   **({"align_race": [{"distortion": round(r["distortion"], 4),
                                       "orientation": round(r["orientation"], 4),
                                       "coverage": round(r["coverage"], 4),
                                       "rigidity": round(r["rigidity"], 4),
                                       "signatures": round(r["signatures"], 4),
                                       "extremity": round(r["extremity"], 4),
                                       **({key: round(r[key], 4) for key in ("mixing", "apart") if key in r}),
                                       **({"turned": r["turned"]} if "turned" in r else {}),
                                       **({key: True for key in ("turn_held", "overrule_held", "wide", "wide_held")
                                          if r.get(key)}),
                                       "polish_runs": r["polish_runs"],
                                       **({"search_kept": r["search_kept"]} if "search_kept" in r else {}),
                                       **({"draws": [round(v, 4) for v in r["draws"]]} if r.get("draws") else {}),
                                       "error_x100": error_x100(r["p2p"])}
                                      for r in corr.align_race],
                       "align_race_winner": corr.align_race_winner} if corr.align_race else {}),
                   # per polish run, its map's error (fast modes: at the race's size, before the final ZoomOut)
                   **({"align_polish": [{"coverage": round(r["coverage"], 4), "rigidity": round(r["rigidity"], 4),
                                         "turn_deg": round(r["turn_deg"], 2),
                                         "error_x100": error_x100(r["p2p"])}
                                        for r in corr.align_polish],
                       "align_polish_kept": corr.align_polish_kept} if corr.align_polish else {}),
                   # the turn check of the kept run's map (fast modes: at the race's size, before the final ZoomOut)
                   **({"align_turn": {"axis": corr.align_turn["axis"], "turned": corr.align_turn["turned"],
                                      "held": corr.align_turn["held"],
                                      **{key: _rounded_or_none(corr.align_turn[key])  # None: not judged
                                         for key in ("coverage", "kept_coverage", "mixing", "kept_mixing",
                                                     "extremity", "kept_extremity")},
                                      "error_x100": error_x100(corr.align_turn["p2p"])}} if corr.align_turn else {}),
                   # per search run, its map's error (at the race's size, before the final ZoomOut)
                   **({"align_search": [{"coverage": round(r["coverage"], 4), "degrees": r["degrees"],
                                         "error_x100": error_x100(r["p2p"])} for r in corr.align_search],
                       "align_search_kept": corr.align_search_kept} if corr.align_search else {}),
                   # the lean pass: the first map's judges and its turned maps', and whether it was kept
                   **({"align_lean": {"kept": corr.align_lean["kept"],
                                      **{key: _rounded_or_none(corr.align_lean[key])
                                         for key in ("coverage", "distortion", "extremity")},
                                      **{key: [round(c, 4) for c in corr.align_lean[key]]
                                         for key in ("turned_coverage", "turned_extremity")}}}
                      if corr.align_lean else {}),
                   # the kept map's searched rival (at the race's size, before the final ZoomOut)
                   **({"align_rival": {"from": corr.align_rival["from"], "won": corr.align_rival["won"],
                                       "blind": corr.align_rival["blind"],
                                       "search_runs": corr.align_rival["search_runs"],
                                       **{key: round(corr.align_rival[key], 4)
                                          for key in ("coverage", "extremity", "kept_coverage", "kept_extremity")},
                                       "error_x100": error_x100(corr.align_rival["p2p"])}} if corr.align_rival else {}),
                   # the full mode aligned by the fast mode: the whole runs of its race, if any
                   **({"align_full_race": [{"coverage": round(r["coverage"], 4),
                                            "orientation": round(r["orientation"], 4),
                                            "error_x100": error_x100(r["p2p"])} for r in corr.align_full_race],
                       "align_full_race_winner": corr.align_full_race_winner} if corr.align_full_race else {}),
                   # align_full "pooled": the fast mode's rotation, its angle to the probes' and whether it raced
                   **({"align_pool": {"degrees": round(corr.align_pool["degrees"], 2),
                                      "race_index": corr.align_pool["race_index"],
                                      "error_deg": round(alignment_error_deg(corr.align_pool["rotation"], S, T,
                                                                             vts_s, vts_t), 2)}}
                      if corr.align_pool else {}),
                   # the alignment on coarse copies (MatchSettings.align_proxy): its runs' maps live there
                   **({"align_proxy": corr.align_proxy} if corr.align_proxy else {}),
                   **probe,
                   "timings": {k: round(v, 4) for k, v in corr.timings.items()},
                   "pck": pck_curve(errs, PCK_THRESHOLDS).round(4).tolist()}
            out.write(json.dumps(rec) + "\n")
            out.flush()
            records.append(rec)
    errors = [r["error_x100"] for r in records]
    pck = np.mean([r["pck"] for r in records], axis=0) if records else np.zeros_like(PCK_THRESHOLDS)
    summary = {
        "dataset": ds.name, "method": method, "protocol": protocol_name, "n_pairs": len(records),
        "limit": limit, "mean_error_x100": float(np.mean(errors)) if errors else float("nan"),
        "median_error_x100": float(np.median(errors)) if errors else float("nan"),
        "median_seconds_per_pair": float(statistics.median(r["seconds"] for r in records)) if records else 0.0,
        "median_prepare_seconds": float(statistics.median(prep_seconds.values())) if prep_seconds else 0.0,
        "peak_rss_mb": peak_rss_mb(), "machine": machine_description(), "date": today(),
        "git_rev": git_rev,
        "settings": dataclasses.asdict(settings), "rotate_target": rotate_target,
        "rotate_max_deg": rotate_max_deg, "gt_align": gt_align, "pck_thresholds": PCK_THRESHOLDS.round(5).tolist(),
        "pck": pck.round(4).tolist(),
    }
    # how often the mirror check changed the answer (align.unmirror)
    summary["mirror_fixed_pairs"] = int(sum(bool(r.get("mirror_fixed")) for r in records))
    summary["mirrored_pairs"] = int(sum(r.get("orientation", 1.0) < MIRROR_THRESHOLD for r in records))
    if mirror_probe:
        summary["mirror_probe"] = {
            "detected_pairs": int(sum(bool(r.get("mirror_detected")) for r in records)),
            "restored_pairs": int(sum(bool(r.get("mirror_restored")) for r in records)),
            "mean_error_method_x100": float(np.mean([r.get("error_method_x100", np.nan) for r in records])),
            "mean_error_mirrored_x100": float(np.mean([r.get("error_mirrored_x100", np.nan) for r in records]))}
    snap_keys = sorted({k for r in records for k in r.get("snapshots", {})}, key=lambda k: (int(k.split("-")[0]), k))
    align_errs = [r["align_error_deg"] for r in records if "align_error_deg" in r]
    if align_errs:  # pairs whose chosen rotation is over 30 degrees from the ground-truth fit
        summary["align_wrong_pairs"] = int(sum(a > 30 for a in align_errs))
        summary["align_median_error_deg"] = float(np.median(align_errs))
        summary["median_align_seconds"] = float(np.median([r["timings"].get("align", np.nan) for r in records]))
    races = [r for r in records if "align_race" in r]
    if races:  # full mode: pairs whose close runner-up was run to the end, and how often it won
        summary["align_raced_pairs"] = len(races)
        summary["align_race_changed_pairs"] = int(sum(r.get("align_race_winner", 0) != 0 for r in races))
        if MODE_ALIASES.get(method, method) == "diffumatch" and settings.align_full != "fast":
            # whole runs: pairs whose kept run is not the race criterion's pick (the extremity overrule); the
            # pick is at distance 0 from itself, an overruling run at least align_race_mixing_apart from it
            summary["align_race_overruled_pairs"] = int(sum(
                r["align_race"][r["align_race_winner"]].get("apart", 0.0) > 0.0 for r in races))
    full_raced = [r for r in records if "align_full_race" in r]
    if full_raced:  # the full mode aligned by the fast mode: pairs whose close rivals got whole runs too
        summary["align_full_raced_pairs"] = len(full_raced)
        summary["align_full_race_changed_pairs"] = int(sum(r["align_full_race_winner"] != 0 for r in full_raced))
    pooled = [(r["align_pool"]["race_index"], r.get("align_race_winner", 0)) for r in records if "align_pool" in r]
    if pooled:  # align_full "pooled": how often the fast mode's rotation raced, and won
        summary["align_pool_raced_pairs"] = int(sum(k >= 0 for k, _ in pooled))
        summary["align_pool_won_pairs"] = int(sum(k >= 0 and w == k for k, w in pooled))
    polished = [r for r in records if "align_polish" in r]
    if polished:  # with alignment: polish runs per pair, and pairs whose kept rotation it changed
        summary["align_polish_runs_per_pair"] = float(np.mean([len(r["align_polish"]) - 1 for r in polished]))
        # the fast modes' alignment, also the full mode's with align_full "fast" (its records are the fast mode's)
        fast = MODE_ALIASES.get(method, method) != "diffumatch" or settings.align_full == "fast"
        if fast and all("polish_runs" in x for r in races for x in r["align_race"]):  # each candidate polished
            summary["align_runs_per_pair"] = float(np.mean(
                [sum(1 + x["polish_runs"] + len(x.get("draws", [])) for x in r["align_race"]) if "align_race" in r
                 else len(r["align_polish"])
                 for r in polished]))
        summary["align_polish_changed_pairs"] = int(sum(r["align_polish_kept"] != 0 for r in polished))
        if not fast:  # the full mode's first polish run is its unpolished final map
            summary["mean_error_before_polish_x100"] = float(np.mean(
                [r["align_polish"][0]["error_x100"] if "align_polish" in r else r["error_x100"] for r in records]))
    turn_checked = [r for r in records if "align_turn" in r]
    if turn_checked:  # pairs whose kept map was checked against its turned partner, and how often it gave way
        summary["align_turn_checked_pairs"] = len(turn_checked)
        summary["align_turned_pairs"] = int(sum(r["align_turn"]["turned"] for r in turn_checked))
    searched = [r for r in records if "align_search" in r]
    if searched:  # pairs whose kept rotation was searched, the search's runs, and how often it moved
        summary["align_searched_pairs"] = len(searched)
        summary["align_search_runs_per_pair"] = float(np.mean([len(r["align_search"]) for r in searched]))
        summary["align_search_moved_pairs"] = int(sum(r["align_search_kept"] >= 0 for r in searched))
    rivalled = [r["align_rival"] for r in records if "align_rival" in r]
    if rivalled:  # pairs whose kept map raced a searched rival, and how often the rival won
        summary["align_rival_pairs"] = len(rivalled)
        summary["align_rival_won_pairs"] = int(sum(r["won"] for r in rivalled))
        summary["align_rival_blind_pairs"] = int(sum(r.get("blind", False) for r in rivalled))
    leaned = [r["align_lean"] for r in records if "align_lean" in r]
    if leaned:  # pairs the lean pass checked, and on how many it kept the first map
        summary["align_lean_pairs"] = len(leaned)
        summary["align_lean_kept_pairs"] = int(sum(r["kept"] for r in leaned))
    proxied = [r["align_proxy"] for r in records if "align_proxy" in r]
    if proxied:  # the alignment ran on coarse copies: their sizes and what its stages did there
        summary["align_proxy_pairs"] = len(proxied)
        summary["align_proxy_median_verts"] = [float(np.median([p["verts"][i] for p in proxied])) for i in (0, 1)]
        summary["align_proxy_race_changed_pairs"] = int(sum(p["race_changed"] for p in proxied))
        summary["align_proxy_turned_pairs"] = int(sum(p["turned"] for p in proxied))
        summary["align_proxy_search_runs_per_pair"] = float(np.mean([p["search_runs"] for p in proxied]))
        summary["align_proxy_search_moved_pairs"] = int(sum(p["search_moved"] for p in proxied))
    if snap_keys:
        summary["snapshot_mean_error_x100"] = {k: float(np.mean([r["snapshots"][k] for r in records
                                                                 if k in r.get("snapshots", {})])) for k in snap_keys}
        summary["final_k128_mean_error_x100"] = float(np.mean([r["final_k128"] for r in records if "final_k128" in r]))
    write_json(os.path.join(out_dir, "summary.json"), summary)
    plot_pck(os.path.join(out_dir, "pck.png"), {f"{method} ({summary['mean_error_x100']:.2f})": pck},
             PCK_THRESHOLDS, f"{ds.name}: {len(records)} pairs")
    return summary
