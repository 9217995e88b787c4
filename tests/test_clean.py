import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from wildsplat.clean import (
    CleanConfig,
    adaptive_outliers,
    clean_cloud,
    load_masks,
    mask_filter,
    radius_outliers,
    statistical_outliers,
    voxel_downsample,
)
from wildsplat.errors import WildsplatError
from wildsplat.metrics import chamfer
from wildsplat.reconstruction import DenseCloud
from wildsplat.synthetic import noisy_dense_cloud


@pytest.fixture(scope="module")
def masks(scene):
    return {iid: scene.render(iid)[2] for iid in scene.reconstruction.images}


def _labelled(cloud, labels):
    """Carry point indices through the cleaning in the confidence channel."""
    return DenseCloud(cloud.xyz, cloud.rgb, np.arange(len(cloud), dtype=np.float32)), labels


def test_sor_matches_brute_force_reference():
    rng = np.random.default_rng(0)
    xyz = np.r_[rng.normal(size=(1400, 3)) * [1, 1, 0.01], rng.uniform(-4, 4, (100, 3))]
    d = np.linalg.norm(xyz[:, None] - xyz[None], axis=-1)
    knn = np.sort(d, axis=1)[:, 1:31].mean(axis=1)
    expected = knn <= knn.mean() + 2.0 * knn.std()
    assert np.array_equal(statistical_outliers(xyz, 30, 2.0), expected)
    assert not expected.all()


@pytest.mark.slow
def test_cleaning_with_true_masks_meets_the_targets(scene, masks):
    cloud, labels = _labelled(*noisy_dense_cloud(scene, 60_000, 30_000, floater_fraction=0.10, seed=2))
    result = clean_cloud(cloud, scene.reconstruction, masks, CleanConfig())
    lab = labels[result.cloud.confidence.astype(np.int64)]
    kept_object = (lab == 0).sum() / (labels == 0).sum()
    removed_rest = 1 - (lab > 0).sum() / (labels > 0).sum()
    assert kept_object >= 0.97, kept_object
    assert removed_rest >= 0.95, removed_rest
    truth = scene.sample_surface(50_000, seed=9)
    before = chamfer(cloud.xyz, truth)["chamfer"]
    after = chamfer(result.cloud.xyz, truth)["chamfer"]
    assert after < 0.5 * before
    assert list(result.counts) == ["raw", "mask", "sor"]
    assert result.counts["raw"] > result.counts["mask"] > result.counts["sor"]


def test_adaptive_sor_beats_fixed_when_floaters_and_noise_grow(scene, masks):
    cloud, labels = noisy_dense_cloud(scene, 60_000, 30_000, floater_fraction=0.3, noise=0.01, seed=3)
    keep = mask_filter(cloud.xyz, scene.reconstruction, masks, CleanConfig())
    xyz, lab = cloud.xyz[keep], labels[keep]
    fixed, adaptive = statistical_outliers(xyz), adaptive_outliers(xyz)

    def removed(k):
        return 1 - (k & (lab == 2)).sum() / (lab == 2).sum()

    assert removed(adaptive) > removed(fixed) + 0.05, (removed(adaptive), removed(fixed))
    assert (adaptive & (lab == 0)).sum() / (lab == 0).sum() > 0.98


def test_points_outside_the_frame_or_behind_do_not_vote(scene, masks):
    rec = scene.reconstruction
    im = rec.images[1]
    behind = im.center + 0.5 * im.R[2] * -1  # behind camera 1, outside most other views' masks
    on_object = np.array([0.0, 0.0, 0.5 + 0.5])  # centre of the box top, inside every mask
    keep = mask_filter(np.stack([on_object, behind]), rec, masks, CleanConfig())
    assert keep[0] and not keep[1]
    # A vote fraction of 1 keeps any point that at least one seeing view puts in its mask.
    lenient = mask_filter(np.stack([on_object, behind]), rec, masks, CleanConfig(min_outside_fraction=1.0))
    assert lenient.all()


