"""Rigid pre-alignment and the orientation (mirror) check, without ground truth.

The zero-shot pipelines feed XYZ coordinates to DiffusionNet, so they assume the
two shapes share an orientation. :func:`estimate_rotation` finds a rotation R of
the source such that ``R @ x_source`` is expressed in the target's frame:

1. candidates: the proper rotations that map the source's principal axes onto
   the target's (axis permutations x sign flips with det = +1, 24 in all), keeping
   only the plausible ones (:func:`plausible_rotations`: axes of clearly different
   extent stay in order, so a standing figure's height axis maps to the target's;
   4 or 8 of the 24 for figures and animals, all 24 for a near-isotropic blob; with
   ``candidates="wide"`` also the swap of the two shorter axes and, where those are alike,
   the eighth turns about the longest, :func:`wide_rotations`);
2. each candidate gets a cheap map (small random DiffusionNet fed the rotated XYZ, the
   resolvent-masked 30x30 solve, ZoomOut 30->40, in :func:`estimate_rotation` on 1000
   farthest-point target samples only) and is scored by that map's metric
   distortion (:class:`MapDistortion`, biharmonic distances). Only the right
   orientation lets the XYZ features produce a near-isometric map; a 180-degree
   front/back swap gives a map that stays proper (it is consistent with *a* point
   map) but crosses the body. If no plausible candidate scores well, the other
   principal-axis candidates are scored too;
3. the best candidates are refined by a rigid fit through their map, robust to the pairs
   that a pose change moves (:func:`robust_rotation`; ICP-like; ``refine_rounds`` fits,
   kept while the distortion drops). The least distorted
   wins; with ``n_race`` > 1 the next distinct ones come back as runners-up, which the
   fast modes race by the coverage of their real maps (:func:`race_runners_up`,
   ``MatchSettings.align_fast_race``): the cheap maps of a person's front/back swap can be
   less distorted than the right candidate's;
4. before that race, the fast modes refit each candidate's rotation through its real map,
   a few times (:func:`polish_rotation`, ``MatchSettings.align_polish``): cheap maps leave
   a large pose change tilted, a real map is right on more of the body, and a tilted right
   candidate's rough map would lose the race to a clean front/back swap.

5. after the race, the fast modes check the kept map against its turned partner
   (:func:`turned_partner`): the map followed by the source's 180-degree self-turn about a
   principal axis (:func:`self_turns`), which makes a person's front/back swap the right map
   again. Coverage cannot tell the two apart, and a right candidate's own map can be rougher
   than the swap; the partner replaces the kept map if, refined to the final size, it mixes
   frequencies clearly less (:func:`map_frequency_mixing`, ``MatchSettings.align_turn_margin``);
6. a raced map far from the kept one then replaces it where it lays the target's extremities
   on source parts of their own rigid shape clearly better (:func:`map_extremity_misfit`,
   :func:`overrule_pick`, ``MatchSettings.align_race_extremity_margin``): a front/back swap
   lays a person's left hand on the right one, and no proper motion lays those on each other.

The properness residual ``||C_raw - C_proper||^2 / ||C_raw||^2`` scored the candidates
before; on articulated pairs it stays near 1 for every candidate and picked a wrong one
on 19 of the first 40 SCAPE_a pairs (docs/BENCHMARKS.md, alignment table).
The full mode can afford better maps, :func:`probe_rotation`: a short zero-shot run (the
real optimiser, ``probe_steps`` steps) per plausible candidate, whose map is scored by the
same distortion (its relative properness ``L_proper / ||C_raw||^2`` did this before and
picked a front/back swap on 2 of the first 10 SCAPE_a pairs that the distortion gets right);
when the cheap maps find no plausible candidate good, the two best others are probed too.
Ten probe steps can rank a head/tail swap of an animal first, so a runner-up whose probe
came close is run to the end as well, and the final map that reaches the most of the source
wins (:func:`race_runners_up`, ``MatchSettings.align_race_ratio`` and ``align_race_by``): a run
from a wrong orientation folds parts of the surface over one another.

:func:`orientation_score` tells an orientation-preserving map (> 0) from a mirrored
one (< 0) by the sign of mapped triangle normals against the source's normals. A map
that is clearly mirrored (below :data:`MIRROR_THRESHOLD`) is the right map composed with
the source's left/right symmetry; :func:`unmirror` composes it with that symmetry
(:func:`symmetry_map`) once more and keeps the result if it preserves orientation.
"""
from __future__ import annotations

import contextlib
import itertools
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from . import fmaps
from .diffusionnet import FeatureNetSettings
from .mesh import farthest_point_samples, mean_edge_length
from .pipeline import MatchSettings, check_cancel, ini_zoomout, initial_map, refine_map, shape_coefficients
from .spectral import PreparedShape, biharmonic_embedding, vertex_normals


@dataclass
class Alignment:
    """rotation (3, 3): apply to source coordinates; score: the map distortion of the chosen
    candidate (before the probe's final rigid refit); scores: the distortion of every candidate
    scored (plausible ones, plus the others when they were scored or probed too);
    n_candidates: how many that was; runners_up: rotations (3, 3) to race against the winner,
    best first, each refined like the winner: the probed candidates whose probe maps came close
    (full mode, :func:`probe_rotation`) or the next best refined candidates
    (:func:`estimate_rotation` with ``n_race`` > 1); distortion: the :class:`MapDistortion` that scored them, to
    score the runs' final maps with (:func:`race_runners_up`); wide: the race index (0:
    ``rotation``, k: ``runners_up[k - 1]``) of the candidate only the wide set holds, -1 where
    none races (:func:`estimate_rotation` with ``candidates="wide"``)."""

    rotation: np.ndarray
    score: float
    scores: list
    n_candidates: int
    runners_up: list = field(default_factory=list)
    distortion: "MapDistortion | None" = None
    wide: int = -1


def _area_centroid(shape: PreparedShape) -> np.ndarray:
    """(3,) the vertices' mean weighted by their areas (the mass)."""
    return (shape.mass[:, None] * shape.verts).sum(0) / shape.mass.sum()


def _principal_frame(shape: PreparedShape) -> tuple[np.ndarray, np.ndarray]:
    """(variances (3,), axes (3, 3) as columns), area-weighted, largest variance first."""
    x = shape.verts - _area_centroid(shape)
    w, v = np.linalg.eigh((shape.mass[:, None] * x).T @ x)
    return w[::-1], v[:, ::-1]


def principal_axes(shape: PreparedShape) -> np.ndarray:
    """(3, 3) area-weighted principal axes as columns (largest variance first), det +1."""
    v = _principal_frame(shape)[1].copy()
    if np.linalg.det(v) < 0:
        v[:, 2] *= -1
    return v


def candidate_rotations(source: PreparedShape, target: PreparedShape) -> list[np.ndarray]:
    """The 24 proper rotations taking source principal axes onto (permuted, signed) target axes."""
    Vs, Vt = principal_axes(source), principal_axes(target)
    out = []
    for perm in itertools.permutations(range(3)):
        P = np.eye(3)[list(perm)]
        for signs in itertools.product((1.0, -1.0), repeat=3):
            Q = np.diag(signs) @ P
            if np.linalg.det(Q) < 0:
                continue
            out.append(Vt @ Q @ Vs.T)
    return out


def _axes_alike(variances: tuple, i: int, j: int, ratio: float) -> bool:
    """Whether principal axes i and j have variances within ``ratio`` of each other on either
    shape (``variances``: the source's and the target's (3,) from :func:`_principal_frame`);
    then their order, and which way they point, is not to be trusted."""
    return any(max(w[i], w[j]) <= ratio * min(w[i], w[j]) for w in variances)


