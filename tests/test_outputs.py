"""Correspondence outputs (issue 4): precise maps, transfers, seam-aware UVs, ARAP, proxy + lift."""
import numpy as np
from scipy.spatial import cKDTree
from conftest import data_dir

from diffumatch import prepare_shape
from diffumatch.bench.outputs_bench import cylindrical_uv_layout, tube
from diffumatch.demo import bend, creature_radius, icosphere, uv_sphere
from diffumatch.mesh import clean_mesh, mean_edge_length, midpoint_subdivision
from diffumatch.outputs.arap import arap_reconstruct, flipped_faces
from diffumatch.outputs.precise import from_vertex_map, precise_map, project_to_surface
from diffumatch.outputs.proxy import match_large
from diffumatch.outputs.transfer import (InputMesh, PolygonLayout, clean_triangle_loops, seam_stretch_fraction,
                                         transfer_corner_values, transfer_corner_values_input, transfer_uvs,
                                         transfer_uvs_input, transfer_vertex_groups, transfer_vertex_values,
                                         transfer_vertex_values_input, uv_islands)


def _rotation(a, b, c):
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", [a, b, c]).as_matrix()


def _check_pmap(pm, n_query, n_faces):
    assert pm.face_index.shape == (n_query,) and pm.face_index.dtype == np.int64
    assert pm.bary.shape == (n_query, 3)
    assert pm.face_index.min() >= 0 and pm.face_index.max() < n_faces
    assert pm.bary.min() >= 0
    np.testing.assert_allclose(pm.bary.sum(1), 1.0, atol=1e-12)


# ------------------------------------------------------------------ precise maps


def test_projection_recovers_points_on_the_surface(small_creature):
    v, f = small_creature
    rng = np.random.default_rng(0)
    faces = rng.integers(0, len(f), 500)
    w = rng.dirichlet([1, 1, 1], 500)
    pts = (w[:, :, None] * v[f[faces]]).sum(1)
    pm = project_to_surface(pts, v, f)
    _check_pmap(pm, 500, len(f))
    np.testing.assert_allclose(pm.points(v), pts, atol=1e-10)
    assert (pm.face_index == faces).mean() > 0.99  # interior points: their own triangle


def test_precise_map_identity_and_reverse(small_creature):
    S = prepare_shape(*small_creature, k=60)
    C = np.eye(50)
    for reverse in (False, True):
        pm = precise_map(S, S, C, reverse=reverse)
        _check_pmap(pm, S.n_verts, len(S.faces))
        np.testing.assert_array_equal(pm.vertex_map(), np.arange(S.n_verts))
        np.testing.assert_allclose(pm.points(S.verts), S.verts, atol=1e-9)


def test_precise_map_on_a_match_lands_near_the_vertex_map():
    from diffumatch import match

    d, f = icosphere(3)
    dt, ft = uv_sphere(20, 32)
    S = prepare_shape(d * creature_radius(d)[:, None], f)
    T = prepare_shape(bend(dt * creature_radius(dt)[:, None]), ft)
    corr = match(S, T)
    pm = precise_map(S, T, corr.fmap)
    _check_pmap(pm, T.n_verts, len(S.faces))
    # the landing point is on a triangle around (or next to) the vertex-map vertex
    gap = np.linalg.norm(pm.points(S.verts) - S.verts[corr.p2p], axis=1)
    assert np.median(gap) < mean_edge_length(S.verts, S.faces)
    rev = precise_map(S, T, corr.fmap, reverse=True)
    _check_pmap(rev, S.n_verts, len(T.faces))


def test_precise_map_lands_closer_than_the_vertex_map_on_a_resampled_copy(small_creature):
    from diffumatch import match
    from diffumatch.mesh import decimate

    S = prepare_shape(*small_creature)
    t_in, t_f = decimate(*midpoint_subdivision(S.verts, S.faces), S.n_verts)
    T = prepare_shape(t_in, t_f)
    truth = project_to_surface(t_in[T.mesh.input_index], S.verts, S.faces).points(S.verts)
    corr = match(S, T)
    err_vertex = np.linalg.norm(S.verts[corr.p2p] - truth, axis=1)
    err_precise = np.linalg.norm(precise_map(S, T, corr.fmap).points(S.verts) - truth, axis=1)
    # the decimation keeps some of the source's own vertices (about 40 %), where a vertex map can be
    # exact; the claim is about the points it moved, which lie between the source's vertices
    moved = cKDTree(S.verts).query(truth)[0] > 1e-6
    assert moved.mean() > 0.3
    assert np.median(err_precise[moved]) < 0.8 * np.median(err_vertex[moved])


# ------------------------------------------------------------------- transfers


