"""The reference-free pose check: right models pass, wrong ones fail, whatever their reprojection error."""

from __future__ import annotations

import copy
import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
from conftest import dataset

from wildsplat.cameras import CamerasConfig, Prior, solve, solve_checked
from wildsplat.geometry import rotation_about_axis, rotation_angle_deg
from wildsplat.ingest import IngestConfig, ingest
from wildsplat.io.reference import read_reference
from wildsplat.metrics import pose_metrics
from wildsplat.posecheck import PairMatches, PoseCheck, PoseCheckConfig, both_checks, check_poses, compare_models, match_photos
from wildsplat.reconstruction import Camera, Image, Point3D, Reconstruction
from wildsplat.sfm.colmap import ColmapConfig
from wildsplat.sfm.features import Features
from wildsplat.sfm.own import OwnSfmConfig
from wildsplat.synthetic import SceneConfig, write_scene


@pytest.fixture(scope="module")
def orbit(tmp_path_factory):
    """The demo's 16 views (at 10 views, 36 degrees apart, too few pairs match to check every image)."""
    out = tmp_path_factory.mktemp("orbit16") / "scene"
    scene = write_scene(out, SceneConfig(num_views=16), progress=False)
    names = sorted(im.name for im in scene.reconstruction.images.values())
    return scene.reconstruction, match_photos(out / "images", names, progress=False)


def _turned(truth, views):
    wrong = copy.deepcopy(truth)
    for iid in views:
        im = wrong.images[iid]
        R = rotation_about_axis(np.array([0.0, 1.0, 0.0]), math.radians(20)) @ im.R
        wrong.images[iid] = Image.from_Rt(im.id, im.name, im.camera_id, R, im.tvec)
    return wrong


@pytest.mark.slow
def test_the_true_cameras_pass_and_views_turned_by_20_degrees_are_found(orbit):
    truth, synthetic_photos = orbit
    good = check_poses(truth, synthetic_photos)
    assert good.passed, good.reason
    assert good.figures["disagreeing_fraction"] == 0.0 and good.figures["images_unchecked"] == 0
    assert good.contradicted == []
    turned = sorted(truth.images)[3::8]  # views 3 and 11
    two = check_poses(_turned(truth, turned), synthetic_photos)
    assert two.figures["disagreeing_fraction"] > 0.1
    assert two.passed and two.contradicted == sorted(truth.images[i].name for i in turned), two.reason
    # The first 6 views turned together: 7 of 16 images contradicted (view 6's pairs are mostly with 4 and 5).
    six = check_poses(_turned(truth, sorted(truth.images)[:6]), synthetic_photos)
    assert not six.passed and len(six.contradicted) > 0.25 * 16, six.reason


def test_a_pass_on_few_pairs_per_image_is_not_conclusive(orbit):
    """16 views: every image in a checked pair, 2.3 pairs per image; every other view (45 degrees
    apart): fewer pairs, which a self-consistent wrong model would not contradict."""
    truth, synthetic_photos = orbit
    full = check_poses(truth, synthetic_photos)
    assert full.passed and full.conclusive and full.figures["images_unchecked"] == 0, full.reason
    assert full.figures["pairs_checked"] >= 2 * 16
    half = truth.without_images([im.name for im in truth.images.values() if im.id % 2])
    sparse = check_poses(half, synthetic_photos)
    assert sparse.passed and not sparse.conclusive and "not conclusive" in sparse.reason, sparse.reason
    assert sparse.figures["pairs_checked"] < 2 * 8 and not sparse.as_dict()["conclusive"]


def _moved(rec: Reconstruction, scale: float, axis: tuple[float, float, float], deg: float, shift: list[float]):
    """``rec`` in another world frame: the same relative poses."""
    out = copy.deepcopy(rec)
    Rw = rotation_about_axis(np.array(axis), math.radians(deg))
    for iid, im in rec.images.items():
        R = im.R @ Rw.T
        out.images[iid] = Image.from_Rt(im.id, im.name, im.camera_id, R, -R @ (scale * Rw @ im.center + shift))
    return out