def plausible_rotations(source: PreparedShape, target: PreparedShape, ratio: float = 1.5) -> list[np.ndarray]:
    """The candidates of :func:`candidate_rotations` that only permute axes of similar extent.

    Two principal axes may swap only if their variances are within ``ratio`` of each other
    on the source or on the target; an axis much longer than the others (a figure's height,
    a quadruped's body length) always maps onto the corresponding target axis.
    """
    variances = (_principal_frame(source)[0], _principal_frame(target)[0])
    out, cands = [], candidate_rotations(source, target)
    # candidate_rotations lists, per axis permutation in this order, its 4 proper sign patterns
    for n, perm in enumerate(itertools.permutations(range(3))):
        if all(i == p or _axes_alike(variances, i, p, ratio) for i, p in enumerate(perm)):
            out.extend(cands[4 * n:4 * n + 4])
    return out


CANDIDATE_SETS = ("plausible", "wide")  # what estimate_rotation's cheap maps rank first


def wide_rotations(source: PreparedShape, target: PreparedShape, ratio: float = 1.5) -> list[np.ndarray]:
    """The plausible candidates (:func:`plausible_rotations`) and two kinds that a pose makes
    likely but the principal axes miss, for the cheap maps to rank.

    - The swap of the two shorter axes while the longest keeps its place: arms held forward
      or a bent body reorder a figure's width and depth. On rotated SCAPE_a 25 of the 190
      pairs have their only candidate within 30 degrees of the truth among these swaps.
    - Where the two shorter axes are alike on either shape (``ratio`` as in
      :func:`plausible_rotations`), their directions are arbitrary as well as their order,
      so the turns halfway between the quarter turns about the longest axis join (45
      degrees on from each): 24 of those 190 pairs, 18 of them with mesh055, whose two short
      axes are alike, have no principal-axis candidate within 30 degrees.

    With both, 180 of the 190 pairs have a candidate within 30 degrees, against 141 with the
    plausible ones alone.

    Returns the plausible candidates first, in their order, then the others; no repeats.
    """
    plausible = plausible_rotations(source, target, ratio)
    cands = candidate_rotations(source, target)
    # candidate_rotations lists the axis permutations in itertools order: (0, 1, 2) then (0, 2, 1)
    keep_long = cands[:8]
    out = list(plausible)

    def add(R):
        if not any(np.allclose(R, Q, atol=1e-9) for Q in out):
            out.append(R)

    for R in keep_long:
        add(R)
    if _axes_alike((_principal_frame(source)[0], _principal_frame(target)[0]), 1, 2, ratio):
        half = axis_turn(principal_axes(target)[:, 0], 45.0)
        for R in keep_long:
            add(half @ R)
    return out


def probe_rotation(source: PreparedShape, target: PreparedShape, prior, settings, probe_steps: int = 10,
                   progress=None, should_cancel=None, refine: bool = True, expand_above: float = 0.25,
                   n_extra: int = 2, race_ratio: float = MatchSettings.align_race_ratio,
                   n_race: int = 2) -> Alignment:
    """Choose the source rotation by short zero-shot runs from the candidates (see module doc).

    Each plausible candidate's probe map (its raw map after ``probe_steps`` steps, ZoomOut
    30 -> 60) is scored by its metric distortion (:class:`MapDistortion`); the least
    distorted wins. If no plausible candidate's cheap map (resolvent mask, as in
    :func:`estimate_rotation`) scores below ``expand_above``, the other principal-axis
    candidates get cheap maps too and the best ``n_extra`` of them are probed as well: a
    wrong candidate's probe map can look near-isometric (0.19 on FAUST_r 080->086, where
    the cheap maps say 0.41 against 0.04 for the right candidate, which is not among the
    plausible ones). The principal-axis candidates are only as good as the axes (pose
    changes tilt them by 20-30 degrees), so with ``refine`` the winner is corrected by a
    rigid Procrustes fit through its probe map, unless that fit turns it by more than 45
    degrees (then the map is too poor to trust).

    Ten steps do not always tell a head/tail swap of an animal from the right candidate
    (TOSCA_r cat1 -> cat6, rotated: the swap wins the probes; after the full runs its map's
    distortion is 0.146 against 0.105). So the candidates whose probe distortion is within ``race_ratio``
    of the winner's (at most ``n_race`` in all, winner included) come back as
    ``runners_up``, for the caller to run to the end and judge by their final maps
    (:func:`race_runners_up`).

    Args:
        settings: the pipeline's :class:`~diffumatch.pipeline.MatchSettings`; each probe runs
            ``probe_steps`` of its zero-shot settings (seed, network, losses).
        progress: optional ``progress(i, n)`` after each candidate.
    Returns:
        :class:`Alignment` whose ``scores`` are the probed candidates' distortions.
    """
    from .zeroshot import optimise_pair

    zs = replace(settings.zero_shot, seed=settings.seed, device=settings.device)
    probe = replace(zs, iterations=probe_steps, snapshots=(), stop_tol=0.0, final_map="raw")
    ops_s, ops_t = source.torch_ops(settings.device), target.torch_ops(settings.device)
    k_end = min(60, ops_s["evecs"].shape[1], ops_t["evecs"].shape[1])
    distortion = MapDistortion(source, target)
    cands = plausible_rotations(source, target)
    if n_extra > 0:  # probe maps of wrong candidates can look near-isometric; cheap ones less so
        cheap = _CheapScorer(source, target, settings, "resolvent", None, distortion, should_cancel)
        scored = cheap.score_candidates(cands, expand_above)
        others = sorted(scored[len(cands):], key=lambda c: c[0])
        cands = cands + [R for _, _, R in others[:n_extra]]
    scores, maps = [], []
    for i, R in enumerate(cands):
        res = optimise_pair(source, target, prior, probe, should_cancel=should_cancel, source_rotation=R)
        _, p2p = fmaps.zoomout(res.C12, ops_s["evecs"][:, :k_end], ops_t["evecs"][:, :k_end], ops_t["mass"],
                               k_end, step=10)
        maps.append(p2p.cpu().numpy())
        scores.append(distortion(maps[-1]))
        if progress is not None:
            progress(i + 1, len(cands))
    def refined(i):
        if not refine:
            return cands[i]
        R_fit = procrustes_rotation(source.verts[maps[i]], target.verts, target.mass)
        return R_fit if rotation_angle_deg(R_fit, cands[i]) <= 45.0 else cands[i]

    order = [int(i) for i in np.argsort(scores)]
    best = order[0]
    close = [i for i in order[1:max(n_race, 1)] if scores[i] <= race_ratio * scores[best]]
    return Alignment(refined(best), scores[best], scores, len(cands), [refined(i) for i in close], distortion)


RACE_CRITERIA = ("orientation", "distortion", "coverage", "rigidity", "mixing", "signatures", "extremity")
POLISH_CRITERIA = ("coverage", "rigidity")  # what the polish can keep its refits by (polish_rotation)
# the criteria that judge a smaller value better
LOWER_IS_BETTER = ("distortion", "rigidity", "mixing", "signatures", "extremity")


def _vertex_tree(shape: PreparedShape):
    """The k-d tree of ``shape.verts``, built once (memoised in ``shape.memo``): the judges
    query a benchmark shape's vertices again for every map and every pair it is in."""
    if "vertex tree" not in shape.memo:
        from scipy.spatial import cKDTree

        shape.memo["vertex tree"] = cKDTree(shape.verts)
    return shape.memo["vertex tree"]


def map_coverage(source: PreparedShape, p2p: np.ndarray) -> float:
    """Fraction of the source's area (its vertices' mass) that the target -> source map
    ``p2p`` (n_T,) reaches. A map from a wrong rigid orientation folds parts of the
    surface over one another, so some of the source is never reached; a right map of a
    similar resolution reaches most of it. In [0, 1]; compare only maps into one source."""
    hit = np.zeros(source.n_verts, dtype=bool)
    hit[p2p] = True
    return float(source.mass[hit].sum() / max(float(source.mass.sum()), 1e-30))


