import json

import numpy as np
import pytest
from conftest import dataset
from epipolar import epipolar_errors, sift_matches

from wildsplat.io.transforms import read_transforms, write_transforms
from wildsplat.reconstruction import Camera, Image, Reconstruction
from wildsplat.synthetic import SceneConfig, SyntheticScene


def test_round_trip_keeps_cameras_and_poses(tmp_path):
    rec = SyntheticScene(SceneConfig(num_views=5)).reconstruction
    rec.cameras[1] = Camera(1, "OPENCV", 512, 384, np.array([420, 421, 250.5, 190.25, -0.05, 0.01, 1e-3, 2e-4]))
    write_transforms(rec, tmp_path / "transforms.json", ply_file_path="points3D.ply")
    meta = json.loads((tmp_path / "transforms.json").read_text())
    assert meta["ply_file_path"] == "points3D.ply" and meta["camera_model"] == "OPENCV"
    back = read_transforms(tmp_path / "transforms.json")
    assert np.allclose(back.cameras[1].params, rec.cameras[1].params)
    for name, im in rec.image_by_name().items():
        other = back.image_by_name()[name]
        np.testing.assert_allclose(other.R, im.R, atol=1e-12)
        np.testing.assert_allclose(other.tvec, im.tvec, atol=1e-12)


def test_nerfstudio_ray_convention_hits_the_right_pixel(tmp_path):
    """nerfstudio builds ray directions as c2w[:3, :3] @ [(u - cx) / fx, -(v - cy) / fy, -1]
    with pixel centres at (i + 0.5, j + 0.5); a point seen at a pixel must lie on that ray."""
    rec = SyntheticScene(SceneConfig(num_views=3)).reconstruction
    write_transforms(rec, tmp_path / "transforms.json", ply_file_path=None)
    meta = json.loads((tmp_path / "transforms.json").read_text())
    rng = np.random.default_rng(0)
    for frame, im in zip(meta["frames"], sorted(rec.images.values(), key=lambda i: i.name), strict=True):
        c2w = np.array(frame["transform_matrix"])
        X = rng.uniform(-0.5, 0.5, (20, 3))
        (u, v), _ = (lambda r: (r[0].T, r[1]))(im.project(rec.cameras[1], X))
        d = np.stack([(u - meta["cx"]) / meta["fl_x"], -(v - meta["cy"]) / meta["fl_y"], -np.ones_like(u)], 1) @ c2w[:3, :3].T
        to_point = X - c2w[:3, 3]
        cos = np.sum(d * to_point, 1) / np.linalg.norm(d, axis=1) / np.linalg.norm(to_point, axis=1)
        np.testing.assert_allclose(cos, 1.0, atol=1e-9)


def test_multiple_cameras_write_per_frame_intrinsics(tmp_path):
    rec = Reconstruction()
    rec.cameras[1] = Camera(1, "PINHOLE", 100, 80, np.array([90.0, 90, 50, 40]))
    rec.cameras[2] = Camera(2, "PINHOLE", 80, 100, np.array([95.0, 95, 40, 50]))
    rec.images[1] = Image.from_Rt(1, "a.png", 1, np.eye(3), [0, 0, 1.0])
    rec.images[2] = Image.from_Rt(2, "b.png", 2, np.eye(3), [0, 1.0, 1.0])
    write_transforms(rec, tmp_path / "t.json", ply_file_path=None)
    back = read_transforms(tmp_path / "t.json")
    sizes = {(c.width, c.height) for c in back.cameras.values()}
    assert sizes == {(100, 80), (80, 100)}


def test_instant_ngp_fox_reference_is_geometrically_consistent():
    fox = dataset("fox")
    rec = read_transforms(fox / "transforms.json")
    present = sorted(p.name for p in (fox / "images").iterdir())
    assert len(present) == 50 and set(present) <= set(rec.image_by_name())
    assert rec.cameras[1].model == "OPENCV" and rec.cameras[1].width == 1080
    pa, pb, _ = sift_matches(fox / "images" / present[10], fox / "images" / present[12])
    err = epipolar_errors(rec, present[10], present[12], pa, pb)
    assert len(err) > 100
    assert np.median(err) < 1.5, np.median(err)
    # The same check with the y axis left in OpenGL convention must fail clearly.
    flipped = read_transforms(fox / "transforms.json")
    for im in flipped.images.values():
        R = np.diag([1.0, -1.0, -1.0]) @ im.R
        flipped.images[im.id] = Image.from_Rt(im.id, im.name, im.camera_id, R, np.diag([1.0, -1.0, -1.0]) @ im.tvec)
    flipped_im = {n: i for n, i in flipped.image_by_name().items()}
    flipped_im[present[12]] = rec.image_by_name()[present[12]]
    wrong = epipolar_errors(
        Reconstruction(flipped.cameras, {i.id: i for i in flipped_im.values()}), present[10], present[12], pa, pb
    )
    assert np.median(wrong) > 10 * np.median(err)


@pytest.mark.parametrize("bad", ["{", '{"frames": 3}'])
def test_unreadable_transforms_is_a_clear_error(tmp_path, bad):
    from wildsplat.errors import WildsplatError

    (tmp_path / "t.json").write_text(bad)
    with pytest.raises(WildsplatError):
        read_transforms(tmp_path / "t.json")