def test_models_agree_image_by_image_in_any_world_frame_and_the_photos_settle_the_rest(orbit):
    truth, synthetic_photos = orbit
    same = compare_models(truth, _moved(truth, 3.0, (0.3, 1.0, 0.2), 70.0, [1.0, -2.0, 5.0]), "moved", synthetic_photos)
    assert same is not None and len(same.agreeing) == 16 and not same.won and not same.lost
    assert same.rotation_deg_median < 1e-6 and same.direction_deg_median < 1e-6
    turned = sorted(truth.images)[3::8]  # views 3 and 11, by 20 degrees
    names = sorted(truth.images[i].name for i in turned)
    two = compare_models(truth, _turned(truth, turned), "turned", synthetic_photos)
    assert two is not None and two.won == names and not two.lost
    assert len(two.agreeing) == 14 and two.as_dict()["images_shared"] == 16
    back = compare_models(_turned(truth, turned), truth, "truth", synthetic_photos)
    assert back is not None and back.lost == names and not back.won
    one = truth.without_images([im.name for im in truth.images.values() if im.id != 1])
    assert compare_models(truth, one, "one image", synthetic_photos) is None


@pytest.mark.slow
def test_our_wrong_model_of_8_views_passes_thin_and_the_photos_side_with_the_truth(tmp_path):
    """8 synthetic views, 45 degrees apart: our SfM places views 4-6 111-122 degrees off (43.9%
    ATE) and its model passes the check on 5 pairs, not conclusively; against the true model
    (the pointmap pipeline's, measured at 0.08% ATE, agrees with it) it loses those 3 views."""
    scene = write_scene(tmp_path / "scene", SceneConfig(num_views=8), progress=False)
    truth = scene.reconstruction
    names = sorted(im.name for im in truth.images.values())
    cfg = CamerasConfig(own=OwnSfmConfig(num_threads=2))
    ours = solve("own", tmp_path / "scene" / "images", names, cfg, progress=False).reconstruction
    photos = match_photos(tmp_path / "scene" / "images", names, progress=False)
    verdict = check_poses(ours, photos)
    assert verdict.passed and not verdict.conclusive, verdict.reason
    wrong = compare_models(ours, truth, "truth", photos)
    assert wrong is not None and wrong.lost and not wrong.won, wrong
    right = compare_models(truth, ours, "ours", photos)
    assert right is not None and right.won == wrong.lost and len(right.agreeing) + len(right.won) == 8
    assert pose_metrics(ours.without_images(wrong.lost), truth).ate_rmse_pct < 1.0


def test_a_model_without_an_image_keeps_the_points_two_others_see():
    cam = Camera(1, "SIMPLE_PINHOLE", 100, 100, np.array([100.0, 50.0, 50.0]))
    kp = np.zeros((2, 2))
    images = {
        i: Image.from_Rt(i, f"{i}.png", 1, np.eye(3), [float(i), 0, 0], keypoints=kp, point3D_ids=ids)
        for i, ids in ((1, [10, 11]), (2, [10, 11]), (3, [10, -1]))
    }
    points = {
        10: Point3D(np.zeros(3), np.zeros(3), 0.5, [[1, 0], [2, 0], [3, 0]]),
        11: Point3D(np.ones(3), np.zeros(3), 0.5, [[1, 1], [2, 1]]),
    }
    rest = Reconstruction({1: cam}, images, points).without_images(["1.png"])
    rest.validate()
    assert sorted(rest.images) == [2, 3] and sorted(rest.points3D) == [10]
    np.testing.assert_array_equal(rest.points3D[10].track, [[2, 0], [3, 0]])
    np.testing.assert_array_equal(rest.images[2].point3D_ids, [10, -1])


def _solved(name: str, images: str, method: str, tmp_path):
    work = tmp_path / name
    result = ingest(dataset(name) / images, work, IngestConfig(), progress=False)
    names = [i.name for i in result.images]
    cfg = CamerasConfig(own=OwnSfmConfig(num_threads=2), colmap=ColmapConfig(num_threads=2))
    solved = solve(method, work, names, cfg, Prior(result.focal_priors(), size=result.images[0].size), progress=False)  # type: ignore[arg-type]
    return work, names, solved.reconstruction