def map_rigidity(source: PreparedShape, target: PreparedShape, p2p: np.ndarray, n_samples: int = 1000,
                 verts_per_patch: float = 1.0 / 80.0) -> float:
    """How far the target -> source map ``p2p`` (n_T,) is from moving each small patch rigidly.

    Around each of ``n_samples`` farthest-point target samples, the patch of its nearest
    target vertices (a ``verts_per_patch`` share of them: 62 of FAUST_r's 5,000) and their
    images are fitted by a proper rigid motion (Kabsch, area-weighted); the patch's value is
    the rms residual over its rms radius. The median over the samples is returned: 0 when
    every patch moves rigidly, about 1 when the images are scrambled at the patch's scale.
    A pose change moves small patches rigidly, so a right map between two poses scores low.
    A person's front/back swap stays near-isometric (:class:`MapDistortion` cannot tell it),
    but it must bend the face onto the back of the head and the toes onto the heels. As the
    fast race's judge it beats coverage on rotated people and loses on TOSCA_r's cats, whose
    head/tail swaps move patches as rigidly as the right maps (docs/BENCHMARKS.md,
    "Polishing every candidate"). Compare only maps between the same two shapes.
    """
    k = int(np.clip(round(target.n_verts * verts_per_patch), 4, 512))
    key = ("rigidity patches", n_samples, k)
    if key not in target.memo:
        idx, _ = target.quadrature_samples(n_samples)
        patches = _vertex_tree(target).query(target.verts[idx], min(k, target.n_verts))[1]
        x = target.verts[patches]  # (s, k, 3)
        w = target.mass[patches] / target.mass[patches].sum(1, keepdims=True)
        xc = x - np.einsum("sk,ski->si", w, x)[:, None]
        target.memo[key] = (patches, w, xc, np.einsum("sk,ski,ski->s", w, xc, xc))
    patches, w, xc, radius_sq = target.memo[key]
    y = source.verts[p2p[patches]]
    yc = y - np.einsum("sk,ski->si", w, y)[:, None]
    U, _, Vt = np.linalg.svd(np.einsum("sk,ski,skj->sij", w, xc, yc))  # x @ R ~ y, R = U D Vt
    D = np.ones((len(patches), 3))
    D[:, 2] = np.sign(np.linalg.det(U @ Vt))
    R = np.einsum("sij,sj,sjk->sik", U, D, Vt)
    residual_sq = np.einsum("sk,ski->s", w, (np.einsum("ski,sij->skj", xc, R) - yc) ** 2)
    return float(np.median(np.sqrt(residual_sq / np.maximum(radius_sq, 1e-30))))


def map_signature_discrepancy(source: PreparedShape, target: PreparedShape, p2p: np.ndarray) -> float:
    """How far the target -> source map ``p2p`` (n_T,) is from preserving wave-kernel signatures.

    The target-area-weighted mean distance between each target vertex's signature and its
    image's (:func:`~diffumatch.spectral.wave_kernel_signatures`), each energy scaled by the
    root mean square of that signature over both shapes, so every energy weighs alike. A
    person's front/back swap is close to an isometry of the body taken as cylinders, and
    coverage cannot tell it from the right map; but it sends the face onto the back of the
    head and the toes onto the heels, whose signatures differ at the higher energies. A rough
    right map differs too, though: as the fast race's only judge (without the mixing
    overrule) the first 24 rotated SCAPE_a pairs give 7.03 against 5.30 for the defaults,
    because on mesh052 -> mesh054 it keeps a clean swap (50.05 at the race's size) over a
    rough right map (16.28) that the defaults keep and polish to 1.60. On the race maps of all
    190 pairs it keeps 12.40 at the race's size against 12.86, 7 pairs better by more than 5
    and 5 worse (docs/BENCHMARKS.md, "Judging the race by wave-kernel signatures"). So it is
    recorded for every raced map, and not the default.
    Lower is better; compare only maps between the same two shapes.
    """
    from .spectral import wave_kernel_signatures

    f_s, f_t = wave_kernel_signatures(source), wave_kernel_signatures(target)
    w_s, w_t = source.mass / source.mass.sum(), target.mass / target.mass.sum()
    scale = np.sqrt(0.5 * (w_s @ f_s ** 2 + w_t @ f_t ** 2))  # (n_energies,)
    scale = np.where(scale > 0, scale, 1.0)
    gap = np.linalg.norm((f_t - f_s[p2p]) / scale, axis=1)
    return float(w_t @ gap)


def map_frequency_mixing(source: PreparedShape, target: PreparedShape, p2p: np.ndarray, k_start: int,
                         k_end: int, step: int = 5, *, n_samples: int = 2000, band: float = 0.03) -> float:
    """How much the target -> source map ``p2p`` (n_T,) mixes frequencies once refined.

    The map's (k_start, k_start) functional map is refined by ZoomOut to ``k_end``, ``step``
    functions at a time (its intermediate point maps on ``n_samples`` target samples, as
    ``MatchSettings.zoomout_samples`` does), and the share of that map's energy outside the
    band where the two shapes' eigenvalues agree (``|log lambda_T,i - log lambda_S,j| <= band``,
    constants left out) is returned: an isometry commutes with the Laplacians, so it sends each eigenfunction to ones
    of the same frequency. A person's front/back swap is the right map through the body's
    two near-reflective symmetries, close to an isometry of the body taken as cylinders and so
    as proper, covering and undistorted as the right map at the race's size; it is no
    symmetry of the face, hands and feet, which only the higher frequencies resolve, so its
    refined map spreads over other frequencies. In [0, 1]; compare only maps between the same
    two shapes.
    """
    k_end = min(k_end, source.evecs.shape[1], target.evecs.shape[1])
    k_start = min(k_start, k_end)
    log_t = np.log(np.maximum(target.evals[1:k_end], 1e-12))
    log_s = np.log(np.maximum(source.evals[1:k_end], 1e-12))
    outside = torch.as_tensor(np.abs(log_t[:, None] - log_s[None]) > band)  # (k_end - 1, k_end - 1)
    ops_s, ops_t = source.torch_ops(), target.torch_ops()
    C = fmaps.p2p_to_fmap(torch.as_tensor(p2p), ops_s["evecs"][:, :k_start], ops_t["evecs"][:, :k_start],
                          ops_t["mass"])
    # sampled only where there are more samples than basis functions, as sampled ZoomOut needs
    zoomout = MatchSettings(zoomout_step=step, zoomout_samples=n_samples if n_samples > k_end else 0)
    C, _ = refine_map(C, source, target, zoomout, k_end=k_end, final_p2p=False)
    energy = C[1:, 1:] ** 2
    return float(energy[outside].sum() / energy.sum().clamp_min(1e-30))


def _extremity_patches(target: PreparedShape, radius: float, share: float, n_centres: int, k_embed: int,
                       seed: int) -> tuple[np.ndarray, list]:
    """The target side of :func:`map_extremity_misfit`: (c,) centre vertices drawn (``seed``)
    from the ``share`` of target vertices farthest out in the biharmonic embedding's first
    ``k_embed`` coordinates, and per centre its patch, the target vertices within ``radius``.
    Memoised in ``target.memo``."""
    key = ("extremity patches", radius, share, n_centres, k_embed, seed)
    if key not in target.memo:
        embed = biharmonic_embedding(target)[:, :k_embed]
        reach = (embed * embed).sum(1)  # (n_T,) far from the body's middle: hands, feet, head, tail, ears
        n_far = max(1, int(round(share * target.n_verts)))
        far = np.argsort(-reach, kind="stable")[:n_far]
        rng = np.random.default_rng(seed)
        centres = np.sort(rng.choice(far, size=min(n_centres, n_far), replace=False))
        patches = _vertex_tree(target).query_ball_point(target.verts[centres], radius)
        target.memo[key] = (centres, [np.asarray(p, dtype=np.int64) for p in patches])
    return target.memo[key]


