"""Points from known poses (``triangulate``) and the hybrid method (``hybrid``), on the synthetic
scene whose surfaces are known."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from optional import open3d_or_skip

from wildsplat.errors import WildsplatError
from wildsplat.geometry import Sim3, rotation_about_axis, rotation_angle_deg
from wildsplat.hybrid import HybridConfig, agreement, hybrid_cloud, icp, into_frame, transformed
from wildsplat.io.colmap import write_model
from wildsplat.reconstruction import Camera, DenseCloud, Image, Reconstruction
from wildsplat.sfm.tracks import consistent_tracks
from wildsplat.sfm.verify import TwoView
from wildsplat.synthetic import SyntheticScene
from wildsplat.triangulate import TriangulateConfig, guided_matches, read_poses, relative_essential, triangulate

FAST = TriangulateConfig(features="sift")
"""SIFT instead of ASIFT: the synthetic views share enough features, and ASIFT's 8x cost is for the benchmarks."""


def _subset(scene: SyntheticScene, count: int) -> Reconstruction:
    rec = scene.reconstruction
    names = [rec.images[i].name for i in sorted(rec.images)]
    return rec.without_images(names[count:])


def _turned(rec: Reconstruction, deg: float, seed: int) -> Reconstruction:
    """``rec`` with every camera turned in place by ``deg`` degrees about a random axis."""
    rng = np.random.default_rng(seed)
    out = Reconstruction(dict(rec.cameras))
    for iid, im in rec.images.items():
        turn = rotation_about_axis(rng.normal(size=3), np.radians(deg))
        out.images[iid] = Image.from_Rt(iid, im.name, im.camera_id, turn @ im.R, im.tvec)
    return out


def test_relative_essential_holds_for_a_point_seen_by_two_cameras() -> None:
    rng = np.random.default_rng(0)
    R1, R2 = rotation_about_axis(rng.normal(size=3), 0.3), rotation_about_axis(rng.normal(size=3), -0.5)
    t1, t2 = rng.normal(size=3), rng.normal(size=3)
    X = rng.normal(size=(20, 3)) + np.array([0, 0, 8])
    x1, x2 = X @ R1.T + t1, X @ R2.T + t2
    E = relative_essential(R1, t1, R2, t2)
    residual = np.einsum("ni,ij,nj->n", x2 / x2[:, 2:], E, x1 / x1[:, 2:])
    assert np.abs(residual).max() < 1e-9


def test_guided_matching_keeps_only_candidates_near_the_epipolar_line() -> None:
    """Keypoint k of image 1 sees the point that keypoint k of image 2 sees; a decoy in image 2
    with keypoint 0's descriptor, off its epipolar line, must not take the match."""
    rng = np.random.default_rng(1)
    R2, t2 = rotation_about_axis(np.array([0.0, 1.0, 0.0]), 0.2), np.array([-1.0, 0.0, 0.0])
    X = rng.uniform(-1, 1, (50, 3)) + np.array([0, 0, 6])
    r1 = X / X[:, 2:]
    c2 = X @ R2.T + t2
    r2 = c2 / c2[:, 2:]
    d = rng.normal(size=(50, 128))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    decoy = np.array([[r2[0, 0] + 0.05, r2[0, 1] + 0.05, 1.0]])  # 25 px off at f = 500
    E = relative_essential(np.eye(3), np.zeros(3), R2, t2)
    cfg = TriangulateConfig(epipolar_max=2.0)
    matches, cost = guided_matches(d, np.vstack([d, d[:1]]), r1, np.vstack([r2, decoy]), E, 500.0, 500.0, cfg)
    assert len(matches) == 50 and np.array_equal(matches[:, 0], matches[:, 1])
    assert np.allclose(cost, 0, atol=2e-3)  # float32 distances


