"""Our own incremental SfM: its parts on constructed inputs, the whole on scenes with known cameras."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import dataset
from PIL import ExifTags
from PIL import Image as PILImage

from wildsplat.cli import main
from wildsplat.errors import WildsplatError
from wildsplat.geometry import look_at, rotation_about_axis, rotation_angle_deg, umeyama
from wildsplat.ingest import load_ingest
from wildsplat.io.colmap import read_model
from wildsplat.io.reference import read_reference, sorted_image_names
from wildsplat.metrics import pose_metrics
from wildsplat.reconstruction import Image, Reconstruction
from wildsplat.sfm.bundle import BundleConfig
from wildsplat.sfm.features import (
    FeatureConfig,
    Features,
    MatchConfig,
    Matcher,
    _vlad,
    extract_features,
    retrieval_pairs,
    select_pairs,
)
from wildsplat.sfm.focal_search import map_hypotheses
from wildsplat.sfm.mapper import MapperConfig
from wildsplat.sfm.match_kernels import nearest_two
from wildsplat.sfm.model import Model
from wildsplat.sfm.own import OwnSfmConfig, run_own, why_unregistered
from wildsplat.sfm.tracks import build_tracks
from wildsplat.sfm.verify import TwoView, estimate_focal, refine_relative_pose, relative_pose
from wildsplat.synthetic import SceneConfig, SyntheticScene, write_scene


def two_view(matches: list[tuple[int, int]]) -> TwoView:
    return TwoView(np.array(matches, np.int64), np.eye(3), 0, False)


def test_tracks_join_transitively_and_drop_conflicts() -> None:
    # 0:0 - 1:0 - 2:0 is one track; 0:1 - 1:1 - 2:1 - 0:2 claims two keypoints of image 0.
    geoms = {(0, 1): two_view([(0, 0), (1, 1)]), (1, 2): two_view([(0, 0), (1, 1)]), (0, 2): two_view([(2, 1)])}
    tracks = build_tracks([3, 2, 2], geoms)
    assert tracks.num_tracks == 2
    assert tracks.num_conflicting == 1
    obs = sorted(zip(tracks.track.tolist(), tracks.image.tolist(), tracks.keypoint.tolist(), strict=True))
    first = [o for o in obs if o[0] == obs[0][0]]
    assert {(i, k) for _, i, k in first} in ({(0, 0), (1, 0), (2, 0)}, {(1, 1), (2, 1)})
    # The conflicting track keeps only the images it claims once.
    assert sorted(tracks.lengths().tolist()) == [2, 3]


def test_brute_force_and_flann_matchers_agree() -> None:
    rng = np.random.default_rng(0)
    a = rng.random((800, 128)).astype(np.float32)
    b = np.concatenate([a[:500] + rng.normal(0, 0.01, (500, 128)), rng.random((300, 128))]).astype(np.float32)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    feats = [Features(np.zeros((len(d), 2)), d, np.zeros((len(d), 3), np.uint8), (64, 64)) for d in (a, b)]
    brute = Matcher(feats, MatchConfig(matcher="brute")).match(0, 1)
    flann = Matcher(feats, MatchConfig(matcher="flann", flann_checks=256)).match(0, 1)
    assert len(brute) >= 480 and np.all(brute[:, 0] == brute[:, 1])  # the perturbed copies, and only they
    common = len({tuple(m) for m in brute} & {tuple(m) for m in flann})
    assert common >= 0.95 * len(brute)


def test_nearest_two_matches_numpy() -> None:
    """The brute-force matcher's one-pass kernel against numpy's sort and argmax, on similarities
    rounded to a few levels so that rows and columns hold ties."""
    sim = np.round(np.random.default_rng(2).random((300, 200)) * 20).astype(np.float32) / 20
    first, best, second, col_row = nearest_two(sim)
    ordered = np.sort(sim, axis=1)
    np.testing.assert_array_equal(best, ordered[:, -1])
    np.testing.assert_array_equal(second, ordered[:, -2])
    np.testing.assert_array_equal(sim[np.arange(300), first], best)
    np.testing.assert_array_equal(first, np.argmax(sim, axis=1))
    np.testing.assert_array_equal(col_row, np.argmax(sim, axis=0))


def test_focal_from_fundamental_matrices() -> None:
    rng = np.random.default_rng(1)
    f, w, h = 700.0, 640, 480
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    geoms = []
    for _ in range(8):
        # General motion: optical axes that do not meet (the degenerate case of pair-wise calibration).
        offset = np.array([0, 0, -5.0])
        c1, c2 = rng.normal(0, 1, 3) + offset, rng.normal(0, 1, 3) + offset
        R1, t1 = look_at(c1, rng.normal(0, 1.5, 3), np.array([0, -1.0, 0]))
        R2, t2 = look_at(c2, rng.normal(0, 1.5, 3), np.array([0, -1.0, 0]))
        R, t = R2 @ R1.T, t2 - R2 @ R1.T @ t1
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        F = np.linalg.inv(K).T @ tx @ R @ np.linalg.inv(K)
        geoms.append(TwoView(np.zeros((100, 2), np.int64), F / np.linalg.norm(F), 0, False))
    est = estimate_focal(geoms, (w / 2, h / 2), 1.2 * w)
    assert est is not None and abs(est / f - 1) < 0.01


@pytest.mark.slow
def test_synthetic_scene_recovers_true_cameras(scene_dir: Path) -> None:
    """Ten views of the synthetic scene, where COLMAP registers 4 (bench_foundation.py)."""
    names = sorted_image_names(scene_dir / "images")
    result = run_own(scene_dir / "images", names, OwnSfmConfig(num_threads=2), progress=False)
    rec = result.reconstruction
    rec.validate()
    metrics = pose_metrics(rec, read_reference(scene_dir / "transforms.json"))
    assert len(rec.images) >= 9, result.unregistered
    assert metrics.ate_rmse_pct < 1.0
    assert metrics.rot_error_mean_deg < 0.5
    assert abs(next(iter(rec.cameras.values())).focal[0] / 420.0 - 1) < 0.02
    errors = rec.reprojection_errors()
    assert errors.mean() < 1.0 and errors.max() <= 4.0 + 1e-6


@pytest.mark.slow
def test_photos_turned_sideways_share_their_cameras_focal(tmp_path: Path, scene_dir: Path) -> None:
    """Three of the ten views turned by 90 degrees, as a phone held sideways takes them: one
    camera for both orientations, exported as two of the same focal and distortion."""
    names = sorted_image_names(scene_dir / "images")
    turned = set(names[1::3])
    ref = read_reference(scene_dir / "transforms.json")
    roll = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # np.rot90's image axes
    folder = tmp_path / "images"
    folder.mkdir()
    for im in ref.images.values():
        rgb = cv2.imread(str(scene_dir / "images" / im.name))
        cv2.imwrite(str(folder / im.name), np.ascontiguousarray(np.rot90(rgb)) if im.name in turned else rgb)
        if im.name in turned:
            ref.images[im.id] = Image.from_Rt(im.id, im.name, im.camera_id, roll @ im.R, roll @ im.tvec)
    result = run_own(folder, names, OwnSfmConfig(num_threads=2), progress=False)
    rec = result.reconstruction
    rec.validate()
    assert len(rec.images) == 10, result.unregistered
    assert result.details["images_turned"] == len(turned)
    metrics = pose_metrics(rec, ref)
    assert metrics.ate_rmse_pct < 1.0 and metrics.rot_error_mean_deg < 0.5
    cams = {im.name: rec.cameras[im.camera_id] for im in rec.images.values()}
    sideways, upright = cams[min(turned)], cams[names[0]]
    assert (sideways.width, sideways.height) == (384, 512) and sideways.principal_point == (192.0, 256.0)
    assert sideways.focal == upright.focal and sideways.params[-1] == upright.params[-1]
    assert abs(upright.focal[0] / 420.0 - 1) < 0.02


@pytest.mark.slow
def test_photos_of_two_lenses_get_a_camera_each_from_their_exif(tmp_path: Path) -> None:
    """Sixteen photos of one size round the synthetic scene, every other one through a longer lens
    (a phone's wide and tele cameras), each with its EXIF 35 mm focal: one camera per lens, each
    starting from its photos' EXIF focal."""
    focals = {420.0: range(0, 16, 2), 560.0: range(1, 16, 2)}
    folder = tmp_path / "photos"
    folder.mkdir()
    ref = Reconstruction()
    for focal, views in focals.items():
        scene = SyntheticScene(SceneConfig(num_views=16, focal=focal))
        ref.cameras[len(ref.cameras) + 1] = cam = scene.reconstruction.cameras[1]
        exif = PILImage.Exif()
        mm35 = round(focal / np.hypot(cam.width, cam.height) * np.hypot(36, 24))  # 28 and 38 mm
        exif.get_ifd(ExifTags.IFD.Exif)[ExifTags.Base.FocalLengthIn35mmFilm] = mm35
        for v in views:
            im = scene.reconstruction.images[v + 1]
            ref.images[v + 1] = Image.from_Rt(v + 1, f"view_{v:03d}.jpg", len(ref.cameras), im.R, im.tvec)
            PILImage.fromarray(scene.render(v + 1)[0]).save(folder / f"view_{v:03d}.jpg", exif=exif.tobytes(), quality=95)
    out = tmp_path / "run"
    assert main(["sfm", str(folder), "-o", str(out), "--method", "own", "--workers", "2", "--quiet"]) == 0
    rec = read_model(out / "cameras")
    assert len(rec.images) == 16 and len(rec.cameras) == 2
    for im in rec.images.values():
        true = 420.0 if int(im.name[5:8]) % 2 == 0 else 560.0
        assert abs(rec.cameras[im.camera_id].focal[0] / true - 1) < 0.02, im.name
    metrics = pose_metrics(rec, ref)
    assert metrics.ate_rmse_pct < 0.5 and metrics.rot_error_mean_deg < 0.3
    assert json.loads((out / "summary.json").read_text())["cameras"]["focal_source"] == ["exif", "exif"]


@pytest.mark.slow
def test_features_from_larger_copies_are_scaled_to_the_working_images(tmp_path: Path) -> None:
    """Photos of the synthetic scene at 1024 px (EXIF 28 mm), worked on at 512 px, SIFT features
    from 1024 px copies: the cameras come out in working pixels at the true poses and focal."""
    scene = SyntheticScene(SceneConfig(num_views=16, width=1024, height=768, focal=840.0))
    folder = tmp_path / "photos"
    folder.mkdir()
    exif = PILImage.Exif()
    exif.get_ifd(ExifTags.IFD.Exif)[ExifTags.Base.FocalLengthIn35mmFilm] = 28
    ref = Reconstruction()
    for im in scene.reconstruction.images.values():
        ref.images[im.id] = Image.from_Rt(im.id, f"view_{im.id:03d}.jpg", 1, im.R, im.tvec)
        PILImage.fromarray(scene.render(im.id)[0]).save(folder / f"view_{im.id:03d}.jpg", exif=exif.tobytes(), quality=95)
    out = tmp_path / "run"
    args = ["--max-size", "512", "--feature-size", "1024", "--features", "sift", "--workers", "2", "--quiet"]
    assert main(["sfm", str(folder), "-o", str(out), "--method", "own", *args]) == 0
    ingested = load_ingest(out / "input")
    assert {(i.size, i.feature_size) for i in ingested.images} == {((512, 384), (1024, 768))}
    assert {cv2.imread(str(p)).shape for p in (out / "input" / "features").iterdir()} == {(768, 1024, 3)}
    rec = read_model(out / "cameras")
    assert len(rec.images) == 16
    assert {(c.width, c.height) for c in rec.cameras.values()} == {(512, 384)}
    assert abs(next(iter(rec.cameras.values())).focal[0] / 420.0 - 1) < 0.01
    metrics = pose_metrics(rec, ref)
    assert metrics.ate_rmse_pct < 0.5 and metrics.rot_error_mean_deg < 0.3
    assert rec.reprojection_errors().mean() < 0.5


@pytest.mark.slow
def test_with_masks_features_are_detected_again_in_larger_copies_when_too_few_images_register(tmp_path: Path) -> None:
    """The synthetic scene's 16 photos at 512 px, worked on at 160 px with their masks given: the
    ingest writes copies at twice the working size, our SfM detects in the working images first
    (measured: 3 of 16 registered) and, as that is under 80%, again in the copies, and keeps
    that model: all 16 at the true poses."""
    scene = write_scene(tmp_path / "scene", SceneConfig(num_views=16), progress=False)
    out = tmp_path / "run"
    args = ["--masks", str(tmp_path / "scene" / "masks"), "--method", "own", "--max-size", "160", "--features", "sift"]
    assert main(["sfm", str(tmp_path / "scene" / "images"), "-o", str(out), *args, "--workers", "2", "--quiet"]) == 0
    assert {(i.size, i.feature_size) for i in load_ingest(out / "input").images} == {((160, 120), (320, 240))}
    summary = json.loads((out / "summary.json").read_text())
    attempts = [(a["larger_copies"], a["registered"]) for a in summary["cameras"]["feature_attempts"]]
    assert len(attempts) == 2 and attempts[0][0] is False and attempts[0][1] < 13 and attempts[1] == (True, 16)
    rec = read_model(out / "cameras")
    assert len(rec.images) == 16 and {(c.width, c.height) for c in rec.cameras.values()} == {(160, 120)}
    metrics = pose_metrics(rec, scene.reconstruction)
    assert metrics.ate_rmse_pct < 1.0 and metrics.rot_error_mean_deg < 0.5


def _three_views(
    points: dict[tuple[int, ...], int],
) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[Features], dict[tuple[int, int], TwoView]]:
    """Three cameras 40 degrees apart (f = 500 px, 640 x 480) around a cube of points: per entry of
    ``points``, that many points seen (0.3 px noise) and matched by exactly those images. Returns
    the true poses (world to camera), the features and the verified pairs."""
    rng = np.random.default_rng(3)
    poses = [
        look_at(4 * np.array([np.sin(a), 0.3, np.cos(a)]), np.zeros(3), np.array([0, -1.0, 0])) for a in np.radians([-40, 0, 40])
    ]
    keypoints: list[list[np.ndarray]] = [[], [], []]
    matches: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for images, n in points.items():
        X = rng.uniform(-1, 1, (n, 3))
        first = {i: sum(len(k) for k in keypoints[i]) for i in images}
        for i in images:
            R, t = poses[i]
            x = X @ R.T + t
            keypoints[i].append(500 * x[:, :2] / x[:, 2:] + [320, 240] + rng.normal(0, 0.3, (n, 2)))
        for a, b in ((a, b) for a in images for b in images if a < b):
            matches.setdefault((a, b), []).extend((first[a] + k, first[b] + k) for k in range(n))
    features = [
        Features(np.concatenate(k), np.zeros((0, 128), np.float32), np.zeros((len(np.concatenate(k)), 3), np.uint8), (640, 480))
        for k in keypoints
    ]
    return poses, features, {p: two_view(m) for p, m in matches.items()}


