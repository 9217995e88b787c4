from pathlib import Path

import numpy as np
import pycolmap
import pytest

from wildsplat.errors import WildsplatError
from wildsplat.io.colmap import read_model, write_model
from wildsplat.reconstruction import Camera, Image, Point3D, Reconstruction


def _synthetic_pycolmap(tmp_path: Path) -> pycolmap.Reconstruction:
    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_rigs = 2
    opts.num_cameras_per_rig = 1
    opts.num_frames_per_rig = 4
    opts.num_points3D = 60
    opts.camera_model_id = pycolmap.CameraModelId.SIMPLE_RADIAL
    pycolmap.set_random_seed(0)
    rec = pycolmap.synthesize_dataset(opts)
    assert rec.num_reg_images() == 8 and rec.num_points3D() == 60
    return rec


def assert_same_as_pycolmap(ours: Reconstruction, ref: pycolmap.Reconstruction) -> None:
    assert set(ours.cameras) == set(ref.cameras)
    for cid, cam in ref.cameras.items():
        mine = ours.cameras[cid]
        assert (mine.model, mine.width, mine.height) == (cam.model.name, cam.width, cam.height)
        assert np.array_equal(mine.params, cam.params)
    assert set(ours.images) == set(ref.images)
    for iid, im in ref.images.items():
        mine = ours.images[iid]
        pose = im.cam_from_world()
        x, y, z, w = pose.rotation.quat
        assert mine.name == im.name and mine.camera_id == im.camera_id
        assert np.array_equal(mine.qvec, [w, x, y, z])
        assert np.array_equal(mine.tvec, pose.translation)
        xy = np.array([p.xy for p in im.points2D]).reshape(-1, 2)
        ids = np.array([p.point3D_id if p.has_point3D() else -1 for p in im.points2D])
        assert np.array_equal(mine.keypoints, xy)
        assert np.array_equal(mine.point3D_ids, ids)
    assert set(ours.points3D) == set(ref.points3D)
    for pid, pt in ref.points3D.items():
        mine = ours.points3D[pid]
        assert np.array_equal(mine.xyz, pt.xyz) and np.array_equal(mine.rgb, pt.color)
        assert mine.error == pt.error
        track = sorted((el.image_id, el.point2D_idx) for el in pt.track.elements)
        assert sorted(map(tuple, mine.track.tolist())) == track


@pytest.mark.parametrize("fmt", ["bin", "txt"])
def test_we_read_pycolmap_files_value_for_value(tmp_path, fmt):
    ref = _synthetic_pycolmap(tmp_path)
    (tmp_path / "m").mkdir()
    (ref.write_binary if fmt == "bin" else ref.write_text)(str(tmp_path / "m"))
    assert_same_as_pycolmap(read_model(tmp_path / "m"), ref)


@pytest.mark.parametrize("fmt", ["bin", "txt"])
def test_pycolmap_reads_our_files_value_for_value(tmp_path, fmt):
    ref = _synthetic_pycolmap(tmp_path)
    (tmp_path / "m").mkdir()
    ref.write_binary(str(tmp_path / "m"))
    ours = read_model(tmp_path / "m")
    write_model(ours, tmp_path / "ours", fmt)
    back = pycolmap.Reconstruction(str(tmp_path / "ours"))
    assert_same_as_pycolmap(ours, back)
    assert back.num_reg_images() == ref.num_reg_images()


def test_round_trip_bin_and_txt_agree(tmp_path):
    rec = Reconstruction()
    rec.cameras[3] = Camera(3, "OPENCV", 640, 480, np.array([500, 505, 320.5, 240.25, -0.1, 0.01, 1e-3, -2e-4]))
    rec.images[7] = Image.from_Rt(
        7, "a b.jpg", 3, np.eye(3), [0.1, 0.2, 0.3], keypoints=[[1.5, 2.5], [3.0, 4.0]], point3D_ids=[11, -1]
    )
    rec.images[8] = Image(8, "c.png", 3, [0.9, 0.1, 0.0, 0.1], [1.0, 0, 0])
    rec.points3D[11] = Point3D([1 / 3, 2.0, 5.0], [1, 2, 3], 0.123456789, [[7, 0]])
    for fmt in ("bin", "txt"):
        write_model(rec, tmp_path / fmt, fmt)
        back = read_model(tmp_path / fmt)
        assert back.images[7].name == "a b.jpg"
        assert np.array_equal(back.cameras[3].params, rec.cameras[3].params)
        assert np.array_equal(back.images[7].keypoints, rec.images[7].keypoints)
        assert np.array_equal(back.images[8].qvec, rec.images[8].qvec)
        assert len(back.images[8].keypoints) == 0
        assert np.array_equal(back.points3D[11].xyz, rec.points3D[11].xyz)
        assert back.points3D[11].error == rec.points3D[11].error


def test_corrupt_or_missing_model_is_a_clear_error(tmp_path):
    with pytest.raises(WildsplatError, match="holds no COLMAP model"):
        read_model(tmp_path)
    ref = _synthetic_pycolmap(tmp_path)
    ref.write_binary(str(tmp_path))
    data = (tmp_path / "images.bin").read_bytes()
    (tmp_path / "images.bin").write_bytes(data[: len(data) // 2])
    with pytest.raises(WildsplatError, match="corrupt"):
        read_model(tmp_path)


def test_inconsistent_track_is_refused(tmp_path):
    rec = Reconstruction()
    rec.cameras[1] = Camera(1, "SIMPLE_PINHOLE", 10, 10, np.array([10.0, 5, 5]))
    rec.images[1] = Image.from_Rt(1, "a.png", 1, np.eye(3), np.zeros(3), keypoints=[[1, 1]], point3D_ids=[-1])
    rec.points3D[1] = Point3D([0, 0, 1], [0, 0, 0], 0.0, [[1, 0]])
    with pytest.raises(WildsplatError, match="inconsistent"):
        write_model(rec, tmp_path / "m")
    assert not (tmp_path / "m").exists()