def test_consistent_tracks_leave_out_the_match_that_would_join_two_keypoints_of_one_image() -> None:
    # Image 0's keypoint 0 matches image 1's keypoint 0 and image 2's keypoint 0; image 1's
    # keypoint 0 also matches image 2's keypoint 1 (worse): joining all would put keypoints 0
    # and 1 of image 2 in one track.
    geometries = {
        (0, 1): TwoView(np.array([[0, 0]]), np.eye(3), 0, False),
        (0, 2): TwoView(np.array([[0, 0]]), np.eye(3), 0, False),
        (1, 2): TwoView(np.array([[0, 1]]), np.eye(3), 0, False),
    }
    costs = {(0, 1): np.array([0.1]), (0, 2): np.array([0.2]), (1, 2): np.array([0.9])}
    tracks = consistent_tracks([1, 1, 2], geometries, costs)
    assert tracks.num_tracks == 1 and tracks.num_conflicting == 1
    assert sorted(zip(tracks.image.tolist(), tracks.keypoint.tolist(), strict=True)) == [(0, 0), (1, 0), (2, 0)]


@pytest.mark.parametrize("triangulator", ["own", "colmap"])
def test_triangulation_at_the_true_poses_lies_on_the_surfaces(scene: SyntheticScene, scene_dir: Path, triangulator: str) -> None:
    rec = _subset(scene, 5)
    result = triangulate(rec, scene_dir / "images", replace(FAST, triangulator=triangulator), progress=False)  # type: ignore[arg-type]
    out = result.reconstruction
    assert result.counts["images_observing"] == 5 and len(out.points3D) > 500, result.counts  # measured 817 (own)
    err = scene.surface_distance(out.points_xyz()) / scene.object_size
    # Measured (own): median 0.21% of the object's size, 90% within 2.0% (points far out on the
    # wall see it under less than a degree).
    assert np.median(err) < 5e-3 and np.percentile(err, 90) < 0.05
    for im in out.images.values():  # the poses stay as given
        assert np.allclose(im.qvec, rec.images[im.id].qvec) and np.allclose(im.tvec, rec.images[im.id].tvec)
    assert np.median(out.reprojection_errors()) < 1.0


def test_refine_poses_brings_perturbed_poses_back(scene: SyntheticScene, scene_dir: Path) -> None:
    rec = _subset(scene, 5)
    noisy = _turned(rec, 0.5, 3)
    cfg = replace(FAST, refine_poses=True, epipolar_max=12.0)
    out = triangulate(noisy, scene_dir / "images", cfg, progress=False).reconstruction
    from wildsplat.metrics import pose_metrics

    before, after = pose_metrics(noisy, rec), pose_metrics(out, rec)
    # Measured: 0.66 deg mean rotation error before, 0.25 after.
    assert after.rot_error_mean_deg < 0.5 * before.rot_error_mean_deg, (before.rot_error_mean_deg, after.rot_error_mean_deg)


def test_read_poses_scales_a_full_size_model_to_the_working_images(scene: SyntheticScene, scene_dir: Path, tmp_path: Path):
    rec = scene.reconstruction
    cam = rec.cameras[1]
    big = Reconstruction({1: cam.scaled(2.0, 2.0, 2 * cam.width, 2 * cam.height)}, dict(rec.images))
    write_model(big, tmp_path / "model")
    names = [im.name for im in rec.images.values()]
    got = read_poses(tmp_path / "model", scene_dir / "images", [*names[:4], "other.png"])
    assert len(got.images) == 4 and np.allclose(got.cameras[1].params, cam.params)
    with pytest.raises(WildsplatError, match="matched by file name"):
        read_poses(tmp_path / "model", scene_dir / "images", ["other.png"])
    squashed = Reconstruction({1: Camera(1, cam.model, cam.width, 2 * cam.height, cam.params)}, dict(rec.images))
    write_model(squashed, tmp_path / "squashed")
    with pytest.raises(WildsplatError, match="aspect ratio"):
        read_poses(tmp_path / "squashed", scene_dir / "images", names)