@pytest.mark.slow
def test_fox_colmap_global_models_are_judged_right_and_ours_passes(tmp_path):
    """COLMAP's global mapper on fox is a coin flip. Of 32 runs measured (20 on 2026-12-17, 12 on
    2026-12-22), 17 posed all 50 frames at 0.15-0.83% ATE, the others at 7-39% of the trajectory
    diameter with a reprojection error of 0.5 px. Ten wrong ones passed once the frames most of
    their pairs contradict (1 to 11) were left out, and the rest was at 0.13-0.16%; five failed.
    Two more, in this test: one (CI at stop 40) had 14 of its 50 frames contradicted and the rest
    right at 0.14%, refused as more than a quarter had to go; one kept a rest at 2.4% with 2.0% of
    its pairs disagreeing, refused. A model passes exactly when what it keeps is right (under 1.5%:
    passing rests measured at up to 0.83%, refused ones from 2.4%) and it keeps at least three
    quarters of its checked frames."""
    work, names, ours = _solved("fox", "images", "own", tmp_path)
    ref = read_reference(dataset("fox") / "transforms.json")
    photos = match_photos(work, names, progress=False)
    limits = PoseCheckConfig()
    good = check_poses(ours, photos, limits)
    assert good.passed and not good.contradicted, good.reason  # measured: 0.35% of 566 pairs disagree
    for k in range(4):
        _, _, theirs = _solved("fox", "images", "colmap-global", tmp_path / f"global{k}")
        verdict = check_poses(theirs, photos, limits)
        kept = pose_metrics(theirs.without_images(verdict.contradicted), ref).ate_rmse_pct
        few_left_out = len(verdict.contradicted) <= limits.max_contradicted * verdict.figures.get("images_checked", len(names))
        assert verdict.passed == (kept < 1.5 and few_left_out), (kept, verdict.reason)
        if pose_metrics(theirs, ref).ate_rmse_pct >= 1.5:
            return  # a wrong model, judged right: refused, or kept without the frames placed wrong
    pytest.skip("COLMAP's global mapper got fox right in all 4 runs: no wrong model to find the wrong frames of")


@pytest.mark.parametrize(("name", "images"), [("sceaux", "images"), ("dtu24", "image")])
@pytest.mark.slow
def test_our_models_pass(name, images, tmp_path):
    work, names, ours = _solved(name, images, "own", tmp_path)
    verdict = check_poses(ours, match_photos(work, names, progress=False))
    assert verdict.passed, verdict.reason
    assert verdict.figures["disagreeing_fraction"] < 0.02  # measured: 0% on both


def test_with_masks_the_object_overrules_the_whole_photos():
    """ethiopian_head, measured: COLMAP global posed the whole photos by their background (48% ATE);
    all 340 whole-photo pairs agreed, 19.5% of the 123 pairs inside the masks did not."""
    whole = PoseCheck(True, "100.0% of 340 image pairs agree", {"pairs_checked": 340})
    inside = PoseCheck(False, "19.5% of 123 image pairs disagree", {"pairs_checked": 123}, ["a.png"])
    both = both_checks(whole, inside)
    assert not both.passed and both.contradicted == ["a.png"] and both.figures["inside_masks"]["pairs_checked"] == 123
    few = PoseCheck(False, "only 2 image pairs have 40 essential-matrix inliers", {"pairs_checked": 2}, judged=False)
    assert both_checks(whole, few).passed and "not judged" in both_checks(whole, few).reason
    assert not both_checks(whole, few).conclusive  # the object's own geometry is unchecked (a turntable?)
    thin = replace(inside, passed=True, contradicted=[], conclusive=False)  # the demo: 9 pairs for 16 views
    assert both_checks(whole, thin).passed and both_checks(whole, thin).conclusive
    assert not both_checks(replace(whole, conclusive=False), thin).conclusive
    assert not both_checks(replace(whole, passed=False), few).passed
    # Too few whole-photo pairs, enough inside the masks: the masks judge alone.
    assert both_checks(replace(few, judged=False), inside).judged and not both_checks(few, inside).passed
    assert both_checks(few, replace(inside, passed=True)).passed and not both_checks(few, few).judged


