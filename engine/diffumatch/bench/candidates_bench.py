"""How near the alignment's candidate rotations come to the truth, per candidate set (issue 7).

No matching runs: for each pair (its target rotated as ``bench --rotate-target`` rotates it) the
angle from the ground-truth rigid fit (:func:`~diffumatch.bench.run.ground_truth_rotation`) to
the nearest candidate of each set. Where the nearest is far off, the refits through each map and
the search have to make up the rest, and they turn a rotation by a few tens of degrees; the
table's 30 degrees is a yardstick, not that limit (rotated FAUST_r has plausible candidates
within it on 145 of 190 pairs, and its fast mode meets its bound).
"""
from __future__ import annotations

import os
import statistics

import numpy as np

from ..align import candidate_rotations, plausible_rotations, rotation_angle_deg, wide_rotations
from ..spectral import prepare_file
from .datasets import Dataset, make_pairs
from .report import append_row, git_revision, machine_description, today, write_json
from .run import ground_truth_rotation, random_rotation, rotated_copy

CANDIDATES_TABLE = ("align-candidates", "Alignment candidates: the nearest one to the ground-truth fit (issue 7)",
                    ["dataset", "protocol", "pairs", "candidate set", "candidates per pair (mean)",
                     "pairs with one within 30 deg", "median nearest angle (deg)", "date", "git", "machine", "command"])

# name -> the candidate rotations of (source, target), in the order of the table's rows
CANDIDATE_SET_FNS = {"plausible": plausible_rotations, "wide": wide_rotations, "all 24": candidate_rotations}
NEAR_DEG = 30.0


def run_candidates_bench(data_dir: str, rotate_target: int = 0, limit: int | None = None,
                         protocol: str | None = None, cache_dir: str | None = None, docs: str | None = "docs",
                         command: str = "", log=print) -> dict:
    """Per pair, the angle (degrees) from the ground-truth fit to each set's nearest candidate.

    Writes ``docs/bench/<set>__align-candidates-rotated.json`` (per-pair angles and counts) and one
    row per candidate set to BENCHMARKS.md, unless ``docs`` is None. Returns the summary.
    """
    ds = Dataset.from_folder(data_dir)
    protocol_name, pairs = make_pairs(ds, protocol)
    if limit:
        pairs = pairs[:limit]
    shapes, records = {}, []
    for index, (src, tgt) in enumerate(pairs):
        if src not in shapes:
            shapes[src] = prepare_file(ds.shapes[src], cache_dir=cache_dir)
        S = shapes[src]
        T = rotated_copy(ds.shapes[tgt], random_rotation(rotate_target, index), cache_dir)
        truth = ground_truth_rotation(S, T, ds.vts(src), ds.vts(tgt))
        rec = {"source": src, "target": tgt}
        for name, fn in CANDIDATE_SET_FNS.items():
            cands = fn(S, T)
            rec[name] = {"n": len(cands), "nearest_deg": round(min(rotation_angle_deg(R, truth) for R in cands), 2)}
        records.append(rec)
        log(f"{index + 1}/{len(pairs)} {src} -> {tgt}: "
            + ", ".join(f"{name} {rec[name]['nearest_deg']:.0f}" for name in CANDIDATE_SET_FNS))
    summary = {"dataset": ds.name, "protocol": protocol_name, "n_pairs": len(records), "limit": limit,
               "rotate_target": rotate_target, "machine": machine_description(), "date": today(),
               "git_rev": git_revision(os.path.dirname(os.path.abspath(__file__))), "command": command,
               "sets": {}, "pairs": records}
    for name in CANDIDATE_SET_FNS:
        angles = [r[name]["nearest_deg"] for r in records]
        summary["sets"][name] = {
            "mean_candidates": float(np.mean([r[name]["n"] for r in records])) if records else 0.0,
            "near_pairs": int(sum(a < NEAR_DEG for a in angles)),
            "median_nearest_deg": float(statistics.median(angles)) if angles else float("nan")}
    if docs:
        suffix = f"-limit{limit}" if limit else ""
        write_json(os.path.join(docs, "bench", f"{ds.name}__align-candidates-rotated{suffix}.json"), summary)
        for name, s in summary["sets"].items():
            append_row(os.path.join(docs, "BENCHMARKS.md"), CANDIDATES_TABLE, [
                ds.name, protocol_name, len(records), name, f"{s['mean_candidates']:.1f}",
                f"{s['near_pairs']} / {len(records)}", f"{s['median_nearest_deg']:.1f}", summary["date"],
                summary["git_rev"], summary["machine"], f"`{command}`"])
    return summary