@pytest.mark.slow
def test_icp_recovers_a_similarity_between_two_copies_of_a_surface(scene: SyntheticScene) -> None:
    open3d_or_skip()
    xyz = scene.sample_surface(40_000).astype(np.float32)
    target = DenseCloud(xyz, np.zeros((len(xyz), 3), np.uint8))
    true = Sim3(1.02, rotation_about_axis(np.array([0.3, 1.0, 0.2]), np.radians(1.0)), np.array([0.01, -0.02, 0.005]))
    moved = transformed(target, true.inverse())
    found = icp(moved, target)
    assert found.fitness > 0.95
    assert found.transform.scale == pytest.approx(1.02, rel=2e-3)
    assert rotation_angle_deg(found.transform.R @ true.R.T) < 0.1
    assert np.linalg.norm(found.transform.apply(moved.xyz.astype(np.float64)) - xyz, axis=1).mean() < 2e-3 * scene.object_size


def test_into_frame_carries_a_cloud_between_models_of_one_capture(scene: SyntheticScene) -> None:
    rec = scene.reconstruction
    sim = Sim3(2.0, rotation_about_axis(np.array([0.0, 0.0, 1.0]), 0.4), np.array([1.0, 2.0, 3.0]))
    other = Reconstruction(dict(rec.cameras))
    for iid, im in rec.images.items():  # the same cameras in a frame where x' = sim(x)
        R = im.R @ sim.R.T
        other.images[iid] = Image.from_Rt(iid, im.name, im.camera_id, R, sim.scale * im.tvec - R @ sim.t)
    xyz = scene.sample_surface(500)
    other.dense = DenseCloud(sim.apply(xyz).astype(np.float32), np.zeros((500, 3), np.uint8))
    assert np.abs(into_frame(other, rec).xyz - xyz).max() < 1e-4


def test_hybrid_falls_back_to_the_pointmap_cloud_and_says_why(scene: SyntheticScene, scene_dir: Path) -> None:
    open3d_or_skip()
    rec = _subset(scene, 4)
    xyz = scene.sample_surface(5_000).astype(np.float32)
    pointmap = DenseCloud(xyz, np.zeros((len(xyz), 3), np.uint8))
    cfg = HybridConfig(triangulate=FAST, compare=False, min_points=10**6)
    result = hybrid_cloud(rec, scene_dir / "images", pointmap, cfg, progress=False)
    assert result.fallback is not None and "points triangulated" in result.fallback
    assert result.reconstruction.dense is pointmap and result.counts["merged"] == len(pointmap)
    with pytest.raises(WildsplatError, match="no pointmap cloud to fall back to"):
        hybrid_cloud(rec, scene_dir / "images", None, cfg, progress=False)


@pytest.mark.slow
def test_hybrid_at_poses_a_degree_off_falls_back_because_the_stereo_disagrees(scene: SyntheticScene, scene_dir: Path):
    """Each pose turned by a degree: points still triangulate (12 px threshold), but the stereo's
    views, which must agree within a pixel, no longer do: the pointmap cloud is kept alone."""
    open3d_or_skip()
    rec = _subset(scene, 5)
    noisy = _turned(rec, 1.0, 0)
    xyz = scene.sample_surface(5_000).astype(np.float32)
    pointmap = DenseCloud(xyz, np.zeros((len(xyz), 3), np.uint8))
    cfg = HybridConfig(triangulate=replace(FAST, epipolar_max=12.0), compare=False, min_points=100)
    result = hybrid_cloud(noisy, scene_dir / "images", pointmap, cfg, progress=False)
    assert result.fallback is not None and "agree on" in result.fallback, result.fallback
    assert result.reconstruction.dense is pointmap and result.stereo is not None
    exact = hybrid_cloud(rec, scene_dir / "images", pointmap, cfg, progress=False)
    assert exact.fallback is None and agreement(exact.stereo) > 2 * agreement(result.stereo)
