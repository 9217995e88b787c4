import json
import logging
import shutil

import cv2
import numpy as np
import pycolmap
import pytest
from optional import open3d_or_skip

from wildsplat.cli import main
from wildsplat.io.colmap import read_model, write_model
from wildsplat.io.ply import read_cloud


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "run"
    assert main(["demo", "-o", str(out), "--quiet"]) == 0
    return out


@pytest.mark.slow
def test_demo_writes_a_usable_run_folder_and_report(demo_run):
    summary = json.loads((demo_run / "summary.json").read_text())
    html = (demo_run / "report.html").read_text()
    poses = summary["metrics"]["poses"]
    assert poses["num_matched"] == 16
    assert poses["ate_rmse_pct"] < 1.0  # measured 0.05%
    assert poses["rot_error_mean_deg"] < 0.5
    assert summary["counts"]["images_registered"] == 16 and summary["counts"]["sparse_points"] > 100
    assert summary["metrics"]["reprojection"]["mean"] < 1.0
    assert {"ingest", "cameras.features", "cameras.matching", "cameras.mapping", "export"} <= set(summary["timings"])
    # The whole chain: auto keeps our SfM (it passes the pose check), a dense cloud, cleaned, trained.
    cameras = summary["cameras"]
    assert cameras["method"] == "own" and [t["method"] for t in cameras["tried"]] == ["own"]
    assert cameras["check"]["passed"] and cameras["check"]["disagreeing_fraction"] == 0.0
    assert cameras["check"]["images_unchecked"] == 0  # the whole photos: every view is in a checked pair
    # Multi-view stereo inside the object masks: measured 100k points from 2.4k sparse ones, every image's depth map kept.
    dense = summary["dense"]
    assert dense["counts"]["dense_points"] > 30 * summary["counts"]["sparse_points"]
    assert dense["counts"]["depth_maps"] == 16 and not dense["dropped_images"] and dense["failed"] is None
    assert all(0.05 < i["valid"] < 0.5 and i["agreement"] > 0.3 for i in dense["images"].values())  # masked: ~14%, 45-77%
    assert len(list((demo_run / "dense" / "depth").glob("*.npy"))) == 16 and "Depth map of view_000.png" in html
    assert summary["clean"]["counts"]["raw"] == summary["dense"]["counts"]["dense_points"]
    test = summary["train"]["test"]
    assert test["held_out"] and test["psnr"] >= 25.0  # measured 37.1 dB on the masked held-out views
    assert (demo_run / "splats" / "point_cloud.ply").exists()
    assert "pycolmap" in summary["versions"]
    assert "ATE RMSE" in html and "data:image/png;base64" in html
    assert "% of the trajectory diameter" in (demo_run / "report.md").read_text()
    # The inputs, each marked registered; the training curves, every 10 iterations, the loss falling.
    assert "What went in: 16 images, 16 registered" in html and html.count("border:3px solid #2a2") == 16
    curve = summary["train"]["curve"]
    assert [c[0] for c in curve] == list(range(10, 501, 10)) and curve[-1][1] < 0.8 * curve[0][1]
    assert "report/training.png" in (demo_run / "report.md").read_text()
    model = pycolmap.Reconstruction(str(demo_run / "sparse" / "0"))
    assert model.num_reg_images() == 16
    assert all(c.model.name == "PINHOLE" for c in model.cameras.values())
    meta = json.loads((demo_run / "transforms.json").read_text())
    assert meta["ply_file_path"] == "points3D.ply" and len(meta["frames"]) == 16
    assert meta["frames"][0]["mask_path"].startswith("masks/")
    assert len(list((demo_run / "masks").iterdir())) == 16
    assert sorted(p.name for p in (demo_run / "images").iterdir()) == [f"view_{i:03d}.png" for i in range(16)]