def map_extremity_misfit(source: PreparedShape, target: PreparedShape, p2p: np.ndarray, *, radius: float = 0.1,
                         share: float = 0.05, n_centres: int = 300, k_embed: int = 30, seed: int = 0,
                         min_points: int = 8) -> float:
    """How badly the target -> source map ``p2p`` (n_T,) lands the target's extremities on
    source parts of the same rigid shape.

    Centres are drawn from the target's extremities (:func:`_extremity_patches`: the vertices
    farthest out in biharmonic distance, a ``share`` of them). For each centre c, the target
    patch P (vertices within ``radius``, in the normalised unit-area frame) and its images
    ``p2p[P]`` fix a proper rigid motion (area-weighted Kabsch); the source patch Q, the source
    vertices within ``radius`` of c's image, is moved by it, and the patch's value is the
    symmetric mean nearest-neighbour distance between the moved Q and P, over ``2 * radius``
    (1 where either patch has fewer than ``min_points`` vertices). The mean over the centres is
    returned; lower is better.

    A person's front/back swap is a 180-degree turn about the height axis: it lands the left
    hand on the right one and the face on the back of the head. Coverage, mixing and
    signatures can rank it above a rough right map (docs/BENCHMARKS.md, "Judging the race by
    the shape of the extremities"), but a left hand is the mirror image of the right, and no
    proper rigid motion lays one on the other. Patches away from the extremities do not tell:
    there the swap is a clean map of a near-cylinder. Compare only maps between the same two
    shapes.
    """
    from scipy.spatial import cKDTree

    centres, patches = _extremity_patches(target, radius, share, n_centres, k_embed, seed)
    images = _vertex_tree(source).query_ball_point(source.verts[p2p[centres]], radius)
    values = np.ones(len(centres))
    for i, (P, Q) in enumerate(zip(patches, images)):
        if len(P) < min_points or len(Q) < min_points:
            continue
        y, x, w = target.verts[P], source.verts[p2p[P]], target.mass[P]
        R = procrustes_rotation(x, y, w)
        wn = w / w.sum()
        moved = (source.verts[Q] - (wn[:, None] * x).sum(0)) @ R.T + (wn[:, None] * y).sum(0)
        to_target = cKDTree(y).query(moved)[0].mean()
        to_source = cKDTree(moved).query(y)[0].mean()
        values[i] = (to_target + to_source) / (2.0 * radius)
    return float(values.mean()) if len(values) else 1.0


def maps_apart(source: PreparedShape, target: PreparedShape, p2p_a: np.ndarray, p2p_b: np.ndarray) -> float:
    """How far apart two target -> source maps ``p2p_a``, ``p2p_b`` (n_T,) send the target:
    the target-area-weighted mean straight-line distance between their images on the source,
    over the square root of the source's area. A person's front/back swap of a map is about
    0.2-0.5 away from it; two maps from candidate rotations a few tens of degrees apart that
    both land the right way round are nearer, about 0.1 (docs/BENCHMARKS.md, "Only a swap may
    overrule the race")."""
    gap = np.linalg.norm(source.verts[p2p_a] - source.verts[p2p_b], axis=1)
    w = target.mass / max(float(target.mass.sum()), 1e-30)
    return float((w * gap).sum() / np.sqrt(max(source.area, 1e-30)))


def map_judge(by: str, source: PreparedShape, target: PreparedShape, p2p: np.ndarray,
              mixing_k: tuple | None = None) -> float:
    """One race criterion of a target -> source map that needs no :class:`Alignment`:
    ``orientation``, ``coverage``, ``rigidity``, ``signatures`` (:func:`map_signature_discrepancy`),
    ``extremity`` (:func:`map_extremity_misfit`), or
    ``mixing`` (with ``mixing_k`` = (k_start, k_end) or (k_start, k_end, ZoomOut step),
    :func:`map_frequency_mixing`'s arguments)."""
    if by == "orientation":
        return orientation_score(source, target, p2p)
    if by == "coverage":
        return map_coverage(source, p2p)
    if by == "rigidity":
        return map_rigidity(source, target, p2p)
    if by == "signatures":
        return map_signature_discrepancy(source, target, p2p)
    if by == "extremity":
        return map_extremity_misfit(source, target, p2p)
    if by == "mixing":
        if mixing_k is None:
            raise ValueError("judging by mixing needs mixing_k = (k_start, k_end)")
        return map_frequency_mixing(source, target, p2p, *mixing_k)
    raise ValueError(f"no map criterion '{by}'")


def map_judges(alignment: Alignment, source: PreparedShape, target: PreparedShape, p2p: np.ndarray,
               mixing_k: tuple | None = None) -> dict:
    """Every race criterion of one target -> source map: ``distortion`` (needs
    ``alignment.distortion``), ``orientation``, ``coverage``, ``rigidity``, ``signatures``,
    ``extremity``, and with ``mixing_k`` (as :func:`map_judge` takes it) ``mixing``
    (:func:`map_frequency_mixing`, a ZoomOut)."""
    names = ("orientation", "coverage", "rigidity", "signatures", "extremity")
    names += ("mixing",) if mixing_k is not None else ()
    return {"distortion": alignment.distortion(p2p), **{c: map_judge(c, source, target, p2p, mixing_k) for c in names}}


def best_judged(runs: list, by: str) -> int:
    """The index of the best of ``runs`` (dicts holding the criterion ``by``); of equal ones the first."""
    values = np.array([r[by] for r in runs])
    return int(np.argmin(values) if by in LOWER_IS_BETTER else np.argmax(values))


def overrule_pick(race: list, winner: int, *, by: str, margin: float, apart: float,
                  below: float | None = None) -> int:
    """The race's pick ``winner`` after a second judge ``by`` (lower is better: ``mixing`` or
    ``extremity``): of the runs in ``race`` (dicts with ``by`` and ``apart``, their map's
    :func:`maps_apart` from the pick's) at least ``apart`` from the pick, the best judged one
    replaces the pick if it is better by more than ``margin``. Only a map that far from the
    pick is a candidate: two maps of the right way round, a few tens of degrees apart, differ
    by as much with no swap to tell. With ``below``, only a run judged below that value is a
    candidate: a judge that is right on the shapes it fits well (the extremity misfit on
    people) may still rank two failed maps, or a cat's maps, at random.

    ``mixing``: a person's front/back swap of the right map covers as much of the source, but
    its map refined to the final size mixes more (two right maps: FAUST_r 081 -> 098, learned
    mask, 0.7965 for a map 52.8 degrees off, 0.8174 for the right one, 0.096 apart).
    ``extremity`` (:func:`map_extremity_misfit`): a swap lays each hand on the other and the
    face on the back of the head, which no proper rigid motion of the patch mends."""
    if by not in LOWER_IS_BETTER:
        raise ValueError(f"a pick is overruled by a lower-is-better judge, not '{by}'")
    far = [k for k, r in enumerate(race) if r["apart"] >= apart
           and (below is None or r[by] < below)]
    if not far:
        return winner
    best = far[best_judged([race[k] for k in far], by)]
    return best if race[best][by] < race[winner][by] - margin else winner