def _map_three(points: dict[tuple[int, ...], int], cfg: MapperConfig) -> Model | None:
    """The model that the incremental mapper makes of ``_three_views(points)`` with the true focal,
    checked against the true poses, or None."""
    poses, features, geometries = _three_views(points)
    tracks = build_tracks([len(f.keypoints) for f in features], geometries)
    intrinsics = np.array([[500.0, 320, 240, 0]])
    models = map_hypotheses(features, tracks, geometries, np.zeros(3, np.int64), [intrinsics], cfg, False, intrinsics[:, 0])
    assert len(models) <= 1
    model = models[0] if models else None
    if model is not None:
        centres = np.array([-model.R[i].T @ model.t[i] for i in range(3)])
        true = np.array([-R.T @ t for R, t in poses])
        sim3 = umeyama(centres, true)
        assert np.linalg.norm(sim3.apply(centres) - true, axis=1).max() < 0.01 * 4
        for i, j in ((0, 1), (1, 2), (0, 2)):
            error = model.R[i] @ model.R[j].T @ poses[j][0] @ poses[i][0].T
            assert rotation_angle_deg(error) < 0.5  # measured 0.07-0.25
    return model


def test_an_image_that_shares_no_track_registers_from_its_pairs() -> None:
    """Three views whose pairs see different points (as 3 widely spaced views of dtu24 or
    nle_tower do: 0 to 8 tracks of three): PnP has nothing to work with, the pairs pose the third
    image."""
    points: dict[tuple[int, ...], int] = {(0, 1): 150, (1, 2): 150, (0, 2): 40}
    fixed = MapperConfig(bundle=BundleConfig(refine=()))
    model = _map_three(points, fixed)
    assert model is not None and len(model.registered) == 3 and model.from_pairs == [2]
    assert _map_three(points, replace(fixed, pair_min_inliers=1000)) is None  # PnP alone stops at two images


