"""The ``diffumatch`` command: ``match``, ``bench``, ``profile``, ``demo-meshes``."""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from .bench.report import command_line


def _degrees_list(text: str) -> tuple:
    """'20,10' -> (20.0, 10.0): positive angles, for ``--align-search-deg``."""
    try:
        degrees = tuple(float(d) for d in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated angles in degrees, e.g. 20,10, not '{text}'")
    if not degrees or any(not 0.0 < d <= 180.0 for d in degrees):
        raise argparse.ArgumentTypeError(f"angles must lie in (0, 180] degrees, not '{text}'")
    return degrees


# the --align-* options, as settings names
ALIGN_OPTIONS = ("align_candidates", "align_full_candidates", "align_full_rival_weight", "align_full",
                 "align_full_refit", "align_full_extremity_margin", "align_full_race_gap",
                 "align_full_pool_deg", "align_race_ratio", "align_race_by", "align_fast_race_by",
                 "align_race_mixing_margin", "align_race_mixing_step", "align_race_mixing_apart",
                 "align_race_extremity_margin", "align_race_extremity_fit", "align_race_samples", "align_turn_margin",
                 "align_turn_coverage_gap", "align_extremity_hold_margin", "align_extremity_hold_fit",
                 "align_turn_each", "align_turn_samples", "align_search", "align_search_deg", "align_search_samples",
                 "align_search_each", "align_rival_weight", "align_rival_margin", "align_rival_fit",
                 "align_rival_blind_fit", "align_rival_blind_margin", "align_lean_gap", "align_lean_distortion",
                 "align_wide_margin",
                 "align_fast_race", "align_race_draws", "align_race_mask", "align_polish",
                 "align_polish_full", "align_polish_full_min_deg", "align_proxy")


def _settings(args):
    from .pipeline import MatchSettings

    s = MatchSettings(seed=args.seed, device=args.device)
    if getattr(args, "zoomout_step", None):
        s.zoomout_step = args.zoomout_step
    if getattr(args, "zoomout_samples", None) is not None:
        s.zoomout_samples = args.zoomout_samples
    if getattr(args, "lam", None) is not None:
        s.lam_laplacian = s.lam_resolvent = s.lam_diffmask = args.lam
    if getattr(args, "prior", None):
        s.prior_path = args.prior
    s.align = args.align
    s.mirror_check = not getattr(args, "no_mirror_check", False)
    for name in ALIGN_OPTIONS:  # each given --align-* option sets its same-named setting
        value = getattr(args, name, None)
        if value is not None:
            setattr(s, name, bool(value) if isinstance(getattr(s, name), bool) else value)
    if getattr(args, "mask_estimator", None):
        s.mask_estimator = args.mask_estimator
    for item in getattr(args, "zs", None) or []:
        set_zero_shot_option(s.zero_shot, item)
    return s


def _number_or_text(text: str):
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def _shard(text: str) -> tuple[int, int]:
    """'K/N' -> (K, N) with 0 <= K < N."""
    k, sep, n = text.partition("/")
    try:
        k, n = int(k), int(n)
    except ValueError:
        k, n = -1, 0
    if not sep or not 0 <= k < n:
        raise argparse.ArgumentTypeError(f"expected K/N with 0 <= K < N, not {text!r}")
    return k, n


def set_zero_shot_option(zs, item: str) -> None:
    """Apply ``KEY=VALUE`` to ZeroShotSettings (``net.KEY`` for the feature net); tuples are
    comma-separated. The value is converted to the type of the field's current value."""
    key, sep, value = item.partition("=")
    obj, name = (zs.net, key[4:]) if key.startswith("net.") else (zs, key)
    if not sep or not hasattr(obj, name) or name == "net":
        raise SystemExit(f"--zs {item!r}: expected KEY=VALUE with KEY a zero-shot setting")
    current = getattr(obj, name)
    if isinstance(current, tuple):
        parts = [p for p in value.split(",") if p]
        conv = tuple(type(current[0])(p) if current else _number_or_text(p) for p in parts)
    elif isinstance(current, bool):
        conv = value.lower() in ("1", "true", "yes")
    else:
        conv = type(current)(value)
    setattr(obj, name, conv)


def cmd_match(args) -> int:
    from tqdm import tqdm

    from .mesh import load_mesh
    from .pipeline import match, p2p_on_input_meshes
    from .spectral import prepare_shape

    t0 = time.perf_counter()
    shapes = []
    for path in (args.source, args.target):
        verts, faces = load_mesh(path)
        shapes.append((verts, prepare_shape(verts, faces, name=os.path.basename(path), cache_dir=args.cache)))
    (_, src), (tgt_verts, tgt) = shapes
    t_prep = time.perf_counter() - t0
    bar = tqdm(total=100, desc="matching", unit="%", disable=args.quiet)

    def progress(stage, frac):
        bar.set_postfix_str(stage)
        bar.update(int(round(frac * 100)) - bar.n)

    corr = match(src, tgt, args.mode, _settings(args), progress=progress)
    bar.close()
    p2p = p2p_on_input_meshes(corr, src, tgt, tgt_verts)
    np.savez(args.output, p2p=p2p.astype(np.int64), fmap=corr.fmap, fmap_init=corr.fmap_init,
             method=np.array(corr.method))
    total = time.perf_counter() - t0
    print(f"{corr.method}: {src.name} ({src.n_verts} verts) -> {tgt.name} ({tgt.n_verts} verts)")
    print(f"  wrote {args.output}: p2p {p2p.shape} (target -> source), fmap {corr.fmap.shape}")
    used = np.unique(p2p).size
    print(f"  source vertices hit: {used} ({100 * used / src.n_verts:.1f}%)")
    print(f"  time: prepare {t_prep:.2f}s, match {corr.timings['total']:.2f}s, total {total:.2f}s")
    if args.align != "none":
        from scipy.spatial.transform import Rotation

        rv = Rotation.from_matrix(corr.rotation).as_rotvec(degrees=True)
        print(f"  alignment: source rotated by {np.linalg.norm(rv):.1f} deg about {np.round(rv / max(np.linalg.norm(rv), 1e-9), 3)}")
    verdict = "orientation-preserving" if corr.orientation > 0 else "MIRRORED (orientation-reversing)"
    print(f"  orientation score {corr.orientation:+.2f}: {verdict}")
    if corr.mirror_fixed:
        print("  mirror check: the map was mirrored; it was replaced by its composition with the source's symmetry")
    return 0


def cmd_bench(args) -> int:
    from .bench.report import (append_accuracy_row, append_alignment_row, append_mirror_row, append_snapshot_row,
                               write_json)
    from .bench.run import run_benchmark

    ds_name = os.path.basename(os.path.abspath(args.data).rstrip("/"))
    # a variant of the method (rotated targets, another prior or an ablation) gets its own
    # row label and summary file: METHOD[-rotated[Ddeg]][-gtaligned][-mirrorprobe][@TAG], plus -limitN
    label = (args.method + ("-rotated" if args.rotate_target is not None else "")
             + (f"{args.rotate_max_deg:g}deg" if args.rotate_target is not None and args.rotate_max_deg else "")
             + ("-gtaligned" if args.gt_align else "") + ("-mirrorprobe" if args.mirror_probe else "")
             + (f"@{args.tag}" if args.tag else ""))
    suffix = (f"-limit{args.limit}" if args.limit else "") + (f"-shard{args.shard[0]}of{args.shard[1]}" if args.shard else "")
    out = args.out or os.path.join("bench_out", f"{ds_name}__{label}{suffix}")
    summary = run_benchmark(args.data, args.method, out, protocol=args.pairs, limit=args.limit,
                            settings=_settings(args), cache_dir=args.cache, resume=args.resume,
                            show_progress=not args.quiet, rotate_target=args.rotate_target,
                            snapshot_eval=args.snapshot_eval, gt_align=args.gt_align,
                            rotate_max_deg=args.rotate_max_deg,
                            mirror_probe=args.mirror_probe, shard=args.shard)
    summary["method"] = label
    summary["command"] = command_line()
    write_json(os.path.join(out, "summary.json"), summary)
    print(f"{summary['dataset']} {label} ({summary['protocol']}, {summary['n_pairs']} pairs): "
          f"mean error x100 = {summary['mean_error_x100']:.2f}, median {summary['median_seconds_per_pair']:.2f} s/pair")
    if args.docs:
        if not args.mirror_probe:  # a probe's error is that of deliberately mirrored maps: mirror table only
            append_accuracy_row(os.path.join(args.docs, "BENCHMARKS.md"), summary, summary["command"])
        if summary.get("snapshot_mean_error_x100"):
            append_snapshot_row(os.path.join(args.docs, "BENCHMARKS.md"), summary, summary["command"])
        if "align_wrong_pairs" in summary:
            append_alignment_row(os.path.join(args.docs, "BENCHMARKS.md"), summary, summary["command"])
        if summary.get("mirror_probe") or summary.get("mirror_fixed_pairs"):
            append_mirror_row(os.path.join(args.docs, "BENCHMARKS.md"), summary, summary["command"])
        write_json(os.path.join(args.docs, "bench", f"{summary['dataset']}__{label}{suffix}.json"), summary)
        print(f"  recorded in {os.path.join(args.docs, 'BENCHMARKS.md')}")
    return 0


def cmd_profile(args) -> int:
    from .bench.profile import profile_timings

    profile_timings(args.data, n_shapes=args.shapes, docs=args.docs, settings=_settings(args),
                    full_pairs=args.full_pairs)
    return 0


def cmd_prior_data(args) -> int:
    from .prior.data import build_dataset

    ranges = {}
    for item in args.phenotype or []:
        name, _, span = item.partition("=")
        lo, _, hi = span.partition(":")
        try:
            ranges[name] = (float(lo), float(hi or lo))
        except ValueError:
            raise SystemExit(f"--phenotype wants NAME=LO:HI (e.g. age=0.45:0.95), got '{item}'")
    stats = build_dataset(args.source, args.out, n_shapes=args.shapes, n_maps=args.maps, k=args.k,
                          seed=args.seed, data_root=args.data_root, progress=not args.quiet,
                          phenotype_ranges=ranges, pose_scale=args.pose_scale, per_species=args.per_species)
    print(f"wrote {args.out}: {stats['n_maps']} maps of {stats['k']}x{stats['k']} from {stats['n_shapes']} "
          f"{stats['source']} shapes ({stats['n_vertices']} vertices) in {stats['seconds']:.0f} s")
    return 0


def cmd_train_prior(args) -> int:
    from .prior.data import combined_stats, load_dataset
    from .prior.denoiser import DiTConfig
    from .prior.modelcard import write_model_card
    from .prior.train import TrainConfig, train
    from .prior.weights import save_weights

    cfg = TrainConfig(steps=args.steps, batch=args.batch, lr=args.lr, warmup=args.warmup, precond=args.precond,
                      seed=args.seed, dit=DiTConfig(width=args.width, depth=args.depth, heads=args.heads))
    maps = np.concatenate([load_dataset(path) for path in args.data])
    result = train(maps, args.out, cfg, progress=not args.quiet, device=args.device)
    data_stats = combined_stats(args.data)
    st = result["stats"]
    print(f"trained {st['n_parameters']} parameters for {st['steps']} steps in {st['seconds']:.0f} s: "
          f"final loss {st['final_train_loss']:.4f}, held-out {st['heldout_loss']:.4f}")
    command = command_line()
    if args.docs:  # resuming a finished run trains nothing and still records it
        from .bench.report import append_prior_training_row

        label = data_stats.get("source", "?") + (f"@{args.tag}" if args.tag else "")
        append_prior_training_row(os.path.join(args.docs, "BENCHMARKS.md"), data_stats, st, label, command)
    if args.export:
        sha = save_weights(result["ema"], args.export, cfg.precond, extra={"train_stats": st})
        write_model_card(args.export, st, data_stats, command=command, sha256=sha)
        print(f"exported EMA weights to {args.export} (sha256 {sha})")
    return 0


def cmd_prior_report(args) -> int:
    from .prior.data import load_dataset
    from .prior.report import prior_report
    from .prior.weights import load_prior

    model = load_prior(args.weights)
    stats = prior_report(model, load_dataset(args.data), args.out, label=os.path.basename(args.weights or "shipped prior"))
    print(json.dumps({k: v for k, v in stats.items() if k in ("real", "samples")}, indent=2))
    return 0


def cmd_bench_outputs(args) -> int:
    from .bench.outputs_bench import OUTPUT_PARTS, run_outputs_bench

    budgets = [int(b) for b in args.budgets.split(",") if b]
    parts = [p for p in args.parts.split(",") if p]
    unknown = sorted(set(parts) - set(OUTPUT_PARTS))
    if unknown:
        raise SystemExit(f"unknown --parts {', '.join(unknown)}; choose from {', '.join(OUTPUT_PARTS)}")
    if not args.data and {"recon", "precise"} & set(parts):
        print("note: recon and precise need --data (FAUST_r); skipped")
    run_outputs_bench(args.data or None, n_pairs=args.pairs, docs=args.docs or None, budgets=budgets,
                      cache_dir=args.cache, parts=parts)
    return 0


def cmd_bench_candidates(args) -> int:
    from .bench.candidates_bench import run_candidates_bench

    command = command_line()
    summary = run_candidates_bench(args.data, rotate_target=args.rotate_target, limit=args.limit,
                                   protocol=args.pairs, cache_dir=args.cache, docs=args.docs or None,
                                   command=command, log=(lambda *a: None) if args.quiet else print)
    for name, s in summary["sets"].items():
        print(f"{summary['dataset']} {name}: {s['mean_candidates']:.1f} candidates per pair, "
              f"{s['near_pairs']}/{summary['n_pairs']} pairs with one within 30 deg, "
              f"median nearest {s['median_nearest_deg']:.1f} deg")
    return 0


def cmd_demo_meshes(args) -> int:
    from .demo import write_demo_pair

    src, tgt = write_demo_pair(args.out_dir)
    print(src)
    print(tgt)
    return 0


def build_parser() -> argparse.ArgumentParser:
    from .align import POLISH_CRITERIA, RACE_CRITERIA
    from .distill import ESTIMATORS
    from .pipeline import ALIGN_MODES, FULL_ALIGNMENTS, MASK_KINDS, METHODS, MODE_ALIASES, MatchSettings
    from .prior.denoiser import DiTConfig
    from .prior.precond import PRECONDS
    from .prior.train import TrainConfig

    p = argparse.ArgumentParser(prog="diffumatch", description="Zero-shot dense shape correspondence.")
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp, align_default="none"):
        sp.add_argument("--seed", type=int, default=0, help="seed of the random feature extractor")
        sp.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
        sp.add_argument("--cache", default=None, help="cache folder (default $DIFFUMATCH_CACHE or ~/.cache/diffumatch)")
        sp.add_argument("--zoomout-step", type=int, default=None, help="ZoomOut basis increment")
        sp.add_argument("--zoomout-samples", type=int, default=None,
                        help="target vertices sampled for the intermediate ZoomOut point maps (0: all vertices)")
        sp.add_argument("--lam", type=float, default=None, help="mask weight lambda (overrides the method default)")
        sp.add_argument("--prior", default=None, help="the learned prior of the fast/full modes: a shipped one's name (people-animals, the default; people) or a .safetensors file; a prior-data .npz gives the diagnostic per-entry Gaussian prior fitted to its maps")
        sp.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
        sp.add_argument("--mask-estimator", default=None, choices=list(ESTIMATORS),
                        help="how the distilled M^2 becomes mask weights (fast/full modes)")
        sp.add_argument("--zs", action="append", default=[], metavar="KEY=VALUE",
                        help="full-mode (zero-shot) setting, e.g. iterations=100, losses=proper, net.width=64")
        sp.add_argument("--align", default=align_default, choices=list(ALIGN_MODES),
                        help=f"rigid pre-alignment of the source (default {align_default}): auto finds it from "
                             "scratch; refine only refines the orientation the meshes have (no 180-degree turns), "
                             "for meshes that already face roughly the same way")
        sp.add_argument("--align-full", default=None, choices=list(FULL_ALIGNMENTS),
                        help="full mode with --align auto: probes chooses the rotation by short runs of the "
                             "optimiser and races whole runs; fast takes the fast mode's alignment and runs the "
                             "optimiser once; pooled runs both, and the fast mode's rotation joins the probes' race "
                             "(default %s)" % MatchSettings.align_full)
        sp.add_argument("--align-full-pool-deg", type=float, default=None, metavar="D",
                        help="with --align-full pooled: the fast mode's rotation gets a whole run where it is over D "
                             "degrees from every rotation the probes race (default %g)"
                        % MatchSettings.align_full_pool_deg)
        sp.add_argument("--align-full-extremity-margin", type=float, default=None, metavar="M",
                        help="full mode with --align auto: the race of whole runs gives way to a run at least "
                             "--align-race-mixing-apart from its pick whose extremities land on source parts of "
                             "their shape better by more than M, its misfit below --align-race-extremity-fit "
                             "(default %g; 0: off)" % MatchSettings.align_full_extremity_margin)
        sp.add_argument("--align-full-race-gap", type=float, default=None, metavar="G",
                        help="with --align-full fast: a map of the fast mode's race at least --align-race-mixing-apart "
                             "from the kept one's that covers within G of it gets a whole run too, and the final maps "
                             "race (default %g; 0: off)" % MatchSettings.align_full_race_gap)
        sp.add_argument("--align-race-ratio", type=float, default=None, metavar="R",
                        help="full mode with --align auto: also run to the end the candidate rotation whose "
                             "probe map is within R of the best one's distortion (default %g; 0 turns it off)"
                             % MatchSettings.align_race_ratio)
        sp.add_argument("--align-fast-race", type=int, default=None, metavar="N",
                        help="fast modes with --align auto: the best N candidate rotations race by their maps "
                             "(default %d; 1 turns it off)" % MatchSettings.align_fast_race)
        sp.add_argument("--align-race-draws", type=int, default=None, metavar="N",
                        help="fast modes with --align auto: judge each raced rotation by the mean over its map and "
                             "those of N - 1 other random networks (default %d)" % MatchSettings.align_race_draws)
        sp.add_argument("--align-race-mask", default=None, choices=["", *MASK_KINDS],
                        help="fast modes with --align auto: the mask of the raced and polished maps; the winning "
                             "rotation then gets the method's own map (default: the method's own mask)")
        sp.add_argument("--align-polish", type=int, default=None, metavar="N",
                        help="fast modes with --align auto: refit each raced rotation through its own map up to "
                             "N times before the race (default %d; 0 turns it off)" % MatchSettings.align_polish)
        sp.add_argument("--align-polish-full", type=int, default=None, metavar="N",
                        help="full mode with --align auto: the same refits through its final map, each a whole "
                             "run (default %d; 0 turns it off)" % MatchSettings.align_polish_full)
        sp.add_argument("--align-polish-full-min-deg", type=float, default=None, metavar="DEG",
                        help="full mode: stop polishing when a refit turns the source by less than DEG "
                             "(default %g)" % MatchSettings.align_polish_full_min_deg)
        sp.add_argument("--align-race-by", default=None, choices=list(RACE_CRITERIA),
                        help="full mode: how the race judges the final maps (default %s)" % MatchSettings.align_race_by)
        sp.add_argument("--align-fast-race-by", default=None, choices=[*POLISH_CRITERIA, "mixing", "signatures"],
                        help="fast modes: how the race judges the polished maps, and the polish its runs "
                             "(mixing and signatures: the polish keeps its runs by coverage) "
                             "(default %s)" % MatchSettings.align_fast_race_by)
        sp.add_argument("--align-race-mixing-margin", type=float, default=None, metavar="M",
                        help="fast modes with --align auto: the race's pick gives way to a candidate whose map, "
                             "refined to the final size, mixes frequencies less by more than M (default %g; 0: off)"
                             % MatchSettings.align_race_mixing_margin)
        sp.add_argument("--align-race-mixing-step", type=int, default=None, metavar="N",
                        help="fast modes with a mixing margin: the ZoomOut step of the judge's refinement "
                             "(default %d)" % MatchSettings.align_race_mixing_step)
        sp.add_argument("--align-race-mixing-apart", type=float, default=None, metavar="D",
                        help="fast modes with a mixing margin: only a candidate whose map is at least D from the "
                             "pick's may overrule it (the mean distance between their images over the root of the "
                             "source's area; default %g)"
                             % MatchSettings.align_race_mixing_apart)
        sp.add_argument("--align-race-extremity-margin", type=float, default=None, metavar="M",
                        help="fast modes with --align auto: after the mixing check, the race's pick gives way to a "
                             "map at least --align-race-mixing-apart from it whose extremities land on source parts "
                             "of their shape better by more than M (align.map_extremity_misfit; default %g; 0: off)"
                             % MatchSettings.align_race_extremity_margin)
        sp.add_argument("--align-race-extremity-fit", type=float, default=None, metavar="F",
                        help="fast modes with an extremity margin: only a map whose extremity misfit is below F may "
                             "overrule the pick (default %g)" % MatchSettings.align_race_extremity_fit)
        sp.add_argument("--align-turn-margin", type=float, default=None, metavar="M",
                        help="fast modes with --align auto: each raced map (or the kept one, with --align-turn-each "
                             "0) gives way to its best covering partner "
                             "through a 180-degree turn of the source about one of its principal axes if that, "
                             "refined to the final size, mixes frequencies less by more than M (default %g; 0 "
                             "turns it off)" % MatchSettings.align_turn_margin)
        sp.add_argument("--align-turn-coverage-gap", type=float, default=None, metavar="G",
                        help="with the turn check: judge only a partner that covers at most G less of the source "
                             "than the kept map (default %g)" % MatchSettings.align_turn_coverage_gap)
        sp.add_argument("--align-extremity-hold-margin", type=float, default=None, metavar="M",
                        help="fast modes: the turn check and the mixing overrule do not trade a map whose extremity "
                             "misfit is below --align-extremity-hold-fit for one whose misfit is higher by more "
                             "than M (default %g; 0: off)" % MatchSettings.align_extremity_hold_margin)
        sp.add_argument("--align-extremity-hold-fit", type=float, default=None, metavar="F",
                        help="with an extremity hold margin: only a map whose misfit is below F is held (default "
                             "%g)" % MatchSettings.align_extremity_hold_fit)
        sp.add_argument("--align-turn-each", type=int, default=None, choices=[0, 1],
                        help="with the turn check and a race: 1 checks every raced map before the race is judged, "
                             "0 only the kept one (default %d)" % MatchSettings.align_turn_each)
        sp.add_argument("--align-turn-samples", type=int, default=None, metavar="N",
                        help="with the turn check: the partner's ZoomOuts run on N target samples (0: every vertex; "
                             "default %d)" % MatchSettings.align_turn_samples)
        sp.add_argument("--align-race-samples", type=int, default=None, metavar="N",
                        help="fast modes: the race's and polish's ZoomOuts run on N target samples (0: every vertex; "
                             "default %d)" % MatchSettings.align_race_samples)
        sp.add_argument("--align-candidates", default=None, choices=["plausible", "wide"],
                        help="fast modes with --align auto: the candidate rotations the cheap maps rank first: "
                             "plausible (principal axes of clearly different extent keep their order) or wide "
                             "(also the swap of the two shorter axes, and half-way turns where those are alike; "
                             "default %s)" % MatchSettings.align_candidates)
        sp.add_argument("--align-full-candidates", default=None, choices=["plausible", "wide"],
                        help="the full mode's fast-mode alignment: its --align-candidates (default %s)"
                             % MatchSettings.align_full_candidates)
        sp.add_argument("--align-full-refit", type=int, default=None, choices=[0, 1],
                        help="with --align-full fast, 1: the optimiser starts from the kept rotation refitted "
                             "rigidly through the fast mode's final map (default %d)" % MatchSettings.align_full_refit)
        sp.add_argument("--align-full-rival-weight", type=float, default=None, metavar="W",
                        help="the full mode's fast-mode alignment: its --align-rival-weight (default %g)"
                             % MatchSettings.align_full_rival_weight)
        sp.add_argument("--align-wide-margin", type=float, default=None, metavar="M",
                        help="with wide candidates, > 0: the wide set's racer is the race's pick only where it "
                             "beats the best plausible one by more than M; a closer pick goes to the plausible one "
                             "(default %g; 0: off)" % MatchSettings.align_wide_margin)
        sp.add_argument("--align-search", type=int, default=None, metavar="N",
                        help="fast modes with --align auto: after the race, at most N runs hill-climb the kept "
                             "rotation by turns about the target's axes, keeping the map that covers the most of "
                             "the source (default %d; 0: off)" % MatchSettings.align_search)
        sp.add_argument("--align-search-deg", type=_degrees_list, default=None, metavar="D1,D2,...",
                        help="the search's turns in degrees, largest first (default %s)"
                             % ",".join("%g" % d for d in MatchSettings.align_search_deg))
        sp.add_argument("--align-search-samples", type=int, default=None, metavar="N",
                        help="the search's ZoomOuts run on N target samples (0: every vertex; default %d)"
                             % MatchSettings.align_search_samples)
        sp.add_argument("--align-search-each", type=int, default=None, choices=[0, 1],
                        help="with the search and a race: 1 searches every raced rotation before the race is "
                             "judged, 0 only the kept one (default %d)" % MatchSettings.align_search_each)
        sp.add_argument("--align-rival-weight", type=float, default=None, metavar="W",
                        help="fast modes with the search, > 0: the kept map's best covering rival at least "
                             "--align-race-mixing-apart from it is searched too, and the two searched maps race by "
                             "coverage less W times their extremity misfit (default %g; 0: off)"
                             % MatchSettings.align_rival_weight)
        sp.add_argument("--align-rival-margin", type=float, default=None, metavar="M",
                        help="with a rival weight: the rival must win by more than M (default %g)"
                             % MatchSettings.align_rival_margin)
        sp.add_argument("--align-rival-fit", type=float, default=None, metavar="F",
                        help="with a rival weight: only a rival whose searched map's extremity misfit is below F may "
                             "win (default %g)" % MatchSettings.align_rival_fit)
        sp.add_argument("--align-rival-blind-fit", type=float, default=None, metavar="F",
                        help="with a rival weight: where both searched maps' extremity misfits are at least F, the "
                             "two race by coverage alone (default %g; 0: off)" % MatchSettings.align_rival_blind_fit)
        sp.add_argument("--align-rival-blind-margin", type=float, default=None, metavar="M",
                        help="there: the rival must cover more by more than M (default %g)"
                             % MatchSettings.align_rival_blind_margin)
        sp.add_argument("--align-lean-gap", type=float, default=None, metavar="G",
                        help="fast modes with --align auto, > 0: keep the best candidate's first map, with no race, "
                             "polish, turn check, search or rival, where it covers the source more than the map of "
                             "each of its 180-degree turns by more than G, lands the extremities better than each and "
                             "is not distorted (the lean pass; "
                             "default %g: off)" % MatchSettings.align_lean_gap)
        sp.add_argument("--align-lean-distortion", type=float, default=None, metavar="D",
                        help="with a lean gap: the first map's distortion must be below D (default %g)"
                             % MatchSettings.align_lean_distortion)
        sp.add_argument("--align-proxy", type=int, default=None, metavar="N",
                        help="fast modes with --align auto: run the alignment on coarse copies of at most N "
                             "vertices, then match the shapes once from its rotation (0: on the shapes; "
                             "default %d)" % MatchSettings.align_proxy)
        sp.add_argument("--no-mirror-check", action="store_true",
                        help="keep a mirrored (orientation-reversing) map as the method returns it")

    modes = sorted(set(METHODS) | set(MODE_ALIASES))
    m = sub.add_parser("match", help="match two mesh files")
    m.add_argument("source")
    m.add_argument("target")
    m.add_argument("-o", "--output", required=True, help="output .npz (p2p: target -> source, fmap)")
    m.add_argument("--mode", default="resolvent", choices=modes,
                   help="default resolvent: the most accurate quick mode measured (docs/BENCHMARKS.md)")
    common(m, align_default="auto")
    m.set_defaults(func=cmd_match)

    b = sub.add_parser("bench", help="benchmark a method on a dataset folder")
    b.add_argument("--data", required=True, help="folder in the shared-data layout (shapes/, correspondences/)")
    b.add_argument("--method", required=True, choices=list(METHODS))
    b.add_argument("--pairs", default=None, help="unordered | within-class | FILE of 'source target' lines")
    b.add_argument("--limit", type=int, default=None, help="first N pairs in protocol order")
    b.add_argument("--shard", type=_shard, default=None, metavar="K/N",
                   help="only the pairs whose protocol index is K mod N (N processes, each with its own --out; "
                        "concatenate their pairs.jsonl and run again with --resume for the whole summary)")
    b.add_argument("--out", default=None, help="output folder (pairs.jsonl, summary.json, pck.png)")
    b.add_argument("--docs", default="docs", help="folder of BENCHMARKS.md and bench/*.json ('' to skip)")
    b.add_argument("--resume", action="store_true", help="skip pairs already in OUT/pairs.jsonl")
    b.add_argument("--rotate-target", type=int, default=None, metavar="SEED",
                   help="rotate each target by a random rotation (uniform on SO(3)) before matching")
    b.add_argument("--rotate-max-deg", type=float, default=None, metavar="D",
                   help="with --rotate-target: turns of at most D degrees instead (random axis, angle uniform "
                        "in [0, D]): meshes that face roughly the same way, for --align refine")
    b.add_argument("--snapshot-eval", action="store_true",
                   help="diffumatch: also score the raw/masked maps at ZeroShotSettings.snapshots and k=128")
    b.add_argument("--gt-align", action="store_true",
                   help="diagnostic: rotate each source by the ground-truth rigid fit first (label -gtaligned); "
                        "--align refine starts from it instead, and with --rotate-target from the fit to the "
                        "target before it is rotated")
    b.add_argument("--mirror-probe", action="store_true",
                   help="test the mirror check: compose each map with the source's symmetry, then check it "
                        "(label -mirrorprobe)")
    b.add_argument("--tag", default=None, help="label of a variant (e.g. another prior): method@TAG in reports")
    common(b)
    b.set_defaults(func=cmd_bench)

    pr = sub.add_parser("profile", help="time shape preparation, ZoomOut and a match; record in BENCHMARKS.md")
    pr.add_argument("--data", required=True)
    pr.add_argument("--shapes", type=int, default=5)
    pr.add_argument("--full-pairs", type=int, default=0, help="also time the full mode on N pairs")
    pr.add_argument("--docs", default="docs")
    common(pr)
    pr.set_defaults(func=cmd_profile)

    pd = sub.add_parser("prior-data", help="build the training set of ground-truth |C| maps for the prior")
    pd.add_argument("--source", default="anny", choices=["anny", "faust-registrations", "quadrupeds"],
                    help="anny people, the FAUST registrations (research-only), or procedural four-legged animals")
    pd.add_argument("--out", required=True, help="output .npz")
    pd.add_argument("--shapes", type=int, default=500, help="generated shapes (anny, quadrupeds)")
    pd.add_argument("--per-species", type=int, default=10, help="quadrupeds: posed shapes of each random species")
    pd.add_argument("--maps", type=int, default=40000, help="total maps (template<->shape, then shape<->shape)")
    pd.add_argument("--k", type=int, default=30)
    pd.add_argument("--seed", type=int, default=0)
    pd.add_argument("--data-root", default=None, help="shared data folder (faust-registrations)")
    pd.add_argument("--phenotype", action="append", metavar="NAME=LO:HI",
                    help="anny: sample this phenotype parameter in [LO, HI] (repeatable; default: adults, moderate build)")
    pd.add_argument("--pose-scale", type=float, default=None,
                    help="multiply the joint-angle limits (default: anny 1.5, quadrupeds 1)")
    pd.add_argument("-q", "--quiet", action="store_true")
    pd.set_defaults(func=cmd_prior_data)

    tp = sub.add_parser("train-prior", help="train the |C| denoiser (EMA, checkpoints, loss log)")
    tp.add_argument("--data", required=True, nargs="+", help=".npz from prior-data (several: trained on together)")
    tp.add_argument("--out", required=True, help="run folder (checkpoint.pt, loss.csv); resumes if present")
    # defaults: TrainConfig's and DiTConfig's, the shipped prior's recipe (its model card)
    train_cfg, dit_cfg = TrainConfig(), DiTConfig()
    tp.add_argument("--steps", type=int, default=train_cfg.steps)
    tp.add_argument("--batch", type=int, default=train_cfg.batch)
    tp.add_argument("--lr", type=float, default=train_cfg.lr)
    tp.add_argument("--warmup", type=int, default=train_cfg.warmup)
    tp.add_argument("--precond", default=train_cfg.precond, choices=list(PRECONDS))
    tp.add_argument("--width", type=int, default=dit_cfg.width)
    tp.add_argument("--depth", type=int, default=dit_cfg.depth)
    tp.add_argument("--heads", type=int, default=dit_cfg.heads)
    tp.add_argument("--seed", type=int, default=train_cfg.seed)
    tp.add_argument("--device", default="cpu")
    tp.add_argument("--export", default=None, help="write EMA weights (.safetensors) + model card here")
    tp.add_argument("--docs", default=None, help="append the run to DOCS/BENCHMARKS.md's prior-training table")
    tp.add_argument("--tag", default=None, help="label of the data variant in that table (source@TAG)")
    tp.add_argument("-q", "--quiet", action="store_true")
    tp.set_defaults(func=cmd_train_prior)

    rp = sub.add_parser("prior-report", help="PNG checks of a prior: loss vs sigma, samples, statistics")
    rp.add_argument("--weights", default=None, help="safetensors (default: shipped)")
    rp.add_argument("--data", required=True)
    rp.add_argument("--out", required=True)
    rp.set_defaults(func=cmd_prior_report)

    bo = sub.add_parser("bench-outputs", help="correspondence outputs: ARAP reconstruction, seams, timings")
    bo.add_argument("--data", default=None, help="FAUST_r folder (reconstruction with ground truth; '' to skip)")
    bo.add_argument("--pairs", type=int, default=5, help="first N pairs of the dataset protocol")
    bo.add_argument("--docs", default="docs", help="folder of BENCHMARKS.md, bench/*.json and images/ ('' to skip)")
    bo.add_argument("--budgets", default="10000,5000", help="proxy vertex budgets of the 200k-vertex run")
    bo.add_argument("--cache", default=None, help="cache folder (default $DIFFUMATCH_CACHE or ~/.cache/diffumatch)")
    bo.add_argument("--parts", default="recon,precise,seams,timings,large",
                    help="comma-separated parts to run: recon, precise, seams, timings, large")
    bo.set_defaults(func=cmd_bench_outputs)

    bc = sub.add_parser("bench-candidates", help="alignment: how near each candidate set comes to the "
                                                 "ground-truth rotation (no matching); record in BENCHMARKS.md")
    bc.add_argument("--data", required=True, help="folder in the shared-data layout (with correspondences/)")
    bc.add_argument("--rotate-target", type=int, default=0, metavar="SEED",
                    help="the targets' random rotations, as bench --rotate-target SEED (default 0)")
    bc.add_argument("--pairs", default=None, help="unordered | within-class | FILE of 'source target' lines")
    bc.add_argument("--limit", type=int, default=None, help="first N pairs in protocol order")
    bc.add_argument("--docs", default="docs", help="folder of BENCHMARKS.md and bench/*.json ('' to skip)")
    bc.add_argument("--cache", default=None, help="cache folder (default $DIFFUMATCH_CACHE or ~/.cache/diffumatch)")
    bc.add_argument("-q", "--quiet", action="store_true", help="no per-pair lines")
    bc.set_defaults(func=cmd_bench_candidates)

    d = sub.add_parser("demo-meshes", help="write the generated, licence-free demo pair as OFF files")
    d.add_argument("out_dir")
    d.set_defaults(func=cmd_demo_meshes)
    return p


def main(argv=None) -> int:
    from .mesh import MeshError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (MeshError, FileNotFoundError, KeyError, ValueError) as exc:
        print(f"diffumatch: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