def self_turns(shape: PreparedShape) -> list:
    """The shape's self-maps through a 180-degree turn about each principal axis: 3 of
    (H (3, 3) the turn, (n,) self-map), vertex i going to the vertex nearest to where the turn
    (about the area centroid) takes it. On a figure, the turn about its height axis is its
    front/back swap; on a quadruped standing, the turn about the vertical is its head/tail
    swap. Memoised in ``shape.memo`` (a benchmark source meets many targets)."""
    if "self turns" not in shape.memo:
        axes = principal_axes(shape)
        centre = _area_centroid(shape)
        tree, turns = _vertex_tree(shape), []
        for k in range(3):
            H = axes @ np.diag(np.where(np.arange(3) == k, 1.0, -1.0)) @ axes.T  # det +1
            turns.append((H, tree.query((shape.verts - centre) @ H.T + centre)[1]))
        shape.memo["self turns"] = turns
    return shape.memo["self turns"]


def refined_self_turn(shape: PreparedShape, axis: int, settings, k_end: int) -> np.ndarray:
    """(n,) the self-turn about principal axis ``axis`` (:func:`self_turns`) refined as a
    self-map by ZoomOut from ``settings.k_init`` to ``k_end`` (``settings``' step and
    sampling): the nearest vertices to the turned ones are a rough map where a pose is not
    symmetric. Memoised in ``shape.memo``."""
    key = ("refined self turn", axis, settings.k_init, k_end, settings.zoomout_step, settings.zoomout_samples)
    if key not in shape.memo:
        shape.memo[key] = _refined_from_p2p(shape, shape, self_turns(shape)[axis][1], settings, k_end)[2]
    return shape.memo[key]


def _refined_from_p2p(source: PreparedShape, target: PreparedShape, p2p: np.ndarray, settings, k_end: int):
    """(C0 (k_init, k_init), C (k_end, k_end) tensors, p2p (n_T,)): the point map ``p2p``
    (n_T,) taken to a (k_init, k_init) functional map C0 and refined by ZoomOut to ``k_end``."""
    dev, k0 = settings.device, settings.k_init
    ops_s, ops_t = source.torch_ops(dev), target.torch_ops(dev)
    C0 = fmaps.p2p_to_fmap(torch.as_tensor(p2p, device=dev), ops_s["evecs"][:, :k0], ops_t["evecs"][:, :k0],
                           ops_t["mass"])
    C, new = refine_map(C0, source, target, settings, k_end=k_end)
    return C0, C, new.cpu().numpy().astype(np.int64)


def turned_partner(source: PreparedShape, target: PreparedShape, p2p: np.ndarray, settings, k_end: int,
                   should_cancel=None) -> dict:
    """The map's turned partner: the target -> source map ``p2p`` (n_T,) followed by the one
    of the source's three 180-degree self-turns (:func:`self_turns`) that leaves the
    composition covering the most of the source (:func:`map_coverage`), that turn refined
    (:func:`refined_self_turn`), and the composition refined by ZoomOut from
    ``settings.k_init`` to ``k_end``. A person's front/back swap of the right map, turned
    about the height axis, is the right map again; and where the right rotation's own map is
    rough (a large pose change), the turned swap is often the cleaner right map: rotated
    FAUST_r 082 -> 093, learned mask, the race kept a swap at 51.9 whose turned partner is at
    2.3, while the right candidates' own maps were at 9.0 and 9.2 (docs/BENCHMARKS.md, "The
    turned partner of the kept map").

    Returns:
        dict with ``axis`` (the principal axis turned about), ``turn`` (3, 3) the turn of
        the source, ``fmap_init`` (k_init, k_init) and ``fmap`` (k_end, k_end) tensors, ``p2p``
        (n_T,) and its ``coverage``.
    """
    turns = self_turns(source)
    # only the best covering composition is refined: a turn about a wrong axis folds the map
    axis = int(np.argmax([map_coverage(source, sigma[p2p]) for _, sigma in turns]))
    sigma = refined_self_turn(source, axis, settings, k_end)
    check_cancel(should_cancel)
    C0, C, new = _refined_from_p2p(source, target, sigma[p2p], settings, k_end)
    return {"axis": axis, "turn": turns[axis][0], "fmap_init": C0, "fmap": C, "p2p": new,
            "coverage": map_coverage(source, new)}


def race_runners_up(first, alignment: Alignment, run, source: PreparedShape, target: PreparedShape,
                    *, by: str, mixing_k: tuple | None = None) -> tuple[int, list]:
    """Run the full method from each of ``alignment.runners_up`` and judge the final maps.

    ``by`` is one of :data:`RACE_CRITERIA` (``MatchSettings.align_race_by`` holds the default).
    ``by="coverage"`` keeps the map that reaches the most of the source
    (:func:`map_coverage`): a run from a wrong rigid orientation folds parts of the surface
    over one another, so it leaves more of the source unreached (FAUST_r 080 -> 097, a
    person's front/back swap: 0.7609 swapped against 0.7785 right). ``by="orientation"``
    keeps the map with the highest :func:`orientation_score`, the sign of the folded
    triangles; it separates an animal's head/tail swap (TOSCA_r cat1 -> cat6: 0.372 against
    0.622) but picked the swap on FAUST_r 080 -> 097 (0.684 against 0.642).
    ``by="distortion"`` keeps the least distorted map, which cannot tell a person's
    front/back swap from the right map (FAUST_r 080 -> 092: 0.1433 swapped against 0.1432
    right). ``by="rigidity"`` keeps the map that moves small patches most rigidly
    (:func:`map_rigidity`). ``by="mixing"`` keeps the map whose ZoomOut from its size
    ``mixing_k[0]`` to ``mixing_k[1]`` mixes frequencies least (:func:`map_frequency_mixing`).
    ``by="signatures"`` keeps the map that best preserves wave-kernel signatures
    (:func:`map_signature_discrepancy`).
    Figures: docs/BENCHMARKS.md, "Racing the runner-up" and "Polishing every candidate".

    Args:
        first: the result (with a ``p2p`` (n_T,) attribute) of the run from ``alignment.rotation``.
        run: ``run(k, rotation) -> result`` of the same kind, for runner-up k = 1, 2, ...
    Returns:
        (winner, runs): the index of the kept run, and per run (the first run's first) a dict
        with its ``rotation`` (3, 3), ``result``, and its final map's judges
        (:func:`map_judges`: ``distortion``, ``orientation``, ``coverage``, ``rigidity``, ``signatures``, and
        ``mixing`` with ``mixing_k``).
    """
    if by not in RACE_CRITERIA:
        raise ValueError(f"race criterion must be one of {', '.join(RACE_CRITERIA)}, not '{by}'")
    if by == "mixing" and mixing_k is None:
        raise ValueError("judging by mixing needs mixing_k = (k_start, k_end)")

    def judged(R, result):
        return {"rotation": R, "result": result, **map_judges(alignment, source, target, result.p2p, mixing_k)}

    runs = [judged(alignment.rotation, first)]
    runs += [judged(R, run(k, R)) for k, R in enumerate(alignment.runners_up, 1)]
    return best_judged(runs, by), runs


