"""A user's files are never written, replaced or deleted; a run folder is never left corrupt; every
expected failure is one line and exit 2 (issue 13). Each test below failed on commit 0a321e9."""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from wildsplat.cli import main, usage_error
from wildsplat.io.atomic import is_temporary
from wildsplat.runfolder import MARKER, RunFolder, open_run


def checksums(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha1(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str], match: str) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    errors = [ln for ln in err if ln.startswith("wildsplat: error:")]
    assert len(errors) == 1 and match in errors[0], err
    assert not any("Traceback" in ln or "│" in ln for ln in err), err
    return errors[0]


SFM = ["--quiet", "--max-size", "256"]


def user_scene(scene_dir: Path, folder: Path) -> Path:
    """A user's scene in the COLMAP / 3DGS layout: scene/images with six photos and a note."""
    images = folder / "scene" / "images"
    images.mkdir(parents=True)
    for k in range(6):
        shutil.copy(scene_dir / "images" / f"view_{k:03d}.png", images)
    (images / "notes.txt").write_text("taken at noon")
    return images


@pytest.fixture(scope="module")
def photos(scene_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return user_scene(scene_dir, tmp_path_factory.mktemp("user"))


@pytest.fixture(scope="module")
def solved(photos: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("solved") / "run"
    assert main(["sfm", str(photos), "-o", str(out), *SFM]) == 0
    return out


@pytest.fixture
def run_dir(solved: Path, tmp_path: Path) -> Path:
    """A copy of a finished run folder of ``photos``, for a test to change."""
    return Path(shutil.copytree(solved, tmp_path / "run"))


@pytest.mark.parametrize("layout", ["images", "input"])
@pytest.mark.slow
def test_the_readme_layouts_never_touch_the_photos(
    scene_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], layout: str
) -> None:
    """``run scene/images -o scene`` (COLMAP / 3DGS) and ``run scene/input -o scene`` (3DGS
    convert.py) replaced the originals with 512 px copies; now refused before any work."""
    photos = user_scene(scene_dir, tmp_path)
    scene = photos.parent
    if layout == "input":
        photos = photos.rename(scene / "input")
    before = checksums(scene)
    one_line_error(
        capsys, ["run", str(photos), "-o", str(scene), "--quiet"], f"is where the run folder {scene} writes its {layout}"
    )
    one_line_error(capsys, ["run", str(photos), "-o", str(photos), "--quiet"], "is the input")
    one_line_error(capsys, ["run", str(photos), "-o", str(photos / "out"), "--quiet"], "is inside the input")
    # Beside the photos is fine, and the photos stay as they were.
    assert main(["sfm", str(photos), "-o", str(scene / "wildsplat"), *SFM]) == 0
    after = checksums(scene)
    assert {k: v for k, v in after.items() if not k.startswith("wildsplat/")} == before
    assert (scene / "wildsplat" / "sparse" / "0" / "images.bin").exists()


@pytest.mark.slow
def test_existing_folders_with_user_files_are_refused(
    photos: Path, run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    mine = tmp_path / "mine"
    (mine / "images").mkdir(parents=True)
    (mine / "images" / "holiday.jpg").write_bytes(b"my photo")
    one_line_error(capsys, ["run", str(photos), "-o", str(mine), "--quiet"], "is not a wildsplat run folder and holds images")
    one_line_error(capsys, ["run", str(photos), "-o", str(mine / "images" / "holiday.jpg"), "--quiet"], "is a file")
    assert (mine / "images" / "holiday.jpg").read_bytes() == b"my photo" and not (mine / MARKER).exists()
    # A run folder whose subfolders received files of the user's: a stage that rewrites one stops
    # and names the file (images/, sparse/0: an export with another setting); one that is reused
    # leaves it alone.
    out = run_dir
    export_again = ["run", str(photos), "-o", str(out), *SFM, "--method", "own", "--until", "export", "--colmap-text"]
    for sub, rewritten in [("images", True), ("sparse/0", True), ("input", False), ("cameras", False)]:
        (out / sub / "holiday.jpg").write_bytes(b"my photo")
        if rewritten:
            one_line_error(capsys, export_again, f"{sub}/holiday.jpg is in the way")
        else:
            assert main(["sfm", str(photos), "-o", str(out), *SFM]) == 0
        assert (out / sub / "holiday.jpg").read_bytes() == b"my photo"
        (out / sub / "holiday.jpg").unlink()
    # A folder an older wildsplat made (no list of its files) is not taken for ours.
    old = tmp_path / "old"
    old.mkdir()
    (old / ".wildsplat-stages.json").write_text("{}")
    one_line_error(capsys, ["sfm", str(photos), "-o", str(old), "--quiet"], "kept no list of the files it wrote")
    # export -o into a folder that holds a user's images/ (it deleted OTHER/images/holiday.jpg).
    other = tmp_path / "other"
    (other / "images").mkdir(parents=True)
    (other / "images" / "holiday.jpg").write_bytes(b"my photo")
    one_line_error(capsys, ["export", str(out), "-o", str(other), "--quiet"], "is not a wildsplat run folder")
    assert checksums(other) == {"images/holiday.jpg": hashlib.sha1(b"my photo").hexdigest()}
    assert main(["export", str(out), "-o", str(tmp_path / "fresh"), "--quiet"]) == 0
    assert RunFolder(tmp_path / "fresh").is_run_folder and (tmp_path / "fresh" / "sparse" / "0" / "images.bin").exists()


def test_a_mask_folder_inside_the_run_folder_is_never_written(
    photos: Path, run_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = run_dir
    masks = out / "masks"
    masks.mkdir()
    for k in range(6):
        (masks / f"view_{k:03d}.png.png").write_bytes(b"full-size mask")
    (masks / "no_image.png.png").write_bytes(b"spare")
    before = checksums(masks)
    one_line_error(capsys, ["run", str(photos), "-o", str(out), "--masks", str(masks), "--quiet"], "writes its masks")
    assert checksums(masks) == before


@pytest.mark.slow
def test_another_input_needs_force(scene_dir: Path, run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = run_dir
    others = tmp_path / "others"
    others.mkdir()
    for k in range(1, 7):
        shutil.copy(scene_dir / "images" / f"view_{k:03d}.png", others)
    one_line_error(capsys, ["sfm", str(others), "-o", str(out), *SFM], "pass --force")
    assert main(["sfm", str(others), "-o", str(out), "--quiet", "--force"]) == 0
    assert sorted(p.name for p in (out / "images").iterdir()) == [f"view_{k:03d}.png" for k in range(1, 7)]


_HOLD = """import sys, time
from wildsplat.runfolder import open_run
with open_run(sys.argv[1]):
    print("held", flush=True)
    time.sleep(60)
"""


def test_a_live_lock_refuses_and_a_stale_one_is_taken_over(
    photos: Path, run_dir: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    out = run_dir
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        line = one_line_error(capsys, ["sfm", str(photos), "-o", str(out), *SFM], "is in use by wildsplat process")
        assert str(holder.pid) in line
    finally:
        holder.kill()  # SIGKILL: the lock file stays behind, the kernel's lock does not
        holder.wait()
    assert (out / ".wildsplat.lock").exists()
    with caplog.at_level(logging.WARNING):
        assert main(["sfm", str(photos), "-o", str(out), *SFM]) == 0
    assert f"taking over the lock of process {holder.pid}" in caplog.text
    assert not (out / ".wildsplat.lock").exists()


@pytest.mark.slow
def test_a_changed_ingest_parameter_redoes_every_later_stage(
    photos: Path, run_dir: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """With different --max-size, the cameras stage was reused and the export pasted 384 px
    pictures into 512 px frames."""
    out = run_dir  # solved at --max-size 256
    with caplog.at_level(logging.INFO):
        assert main(["sfm", str(photos), "-o", str(out), "--quiet", "--max-size", "320"]) == 0
    assert "cameras: reusing" not in caplog.text
    from wildsplat.io.colmap import read_model

    cams = read_model(out / "sparse" / "0").cameras.values()
    assert {(c.width, c.height) for c in cams} == {(320, 240)}
    # The same command again reuses every stage; a late parameter redoes only the stage it belongs to.
    caplog.clear()
    exported = (out / "sparse" / "0" / "images.bin").stat().st_mtime_ns
    with caplog.at_level(logging.INFO):
        assert main(["sfm", str(photos), "-o", str(out), "--quiet", "--max-size", "320"]) == 0
    assert all(f"{stage}: reusing" in caplog.text for stage in ("ingest", "cameras", "export"))
    assert (out / "sparse" / "0" / "images.bin").stat().st_mtime_ns == exported
    caplog.clear()
    with caplog.at_level(logging.INFO):
        assert (
            main(
                [
                    "run",
                    str(photos),
                    "-o",
                    str(out),
                    "--quiet",
                    "--max-size",
                    "320",
                    "--method",
                    "own",
                    "--until",
                    "export",
                    "--colmap-text",
                ]
            )
            == 0
        )
    assert "ingest: reusing" in caplog.text and "cameras: reusing" in caplog.text and "export: reusing" not in caplog.text
    assert (out / "sparse" / "0" / "images.txt").exists()
    # The bookkeeping itself: a stage reads the key of the stage before it.
    run = RunFolder(out)
    assert run.is_done("cameras", {"x": 1}, [], after=[]) is False
    with open_run(out) as held:
        held.mark_done("a", {"p": 1})
        held.mark_done("b", {"q": 1}, after=["a"])
        assert held.is_done("b", {"q": 1}, [], after=["a"])
        held.mark_done("a", {"p": 2})
        assert not held.is_done("b", {"q": 1}, [], after=["a"])
        held.mark_done("b", {"q": 1}, after=["a"])
        held.mark_done("a", {"p": 2})  # the same parameters, run again: its output may differ
        assert held.is_done("a", {"p": 2}, []) and not held.is_done("b", {"q": 1}, [], after=["a"])


def test_failure_in_a_new_folder_removes_only_its_own_files(photos: Path, tmp_path: Path) -> None:
    out = tmp_path / "new"
    with pytest.raises(RuntimeError), open_run(out) as run:
        with run.writing(run.images):
            run.images.mkdir()
            (run.images / "a.png").write_bytes(b"ours")
        (out / "theirs.txt").write_bytes(b"written by someone else meanwhile")
        raise RuntimeError("solver failed")
    assert sorted(p.name for p in out.iterdir()) == ["theirs.txt"]


def test_outputs_get_the_users_umask(solved: Path) -> None:
    """Every output was created 0600 (folders 0700) under umask 022."""
    out = solved
    umask = os.umask(0o022)
    os.umask(umask)
    for rel, expected in [
        ("summary.json", 0o666),
        ("points3D.ply", 0o666),
        ("sparse/0/images.bin", 0o666),
        (MARKER, 0o666),
        ("images", 0o777),
        ("cameras", 0o777),
        ("input", 0o777),
    ]:
        assert stat.S_IMODE((out / rel).stat().st_mode) == expected & ~umask, rel


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["run", "IN", "-o", "OUT", "--max-size", "-1"], "--max-size"),
        (["run", "IN", "-o", "OUT", "--fps", "0"], "--fps"),
        (["run", "IN", "-o", "OUT", "--workers", "0"], "--workers"),
        (["run", "IN", "-o", "OUT", "--reference", "r.json", "--reference-scale", "0"], "--reference-scale"),
        (["sfm", "IN", "-o", "OUT", "--max-size", "-5"], "--max-size"),
        (["sfm", "IN", "-o", "OUT", "--mapper.pnp-min-inliers", "2"], "--pnp-min-inliers"),
        (["run", "IN", "-o", "OUT", "--mapper.bundle.refine", "f", "q"], "--refine takes f, cx, cy and k, not q"),
        (["pointmap", "IN", "-o", "OUT", "--align-size", "8"], "--align-size"),
        (["pointmap", "IN", "-o", "OUT", "--focal", "-3"], "--focal"),
        (["pointmap", "IN", "-o", "OUT", "--iterations", "0"], "--iterations"),
        (["clean", "OUT", "--sor-std", "0"], "--sor-std"),
        (["clean", "OUT", "--dilate", "-1"], "--dilate"),
        (["train", "OUT", "--iterations", "0"], "--iterations"),
        (["train", "OUT", "--resolution", "-1"], "--resolution"),
        (["train", "OUT", "--sh-degree", "4"], "--sh-degree"),
        (["train", "OUT", "--mesh-voxels", "8"], "--mesh-voxels"),
        (["dense", "OUT", "--stereo.block-size", "4"], "--block-size must be odd"),
        (["clean", "OUT", "--radius-min-points", "0"], "--radius-min-points"),
        (["hybrid", "IN", "-o", "OUT", "--focal", "0"], "--focal"),
        (["demo", "-o", "OUT", "--views", "1"], "--views"),
        (["eval", "OUT", "--reference", "r.json", "--reference-scale", "-1"], "--reference-scale"),
    ],
)
def test_numeric_options_are_checked_before_any_work(
    photos: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], flag: str
) -> None:
    out = tmp_path / "out"
    argv = [str(photos) if a == "IN" else str(out) if a == "OUT" else a for a in argv]
    one_line_error(capsys, argv, flag)
    assert not out.exists()


def test_usage_errors_are_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    one_line_error(capsys, ["run"], "Missing from wildsplat run: PATH, -o PATH, --out PATH")
    one_line_error(capsys, ["run", "x", "-o", "y", "--max-size", "abc"], "--max-size")
    one_line_error(capsys, ["bogus"], "Unrecognized options: bogus")
    one_line_error(capsys, ["run", "x", "-o", "y", "--method", "nope"], "--method")
    assert main(["--version"]) == 0 and capsys.readouterr().out.startswith("wildsplat ")
    assert "(see wildsplat --help)" in usage_error(
        "╭─ X ─╮\n│ something broke │\n│ ─── │\n│ For full helptext, see wildsplat --help │\n╰─╯"
    )


@pytest.mark.parametrize("code", [errno.EROFS, errno.ENOSPC, errno.EACCES])
def test_machine_errors_are_one_line(
    photos: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, code: int
) -> None:
    """A read-only file system, a full disk or a denied permission were 'internal error' (exit 1)."""
    import wildsplat.io.atomic as atomic

    def refuse(*args: object, **kwargs: object) -> str:
        raise OSError(code, os.strerror(code), str(tmp_path / "out" / "input"))

    monkeypatch.setattr(atomic.tempfile, "mkdtemp", refuse)
    one_line_error(capsys, ["run", str(photos), "-o", str(tmp_path / "out"), "--quiet"], f"{os.strerror(code)}: {tmp_path}")


def test_bad_references_and_checkpoints_name_the_file(photos: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    garbage = tmp_path / "cameras.npz"
    garbage.write_bytes(b"\x80\x04 not numpy at all")
    out = tmp_path / "out"
    line = one_line_error(
        capsys,
        ["run", str(photos), "-o", str(out), "--reference", str(garbage), "--reference-images", str(photos), "--quiet"],
        "is not a NumPy .npz archive",
    )
    assert "allow_pickle" not in line
    line = one_line_error(
        capsys,
        ["pointmap", str(photos), "-o", str(out), "--source", "dust3r", "--checkpoint", "weights/dust3r.pth", "--quiet"],
        "checkpoint weights/dust3r.pth does not exist",
    )
    assert "hugging face" not in line.lower() and not out.exists()


def test_eval_of_a_plain_colmap_folder_writes_nothing(solved: Path, tmp_path: Path, scene_dir: Path) -> None:
    """eval of a COLMAP model folder wrote summary.json into the folder's parent."""
    out = solved
    colmap = tmp_path / "user" / "sparse"
    shutil.copytree(out / "sparse" / "0", colmap)
    before = checksums(tmp_path / "user")
    assert main(["eval", str(colmap), "--reference", str(scene_dir / "transforms.json")]) == 0
    assert checksums(tmp_path / "user") == before


@pytest.mark.slow
def test_few_registered_images_give_a_hint(
    scene_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    """2 of 7 nle_tower photos registered and the run said nothing."""
    images = tmp_path / "mixed"
    images.mkdir()
    for k in range(4):
        shutil.copy(scene_dir / "images" / f"view_{k:03d}.png", images)
    import cv2

    rng = np.random.default_rng(0)
    for k in range(3):
        cv2.imwrite(str(images / f"noise_{k}.png"), (rng.random((384, 512, 3)) * 255).astype(np.uint8))
    out = tmp_path / "run"
    assert main(["sfm", str(images), "-o", str(out), *SFM]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    registered = summary["counts"]["images_registered"]
    assert 2 <= registered <= 4  # the noise never registers
    assert summary["hints"] and f"only {registered} of 7 images registered ({100 * registered / 7:.0f}%)" in summary["hints"][0]
    assert f"hint: only {registered} of 7" in printed and "--method colmap-global" in printed
    for k in range(3):  # each left-out photo with its reason, in the log, summary.json and the report's gallery
        assert f"noise_{k}.png (it overlaps no other photo: no pair with it has 15 verified matches)" in caplog.text
        assert summary["unregistered_why"][f"noise_{k}.png"].startswith("it overlaps no other photo")
    assert "noise_0.png: not registered: it overlaps no other photo" in (out / "report.html").read_text()


def test_features_inside_masks_of_downsized_photos_suggest_larger_copies() -> None:
    """The masks keep few features of photos worked on smaller than they are (ethiopian_head: 570 a
    photo at 512 px of 1600 px photos); the hint names a feature size twice the working one, never
    above the photos' own, and says nothing without masks or larger photos."""
    from wildsplat.ingest import IngestedImage, IngestResult
    from wildsplat.pipeline_cameras import _larger_features

    def photos(original: int) -> IngestResult:
        return IngestResult(
            [IngestedImage(f"{k}.jpg", f"{k}.jpg", (original, original), (512, 512), (1.0, 1.0), None, "none") for k in range(3)]
        )

    details = {"keypoints_mean": 570.0}
    hint = _larger_features(photos(1600), True, details)
    assert hint is not None and "570 features a photo at 512 px: --feature-size 1024" in hint
    assert "--feature-size 800" in str(_larger_features(photos(800), True, details))
    assert _larger_features(photos(1600), False, details) is None  # whole photos
    assert _larger_features(photos(512), True, details) is None  # nothing larger to detect in
    assert _larger_features(photos(1600), True, {}) is None  # COLMAP's features: it takes no copies


def test_no_temporaries_are_left_after_a_run(solved: Path) -> None:
    out = solved
    assert not [p for p in out.rglob("*") if is_temporary(p.name)]
    owned = RunFolder(out).owned()
    on_disk = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()} - {MARKER}
    assert on_disk == owned
