"""Large meshes: match simplified proxies, then lift the correspondence to the full meshes.

Above a vertex budget (default 10000) a mesh is decimated to a proxy of about
``budget`` vertices by quadric edge collapse (the ``fast-simplification`` library),
the proxies are prepared and matched as usual, and the proxy correspondence is
lifted back:

1. the proxy precise map (target proxy vertex -> point on a source proxy triangle,
   from the spectral embedding, :func:`~diffumatch.outputs.precise.precise_map`);
2. each full-resolution target vertex is projected onto the target proxy surface
   (3D) and its image is the barycentric blend of the images of that proxy triangle's
   corners; where those images lie far apart on the source (the triangle straddles a
   discontinuity of the map) the image of the dominant corner is used instead of a
   chord across the source;
3. full-resolution refinement: the image point is projected onto the full source
   surface (closest point among the triangles around its nearest full-resolution
   source vertices), which gives the full precise map and, by nearest corner, the
   full vertex map.

The caller's arrays are only read: cleaning and decimation work on copies.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..mesh import CleanMesh, clean_mesh, decimate, mean_edge_length
from ..pipeline import Correspondence, MatchSettings, check_cancel, match
from ..spectral import PreparedShape, prepare_shape
from .precise import PreciseMap, from_vertex_map, precise_map, project_to_surface

DEFAULT_BUDGET = 10000


@dataclass
class LargeMatch:
    """A correspondence between full-resolution meshes obtained through proxies.

    Attributes:
        p2p: (n_T_input,) int64 input target vertex -> input source vertex.
        precise: full-resolution :class:`PreciseMap`: clean target vertex ->
            triangle of ``source_mesh.faces`` + barycentric coordinates.
        source_mesh, target_mesh: the cleaned full-resolution meshes (normalised
            coordinates, ``vertex_map`` / ``input_index`` to the input indexing).
        proxy_source, proxy_target: the prepared proxies (the full meshes themselves
            where they are within the budget).
        proxy_corr: the proxies' :class:`~diffumatch.pipeline.Correspondence`.
        proxy_precise: proxy target vertex -> proxy source triangle.
        proxied: (source, target) whether each side was decimated.
        method: the matching method; timings: seconds per stage.
    """

    p2p: np.ndarray
    precise: PreciseMap
    source_mesh: CleanMesh
    target_mesh: CleanMesh
    proxy_source: PreparedShape
    proxy_target: PreparedShape
    proxy_corr: Correspondence
    proxy_precise: PreciseMap
    proxied: tuple
    method: str
    timings: dict = field(default_factory=dict)

    @property
    def fmap(self) -> np.ndarray:
        """The proxies' functional map (its bases live on the proxies)."""
        return self.proxy_corr.fmap

    @property
    def p2p_clean(self) -> np.ndarray:
        """(n_T_clean,) clean target vertex -> clean source vertex."""
        return self.precise.vertex_map()


def _proxy(verts, faces, budget: int, name: str, cache_dir) -> tuple[CleanMesh, PreparedShape, bool]:
    """Clean the full mesh; prepare it directly within the budget, else a decimated proxy."""
    full = clean_mesh(verts, faces)
    if full.n_verts <= budget:
        shape = prepare_shape(verts, faces, name=name, cache_dir=cache_dir)
        return shape.mesh, shape, False
    pv, pf = decimate(full.verts, full.faces, budget)
    return full, prepare_shape(pv, pf, name=name + " (proxy)", cache_dir=cache_dir), True


def _to_proxy_frame(points: np.ndarray, full: CleanMesh, proxy: PreparedShape) -> np.ndarray:
    """Full-mesh normalised coordinates -> the proxy's normalised coordinates.

    A decimated proxy was normalised again from the full mesh's frame; an undecimated
    side is its own proxy (same frame).
    """
    if proxy.mesh is full:
        return points
    return (points - proxy.mesh.center) * proxy.mesh.scale


def _from_proxy_frame(points: np.ndarray, full: CleanMesh, proxy: PreparedShape) -> np.ndarray:
    if proxy.mesh is full:
        return points
    return points / proxy.mesh.scale + proxy.mesh.center