def test_rerun_reuses_finished_stages(demo_run, caplog):
    before = (demo_run / "cameras" / "images.bin").stat().st_mtime_ns
    with caplog.at_level(logging.INFO):
        assert main(["demo", "-o", str(demo_run), "--quiet"]) == 0
    assert all(
        f"{stage}: reusing" in caplog.text for stage in ("ingest", "cameras", "masks", "export", "dense", "clean", "train")
    )
    assert "plan: ingest -> masks -> cameras (auto) -> export -> dense -> clean -> train (3dgs, 500 iterations" in caplog.text
    assert (demo_run / "cameras" / "images.bin").stat().st_mtime_ns == before
    # The demo ran on every core; on one it reuses every stage: thread counts are no stage's setting.
    caplog.clear()
    with caplog.at_level(logging.INFO):
        assert main(["demo", "-o", str(demo_run), "--quiet", "--workers", "1"]) == 0
    assert all(f"{stage}: reusing" in caplog.text for stage in ("cameras", "dense", "clean", "train")), caplog.text


@pytest.mark.slow
def test_a_changed_setting_redoes_its_stage_and_those_after_it_only(demo_run, caplog, capsys):
    splats = demo_run / "splats" / "point_cloud.ply"
    dense = (demo_run / "dense" / "points.ply").stat().st_mtime_ns
    trained = splats.stat().st_mtime_ns
    # A late setting: only the training runs again.
    with caplog.at_level(logging.INFO):
        assert main(["demo", "-o", str(demo_run), "--quiet", "--iterations", "40"]) == 0
    assert all(f"{stage}: reusing" in caplog.text for stage in ("ingest", "cameras", "export", "dense", "clean"))
    assert "train: reusing" not in caplog.text and splats.stat().st_mtime_ns > trained
    assert json.loads((demo_run / "summary.json").read_text())["train"]["iterations"] == 40
    # An earlier one (the cleaning's threshold): cleaning and training run again, the dense cloud stays.
    assert main(["clean", str(demo_run), "--sor-std", "3.0"]) == 0
    caplog.clear()
    with caplog.at_level(logging.INFO):
        assert main(["demo", "-o", str(demo_run), "--quiet", "--iterations", "40"]) == 0
    assert "dense: reusing" in caplog.text and "clean: reusing" not in caplog.text and "train: reusing" not in caplog.text
    assert (demo_run / "dense" / "points.ply").stat().st_mtime_ns == dense
    capsys.readouterr()


