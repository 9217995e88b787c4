"""Our SfM's and the dense stage's per-image and per-pair jobs on Ray give what the local threads
give, bit for bit, also when a worker dies mid-task; the executor's faults are one-line errors."""

from __future__ import annotations

import json
import logging
import os
import sys
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from wildsplat.cli import _workers, main
from wildsplat.dense import DenseConfig, dense_cloud
from wildsplat.errors import WildsplatError
from wildsplat.executor import Executor, ExecutorConfig
from wildsplat.io.reference import read_reference, sorted_image_names
from wildsplat.metrics import pose_metrics
from wildsplat.sfm.features import (
    FeatureConfig,
    Features,
    MatchConfig,
    _features_job,
    extract_features,
    match_pairs,
    pair_chunks,
    select_pairs,
)
from wildsplat.sfm.own import OwnSfmConfig, run_own
from wildsplat.sfm.verify import TwoView, verify_pairs
from wildsplat.synthetic import SceneConfig, SyntheticScene

ray = pytest.importorskip("ray", reason="Ray is not installed (the [distributed] extra)")


@pytest.fixture(scope="module")
def cluster() -> Iterator[Executor]:
    """A local Ray cluster of two CPUs for this module; shut down after it so that no other test
    finds one."""
    executor = Executor(ExecutorConfig(kind="ray"), workers=2)
    yield executor
    ray.shutdown()


def _jobs(
    images: Path, executor: Executor
) -> tuple[list[Features], dict[tuple[int, int], np.ndarray], dict[tuple[int, int], TwoView]]:
    names = sorted_image_names(images)
    features = extract_features(images, names, FeatureConfig(kind="sift"), progress=False, executor=executor)
    matches = match_pairs(features, select_pairs(features, MatchConfig()), progress=False, executor=executor)
    return features, matches, verify_pairs(features, matches, executor=executor)


def _same_features(a: list[Features], b: list[Features]) -> bool:
    return all(
        np.array_equal(x.keypoints, y.keypoints) and np.array_equal(x.descriptors, y.descriptors)
        for x, y in zip(a, b, strict=True)
    )


@pytest.mark.slow
def test_features_matches_and_geometries_on_ray_are_those_of_one_and_of_two_threads(scene_dir: Path, cluster: Executor) -> None:
    one = _jobs(scene_dir / "images", Executor(workers=1))
    two = _jobs(scene_dir / "images", Executor(workers=2))
    on_ray = _jobs(scene_dir / "images", cluster)
    assert len(one[2]) >= 30  # ten views: most of the 45 pairs overlap
    for other in (two, on_ray):
        assert _same_features(one[0], other[0])
        assert list(other[1]) == list(one[1]) and all(np.array_equal(other[1][p], one[1][p]) for p in one[1])
        assert list(other[2]) == list(one[2])
        assert all(
            np.array_equal(other[2][p].F, g.F) and np.array_equal(other[2][p].matches, g.matches) for p, g in one[2].items()
        )


@pytest.mark.slow
def test_our_sfm_on_ray_registers_the_same_images_at_the_same_poses(scene_dir: Path, cluster: Executor) -> None:
    names = sorted_image_names(scene_dir / "images")
    sift = OwnSfmConfig(features=FeatureConfig(kind="sift"), num_threads=2)
    local = run_own(scene_dir / "images", names, sift, progress=False).reconstruction
    on_ray = run_own(
        scene_dir / "images", names, replace(sift, executor=ExecutorConfig(kind="ray")), progress=False
    ).reconstruction
    registered = sorted(im.name for im in local.images.values())
    assert sorted(im.name for im in on_ray.images.values()) == registered and len(registered) >= 6  # SIFT alone: 6 of 10
    by_name = {im.name: im for im in local.images.values()}
    for im in on_ray.images.values():
        assert np.array_equal(im.qvec, by_name[im.name].qvec) and np.array_equal(im.tvec, by_name[im.name].tvec)
    assert pose_metrics(on_ray, read_reference(scene_dir / "transforms.json")).ate_rmse_pct < 0.5


@pytest.mark.slow
def test_the_cli_runs_our_sfm_on_ray_and_a_rerun_on_threads_reuses_its_cameras(
    scene_dir: Path, tmp_path: Path, cluster: Executor, caplog: pytest.LogCaptureFixture
) -> None:
    out = tmp_path / "run"
    args = ["sfm", str(scene_dir / "images"), "-o", str(out), "--features", "sift", "--workers", "2", "--quiet"]
    assert main([*args, "--executor", "ray"]) == 0
    registered = json.loads((out / "summary.json").read_text())["counts"]["images_registered"]
    assert registered >= 6  # SIFT alone: 6 of 10, as on threads
    with caplog.at_level(logging.INFO):
        assert main([*args, "--executor", "local"]) == 0
    assert "cameras: reusing" in caplog.text  # where the jobs ran is not part of the stage's settings