def polish_rotation(first, rotation: np.ndarray, run, source: PreparedShape, target: PreparedShape,
                    *, rounds: int, min_deg: float, robust_iterations: int = 5,
                    keep_by: str = "coverage") -> tuple[int, list]:
    """Refit the kept rotation through its own real map, up to ``rounds`` times.

    The candidates were refined through cheap maps, which a large pose change leaves tilted:
    on rotated FAUST_r 081 -> 098 the race kept a rotation 35.5 degrees off. A real map is
    right on more of the body, so a robust rigid fit through it (:func:`robust_rotation`,
    every target vertex weighted by its area) turns the source nearer the right rotation; the
    map from there is better again. Each round fits through the latest run's map and runs the
    method from the fit. It stops early when a fit turns the source by less than ``min_deg``
    (the map has settled). Refits through maps of non-isometric pairs can also move off, so
    the best run by ``keep_by`` is kept: ``"coverage"``, the run whose map reaches the most of
    the source (:func:`map_coverage`), or ``"rigidity"``, the run whose map moves small
    patches most rigidly (:func:`map_rigidity`); of equal ones the later.

    Args:
        first: the result (``p2p`` (n_T,) attribute) of the run from ``rotation`` (3, 3).
        run: ``run(k, rotation) -> result`` of the same kind, for polish round k = 1, 2, ...
    Returns:
        (kept, runs): the index of the kept run, and per run (the first's first) a dict with
        its ``rotation``, ``result``, its map's ``coverage`` and ``rigidity``, and ``turn_deg``, the
        angle of the fit made from its map (0 for the last run when all ``rounds`` ran: no fit
        followed it).
    """
    if keep_by not in POLISH_CRITERIA:
        raise ValueError(f"polish criterion must be one of {', '.join(POLISH_CRITERIA)}, not '{keep_by}'")

    def judged(R, result):
        return {"rotation": R, "result": result, "coverage": map_coverage(source, result.p2p),
                "rigidity": map_rigidity(source, target, result.p2p)}

    runs = [judged(rotation, first)]
    for k in range(1, rounds + 1):
        last = runs[-1]
        R = robust_rotation(source.verts[last["result"].p2p], target.verts, target.mass, robust_iterations)
        last["turn_deg"] = rotation_angle_deg(last["rotation"], R)
        if last["turn_deg"] < min_deg:
            break
        result = run(k, R)
        runs.append(judged(R, result))
    runs[-1].setdefault("turn_deg", 0.0)
    return len(runs) - 1 - best_judged(runs[::-1], keep_by), runs  # a tie goes to the later fit


SEARCH_AXES = np.vstack([np.eye(3), -np.eye(3)])  # (6, 3) the turns a search step tries: about +-x, +-y, +-z


def axis_turn(axis: np.ndarray, degrees: float) -> np.ndarray:
    """(3, 3) the rotation by ``degrees`` about the unit ``axis`` (3,) (Rodrigues)."""
    a = np.radians(degrees)
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * (K @ K)


def search_rotation(rotation: np.ndarray, coverage: float, run, source: PreparedShape, *,
                    degrees: tuple, max_runs: int) -> tuple[int, list]:
    """Hill-climb the source rotation by the coverage of its map (:func:`map_coverage`).

    Each step turns the best rotation so far by ``degrees[i]`` about each of the target
    frame's six axis directions (:data:`SEARCH_AXES`), runs the method from each, and moves
    to the best covering one if it covers more than the best so far; when none does, the
    next, smaller angle of ``degrees`` is tried. After a move, the turn straight back (the
    opposite direction, same angle) is skipped: it is the rotation the step came from, whose
    map was run and covers less. At most ``max_runs`` runs in all.

    Why not the rigid refits of :func:`polish_rotation` alone: between two poses of a figure
    the rotation whose map is best is not the rigid fit through the map. On FAUST_r 087 -> 098
    (aligned data) the map from the identity is at 3.4 (x100, race size), and the refits from
    there walk away, 19-32 degrees, to 8.1-17.0; the ground-truth landmarks' fit gives 17.3.
    Around a right rotation coverage ranks the maps well: over 10-30 degree turns of the
    identity on seven large-pose FAUST_r pairs the best covering map averages 4.74 against
    7.09 for the identity's and 4.70 for the best (docs/BENCHMARKS.md, "Searching the kept
    rotation by coverage").

    Args:
        rotation: (3, 3) the start, whose map covers ``coverage`` of the source.
        run: ``run(k, rotation) -> result`` (``p2p`` (n_T,) attribute), for search run k = 1, 2, ...
    Returns:
        (kept, runs): the index of the best covering run (-1: none covered more than the
        start), and per run a dict with its ``rotation``, ``result``, ``coverage``, ``degrees``
        (the step's angle) and ``axis`` (its row of :data:`SEARCH_AXES`).
    """
    runs, best, best_coverage = [], -1, coverage
    n_axes = len(SEARCH_AXES)
    for deg in degrees:
        while len(runs) < max_runs:
            start = runs[best]["rotation"] if best >= 0 else rotation
            # the turn back to where the last move came from: rows i and i + 3 are opposite axes
            back = (runs[best]["axis"] + n_axes // 2) % n_axes if best >= 0 and runs[best]["degrees"] == deg else -1
            step = []
            for i in [i for i in range(n_axes) if i != back][:max_runs - len(runs)]:
                R = axis_turn(SEARCH_AXES[i], deg) @ start
                result = run(len(runs) + 1, R)
                runs.append({"rotation": R, "result": result, "coverage": map_coverage(source, result.p2p),
                             "degrees": float(deg), "axis": i})
                step.append(len(runs) - 1)
            top = max(step, key=lambda i: runs[i]["coverage"])
            if runs[top]["coverage"] <= best_coverage:
                break  # no turn of this size helps: try the next, smaller one
            best, best_coverage = top, runs[top]["coverage"]
    return best, runs


def rotation_angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    """Angle (degrees) of the rotation taking A to B."""
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1.0) / 2.0, -1.0, 1.0))))


class MapDistortion:
    """Metric distortion of target -> source point maps: how far a map is from an isometry.

    ``distortion(p2p) = mean_ij |d_S(p2p(i), p2p(j)) - d_T(i, j)| / mean_ij d_T(i, j)`` over
    ``n_samples`` farthest-point samples i, j of the target, with biharmonic distances
    (:func:`~diffumatch.spectral.biharmonic_embedding`, unit-area shapes). It is intrinsic,
    so it tells a map that follows the body (small) from one that crosses it: a 180-degree
    front/back swap of a figure keeps the properness residual low but not the distances.
    """

    def __init__(self, source: PreparedShape, target: PreparedShape, n_samples: int = 200):
        self.emb_source = biharmonic_embedding(source)
        emb_t = biharmonic_embedding(target)
        self.samples = farthest_point_samples(target.verts, n_samples)
        self.d_target = _pairwise(emb_t[self.samples])
        self._scale = max(float(self.d_target.mean()), 1e-30)

    def __call__(self, p2p: np.ndarray) -> float:
        """p2p (n_T,) target -> source. Returns the relative distortion (0 for an isometry)."""
        return self.of_images(p2p[self.samples])

    def of_images(self, images: np.ndarray) -> float:
        """The distortion from the images (n_samples,) of ``self.samples`` alone (source vertices)."""
        d_source = _pairwise(self.emb_source[images])
        return float(np.abs(d_source - self.d_target).mean() / self._scale)


def _pairwise(x: np.ndarray) -> np.ndarray:
    """(s, s) Euclidean distances between the rows of x (s, d)."""
    sq = (x * x).sum(1)
    return np.sqrt(np.maximum(sq[:, None] + sq[None, :] - 2.0 * x @ x.T, 0.0))


def _centred(pts: np.ndarray, w: np.ndarray) -> np.ndarray:
    """pts (n, 3) minus their mean under weights w (n,) that sum to 1."""
    return pts - (w[:, None] * pts).sum(0)