def test_voxel_and_radius_known_answers():
    xyz = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [1.5, 0.2, 0.2]], dtype=np.float32)
    rgb = np.array([[0, 0, 0], [100, 100, 100], [9, 9, 9]], dtype=np.uint8)
    views = np.array([2, 5, 3], dtype=np.uint8)
    out = voxel_downsample(DenseCloud(xyz, rgb, views=views), 1.0)
    order = np.argsort(out.xyz[:, 0])
    np.testing.assert_allclose(out.xyz[order], [[0.2, 0.2, 0.2], [1.5, 0.2, 0.2]], atol=1e-6)
    np.testing.assert_array_equal(out.rgb[order], [[50, 50, 50], [9, 9, 9]])
    assert out.views is not None and out.views[order].tolist() == [5, 3]  # the most views of a voxel's points
    keep = radius_outliers(np.r_[np.zeros((5, 3)), [[10.0, 0, 0]]], radius=0.5, min_points=2)
    assert keep.tolist() == [True] * 5 + [False]


def test_mask_files_any_encoding_size_and_missing(tmp_path, scene, caplog):
    rec = scene.reconstruction
    names = [rec.images[i].name for i in (1, 2, 3)]
    m = np.zeros((384, 512), np.uint8)
    m[100:200, 100:300] = 1
    cv2.imwrite(str(tmp_path / f"{names[0]}.png"), m)  # 0/1
    rgba = np.zeros((384, 512, 4), np.uint8)
    rgba[100:200, 100:300, 3] = 255
    cv2.imwrite(str(tmp_path / f"{names[1]}.png"), rgba)  # alpha
    cv2.imwrite(str(tmp_path / f"{names[2]}.png"), cv2.resize(m * 255, (256, 192), interpolation=cv2.INTER_NEAREST))
    with caplog.at_level(logging.WARNING):
        loaded, missing = load_masks(rec, tmp_path)
    assert "resized" in caplog.text
    assert sorted(loaded) == [1, 2, 3] and len(missing) == len(rec.images) - 3
    for iid in (1, 2, 3):
        assert loaded[iid].shape == (384, 512) and loaded[iid].sum() == 100 * 200
    # <image stem>.png (LLFF, the ethiopian_head masks) when <image name>.png is not there.
    (tmp_path / f"{names[0]}.png").rename(tmp_path / f"{Path(names[0]).stem}.png")
    assert load_masks(rec, tmp_path)[0][1].sum() == 100 * 200
    # Another aspect ratio, or the mask of a rotated photo, is refused by name rather than stretched.
    cv2.imwrite(str(tmp_path / f"{names[2]}.png"), np.zeros((512, 384), np.uint8))
    with pytest.raises(WildsplatError, match=rf"{names[2]}.png is 384x512, its image 512x384: transposed"):
        load_masks(rec, tmp_path)
    cv2.imwrite(str(tmp_path / f"{names[2]}.png"), np.zeros((300, 512), np.uint8))
    with pytest.raises(WildsplatError, match="a different aspect ratio, not stretched"):
        load_masks(rec, tmp_path)


def test_everything_removed_is_a_clear_error(scene):
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(-1.5, 1.5, (40, 2)), np.zeros(40)].astype(np.float32)  # seen by every view
    cloud = DenseCloud(floor, np.zeros((40, 3), np.uint8))
    empty = {iid: np.zeros((384, 512), bool) for iid in scene.reconstruction.images}
    with pytest.raises(WildsplatError, match=r"'mask' stage \(--dilate 5\); the unfiltered cloud is kept"):
        clean_cloud(cloud, scene.reconstruction, empty, CleanConfig())
    with pytest.raises(WildsplatError, match="empty"):
        clean_cloud(cloud.subset(np.zeros(40, bool)), scene.reconstruction, empty, CleanConfig())
