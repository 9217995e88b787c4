"""Geometric auto masks on the synthetic scene, whose true object masks are known."""

import numpy as np
import pytest

from wildsplat.clean import CleanConfig, clean_cloud
from wildsplat.errors import WildsplatError
from wildsplat.geometry import look_at, rotation_about_axis
from wildsplat.masks import convergence, geometric_masks, motion_masks, object_points
from wildsplat.posecheck import PairMatches
from wildsplat.reconstruction import Camera, DenseCloud, Image, Reconstruction
from wildsplat.sfm.features import Features
from wildsplat.synthetic import noisy_dense_cloud


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


@pytest.mark.slow
def test_masks_from_a_cloud_with_floor_wall_and_floaters_match_the_true_masks(scene, scene_dir):
    cloud, labels = noisy_dense_cloud(scene, 150_000, 75_000, floater_fraction=0.10, seed=3)
    auto = geometric_masks(scene.reconstruction, scene_dir / "images", cloud.xyz, progress=False)
    assert auto.plane is not None and abs(auto.plane[0][2]) > 0.99  # the floor, z = 0, found and left out
    ious = [_iou(auto.masks[i], scene.render(i)[2]) for i in scene.reconstruction.images]
    # Measured 0.936 on 16 views with 2.5M points (benchmarks/bench_clean.py); GrabCut from a
    # centre rectangle reached 0.59.
    assert np.mean(ious) >= 0.92 and min(ious) >= 0.85, ious
    indexed = DenseCloud(cloud.xyz, cloud.rgb, np.arange(len(cloud), dtype=np.float32))
    kept = labels[clean_cloud(indexed, scene.reconstruction, auto.masks, CleanConfig(), False).cloud.confidence.astype(int)]
    # Measured: 100% of the object kept, 95.1% of the floaters removed (the mask filter, then SOR).
    assert (kept == 0).sum() / (labels == 0).sum() >= 0.97
    assert 1 - (kept == 2).sum() / (labels == 2).sum() >= 0.94


def _rig(camera, centers, targets):
    rec = Reconstruction(cameras={1: camera})
    for i, (c, t) in enumerate(zip(centers, targets, strict=True)):
        R, tvec = look_at(np.asarray(c, float), np.asarray(t, float), np.array([0.0, 0.0, 1.0]))
        rec.images[i + 1] = Image.from_Rt(i + 1, f"{i}.png", 1, R, tvec)
    return rec


def test_captures_whose_cameras_do_not_converge_are_told_apart(scene, tmp_path):
    assert convergence(scene.reconstruction)[1] is None
    cam = scene.reconstruction.cameras[1]
    xs = np.linspace(-3, 3, 8)
    facade = _rig(cam, [(x, -10, 1.5) for x in xs], [(x, 0, 1.5) for x in xs])  # parallel, a step apart
    assert "parallel" in convergence(facade)[1]
    angles = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    room = _rig(cam, [(0, 0, 1.5)] * 8, [(np.cos(a), np.sin(a), 1.5) for a in angles])  # one spot, looking out
    assert "look away" in convergence(room)[1]
    street = _rig(cam, [(x, -10, 1.5) for x in xs], [(0.3 * x, 0, 1.5) for x in xs])  # they meet, from a narrow arc
    assert "apart" in convergence(street)[1]
    with pytest.raises(WildsplatError, match=r"auto masks skipped: not an object-centric capture \(the cameras look"):
        geometric_masks(facade, tmp_path, np.zeros((10, 3)), progress=False)


def test_a_turntable_object_is_masked_by_its_motion():
    """16 photos from a hand-held camera (moving 4 px or so) of a background that stays and an
    object that turns 22.5 degrees between photos, so that each of its points matches only the
    photos two turns either side, the background every photo: the masks cover the object's
    keypoints and leave the background's out."""
    rng = np.random.default_rng(1)
    cam = Camera(1, "PINHOLE", 640, 480, np.array([500.0, 500.0, 320.0, 240.0]))
    centre = np.array([0.0, 0.0, 3.0])
    sphere = rng.normal(size=(300, 3))
    sphere = 0.6 * sphere / np.linalg.norm(sphere, axis=1, keepdims=True)
    background = np.c_[rng.uniform(-5, 5, (600, 2)) * [1, 0.75], rng.uniform(6, 9, 600)]
    background = background[np.abs(background[:, 0] / background[:, 2]) < 0.55]
    features = []
    for k in range(16):
        R = rotation_about_axis(np.array([0.0, 1.0, 0.0]), np.radians(0.3 * np.sin(k)))
        im = Image.from_Rt(k + 1, f"{k}.png", 1, R, np.array([0.01 * np.cos(k), 0.01 * np.sin(k), 0.0]))
        obj = sphere @ rotation_about_axis(np.array([0.0, 1.0, 0.0]), np.radians(22.5 * k)).T + centre
        xy, _ = im.project(cam, np.concatenate([background, obj]))
        xy += rng.normal(0, 0.3, xy.shape)
        features.append(Features(xy, np.zeros((len(xy), 128), np.float32), np.zeros((len(xy), 3), np.uint8), (640, 480)))
    nb = len(background)
    matches = {}
    for i in range(16):
        for j in range(i + 1, 16):
            ids = np.arange(nb + len(sphere)) if min(j - i, 16 - (j - i)) <= 2 else np.arange(nb)
            matches[i, j] = np.stack([ids, ids], axis=1)
    photos = PairMatches([f"{k}.png" for k in range(16)], features, matches)
    masks = motion_masks(photos, [(640, 480)] * 16)
    inside_obj, inside_bg = [], []
    for k, f in enumerate(features):
        px = np.clip(np.floor(f.keypoints).astype(int), 0, [639, 479])
        hit = masks[f"{k}.png"][px[:, 1], px[:, 0]]
        inside_bg.append(hit[:nb].mean())
        inside_obj.append(hit[nb:].mean())
    # Measured 81% and 0%: the object's points near the turning axis and on its outline hardly
    # move against the background, and those on the outline get no disk of moving neighbours.
    assert np.mean(inside_obj) > 0.75 and np.mean(inside_bg) < 0.05, (np.mean(inside_obj), np.mean(inside_bg))


def test_an_object_on_a_wall_stands_apart_from_it(scene):
    """A head mounted on a wall (fox): the cameras' axes meet a little behind the wall, which is
    still the support, with every camera on one side; a face of the object is not."""
    rng = np.random.default_rng(2)
    wall = np.c_[rng.uniform(-2, 2, 40_000), np.zeros(40_000), rng.uniform(-2, 2, 40_000)]
    ball = rng.normal(size=(20_000, 3))
    ball = 0.4 * ball / np.linalg.norm(ball, axis=1, keepdims=True) + [0.0, -0.3, 0.0]
    ball = ball[ball[:, 1] < 0]  # in front of the wall
    angles = np.radians(np.linspace(-50, 50, 9))
    target = np.array([0.0, 0.05, 0.0])  # behind the wall's surface
    rig = _rig(scene.reconstruction.cameras[1], [(4 * np.sin(a), -4 * np.cos(a), 0.5) for a in angles], [target] * 9)
    center, reason = convergence(rig)
    assert reason is None and center[1] > 0
    obj, plane = object_points(np.concatenate([wall, ball]), rig, center)
    assert plane is not None and abs(plane[0][1]) > 0.99
    assert len(obj) > 0.9 * len(ball) and (obj[:, 1] < -0.02).all()
