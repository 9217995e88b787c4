"""Multi-view stereo (wildsplat.dense) against the synthetic scene's true surface and depth maps."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from wildsplat.cli import main
from wildsplat.dense import DenseConfig, DepthMap, dense_cloud, depth_range, fuse, plane_sweep, source_views
from wildsplat.errors import WildsplatError
from wildsplat.io.colmap import write_model
from wildsplat.io.ply import read_cloud
from wildsplat.pipeline_clouds import stage_dense
from wildsplat.runfolder import open_run
from wildsplat.synthetic import SceneConfig, SyntheticScene

SMALL = SceneConfig(num_views=16, width=256, height=192, focal=210.0)


@pytest.fixture(scope="module")
def small() -> tuple[SyntheticScene, object]:
    scene = SyntheticScene(SMALL)
    return scene, scene.sparse_model(per_view=200)


@pytest.fixture(scope="module")
def small_images(small, tmp_path_factory):
    scene, rec = small
    folder = tmp_path_factory.mktemp("dense") / "images"
    folder.mkdir()
    masks = {}
    for iid, im in rec.images.items():
        rgb, _, mask = scene.render(iid)
        cv2.imwrite(str(folder / im.name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        masks[iid] = mask
    return folder, masks


def test_source_views_are_neighbours_on_the_orbit(small):
    _, rec = small
    sources, why = source_views(rec, DenseConfig())
    assert not why and set(sources) == set(rec.images)
    for iid, srcs in sources.items():
        steps = {min((s - iid) % 16, (iid - s) % 16) for s in srcs}
        assert steps <= {1, 2} and 1 in steps  # 22.5 and 45 degrees along the orbit; never the far side


def test_the_plane_sweep_gives_the_same_depths_however_many_threads_opencv_has(small):
    """With ``cv2.warpPerspective`` the source images were warped slightly differently with the
    number of threads OpenCV split them over: with 3 threads instead of 1, one pixel of images 2
    and 3 took another depth (and under load, a depth map of a run could differ from a rerun's)."""
    scene, rec = small
    cfg = DenseConfig()
    sources, _ = source_views(rec, cfg)
    grey = {i: np.asarray(cv2.cvtColor(scene.render(i)[0], cv2.COLOR_RGB2GRAY), np.float32) / np.float32(255) for i in rec.images}
    before = cv2.getNumThreads()
    maps = {}
    try:
        for threads in (1, 3):
            cv2.setNumThreads(threads)
            maps[threads] = [plane_sweep(rec, i, sources[i], grey, depth_range(rec, i), cfg).depth for i in (2, 3)]
    finally:
        cv2.setNumThreads(before)
    assert all(np.array_equal(a, b) for a, b in zip(maps[1], maps[3], strict=True))
    assert all((d > 0).mean() > 0.5 for d in maps[1])


@pytest.mark.slow
def test_plane_sweep_on_true_cameras_reaches_the_true_surface(small, small_images):
    """Measured at 256x192: 135k points, their median distance to the surface 0.43% of the object's
    size near the object (93% within 2%), 0.86% over the whole scene (at 512x384: 0.21% and 0.43%;
    docs/BENCHMARKS.md)."""
    scene, rec = small
    result = dense_cloud(rec, small_images[0], DenseConfig(method="planesweep", threads=2), progress=False)
    cloud = result.cloud
    size = scene.object_size
    xyz = np.asarray(cloud.xyz, np.float64)
    near = np.linalg.norm(xyz[:, :2], axis=1) < 0.9
    d = scene.surface_distance(xyz)
    assert len(cloud) > 80_000 and near.sum() > 20_000
    assert np.median(d[near]) < 0.01 * size and np.mean(d[near] < 0.02 * size) > 0.8
    assert np.median(d) < 0.02 * size  # the wall and the floor too, seen obliquely and from afar
    assert cloud.views is not None and cloud.views.min() >= 2  # min_views other views agree with every point
    assert cloud.confidence is not None and cloud.confidence.min() >= 0.5  # min_score
    assert cloud.normals is not None and np.allclose(np.linalg.norm(cloud.normals, axis=1), 1.0, atol=1e-3)
    assert result.counts["depth_maps"] == 16 and not result.dropped
    assert all(0.3 < s["valid"] <= 1 and 0.2 < s["agreement"] <= 1 for s in result.images.values())


@pytest.mark.slow
def test_masks_restrict_the_depth_maps(small, small_images):
    _, rec = small
    folder, masks = small_images
    result = dense_cloud(rec, folder, DenseConfig(method="planesweep", threads=2), masks=masks, progress=False)
    near = np.linalg.norm(np.asarray(result.cloud.xyz)[:, :2], axis=1) < 0.9
    assert near.mean() > 0.97 and len(result.cloud) > 10_000
    for name, dm in result.depths.items():
        iid = next(i for i, im in rec.images.items() if im.name == name)
        assert not (dm.depth[~masks[iid]] > 0).any()


def test_fusion_keeps_what_views_agree_on_and_drops_a_wrong_view(small):
    """The true depth maps fuse onto the surface; one view's depths made 5% too deep find no
    other view that agrees (but for 0.35% of its pixels, where a surface meets the line of sight at a
    grazing angle), and the cloud stays on the surface."""
    scene, rec = small
    images = {iid: scene.render(iid)[0] for iid in rec.images}
    depths = {iid: DepthMap(scene.render(iid)[1], np.ones((SMALL.height, SMALL.width), np.float32)) for iid in rec.images}
    depths[5] = DepthMap(depths[5].depth * 1.05, depths[5].score)
    sources, _ = source_views(rec, DenseConfig())
    neighbours = {i: [j for j in rec.images if j != i and (j in sources[i] or i in sources[j])] for i in rec.images}
    cloud, agreement = fuse(rec, depths, neighbours, images, DenseConfig())
    d = scene.surface_distance(np.asarray(cloud.xyz, np.float64))
    assert np.percentile(d, 99) < 0.002 * scene.object_size
    assert agreement[5] < 0.01 and min(a for i, a in agreement.items() if i != 5) > 0.5  # measured 0.35%
    # Each surface point enters once, not once per view: fewer points than the views' pixels with a depth.
    assert len(cloud) < 0.5 * sum((dm.depth > 0).sum() for dm in depths.values())
    # The agreements run on threads a few images ahead of the ordered claiming: the same cloud
    # (3 threads: batches of 6 of the 16 images, the last one short).
    threaded, _ = fuse(rec, depths, neighbours, images, DenseConfig(threads=3))
    for a, b in zip(cloud.__dict__.values(), threaded.__dict__.values(), strict=True):
        np.testing.assert_array_equal(a, b)


def test_memory_estimate_refuses_before_starting(small, small_images):
    _, rec = small
    with pytest.raises(WildsplatError, match=r"would need about \d+\.\d GB"):
        dense_cloud(rec, small_images[0], DenseConfig(max_memory_gb=0.001), progress=False)


@pytest.mark.slow
def test_dense_command_and_the_fallback_to_the_sparse_points(small, small_images, tmp_path, capsys, caplog):
    """``wildsplat dense`` on an exported run writes depth maps, the cloud and the report; a dense
    stage that fuses too few points says so and leaves the sparse points as the splats' start."""
    _, rec = small
    run_dir = tmp_path / "run"
    with open_run(run_dir) as run, run.writing(run.images, run.sparse):
        shutil.copytree(small_images[0], run.images)
        write_model(rec, run.sparse)
    assert main(["dense", str(run_dir), "--method", "planesweep", "--planes", "64", "--quiet"]) == 0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["dense"]["counts"]["depth_maps"] == 16 and summary["dense"]["source"] == "multi-view stereo (planesweep)"
    assert len(read_cloud(run_dir / "points3D.ply")) == summary["dense"]["counts"]["dense_points"] > 10_000
    assert len(list((run_dir / "dense" / "depth").glob("*.png"))) == 16
    assert "Depth map of" in (run_dir / "report.html").read_text()
    capsys.readouterr()
    # Too few points: the stage fails softly, the splats' start is the sparse cloud again, the reason recorded.
    with open_run(run_dir, existing=True) as run:
        assert stage_dense(run, rec, DenseConfig(method="planesweep", planes=64, min_points=10**7), progress=False) is None
        summary = run.summary()
    assert "fewer than the 10000000 the splats need" in summary["dense"]["failed"]
    assert len(read_cloud(run_dir / "points3D.ply")) == len(rec.points3D) and not (run_dir / "dense").exists()
    # The failed stage is finished too: a rerun with the same settings reuses it and says why it failed.
    with open_run(run_dir, existing=True) as run, caplog.at_level("INFO", logger="wildsplat"):
        assert stage_dense(run, rec, DenseConfig(method="planesweep", planes=64, min_points=10**7), progress=False) is None
    assert "dense: reusing the finished stage (it failed: multi-view stereo fused" in caplog.text
    assert main(["dense", str(tmp_path / "nothing")]) == 2
    assert capsys.readouterr().err.count("\n") == 1


@pytest.mark.slow
def test_sgbm_depth_maps_and_the_plane_sweep_for_what_they_miss(small, small_images, caplog):
    """The default: rectified-pair SGBM through the same fusion; at 256x192 seven images find no
    pair with enough verified matches and take the plane sweep (measured: 74k points, median
    0.32% of the object's size near it with SGBM alone; 131k points, 0.39% with the plane sweep's
    seven)."""
    scene, rec = small
    with caplog.at_level("INFO", logger="wildsplat"):
        result = dense_cloud(rec, small_images[0], DenseConfig(threads=2), progress=False)
    assert "image(s) that no pair matched take the plane sweep" in caplog.text
    assert result.counts["depth_maps"] == 16 and not result.dropped
    xyz = np.asarray(result.cloud.xyz, np.float64)
    near = np.linalg.norm(xyz[:, :2], axis=1) < 0.9
    d = scene.surface_distance(xyz[near])
    assert len(result.cloud) > 80_000 and np.median(d) < 0.01 * scene.object_size