def _two_motion_capture(turn_deg: float):
    """Six photos of a background (6-10 units away) and an object (250 points on a sphere 3 units
    away) from a hand-held camera 1.4 units above the object, looking down at it by 25 degrees and
    moving 8 cm between photos. The object turns ``turn_deg`` about its vertical axis between
    photos (a turntable), or stands still."""
    rng = np.random.default_rng(0)
    cam = Camera(1, "PINHOLE", 640, 480, np.array([500.0, 500.0, 320.0, 240.0]))
    centre = np.array([0.0, 0.0, 3.0])
    sphere = rng.normal(size=(250, 3))
    sphere = centre + 0.6 * sphere / np.linalg.norm(sphere, axis=1, keepdims=True)
    up, right = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    images = {}
    for k in range(6):
        R = rotation_about_axis(right, math.radians(-25)) @ rotation_about_axis(up, math.radians(0.5 * k))
        images[k + 1] = Image.from_Rt(k + 1, f"{k}.png", 1, R, -R @ np.array([0.2 * k, -1.4 + 0.05 * (k % 2), 0.0]))
    background = rng.uniform([-4, -3, 4], [4, 3, 7], (3000, 3))
    seen = np.ones(len(background), bool)
    for im in images.values():
        xy, _ = im.project(cam, background)
        seen &= (xy > 0).all(1) & (xy < [640, 480]).all(1)
    background = background[seen][:400]
    features = []
    for k, im in enumerate(images.values()):
        obj = (sphere - centre) @ rotation_about_axis(up, math.radians(turn_deg * k)).T + centre
        xy, _ = im.project(cam, np.concatenate([background, obj]))
        xy += rng.normal(0, 0.3, xy.shape)
        features.append(Features(xy, np.zeros((len(xy), 128), np.float32), np.zeros((len(xy), 3), np.uint8), (640, 480)))
    every = np.stack([np.arange(len(background) + len(sphere))] * 2, axis=1)
    photos = PairMatches([f"{k}.png" for k in range(6)], features, {(i, j): every for i in range(6) for j in range(i + 1, 6)})
    return Reconstruction({1: cam}, images), photos


def test_an_object_that_turns_against_its_background_is_two_motions():
    """The cameras are right for the background. The object's matches that the pair's first
    essential matrix leaves out fit a second one (an epipolar band holds many of them too: a
    single essential matrix cannot tell every such match from the background's)."""
    still = check_poses(*_two_motion_capture(0.0))
    assert still.passed and still.figures["second_motion_pairs_fraction"] == 0.0, still.reason
    turning = check_poses(*_two_motion_capture(12.0))
    assert not turning.passed and "second rigid motion" in turning.reason
    assert turning.figures["second_motion_pairs_fraction"] >= 0.5  # measured: 0.6 (0.2 at 6 degrees, 0.8 at 20)