@pytest.mark.slow
def test_dense_stereo_on_ray_fuses_the_cloud_of_the_threads(tmp_path: Path, cluster: Executor) -> None:
    """Both kinds of depth map: at 256x192 the SGBM pairs leave seven of the 16 images to the
    plane sweep (tests/test_dense.py)."""
    scene = SyntheticScene(SceneConfig(num_views=16, width=256, height=192, focal=210.0))
    rec = scene.sparse_model(per_view=200)
    for iid, im in rec.images.items():
        cv2.imwrite(str(tmp_path / im.name), cv2.cvtColor(scene.render(iid)[0], cv2.COLOR_RGB2BGR))
    local = dense_cloud(rec, tmp_path, DenseConfig(threads=2), progress=False)
    ray_jobs = ExecutorConfig(kind="ray")
    on_ray = DenseConfig(threads=2, executor=ray_jobs, stereo=replace(DenseConfig().stereo, threads=2, executor=ray_jobs))
    remote = dense_cloud(rec, tmp_path, on_ray, progress=False)
    assert local.counts == remote.counts and local.counts["depth_maps"] == 16 and local.counts["dense_points"] > 80_000
    assert all(np.array_equal(local.depths[n].depth, remote.depths[n].depth) for n in local.depths)
    assert np.array_equal(local.cloud.xyz, remote.cloud.xyz) and np.array_equal(local.cloud.rgb, remote.cloud.rgb)


@pytest.mark.slow
def test_a_job_whose_worker_died_runs_again_with_the_same_result(scene_dir: Path, tmp_path: Path, cluster: Executor) -> None:
    images = scene_dir / "images"
    names = sorted_image_names(images)[:4]
    jobs = [(images, name, "sift", FeatureConfig(), None, None) for name in names]

    def dies_once(markers: Path, *job: object) -> Features:
        """``_features_job``, but the first time for an image its worker process exits mid-task
        (a closure, so that Ray's workers receive it whole: they cannot import a test module)."""
        marker = markers / str(job[1])
        if not marker.exists():
            marker.touch()
            os._exit(1)
        return _features_job(*job)  # type: ignore[arg-type]

    survived = cluster.map(dies_once, [(tmp_path, *job) for job in jobs])
    assert sorted(p.name for p in tmp_path.iterdir()) == names  # every worker that ran one died once
    assert _same_features(survived, extract_features(images, names, FeatureConfig(kind="sift"), progress=False))


@pytest.mark.slow
def test_a_jobs_own_error_reaches_the_caller_as_it_would_from_a_thread(tmp_path: Path, cluster: Executor) -> None:
    (tmp_path / "a.png").write_bytes(b"not an image")
    with pytest.raises(WildsplatError, match="cannot read image"):
        extract_features(tmp_path, ["a.png"], progress=False, executor=cluster)


def test_pair_chunks_hold_every_pair_once_and_touch_few_images() -> None:
    pairs = [(i, j) for i in range(50) for j in range(i + 1, 50)]
    chunks = pair_chunks(pairs)
    assert sorted(p for c in chunks for p in c) == pairs
    assert len(chunks) == 28  # 7 blocks of 8 images (the last of 2): 7 * 8 / 2 block pairs
    assert max(len({k for p in c for k in p}) for c in chunks) == 16


def test_an_unreachable_ray_address_is_one_line(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code = main(
        ["sfm", str(tmp_path), "-o", str(tmp_path / "out"), "--executor", "ray", "--ray-address", "127.0.0.1:9", "--quiet"]
    )
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("wildsplat: error: cannot reach the Ray cluster at 127.0.0.1:9") and "\n" not in err
    assert not (tmp_path / "out").exists()


def test_ray_options_need_ray(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # an import of ray fails as where it is not installed
    needs = r"--executor ray needs Ray, which is not installed: pip install -e '\.\[distributed\]'"
    with pytest.raises(WildsplatError, match=needs):
        Executor(ExecutorConfig(kind="ray"))
    assert main(["sfm", str(tmp_path), "-o", str(tmp_path / "out"), "--executor", "ray", "--quiet"]) == 2
    assert "needs Ray, which is not installed" in capsys.readouterr().err
    with pytest.raises(WildsplatError, match="--ray-address needs --executor ray"):
        ExecutorConfig(address="127.0.0.1:6379")
    with pytest.raises(WildsplatError, match="--ray-address must be HOST:PORT"):
        ExecutorConfig(kind="ray", address="nowhere")


def test_more_workers_than_cores_are_clamped_with_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    cores = os.cpu_count() or 1
    with caplog.at_level(logging.WARNING, logger="wildsplat"):
        assert _workers(cores + 3) == cores and _workers(-1) == -1 and _workers(1) == 1
    assert f"--workers {cores + 3} is more than this machine's {cores} cores" in caplog.text
    with pytest.raises(WildsplatError, match="--workers must be -1"):
        _workers(0)


def test_workers_set_the_threads_of_every_stage_of_the_camera_methods() -> None:
    """``--workers 1`` reaches our SfM, COLMAP, the pose check, the stereo pointmaps and their
    alignment (the alignment's PyTorch threads once took every core whatever --workers said)."""
    from wildsplat.cli import CameraFlags, _run_config
    from wildsplat.pointmap import AlignConfig
    from wildsplat.pointmap.pipeline import PointmapConfig

    cfg = _run_config("pointmap", CameraFlags(workers=1)).cameras
    assert cfg.own.num_threads == cfg.colmap.num_threads == cfg.check.threads == 1
    assert cfg.pointmap.stereo.threads == cfg.pointmap.align.threads == 1
    given = PointmapConfig(focal=300.0, align=AlignConfig(iterations=7))  # the pointmap and hybrid commands' own
    pm = _run_config("pointmap", CameraFlags(workers=1), pointmap=given).cameras.pointmap
    assert pm.stereo.threads == pm.align.threads == 1 and pm.align.iterations == 7 and pm.focal == 300.0
