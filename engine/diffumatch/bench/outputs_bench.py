"""Benchmark of the correspondence outputs (issue 4): ARAP reconstruction on FAUST pairs,
seam statistics with checker images, and timings (ARAP, transfer, a 200k-vertex target
through proxy + lift).

``diffumatch bench-outputs --data ../shared/data/FAUST_r --pairs 5 --docs docs``
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

from ..mesh import load_mesh
from ..outputs.arap import ArapSolver, flipped_faces
from ..outputs.precise import from_vertex_map, precise_map, project_to_surface
from ..outputs.transfer import (PolygonLayout, seam_stretch_fraction, transfer_uvs, transfer_vertex_values,
                                uv_islands)
from ..pipeline import match
from ..spectral import prepare_shape, vertex_normals
from .report import append_row, command_line, git_revision, machine_description, peak_rss_mb, today, write_json

RECON_TABLE = ("outputs-recon", "Correspondence outputs: reconstruction in the source pose (issue 4)",
               ["dataset", "map", "guide", "pairs", "mean error / sqrt(area) x100", "flipped faces (mean)",
                "collapsed faces (mean)", "flipped + collapsed (mean)", "date", "git", "machine", "command"])
SEAM_TABLE = ("outputs-seams", "Correspondence outputs: UV transfer across seams (issue 4)",
              ["pair", "layout", "transfer", "stretched faces %", "target faces", "date", "git", "machine",
               "command"])
PRECISE_TABLE = ("outputs-precise", "Correspondence outputs: precise vs vertex-to-vertex landing (issue 4)",
                 ["dataset", "target", "shapes", "mean edge x100", "vertex map: mean / median x100",
                  "precise map: mean / median x100", "date", "git", "machine", "command"])
TIMING_TABLE = ("outputs-timings", "Correspondence outputs: timings (issue 4)",
                ["what", "size", "median s", "target s", "peak RSS MB", "date", "git", "machine", "command"])


# ------------------------------------------------------------- generated test data


def tube(n_around: int = 32, n_height: int = 12, radius: float = 1.0, height: float = 2.0,
         phase: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """An open cylinder around z: (n_around * (n_height + 1), 3) vertices and quads (m, 4)."""
    a = phase + 2 * np.pi * np.arange(n_around) / n_around
    z = np.linspace(-height / 2, height / 2, n_height + 1)
    zz, aa = np.meshgrid(z, a, indexing="ij")
    verts = np.stack([radius * np.cos(aa), radius * np.sin(aa), zz], axis=-1).reshape(-1, 3)
    idx = np.arange(verts.shape[0]).reshape(n_height + 1, n_around)
    nxt = np.roll(idx, -1, axis=1)
    quads = np.stack([idx[:-1], nxt[:-1], nxt[1:], idx[1:]], axis=-1).reshape(-1, 4)
    return verts, quads


def cylindrical_uv_layout(verts: np.ndarray, polygons: PolygonLayout, n_sectors: int = 4, axis: int = 2,
                          gap: float = 0.1) -> np.ndarray:
    """A cylindrical UV unwrap cut into ``n_sectors`` islands by angle around ``axis``.

    Each polygon belongs to the sector of its centroid's angle; its corners take the
    angle unwrapped next to the centroid's (no jump inside a polygon), mapped into that
    sector's own UV rectangle (islands side by side with a ``gap``, in reverse order so
    that the two sides of every seam are far apart in UV): the sector borders are seams. Returns (n_loops, 2) per-loop UVs.
    """
    verts = np.asarray(verts, dtype=np.float64)
    others = [i for i in range(3) if i != axis]
    centre = verts.mean(axis=0)
    ang = np.arctan2(verts[:, others[1]] - centre[others[1]], verts[:, others[0]] - centre[others[0]])
    h = verts[:, axis]
    poly_of = polygons.loop_poly()
    loop_ang = ang[polygons.loop_vert]
    # polygon centroid angle from the mean direction of its corners
    cx = np.bincount(poly_of, np.cos(loop_ang), minlength=polygons.n_polys)
    cy = np.bincount(poly_of, np.sin(loop_ang), minlength=polygons.n_polys)
    poly_ang = np.arctan2(cy, cx)
    width = 2 * np.pi / n_sectors
    sector = np.floor((poly_ang + np.pi) / width).astype(np.int64) % n_sectors
    rel = loop_ang - poly_ang[poly_of]
    rel = (rel + np.pi) % (2 * np.pi) - np.pi  # unwrapped next to the polygon centre
    local_u = (poly_ang[poly_of] + rel + np.pi - sector[poly_of] * width) / width
    # islands in reverse order: the two sides of every seam lie two island widths apart
    slot = n_sectors - 1 - sector[poly_of]
    u = (slot * (1 + gap) + local_u) / (n_sectors * (1 + gap))
    v = (h[polygons.loop_vert] - h.min()) / max(np.ptp(h), 1e-12)
    return np.stack([u, v], axis=1)


def subdivided_creature(n_lat: int = 400, n_lon: int = 500):
    """A ~200k-vertex bent creature (UV sphere sampling): (verts, faces)."""
    from ..demo import bend, creature_radius, uv_sphere

    d, f = uv_sphere(n_lat, n_lon)
    return bend(d * creature_radius(d)[:, None]) * 1.3, f


# ------------------------------------------------------------------ rendering


def render_checker(path: str, panels: list, size: int = 320, checks: int = 16, title: str = "") -> None:
    """Save a PNG with one panel per (label, verts (n, 3), faces (m, 3), corner_uvs (m, 3, 2)).

    A vectorised software rasteriser: orthographic view down the -z axis (x right, y up),
    z-buffer, a checker of ``checks`` squares per UV unit, Lambert shading.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.6), dpi=100)
    axes = np.atleast_1d(axes)
    for ax, (label, verts, faces, cuv) in zip(axes, panels):
        ax.imshow(_rasterise(verts, faces, cuv, size, checks), origin="lower", interpolation="nearest")
        ax.set_title(label, fontsize=9)
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def _rasterise(verts, faces, cuv, size, checks):
    v = np.asarray(verts, dtype=np.float64)
    lo, hi = v[:, :2].min(0), v[:, :2].max(0)
    s = (size - 1) / max(hi - lo)
    px = (v[:, :2] - lo) * s  # pixel coordinates
    tri = px[faces]  # (m, 3, 2)
    depth = v[faces][:, :, 2]
    bb_lo = np.floor(tri.min(1)).astype(np.int64)
    bb_hi = np.ceil(tri.max(1)).astype(np.int64)
    wh = bb_hi - bb_lo + 1
    counts = wh[:, 0] * wh[:, 1]
    fid = np.repeat(np.arange(len(faces)), counts)
    local = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    x = bb_lo[fid, 0] + local % wh[fid, 0]
    y = bb_lo[fid, 1] + local // wh[fid, 0]
    a, b, c = tri[fid, 0], tri[fid, 1], tri[fid, 2]
    p = np.stack([x, y], 1).astype(np.float64)
    den = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    den = np.where(np.abs(den) < 1e-12, np.nan, den)
    w0 = ((b[:, 1] - c[:, 1]) * (p[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (p[:, 1] - c[:, 1])) / den
    w1 = ((c[:, 1] - a[:, 1]) * (p[:, 0] - c[:, 0]) + (a[:, 0] - c[:, 0]) * (p[:, 1] - c[:, 1])) / den
    w = np.stack([w0, w1, 1 - w0 - w1], 1)
    inside = (w >= -1e-9).all(1) & (x >= 0) & (y >= 0) & (x < size) & (y < size)
    fid, x, y, w = fid[inside], x[inside], y[inside], w[inside]
    z = (w * depth[fid]).sum(1)
    pix = y * size + x
    order = np.lexsort((-z, pix))  # nearest to the viewer (largest z) first
    first = order[np.r_[True, pix[order][1:] != pix[order][:-1]]]
    fid, pix, w = fid[first], pix[first], w[first]
    uv = (w[:, :, None] * cuv[fid]).sum(1)
    check = (np.floor(uv[:, 0] * checks) + np.floor(uv[:, 1] * checks)).astype(np.int64) % 2
    n = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    shade = 0.35 + 0.65 * np.abs(n[fid, 2])
    img = np.ones((size * size, 3))
    colour = np.where(check[:, None] == 1, [0.9, 0.45, 0.1], [0.95, 0.95, 0.95])
    img[pix] = colour * shade[:, None]
    return img.reshape(size, size, 3)


# ----------------------------------------------------------------------- parts


def _gt_dense_map(ds, s_name, t_name, S, T):
    """(n_T,) clean target vertex -> clean source vertex from the landmark GT; target
    vertices without a landmark take the map of the nearest landmarked target vertex.
    Also returns the clean landmark indices (vts_S, vts_T)."""
    from scipy.spatial import cKDTree

    vs = S.mesh.vertex_map[ds.vts(s_name)]
    vt = T.mesh.vertex_map[ds.vts(t_name)]
    ok = (vs >= 0) & (vt >= 0)
    vs, vt = vs[ok], vt[ok]
    gt = np.full(T.n_verts, -1, dtype=np.int64)
    gt[vt[::-1]] = vs[::-1]
    have = np.flatnonzero(gt >= 0)
    miss = np.flatnonzero(gt < 0)
    if miss.size:
        gt[miss] = gt[have[cKDTree(T.verts[have]).query(T.verts[miss])[1]]]
    return gt, vs, vt


def reconstruction_part(data_dir: str, n_pairs: int, cache_dir=None, log=print) -> dict:
    from .datasets import Dataset, make_pairs

    ds = Dataset.from_folder(data_dir)
    _, pairs = make_pairs(ds)
    pairs = pairs[:n_pairs]
    rows = {}
    arap_times, precise_times = [], []
    per_pair = []
    for s_name, t_name in pairs:
        S = prepare_shape(*load_mesh(ds.shapes[s_name]), name=s_name, cache_dir=cache_dir)
        T = prepare_shape(*load_mesh(ds.shapes[t_name]), name=t_name, cache_dir=cache_dir)
        gt, lm_s, lm_t = _gt_dense_map(ds, s_name, t_name, S, T)
        corr = match(S, T, "ini-zoomout-resolvent")
        t0 = time.perf_counter()
        pm = precise_map(S, T, corr.fmap)
        precise_times.append(time.perf_counter() - t0)
        src_normals = vertex_normals(S.verts, S.faces)
        t0 = time.perf_counter()
        solver = ArapSolver(T.verts, T.faces)
        guides = {
            ("GT map", "vertex"): from_vertex_map(gt, S.faces, S.n_verts),
            ("ours (ini-zoomout-resolvent)", "vertex"): from_vertex_map(corr.p2p, S.faces, S.n_verts),
            ("ours (ini-zoomout-resolvent)", "precise"): pm,
        }
        entry = {"source": s_name, "target": t_name}
        for (map_name, kind), pmap in guides.items():
            guide = pmap.points(S.verts)
            ref_n = pmap.points(src_normals)[T.faces].sum(axis=1)  # expected face orientation
            t0 = time.perf_counter()
            Y = solver.solve(guide, iterations=20)
            arap_times.append(time.perf_counter() - t0)
            for label, X in ((f"raw Pi X ({kind})", guide), (f"ARAP 20 it. ({kind})", Y)):
                # clean shapes have unit area: distances are already / sqrt(area)
                err = np.linalg.norm(X[lm_t] - S.verts[lm_s], axis=1).mean()
                flips, degen = flipped_faces(X, T.faces, ref_n)
                rows.setdefault((map_name, label), []).append((err, flips, degen))
                entry[f"{map_name} | {label}"] = {"error": err, "flipped": flips, "degenerate": degen}
        per_pair.append(entry)
        log(f"  {s_name}->{t_name}: " + "; ".join(
            f"{k}: {100 * v['error']:.2f} ({v['flipped']} flips)" for k, v in entry.items() if isinstance(v, dict)))
    summary = {f"{m} | {g}": {"error_x100": 100 * float(np.mean([r[0] for r in v])),
                              "flipped_mean": float(np.mean([r[1] for r in v])),
                              "degenerate_mean": float(np.mean([r[2] for r in v])), "pairs": len(v)}
               for (m, g), v in rows.items()}
    return {"dataset": ds.name, "pairs": [list(p) for p in pairs], "summary": summary, "per_pair": per_pair,
            "arap_seconds": arap_times, "precise_seconds": precise_times, "n_target_verts": int(T.n_verts)}


def precise_part(data_dir: str, n_shapes: int, cache_dir=None, log=print) -> dict:
    """Where target vertices land on the source: precise map vs vertex map, against the truth.

    The target is the source itself resampled (midpoint subdivision, then quadric
    decimation back to the source's vertex count), so its vertices lie at arbitrary
    places on (or within decimation error of) the source surface and the true landing
    point of each is its closest point on the source. The map comes from the fast
    axiomatic match; distances are on the unit-area source (x100).
    """
    from ..mesh import decimate, mean_edge_length, midpoint_subdivision
    from .datasets import Dataset

    ds = Dataset.from_folder(data_dir)
    names = sorted(ds.shapes)[-20:][:n_shapes] if ds.name.startswith("FAUST") else sorted(ds.shapes)[:n_shapes]
    rows = []
    for name in names:
        S = prepare_shape(*load_mesh(ds.shapes[name]), name=name, cache_dir=cache_dir)
        t_in, t_f = decimate(*midpoint_subdivision(S.verts, S.faces), S.n_verts)
        T = prepare_shape(t_in, t_f, name=f"{name}-resampled", cache_dir=cache_dir)
        truth = project_to_surface(t_in[T.mesh.input_index], S.verts, S.faces).points(S.verts)
        corr = match(S, T, "ini-zoomout-resolvent")
        landing = {"vertex": S.verts[corr.p2p], "precise": precise_map(S, T, corr.fmap).points(S.verts)}
        err = {k: np.linalg.norm(v - truth, axis=1) for k, v in landing.items()}
        row = {"source": name, "n_target": int(T.n_verts), "edge": mean_edge_length(S.verts, S.faces),
               **{f"{k}_mean": float(e.mean()) for k, e in err.items()},
               **{f"{k}_median": float(np.median(e)) for k, e in err.items()}}
        log(f"  {name}: vertex map {100 * row['vertex_mean']:.3f} / {100 * row['vertex_median']:.3f}, "
            f"precise {100 * row['precise_mean']:.3f} / {100 * row['precise_median']:.3f} (mean / median x100)")
        rows.append(row)
    return {"dataset": ds.name, "per_shape": rows,
            **{k: float(np.mean([r[k] for r in rows])) for k in
               ("edge", "vertex_mean", "vertex_median", "precise_mean", "precise_median")}}


def seam_part(data_dir: str | None, images_dir: str | None, cache_dir=None, log=print) -> dict:
    """Naive vs seam-aware UV transfer: a generated tube pair and (with data) a FAUST pair."""
    out = {}
    # 1. generated tubes: different tessellations and phases, exact geometric map
    vs, qs = tube(40, 16)
    vt, qt = tube(33, 13, phase=0.37)
    src_layout = PolygonLayout.from_faces(qs)
    src_tris, src_uv = _triangulated_uvs(vs, src_layout, cylindrical_uv_layout(vs, src_layout, 4))
    pm = project_to_surface(vt, vs, src_tris)
    out["tube (generated)"] = _seam_stats(pm, vs, src_tris, src_uv, vt, qt, "tube (generated)",
                                          os.path.join(images_dir, "seams_tube.png") if images_dir else None,
                                          log)
    # 2. FAUST pair through our map, cylindrical layout around the body's vertical axis
    if data_dir:
        from .datasets import Dataset, make_pairs

        ds = Dataset.from_folder(data_dir)
        s_name, t_name = make_pairs(ds)[1][0]
        S = prepare_shape(*load_mesh(ds.shapes[s_name]), cache_dir=cache_dir)
        T = prepare_shape(*load_mesh(ds.shapes[t_name]), cache_dir=cache_dir)
        up = int(np.argmax(np.ptp(S.verts, axis=0)))  # the body's long axis
        layout = PolygonLayout.from_faces(S.faces)
        uv = cylindrical_uv_layout(S.verts, layout, 4, axis=up).reshape(-1, 3, 2)
        corr = match(S, T, "ini-zoomout-resolvent")
        pm = precise_map(S, T, corr.fmap)
        name = f"FAUST_r {s_name}->{t_name}"
        out[name] = _seam_stats(pm, S.verts, S.faces, uv, T.verts, T.faces, name,
                                os.path.join(images_dir, "seams_faust.png") if images_dir else None, log,
                                view_axis=up)
    return out


def _triangulated_uvs(verts, layout: PolygonLayout, loop_uv):
    tri_loops, _ = layout.fan_triangles()
    return layout.loop_vert[tri_loops], loop_uv[tri_loops]


def _seam_stats(pm, src_v, src_f, src_uv, tgt_v, tgt_polys, name, image_path, log, view_axis=2):
    layout = PolygonLayout.from_faces(tgt_polys)
    islands = uv_islands(src_f, src_uv)
    res = {"source islands": int(islands.max() + 1), "target faces": layout.n_polys}
    uvs = {}
    for mode, aware in (("naive", False), ("seam-aware", True)):
        t0 = time.perf_counter()
        uvs[mode] = transfer_uvs(pm, src_v, src_f, src_uv, layout, seam_aware=aware, islands=islands)
        res[f"{mode} seconds"] = time.perf_counter() - t0
        res[f"{mode} stretched %"] = 100 * seam_stretch_fraction(tgt_v, layout, uvs[mode])
    res["source stretched %"] = 100 * seam_stretch_fraction(src_v, src_f, src_uv.reshape(-1, 2))
    log(f"  seams {name}: naive {res['naive stretched %']:.2f}% vs seam-aware {res['seam-aware stretched %']:.2f}% "
        f"stretched faces ({layout.n_polys} faces, {res['source islands']} source islands)")
    if image_path:
        tri_loops, _ = layout.fan_triangles()
        tri = layout.loop_vert[tri_loops]

        def view(p):  # look along the side of the body / tube: long axis up
            p = np.asarray(p, dtype=np.float64)
            side = [i for i in range(3) if i != view_axis]
            return np.stack([p[:, side[0]], p[:, view_axis], p[:, side[1]]], axis=1)

        render_checker(image_path, [
            ("source", view(src_v), src_f, src_uv),
            ("target, naive", view(tgt_v), tri, uvs["naive"][tri_loops]),
            ("target, seam-aware", view(tgt_v), tri, uvs["seam-aware"][tri_loops]),
        ], title=f"{name}: checker through the UV transfer")
        res["image"] = image_path
    return res


def timing_part(n_repeat: int = 3, log=print) -> dict:
    """ARAP on a ~5k target (20 iterations) and transfers on the same mesh."""
    from ..demo import bend, creature_radius, uv_sphere
    from ..outputs.arap import arap_reconstruct
    from ..outputs.transfer import transfer_vertex_groups

    d, f = uv_sphere(50, 100)
    rest = d * creature_radius(d)[:, None]
    guide = bend(rest) + np.random.default_rng(0).normal(scale=0.01, size=rest.shape)
    arap = []
    for _ in range(n_repeat):
        t0 = time.perf_counter()
        arap_reconstruct(rest, f, guide, iterations=20)
        arap.append(time.perf_counter() - t0)
    dsrc, fsrc = uv_sphere(48, 96)
    vsrc = dsrc * creature_radius(dsrc)[:, None]
    pm = project_to_surface(rest, vsrc, fsrc)
    colours = np.random.default_rng(1).random((len(vsrc), 4))
    groups = np.random.default_rng(2).random((len(vsrc), 8))
    groups /= groups.sum(1, keepdims=True)
    layout = PolygonLayout.from_faces(fsrc)
    uv = cylindrical_uv_layout(vsrc, layout, 4).reshape(-1, 3, 2)
    isl = uv_islands(fsrc, uv)
    times = {"vertex colours (4 ch.)": [], "vertex groups (8)": [], "UVs seam-aware": [],
             "UVs seam-aware incl. islands": []}
    for _ in range(n_repeat):
        t0 = time.perf_counter()
        transfer_vertex_values(pm, None, colours)
        times["vertex colours (4 ch.)"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        transfer_vertex_groups(pm, None, groups)
        times["vertex groups (8)"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        transfer_uvs(pm, vsrc, fsrc, uv, f, seam_aware=True, islands=isl)
        times["UVs seam-aware"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        transfer_uvs(pm, vsrc, fsrc, uv, f, seam_aware=True)
        times["UVs seam-aware incl. islands"].append(time.perf_counter() - t0)
    out = {"n_target": int(len(rest)), "n_source": int(len(vsrc)), "arap_seconds": arap, "transfer_seconds": times}
    log(f"  ARAP {len(rest)} verts, 20 it.: median {statistics.median(arap):.3f} s; transfers: " +
        ", ".join(f"{k} {statistics.median(v):.3f} s" for k, v in times.items()))
    return out


def large_part(budget: int, cache_dir: str) -> dict:
    """200k-vertex target through proxy + lift, in this process (run it in a fresh one)."""
    from ..demo import creature_radius, icosphere
    from ..outputs.proxy import match_large

    vt, ft = subdivided_creature()
    d, fs = icosphere(6)
    vs = d * creature_radius(d)[:, None]
    rss0 = peak_rss_mb()
    t0 = time.perf_counter()
    lm = match_large(vs, fs, vt, ft, budget=budget, cache_dir=cache_dir)
    total = time.perf_counter() - t0
    return {"n_target": int(len(vt)), "n_source": int(len(vs)), "budget": budget, "seconds": total,
            "stages": lm.timings, "peak_rss_mb": peak_rss_mb(), "rss_before_mb": rss0,
            "proxy_sizes": [lm.proxy_source.n_verts, lm.proxy_target.n_verts]}


def _large_in_subprocess(budget: int) -> dict:
    """Run :func:`large_part` in a fresh interpreter (cold caches, its own peak RSS)."""
    with tempfile.TemporaryDirectory() as cache:
        code = ("import json,sys; from diffumatch.bench.outputs_bench import large_part; "
                f"print('RESULT'+json.dumps(large_part({budget}, {cache!r})))")
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              env=os.environ | {"DIFFUMATCH_CACHE": cache})
    if proc.returncode != 0:
        raise RuntimeError(f"large-mesh run failed: {proc.stderr[-2000:]}")
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT")][-1]
    return json.loads(line[len("RESULT"):])


# ------------------------------------------------------------------------ main


OUTPUT_PARTS = ("recon", "precise", "seams", "timings", "large")


def run_outputs_bench(data_dir: str | None, n_pairs: int = 5, docs: str | None = "docs",
                      budgets=(10000, 5000), cache_dir: str | None = None, log=print,
                      parts=OUTPUT_PARTS) -> dict:
    """Run the chosen ``parts`` (see :data:`OUTPUT_PARTS`; recon and precise need ``data_dir``)."""
    command = command_line()
    machine, date = machine_description(), today()
    rev = git_revision(os.path.dirname(os.path.abspath(__file__)))
    result = {"machine": machine, "date": date, "git_rev": rev, "command": command,
              "parts": list(parts)}
    if data_dir and "recon" in parts:
        log("reconstruction on FAUST pairs ...")
        result["reconstruction"] = reconstruction_part(data_dir, n_pairs, cache_dir, log)
    if data_dir and "precise" in parts:
        log("precise vs vertex map on resampled copies ...")
        result["precise"] = precise_part(data_dir, n_pairs, cache_dir, log)
    if "seams" in parts:
        log("seams ...")
        result["seams"] = seam_part(data_dir, os.path.join(docs, "images") if docs else None, cache_dir, log)
    if "timings" in parts:
        log("timings ...")
        result["timings"] = timing_part(log=log)
    result["large"] = []
    for b in (budgets if "large" in parts else ()):
        log(f"200k target through proxy + lift (budget {b}) ...")
        r = _large_in_subprocess(b)
        log(f"  {r['seconds']:.1f} s, peak RSS {r['peak_rss_mb']:.0f} MB, stages " +
            ", ".join(f"{k} {v:.1f}" for k, v in r["stages"].items()))
        result["large"].append(r)
    if docs:
        _record(docs, result)
    return result


def _record(docs: str, res: dict) -> None:
    md = os.path.join(docs, "BENCHMARKS.md")
    common = [res["date"], res["git_rev"], res["machine"], f"`{res['command']}`"]
    rec, prec = res.get("reconstruction"), res.get("precise")
    ds_name = (rec or prec or {}).get("dataset", "generated")
    if rec:
        for key, v in rec["summary"].items():
            map_name, guide = key.split(" | ")
            append_row(md, RECON_TABLE, [rec["dataset"], map_name, guide, v["pairs"], f"{v['error_x100']:.2f}",
                                         f"{v['flipped_mean']:.1f}", f"{v['degenerate_mean']:.1f}",
                                         f"{v['flipped_mean'] + v['degenerate_mean']:.1f}", *common])
    if prec:
        append_row(md, PRECISE_TABLE, [prec["dataset"], "the source resampled (subdivided, decimated)",
                                       len(prec["per_shape"]), f"{100 * prec['edge']:.2f}",
                                       f"{100 * prec['vertex_mean']:.3f} / {100 * prec['vertex_median']:.3f}",
                                       f"{100 * prec['precise_mean']:.3f} / {100 * prec['precise_median']:.3f}",
                                       *common])
    for name, s in res.get("seams", {}).items():
        layout = f"cylindrical, 4 sectors ({s['source islands']} islands)"
        for mode in ("naive", "seam-aware"):
            append_row(md, SEAM_TABLE, [name, layout, mode, f"{s[f'{mode} stretched %']:.2f}", s["target faces"],
                                        *common])
    t = res.get("timings")
    rss = f"{peak_rss_mb():.0f}"
    if t:
        append_row(md, TIMING_TABLE, ["ARAP reconstruction, 20 iterations (incl. factorisation)",
                                      f"{t['n_target']} verts", f"{statistics.median(t['arap_seconds']):.3f}", "2",
                                      rss, *common])
    if rec:
        append_row(md, TIMING_TABLE, ["ARAP, 20 iterations, factorisation reused (FAUST_r targets)",
                                      f"{rec['n_target_verts']} verts",
                                      f"{statistics.median(rec['arap_seconds']):.3f}", "2", rss, *common])
        append_row(md, TIMING_TABLE, ["precise map from the 150x150 fmap (FAUST_r)",
                                      f"{rec['n_target_verts']} verts",
                                      f"{statistics.median(rec['precise_seconds']):.3f}", "-", rss, *common])
    for k, v in (t["transfer_seconds"] if t else {}).items():
        append_row(md, TIMING_TABLE, [f"transfer: {k}", f"{t['n_source']} -> {t['n_target']} verts",
                                      f"{statistics.median(v):.3f}", "0.2", rss, *common])
    for r in res["large"]:
        stages = ", ".join(f"{k} {v:.1f}" for k, v in r["stages"].items() if k != "total")
        append_row(md, TIMING_TABLE, [f"proxy + lift, budget {r['budget']} ({stages}; cold caches)",
                                      f"{r['n_source']} -> {r['n_target']} verts", f"{r['seconds']:.1f}", "30",
                                      f"{r['peak_rss_mb']:.0f}", *common])
    suffix = "" if set(res["parts"]) == set(OUTPUT_PARTS) else "-" + "-".join(res["parts"])
    write_json(os.path.join(docs, "bench", f"{ds_name}__outputs{suffix}.json"), res)