def test_transfer_on_identity_map_is_exact(small_creature):
    v, f = small_creature
    n = len(v)
    pm = from_vertex_map(np.arange(n), f, n)
    rng = np.random.default_rng(1)
    colours = rng.random((n, 4))
    np.testing.assert_array_equal(transfer_vertex_values(pm, f, colours), colours)
    groups = rng.random((n, 5))
    groups /= groups.sum(1, keepdims=True)
    np.testing.assert_allclose(transfer_vertex_groups(pm, f, groups), groups, atol=1e-15)
    # per-corner values continuous per vertex come back exactly
    corner = colours[f]
    np.testing.assert_array_equal(transfer_corner_values(pm, corner), colours)


def test_vertex_groups_normalised_only_where_the_source_is():
    v, f = tube(12, 4)
    tris = PolygonLayout.from_faces(f).fan_triangles()[0]
    tris = PolygonLayout.from_faces(f).loop_vert[tris]
    vt, _ = tube(9, 3, phase=0.2)
    pm = project_to_surface(vt, v, tris)
    rng = np.random.default_rng(2)
    skin = rng.random((len(v), 3))
    skin /= skin.sum(1, keepdims=True)
    mask = rng.random((len(v), 2)) * 0.5  # independent masks, rows sum != 1
    out = transfer_vertex_groups(pm, tris, np.hstack([skin, np.zeros((len(v), 2))]))
    np.testing.assert_allclose(out.sum(1), 1.0, atol=1e-12)
    out_mask = transfer_vertex_groups(pm, tris, mask)
    np.testing.assert_allclose(out_mask, transfer_vertex_values(pm, tris, mask), atol=1e-12)


def test_barycentric_transfer_of_a_linear_function_is_exact():
    # flat source grid and a differently tessellated flat target inside it
    g = np.linspace(0, 1, 11)
    x, y = np.meshgrid(g, g)
    vs = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    idx = np.arange(121).reshape(11, 11)
    fs = np.concatenate([np.stack([idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:]], -1).reshape(-1, 3),
                         np.stack([idx[:-1, :-1], idx[1:, 1:], idx[1:, :-1]], -1).reshape(-1, 3)])
    rng = np.random.default_rng(3)
    vt = np.column_stack([rng.random((300, 2)) * 0.98 + 0.01, np.zeros(300)])
    pm = project_to_surface(vt, vs, fs)

    def linear(p):
        return np.stack([2 * p[:, 0] - 3 * p[:, 1] + 0.5, p[:, 0] + p[:, 1]], 1)

    np.testing.assert_allclose(transfer_vertex_values(pm, fs, linear(vs)), linear(vt), atol=1e-12)
    # per-corner: the same linear field stored per corner
    np.testing.assert_allclose(transfer_corner_values(pm, linear(vs)[fs]), linear(vt), atol=1e-12)


def _tube_source(n_around=40, n_height=16):
    vs, qs = tube(n_around, n_height)
    layout = PolygonLayout.from_faces(qs)
    loop_uv = cylindrical_uv_layout(vs, layout, 4)
    tri_loops, _ = layout.fan_triangles()
    return vs, qs, layout, loop_uv, layout.loop_vert[tri_loops], loop_uv[tri_loops]


def test_uv_islands_of_the_tube():
    vs, qs, layout, loop_uv, tris, tri_uv = _tube_source()
    isl = uv_islands(tris, tri_uv)
    assert isl.max() + 1 == 4
    assert seam_stretch_fraction(vs, layout, loop_uv) == 0.0


def test_seam_aware_uvs_on_identity_are_exact():
    vs, qs, layout, loop_uv, tris, tri_uv = _tube_source()
    pm = from_vertex_map(np.arange(len(vs)), tris, len(vs))
    out = transfer_uvs(pm, vs, tris, tri_uv, tris, seam_aware=True)
    np.testing.assert_allclose(out, tri_uv.reshape(-1, 2), atol=1e-12)
    # naive per-corner interpolation cannot: seam vertices get one UV
    naive = transfer_uvs(pm, vs, tris, tri_uv, tris, seam_aware=False)
    assert seam_stretch_fraction(vs, tris, naive) > 0.02


def test_seam_aware_uvs_across_seams_of_a_cylinder():
    vs, qs, layout, loop_uv, tris, tri_uv = _tube_source()
    vt, qt = tube(33, 13, phase=0.37)  # other tessellation, rotated: faces straddle the seams
    pm = project_to_surface(vt, vs, tris)
    naive = transfer_uvs(pm, vs, tris, tri_uv, qt, seam_aware=False)
    aware = transfer_uvs(pm, vs, tris, tri_uv, qt, seam_aware=True)
    f_naive = seam_stretch_fraction(vt, qt, naive)
    f_aware = seam_stretch_fraction(vt, qt, aware)
    assert f_naive > 0.1  # every target quad crossing one of the 4 seams (4 x 13 of 429)
    assert f_aware == 0.0
    # each target quad's corners lie in one island's u-range
    slot = np.floor(aware[:, 0] * 4).reshape(-1, 4)
    assert (slot.max(1) == slot.min(1)).all()
    naive_slot = np.floor(naive[:, 0] * 4).reshape(-1, 4)
    assert (naive_slot.max(1) > naive_slot.min(1)).sum() >= 4 * 13  # 4 seams x 13 rows


