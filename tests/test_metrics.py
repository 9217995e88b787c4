import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from skimage.metrics import structural_similarity

from wildsplat.errors import WildsplatError
from wildsplat.geometry import Sim3
from wildsplat.metrics import chamfer, pose_auc, pose_metrics, psnr, reprojection_stats, ssim, trajectory_diameter
from wildsplat.reconstruction import Image, Reconstruction
from wildsplat.synthetic import SceneConfig, SyntheticScene


def _transformed(rec: Reconstruction, sim: Sim3) -> Reconstruction:
    """The same cameras in a world mapped by ``sim``."""
    out = Reconstruction(cameras=rec.cameras)
    for iid, im in rec.images.items():
        R = im.R @ sim.R.T
        C = sim.apply(im.center)
        out.images[iid] = Image.from_Rt(iid, im.name, im.camera_id, R, -R @ C)
    return out


@pytest.fixture
def ref():
    return SyntheticScene(SceneConfig(num_views=10)).reconstruction


def test_perfect_poses_in_another_frame_score_zero(ref):
    sim = Sim3(0.37, Rotation.from_rotvec([0.2, 1.0, -0.4]).as_matrix(), np.array([5.0, -1.0, 2.0]))
    m = pose_metrics(_transformed(ref, sim), ref)
    assert m.ate_max < 1e-9 and m.rot_error_max_deg < 1e-5
    assert m.sim3_scale == pytest.approx(1 / 0.37)
    assert m.rra15 == m.rta15 == 1.0 and m.auc30 == pytest.approx(1.0, abs=1e-6)
    assert m.num_matched == 10 and m.missing == []


def test_known_position_error_and_constant_rotation_offset(ref):
    est = Reconstruction(cameras=ref.cameras)
    offset = Rotation.from_rotvec([0, np.radians(2.0), 0]).as_matrix()
    names = sorted(im.name for im in ref.images.values())
    for iid, im in ref.images.items():
        # Move every camera 0.01 along its own optical axis (z); rotate its frame by 2 degrees.
        C = im.center + 0.01 * im.R[2] * (1 if names.index(im.name) % 2 else -1)
        R = offset @ im.R
        est.images[iid] = Image.from_Rt(iid, im.name, im.camera_id, R, -R @ C)
    m = pose_metrics(est, ref)
    assert m.ate_mean == pytest.approx(0.01, rel=0.15)
    assert m.ate_rmse_pct == pytest.approx(100 * m.ate_rmse / trajectory_diameter(ref.centers()))
    assert m.rot_error_mean_deg == pytest.approx(2.0, abs=0.05)
    assert m.rot_error_offset_removed_mean_deg < 0.05


def test_missing_images_are_named(ref):
    est = Reconstruction(cameras=ref.cameras, images={k: v for k, v in ref.images.items() if k > 2})
    m = pose_metrics(est, ref)
    assert m.num_matched == 8 and m.missing == ["view_000.png", "view_001.png"]
    with pytest.raises(WildsplatError, match="at least 3"):
        pose_metrics(Reconstruction(cameras=ref.cameras, images={1: ref.images[1]}), ref)


def test_auc_known_values():
    assert pose_auc(np.zeros(10)) == pytest.approx(1.0)
    assert pose_auc(np.full(10, 45.0)) == 0.0
    # SuperGlue's definition: the recall curve through (0, 0) and each sorted error, linearly
    # interpolated; one error e gives the area (e / 2 + (30 - e)) / 30.
    assert pose_auc(np.array([15.0])) == pytest.approx((7.5 + 15) / 30)
    assert pose_auc(np.array([10.0, 40.0])) == pytest.approx((0.5 * 10 * 0.5 + 20 * 0.5) / 30)
    assert pose_auc(np.array([10.0, 20.0])) < pose_auc(np.array([5.0, 10.0]))


def test_chamfer_of_shifted_plane():
    g = np.stack(np.meshgrid(np.linspace(0, 1, 200), np.linspace(0, 1, 200)), -1).reshape(-1, 2)
    a = np.c_[g, np.zeros(len(g))]
    c = chamfer(a + np.array([0.0, 0.0, 0.05]), a)
    assert c["accuracy"] == pytest.approx(0.05, abs=1e-6) and c["chamfer"] == pytest.approx(0.05, abs=1e-6)
    half = a[a[:, 0] < 0.5]
    c = chamfer(half, a)
    assert c["accuracy"] == pytest.approx(0.0, abs=1e-9) and c["completeness"] > 0.1
    assert chamfer(half, a, max_dist=0.01)["completeness"] <= 0.01


def test_psnr_and_ssim_against_reference_implementation():
    rng = np.random.default_rng(0)
    ref = rng.random((64, 80, 3))
    img = np.clip(ref + rng.normal(0, 0.05, ref.shape), 0, 1)
    mse = np.mean((img - ref) ** 2)
    assert psnr(img, ref) == pytest.approx(10 * np.log10(1 / mse))
    expected = structural_similarity(
        img, ref, data_range=1.0, channel_axis=2, gaussian_weights=True, sigma=1.5, use_sample_covariance=False
    )
    assert ssim(img, ref) == pytest.approx(expected, abs=1e-6)
    assert ssim(ref, ref) == pytest.approx(1.0)
    assert psnr(ref, ref) == float("inf")


def test_reprojection_stats():
    s = reprojection_stats(np.array([0.5, 1.0, 1.5, 10.0]), bins=4, max_px=4.0)
    assert s["mean"] == pytest.approx(3.25) and s["median"] == pytest.approx(1.25) and s["max"] == 10.0
    assert s["histogram"]["counts"] == [1, 2, 0, 1]