def procrustes_rotation(src_pts: np.ndarray, tgt_pts: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(3, 3) proper rotation R minimising sum_i w_i |R s_i - t_i|^2 (centred, Kabsch)."""
    w = weights / weights.sum()
    s, t = _centred(src_pts, w), _centred(tgt_pts, w)
    U, _, Vt = np.linalg.svd((w[:, None] * t).T @ s)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def robust_rotation(src_pts: np.ndarray, tgt_pts: np.ndarray, weights: np.ndarray,
                    iterations: int = 5) -> np.ndarray:
    """(3, 3) proper rotation fitted like :func:`procrustes_rotation`, robust to outliers.

    Iteratively reweighted: after each fit, pair i's weight becomes
    ``w_i / (1 + (r_i / c)^2)^2`` (Geman-McClure), r_i its residual distance after the fit
    and c the median residual. A map between two poses of a figure is right on most of the
    body, but where limbs moved their pairs pull a least-squares fit off: on rotated FAUST_r
    080 -> 088 the plain fit through the cheap map ends 13.5 degrees from the ground-truth
    rotation and this one 8.6 (docs/BENCHMARKS.md, alignment).
    ``iterations`` = 0 is the plain fit.
    """
    R, w = procrustes_rotation(src_pts, tgt_pts, weights), weights
    for _ in range(iterations):
        wn = w / w.sum()  # the centroids of the fit just made
        r = np.linalg.norm(_centred(src_pts, wn) @ R.T - _centred(tgt_pts, wn), axis=1)
        scale = max(float(np.median(r)), 1e-12)
        w = weights / (1.0 + (r / scale) ** 2) ** 2
        R = procrustes_rotation(src_pts, tgt_pts, w)
    return R


class _CheapScorer:
    """``scorer(R) -> (distortion, p2p)`` of the cheap map for source rotation R.

    With ``n_samples`` = 0, p2p is the whole (n_T,) target -> source map. With ``n_samples``
    > 0 the cheap map's ZoomOut runs on that many farthest-point target samples
    (:meth:`~diffumatch.spectral.PreparedShape.quadrature_samples`) and p2p (n_samples,) holds
    their images only: the distortion needs the images of its own 200 farthest-point samples,
    which are the first 200 of these (same greedy order from vertex 0), and the rigid refit
    weights the samples by the area they stand for. ``fit_points()`` gives the target points
    and weights that p2p is indexed by.
    """

    def __init__(self, source, target, settings, mask_kind: str, prior, distortion: MapDistortion,
                 should_cancel=None, k_end: int = 40, n_samples: int = 0):
        self.source, self.target, self.prior, self.distortion = source, target, prior, distortion
        self.mask_kind, self.should_cancel = mask_kind, should_cancel
        self.k_end = min(k_end, source.evecs.shape[1], target.evecs.shape[1])
        # a distilled mask from 32 noisy samples is enough to rank candidates
        self.settings = replace(settings, mask_samples=min(settings.mask_samples, 32))
        # a small network is enough too, and it keeps the forward passes cheap
        self.net = FeatureNetSettings(width=32, blocks=2, out=64, k_eig=64).build(settings.seed)
        self.net = self.net.to(settings.device).eval()
        self.A_t = shape_coefficients(self.net, target, settings.k_init, settings.device)
        self.samples = None
        if 0 < n_samples < target.n_verts:
            idx, w = target.quadrature_samples(max(n_samples, len(distortion.samples), self.k_end + 1))
            position = {int(v): i for i, v in enumerate(idx)}
            if not all(int(v) in position for v in distortion.samples):
                raise ValueError("the distortion's samples must be among the cheap maps' samples")
            self.samples = (idx, w, np.array([position[int(v)] for v in distortion.samples]))

    def fit_points(self) -> tuple[np.ndarray, np.ndarray]:
        """(target points (n, 3), weights (n,)) that this scorer's p2p maps, for the rigid refit."""
        if self.samples is None:
            return self.target.verts, self.target.mass
        return self.target.verts[self.samples[0]], self.samples[1]

    def __call__(self, R: np.ndarray):
        check_cancel(self.should_cancel)
        s = self.settings
        A_s = shape_coefficients(self.net, self.source, s.k_init, s.device, R)
        C = initial_map(self.mask_kind, A_s, self.A_t, self.source, self.target, s, self.prior)
        if self.samples is None:
            p2p = refine_map(C, self.source, self.target, s, k_end=self.k_end)[1].cpu().numpy()
            return self.distortion(p2p), p2p
        idx, w, at_distortion_samples = self.samples
        ops_s, ops_t = self.source.torch_ops(s.device), self.target.torch_ops(s.device)
        phi_t = ops_t["evecs"][torch.as_tensor(idx, device=s.device)]  # (m, k): the samples' rows only,
        # so the sampled ZoomOut's sample indices are 0..m-1 and its final point map is of the samples too
        C, _ = fmaps.zoomout(C, ops_s["evecs"], phi_t, None, self.k_end, s.zoomout_step, final_p2p=False,
                             samples=(torch.arange(len(idx), device=s.device),
                                      torch.as_tensor(w, dtype=phi_t.dtype, device=s.device)))
        p2p = fmaps.fmap_to_p2p(C, ops_s["evecs"], phi_t).cpu().numpy()
        return self.distortion.of_images(p2p[at_distortion_samples]), p2p

    def score_candidates(self, plausible: list, expand_above: float) -> list:
        """[(distortion, p2p, R)] for the plausible candidates, followed by all the other
        principal-axis candidates if none of the plausible ones scores below ``expand_above``."""
        scored = [(*self(R), R) for R in plausible]
        if min(v for v, _, _ in scored) > expand_above:
            others = candidate_rotations(self.source, self.target)
            others = [R for R in others if not any(np.allclose(R, P) for P in plausible)]
            scored += [(*self(R), R) for R in others]
        return scored


def estimate_rotation(source: PreparedShape, target: PreparedShape, *, settings=None, prior=None,
                      mask_kind: str = "resolvent", n_refine: int = 2, refine_rounds: int = 1,
                      expand_above: float = 0.25, should_cancel=None, n_race: int = 1,
                      cheap_samples: int = 1000, robust_iterations: int = 5,
                      candidates: str = "plausible") -> Alignment:
    """Choose the source rotation whose cheap map is closest to an isometry (see module doc).

    Args:
        settings: the pipeline's :class:`~diffumatch.pipeline.MatchSettings` (seed, k_init,
            masks, device; default settings if None).
        mask_kind: the mask of the cheap maps ('resolvent', 'laplacian', or 'diffmask' with
            ``prior``).
        expand_above: if no plausible candidate's map has a distortion below this, the
            other principal-axis candidates are scored too (a pose can reorder a figure's two
            short axes: arms held forward make a body deeper than it is wide).
        should_cancel: polled before each cheap map (raises ``Cancelled``).
        n_race: how many of the best candidates (after their refinement) come back, the
            least distorted as ``rotation`` and the others as ``runners_up``, for the caller
            to race by their real maps (:func:`race_runners_up`): the cheap maps of a
            person's front/back swap can be the least distorted. On the first 40 rotated
            SCAPE_a pairs a race of 3 gives 14.23 against 17.35 without
            (docs/BENCHMARKS.md, "The race in the fast mode").
        cheap_samples: the cheap maps' ZoomOut and point maps run on this many target samples
            (0: on every vertex); ranking and refitting need no more, and the nearest-neighbour
            searches are most of the alignment's cost.
        robust_iterations: reweighting rounds of each candidate's rigid refit
            (:func:`robust_rotation`; 0: plain least squares).
        candidates: "plausible" (:func:`plausible_rotations`, expanded as ``expand_above``
            says) or "wide": the cheap maps also rank the others of :func:`wide_rotations`
            (the swaps of the two shorter axes and, where those are alike, the half-way
            turns), and the best of those, refined, joins the race as one more runner-up
            where it is distinct from the kept ones and less distorted than the last of them
            (with ``n_race`` 1 it replaces the pick if less distorted).
    """
    settings = settings or MatchSettings()
    with _cpu_threads(1, settings.device):  # many small operations: see _cpu_threads
        score = _CheapScorer(source, target, settings, mask_kind, prior,
                             MapDistortion(source, target), should_cancel, n_samples=cheap_samples)
        fit_points, fit_weights = score.fit_points()
        if candidates not in CANDIDATE_SETS:
            raise ValueError(f"unknown candidate set '{candidates}'; choose from {', '.join(CANDIDATE_SETS)}")
        plausible = plausible_rotations(source, target)
        scored = score.score_candidates(plausible, expand_above)
        extra = []
        if candidates == "wide":
            extra = [(*score(R), R) for R in wide_rotations(source, target)[len(plausible):]
                     if not any(np.allclose(R, Q, atol=1e-9) for _, _, Q in scored)]

        def refit(value, p2p, R):
            for _ in range(refine_rounds):  # ICP-like: rigid fit through the candidate's own map
                R_new = robust_rotation(source.verts[p2p], fit_points, fit_weights, robust_iterations)
                value_new, p2p_new = score(R_new)
                if value_new >= value:
                    break
                value, p2p, R = value_new, p2p_new, R_new
            return value, R

        def far_from(R, kept):  # two candidates whose refits meet would race the same orientation twice
            return all(rotation_angle_deg(R, Q) > 30.0 for _, Q in kept)

        refined = []
        for value, R in sorted((refit(*c) for c in sorted(scored, key=lambda c: c[0])[:max(n_refine, n_race)]),
                               key=lambda c: c[0]):
            if far_from(R, refined):
                refined.append((value, R))
        refined = refined[:max(n_race, 1)]
        wide = -1
        if extra:
            # the wide set's others add one racer where their best beats the worst kept, and never
            # push a plausible one out: with the race's places shared, rotated SCAPE_a mesh052 ->
            # mesh058 lost its right candidate to a wide one whose map was 0.03 from the first's
            best = refit(*min(extra, key=lambda c: c[0]))
            if far_from(best[1], refined) and best[0] < refined[-1][0]:
                refined = sorted(refined + [best], key=lambda c: c[0])
                wide = next(i for i, c in enumerate(refined) if c is best)
                if n_race <= 1:
                    refined, wide = refined[:1], (0 if wide == 0 else -1)
        return Alignment(refined[0][1], refined[0][0], [v for v, _, _ in scored + extra], len(scored) + len(extra),
                         [R for _, R in refined[1:]], score.distortion, wide)


@contextlib.contextmanager
def _cpu_threads(n: int, device):
    """Run torch's CPU ops on at most ``n`` threads inside the block, then restore the count.

    The cheap maps are many small operations (a 32-wide network, 1000-sample nearest
    neighbours), which two threads do not speed up: on the 2-core benchmark machine
    :func:`estimate_rotation` took 0.38 s per FAUST_r pair on one thread against 0.84-0.90 s
    on two, whose runs stalled for about 0.1 s at random calls (docs/BENCHMARKS.md, alignment).
    """
    before = torch.get_num_threads()
    if torch.device(device).type != "cpu" or before <= n:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def orientation_score(source: PreparedShape, target: PreparedShape, p2p: np.ndarray) -> float:
    """Area-weighted mean cosine between mapped target triangles' normals and source normals.

    For each target face (a, b, c), the image triangle (p2p[a], p2p[b], p2p[c]) on the
    source has a normal; an orientation-preserving map keeps it along the source's
    outward normal there (score > 0), a mirrored map flips it (score < 0).
    Needs consistently oriented meshes. Returns a value in [-1, 1].
    """
    f = target.faces
    img = source.verts[p2p[f]]  # (m, 3, 3)
    n_img = np.cross(img[:, 1] - img[:, 0], img[:, 2] - img[:, 0])
    ns = vertex_normals(source.verts, source.faces)[p2p[f]].sum(1)
    dots = (n_img * ns).sum(1)
    norm = np.linalg.norm(n_img, axis=1) * np.linalg.norm(ns, axis=1)
    valid = norm > 1e-20
    if not valid.any():
        return 0.0
    cos = dots[valid] / norm[valid]
    w = np.linalg.norm(n_img, axis=1)[valid]  # image area weight: collapsed images say nothing
    return float((w * cos).sum() / max(w.sum(), 1e-20))


#: Orientation score below which a map counts as the mirror image of the right one. A clean
#: left/right swap scores -0.5 to -1 (a cat's -0.49, a person's -0.74); failed matches that
#: are merely noisy score near 0 (none of about 1800 benchmark maps went below -0.2).
MIRROR_THRESHOLD = -0.3


def symmetry_map(shape: PreparedShape, settings, should_cancel=None) -> np.ndarray | None:
    """(n,) the shape's intrinsic reflective symmetry as a self point map, or None.

    On a bilaterally symmetric shape, reflecting the XYZ features through the symmetry
    plane gives vertex i approximately the descriptors of its mirror image (the random
    network is not exactly reflection-equivariant), so the ordinary resolvent pipeline
    matching the shape to itself with reflected source features returns the symmetry.
    Each principal plane is tried; among the self-maps that clearly reverse orientation
    and are involutions to within two mean edge lengths, the closest one wins (None if
    there is none: the shape has no reflective symmetry the check can use).

    Args:
        settings: the pipeline's :class:`MatchSettings` (seed, masks, device); the
            self-maps are refined to at most 60 eigenpairs (they only seed a ZoomOut).
            The result is memoised in ``shape.memo`` per settings.
        should_cancel: polled by the self-matches (raises ``Cancelled``).
    """
    quick = replace(settings, k_final=min(settings.k_final, 60))
    key = ("symmetry", repr(quick))  # memoised per shape: a benchmark source meets many targets
    if key not in shape.memo:
        shape.memo[key] = _symmetry_map(shape, quick, should_cancel)
    return shape.memo[key]


def _symmetry_map(shape: PreparedShape, quick, should_cancel) -> np.ndarray | None:
    axes = _principal_frame(shape)[1]
    max_error = 2.0 * mean_edge_length(shape.verts, shape.faces)
    best = None
    for k in range(3):
        H = axes @ np.diag(np.where(np.arange(3) == k, -1.0, 1.0)) @ axes.T  # reflection, det -1
        sigma = ini_zoomout(shape, shape, "resolvent", quick, should_cancel=should_cancel, source_rotation=H).p2p
        if orientation_score(shape, shape, sigma) >= MIRROR_THRESHOLD:
            continue
        involution_error = float(np.linalg.norm(shape.verts[sigma[sigma]] - shape.verts, axis=1).mean())
        if involution_error <= max_error and (best is None or involution_error < best[0]):
            best = (involution_error, sigma)
    return None if best is None else best[1]


def unmirror(source: PreparedShape, target: PreparedShape, p2p: np.ndarray, settings, should_cancel=None,
             sigma: np.ndarray | None = None):
    """An orientation-preserving replacement for a mirrored map, or None.

    Args:
        p2p: (n_T,) target -> source, mirrored (orientation score below the threshold).
        should_cancel: polled by the symmetry's self-matches.
        sigma: the source's :func:`symmetry_map` if the caller has it (else computed here).
    Returns:
        (fmap (k_final, k_final), p2p (n_T,), its orientation score) of ``symmetry o p2p``
        refined by ZoomOut 30 -> k_final, if the source has a reflective symmetry and the
        result clearly preserves orientation (score above ``-MIRROR_THRESHOLD``); otherwise
        None (the caller keeps its map).
    """
    if sigma is None:
        sigma = symmetry_map(source, settings, should_cancel)
    if sigma is None:
        return None
    _, C, new = _refined_from_p2p(source, target, sigma[p2p], settings, settings.k_final)
    score = orientation_score(source, target, new)
    if score <= -MIRROR_THRESHOLD:
        return None
    return C.cpu().numpy(), new, score
