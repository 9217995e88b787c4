"""Geometric auto masks on the synthetic scene, whose true object masks are known."""

import numpy as np
import pytest

from wildsplat.clean import CleanConfig, clean_cloud
from wildsplat.errors import WildsplatError
from wildsplat.geometry import look_at
from wildsplat.masks import convergence, geometric_masks
from wildsplat.reconstruction import Image, Reconstruction
from wildsplat.synthetic import noisy_dense_cloud


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_masks_from_a_cloud_with_floor_wall_and_floaters_match_the_true_masks(scene, scene_dir):
    cloud, labels = noisy_dense_cloud(scene, 150_000, 75_000, floater_fraction=0.10, seed=3)
    auto = geometric_masks(scene.reconstruction, scene_dir / "images", cloud.xyz, progress=False)
    assert auto.plane is not None and abs(auto.plane[0][2]) > 0.99  # the floor, z = 0, found and left out
    ious = [_iou(auto.masks[i], scene.render(i)[2]) for i in scene.reconstruction.images]
    # Measured 0.938 on 16 views with 2.5M points (benchmarks/bench_clean.py); GrabCut from a
    # centre rectangle reached 0.59.
    assert np.mean(ious) >= 0.92 and min(ious) >= 0.85, ious
    indexed = type(cloud)(cloud.xyz, cloud.rgb, np.arange(len(cloud), dtype=np.float32))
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