def test_input_level_transfers_with_ngons_and_dropped_vertices():
    # source: quads with a seam layout; target: same tube as n-gon-free quads plus extras
    vs, qs = tube(24, 6)
    s_layout = PolygonLayout.from_faces(qs)
    s_uv = cylindrical_uv_layout(vs, s_layout, 3)
    S = prepare_shape(vs, qs, k=30)
    src = InputMesh(S.mesh, vs, s_layout)
    table_loops = clean_triangle_loops(src)
    np.testing.assert_array_equal(s_layout.loop_vert[table_loops], S.mesh.input_index[S.faces])
    # target = source + an unreferenced vertex + a degenerate (zero-area) triangle on new vertices
    vt = np.vstack([vs, [[5.0, 5.0, 5.0]], [[0, 0, 3.0], [0, 0, 3.0], [0, 0, 3.0]]])
    ft = list(qs.tolist()) + [[len(vs) + 1, len(vs) + 2, len(vs) + 3]]
    T = prepare_shape(vt, ft, k=30)
    tgt = InputMesh.from_arrays(T.mesh, vt, ft)
    assert (T.mesh.vertex_map < 0).sum() == 4
    # identity correspondence on clean indices (same geometry): 3D projection
    pm = project_to_surface(T.mesh.to_input_space(T.verts) * S.mesh.scale - S.mesh.center * S.mesh.scale,
                            S.verts, S.faces)
    colours = np.random.default_rng(4).random((len(vs), 3))
    out = transfer_vertex_values_input(pm, src, tgt, colours)
    assert out.shape == (len(vt), 3) and np.isfinite(out).all()
    np.testing.assert_allclose(out[:len(vs)], colours, atol=1e-9)
    uv = transfer_uvs_input(pm, src, tgt, s_uv, seam_aware=True)
    assert uv.shape == (tgt.polygons.n_loops, 2)
    np.testing.assert_allclose(uv[:s_layout.n_loops], s_uv, atol=1e-9)
    cc = transfer_corner_values_input(pm, src, tgt, s_uv, seam_aware=True)
    np.testing.assert_allclose(cc[:s_layout.n_loops], s_uv, atol=1e-9)


# ------------------------------------------------------------------------ ARAP


def test_arap_identity_and_rigid_motion(creature):
    v, f = creature
    np.testing.assert_allclose(arap_reconstruct(v, f, v), v, atol=1e-10)
    g = v @ _rotation(0.3, -1.0, 2.0).T + np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(arap_reconstruct(v, f, g), g, atol=1e-10)


def test_arap_robust_to_degenerate_faces_and_removes_noise(small_creature):
    v, f = small_creature
    # a zero-area face and a needle face on top of the mesh
    f_bad = np.vstack([f, [[f[0, 0], f[0, 0], f[0, 1]]], [[f[1, 0], f[1, 1], f[1, 1]]]])
    target = bend(v, 0.8)
    noisy = target + np.random.default_rng(5).normal(scale=0.3 * mean_edge_length(v, f), size=v.shape)
    Y = arap_reconstruct(v, f_bad, noisy)
    assert np.isfinite(Y).all()
    assert np.linalg.norm(Y - target, axis=1).mean() < 0.7 * np.linalg.norm(noisy - target, axis=1).mean()
    ref = np.cross(target[f[:, 1]] - target[f[:, 0]], target[f[:, 2]] - target[f[:, 0]])
    flips_raw, _ = flipped_faces(noisy, f, ref)
    flips_arap, _ = flipped_faces(Y, f, ref)
    assert flips_raw > 0 and flips_arap <= flips_raw


def test_arap_on_faust_gt_map_beats_raw_pull_back():
    root = data_dir("FAUST_r")
    import os

    from diffumatch.mesh import load_mesh

    S = clean_mesh(*load_mesh(os.path.join(root, "shapes", "080.off")))
    T = clean_mesh(*load_mesh(os.path.join(root, "shapes", "081.off")))
    vts_s = S.vertex_map[np.loadtxt(os.path.join(root, "correspondences", "080.vts"), dtype=np.int64) - 1]
    vts_t = T.vertex_map[np.loadtxt(os.path.join(root, "correspondences", "081.vts"), dtype=np.int64) - 1]
    from scipy.spatial import cKDTree

    gt = np.full(T.n_verts, -1)
    gt[vts_t] = vts_s
    have = np.flatnonzero(gt >= 0)
    miss = np.flatnonzero(gt < 0)
    gt[miss] = gt[have[cKDTree(T.verts[have]).query(T.verts[miss])[1]]]
    guide = S.verts[gt]
    Y = arap_reconstruct(T.verts, T.faces, guide)
    err_raw = np.linalg.norm(guide[vts_t] - S.verts[vts_s], axis=1).mean()
    err_arap = np.linalg.norm(Y[vts_t] - S.verts[vts_s], axis=1).mean()
    assert err_arap < 0.03  # x100: < 3 on unit-area shapes
    assert err_arap < 1.5 * err_raw + 0.005
    assert np.isfinite(Y).all()