def lift_map(full_source: CleanMesh, full_target: CleanMesh, proxy_source: PreparedShape,
             proxy_target: PreparedShape, proxy_pmap: PreciseMap, jump_factor: float = 4.0,
             n_seeds: int = 2) -> PreciseMap:
    """Lift a proxy precise map to the full meshes (steps 2-3 of the module docstring).

    Args:
        full_source, full_target: cleaned full meshes (their normalised frames).
        proxy_source, proxy_target: prepared proxies built from those full meshes.
        proxy_pmap: proxy target vertex -> proxy source triangle.
        jump_factor: corner images farther apart than this many mean source-proxy edge
            lengths count as a discontinuity (the dominant corner's image is used).
        n_seeds: nearest vertices whose triangles are tried in the 3D projections (2 keeps
            the mean projection residual far below a proxy edge at half the cost of 4).
    Returns:
        PreciseMap: full clean target vertex -> triangle of ``full_source.faces``.
    """
    images = proxy_pmap.points(proxy_source.verts)  # (n_PT, 3) in the source proxy frame
    tgt_pts = _to_proxy_frame(full_target.verts, full_target, proxy_target)
    on_proxy = project_to_surface(tgt_pts, proxy_target.verts, proxy_target.faces, n_seeds=n_seeds)
    corner_img = images[on_proxy.corners()]  # (n_T, 3, 3)
    blended = (on_proxy.bary[:, :, None] * corner_img).sum(axis=1)
    spread = np.linalg.norm(corner_img[:, [0, 1, 2]] - corner_img[:, [1, 2, 0]], axis=2).max(axis=1)
    jump = spread > jump_factor * mean_edge_length(proxy_source.verts, proxy_source.faces)
    dominant = corner_img[np.arange(len(blended)), np.argmax(on_proxy.bary, axis=1)]
    image = np.where(jump[:, None], dominant, blended)
    return project_to_surface(_from_proxy_frame(image, full_source, proxy_source), full_source.verts, full_source.faces,
                              n_seeds=n_seeds)


def p2p_to_input(pmap: PreciseMap, source: CleanMesh, target: CleanMesh, target_input_verts) -> np.ndarray:
    """(n_T_input,) input target vertex -> input source vertex (dropped targets: nearest kept vertex)."""
    vmap = target.vertex_map
    clean_p2p = source.input_index[pmap.vertex_map()]
    kept = vmap >= 0
    out = np.empty(vmap.shape[0], dtype=np.int64)
    out[kept] = clean_p2p[vmap[kept]]
    if not kept.all():
        from scipy.spatial import cKDTree

        pts = np.asarray(target_input_verts, dtype=np.float64)
        kept_idx = np.flatnonzero(kept)
        out[~kept] = out[kept_idx[cKDTree(pts[kept_idx]).query(pts[~kept])[1]]]
    return out


def match_large(source_verts, source_faces, target_verts, target_faces, method: str = "ini-zoomout-resolvent",
                budget: int = DEFAULT_BUDGET, settings: MatchSettings | None = None,
                progress: Callable[[str, float], None] | None = None,
                should_cancel: Callable[[], bool] | None = None, cache_dir: str | None = None) -> LargeMatch:
    """Match two meshes of any size: sides above ``budget`` vertices go through a proxy.

    Args:
        source_verts, target_verts: (n, 3) input coordinates (never modified).
        source_faces, target_faces: triangles / polygons as for ``prepare_shape``.
        method, settings: as for :func:`diffumatch.match`.
        budget: vertex budget of the proxies (clean vertices; default 10000).
        progress: optional ``progress(stage, fraction)``; should_cancel: polled between
            stages (and inside the match), True raises :class:`~diffumatch.Cancelled`.
    Returns:
        :class:`LargeMatch`.
    """
    timings = {}

    def report(stage, frac):
        if progress is not None:
            progress(stage, frac)

    t0 = time.perf_counter()
    report("proxies", 0.0)
    full_s, prox_s, dec_s = _proxy(source_verts, source_faces, budget, "source", cache_dir)
    check_cancel(should_cancel)
    full_t, prox_t, dec_t = _proxy(target_verts, target_faces, budget, "target", cache_dir)
    timings["proxies"] = time.perf_counter() - t0
    check_cancel(should_cancel)
    report("match", 0.3)

    t0 = time.perf_counter()
    corr = match(prox_s, prox_t, method, settings, progress=lambda s, f: report(s, 0.3 + 0.5 * f),
                 should_cancel=should_cancel)
    timings["match"] = time.perf_counter() - t0
    check_cancel(should_cancel)

    t0 = time.perf_counter()
    if corr.fmap.size:
        proxy_pm = precise_map(prox_s, prox_t, corr.fmap)
    else:  # methods without a functional map: their vertex map
        proxy_pm = from_vertex_map(corr.p2p, prox_s.faces, prox_s.n_verts)
    timings["precise"] = time.perf_counter() - t0
    check_cancel(should_cancel)
    report("lift", 0.85)

    t0 = time.perf_counter()
    if dec_s or dec_t:
        full_pm = lift_map(full_s, full_t, prox_s, prox_t, proxy_pm)
    else:
        full_pm = proxy_pm
    p2p = p2p_to_input(full_pm, full_s, full_t, target_verts)
    timings["lift"] = time.perf_counter() - t0
    timings["total"] = sum(timings.values())
    report("done", 1.0)
    return LargeMatch(p2p, full_pm, full_s, full_t, prox_s, prox_t, corr, proxy_pm, (dec_s, dec_t),
                      corr.method, timings)
