"""`wildsplat bench` on the synthetic scene (true poses known) and on dataset descriptions."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
from conftest import DATA, dataset

from wildsplat.bench import BenchConfig, run_bench, select_views
from wildsplat.bench_datasets import PROJECT_DATASETS, find_datasets
from wildsplat.bench_table import markdown
from wildsplat.cli import main
from wildsplat.errors import WildsplatError
from wildsplat.io.reference import ReferenceSpec


def _listing(folder: Path) -> dict[str, float]:
    return {str(p.relative_to(folder)): p.stat().st_mtime for p in sorted(folder.rglob("*"))}


def test_views_are_evenly_spaced_in_name_order() -> None:
    names = [f"{i:02d}.png" for i in range(10)]
    assert select_views(names, 3) == ["00.png", "04.png", "09.png"]
    assert select_views(names, 5) == ["00.png", "02.png", "04.png", "07.png", "09.png"]
    assert select_views(names, 10) == names and select_views(names, 1) == ["00.png"]


def test_datasets_from_the_project_file_a_dataset_toml_or_as_they_are(tmp_path: Path) -> None:
    root = tmp_path / "data"
    (root / "fox" / "images").mkdir(parents=True)
    (root / "fox" / "transforms.json").write_text("{}")
    (root / "unrelated").mkdir()
    [fox] = find_datasets([root], PROJECT_DATASETS)  # a data root: the described datasets present there
    assert fox.name == "fox" and fox.images == root / "fox" / "images"
    assert fox.reference == ReferenceSpec(root / "fox" / "transforms.json")
    assert find_datasets([root / "fox"], PROJECT_DATASETS) == [fox]  # a described dataset's own folder
    # A folder of one's own as it is: images/, a numbered reference (refers to images/), masks/.
    own = tmp_path / "mine"
    (own / "images").mkdir(parents=True)
    (own / "masks").mkdir()
    (own / "poses_bounds.npy").write_bytes(b"")
    [mine] = find_datasets([own], None)
    assert (mine.images, mine.reference, mine.masks) == (
        own / "images",
        ReferenceSpec(own / "poses_bounds.npy", own / "images"),
        own / "masks",
    )
    assert mine.reference is not None
    assert mine.reference.options() == ["--reference", str(own / "poses_bounds.npy"), "--reference-images", str(own / "images")]
    # ... or described by its dataset.toml, paths relative to it; mistakes name the key and the file.
    (own / "dataset.toml").write_text(
        'images = "images"\nreference = "poses_bounds.npy"\nreference_crop = [200, 0]\nreference_scale = 0.32\n'
    )
    [described] = find_datasets([own], None)
    assert described.reference == ReferenceSpec(own / "poses_bounds.npy", None, (200.0, 0.0), 0.32)
    assert described.reference.options()[2:] == ["--reference-crop", "200", "0", "--reference-scale", "0.32"]
    (own / "dataset.toml").write_text('images = "images"\nreference_scale = 0.32\n')
    with pytest.raises(WildsplatError, match=r"dataset mine gives reference_scale but no reference"):
        find_datasets([own], None)
    (own / "dataset.toml").write_text('images = "images"\nrefrence = "x"\n')
    with pytest.raises(WildsplatError, match=r"dataset.toml: unknown key 'refrence' in dataset mine"):
        find_datasets([own], None)
    (own / "dataset.toml").write_text('images = "photos"\n')
    with pytest.raises(WildsplatError, match=r"images of dataset mine, .*photos, does not exist"):
        find_datasets([own], None)
    with pytest.raises(WildsplatError, match="two datasets are named fox"):
        find_datasets([root, root / "fox"], PROJECT_DATASETS)


def test_a_bench_folder_never_lies_in_a_datasets_folders(tmp_path: Path) -> None:
    own = tmp_path / "mine"
    for folder in ("images", "reference_images"):
        (own / folder).mkdir(parents=True)
    (own / "images" / "a.png").write_bytes(b"")
    (own / "cameras.npz").write_bytes(b"")
    (own / "dataset.toml").write_text('images = "images"\nreference = "cameras.npz"\nreference_images = "reference_images"\n')
    [mine] = find_datasets([own], None)
    cfg = BenchConfig(views=(None,), methods=("own",), until="cameras")
    for inside in ("images", "reference_images"):
        with pytest.raises(WildsplatError, match="is inside the input"):
            run_bench([mine], own / inside / "bench", cfg, "test")
        assert sorted(p.name for p in (own / inside).iterdir()) == (["a.png"] if inside == "images" else [])


def test_the_project_file_describes_the_shared_datasets() -> None:
    dataset("dtu24")
    found = {d.name: d for d in find_datasets([DATA], PROJECT_DATASETS)}
    assert set(found) == {"dtu24", "fox", "sceaux", "nle_tower", "ethiopian_head"}
    dtu = found["dtu24"]
    assert dtu.reference == ReferenceSpec(DATA / "dtu24" / "cameras.npz", DATA / "dtu24" / "image", (200.0, 0.0), 0.32)
    assert found["ethiopian_head"].masks == DATA / "ethiopian_head" / "masks"
    assert found["sceaux"].reference is None and len(found["fox"].image_names()) == 50  # K.txt is no image


@pytest.mark.slow
def test_bench_on_the_synthetic_scene_measures_and_resumes(scene_dir: Path, tmp_path: Path) -> None:
    before = _listing(scene_dir)
    [scene] = find_datasets([scene_dir], None)
    cfg = BenchConfig(views=(None,), methods=("own", "auto"), until="cameras")
    report = run_bench([scene], tmp_path / "bench", cfg, "wildsplat bench (test)")
    own, auto = report["cases"]
    # Known answer: the true cameras of the synthetic scene (measured 0.02-0.05% ATE on 10 views).
    assert own["method"] == "own" and own["registered"] == 10 and own["of"] == 10 and own["error"] is None
    assert own["ate_pct"] < 0.5 and own["rotation_deg"] < 0.5 and own["check"]["passed"]
    assert auto["kept"] == "own" and auto["ate_pct"] == pytest.approx(own["ate_pct"], rel=0.2)
    assert 0.1 < own["peak_gb"] < 8 and own["stages"]["cameras"] < own["seconds"]
    saved = json.loads((tmp_path / "bench" / "bench.json").read_text())
    assert saved["cases"] == report["cases"] and saved["machine"]["cores"] >= 1
    md = (tmp_path / "bench" / "bench.md").read_text()
    # 10 views, 36 degrees apart: our SfM's pass is not conclusive, and auto asks the other methods.
    assert md == markdown(saved) and "| all 10 | auto: own | 10/10 | pass, not conclusive |" in md
    assert "within 20% of the best" in md and "vouched for by another method's model" in auto["why"]
    # A rerun reuses every finished case: no process runs again.
    logs = _listing(tmp_path / "bench" / "runs")
    assert run_bench([scene], tmp_path / "bench", cfg, "wildsplat bench (test)")["cases"] == report["cases"]
    assert _listing(tmp_path / "bench" / "runs") == logs
    # Seeded: a second bench elsewhere reproduces the registered count and the ATE to 3 significant figures.
    again = run_bench([scene], tmp_path / "again", BenchConfig(views=(None,), methods=("own",), until="cameras"), "again")
    [own2] = again["cases"]
    assert (own2["registered"], f"{own2['ate_pct']:.3g}") == (own["registered"], f"{own['ate_pct']:.3g}")
    assert _listing(scene_dir) == before  # the dataset is read, never written


@pytest.mark.slow
def test_a_run_out_of_time_is_a_row_and_the_bench_goes_on(scene_dir: Path, tmp_path: Path) -> None:
    [scene] = find_datasets([scene_dir], None)
    cfg = BenchConfig(views=(3, 5), methods=("colmap",), until="cameras", timeout=2.0, threads=1)
    report = run_bench([scene], tmp_path / "bench", cfg, "test")
    assert [(r["views"], r["method"]) for r in report["cases"]] == [(3, "colmap"), (5, "colmap")]
    for r in report["cases"]:
        assert r["error"].startswith("stopped after") and r["exit"] != 0 and r["seconds"] < 30
        assert r["args"][r["args"].index("--workers") + 1] == "1"
    assert sorted(p.name for p in (tmp_path / "bench" / "inputs" / "scene-3").iterdir()) == [
        "view_000.png",
        "view_004.png",
        "view_009.png",
    ]
    assert "stopped after" in (tmp_path / "bench" / "bench.md").read_text()
    # With time enough the stopped cases run again, in run folders emptied of the stopped tries.
    again = run_bench([scene], tmp_path / "bench", replace(cfg, timeout=120.0), "test")
    for r in again["cases"]:
        assert not r["timed_out"] and r["exit"] == 2 and "COLMAP registered none" in r["error"]


def test_bench_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for args, message in [
        (["bench"], "no dataset given"),
        (["bench", str(tmp_path / "none")], "is not a folder"),
        (["bench", str(tmp_path), "--views", "3,x"], "--views: 'x' is neither"),
        (["bench", str(tmp_path), "--methods", "own,foo"], "--methods: foo is not one of"),
        (["bench", str(tmp_path), "--timeout", "0"], "--timeout must be above 0"),
        (["bench", str(tmp_path), "--workers", "0"], "--workers must be -1 (every core) or at least 1"),
        (["bench", str(tmp_path)], "holds no images"),
    ]:
        assert main(args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "bench").exists() and not Path("bench").exists()
