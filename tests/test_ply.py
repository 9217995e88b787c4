import numpy as np
import pycolmap
import pytest

from wildsplat.errors import WildsplatError
from wildsplat.io.ply import read_cloud, read_vertices, write_cloud, write_vertices
from wildsplat.reconstruction import DenseCloud


def _cloud(n=1000, seed=0):
    rng = np.random.default_rng(seed)
    return DenseCloud(
        rng.normal(size=(n, 3)).astype(np.float32),
        rng.integers(0, 256, (n, 3)).astype(np.uint8),
        rng.random(n).astype(np.float32),
        rng.normal(size=(n, 3)).astype(np.float32),
        rng.integers(2, 16, n).astype(np.uint8),
    )


def test_round_trip(tmp_path):
    cloud = _cloud()
    write_cloud(tmp_path / "c.ply", cloud)
    back = read_cloud(tmp_path / "c.ply")
    for a, b in [
        (cloud.xyz, back.xyz),
        (cloud.rgb, back.rgb),
        (cloud.confidence, back.confidence),
        (cloud.normals, back.normals),
        (cloud.views, back.views),
    ]:
        assert np.array_equal(a, b)
    assert "property uchar views" in (tmp_path / "c.ply").read_bytes()[:400].decode(errors="ignore")


def test_pycolmap_reads_ours_and_we_read_pycolmaps(tmp_path):
    cloud = _cloud(200)
    write_cloud(tmp_path / "ours.ply", DenseCloud(cloud.xyz, cloud.rgb))
    rec = pycolmap.Reconstruction()
    rec.import_PLY(str(tmp_path / "ours.ply"))
    xyz = np.array([p.xyz for p in rec.points3D.values()])
    rgb = np.array([p.color for p in rec.points3D.values()])
    order = np.lexsort(xyz.T)
    ref_order = np.lexsort(cloud.xyz.astype(np.float64).T)
    np.testing.assert_array_equal(xyz[order], cloud.xyz.astype(np.float64)[ref_order])
    np.testing.assert_array_equal(rgb[order], cloud.rgb[ref_order])
    rec.export_PLY(str(tmp_path / "theirs.ply"))
    back = read_cloud(tmp_path / "theirs.ply")
    order_b = np.lexsort(back.xyz.astype(np.float64).T)
    np.testing.assert_allclose(back.xyz[order_b], cloud.xyz[ref_order], atol=1e-6)
    np.testing.assert_array_equal(back.rgb[order_b], cloud.rgb[ref_order])


def test_reads_ascii_and_big_endian(tmp_path):
    (tmp_path / "a.ply").write_text(
        "ply\nformat ascii 1.0\ncomment hi\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nelement face 0\n"
        "property list uchar int vertex_indices\nend_header\n1 2 3 10 20 30\n4 5 6 40 50 60\n"
    )
    c = read_cloud(tmp_path / "a.ply")
    np.testing.assert_array_equal(c.xyz, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(c.rgb, [[10, 20, 30], [40, 50, 60]])
    header = b"ply\nformat binary_big_endian 1.0\nelement vertex 1\n"
    header += b"property double x\nproperty double y\nproperty double z\nend_header\n"
    (tmp_path / "b.ply").write_bytes(header + np.array([1.5, -2.0, 3.25], dtype=">f8").tobytes())
    np.testing.assert_array_equal(read_cloud(tmp_path / "b.ply").xyz, [[1.5, -2.0, 3.25]])


def test_3dgs_layout_columns_survive(tmp_path):
    n = 5
    table = {
        k: np.arange(n, dtype=np.float32) + i for i, k in enumerate(["x", "y", "z", "f_dc_0", "opacity", "scale_0", "rot_0"])
    }
    write_vertices(tmp_path / "g.ply", table)
    back = read_vertices(tmp_path / "g.ply")
    assert list(back) == list(table)
    assert all(np.array_equal(back[k], table[k]) for k in table)


def test_bad_ply_is_a_clear_error(tmp_path):
    (tmp_path / "x.ply").write_text("not a ply")
    with pytest.raises(WildsplatError, match="not a PLY"):
        read_cloud(tmp_path / "x.ply")
    write_cloud(tmp_path / "t.ply", _cloud(10))
    data = (tmp_path / "t.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(data[:-7])
    with pytest.raises(WildsplatError, match="truncated"):
        read_cloud(tmp_path / "t.ply")
