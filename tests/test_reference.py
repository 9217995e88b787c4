import numpy as np
import pytest
from conftest import dataset
from epipolar import epipolar_errors, sift_matches

from wildsplat.errors import WildsplatError
from wildsplat.io.reference import read_idr_cameras, read_llff_poses, read_reference
from wildsplat.metrics import pose_metrics


def test_dtu_idr_cameras_fit_the_cropped_images():
    dtu = dataset("dtu24")
    rec = read_idr_cameras(dtu / "cameras.npz", dtu / "image", crop=(200, 0), scale=0.32)
    assert len(rec.images) == 49 and rec.cameras[1].width == 384
    # Normalised by scale_mat: the object sits in the unit sphere, cameras outside it.
    assert np.all(np.linalg.norm(rec.centers(), axis=1) > 1.0)
    errs, wrong = [], []
    naive = read_idr_cameras(dtu / "cameras.npz", dtu / "image", scale=384 / 1600)
    for i in (0, 10, 20, 30):
        a, b = rec.images[i + 1].name, rec.images[i + 2].name
        pa, pb, _ = sift_matches(dtu / "image" / a, dtu / "image" / b)
        errs.append(np.median(epipolar_errors(rec, a, b, pa, pb)))
        wrong.append(np.median(epipolar_errors(naive, a, b, pa, pb)))
    assert max(errs) < 1.5, errs
    assert all(w > 2 * e for w, e in zip(wrong, errs, strict=True)), (errs, wrong)


def _llff_from_opencv(rec):
    """LLFF's imgs2poses: c2w columns (right, down, forward) -> (down, right, back), plus hwf."""
    rows = []
    for im in sorted(rec.images.values(), key=lambda i: i.name):
        cam = rec.cameras[im.camera_id]
        c2w = np.linalg.inv(im.world_to_cam)[:3]
        m = np.concatenate([c2w[:, 1:2], c2w[:, 0:1], -c2w[:, 2:3], c2w[:, 3:4], [[cam.height], [cam.width], [cam.focal[0]]]], 1)
        rows.append(np.r_[m.ravel(), 0.5, 10.0])
    return np.array(rows)


def test_llff_poses_bounds_round_trip(tmp_path, scene_dir):
    from wildsplat.io.transforms import read_transforms

    truth = read_transforms(scene_dir / "transforms.json")
    np.save(tmp_path / "poses_bounds.npy", _llff_from_opencv(truth))
    rec = read_llff_poses(tmp_path / "poses_bounds.npy", scene_dir / "images")
    m = pose_metrics(rec, truth)
    assert m.ate_max < 1e-9 and m.rot_error_max_deg < 1e-6 and m.sim3_scale == pytest.approx(1.0)
    assert rec.cameras[1].focal[0] == pytest.approx(truth.cameras[1].focal[0])


def test_read_reference_dispatch_and_errors(tmp_path, scene_dir):
    assert len(read_reference(scene_dir / "transforms.json").images) == 10
    with pytest.raises(WildsplatError, match="does not exist"):
        read_reference(tmp_path / "missing.json")
    (tmp_path / "poses_bounds.npy").write_bytes(b"junk")
    with pytest.raises(WildsplatError, match="image folder"):
        read_reference(tmp_path / "poses_bounds.npy")
    with pytest.raises(WildsplatError, match=r"is not a NumPy \.npy array"):
        read_reference(tmp_path / "poses_bounds.npy", scene_dir / "images")
    (tmp_path / "x.yaml").write_text("")
    with pytest.raises(WildsplatError, match="unknown reference format"):
        read_reference(tmp_path / "x.yaml")
