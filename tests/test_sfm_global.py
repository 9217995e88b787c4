"""Our global SfM: rotation averaging and positioning on constructed view graphs with known
answers, the whole engine on the synthetic scene and on dtu24 against their reference cameras."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import dataset
from scipy.spatial.transform import Rotation

from wildsplat.cli import main
from wildsplat.geometry import umeyama
from wildsplat.io.colmap import read_model
from wildsplat.io.reference import read_reference, sorted_image_names
from wildsplat.metrics import pose_metrics, trajectory_diameter
from wildsplat.sfm.features import Features
from wildsplat.sfm.focal_search import best_hypothesis, corner_distortion
from wildsplat.sfm.global_mapper import GlobalMapperConfig, ViewGraph, average_rotations, position_cameras
from wildsplat.sfm.mapper import MapperConfig
from wildsplat.sfm.model import Model
from wildsplat.sfm.own import OwnSfmConfig, run_own
from wildsplat.sfm.tracks import Tracks


def _relative_errors_deg(R: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """Per image, the rotation left after removing the gauge (image 0's)."""
    gauge = R[0].T @ R_true[0]
    return np.degrees(np.linalg.norm(Rotation.from_matrix(np.einsum("nij,jk,nlk->nil", R, gauge, R_true)).as_rotvec(), axis=1))


def test_rotation_averaging_recovers_rotations_despite_wrong_pairs() -> None:
    rng = np.random.default_rng(0)
    n = 12
    R_true = Rotation.random(n, random_state=1).as_matrix()
    pairs, rel, inliers = [], [], []
    for i in range(n):
        for j in range(i + 1, n):
            noise = Rotation.from_rotvec(rng.normal(0, np.radians(0.3), 3)).as_matrix()
            R_ij = noise @ R_true[j] @ R_true[i].T
            count = int(rng.integers(100, 400))
            if rng.random() < 0.25:  # a wrong pair: a random rotation, few inliers (as on fox)
                R_ij, count = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix(), int(rng.integers(30, 80))
            pairs.append((i, j))
            rel.append(R_ij)
            inliers.append(count)
    graph = ViewGraph(pairs, np.array(rel), np.array(inliers))
    R = average_rotations(n, graph, 0, GlobalMapperConfig())
    assert _relative_errors_deg(R, R_true).max() < 0.5


def test_positions_from_track_rays_match_the_true_centres() -> None:
    """Cameras on a ring around points, rays with 0.3 px of noise: the centres come back up to a
    similarity."""
    rng = np.random.default_rng(2)
    n, m, f, size = 8, 400, 500.0, (640, 480)
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    C_true = np.stack([6 * np.cos(angles), 6 * np.sin(angles), rng.normal(0, 0.5, n)], axis=1)
    R_true = []
    for c in C_true:
        z = -c / np.linalg.norm(c)
        x = np.cross([0.0, 0.0, 1.0], z)
        x /= np.linalg.norm(x)
        R_true.append(np.stack([x, np.cross(z, x), z]))
    R = np.array(R_true)
    X = rng.uniform(-1.5, 1.5, (m, 3))
    images, keypoints, track, kps = [], [], [], [[] for _ in range(n)]
    for j in range(m):
        for i in rng.choice(n, 3, replace=False):
            p = R[i] @ (X[j] - C_true[i])
            xy = f * p[:2] / p[2] + np.array(size) / 2 + rng.normal(0, 0.3, 2)
            images.append(i)
            keypoints.append(len(kps[i]))
            kps[i].append(xy)
            track.append(j)
    features = [Features(np.array(k), np.zeros((len(k), 128), np.float32), np.zeros((len(k), 3), np.uint8), size) for k in kps]
    start = np.searchsorted(np.array(track), np.arange(m + 1))
    tracks = Tracks(np.array(images), np.array(keypoints), np.array(track), start, 0)
    intrinsics = np.array([[f, size[0] / 2, size[1] / 2, 0.0]])
    C = position_cameras(n, np.arange(n), tracks, features, np.zeros(n, np.int64), intrinsics, R, GlobalMapperConfig())
    assert C is not None
    sim = umeyama(C, C_true)
    assert np.linalg.norm(sim.apply(C) - C_true, axis=1).max() < 0.005 * trajectory_diameter(C_true)
    # No track spans 361 degrees: nothing fixes a distance, so no positions (and no crash).
    assert (
        position_cameras(
            n, np.arange(n), tracks, features, np.zeros(n, np.int64), intrinsics, R, GlobalMapperConfig(min_track_angle=361.0)
        )
        is None
    )


@pytest.mark.slow
def test_global_engine_on_the_synthetic_scene(tmp_path: Path, scene_dir: Path) -> None:
    """Ten views, no EXIF focal (adjusted once per focal hypothesis): averaging, positioning and
    adjustment through the CLI."""
    out = tmp_path / "run"
    assert main(["sfm", str(scene_dir / "images"), "-o", str(out), "--method", "global", "--workers", "2", "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    cameras = summary["cameras"]
    assert cameras["engine"] == "global" and cameras["view_graph_images"] == 10
    rec = read_model(out / "cameras")
    metrics = pose_metrics(rec, read_reference(scene_dir / "transforms.json"))
    assert len(rec.images) == 10
    assert metrics.ate_rmse_pct < 0.5 and metrics.rot_error_mean_deg < 0.3
    assert abs(next(iter(rec.cameras.values())).focal[0] / 420.0 - 1) < 0.02


@pytest.mark.slow
def test_global_engine_on_every_dtu24_view(tmp_path: Path) -> None:
    image_dir = dataset("dtu24") / "image"
    out = tmp_path / "run"
    assert main(["sfm", str(image_dir), "-o", str(out), "--method", "global", "--workers", "2", "--quiet"]) == 0
    ref = read_reference(image_dir.parent / "cameras.npz", image_dir, (200.0, 0.0), 0.32)
    metrics = pose_metrics(read_model(out / "cameras"), ref)
    assert metrics.num_matched == 49
    assert metrics.ate_rmse_pct < 0.3  # measured 0.123% (our incremental SfM: 0.105-0.114%)


@pytest.mark.slow
def test_focal_search_by_rotation_cycles_on_the_synthetic_scene(scene_dir: Path) -> None:
    """The path of sets too large for one adjustment per focal, forced on ten views."""
    names = sorted_image_names(scene_dir / "images")
    mapper = MapperConfig(engine="global", focal_search_max_images=0)
    result = run_own(scene_dir / "images", names, OwnSfmConfig(mapper=mapper, num_threads=2), progress=False)
    assert result.details["focal_source"] == ["rotation cycles"]
    rec = result.reconstruction
    metrics = pose_metrics(rec, read_reference(scene_dir / "transforms.json"))
    assert len(rec.images) == 10 and metrics.ate_rmse_pct < 0.5
    assert abs(next(iter(rec.cameras.values())).focal[0] / 420.0 - 1) < 0.02


def _model(images: int, focal: float, k: float, points: int) -> Model:
    n = 6
    return Model(
        list(range(images)),
        np.tile(np.eye(3), (n, 1, 1)),
        np.zeros((n, 3)),
        np.array([[focal, 192.0, 192.0, k]]),
        np.zeros((points, 3)),
        np.ones(points, bool),
        np.ones(0, bool),
    )


def test_focal_hypotheses_rank_plausible_cameras_then_agreement_before_points() -> None:
    """The models of 5 dtu24 views' seven starts (global engine, measured): two wrong 5-image
    models whose radial term moves the corners by 22%, a 4-image one reached once (5.1% off) and
    the right 4-image one that two starts reach (0.73%)."""
    features = [Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32), np.zeros((0, 3), np.uint8), (384, 384))] * 6
    camera_of = np.zeros(6, np.int64)
    models = [
        _model(5, 386.5, 0.453, 262),
        _model(4, 546.3, -0.277, 493),
        _model(4, 882.7, -0.120, 492),
        _model(4, 882.7, -0.120, 492),
        _model(5, 2628.6, 20.85, 537),
    ]
    assert abs(corner_distortion(models[0], features, camera_of)[0] - 0.224) < 0.001
    assert best_hypothesis(models, features, camera_of, MapperConfig()) == 2
    # Without the bound on distortion the 5-image models would rank first, as they did.
    assert best_hypothesis(models, features, camera_of, MapperConfig(max_corner_distortion=1.0)) == 4


@pytest.mark.slow
def test_global_engine_on_five_dtu24_views(tmp_path: Path) -> None:
    """5 evenly spaced views: the starts that converge to one model beat a 5-image model 11% off."""
    image_dir = dataset("dtu24") / "image"
    names = sorted_image_names(image_dir)
    folder = tmp_path / "images"
    folder.mkdir()
    for n in [names[i] for i in (0, 12, 24, 36, 48)]:
        (folder / n).symlink_to(image_dir / n)
    out = tmp_path / "run"
    assert main(["sfm", str(folder), "-o", str(out), "--method", "global", "--workers", "2", "--quiet"]) == 0
    ref = read_reference(image_dir.parent / "cameras.npz", image_dir, (200.0, 0.0), 0.32)
    metrics = pose_metrics(read_model(out / "cameras"), ref)
    assert metrics.num_matched >= 4
    assert metrics.ate_rmse_pct < 1.0 and metrics.rot_error_mean_deg < 2.0  # measured 4/5, 0.731%, 1.30 degrees