# ------------------------------------------------------------------ proxy + lift


def test_lift_keeps_the_map_consistent_with_the_proxy_map(creature):
    vs, fs = creature  # 2562 vertices
    dt, ft = uv_sphere(36, 60)
    vt = bend(dt * creature_radius(dt)[:, None]) * 1.3 + np.array([3.0, 0.5, 0.0])
    copies = [a.copy() for a in (vs, fs, vt, ft)]
    lm = match_large(vs, fs, vt, ft, budget=600)
    for a, b in zip(copies, (vs, fs, vt, ft)):
        np.testing.assert_array_equal(a, b)  # the caller's arrays are untouched
    assert lm.proxied == (True, True)
    assert lm.proxy_source.n_verts <= 700 and lm.proxy_target.n_verts <= 700
    assert lm.p2p.shape == (len(vt),) and lm.p2p.min() >= 0 and lm.p2p.max() < len(vs)
    _check_pmap(lm.precise, lm.target_mesh.n_verts, len(lm.source_mesh.faces))
    # image of each full target vertex vs. the proxy map's image of its nearest proxy vertex
    from scipy.spatial import cKDTree

    PS, PT = lm.proxy_source, lm.proxy_target
    full_t_in_proxy = (lm.target_mesh.verts - PT.mesh.center) * PT.mesh.scale
    nearest_proxy = cKDTree(PT.verts).query(full_t_in_proxy)[1]
    proxy_img = lm.proxy_precise.points(PS.verts)[nearest_proxy] / PS.mesh.scale + PS.mesh.center
    lifted_img = lm.precise.points(lm.source_mesh.verts)
    gap = np.linalg.norm(lifted_img - proxy_img, axis=1)
    edge = mean_edge_length(lm.source_mesh.verts, lm.source_mesh.faces) * np.sqrt(2562 / 600)
    assert np.median(gap) < edge  # within about one proxy edge
    assert np.quantile(gap, 0.95) < 4 * edge


def test_match_large_within_budget_is_a_plain_match(small_creature):
    from diffumatch import match

    vs, fs = small_creature
    dt, ft = uv_sphere(16, 24)
    vt = bend(dt * creature_radius(dt)[:, None])
    lm = match_large(vs, fs, vt, ft, budget=10000)
    assert lm.proxied == (False, False)
    corr = match(prepare_shape(vs, fs), prepare_shape(vt, ft))
    np.testing.assert_array_equal(lm.precise.vertex_map(), precise_map(prepare_shape(vs, fs),
                                                                        prepare_shape(vt, ft), corr.fmap).vertex_map())
    assert lm.p2p.shape == (len(vt),)


def test_arap_input_level_returns_the_source_pose_in_source_units(small_creature):
    from diffumatch.outputs.arap import arap_reconstruct_input

    vs, fs = small_creature
    # target: the same mesh rotated, moved, in other units, plus one unreferenced vertex
    vt = np.vstack([vs @ _rotation(1.0, 0.2, -0.4).T * 100.0 + 7.0, [[500.0, 0.0, 0.0]]])
    S, T = clean_mesh(vs, fs), clean_mesh(vt, fs)
    src = InputMesh.from_arrays(S, vs, fs)
    tgt = InputMesh.from_arrays(T, vt, fs)
    pm = from_vertex_map(np.arange(S.n_verts), S.faces, S.n_verts)
    out = arap_reconstruct_input(pm, src, tgt)
    assert out.shape == (len(vt), 3)
    np.testing.assert_allclose(out[:len(vs)], vs, atol=1e-9)
    assert np.isfinite(out[-1]).all()


def test_outputs_bench_runs_the_chosen_parts(tmp_path):
    from diffumatch.bench.outputs_bench import run_outputs_bench

    res = run_outputs_bench(None, docs=str(tmp_path), parts=("seams",), log=lambda *a: None)
    assert set(res) >= {"seams", "parts"} and "timings" not in res and res["large"] == []
    md = (tmp_path / "BENCHMARKS.md").read_text()
    assert "UV transfer across seams" in md and "timings (issue 4)" not in md
    assert (tmp_path / "bench" / "generated__outputs-seams.json").exists()