def test_a_model_starts_from_a_weaker_pair_when_no_pair_meets_the_thresholds() -> None:
    """40 points seen by all three views: fewer matches than a pair needs to start a model
    (``init_min_inliers``, 50), enough for the relaxed start, and enough for PnP."""
    model = _map_three({(0, 1, 2): 40}, MapperConfig(bundle=BundleConfig(refine=())))
    assert model is not None and len(model.registered) == 3 and model.relaxed_start and not model.from_pairs
    assert _map_three({(0, 1, 2): 40}, MapperConfig(relaxed_init_min_inliers=50)) is None
    strict = _map_three({(0, 1, 2): 60}, MapperConfig(bundle=BundleConfig(refine=())))
    assert strict is not None and not strict.relaxed_start


def test_each_unregistered_image_gets_the_reason_it_is_not_in_the_model() -> None:
    """A view graph with one of each case: images 0-2 are the model; 3 and 4 pair only with each
    other; 5's pair with 0 is a pure rotation; 6 pairs with 1 and sees 40 of the model's points
    (``valid`` says which); 7 pairs only with 6; 8 pairs with none."""

    def pair(k: int, rotation: bool = False) -> TwoView:
        return TwoView(np.stack([np.arange(k), np.arange(k)], 1), np.eye(3), 0, rotation, rotation)

    geometries = {
        (0, 1): pair(60),
        (1, 2): pair(60),
        (0, 2): pair(60),
        (3, 4): pair(30),
        (0, 5): pair(30, True),
        (1, 6): pair(40),
        (6, 7): pair(20),
    }
    tracks = build_tracks([60] * 9, geometries)
    names = [f"img_{k}.png" for k in range(9)]

    def reasons(points_seen_by_6: int) -> dict[str, str]:
        with_6 = np.unique(tracks.track[tracks.image == 6])
        valid = np.ones(tracks.num_tracks, bool)
        valid[with_6[points_seen_by_6:]] = False
        model = Model(
            [0, 1, 2],
            np.zeros((9, 3, 3)),
            np.zeros((9, 3)),
            np.zeros((1, 4)),
            np.zeros((tracks.num_tracks, 3)),
            valid,
            np.ones(len(tracks.image), bool),
        )
        return why_unregistered(model, tracks, geometries, names, OwnSfmConfig())

    why = reasons(40)
    assert sorted(why) == names[3:]
    assert why["img_3.png"].startswith("the photos form separate groups: its group of 2, img_3.png, img_4.png,")
    assert why["img_4.png"] == why["img_3.png"]
    assert why["img_5.png"].startswith("its pairs with the model's photos are pure rotations")
    assert why["img_6.png"].startswith(
        "it sees 40 of the model's points, but no pose of it agrees with 25 of them, "
        "though its best pair with the model, img_1.png, has 40 verified matches"
    )
    assert why["img_7.png"] == "its verified pairs are only with photos outside the model: img_6.png"
    assert why["img_8.png"].startswith("it overlaps no other photo")
    assert reasons(10)["img_6.png"].startswith("it sees 10 of the model's points, fewer than the 25 a pose needs")


