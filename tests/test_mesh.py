import numpy as np
import pytest

from diffumatch.mesh import MeshError, clean_mesh, load_mesh, save_off, triangulate


def grid(n=4):
    xs, ys = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    v = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], 1).astype(float)
    quads = [[i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1] for i in range(n - 1) for j in range(n - 1)]
    return v, np.array(quads)


@pytest.mark.parametrize("verts, faces, needle", [
    (np.zeros((0, 3)), np.zeros((0, 3), int), "empty"),
    (np.eye(3), np.array([[0, 1, 2]]), "too small"),
    (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [np.nan, 0, 1]]), np.array([[0, 1, 2], [0, 2, 3]]), "NaN"),
    (np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]]), np.array([[0, 1, 2], [1, 2, 3]]), "degenerate"),
    (np.random.rand(4, 3), np.array([[0, 1, 2], [0, 2, 7]]), "out of range"),
    (np.random.rand(4, 3), np.array([[0, -1, 2]]), "out of range"),
    (np.random.rand(4, 3), np.zeros((0, 3), int), "no faces"),
    (np.random.rand(4, 2), np.array([[0, 1, 2]]), "(n, 3)"),
])
def test_bad_input_raises_clear_error(verts, faces, needle):
    with pytest.raises(MeshError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        clean_mesh(verts, faces)


def test_ngons_and_quads_are_triangulated():
    v, q = grid(4)
    assert triangulate(q).shape == (18, 3)
    ngons = [[0, 1, 5, 4], [1, 2, 3, 7, 6, 5]]
    tris = triangulate(ngons)
    assert tris.shape == (2 + 4, 3)
    assert set(tris.ravel()) == {0, 1, 2, 3, 4, 5, 6, 7}
    with pytest.raises(MeshError, match="corners"):
        triangulate([[0, 1]])


def test_clean_mesh_merges_duplicates_drops_degenerate_and_unreferenced():
    v, q = grid(4)
    f = triangulate(q)
    # add a duplicate of vertex 5, a face using it, a zero-area face and an unreferenced vertex
    v2 = np.vstack([v, v[5], [9.0, 9.0, 9.0]])
    f2 = np.vstack([f, [[16, 6, 10]], [[0, 0, 1]]])
    m = clean_mesh(v2, f2, normalise=False)
    assert m.n_verts == 16
    assert m.vertex_map[16] == m.vertex_map[5]
    assert m.vertex_map[17] == -1
    assert (m.input_index == np.arange(16)).all()  # input order is preserved
    assert len(m.faces) == len(f)  # the duplicate face (16, 6, 10) ~ (5, 6, 10) is dropped if present
    assert np.allclose(m.verts, v)


def test_normalisation_unit_area_and_centroid():
    v, q = grid(5)
    m = clean_mesh(v * 7 + 3, q)
    from diffumatch.mesh import face_areas

    assert np.isclose(face_areas(m.verts, m.faces).sum(), 1.0)
    assert np.allclose(m.verts.mean(0)[:2], 0, atol=1e-12)
    assert np.allclose(m.to_input_space(m.verts), v * 7 + 3)


def test_file_formats_roundtrip(tmp_path, small_creature):
    v, f = small_creature
    save_off(tmp_path / "a.off", v, f)
    with open(tmp_path / "a.obj", "w") as fh:
        fh.writelines(f"v {x} {y} {z}\n" for x, y, z in v)
        fh.writelines(f"f {a + 1}/1 {b + 1} {c + 1}\n" for a, b, c in f)
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\nproperty float x\nproperty float y\n" \
             f"property float z\nelement face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    body = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    body["n"], body["i"] = 3, f
    with open(tmp_path / "a.ply", "wb") as fh:
        fh.write(header.encode())
        fh.write(v.astype("<f4").tobytes())
        fh.write(body.tobytes())
    with open(tmp_path / "b.ply", "w") as fh:
        fh.write(f"ply\nformat ascii 1.0\nelement vertex {len(v)}\nproperty double x\nproperty double y\n"
                 f"property double z\nelement face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
        fh.writelines(f"{x} {y} {z}\n" for x, y, z in v)
        fh.writelines(f"3 {a} {b} {c}\n" for a, b, c in f)
    for name, tol in [("a.off", 1e-6), ("a.obj", 1e-9), ("a.ply", 1e-6), ("b.ply", 1e-9)]:
        lv, lf = load_mesh(tmp_path / name)
        assert np.allclose(lv, v, atol=tol), name
        assert (np.asarray(lf) == f).all(), name


def test_load_errors(tmp_path):
    with pytest.raises(MeshError, match="no such"):
        load_mesh(tmp_path / "missing.off")
    (tmp_path / "x.stl").write_text("solid")
    with pytest.raises(MeshError, match="unsupported"):
        load_mesh(tmp_path / "x.stl")
    (tmp_path / "bad.off").write_text("OFF\n10 5 0\n0 0 0\n")
    with pytest.raises(MeshError, match="bad.off"):
        load_mesh(tmp_path / "bad.off")
