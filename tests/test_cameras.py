"""The camera stage's contract: which methods auto tries in which order, what it keeps, and what a
run that no model passes leaves behind."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest

from wildsplat import cameras
from wildsplat.cameras import CamerasConfig, candidates
from wildsplat.cli import main
from wildsplat.geometry import rotation_about_axis
from wildsplat.io.colmap import read_model
from wildsplat.posecheck import PairMatches, PoseCheck
from wildsplat.reconstruction import Image
from wildsplat.sfm.colmap import SolverResult


def test_auto_tries_the_cheap_methods_first_and_the_masks_after_the_whole_photos():
    cfg = CamerasConfig()
    assert candidates("auto", cfg, masks=False) == [("own", False), ("colmap-global", False), ("pointmap", False)]
    assert candidates("auto", cfg, masks=True) == [
        ("own", False),
        ("own", True),
        ("colmap-global", False),
        ("colmap-global", True),
        ("pointmap", False),
    ]
    assert candidates("colmap", CamerasConfig(mask_features="always"), masks=True) == [("colmap", True)]
    assert candidates("own", CamerasConfig(mask_features="never"), masks=True) == [("own", False)]


@pytest.fixture
def fake_solvers(monkeypatch, scene):
    """Every method returns the true cameras, and the pose check passes only the methods in ``passing``."""
    tried: list[str] = []
    passing: set[str] = set()
    contradicted: list[str] = []

    def solve(method, image_dir, names, cfg, prior, progress, photos=None):
        tried.append(method + (" masked" if prior.masks else ""))
        return SolverResult(scene.reconstruction, [])

    def check(rec, photos, cfg):
        ok = tried[-1] in passing
        return PoseCheck(
            ok, "forced pass" if ok else "forced failure", {"disagreeing_fraction": 0.0 if ok else 0.5}, contradicted
        )

    monkeypatch.setattr(cameras, "solve", solve)
    monkeypatch.setattr(cameras, "match_photos", lambda *a, **k: PairMatches([], [], {}))
    monkeypatch.setattr(cameras, "check_poses", check)
    return tried, passing, contradicted


def test_auto_keeps_the_first_model_that_passes(scene_dir, tmp_path, fake_solvers):
    tried, passing, _ = fake_solvers
    passing.add("colmap-global")
    out = tmp_path / "run"
    assert main(["run", str(scene_dir / "images"), "-o", str(out), "--until", "cameras", "--quiet"]) == 0
    assert tried == ["own", "colmap-global"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cameras"]["method"] == "colmap-global"
    assert [t["method"] for t in summary["cameras"]["tried"]] == ["own", "colmap-global"]
    assert "other tries: own: 10 images" in summary["cameras"]["why"] and "forced failure" in summary["cameras"]["why"]


def test_no_passing_model_stops_the_run_and_keeps_the_best_one(scene_dir, tmp_path, fake_solvers, capsys):
    tried, _, _ = fake_solvers
    out = tmp_path / "run"
    assert main(["run", str(scene_dir / "images"), "-o", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("wildsplat: error: no model passed the pose check: own: 10 images")
    assert "cameras-failed-check" in err[0] and tried == ["own", "colmap-global", "pointmap"]
    assert (out / "cameras-failed-check" / "images.bin").exists()  # kept, although the command made the folder
    assert not (out / "cameras").exists() and not (out / "splats").exists()
    assert main(["run", str(scene_dir / "images"), "-o", str(out), "--quiet", "--until", "cameras"]) == 2  # not marked done


def test_models_the_check_cannot_judge_give_the_one_with_the_most_images(scene, scene_dir, tmp_path, fake_solvers, monkeypatch):
    """Sparse views (measured on 3-5 evenly spaced views of dtu24, fox and sceaux): under 3 photo
    pairs with 40 inliers, so no model is judged either way; models of two methods that agree vouch
    for each other's images, and auto keeps the one with the most images vouched for (9 of
    COLMAP global's 10, where our SfM's 9 agree), without trying the pointmap pipeline."""
    tried, _, _ = fake_solvers
    registered = {"own": 9, "colmap-global": 10, "pointmap": 8}

    def solve(method, image_dir, names, cfg, prior, progress, photos=None):
        tried.append(method)
        left_out = names[registered[method] :]
        return SolverResult(scene.reconstruction.without_images(left_out), left_out)

    few = PoseCheck(False, "only 2 image pairs have 40 essential-matrix inliers", {"pairs_checked": 2}, judged=False)
    monkeypatch.setattr(cameras, "solve", solve)
    monkeypatch.setattr(cameras, "check_poses", lambda rec, photos, cfg: few)
    out = tmp_path / "run"
    summary = _cameras_only(scene_dir, out)
    assert tried == ["own", "colmap-global"] and summary["cameras"]["method"] == "colmap-global"
    assert summary["cameras"]["unconfirmed_images"] == ["view_009.png"]
    assert summary["cameras"]["check"]["judged"] is False and summary["counts"]["images_registered"] == 10
    assert "could not be judged by the pose check" in summary["cameras"]["why"]
    assert "9 of its images are vouched for by another method's model (own: agrees on 9 of 9 shared" in summary["cameras"]["why"]
    assert any("could not judge the colmap-global model" in h for h in summary["hints"])
    assert (out / "cameras" / "images.bin").exists() and not (out / "cameras-failed-check").exists()


@pytest.mark.slow
def test_a_pass_on_too_few_pairs_needs_another_method_to_agree(scene, scene_dir, tmp_path, fake_solvers, monkeypatch):
    """Sparse views (measured on 5 fox views: our SfM's 4 images once passed on 3 pairs, 41 degrees
    off): a pass that is not conclusive counts an image only where another method's model agrees.
    Our SfM's model has two views turned by 30 degrees; COLMAP global's and the pointmap's are right."""
    tried, _, _ = fake_solvers
    truth = scene.reconstruction
    wrong = copy.deepcopy(truth)
    for iid in sorted(truth.images)[2:4]:
        im = truth.images[iid]
        R = rotation_about_axis(np.array([0.0, 1.0, 0.0]), math.radians(30)) @ im.R
        wrong.images[iid] = Image.from_Rt(im.id, im.name, im.camera_id, R, im.tvec)
    models = {"own": wrong, "colmap-global": truth, "pointmap": truth}

    def solve(method, image_dir, names, cfg, prior, progress, photos=None):
        tried.append(method)
        return SolverResult(models[method], [])

    thin = PoseCheck(True, "100.0% of 3 image pairs agree (not conclusive)", {"disagreeing_fraction": 0.0}, conclusive=False)
    monkeypatch.setattr(cameras, "solve", solve)
    monkeypatch.setattr(cameras, "check_poses", lambda rec, photos, cfg: thin)
    summary = _cameras_only(scene_dir, tmp_path / "run")
    # Own and COLMAP global vouch for 8 images each, disputing 2: the pointmap settles it.
    assert tried == ["own", "colmap-global", "pointmap"] and summary["cameras"]["method"] == "colmap-global"
    own, colmap_global, _ = summary["cameras"]["tried"]
    # No photo matches here to settle the 2 views they disagree on: both lose them.
    assert own["agreement"][0]["images_agreeing"] == 8 and len(own["agreement"][0]["disagreeing_lost"]) == 2
    assert [a["images_agreeing"] for a in colmap_global["agreement"]] == [8, 10]
    assert "10 of its images are vouched for by another method's model" in summary["cameras"]["why"]
    assert summary["hints"] == []
    # A right model of our SfM: COLMAP global agrees on every image, and the pointmap is not run.
    models["own"] = truth
    tried.clear()
    assert _cameras_only(scene_dir, tmp_path / "again")["cameras"]["method"] == "own"
    assert tried == ["own", "colmap-global"]
    # No other model: ours is kept, and said to be unconfirmed.
    models["colmap-global"] = models["pointmap"] = truth.without_images([im.name for im in truth.images.values()][1:])
    alone = _cameras_only(scene_dir, tmp_path / "alone")
    assert alone["cameras"]["method"] == "own" and "its cameras are unconfirmed" in alone["cameras"]["why"]
    assert any("unconfirmed" in h for h in alone["hints"])