def test_eval_json_and_table(demo_run, capsys):
    ref = demo_run / "scene" / "transforms.json"
    assert main(["eval", str(demo_run), "--reference", str(ref), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["poses"]["ate_rmse_pct"] < 1.0
    assert main(["eval", str(demo_run), "--reference", str(ref)]) == 0
    assert "ATE RMSE" in capsys.readouterr().out


def test_export_colmap_text(demo_run, tmp_path):
    out = tmp_path / "exported"
    assert main(["export", str(demo_run), "-o", str(out), "--colmap-text", "--quiet"]) == 0
    assert (out / "sparse" / "0" / "images.txt").exists() and (out / "sparse" / "0" / "images.bin").exists()
    a = read_model(out / "sparse" / "0")
    shutil.move(out / "sparse" / "0" / "images.bin", tmp_path / "images.bin")
    b = read_model(out / "sparse" / "0")  # now read from text
    for iid, im in a.images.items():
        assert np.array_equal(im.qvec, b.images[iid].qvec) and np.array_equal(im.keypoints, b.images[iid].keypoints)


def _one_line_error(capsys, argv, match):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    errors = [ln for ln in err if ln.startswith("wildsplat: error:")]
    assert len(errors) == 1 and match in errors[0], err
    assert not any("Traceback" in ln for ln in err)


def test_bad_input_gives_one_line_and_no_output(tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    _one_line_error(capsys, ["run", str(tmp_path / "missing"), "-o", str(out), "--quiet"], "does not exist")
    assert not out.exists()
    (tmp_path / "empty").mkdir()
    _one_line_error(capsys, ["run", str(tmp_path / "empty"), "-o", str(out), "--quiet"], "is empty")
    assert not out.exists()
    (tmp_path / "junk.txt").write_text("x")
    _one_line_error(capsys, ["run", str(tmp_path / "junk.txt"), "-o", str(out), "--quiet"], "neither a folder")
    assert not out.exists()
    _one_line_error(capsys, ["eval", str(tmp_path), "--reference", str(tmp_path / "r.json")], "no sparse/0")
    _one_line_error(capsys, ["hybrid"], "Missing from wildsplat hybrid")
    _one_line_error(capsys, ["triangulate", str(tmp_path), "--poses", str(tmp_path / "none"), "-o", str(out)], "do not exist")
    _one_line_error(capsys, ["hybrid", str(tmp_path), "-o", str(out), "--poses", str(tmp_path / "none")], "do not exist")
    _one_line_error(
        capsys,
        ["triangulate", str(tmp_path), "--poses", str(tmp_path), "-o", str(out), "--triangulator", "colmap", "--refine-poses"],
        "use triangulator 'own'",
    )
    assert not out.exists()
    monkeypatch.delenv("WILDSPLAT_DUST3R_CHECKPOINT", raising=False)
    _one_line_error(capsys, ["pointmap", str(tmp_path), "-o", str(out), "--source", "dust3r", "--quiet"], "needs its weights")
    _one_line_error(capsys, ["train", str(tmp_path), "--model", "2dgs"], "is not a wildsplat run folder")


@pytest.mark.parametrize(("engine", "message"), [("colmap", "registered none"), ("own", "no two of the 3 images overlap")])
def test_unrelated_images_register_nothing_and_leave_no_output(tmp_path, capsys, engine, message):
    rng = np.random.default_rng(0)
    src = tmp_path / "noise"
    src.mkdir()
    import cv2

    for i in range(3):
        cv2.imwrite(str(src / f"{i}.png"), (rng.random((200, 200, 3)) * 255).astype(np.uint8))
    out = tmp_path / "out"
    _one_line_error(capsys, ["sfm", str(src), "-o", str(out), "--quiet", "--method", engine], message)
    assert not out.exists()


@pytest.mark.slow
def test_clean_starts_from_the_dense_cloud_and_counts_stages(demo_run, capsys):
    from wildsplat.io.ply import read_cloud

    raw = len(read_cloud(demo_run / "dense" / "points.ply"))
    assert main(["clean", str(demo_run), "--sor-k", "8"]) == 0
    summary = json.loads((demo_run / "summary.json").read_text())
    counts = summary["clean"]["counts"]
    assert counts["raw"] == raw and counts["sor"] <= counts["mask"] <= raw
    assert len(read_cloud(demo_run / "points3D.ply")) == counts["sor"]
    assert len(read_cloud(demo_run / "dense" / "points.ply")) == raw  # the dense cloud stays as it was
    assert "Cleaning" in (demo_run / "report.md").read_text() and "trajectory.png" in (demo_run / "report.md").read_text()
    assert main(["clean", str(demo_run), "--sor-k", "8", "--masks", "none"]) == 0
    assert json.loads((demo_run / "summary.json").read_text())["clean"]["counts"]["raw"] == raw
    _one_line_error(capsys, ["clean", str(demo_run), "--masks", str(demo_run / "nope")], "does not exist")
    # Auto masks from the cameras and the dense cloud, in masks_auto/ and the report; measured IoU 0.95 with the true ones.
    assert main(["clean", str(demo_run), "--masks", "auto"]) == 0
    auto = json.loads((demo_run / "summary.json").read_text())["clean"]["auto_masks"]
    assert auto["skipped"] is None and auto["plane"] is False  # the masked dense cloud holds no floor
    ious = []
    for truth in sorted((demo_run / "masks").iterdir()):
        a = cv2.imread(str(demo_run / "masks_auto" / truth.name), cv2.IMREAD_GRAYSCALE) > 0
        b = cv2.imread(str(truth), cv2.IMREAD_GRAYSCALE) > 0
        ious.append((a & b).sum() / (a | b).sum())
    assert len(ious) == 16 and np.mean(ious) > 0.9, ious
    assert "report/auto_masks.png" in (demo_run / "report.md").read_text()
    # A user corrects masks_auto/ and cleans with it: read, not written.
    before = (demo_run / "masks_auto" / "view_000.png.png").read_bytes()
    assert main(["clean", str(demo_run), "--masks", str(demo_run / "masks_auto")]) == 0
    assert (demo_run / "masks_auto" / "view_000.png.png").read_bytes() == before
    # Cameras that do not converge (by the auto masks' own setting): cleaned without masks, the reason in the
    # summary and the report.
    assert main(["clean", str(demo_run), "--masks", "auto", "--sor-k", "12", "--auto-masks.min-spread-deg", "90"]) == 0
    summary = json.loads((demo_run / "summary.json").read_text())
    assert "not an object-centric capture (they see it from directions only" in summary["clean"]["auto_masks"]["skipped"]
    assert summary["parameters"]["clean"]["auto_masks"]["min_spread_deg"] == 90
    assert list(summary["clean"]["counts"]) == ["raw", "sor"] and not (demo_run / "masks_auto").exists()
    assert "cleaned without masks" in (demo_run / "report.md").read_text()
    # A new export writes the cameras' own cloud; cleaning still starts from the dense cloud.
    assert main(["export", str(demo_run), "--quiet"]) == 0
    assert len(read_cloud(demo_run / "points3D.ply")) == summary["counts"]["sparse_points"]
    assert main(["clean", str(demo_run)]) == 0
    assert json.loads((demo_run / "summary.json").read_text())["clean"]["counts"]["raw"] == raw


@pytest.mark.slow
def test_pointmap_cli_writes_a_run_and_reuses_it(scene_dir, tmp_path, caplog):
    """``wildsplat pointmap`` (stereo source) on four neighbouring synthetic views: cameras, the
    dense cloud cleaned, per-stage counts and times in summary.json, the stage reused on a rerun."""
    images = tmp_path / "images"
    images.mkdir()
    for k in range(4):
        shutil.copy(scene_dir / "images" / f"view_{k:03d}.png", images)
    out = tmp_path / "pm"
    args = [
        "pointmap",
        str(images),
        "-o",
        str(out),
        "--focal",
        "420",
        "--iterations",
        "100",
        "--quiet",
        "--reference",
        str(scene_dir / "transforms.json"),
    ]
    with caplog.at_level(logging.WARNING):
        assert main(args) == 0
    assert "chain without loops" in caplog.text  # views 0-2 and 1-3 are too far apart for stereo
    caplog.clear()
    summary = json.loads((out / "summary.json").read_text())
    counts = summary["counts"]
    assert counts["images_registered"] == 4 and counts["dense_points"] > 100_000
    assert 0 < counts["points_cleaned"] < counts["points_exported"] <= counts["dense_points"]
    assert summary["metrics"]["poses"]["ate_rmse_pct"] < 0.5
    assert summary["cameras"]["refine"]["reprojection_px_median"] < 0.5
    assert {"cameras.pointmaps.stereo", "cameras.refine", "cameras.align.optimise"} <= set(summary["timings"])
    assert len(read_model(out / "sparse" / "0").images) == 4
    with caplog.at_level(logging.INFO):
        assert main(args) == 0
    assert all(f"{stage}: reusing" in caplog.text for stage in ("ingest", "cameras", "export", "dense", "clean"))
    assert json.loads((out / "summary.json").read_text())["counts"]["points_cleaned"] == counts["points_cleaned"]


def _four_views(scene_dir, tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for k in range(4):
        shutil.copy(scene_dir / "images" / f"view_{k:03d}.png", images)
    return images


def test_triangulate_cli_gives_points_at_the_given_poses(scene, scene_dir, tmp_path):
    """``wildsplat triangulate``: a model of the full-size images (here twice the working size)
    poses four views; the run folder holds points on the scene at exactly those poses."""
    from wildsplat.reconstruction import Reconstruction

    images = _four_views(scene_dir, tmp_path)
    rec = scene.reconstruction
    cam = rec.cameras[1]
    model = tmp_path / "model"
    write_model(Reconstruction({1: cam.scaled(2.0, 2.0, 2 * cam.width, 2 * cam.height)}, dict(rec.images)), model)
    out = tmp_path / "tri"
    assert main(["triangulate", str(images), "--poses", str(model), "-o", str(out), "--features", "sift", "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cameras"]["method"] == "given" and summary["cameras"]["check"]["passed"]
    got = read_model(out / "cameras")
    assert len(got.images) == 4 and np.allclose(got.cameras[1].params, cam.params)
    for im in got.images.values():
        assert np.allclose(im.tvec, rec.image_by_name()[im.name].tvec)
    err = scene.surface_distance(got.points_xyz()) / scene.object_size
    assert len(got.points3D) > 300 and np.median(err) < 5e-3  # measured 591 points, median 0.17%
    assert len(read_model(out / "sparse" / "0").points3D) == len(got.points3D)
    # Poses are an input: a run folder never writes where they lie (here, its own model).
    assert main(["triangulate", str(images), "--poses", str(out), "-o", str(out), "--quiet"]) == 2
    assert main(["triangulate", str(images), "--poses", str(out / "cameras"), "-o", str(out), "--quiet"]) == 2
    assert len(read_model(out / "cameras").points3D) == len(got.points3D)


@pytest.mark.slow
def test_hybrid_cli_merges_the_pointmap_cloud_and_falls_back_when_too_few_points_triangulate(scene_dir, tmp_path):
    """``wildsplat hybrid`` on four synthetic views: pointmap poses, points triangulated by both
    triangulators, stereo, the pointmap cloud merged; with an unreachable --min-points, the
    pointmap cloud alone, and the reason in summary.json."""
    open3d_or_skip()
    images = _four_views(scene_dir, tmp_path)
    out = tmp_path / "hy"
    args = [
        "hybrid",
        str(images),
        "-o",
        str(out),
        "--focal",
        "420",
        "--features",
        "sift",
        "--until",
        "dense",
        "--quiet",
        "--reference",
        str(scene_dir / "transforms.json"),
    ]
    assert main([*args, "--min-points", "200"]) == 0  # four views far apart: measured 651 points
    summary = json.loads((out / "summary.json").read_text())
    hybrid, counts = summary["hybrid"], summary["hybrid"]["counts"]
    assert hybrid["fallback"] is None and hybrid["icp"]["overlap"] > 0.9
    assert "Hybrid method" in (out / "report.md").read_text()
    assert counts["triangulated_own"] > 300 and counts["triangulated_colmap"] > 300 and counts["stereo"] > 10_000, counts
    # The ICP matches 29% of the pointmap cloud at its fine distance (the rest reaches where the stereo has nothing).
    assert counts["aligned"] > 0.2 * counts["pointmap_cloud"] and counts["merged"] > counts["stereo"]
    assert summary["metrics"]["poses"]["ate_rmse_pct"] < 1.0
    assert len(read_model(out / "dense" / "sparse").points3D) == counts["triangulated_own"]
    assert not read_model(out / "sparse" / "0").points3D  # the export's: the pointmap method has no sparse points
    assert len(read_cloud(out / "dense" / "points.ply")) == counts["merged"]
    # The dense stage without the hybrid, in the same folder, leaves nothing of the hybrid behind
    # (the pointmap export has no sparse points, so this stereo fails, and says so).
    assert main(["dense", str(out), "--quiet"]) == 2
    summary = json.loads((out / "summary.json").read_text())
    assert summary["hybrid"] is None and summary["counts"]["sparse_points"] == 0 and summary["dense"]["failed"]
    assert "Hybrid method" not in (out / "report.md").read_text()
    assert main([*args, "--min-points", "1000000"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert "points triangulated" in summary["hybrid"]["fallback"]
    assert summary["hybrid"]["counts"]["merged"] == summary["hybrid"]["counts"]["pointmap_cloud"]


def test_a_bench_row_carries_the_runs_figures(demo_run):
    from wildsplat.bench import Case, Measured, result_of
    from wildsplat.bench_datasets import Dataset
    from wildsplat.bench_table import markdown

    summary = json.loads((demo_run / "summary.json").read_text())
    case = Case(Dataset("demo", demo_run / "scene" / "images"), 16, 16, "auto", "train")
    row = result_of(case, Measured(0, 120.0, 1.5, False, ""), summary, ["run"], "given")
    assert (row["kept"], row["registered"], row["error"]) == ("own", 16, None)
    assert row["ate_pct"] == summary["metrics"]["poses"]["ate_rmse_pct"] and row["check"]["passed"]
    assert (row["psnr"], row["ssim"]) == (summary["train"]["test"]["psnr"], summary["train"]["test"]["ssim"])
    assert row["dense_points"] == summary["counts"]["dense_points"] and row["points_cleaned"] > 0
    assert row["stages"]["dense"] == summary["timings"]["dense.total"]
    # The camera stage's column is its whole wall time: the tries and the pose checks between them.
    timings, tried = summary["timings"], sum(t["seconds"] for t in summary["cameras"]["tried"])
    assert row["stages"]["cameras"] == timings["cameras.total"] >= tried + timings["cameras.pose_check"]
    assert timings["cameras.pose_check"] > 0 and timings["cameras.total"] > timings["cameras.mapping"]
    assert row["stages"]["train"] == pytest.approx(sum(v for k, v in summary["timings"].items() if k.startswith("train.")))
    machine = {"cpu": "test", "cores": 2, "memory_gb": 1.0}
    md = markdown(
        {
            "command": "wildsplat bench",
            "commit": None,
            "date": "today",
            "machine": machine,
            "config": {"until": "train", "timeout": 60.0},
            "cases": [row],
        }
    )
    assert "PSNR / SSIM" in md and f"| {row['psnr']:.2f} / {row['ssim']:.3f} |" in md
    assert "| all 16 | auto: own | 16/16 | pass |" in md and "no other method has an ATE" in md


@pytest.mark.slow
def test_a_reference_sharing_too_few_images_costs_the_metrics_not_the_run(demo_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(demo_run, run)
    meta = json.loads((demo_run / "scene" / "transforms.json").read_text())
    meta["frames"] = meta["frames"][:2]
    (tmp_path / "two.json").write_text(json.dumps(meta))
    scene = demo_run / "scene"
    args = [
        "run",
        str(scene / "images"),
        "-o",
        str(run),
        "--until",
        "cameras",
        "--masks",
        str(scene / "masks"),
        "--reference",
        str(tmp_path / "two.json"),
        "--quiet",
    ]
    assert main(args) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["evaluation"]["skipped"] == "only 2 image names are shared with the reference; at least 3 are needed"
    assert summary["metrics"]["poses"] is None and summary["counts"]["images_registered"] == 16
    report = (run / "report.md").read_text()
    assert "No pose metrics against the reference: only 2 image names" in report and "ATE RMSE" not in report
    assert summary["warnings"]["evaluation"] == [f"no pose metrics against the reference: {summary['evaluation']['skipped']}"]
    assert "- evaluation: no pose metrics against the reference: only 2 image names" in report
    assert main([*args[:-3], "--reference", str(scene / "transforms.json"), "--quiet"]) == 0  # the whole reference again
    summary = json.loads((run / "summary.json").read_text())
    assert summary["evaluation"]["skipped"] is None and summary["metrics"]["poses"]["num_matched"] == 16
    assert summary["warnings"]["evaluation"] == []


def test_the_command_line_loads_neither_pytorch_nor_viser_nor_numba():
    # Every command's start-up pays for what `import wildsplat.cli` loads: PyTorch alone took 1.1 s of
    # its 1.8 s when the hybrid method pulled it in through the mesh module, numba 0.12-0.14 s more
    # through the bundle adjustment's, the matcher's and the plane sweep's kernels.
    import subprocess
    import sys

    probe = "import sys, wildsplat.cli; print(sorted({'torch', 'viser', 'numba'} & set(sys.modules)))"
    loaded = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout.strip()
    assert loaded == "[]"


def test_every_commands_help_reads_whole_sentences_and_no_flag_is_doubly_negated(capsys, monkeypatch):
    """A flag's help reaches tyro as one line (the docstrings' line breaks do not), and on a wide
    terminal tyro shows it so (within a column: with many groups it lays them out side by side and
    wraps there); booleans that default to true read --refine/--no-refine."""
    import docstring_parser

    from wildsplat.cli import COMMANDS, _deferred

    for name, command in COMMANDS.items():
        for param in docstring_parser.parse(_deferred(command, {}).__doc__ or "").params:
            assert "\n" not in (param.description or ""), (name, param.arg_name)
    monkeypatch.setenv("COLUMNS", "1000")
    commands = ["run", "demo", "sfm", "pointmap", "hybrid", "triangulate", "dense", "clean", "train", "eval", "export"]
    outputs = {}
    for command in [*commands, "view", "bench"]:
        assert main([command, "--help"]) == 0
        outputs[command] = capsys.readouterr().out
        assert "--no-no-" not in outputs[command]
    assert "then a second stereo pass and alignment along them (--no-refine keeps" in outputs["pointmap"]
    assert "--refine, --no-refine" in outputs["pointmap"] and "--clean, --no-clean" in outputs["pointmap"]
    preset = "with at most 200k Gaussians (fox's 50 photos: 3DGS in 5.2 min on a 2-core machine); quality: the"
    assert preset in outputs["train"] and preset in outputs["run"]