@pytest.mark.slow
def test_sparse_dtu_views_register_where_colmap_registers_none() -> None:
    image_dir = dataset("dtu24") / "image"
    names = sorted_image_names(image_dir)
    sel = [names[round(k)] for k in np.linspace(0, len(names) - 1, 10)]
    result = run_own(image_dir, sel, OwnSfmConfig(num_threads=2), progress=False)
    ref = read_reference(image_dir.parent / "cameras.npz", image_dir, (200.0, 0.0), 0.32)
    metrics = pose_metrics(result.reconstruction, ref)
    assert len(result.reconstruction.images) >= 9
    assert metrics.ate_rmse_pct < 2.0  # the target; measured 0.2-0.4%


@pytest.mark.slow
def test_asift_images_that_fail_the_pose_check_lose_to_sifts(tmp_path: Path) -> None:
    """5 evenly spaced fox frames: SIFT registers 4, ASIFT all 5 in a wrong model that the pose
    check fails (26% off, as measured on 2026-12-17) or passes only without 0001.jpg, which its
    pairs contradict (6.7% off without it, as it runs on 2026-12-18, at 1872a8e too); more images
    must not win then."""
    fox = dataset("fox")
    names = sorted_image_names(fox / "images")
    folder = tmp_path / "fox5"
    folder.mkdir()
    for k in np.linspace(0, len(names) - 1, 5).round().astype(int):
        (folder / names[k]).symlink_to(fox / "images" / names[k])
    out = tmp_path / "run"
    args = ["run", str(folder), "-o", str(out), "--method", "own", "--until", "cameras", "--quiet"]
    assert main([*args, "--reference", str(fox / "transforms.json")]) == 0
    summary = json.loads((out / "summary.json").read_text())
    attempts = summary["cameras"]["feature_attempts"]
    assert [(a["features"], a["registered"]) for a in attempts] == [("sift", 4), ("asift", 5)]
    assert "disagree" in attempts[1]["check"] or "contradict are left out" in attempts[1]["check"]
    assert summary["counts"]["images_registered"] == 4
    assert summary["metrics"]["poses"]["ate_rmse_pct"] < 1.0  # measured 0.274%