def _planar_ambiguity(outliers: int = 0):
    """Four cameras 15 degrees apart on an arc, 5 units from a wall (300 points) with 200 points
    in front of it; the last camera sees the others' points only with the third (its one pair),
    plus ``outliers`` random matches there. The true cameras, and a model whose last camera is
    posed by the wall's homography's other decomposition: 13 degrees off, and the epipolar
    geometry of the wall (60% of the pair's matches) is still right."""
    rng = np.random.default_rng(0)
    cam = Camera(1, "PINHOLE", 640, 480, np.array([500.0, 500.0, 320.0, 240.0]))
    K = cam.K
    up = np.array([0.0, 1.0, 0.0])
    images = {}
    for k in range(4):
        images[k + 1] = Image.from_Rt(
            k + 1, f"{k}.png", 1, rotation_about_axis(up, math.radians(15 * k)), np.array([0.0, 0.0, 5.0])
        )
    wall = np.c_[rng.uniform(-1.5, 1.5, (300, 2)), np.full(300, 0.5)]
    points = np.concatenate([wall, rng.uniform([-1.2, -1.2, -2.5], [1.2, 1.2, 0.0], (200, 3))])
    a, b = images[3], images[4]
    R_rel = b.R @ a.R.T
    t_rel = b.tvec - R_rel @ a.tvec
    n = a.R @ np.array([0.0, 0.0, 1.0])  # the wall z = 0.5 in camera a's frame: n.X = d
    H = K @ (R_rel + np.outer(t_rel, n) / (0.5 + n @ a.tvec)) @ np.linalg.inv(K)
    _, Rs, ts, _ = cv2.decomposeHomographyMat(H, K)
    k = int(np.argmax([rotation_angle_deg(R @ R_rel.T) for R in Rs]))
    t_other = ts[k].ravel() * np.linalg.norm(t_rel) / np.linalg.norm(ts[k])
    other = Image.from_Rt(4, "3.png", 1, Rs[k] @ a.R, Rs[k] @ a.tvec + t_other)
    features = []
    for im in images.values():
        xy, _ = im.project(cam, points)
        xy = np.concatenate([xy + rng.normal(0, 0.3, xy.shape), rng.uniform([0, 0], [640, 480], (outliers, 2))])
        features.append(Features(xy, np.zeros((len(xy), 128), np.float32), np.zeros((len(xy), 3), np.uint8), (640, 480)))
    every = np.stack([np.arange(len(points))] * 2, axis=1)
    wrong = np.arange(len(points), len(points) + outliers)
    matches = {(0, 1): every, (0, 2): every, (1, 2): every, (2, 3): np.concatenate([every, np.c_[wrong, rng.permutation(wrong)]])}
    photos = PairMatches([f"{k}.png" for k in range(4)], features, matches)
    truth = Reconstruction({1: cam}, images)
    return truth, Reconstruction({1: cam}, {**images, 4: other}), photos, rotation_angle_deg(Rs[k] @ R_rel.T)


def test_a_pose_turned_from_its_pairs_own_is_contradicted_though_a_plane_half_fits_it():
    """Our SfM once posed a frame of 10 fox views 72 degrees off, and its only checked pair's
    inliers were half on the model's epipolar lines (50.5%): the pair's own pose, which explains
    nearly all its matches and turns 65 degrees from the model's, says it is wrong."""
    truth, wrong, photos, off = _planar_ambiguity()
    assert off > 10  # measured 13.3 degrees; the model explains 68% of the pair's inliers
    assert check_poses(truth, photos).contradicted == []
    found = check_poses(wrong, photos)
    assert found.passed and found.contradicted == ["3.png"], found.reason
    blind = check_poses(wrong, photos, PoseCheckConfig(min_explained_turned=0.0))  # half explained is enough
    assert blind.passed and blind.contradicted == [], blind.reason
    # A fifth of the pair's matches outliers: its own pose is not decisive, and the turn is no evidence.
    truth, wrong, photos, _ = _planar_ambiguity(outliers=150)
    assert check_poses(truth, photos).contradicted == check_poses(wrong, photos).contradicted == []


def test_our_sfm_hands_the_check_the_matches_it_made(tmp_path, monkeypatch):
    """On 16 views our SfM matches every pair with SIFT at the check's settings: the check takes
    those (the same features and matches ``match_photos`` makes) and matches nothing again."""
    import wildsplat.cameras as cameras
    import wildsplat.sfm.own as own

    write_scene(tmp_path / "scene", SceneConfig(num_views=16), progress=False)
    image_dir = tmp_path / "scene" / "images"
    names = sorted(p.name for p in image_dir.iterdir())
    made = match_photos(image_dir, names, progress=False)
    calls: list[str] = []

    def counted(*args, **kwargs):
        calls.append("match_photos")
        return made

    monkeypatch.setattr(cameras, "match_photos", counted)
    monkeypatch.setattr(own, "match_photos", counted)
    choice = solve_checked("own", image_dir, names, CamerasConfig(), progress=False)
    assert calls == []
    assert choice.check is not None and choice.check.passed and len(choice.result.reconstruction.images) == 16
    photos = choice.photos
    assert photos is not None and photos.names == names and photos.matches.keys() == made.matches.keys()
    assert all(np.array_equal(photos.matches[p], made.matches[p]) for p in made.matches)
    assert all(np.array_equal(a.keypoints, b.keypoints) for a, b in zip(photos.features, made.features, strict=True))
