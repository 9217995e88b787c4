"""The reference-free pose check: right models pass, wrong ones fail, whatever their reprojection error."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from conftest import dataset

from wildsplat.cameras import CamerasConfig, Prior, solve
from wildsplat.geometry import rotation_about_axis
from wildsplat.ingest import IngestConfig, ingest
from wildsplat.io.reference import read_reference
from wildsplat.metrics import pose_metrics
from wildsplat.posecheck import check_poses, match_photos
from wildsplat.reconstruction import Image
from wildsplat.sfm.colmap import ColmapConfig
from wildsplat.sfm.incremental import OwnSfmConfig
from wildsplat.synthetic import SceneConfig, write_scene


@pytest.fixture(scope="module")
def orbit(tmp_path_factory):
    """The demo's 16 views (at 10 views, 36 degrees apart, too few pairs match to check every image)."""
    out = tmp_path_factory.mktemp("orbit16") / "scene"
    scene = write_scene(out, SceneConfig(num_views=16), progress=False)
    names = sorted(im.name for im in scene.reconstruction.images.values())
    return scene.reconstruction, match_photos(out / "images", names, progress=False)


def test_the_true_cameras_pass_and_a_few_turned_by_20_degrees_fail(orbit):
    truth, synthetic_photos = orbit
    good = check_poses(truth, synthetic_photos)
    assert good.passed, good.reason
    assert good.figures["disagreeing_fraction"] == 0.0 and good.figures["images_unchecked"] == 0
    wrong = copy.deepcopy(truth)
    turned = sorted(wrong.images)[3::8]  # views 3 and 11
    for iid in turned:
        im = wrong.images[iid]
        R = rotation_about_axis(np.array([0.0, 1.0, 0.0]), math.radians(20)) @ im.R
        wrong.images[iid] = Image.from_Rt(im.id, im.name, im.camera_id, R, im.tvec)
    bad = check_poses(wrong, synthetic_photos)
    assert not bad.passed
    assert bad.figures["disagreeing_fraction"] > 0.1
    assert {wrong.images[i].name for i in turned} <= set(bad.contradicted)


def _solved(name: str, images: str, method: str, tmp_path):
    work = tmp_path / name
    result = ingest(dataset(name) / images, work, IngestConfig(), progress=False)
    names = [i.name for i in result.images]
    cfg = CamerasConfig(own=OwnSfmConfig(num_threads=2), colmap=ColmapConfig(num_threads=2))
    solved = solve(method, work, names, cfg, Prior(result.focal_prior(), size=result.images[0].size), progress=False)  # type: ignore[arg-type]
    return work, names, solved.reconstruction


def test_fox_colmap_global_models_are_judged_right_and_ours_passes(tmp_path):
    """COLMAP's global mapper on fox is a coin flip: of the runs measured, some posed all 50 frames
    at 0.15% ATE, others at 25-36% of the trajectory diameter with a reprojection error of 0.5 px.
    Every model it gives must be judged by what it is, and the wrong ones must show up."""
    work, names, ours = _solved("fox", "images", "own", tmp_path)
    ref = read_reference(dataset("fox") / "transforms.json")
    photos = match_photos(work, names, progress=False)
    good = check_poses(ours, photos)
    assert good.passed, good.reason  # measured: 0.35% of 566 pairs disagree
    wrong = 0
    for k in range(4):
        _, _, theirs = _solved("fox", "images", "colmap-global", tmp_path / f"global{k}")
        ate = pose_metrics(theirs, ref).ate_rmse_pct
        verdict = check_poses(theirs, photos)
        assert verdict.passed == (ate < 5.0), (ate, verdict.reason)  # measured: 20% of the pairs disagree at 35% ATE
        wrong += ate >= 5.0
        if wrong:
            return
    pytest.skip("COLMAP's global mapper got fox right in all 4 runs: no wrong model to reject this time")


@pytest.mark.parametrize(("name", "images"), [("sceaux", "images"), ("dtu24", "image")])
def test_our_models_pass(name, images, tmp_path):
    work, names, ours = _solved(name, images, "own", tmp_path)
    verdict = check_poses(ours, match_photos(work, names, progress=False))
    assert verdict.passed, verdict.reason
    assert verdict.figures["disagreeing_fraction"] < 0.02  # measured: 0% on both
