"""``match()``: the one entry point from two prepared shapes to a correspondence.

Methods (also the ``bench`` method names):

* ``spatial-nearest``: nearest vertex in 3D after centring / unit-area scaling
  (a harness sanity check, see the data README).
* ``ini-zoomout-laplacian`` / ``ini-zoomout-resolvent``: the paper's axiomatic
  rows: a randomly initialised DiffusionNet on XYZ gives descriptors, a 30x30
  mask-regularised solve gives the initial map, ZoomOut refines it to 150.
* ``ini-zoomout-diffmask`` (mode ``fast``): the same, with the mask distilled from
  the spectral prior on the raw (unregularised) map, "Ini + Zoomout (our mask)".
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
import torch

from . import fmaps
from .diffusionnet import FeatureNetSettings, xyz_features
from .spectral import PreparedShape, coarse_copy


class Cancelled(RuntimeError):
    """Raised inside ``match`` when the cancel callback asks to stop."""


ProgressFn = Callable[[str, float], None]


def _zero_shot_defaults():
    from .zeroshot import ZeroShotSettings

    return ZeroShotSettings()


@dataclass
class MatchSettings:
    """Knobs of the spectral pipelines (defaults follow the paper unless noted)."""

    k_init: int = 30           # size of the solved map
    k_final: int = 150         # ZoomOut target size
    zoomout_step: int = 5      # basis increment per ZoomOut iteration (see docs/BENCHMARKS.md)
    zoomout_samples: int = 0   # >0: intermediate ZoomOut point maps on this many target samples (fmaps.zoomout)
    lam_laplacian: float = 1e-3
    lam_resolvent: float = 1.0     # reference 100; tuned on FAUST training pairs (docs/BENCHMARKS.md)
    resolvent_gamma: float = 0.5
    lam_diffmask: float = 0.3      # paper: 1; with reference-sqrt 0.3 / 1 / 2 give 5.53 / 6.08 / 6.65 (FAUST dev)
    mask_sigma: float = 1.0        # distillation noise level s
    mask_samples: int = 100        # N noisy copies per distillation
    mask_estimator: str = "reference-sqrt"  # how M^2 becomes weights (distill.py; measured in BENCHMARKS.md)
    prior_path: str | None = None  # safetensors of the denoiser (None: the shipped weights)
    zero_shot: "ZeroShotSettings" = field(default_factory=lambda: _zero_shot_defaults())
    align: str = "none"            # "auto": estimate a rigid source rotation first (align.py); "refine": keep the
    # source's orientation as given (or the caller's source_rotation) and only refine it: the polish refits and
    # the search's small turns, no principal-axis candidates and no 180-degree turn checks (ALIGN_MODES)
    align_full: str = "fast"       # full mode with align "auto": "probes" chooses the rotation by probe runs of the
    # optimiser and races whole runs; "fast" takes the whole alignment of the fast mode (learned mask) and runs the
    # optimiser once from its rotation (_align_by_fast_mode; FULL_ALIGNMENTS); "pooled" runs both: the probes, then
    # the fast mode's alignment, whose rotation joins the probes' race of whole runs where it is over
    # align_full_pool_deg from every rotation raced (_pool_fast_rotation). "fast", the default, with the fast modes'
    # wide candidates and rival: rotated SCAPE_a / TOSCA_r / FAUST_r, first 40, 4.54 / 3.31 / 1.69 against 5.53 /
    # 3.02 / 1.60 pooled, at 1.6x the time of a match without alignment against 3.1x (quiet FAUST_r timing;
    # docs/BENCHMARKS.md, "The full mode's default alignment: the fast mode's")
    align_full_pool_deg: float = 30.0  # with align_full "pooled": how far the fast mode's rotation must be from each
    # of the probes' raced rotations to get a whole run of its own
    align_full_extremity_margin: float = 0.02  # full mode, > 0: the race of whole runs keeps its pick by
    # align_race_by unless a run at least align_race_mixing_apart from it lands the extremities on their like better
    # by more than this, its misfit below align_race_extremity_fit (_overrule_whole_run); 0: off. On people a
    # front/back swap of a whole run can cover as much as the right one (SCAPE_a mesh052 -> mesh059: 0.7206 swapped
    # against 0.7195), but its extremities land on the wrong side (0.1141 against 0.0456); rotated SCAPE_a, first
    # 40: 5.53 against 7.43, TOSCA_r and FAUST_r unchanged (docs/BENCHMARKS.md, "SCAPE_a pooled, and the ...")
    align_full_race_gap: float = 0.01  # with align_full "fast", > 0: a map of the fast mode's race at least
    # align_race_mixing_apart from the kept one's that covers the source within this much of it gets a whole run
    # too, and the final maps race by align_race_by (_fast_rivals); 0: one run
    align_candidates: str = "wide"  # fast modes: the candidate rotations the cheap maps rank first
    # (align.estimate_rotation, align.CANDIDATE_SETS): "plausible" (principal axes of clearly different extent keep
    # their order) or "wide" (also the swap of the two shorter axes, and half-way turns where those are alike;
    # align.wide_rotations). "wide", with the rival and the wide margin, the default: rotated, all pairs, SCAPE_a /
    # FAUST_r / TOSCA_r 5.98 / 2.27 / 3.51 against 7.63 / 2.28 / 3.81 for the plausible set with neither
    # (docs/BENCHMARKS.md, "Holding a near tie for the plausible candidates")
    align_full_refit: bool = False  # with align_full "fast": the optimiser starts from the kept rotation refitted
    # through the fast mode's final map (align.robust_rotation), not from the rotation itself. The fast alignment's
    # search turns the source to where the random network's map covers most, a median 20 degrees from the
    # landmarks' rigid fit on rotated SCAPE_a, and the full mode is sensitive to such a tilt. Rotated, first 40:
    # FAUST_r 1.56 against 1.69, TOSCA_r 3.23 against 3.31, SCAPE_a 4.61 against 4.54 (a right map's fit can be
    # farther off); measured at the end of a session and not yet the default (docs/BENCHMARKS.md, "Refitting the
    # fast alignment's rotation through its final map")
    align_full_candidates: str = "wide"  # the full mode's fast-mode alignment (align_full "fast", "pooled"),
    # and its cheap score without probes: its align_candidates, the fast modes' own by default; apart, because the
    # full mode's rows before 2026-12-25 were measured with the plausible set (pass "plausible" to repeat them)
    align_full_rival_weight: float = 3.0  # the same for its align_rival_weight (those rows: 0, no rival)
    align_probe_steps: int = 10    # full mode: choose the rotation by short runs of this many steps (0: cheap score)
    align_race_ratio: float = 2.0  # full mode: also run to the end the candidate whose probe came this close (0: off);
    # 2 rather than 1.5: rotated FAUST_r, first 40, 2.57 against 3.81 (docs/BENCHMARKS.md, alignment)
    align_race_by: str = "coverage"  # full mode: how the race judges the final maps (align.race_runners_up)
    align_fast_race_by: str = "coverage"  # fast modes: how the race judges the polished maps, and the polish its runs;
    # "rigidity" helps on people and loses on TOSCA_r's cats (docs/BENCHMARKS.md, "Polishing every candidate");
    # "signatures" keeps clean swaps over rough right maps (docs/BENCHMARKS.md, "Judging the race by wave-kernel ...")
    align_fast_race: int = 3       # fast modes: the best this many refined candidates race (1: off)
    align_wide_margin: float = 0.01  # fast modes with align_candidates "wide", > 0: the wide set's racer is the
    # race's pick only where it beats the best plausible one by more than this (by align_fast_race_by); a closer
    # pick goes to the plausible one, and the wide one may still win as its rival (_hold_plausible); 0: off
    align_race_k: int = 60         # fast modes: the race compares maps refined to this size
    align_race_samples: int = 0    # fast modes: the race's and polish's ZoomOuts run on this many target samples
    # (0: every vertex); their final point maps, which the judges and refits read, still cover every vertex
    align_race_draws: int = 1      # fast modes: judge each raced candidate by the mean over its polished map and
    # the maps of networks of this many - 1 further seeds from its polished rotation (_race_fast)
    align_race_mixing_margin: float = 0.01  # fast modes, > 0: the race's pick gives way to a candidate whose map,
    # refined to k_final, mixes frequencies less by more than this (align.map_frequency_mixing); 0: off; on with
    # the turn check of every raced map (docs/BENCHMARKS.md, "The turned partner of every raced map")
    align_race_mixing_step: int = 20  # the mixing judge's ZoomOut step (align.map_frequency_mixing); 10 kept
    # all 120 first-40 picks of step 5 at half its cost (docs/BENCHMARKS.md, "Only a swap may overrule the race"),
    # 20 every pick of 10 in the scratch study of "The turned partner of every raced map"
    align_race_mixing_apart: float = 0.15  # with the margin: only a map this far from the pick's may overrule it
    # (align.maps_apart): a swap is 0.19-0.59 away, FAUST_r 081 -> 098's tilted maps 0.096 (learned), 0.113 (resolvent)
    align_race_extremity_margin: float = 0.02  # fast modes, > 0: after the mixing check, the pick gives way to a
    # map at least align_race_mixing_apart from it whose extremity misfit (align.map_extremity_misfit) is lower by
    # more than this; 0: off
    align_race_extremity_fit: float = 0.08  # with that margin: only a map whose misfit is below this may overrule:
    # right raced maps of people have a median of 0.06-0.07, failed ones 0.17-0.31, a TOSCA_r cat's maps 0.19 and
    # more (docs/BENCHMARKS.md, "Judging the race by the shape of the extremities")
    align_turn_margin: float = 0.01  # fast modes, > 0: a raced (or the kept) map gives way to its best covering
    # 180-degree turned partner if that, refined to k_final, mixes frequencies less by more than this (_turn_check);
    # 0: off; rotated, learned mask, kept map only: FAUST_r 3.06 against 4.53 (190), SCAPE_a 8.50 against 9.90 (40);
    # every raced map: FAUST_r 2.88 (190), SCAPE_a 7.84 (40)
    align_turn_each: bool = True   # with a race: the turn check on every raced map before the race is judged,
    # not only on the kept one (_turn_race)
    align_turn_coverage_gap: float = 0.05  # the turn check judges only a partner that covers at most this much
    # less of the source than the kept map: every partner that won covered within 0.025 (_turn_check)
    align_turn_samples: int = 2000  # the partner's ZoomOuts run on this many target samples (0: every vertex)
    align_extremity_hold_margin: float = 0.05  # fast modes, > 0: the mixing judge (the turn check and the mixing
    # overrule) does not trade a map whose extremity misfit is below align_extremity_hold_fit for one whose misfit
    # is higher by more than this (_extremity_holds); 0: off. Rotated, all pairs: SCAPE_a 7.63 against 8.11, FAUST_r
    # 2.28 and TOSCA_r 3.81 unchanged (docs/BENCHMARKS.md, "The extremity hold on all pairs")
    align_extremity_hold_fit: float = 0.15  # with that margin: right raced maps of people have misfits of 0.06-0.07
    # (median), failed ones 0.17-0.31, a TOSCA_r cat's 0.19 and more; SCAPE_a mesh054 -> mesh056's right one 0.100
    align_race_mask: str = ""      # fast modes: the mask of the race's and polish's maps ("": the method's own);
    # the winning rotation then gets the method's own map (_race_fast)
    align_polish: int = 3          # fast modes: rigid refits of each race candidate through its own map (0: off);
    # 3 rather than 2, rotated, learned mask: FAUST_r 4.53 against 4.77 (190), TOSCA_r 5.72 against 6.00 (40)
    align_polish_min_deg: float = 3.0  # stop polishing when a refit turns the source by less
    align_search: int = 24         # fast modes: at most this many runs hill-climb the kept rotation by coverage
    # (align.search_rotation; 0: off); rotated, learned mask: FAUST_r 2.48 against 2.88 (190), SCAPE_a 7.25
    # against 7.84 (40) (docs/BENCHMARKS.md, "Searching the kept rotation by coverage")
    align_search_deg: tuple = (20.0, 10.0)  # the search's turns, largest first
    align_search_samples: int = 1000  # the search's ZoomOuts run on this many target samples (0: every vertex);
    # 1000 rather than 2000, rotated, learned mask: FAUST_r 2.47 against 2.48 (190) at 12.62 s a match against
    # 16.75 s, TOSCA_r 4.46 against 4.48 (182), SCAPE_a 7.23 against 7.25 (40)
    align_search_each: bool = False  # with a race: search every raced run's rotation before the race is judged,
    # not only the kept one's (_race_fast)
    align_rival_weight: float = 3.0  # fast modes with the search, > 0: the kept map's rival (the best covering of
    # the raced maps and the kept map's turned partner at least align_race_mixing_apart from it) is searched too, and
    # the two searched maps race by coverage less this many times their extremity misfit (_race_rival); 0: off
    align_rival_margin: float = 0.01  # with that weight: the rival must win by more than this
    align_rival_fit: float = 0.08  # with that weight: only a rival whose searched map's misfit is below this may win
    # (searched right maps of people: 0.06-0.08; on rotated SCAPE_a mesh055 -> mesh066 a swap at 0.150 beat a right
    # map at 0.208)
    align_rival_blind_fit: float = 0.2  # with that weight: where both searched maps' misfits are at least this, the
    # misfit tells nothing (quadrupeds' legs and tails: 0.09-3.3 for right and swapped maps alike) and the two race by
    # coverage alone; 0: off
    align_rival_blind_margin: float = 0.03  # there: the rival must cover more by more than this (rotated, all pairs:
    # at 0.01 resolvent TOSCA_r cat6 -> cat4 would keep a failed rival, 0.020 ahead; people's blind rivals, at most
    # 0.0005 ahead, are swaps)
    align_lean_gap: float = 0.0    # fast modes with align "auto", > 0: the lean pass (_lean_check). The best
    # candidate's first map is kept as it is, with no race, polish, turn check, search or rival, where it covers the
    # source more than the map of each of its three 180-degree turns by more than this, lands the extremities better
    # than each of them and its distortion is below align_lean_distortion; elsewhere the whole alignment runs. 0: off
    # (the whole alignment always), the default: fitted to the first 40 rotated pairs of each set, it kept 5 failed
    # first maps on rotated SCAPE_a pairs 41-164 (6.39 on the first 164 against 5.98 for the defaults on all 190)
    align_lean_distortion: float = 0.10  # with that gap: the first map's distortion must be below this; 0.10 rather
    # than 0.15: rotated SCAPE_a first 24 / TOSCA_r first 40, 3.51 / 3.37 against 3.71 / 3.49 (the defaults 3.27 /
    # 3.32; docs/BENCHMARKS.md, "The lean pass")
    align_proxy: int = 0           # fast modes, > 0: the alignment (candidates, race, polish, turn checks, search)
    # runs on coarse copies of at most this many vertices (spectral.coarse_copy), and the shapes themselves get
    # one map, from the rotation it found (_align_on_proxies); 0: on the shapes themselves
    align_polish_full: int = 2     # full mode: the same refits through its final map, each a whole run (0: off);
    # with the race at 2, rotated: FAUST_r 1.62 (first 40), SCAPE_a 7.28 (40), TOSCA_r 2.91 (30)
    align_polish_full_min_deg: float = 10.0  # full mode's stop: turns of 3-8 degrees left its error within 0.1
    mirror_check: bool = True      # replace a clearly mirrored map by its composition with the source's symmetry
    net: FeatureNetSettings = field(default_factory=FeatureNetSettings)
    seed: int = 0
    device: str = "cpu"


@dataclass
class Correspondence:
    """A dense map between two prepared shapes (indices are clean-mesh vertices).

    Attributes:
        p2p: (n_T,) int64 target vertex -> source vertex.
        fmap: (k, k) float32 final functional map (source -> target coefficients), or empty.
        fmap_init: (k_init, k_init) map before refinement, or empty.
        method: name of the method that produced it.
        timings: seconds per stage (full mode: also ``optimise_steps``, the number of steps run).
        rotation: (3, 3) rotation applied to the source's XYZ features (identity unless aligned).
        orientation: orientation score of the map (> 0 preserving, < 0 mirrored; align.py).
        mirror_fixed: the method's map was mirrored and was replaced by its composition with
            the source's symmetry (``MatchSettings.mirror_check``, align.unmirror).
        snapshots: full mode only, for analysis: step -> {"raw", "masked"} (k, k) maps of the
            descriptors after that many optimisation steps (ZeroShotSettings.snapshots + last).
        align_race: with alignment only, if runner-up orientations were raced
            (align.race_runners_up; full mode: whole runs, fast modes: maps refined to
            ``MatchSettings.align_race_k``, each after its own polish): per run, the first's
            first, a dict with its map ``p2p`` (n_T,), its ``distortion``, ``orientation``,
            ``coverage``, ``rigidity``, ``signatures``, ``extremity`` and, when judged, ``mixing``
            (align.map_judges) and ``apart``
            (align.maps_apart from the race's pick before the mixing check), ``turned`` (with the
            turn check of every raced map: whether its map, and the judges above, are its turned
            partner's; :func:`_turn_race`), ``polish_runs``, the runs
            its polish added, and ``draws`` (fast modes), the race judge's values of the maps
            of its other networks (``MatchSettings.align_race_draws``); align_race_winner:
            the index of the run kept.
        align_polish: with alignment and a polish (fast modes: ``MatchSettings.align_polish``, full
            mode: ``align_polish_full``): per polish run of the kept orientation (its first run's
            first; see align.polish_rotation) its map ``p2p`` (n_T,; fast modes: refined to the
            race's size), the map's ``coverage``, ``rigidity`` and ``turn_deg``, the turn of the
            refit made from it; align_polish_kept: the index of the run kept.
        align_turn: fast modes with alignment, a race or a polish, and
            ``MatchSettings.align_turn_margin`` > 0 (see :func:`_turn_check`, which
            :func:`_race_fast` runs): the check of the kept run's map (with a race and
            ``MatchSettings.align_turn_each``, the one its run got before the race was judged):
            that map's best covering turned partner, its ``axis``, the source's ``turn`` (3, 3),
            ``p2p`` (n_T,; at the race's size), ``fmap`` and ``fmap_init``, ``coverage`` and
            ``mixing``, the checked map's ``kept_coverage`` and
            ``kept_mixing`` (both mixings NaN when the partner covered too little to be judged),
            and whether the partner replaced it (``turned``).
        align_search: fast modes with alignment and ``MatchSettings.align_search`` > 0 (see
            :func:`_search`): per search run its map ``p2p`` (n_T,; at the race's size), its
            ``coverage`` and ``degrees``; align_search_kept: the index of the run kept (-1: the
            search kept the map it started from).
        align_rival: fast modes with alignment, the search and ``MatchSettings.align_rival_weight``
            > 0, where the kept map had a rival (see :func:`_race_rival`): where it came from
            (``from``: ``"race K"`` or ``"turned partner"``), its searched map ``p2p`` (n_T,; at the
            race's size), its ``coverage`` and ``extremity`` misfit, the kept searched map's
            ``kept_coverage`` and ``kept_extremity``, its ``search_runs`` and whether it ``won``
            (``align_search`` stays the kept map's search).
        align_lean: fast modes with ``MatchSettings.align_lean_gap`` > 0 and alignment "auto" (see
            :func:`_lean_check`): the best candidate's first map's ``coverage``, ``distortion`` and
            ``extremity`` misfit, the ``turned_coverage`` and ``turned_extremity`` of the maps from its
            three 180-degree turns (empty where not needed), and whether that map was ``kept`` (then the
            race, polish, turn checks, search and rival did not run).
        align_proxy: with ``MatchSettings.align_proxy`` (:func:`_align_on_proxies`): the coarse
            copies' ``verts`` (source, target), the coarse alignment's ``race_runs``,
            ``polish_runs`` and ``search_runs`` and whether its race, turn check and search
            changed the rotation (``race_changed``, ``turned``, ``search_moved``). The other
            ``align_*`` records stay empty: their maps live on the copies.

        In the full mode aligned by the fast mode (``MatchSettings.align_full`` "fast") the
        ``align_*`` records are the fast mode's alignment's (:func:`_align_by_fast_mode`): their
        maps are the fast mode's, and the optimiser ran from the rotation it kept.
        align_full_race: there, where close rivals of the fast mode's race got whole runs too
        (:func:`_fast_rivals`), per run (the kept rotation's first) the final map's judges and
        ``p2p`` as in ``align_race``; align_full_race_winner: the index of the run kept.
        align_pool: with ``MatchSettings.align_full`` "pooled" (:func:`_pool_fast_rotation`): the
        fast mode's ``rotation`` (3, 3), its angle ``degrees`` to the nearest rotation the probes
        raced, and ``race_index``, its run's index in ``align_race`` (-1: it was that close and
        got no run). The other ``align_*`` records are the probes'.
    """

    p2p: np.ndarray
    fmap: np.ndarray
    fmap_init: np.ndarray
    method: str
    timings: dict = field(default_factory=dict)
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    orientation: float = float("nan")
    mirror_fixed: bool = False
    snapshots: dict = field(default_factory=dict)
    align_race: list = field(default_factory=list)
    align_race_winner: int = 0
    align_polish: list = field(default_factory=list)
    align_polish_kept: int = 0
    align_turn: dict = field(default_factory=dict)
    align_search: list = field(default_factory=list)
    align_search_kept: int = -1
    align_rival: dict = field(default_factory=dict)
    align_proxy: dict = field(default_factory=dict)
    align_lean: dict = field(default_factory=dict)
    align_full_race: list = field(default_factory=list)
    align_full_race_winner: int = 0
    align_pool: dict = field(default_factory=dict)


def shape_coefficients(net, shape: PreparedShape, k: int, device, rotation: np.ndarray | None = None) -> torch.Tensor:
    """(k, d) spectral coefficients of a (frozen) feature net's descriptors on XYZ, the XYZ
    first rotated by ``rotation`` (3, 3) if given. No gradient."""
    ops = shape.torch_ops(device)
    with torch.no_grad():
        feats = net(xyz_features(shape, device, rotation), ops)
    return fmaps.spectral_coefficients(ops["evecs"][:, :k], ops["mass"], feats)


def check_cancel(should_cancel) -> None:
    """Raise :class:`Cancelled` if ``should_cancel`` (optional callable) returns True."""
    if should_cancel is not None and should_cancel():
        raise Cancelled("matching was cancelled")


def spatial_nearest(source: PreparedShape, target: PreparedShape) -> np.ndarray:
    """(n_T,) nearest source vertex in 3D for each target vertex (normalised coordinates)."""
    from scipy.spatial import cKDTree

    return cKDTree(source.verts).query(target.verts, workers=-1)[1].astype(np.int64)


def _axiomatic_mask(kind: str, source: PreparedShape, target: PreparedShape, s: MatchSettings, device):
    k = s.k_init
    ev_s = torch.as_tensor(source.evals[:k], dtype=torch.float32, device=device)
    ev_t = torch.as_tensor(target.evals[:k], dtype=torch.float32, device=device)
    if kind == "laplacian":
        return fmaps.laplacian_mask(ev_s, ev_t), s.lam_laplacian
    if kind == "resolvent":
        return fmaps.resolvent_mask(ev_s, ev_t, s.resolvent_gamma), s.lam_resolvent
    raise ValueError(kind)


def _feature_net(settings: MatchSettings):
    """The fast modes' random-weight DiffusionNet (its weights fixed by ``settings.seed``), frozen."""
    return settings.net.build(settings.seed).to(settings.device).eval()


def target_descriptor_coefficients(target: PreparedShape, settings: MatchSettings) -> torch.Tensor:
    """The target's (k_init, d) half of :func:`descriptor_coefficients`, alone."""
    return shape_coefficients(_feature_net(settings), target, settings.k_init, settings.device)


def descriptor_coefficients(source: PreparedShape, target: PreparedShape, settings: MatchSettings,
                            source_rotation: np.ndarray | None = None,
                            target_coefficients: torch.Tensor | None = None):
    """Random-weight DiffusionNet on XYZ -> spectral coefficients (k_init, d) on both shapes.

    ``target_coefficients``: the target's, if an earlier call with the same settings computed
    them (:func:`target_descriptor_coefficients`; they do not depend on the source's rotation)."""
    s, dev = settings, settings.device
    net = _feature_net(s)
    if target_coefficients is None:
        target_coefficients = shape_coefficients(net, target, s.k_init, dev)
    return [shape_coefficients(net, source, s.k_init, dev, source_rotation), target_coefficients]


def refine_map(C: torch.Tensor, source: PreparedShape, target: PreparedShape, settings: MatchSettings,
               progress: Callable[[int, int], None] | None = None, k_end: int | None = None,
               final_p2p: bool = True):
    """ZoomOut of a (k, k) map to ``k_end`` (default ``settings.k_final``) with the settings' step
    and target sampling. Returns (C_end (k_end, k_end), p2p (n_T,) target -> source tensors;
    None with ``final_p2p=False``, which skips the last point map)."""
    dev = settings.device
    ops_s, ops_t = source.torch_ops(dev), target.torch_ops(dev)
    samples = None
    if settings.zoomout_samples > 0 and settings.zoomout_samples < target.n_verts:
        idx, w = target.quadrature_samples(settings.zoomout_samples)
        samples = (torch.as_tensor(idx, device=dev), torch.as_tensor(w, dtype=ops_t["mass"].dtype, device=dev))
    return fmaps.zoomout(C, ops_s["evecs"], ops_t["evecs"], ops_t["mass"], k_end or settings.k_final,
                         settings.zoomout_step, progress=progress, final_p2p=final_p2p, samples=samples)


def initial_map(mask_kind: str, A_s: torch.Tensor, A_t: torch.Tensor, source: PreparedShape,
                target: PreparedShape, settings: MatchSettings, prior=None) -> torch.Tensor:
    """The (k_init, k_init) mask-regularised map from descriptor coefficients.

    mask_kind: 'laplacian' | 'resolvent' (axiomatic masks from the eigenvalues) or
    'diffmask' (mask distilled by the prior from |C_raw|, C_raw the alpha = 0 solution).
    """
    if mask_kind == "diffmask":
        from .distill import distill_mask

        C_raw = fmaps.solve_masked_fmap(A_s, A_t)
        gen = torch.Generator(device=A_s.device).manual_seed(settings.seed)
        mask = distill_mask(prior, C_raw.abs(), settings.mask_sigma, settings.mask_samples, generator=gen,
                            estimator=settings.mask_estimator)
        return fmaps.solve_masked_fmap(A_s, A_t, mask, settings.lam_diffmask)
    mask, lam = _axiomatic_mask(mask_kind, source, target, settings, A_s.device)
    return fmaps.solve_masked_fmap(A_s, A_t, mask, lam)


def ini_zoomout(source: PreparedShape, target: PreparedShape, mask_kind: str, settings: MatchSettings,
                progress: ProgressFn | None = None, should_cancel=None, prior=None,
                source_rotation: np.ndarray | None = None,
                target_coefficients: torch.Tensor | None = None) -> Correspondence:
    """Random-weight DiffusionNet descriptors -> masked 30x30 solve -> ZoomOut -> point map.

    ``target_coefficients``: see :func:`descriptor_coefficients`."""
    s = settings
    timings = {}
    t0 = time.perf_counter()
    A_s, A_t = descriptor_coefficients(source, target, s, source_rotation, target_coefficients)
    timings["descriptors"] = time.perf_counter() - t0
    check_cancel(should_cancel)
    if progress:
        progress("descriptors", 0.2)

    t0 = time.perf_counter()
    C_init = initial_map(mask_kind, A_s, A_t, source, target, s, prior)
    timings["solve"] = time.perf_counter() - t0
    check_cancel(should_cancel)

    t0 = time.perf_counter()

    def zo_progress(i, n):
        check_cancel(should_cancel)
        if progress:
            progress("zoomout", 0.2 + 0.8 * i / n)

    C, p2p = refine_map(C_init, source, target, s, zo_progress)
    timings["zoomout"] = time.perf_counter() - t0
    return Correspondence(p2p.cpu().numpy().astype(np.int64), C.cpu().numpy(), C_init.cpu().numpy(),
                          f"ini-zoomout-{mask_kind}", timings)


def zero_shot(source: PreparedShape, target: PreparedShape, settings: MatchSettings, prior,
              progress: ProgressFn | None = None, should_cancel=None,
              source_rotation: np.ndarray | None = None) -> Correspondence:
    """Full DiffuMatch: per-pair optimisation (:mod:`.zeroshot`), then ZoomOut to k_final."""
    from .zeroshot import optimise_pair

    zs = replace(settings.zero_shot, seed=settings.seed, device=settings.device)

    def step_progress(i, n, losses):
        if progress:
            progress(f"optimising, step {i}/{n}", 0.9 * i / n)

    res = optimise_pair(source, target, prior, zs, step_progress, should_cancel, source_rotation)
    t0 = time.perf_counter()

    def zo_progress(i, n):
        check_cancel(should_cancel)
        if progress:
            progress("zoomout", 0.9 + 0.1 * i / n)

    C, p2p = refine_map(res.C12, source, target, settings, zo_progress)
    timings = {f"optimise_{k}": v for k, v in res.profile.items()}
    timings.update(optimise=res.seconds, zoomout=time.perf_counter() - t0, optimise_steps=res.steps)
    snaps = {n: {"raw": r.cpu().numpy(), "masked": m.cpu().numpy()} for n, (r, m) in res.snapshots.items()}
    return Correspondence(p2p.cpu().numpy().astype(np.int64), C.cpu().numpy(), res.C12.cpu().numpy(),
                          "diffumatch", timings, snapshots=snaps)


POLISH_FULL_SLOTS = 0.25  # the full mode's polish rounds' share of the progress bar, in runs (_run_and_race)

METHODS = ("spatial-nearest", "ini-zoomout-laplacian", "ini-zoomout-resolvent", "ini-zoomout-diffmask",
           "diffumatch")
#: ``MatchSettings.align``: "auto" finds the source's rotation from scratch (candidates from the principal
#: axes, a race, turn checks, then the refinement); "refine" only refines the orientation the source has
#: (fast modes: the ``align_polish`` refits and the ``align_search`` turns; full mode: ``align_polish_full``),
#: so it cannot turn a figure front to back, for meshes that already face roughly the same way; "none"
#: matches them as given.
ALIGN_MODES = ("auto", "refine", "none")
FULL_ALIGNMENTS = ("probes", "fast", "pooled")  # MatchSettings.align_full
MODE_ALIASES = {"laplacian": "ini-zoomout-laplacian", "resolvent": "ini-zoomout-resolvent",
                "fast": "ini-zoomout-diffmask", "full": "diffumatch"}
NEEDS_PRIOR = ("ini-zoomout-diffmask", "diffumatch")
MASK_KINDS = tuple(m[len("ini-zoomout-"):] for m in METHODS if m.startswith("ini-zoomout-"))  # the fast modes' masks


def _run_and_race(source, target, method, settings: MatchSettings, prior, rotation, alignment, progress,
                  should_cancel) -> Correspondence:
    """The method from ``rotation`` (None: as given); with ``alignment.runners_up`` also from
    each of those, the maps judged by ``settings.align_race_by``
    (:func:`~diffumatch.align.race_runners_up`). The result's ``rotation`` is the kept run's.

    Full mode races whole runs. The fast modes race cheaper maps (:func:`_race_fast`).
    """
    runners_up = alignment.runners_up if alignment is not None else []
    base = 0.1 if alignment is not None else 0.0  # the alignment had the bar up to 0.1

    def run_progress(k, n_slots, share=1.0, start=None, width=1.0, polishing=None):
        """The runs share the rest of the bar: run k fills slots [start, start + width) of n_slots.
        Runs 1..len(runners_up) are runner-ups' and the later ones polish runs, unless
        ``polishing`` says whether this one is."""
        start = k if start is None else start
        polishing = k > len(runners_up) if polishing is None else polishing

        def report(stage, frac):
            if progress:
                fraction = base + (1.0 - base) * share * (start + width * frac) / n_slots
                what = "polishing the rotation: " if polishing else "runner-up orientation: " if k > 0 else ""
                progress(what + stage, fraction)
        return report

    polish_full = settings.align_polish_full if method == "diffumatch" and alignment is not None else 0
    if method == "diffumatch":
        n_main = 1 + len(runners_up)
        # Whether a polish run follows is known only from the kept map, and at the full mode's
        # 10-degree stop few pairs need one (FAUST_r: 0.12 runs per pair, SCAPE_a 0.57). So the
        # polish rounds share a quarter of a run's slot, each round half of what is left of it:
        # a pair that needs no polish jumps that quarter, one that does moves on slowly.
        n_slots = n_main + (POLISH_FULL_SLOTS if polish_full > 0 else 0.0)

        def run(k, R):
            if k < n_main:
                report = run_progress(k, n_slots)
            else:
                j = k - n_main  # polish round j + 1
                report = run_progress(k, n_slots, start=n_main + POLISH_FULL_SLOTS * (1.0 - 0.5 ** j),
                                      width=POLISH_FULL_SLOTS * 0.5 ** (j + 1))
            return zero_shot(source, target, settings, prior, report, should_cancel, R)
    elif runners_up or (alignment is not None and (settings.align_polish > 0 or settings.align_search > 0)):
        # each candidate's run, then its polish runs and its other networks' draws
        per_candidate = 1 + settings.align_polish + (settings.align_race_draws - 1 if runners_up else 0)
        slots = (1 + len(runners_up)) * per_candidate
        return _race_fast(source, target, method[len("ini-zoomout-"):], settings, prior, alignment,
                          lambda k, j: run_progress(k * per_candidate + j, slots, share=0.3,
                                                    polishing=0 < j <= settings.align_polish),
                          progress, base, should_cancel)
    else:
        def run(k, R):
            return ini_zoomout(source, target, method[len("ini-zoomout-"):], settings, run_progress(k, 1),
                               should_cancel, prior, R)

    out = run(0, rotation)
    if rotation is not None:
        out.rotation = rotation
    if runners_up:
        from .align import race_runners_up

        t1, first_timings = time.perf_counter(), out.timings
        winner, race = race_runners_up(out, alignment, run, source, target, by=settings.align_race_by,
                                       mixing_k=(settings.k_final,) * 2 if settings.align_race_by == "mixing" else None)
        if method == "diffumatch" and settings.align_full_extremity_margin > 0:
            winner = _overrule_whole_run(race, winner, source, target, settings)
        out, out.rotation = race[winner]["result"], race[winner]["rotation"]
        out.timings = {**first_timings, "align_race": time.perf_counter() - t1}
        _record_race(out, race, winner)
    if polish_full > 0:
        _polish(out, lambda k, R: run(len(runners_up) + k, R), source, target, polish_full,
                settings.align_polish_full_min_deg, keep_by="coverage")
    return out


def _overrule_whole_run(race: list, winner: int, source, target, settings: MatchSettings) -> int:
    """The full mode's race of whole runs: its pick ``winner`` after the extremity judge
    (:func:`~diffumatch.align.overrule_pick` with ``settings.align_full_extremity_margin``,
    ``align_race_extremity_fit`` and ``align_race_mixing_apart``). Each run of ``race`` gets its
    ``apart``, its map's distance from the pick's (:func:`~diffumatch.align.maps_apart`).

    Coverage keeps the right run over a swap on most pairs, but a whole run from a person's
    front/back swap can cover the source as much: rotated SCAPE_a, first 40, the probes kept a
    swap of mesh052 -> mesh059 by 0.0011 of coverage, and its extremity misfit was 0.1141
    against 0.0456 for the right run. There the right whole runs' misfits were 0.043-0.071,
    the failed ones' 0.048-0.152 (medians 0.053 and 0.081), hence the margin. The judge is
    blind on cats (TOSCA_r misfits of 0.09-1.12 for right and swapped runs alike), hence the
    bound on the overruling run's own misfit. Rotated SCAPE_a, first 40: 5.53 against 7.43;
    replayed on the whole-run races of the rotated TOSCA_r and FAUST_r rows (first 40), it
    changes no pick (docs/BENCHMARKS.md, "SCAPE_a pooled, and the extremities judge the whole
    runs").
    """
    from .align import maps_apart, overrule_pick

    kept = race[winner]["result"].p2p
    for r in race:
        r["apart"] = maps_apart(source, target, kept, r["result"].p2p)
    return overrule_pick(race, winner, by="extremity", margin=settings.align_full_extremity_margin,
                         apart=settings.align_race_mixing_apart, below=settings.align_race_extremity_fit)


def _adopt(out: Correspondence, result: Correspondence, rotation: np.ndarray) -> None:
    """``out`` takes the map of another run, ``result``, and the source ``rotation`` it ran from."""
    out.p2p, out.fmap, out.fmap_init, out.rotation = result.p2p, result.fmap, result.fmap_init, rotation


def _polish(out: Correspondence, run, source, target, rounds: int, min_deg: float, keep_by: str) -> None:
    """Refit ``out.rotation`` through its own map and re-run (:func:`~diffumatch.align.polish_rotation`);
    the kept run's map and rotation replace ``out``'s, which keeps its other records."""
    from .align import polish_rotation

    t0 = time.perf_counter()
    kept, polish = polish_rotation(out, out.rotation, run, source, target, rounds=rounds, min_deg=min_deg,
                                   keep_by=keep_by)
    # recorded before out (the first run's result) takes the kept run's map
    out.align_polish = [{"coverage": r["coverage"], "rigidity": r["rigidity"], "turn_deg": r["turn_deg"],
                         "p2p": r["result"].p2p} for r in polish]
    out.align_polish_kept = kept
    _adopt(out, polish[kept]["result"], polish[kept]["rotation"])
    out.timings["align_polish"] = time.perf_counter() - t0


def _record_race(out: Correspondence, race: list, winner: int) -> None:
    out.align_race = [{"rotation": r["rotation"], "distortion": r["distortion"], "orientation": r["orientation"],
                       "coverage": r["coverage"],
                       "rigidity": r["rigidity"], "signatures": r["signatures"], "extremity": r["extremity"],
                       **({key: r[key] for key in ("mixing", "apart", "turned", "turn_held", "overrule_held",
                                                   "wide", "wide_held") if key in r}),
                       "polish_runs": max(len(r["result"].align_polish) - 1, 0),
                       **({"search_kept": r["result"].align_search_kept} if r["result"].align_search else {}),
                       "draws": r.get("draws", []), "p2p": r["result"].p2p} for r in race]
    out.align_race_winner = winner


def _hold_plausible(judged: list, winner: int, wide: int, by: str, margin: float) -> int:
    """The race's pick ``winner`` of ``judged`` (dicts holding the criterion ``by``), given to the
    best of the other runs where it is the wide set's racer ``wide``
    (:attr:`~diffumatch.align.Alignment.wide`) and judged better than that one by no more than
    ``margin``. The wide set adds the orientations that the shapes' principal axes argue against
    (the two shorter axes swapped, half-way turns), so a near tie goes to a plausible one. On
    rotated SCAPE_a mesh056 -> mesh069 a wide racer's front/back swap covered 0.0013 more of the
    source than the right map, and on TOSCA_r cat4 -> cat8 a wide head/tail swap 0.0084 more;
    the wide racer that mended mesh069 -> mesh071 by 0.0072 then wins as the kept map's rival
    (:func:`_race_rival`; docs/BENCHMARKS.md, "Holding a near tie for the plausible candidates").
    A held racer does not overrule the pick either (:func:`_race_fast`): on mesh056 -> mesh069
    the mixing overrule gave the pick straight back to the wide swap."""
    from .align import LOWER_IS_BETTER, best_judged

    if margin <= 0 or wide < 0 or winner != wide or len(judged) < 2:
        return winner
    others = [k for k in range(len(judged)) if k != wide]
    best = others[best_judged([judged[k] for k in others], by)]
    gap = judged[wide][by] - judged[best][by]
    return best if (-gap if by in LOWER_IS_BETTER else gap) <= margin else winner


def _extremity_holds(kept: float, other: float, settings: MatchSettings) -> bool:
    """Whether the mixing judge's trade of a map for another is held back
    (``settings.align_extremity_hold_margin`` > 0): the kept map's extremity misfit ``kept``
    (:func:`~diffumatch.align.map_extremity_misfit`) is below ``settings.align_extremity_hold_fit``,
    so it lands a person's hands, feet and head on parts of their own shape, and the other's,
    ``other``, is higher by more than the margin. On rotated SCAPE_a mesh054 -> mesh056 the
    right raced map (6.37 at the race's size, misfit 0.100) mixes more (0.801) than both its
    turned partner (a swap, 0.728, misfit 0.188) and a swapped runner-up (0.565, misfit 0.275)."""
    margin = settings.align_extremity_hold_margin
    return bool(margin > 0 and kept < settings.align_extremity_hold_fit and other > kept + margin)


def _overrule_by_mixing(race: list, winner: int, settings: MatchSettings) -> int:
    """The race's pick ``winner`` after the mixing overrule
    (:func:`~diffumatch.align.overrule_pick` by ``mixing``, ``settings.align_race_mixing_margin``,
    of the runs in ``race`` at least ``settings.align_race_mixing_apart`` from the pick), unless
    the extremity hold (:func:`_extremity_holds`) keeps the pick; a held run is marked
    ``overrule_held``."""
    from .align import overrule_pick

    mixed = overrule_pick(race, winner, by="mixing", margin=settings.align_race_mixing_margin,
                          apart=settings.align_race_mixing_apart)
    if mixed != winner and _extremity_holds(race[winner]["extremity"], race[mixed]["extremity"], settings):
        race[mixed]["overrule_held"] = True
        return winner
    return mixed


def _turn_check(out: Correspondence, source, target, settings: MatchSettings, mixing_k: tuple, should_cancel,
                kept: dict | None = None) -> bool:
    """Replace the map ``out.p2p`` by its turned partner if that mixes frequencies clearly less.

    The partner is the best covering of the map followed by one of the source's 180-degree
    self-turns (:func:`~diffumatch.align.turned_partner`): a person's front/back swap turned
    about the height axis is the right map again. A swap and the right map cover the source
    about as much, but refined from the race's size to the final one the swap mixes
    frequencies more (:func:`~diffumatch.align.map_frequency_mixing`, with ``mixing_k``). So
    the partner replaces the map, and the source's rotation gains the turn, when it mixes
    less by more than ``settings.align_turn_margin``. Unlike a raced runner-up, whose own
    map from a rotation may be rough, the partner is as clean as the map it comes from:
    rotated FAUST_r, all 190 pairs, learned mask, 3.06 against 4.53 without the check; on
    SCAPE_a it also turns a right map into a swap whose refined map mixes less
    (docs/BENCHMARKS.md, "The turned partner of the kept map"). A partner that covers the
    source less than the map by more than ``settings.align_turn_coverage_gap`` is not judged
    by mixing (two ZoomOuts to the final size): the partners that won on the rows covered
    within 0.025 of their map, and more than half the partners on FAUST_r fall further
    below. The partner's ZoomOuts run on ``settings.align_turn_samples`` target samples.
    With ``settings.align_extremity_hold_margin`` > 0 a turn that mixing wins is held back
    where the map lands its extremities well and the partner clearly worse (:func:`_extremity_holds`).
    ``kept``: the map's ``coverage``, ``mixing`` and ``extremity`` where already judged (a race's run).
    Records ``out.align_turn`` (``held``: mixing won but the hold kept the map); returns whether it turned.
    """
    from .align import map_coverage, map_extremity_misfit, map_frequency_mixing, turned_partner

    t0 = time.perf_counter()
    kept = kept or {}
    partner = turned_partner(source, target, out.p2p, replace(settings, zoomout_samples=settings.align_turn_samples),
                             out.fmap.shape[0], should_cancel)
    kept_coverage = kept["coverage"] if "coverage" in kept else map_coverage(source, out.p2p)
    mixing = kept_mixing = float("nan")
    if partner["coverage"] >= kept_coverage - settings.align_turn_coverage_gap:
        kept_mixing = kept["mixing"] if "mixing" in kept else map_frequency_mixing(source, target, out.p2p, *mixing_k)
        check_cancel(should_cancel)
        mixing = map_frequency_mixing(source, target, partner["p2p"], *mixing_k)
    turned = bool(mixing < kept_mixing - settings.align_turn_margin)  # False when not judged (NaN)
    extremity = kept_extremity = float("nan")
    held = False
    if turned and settings.align_extremity_hold_margin > 0:
        kept_extremity = kept["extremity"] if "extremity" in kept else map_extremity_misfit(source, target, out.p2p)
        extremity = map_extremity_misfit(source, target, partner["p2p"])
        held = _extremity_holds(kept_extremity, extremity, settings)
        turned = not held
    out.align_turn = {"axis": partner["axis"], "turn": partner["turn"], "p2p": partner["p2p"],
                      "fmap": partner["fmap"].cpu().numpy(), "fmap_init": partner["fmap_init"].cpu().numpy(),
                      "coverage": partner["coverage"],
                      "kept_coverage": kept_coverage, "mixing": mixing, "kept_mixing": kept_mixing,
                      "extremity": extremity, "kept_extremity": kept_extremity, "turned": turned, "held": held}
    if turned:
        out.p2p, out.rotation = partner["p2p"], out.rotation @ partner["turn"]
        out.fmap, out.fmap_init = out.align_turn["fmap"], out.align_turn["fmap_init"]
    out.timings["align_turn"] = time.perf_counter() - t0  # each map is checked once
    return turned


def _turn_race(race: list, alignment, source, target, settings: MatchSettings, mixing_k: tuple,
               should_cancel) -> None:
    """The turn check (:func:`_turn_check`) on each of the race's runs (dicts from
    :func:`~diffumatch.align.race_runners_up`, judged with ``mixing``): a run whose partner
    wins takes the partner's map, rotation and judges. A right candidate's own map can be
    rougher than the turned partner of a swapped candidate's clean map, which only the
    kept map's check would miss when the race keeps the rough right one (docs/BENCHMARKS.md,
    "The turned partner of every raced map")."""
    from .align import map_judges

    for r in race:
        result = r["result"]
        if _turn_check(result, source, target, settings, mixing_k, should_cancel, kept=r):
            r.update(map_judges(alignment, source, target, result.p2p), mixing=result.align_turn["mixing"],
                     rotation=result.rotation)
        r["turned"], r["turn_held"] = result.align_turn["turned"], result.align_turn["held"]


def _search(out: Correspondence, run, source, settings: MatchSettings) -> None:
    """Hill-climb ``out.rotation`` by the coverage of race-size maps
    (:func:`~diffumatch.align.search_rotation`, ``settings.align_search`` runs at most, turns of
    ``settings.align_search_deg``); the best covering run's map replaces ``out``'s if it covers
    more. ``run(k, rotation)`` makes search run k's map. Records ``out.align_search``."""
    from .align import map_coverage, search_rotation

    t0 = time.perf_counter()
    kept, runs = search_rotation(out.rotation, map_coverage(source, out.p2p), run, source,
                                 degrees=tuple(settings.align_search_deg), max_runs=settings.align_search)
    out.align_search = [{"coverage": r["coverage"], "degrees": r["degrees"], "p2p": r["result"].p2p} for r in runs]
    out.align_search_kept = kept
    if kept >= 0:
        _adopt(out, runs[kept]["result"], runs[kept]["rotation"])
    out.timings["align_search"] = time.perf_counter() - t0


def _rival(out: Correspondence, race: list, winner: int, source, target, settings: MatchSettings):
    """The kept map's rival for :func:`_race_rival`, or None: of the race's other runs (``race``,
    the kept one ``winner``; each with its ``result`` and judged ``coverage``) and the kept map's
    turned partner (``out.align_turn``), the best covering one whose map is at least
    ``settings.align_race_mixing_apart`` from the kept map (:func:`~diffumatch.align.maps_apart`).
    Returns (label, a copy of its race-size map with its ``rotation``)."""
    from .align import maps_apart

    options = [(r["coverage"], f"race {k}", r["result"]) for k, r in enumerate(race) if k != winner]
    turn = out.align_turn
    if turn and not turn["turned"]:  # a turned map's partner is the map it replaced
        options.append((turn["coverage"], "turned partner",
                        replace(out, p2p=turn["p2p"], fmap=turn["fmap"], fmap_init=turn["fmap_init"],
                                rotation=out.rotation @ turn["turn"])))
    options = [o for o in options
               if maps_apart(source, target, out.p2p, o[2].p2p) >= settings.align_race_mixing_apart]
    if not options:
        return None
    _, label, result = max(options, key=lambda o: o[0])
    return label, replace(result, timings={}, align_search=[], align_search_kept=-1)


def _race_rival(out: Correspondence, rival: tuple, run, source, target, settings: MatchSettings) -> None:
    """Search the rival's rotation too (``rival``: :func:`_rival`'s label and map; ``run`` as for
    :func:`_search`) and keep its searched map instead of ``out``'s (searched already) where
    coverage less ``settings.align_rival_weight`` times the extremity misfit
    (:func:`~diffumatch.align.map_extremity_misfit`) is higher by more than
    ``settings.align_rival_margin`` and the rival's misfit is below ``settings.align_rival_fit``.
    Where both misfits are at least ``settings.align_rival_blind_fit`` (> 0), the misfit cannot
    tell the two maps apart, and the rival wins where it covers more by more than
    ``settings.align_rival_blind_margin``.

    Why both searched: a person's front/back swap is often a clean map from the start, while
    the right rotation's own map is rough where the poses differ, so judged as the race makes
    them the judges prefer the swap (on five of the six failed rotated SCAPE_a pairs whose race
    held a right map, coverage, distortion, rigidity and signatures at once). Searched, the
    right map is about as clean, and then its hands, feet and head land on parts of their own
    shape clearly better (docs/BENCHMARKS.md, "Searching the kept map's rival"). Records
    ``out.align_rival``.
    """
    from .align import map_coverage, map_extremity_misfit

    t0 = time.perf_counter()
    label, result = rival
    _search(result, run, source, settings)
    w = settings.align_rival_weight
    kept_coverage, kept_extremity = map_coverage(source, out.p2p), map_extremity_misfit(source, target, out.p2p)
    coverage, extremity = map_coverage(source, result.p2p), map_extremity_misfit(source, target, result.p2p)
    blind = bool(settings.align_rival_blind_fit > 0
                 and min(extremity, kept_extremity) >= settings.align_rival_blind_fit)
    if blind:  # e.g. a cat's legs and tail: every map's misfit is large, right or swapped
        won = bool(coverage > kept_coverage + settings.align_rival_blind_margin)
    else:
        won = bool(coverage - w * extremity > kept_coverage - w * kept_extremity + settings.align_rival_margin
                   and extremity < settings.align_rival_fit)
    out.align_rival = {"from": label, "p2p": result.p2p, "coverage": coverage, "extremity": extremity,
                       "kept_coverage": kept_coverage, "kept_extremity": kept_extremity,
                       "search_runs": len(result.align_search), "blind": blind, "won": won}
    if won:
        _adopt(out, result, result.rotation)
    out.timings["align_rival"] = time.perf_counter() - t0


def _lean_check(first: Correspondence, alignment, run, source, target, settings: MatchSettings) -> dict:
    """Whether the best candidate's first map ``first`` (at the race's size, from
    ``alignment.rotation``) can be kept without the rest of the fast modes' alignment
    (``MatchSettings.align_lean_gap``). It must cover the source (:func:`~diffumatch.align.map_coverage`)
    more than each map from the rotation turned 180 degrees about one of the source's principal axes
    (:func:`~diffumatch.align.self_turns`; ``run(i, R)`` makes turn i's map, i = 1, 2, 3, from rotation
    R) by more than the gap, be less distorted (``alignment.distortion``) than ``settings.align_lean_distortion``, and land
    the target's extremities better (:func:`~diffumatch.align.map_extremity_misfit`) than each of those maps.

    Why: the whole alignment makes some 45 maps a pair (race, polish, turn checks, search, rival), and
    on most pairs the best candidate's first map is right already. Where it is a person's front/back
    swap or an animal's head/tail swap, the map from its turn about the height axis is the right one,
    and covers the source about as much or more, or, where the swap still covers more, lays the hands
    and feet on their like better; where the rotation is tilted far off, its map is distorted
    (docs/BENCHMARKS.md, "The lean pass"). Returns the record ``Correspondence.align_lean``.
    """
    from .align import map_coverage, map_extremity_misfit, self_turns

    coverage = map_coverage(source, first.p2p)
    distortion = float(alignment.distortion(first.p2p)) if alignment.distortion is not None else float("nan")
    record = {"coverage": coverage, "distortion": distortion, "turned_coverage": [], "extremity": float("nan"),
              "turned_extremity": [], "kept": False}
    if not distortion < settings.align_lean_distortion:  # a distorted map escalates whatever its turns do
        return record
    turned = [run(i, alignment.rotation @ H).p2p for i, (H, _) in enumerate(self_turns(source), 1)]
    record["turned_coverage"] = [map_coverage(source, p2p) for p2p in turned]
    if coverage > max(record["turned_coverage"]) + settings.align_lean_gap:
        # and its extremities must land better than each turn's: a clean swap can cover more than its turns (rotated
        # SCAPE_a mesh053 -> mesh066, by 0.069), but its turn about the height axis is the right map
        record["extremity"] = map_extremity_misfit(source, target, first.p2p)
        record["turned_extremity"] = [map_extremity_misfit(source, target, p2p) for p2p in turned]
        record["kept"] = bool(record["extremity"] < min(record["turned_extremity"]))
    return record


def _race_fast(source, target, kind: str, settings: MatchSettings, prior, alignment, race_progress, progress,
               base: float, should_cancel) -> Correspondence:
    """The fast mode from the best of ``alignment.rotation`` and its runners-up
    (``race_progress(k, j)``: the progress callback of candidate k's run j).

    Each candidate's fast-mode map is refined by the settings' ZoomOut only to
    ``settings.align_race_k`` (its intermediate point maps on ``settings.align_race_samples``
    target samples, if > 0); the target's descriptors are computed once. With
    ``settings.align_polish`` > 0 each candidate's rotation is first refitted through its own
    map (:func:`~diffumatch.align.polish_rotation`, maps of the race's size): a right
    candidate left tilted by the cheap maps gives a rough map that a clean front/back swap
    beats, and its polished map does not. Then the maps race
    (:func:`~diffumatch.align.race_runners_up`, judged by ``settings.align_fast_race_by``),
    and the winner's ZoomOut goes on to ``k_final``. ZoomOut's schedule does not depend on
    where it ends, so the result is the method's map from the winning rotation, as
    :func:`ini_zoomout` from that rotation gives it (without race samples). With ``settings.align_race_draws`` = n > 1,
    each polished candidate also gets maps from the random networks of the next n - 1 seeds
    at its polished rotation, and the race judges the mean over its n maps: one network's map
    of a candidate is one draw, and a right candidate's draw can be rougher than a person's
    front/back swap. With ``settings.align_race_mask`` set to
    another mask than the method's, the race's and polish's maps use that mask and the
    winning rotation gets the method's own map, from scratch. With
    ``settings.align_race_mixing_margin`` > 0, each raced map is also refined to ``k_final`` and
    judged by how much it mixes frequencies (:func:`~diffumatch.align.map_frequency_mixing`);
    of the maps at least ``settings.align_race_mixing_apart`` from the race's pick
    (:func:`~diffumatch.align.maps_apart`), the least mixing overrules the pick when it mixes
    less by more than the margin. A person's front/back swap covers as much of the source as
    the right map, but its refined map mixes more; between two maps of the right way round,
    a few tens of degrees apart, mixing tells nothing that coverage does not
    (docs/BENCHMARKS.md, "Judging the race by how much a refined map mixes frequencies",
    "Only a swap may overrule the race"). With ``settings.align_race_extremity_margin`` > 0, a map
    at least as far from the pick then overrules it in the same way where its extremities land on
    source parts of their own rigid shape better by more than that margin
    (:func:`~diffumatch.align.map_extremity_misfit`) and its own misfit is below
    ``settings.align_race_extremity_fit``: a swap lays a person's left hand
    on the right and the toes on the heels (docs/BENCHMARKS.md, "Judging the race by the shape of
    the extremities"). With ``settings.align_turn_margin`` > 0, each raced
    map first may give way to its turned partner (:func:`_turn_race`, before the race is
    judged and overruled; with ``settings.align_turn_each`` off, or no race, only the kept map,
    at the end: :func:`_turn_check`); where a partner is kept, the result is that partner's
    map refined on to ``k_final``, not a map :func:`ini_zoomout` gives from a rotation. With
    ``settings.align_extremity_hold_margin`` > 0 neither mixing trade (the turn, the mixing
    overrule) is made away from a map whose extremities land well (:func:`_extremity_holds`). With
    ``settings.align_search`` > 0 the kept rotation is then hill-climbed by the coverage of
    race-size maps (:func:`_search`), whose ZoomOuts run on ``settings.align_search_samples``
    target samples; a map the search keeps is refined on to ``k_final`` like the race's (under
    another race mask, the method's own map comes from the search's rotation). With
    ``settings.align_lean_gap`` > 0 and alignment "auto", the best candidate's first map is judged
    first (:func:`_lean_check`); where it passes, it is refined on to ``k_final`` and nothing else
    runs, and elsewhere the race starts from that same first map.
    """
    from .align import (POLISH_CRITERIA, best_judged, map_judge, map_judges, maps_apart, overrule_pick,
                        race_runners_up)

    s = settings
    race_kind = s.align_race_mask or kind
    t0 = time.perf_counter()
    A_t = target_descriptor_coefficients(target, s)
    t_target = time.perf_counter() - t0
    race_settings = replace(s, k_final=min(s.k_final, s.align_race_k), zoomout_samples=s.align_race_samples)

    def run(k, j, R):
        """Candidate k's run j (0: its first, then its polish rounds) from R."""
        return ini_zoomout(source, target, race_kind, race_settings, race_progress(k, j), should_cancel, prior, R,
                           A_t)

    n_draws = s.align_race_draws if alignment.runners_up else 1
    draw_targets, draws = {}, {}  # seed offset -> the target's coefficients; candidate -> its draws' judge values

    by = s.align_fast_race_by
    # the race's maps, judged refined to the final size
    mixing_k = (race_settings.k_final, s.k_final, s.align_race_mixing_step)
    keep_by = by if by in POLISH_CRITERIA else "coverage"  # the polish compares one candidate's refits

    def judge(p2p):
        return map_judge(by, source, target, p2p, mixing_k)

    def polished_run(k, R):
        """Candidate k's map from R, polished: the kept run's map, with its ``rotation``."""
        out = first_runs.pop(k) if k in first_runs else run(k, 0, R)
        out.rotation = R
        if s.align_polish > 0:
            _polish(out, lambda j, Q: run(k, j, Q), source, target, s.align_polish,
                    s.align_polish_min_deg, keep_by=keep_by)
        draws[k] = []
        for d in range(1, n_draws):  # other random networks: one network's map of a candidate is one draw
            ds = replace(race_settings, seed=s.seed + d)
            if d not in draw_targets:
                draw_targets[d] = target_descriptor_coefficients(target, ds)
            m = ini_zoomout(source, target, race_kind, ds, race_progress(k, s.align_polish + d), should_cancel,
                            prior, out.rotation, draw_targets[d])
            draws[k].append(judge(m.p2p))
        return out

    # with a search, it has the bar from 0.3 to 0.5 of what the alignment left, the final ZoomOut the rest
    final_from = 0.5 if s.align_search > 0 else 0.3
    search_settings = replace(race_settings, zoomout_samples=s.align_search_samples)
    search_each = bool(s.align_search > 0 and s.align_search_each and alignment.runners_up)

    def search_runner(slot, n_slots):
        """``run(k, R)`` for the search of slot ``slot`` of ``n_slots`` (one per searched run)."""
        def search_run(k, R):
            def report(stage, frac):
                if progress:
                    done = (slot * s.align_search + k - 1 + frac) / (n_slots * s.align_search)
                    progress(f"searching the rotation, run {k}/{s.align_search}: {stage}",
                             base + (1.0 - base) * (0.3 + 0.2 * done))
            return ini_zoomout(source, target, race_kind, search_settings, report, should_cancel, prior, R, A_t)
        return search_run

    def finish(out):
        """``out``, the kept map at the race's size, as the method's map at ``k_final``."""
        if lean:
            out.align_lean = {key: v for key, v in lean.items() if key != "seconds"}
            out.timings["align_lean"] = lean["seconds"]
        if race_kind != kind:
            # the race only chose the rotation: the method's own map from there, whole; the
            # winner's race map becomes part of the race's cost
            def final_progress(stage, frac):
                if progress:
                    progress(stage, base + (1.0 - base) * (final_from + (1.0 - final_from) * frac))

            final = ini_zoomout(source, target, kind, s, final_progress, should_cancel, prior, out.rotation, A_t)
            out.p2p, out.fmap, out.fmap_init, out.method = final.p2p, final.fmap, final.fmap_init, final.method
            out.timings["align_race"] = out.timings.get("align_race", 0.0) + sum(
                out.timings[key] for key in ("descriptors", "solve", "zoomout"))
            out.timings.update({key: final.timings[key] for key in ("descriptors", "solve", "zoomout")})
        out.timings["descriptors"] += t_target
        if race_kind == kind and race_settings.k_final < s.k_final:
            t1 = time.perf_counter()

            def zo_progress(i, n):
                check_cancel(should_cancel)
                if progress:
                    progress("zoomout", base + (1.0 - base) * (final_from + (1.0 - final_from) * i / n))

            C, p2p = refine_map(torch.as_tensor(out.fmap, device=s.device), source, target, s, zo_progress)
            out.fmap, out.p2p = C.cpu().numpy(), p2p.cpu().numpy().astype(np.int64)
            out.timings["zoomout"] += time.perf_counter() - t1
        return out

    t0 = time.perf_counter()
    first_runs, lean = {}, {}  # candidate -> its first run, made already by the lean pass; its record
    if s.align_lean_gap > 0 and s.align == "auto":
        def lean_run(i, R):  # the lean pass's four maps share the first run's part of the bar
            slot = race_progress(0, 0)
            return ini_zoomout(source, target, race_kind, race_settings,
                               lambda stage, frac: slot("lean pass: " + stage, (i + frac) / 4), should_cancel,
                               prior, R, A_t)

        first = lean_run(0, alignment.rotation)
        first.rotation = alignment.rotation
        lean = _lean_check(first, alignment, lean_run, source, target, s)
        lean["seconds"] = time.perf_counter() - t0 - sum(first.timings.values())  # the turned maps and judges
        if lean["kept"]:
            return finish(first)
        first_runs[0] = first
        t0 += lean["seconds"]  # the race's own time (below) leaves the lean pass's out
    race, winner = [], 0
    out = polished_run(0, alignment.rotation)
    turn_each = bool(s.align_turn_margin > 0 and s.align_turn_each and alignment.runners_up)
    if alignment.runners_up:
        margin = s.align_race_mixing_margin
        winner, race = race_runners_up(out, alignment, polished_run, source, target, by=by,
                                       mixing_k=mixing_k if by == "mixing" or margin > 0 or turn_each else None)
        for k, r in enumerate(race):  # each run's polished rotation, not the one it started from
            r["rotation"] = r["result"].rotation
            r["draws"] = draws[k]
            if k == alignment.wide:
                r["wide"] = True
        if turn_each:  # each run's map may give way to its turned partner before the race is judged
            _turn_race(race, alignment, source, target, race_settings, mixing_k, should_cancel)
            winner = best_judged(race, by)
        if search_each:  # each run's rotation searched, and the run judged as its searched map
            for k, r in enumerate(race):
                _search(r["result"], search_runner(k, len(race)), source, s)
                if r["result"].align_search_kept >= 0:
                    r.update(map_judges(alignment, source, target, r["result"].p2p,
                                        mixing_k if by == "mixing" or margin > 0 else None),
                             rotation=r["result"].rotation)
            winner = best_judged(race, by)
        judged = race
        if n_draws > 1:  # judged by the mean over each candidate's draws
            judged = [{by: float(np.mean([r[by]] + r["draws"]))} for r in race]
            winner = best_judged(judged, by)
        held = _hold_plausible(judged, winner, alignment.wide, by, s.align_wide_margin)
        if held != winner:
            race[winner]["wide_held"], winner = True, held

        def apart_from(k):  # each raced map's distance from run k's
            return [maps_apart(source, target, race[k]["result"].p2p, r["result"].p2p) for r in race]

        picked = winner
        if margin > 0 or s.align_race_extremity_margin > 0:  # recorded: the distances from the race's pick
            for r, a in zip(race, apart_from(picked)):
                r["apart"] = a

        def overrulers(apart):  # a wide racer held back for a near tie overrules nothing (no distance is
            # below 0, so none is near enough): it stays a rival
            return [{**r, "apart": -1.0 if r.get("wide_held") else a} for r, a in zip(race, apart)]

        if margin > 0:  # a clearly less mixing swap of the pick's map overrules the race's criterion
            # on the race's own runs, where the overrule marks the one it holds back; a held wide racer's copy
            winner = _overrule_by_mixing([{**r, "apart": -1.0} if r.get("wide_held") else r for r in race],
                                         winner, s)
        if s.align_race_extremity_margin > 0:  # then one that lays the extremities on their like
            apart = [r["apart"] for r in race] if winner == picked else apart_from(winner)
            winner = overrule_pick(overrulers(apart), winner, by="extremity",
                                   margin=s.align_race_extremity_margin, apart=s.align_race_mixing_apart,
                                   below=s.align_race_extremity_fit)
        out = race[winner]["result"]
        # the race's own cost is the losers' runs and polish and the judging; the winner's are its map's
        out.timings = {**out.timings, "align_race": time.perf_counter() - t0 - sum(out.timings.values())}
        _record_race(out, race, winner)
    if s.align_turn_margin > 0 and not turn_each:
        _turn_check(out, source, target, race_settings, mixing_k, should_cancel,
                    kept=out.align_race[out.align_race_winner] if out.align_race else None)
    if s.align_search > 0 and not search_each:
        rival = _rival(out, race, winner, source, target, s) if s.align_rival_weight > 0 else None
        _search(out, search_runner(0, 2 if rival else 1), source, s)
        if rival:
            _race_rival(out, rival, search_runner(1, 2), source, target, s)
    return finish(out)


PROXY_SHARE = 0.8  # with coarse alignment: its share of the progress bar; the shapes' own map has the rest


def _scaled_progress(progress: ProgressFn | None, start: float, end: float, prefix: str = "") -> ProgressFn | None:
    """``progress`` with its fractions mapped onto [start, end] and ``prefix`` before each stage."""
    if progress is None:
        return None
    return lambda stage, frac: progress(prefix + stage, start + (end - start) * frac)


def _align_on_proxies(source: PreparedShape, target: PreparedShape, method: str, settings: MatchSettings, prior,
                      progress: ProgressFn | None, should_cancel) -> tuple[np.ndarray, dict]:
    """The fast mode's whole alignment on coarse copies of the shapes
    (:func:`~diffumatch.spectral.coarse_copy`, at most ``settings.align_proxy`` vertices).

    Every run of the alignment (cheap candidate maps, race, polish, turn checks, search) costs
    about in proportion to the vertex count: the feature net runs on every vertex, and the
    nearest-neighbour searches of ZoomOut and the judges read every source vertex. A rigid
    rotation does not need the full resolution to be found, and the copies share the shapes'
    frames, so the rotation found on them is the shapes' rotation. Returns it, (3, 3), and
    the record :attr:`Correspondence.align_proxy`.
    """
    coarse_source = coarse_copy(source, settings.align_proxy)
    coarse_target = coarse_copy(target, settings.align_proxy)
    check_cancel(should_cancel)
    coarse = match(coarse_source, coarse_target, method, replace(settings, align_proxy=0, mirror_check=False),
                   _scaled_progress(progress, 0.0, PROXY_SHARE, "aligning on coarse copies: "), should_cancel, prior)
    record = {"verts": [coarse_source.n_verts, coarse_target.n_verts],
              "race_runs": len(coarse.align_race), "race_changed": bool(coarse.align_race_winner != 0),
              "polish_runs": sum(r["polish_runs"] for r in coarse.align_race) if coarse.align_race
              else max(len(coarse.align_polish) - 1, 0),
              "turned": bool(coarse.align_turn.get("turned", False)),
              "search_runs": len(coarse.align_search), "search_moved": bool(coarse.align_search_kept >= 0),
              "timings": {key: round(v, 4) for key, v in coarse.timings.items()}}
    return coarse.rotation, record


FAST_ALIGN_SHARE = 0.3  # full mode aligned by the fast mode: the alignment's share of the progress bar
FAST_ALIGN_METHOD = "ini-zoomout-diffmask"  # the fast mode whose alignment the full mode takes
POOL_PROBE_SHARE = 0.07  # align_full "pooled": the probes' share of the progress bar; the fast alignment's is the
# rest of the alignment's 0.1. A rough split: on rotated TOSCA_r the probes' median alignment took 41.48 s and the
# pooled one 48.85 s, so the fast alignment's part is smaller still (docs/BENCHMARKS.md, "Both alignments pooled")


def _align_by_fast_mode(source: PreparedShape, target: PreparedShape, settings: MatchSettings, prior,
                        progress: ProgressFn | None, should_cancel,
                        bar: tuple = (0.0, FAST_ALIGN_SHARE)) -> Correspondence:
    """The full mode's alignment with ``settings.align_full`` "fast": the whole alignment of the
    fast mode (:data:`FAST_ALIGN_METHOD`: candidates, race, polish, turn checks, search; on
    coarse copies where ``settings.align_proxy`` says so), whose result's ``rotation`` the
    optimiser then runs from, once.

    The probe alignment (``"probes"``) races whole runs of the optimiser, and each of its
    candidates, runners-up and polish rounds costs about as much as the match itself; the
    fast mode's runs are maps of a random network, a fraction of one optimisation each. Returns
    the fast mode's :class:`Correspondence` (its map is not used; its ``align_*`` records are the
    alignment's). ``bar``: the (start, end) of the progress bar it fills.
    """
    fast = replace(settings, mirror_check=False, align_candidates=settings.align_full_candidates,
                   align_rival_weight=settings.align_full_rival_weight)
    return match(source, target, FAST_ALIGN_METHOD, fast,
                 _scaled_progress(progress, *bar, "aligning by the fast mode: "), should_cancel, prior)


def _fast_rivals(by_fast: Correspondence, source: PreparedShape, target: PreparedShape,
                 settings: MatchSettings) -> list:
    """The rotations (3, 3) of the fast mode's raced maps that the full mode also runs from, with
    ``settings.align_full_race_gap`` > 0: those whose map is at least
    ``settings.align_race_mixing_apart`` from the kept one's (:func:`~diffumatch.align.maps_apart`,
    a front/back or head/tail swap of it) and covers the source within the gap of it. A race
    that close is a near tie: on TOSCA_r cat0 -> cat2 the fast mode kept a cat's head/tail swap
    over the right map by 0.0022 of coverage. Whole runs are judged like the probe alignment's
    race (``settings.align_race_by``). None where the fast race's own criterion did not keep its
    winner (an overrule did, or the hold of a near-tied wide racer, :func:`_hold_plausible`):
    judged by coverage again, the pick turned down would come back.
    """
    from .align import best_judged, maps_apart

    race, w = by_fast.align_race, by_fast.align_race_winner
    if settings.align_full_race_gap <= 0 or not race or best_judged(race, settings.align_fast_race_by) != w:
        return []
    kept = race[w]
    return [r["rotation"] for k, r in enumerate(race)
            if k != w and r["coverage"] >= kept["coverage"] - settings.align_full_race_gap
            and maps_apart(source, target, kept["p2p"], r["p2p"]) >= settings.align_race_mixing_apart]


def _pool_fast_rotation(alignment, source: PreparedShape, target: PreparedShape, settings: MatchSettings, prior,
                        progress: ProgressFn | None, should_cancel) -> dict:
    """``settings.align_full`` "pooled": the fast mode's whole alignment after the probes'
    (:func:`_align_by_fast_mode`), its rotation appended to ``alignment.runners_up`` (in place)
    where it is over ``settings.align_full_pool_deg`` from the probes' winner and from each of
    their runners-up, so that the race of whole runs judges it too.

    Each alignment fails on pairs the other gets right: on the first 40 rotated TOSCA_r pairs
    the probes keep a head/tail swap of cat2 -> cat3 that the fast mode's alignment does not,
    and the fast mode's fails on cat1 -> cat2, which the probes get (docs/BENCHMARKS.md, "The
    probes on this machine"). Pooled, the race keeps the right run on both (3.02 for the 40
    against 3.75; "Both alignments pooled"). Returns the :attr:`Correspondence.align_pool` record.
    """
    from .align import rotation_angle_deg

    by_fast = _align_by_fast_mode(source, target, settings, prior, progress, should_cancel,
                                  bar=(POOL_PROBE_SHARE, 0.1))
    raced = [alignment.rotation] + list(alignment.runners_up)
    degrees = min(rotation_angle_deg(by_fast.rotation, R) for R in raced)
    joins = degrees > settings.align_full_pool_deg
    if joins:
        alignment.runners_up = list(alignment.runners_up) + [by_fast.rotation]
    return {"rotation": by_fast.rotation, "degrees": float(degrees), "race_index": len(raced) if joins else -1}


def match(source: PreparedShape, target: PreparedShape, method: str = "ini-zoomout-resolvent",
          settings: MatchSettings | None = None, progress: ProgressFn | None = None,
          should_cancel: Callable[[], bool] | None = None, prior=None,
          source_rotation: np.ndarray | None = None) -> Correspondence:
    """Compute a dense correspondence from ``source`` to ``target``.

    Args:
        method: one of :data:`METHODS` (or a :data:`MODE_ALIASES` key).
        progress: optional ``progress(stage, fraction)``.
        should_cancel: optional callable polled between stages / iterations;
            returning True raises :class:`Cancelled`.
        prior: the loaded denoiser for methods that need one (default: load
            ``settings.prior_path`` or the shipped weights; pass it to reuse across pairs).
        source_rotation: (3, 3) a known rotation of the source's XYZ features onto the
            target's frame (e.g. the benchmark's ground-truth fit); replaces ``settings.align``
            "auto" and "none", and is where "refine" starts (default: the identity).
    Returns:
        :class:`Correspondence` with ``p2p`` target -> source on clean vertices.
    """
    settings = settings or MatchSettings()
    method = MODE_ALIASES.get(method, method)
    t0 = time.perf_counter()
    if method == "spatial-nearest":
        p2p = spatial_nearest(source, target)
        out = Correspondence(p2p, np.zeros((0, 0), np.float32), np.zeros((0, 0), np.float32), method)
    elif method in METHODS:
        race_needs_prior = settings.align in ("auto", "refine") and settings.align_race_mask == "diffmask"
        if (method in NEEDS_PRIOR or race_needs_prior) and prior is None:
            from .prior.weights import load_prior

            prior = load_prior(settings.prior_path, settings.device)
        if settings.align not in ALIGN_MODES:
            raise ValueError(f"align must be one of {', '.join(ALIGN_MODES)}, not '{settings.align}'")
        if settings.align_full not in FULL_ALIGNMENTS:
            raise ValueError(f"align_full must be one of {', '.join(FULL_ALIGNMENTS)}, not '{settings.align_full}'")
        if settings.align_race_mask and settings.align_race_mask not in MASK_KINDS:
            raise ValueError(f"race mask must be one of {', '.join(MASK_KINDS)}, not '{settings.align_race_mask}'")
        rotation, t_align, alignment, proxy_record, by_fast, pool_record = source_rotation, 0.0, None, {}, None, {}
        if settings.align == "refine":
            # the orientation given is the start: no candidates, no race, and no turn check, which
            # could turn the source 180 degrees; the polish and the search refine it
            from .align import Alignment

            rotation = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
            alignment = Alignment(rotation, float("nan"), [], 0)
            settings = replace(settings, align_turn_margin=0.0)
        elif (rotation is None and settings.align == "auto" and settings.align_proxy > 0 and method != "diffumatch"
                and max(source.n_verts, target.n_verts) > settings.align_proxy):
            t1 = time.perf_counter()
            rotation, proxy_record = _align_on_proxies(source, target, method, settings, prior, progress,
                                                       should_cancel)
            t_align = time.perf_counter() - t1
            progress = _scaled_progress(progress, PROXY_SHARE, 1.0)
        elif rotation is None and settings.align == "auto" and method == "diffumatch" and settings.align_full == "fast":
            t1 = time.perf_counter()
            by_fast = _align_by_fast_mode(source, target, settings, prior, progress, should_cancel)
            rotation, rivals = by_fast.rotation, _fast_rivals(by_fast, source, target, settings)
            if settings.align_full_refit:  # a rigid fit through the fast mode's map at k_final
                from .align import robust_rotation

                rotation = robust_rotation(source.verts[by_fast.p2p], target.verts, target.mass)
            if rivals:  # whole runs race; the fast mode has refitted every rotation, so no full-mode polish
                from .align import Alignment, MapDistortion

                alignment = Alignment(rotation, float("nan"), [], len(by_fast.align_race), rivals,
                                      MapDistortion(source, target))
                settings = replace(settings, align_polish_full=0)
            t_align = time.perf_counter() - t1
            progress = _scaled_progress(progress, FAST_ALIGN_SHARE, 1.0)
        elif rotation is None and settings.align == "auto":
            from .align import estimate_rotation

            t1 = time.perf_counter()
            if method == "diffumatch" and settings.align_probe_steps > 0:
                from .align import probe_rotation

                pooled = settings.align_full == "pooled"
                probe_share = POOL_PROBE_SHARE if pooled else 0.1

                def probe_progress(i, n):
                    if progress:
                        progress(f"aligning, candidate {i}/{n}", probe_share * i / n)

                alignment = probe_rotation(source, target, prior, settings, settings.align_probe_steps,
                                           probe_progress, should_cancel, race_ratio=settings.align_race_ratio)
                rotation = alignment.rotation
                if pooled:
                    pool_record = _pool_fast_rotation(alignment, source, target, settings, prior, progress,
                                                      should_cancel)
            else:
                # the cheap maps that rank the candidates use the resolvent mask whatever the method's:
                # on the first 18 rotated FAUST_r pairs the distilled mask's put a wrong rotation
                # first on 4, the resolvent's on 2 (docs/BENCHMARKS.md, "The race in the fast mode");
                # the full mode's cheap score (no probes) ranks its own candidate set
                full = method == "diffumatch"
                alignment = estimate_rotation(source, target, settings=settings, mask_kind="resolvent",
                                              should_cancel=should_cancel,
                                              candidates=settings.align_full_candidates if full
                                              else settings.align_candidates,
                                              n_race=1 if full else settings.align_fast_race)
                rotation = alignment.rotation
            t_align = time.perf_counter() - t1
            if progress:
                progress("align", 0.1)
        out = _run_and_race(source, target, method, settings, prior, rotation, alignment, progress, should_cancel)
        if rotation is not None:
            out.timings["align"] = t_align
        out.align_proxy, out.align_pool = proxy_record, pool_record
        if by_fast is not None:  # the alignment's records are the fast mode's, a race of whole runs its own
            out.align_full_race, out.align_full_race_winner = out.align_race, out.align_race_winner
            for key in ("align_race", "align_race_winner", "align_polish", "align_polish_kept", "align_turn",
                        "align_search", "align_search_kept", "align_rival", "align_proxy"):
                setattr(out, key, getattr(by_fast, key))
        from .align import MIRROR_THRESHOLD, orientation_score, unmirror

        out.orientation = orientation_score(source, target, out.p2p)
        if settings.mirror_check and out.orientation < MIRROR_THRESHOLD:
            t1 = time.perf_counter()
            fixed = unmirror(source, target, out.p2p, settings, should_cancel)
            if fixed is not None:
                out.fmap, out.p2p, out.orientation = fixed
                out.mirror_fixed = True
            out.timings["mirror_check"] = time.perf_counter() - t1
    else:
        raise ValueError(f"unknown method '{method}'; choose from {', '.join(METHODS)}")
    out.timings["total"] = time.perf_counter() - t0
    if progress:
        progress("done", 1.0)
    return out


def p2p_on_input_meshes(corr: Correspondence, source: PreparedShape, target: PreparedShape,
                        target_input_verts: np.ndarray | None = None) -> np.ndarray:
    """Express ``corr.p2p`` on the caller's (uncleaned) vertex indexing.

    Args:
        target_input_verts: (n_T_input, 3) the caller's target coordinates; needed
            only when cleaning dropped unreferenced target vertices, which then take
            the match of the nearest kept vertex.
    Returns:
        (n_T_input,) int64: input target vertex -> input source vertex.
    """
    vmap = target.mesh.vertex_map
    kept = vmap >= 0
    out = np.empty(vmap.shape[0], dtype=np.int64)
    out[kept] = source.mesh.input_index[corr.p2p[vmap[kept]]]
    if not kept.all():
        from scipy.spatial import cKDTree

        if target_input_verts is None:
            raise ValueError("target has unreferenced vertices: pass target_input_verts to place them")
        pts = np.asarray(target_input_verts, dtype=np.float64)
        kept_idx = np.flatnonzero(kept)
        nearest = cKDTree(pts[kept_idx]).query(pts[~kept])[1]
        out[~kept] = out[kept_idx[nearest]]
    return out