def _write(folder: Path, images: list[np.ndarray]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for k, img in enumerate(images):
        cv2.imwrite(str(folder / f"img_{k}.png"), img)
    return folder


@pytest.mark.slow
def test_identical_images_are_reported_not_reconstructed(tmp_path: Path, scene_dir: Path) -> None:
    img = cv2.imread(str(scene_dir / "images" / "view_000.png"))
    folder = _write(tmp_path / "same", [img, img.copy(), img.copy()])
    with pytest.raises(WildsplatError, match=r"homography|overlap"):
        run_own(folder, sorted_image_names(folder), OwnSfmConfig(num_threads=1), progress=False)


@pytest.mark.slow
def test_cli_partial_registration_names_the_rest_and_succeeds(tmp_path: Path) -> None:
    scene = tmp_path / "scene"
    write_scene(scene, SceneConfig(num_views=16), progress=False)  # 16 views: close enough for plain SIFT
    folder = scene / "images"
    rng = np.random.default_rng(2)
    cv2.imwrite(str(folder / "zz_noise.png"), cv2.GaussianBlur(rng.integers(0, 255, (384, 512, 3), np.uint8), (3, 3), 0))
    out = tmp_path / "run"
    assert main(["sfm", str(folder), "-o", str(out), "--quiet", "--features", "sift"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["unregistered"] == ["zz_noise.png"]
    assert summary["unregistered_why"]["zz_noise.png"].startswith("it overlaps no other photo")
    assert summary["counts"]["images_registered"] == 16
    assert summary["cameras"]["features"] == "sift"
    assert (out / "sparse" / "0" / "images.bin").exists()


@pytest.mark.slow
def test_pure_rotation_is_reported_not_reconstructed(tmp_path: Path) -> None:
    scene = SyntheticScene(SceneConfig(num_views=1))
    base = scene.reconstruction.images[1]
    scene.reconstruction.images = {}
    for k, yaw in enumerate((-10.0, 0.0, 10.0)):
        R = rotation_about_axis(np.array([0, 1.0, 0]), np.radians(yaw)) @ base.R
        scene.reconstruction.images[k + 1] = Image.from_Rt(k + 1, f"rot_{k}.png", 1, R, -R @ base.center)
    folder = _write(tmp_path / "rot", [scene.render(k + 1)[0][:, :, ::-1] for k in range(3)])
    with pytest.raises(WildsplatError, match="homography"):
        run_own(folder, sorted_image_names(folder), OwnSfmConfig(num_threads=1), progress=False)


def test_video_frames_pair_with_a_window_and_loop_candidates() -> None:
    rng = np.random.default_rng(0)
    base = rng.random((40, 128)).astype(np.float32)
    # 60 frames of a loop: frame k looks like frame k - 50 again.
    feats = [Features(np.zeros((40, 2)), base * (1 + (k % 50) / 10), np.zeros((40, 3), np.uint8), (64, 64)) for k in range(60)]
    pairs = select_pairs(feats, MatchConfig(pairs="sequential", window=5, loop_candidates=2), video=True)
    assert all(((i, i + d) in pairs) for i in range(55) for d in range(1, 6))
    assert (3, 53) in pairs or (2, 53) in pairs or (4, 53) in pairs
    assert len(pairs) < 60 * 59 / 2 / 3


def test_retrieval_pairs_each_image_with_its_most_similar_ones() -> None:
    # Unit descriptors around a circle, in shuffled order: an image's two most similar are its two
    # neighbours on the circle.
    order = np.random.default_rng(1).permutation(30)
    angle = 2 * np.pi * order / 30
    descriptors = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    pairs = retrieval_pairs(descriptors, 2)
    on_circle = {(min(i, j), max(i, j)) for i in range(30) for j in range(30) if (order[j] - order[i]) % 30 == 1}
    assert set(pairs) == on_circle and len(pairs) == 30


def test_photos_above_the_exhaustive_limit_pair_by_retrieval(scene_dir: Path) -> None:
    names = sorted_image_names(scene_dir / "images")
    feats = extract_features(scene_dir / "images", names, FeatureConfig(kind="sift"), 2, False)
    cfg = MatchConfig(exhaustive_max=5, retrieval_neighbours=2)
    pairs = select_pairs(feats, cfg)
    assert pairs == retrieval_pairs(_vlad(feats), 2) and len(pairs) <= 2 * len(names)
    # Ten views on an orbit, 36 degrees apart: VLAD finds 9 of the 10 neighbouring pairs.
    assert sum((j - i) % len(names) in (1, len(names) - 1) for i, j in pairs) >= 8
    assert select_pairs(feats, cfg, video=True) != pairs  # a video's frames pair sequentially


def test_refined_relative_pose_beats_the_ransac_one() -> None:
    """300 matches, 1 px noise, 30% gross outliers, f = 900 (a narrow lens, as DTU's), 30 draws:
    the Sampson refinement of the RANSAC pose lowers the median rotation error (measured: 1.12 to
    0.85 degrees; on dtu24's 10-view pairs 5.6 to 3.4)."""
    raw, refined = [], []
    for seed in range(30):
        rng = np.random.default_rng(seed)
        X = rng.uniform([-1.0, -1.0, 4.0], [1.0, 1.0, 6.0], (300, 3))
        R = rotation_about_axis(np.array([0.1, 1.0, 0.05]), np.radians(20))
        f = 900.0
        X2 = X @ R.T + np.array([-1.7, 0.05, 0.3])
        x1 = X[:, :2] / X[:, 2:] + rng.normal(0, 1 / f, (300, 2))
        x2 = X2[:, :2] / X2[:, 2:] + rng.normal(0, 1 / f, (300, 2))
        x2[:90] += rng.normal(0, 30 / f, (90, 2))
        r1, r2 = np.c_[x1, np.ones(300)], np.c_[x2, np.ones(300)]
        pose = relative_pose(r1, r2, 1.0 / f)
        assert pose is not None
        R0, t0, inl = pose
        R1, _ = refine_relative_pose(R0, t0, r1[inl], r2[inl], 1.0 / f)
        for out, est in ((raw, R0), (refined, R1)):
            out.append(np.degrees(np.arccos(np.clip((np.trace(est.T @ R) - 1) / 2, -1, 1))))
    assert np.median(refined) < 0.85 * np.median(raw), (np.median(raw), np.median(refined))