def _cameras_only(scene_dir, out):
    """``wildsplat run --until cameras`` on the synthetic scene; its summary."""
    assert main(["run", str(scene_dir / "images"), "-o", str(out), "--until", "cameras", "--quiet"]) == 0
    return json.loads((out / "summary.json").read_text())


def test_a_passing_model_loses_the_images_the_check_contradicts(scene_dir, tmp_path, fake_solvers):
    tried, passing, contradicted = fake_solvers
    passing.add("own")
    contradicted += ["view_002.png", "view_007.png"]
    out = tmp_path / "run"
    assert main(["run", str(scene_dir / "images"), "-o", str(out), "--until", "cameras", "--quiet"]) == 0
    assert tried == ["own"]  # 8 of 10 images left: auto's 80% are still there
    kept = read_model(out / "cameras")
    kept.validate()
    assert sorted(im.name for im in kept.images.values()) == [f"view_{i:03d}.png" for i in range(10) if i not in (2, 7)]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["unregistered"] == contradicted and summary["cameras"]["tried"][0]["registered"] == 8


def test_auto_masks_mask_a_turntable_by_its_motion_and_solve_again_inside(scene_dir, tmp_path, fake_solvers, monkeypatch):
    """The whole photos' model holds two rigid motions: auto stops trying other methods on the
    whole photos, masks the object by its motion into input_masks/ and solves inside them."""
    from wildsplat import pipeline_cameras

    tried, _, _ = fake_solvers

    def check(rec, photos, cfg):
        if tried[-1].endswith("masked"):
            return PoseCheck(True, "forced pass", {"disagreeing_fraction": 0.0})
        return PoseCheck(False, "8.0% of 465 image pairs hold a second rigid motion", {}, two_motions=True)

    monkeypatch.setattr(cameras, "check_poses", check)
    drawn: list[int] = []

    def motion(photos, sizes, cfg):
        drawn.append(len(sizes))
        return {f"view_{i:03d}.png": np.ones((h, w), bool) for i, (w, h) in enumerate(sizes)}

    monkeypatch.setattr(pipeline_cameras, "motion_masks", motion)
    out = tmp_path / "run"
    args = ["run", str(scene_dir / "images"), "-o", str(out), "--until", "cameras", "--masks", "auto", "--quiet"]
    assert main(args) == 0
    assert tried == ["own", "own masked"] and drawn == [10]  # not COLMAP on the whole photos first
    assert len(list((out / "input_masks").iterdir())) == 10
    summary = json.loads((out / "summary.json").read_text())
    assert summary["masks"]["source"].startswith("auto: turntable") and summary["cameras"]["method"] == "own"
    assert "report/motion_masks.png" in (out / "report.md").read_text()
    assert main(args) == 0 and tried == ["own", "own masked"]  # reused
    # Without --masks auto the same capture gets no masks: its check fails, as before.
    assert main(["run", str(scene_dir / "images"), "-o", str(tmp_path / "plain"), "--until", "cameras", "--quiet"]) == 2
    assert not (tmp_path / "plain" / "input_masks").exists()
