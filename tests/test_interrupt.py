"""Ctrl-C anywhere: exit 130 with one line, no half-written file, every finished stage kept, and a
rerun that ends with what an uninterrupted run gives (issue 13).

On commit 0a321e9 an interrupted ``sfm`` into a new folder deleted the whole folder (the finished
ingest too), and Ctrl-C inside a numba kernel ended as 'internal error: SystemError' (exit 1)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from wildsplat.cli import main
from wildsplat.io.atomic import is_temporary
from wildsplat.io.colmap import read_model
from wildsplat.runfolder import RunFolder
from wildsplat.synthetic import SceneConfig, write_training_run

SFM = ["--method", "own", "--workers", "1", "--max-size", "256"]


def interrupt_when(args: list[str], marker: str, delay: float = 0.0, timeout: float = 300.0) -> tuple[int, str]:
    """Run ``wildsplat ARGS`` in a subprocess and send it SIGINT once ``marker`` shows on its
    stderr (a progress bar's name), ``delay`` seconds later; returns the exit code and stderr."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "wildsplat.cli", *args], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, env=env
    )
    seen = threading.Event()
    chunks: list[bytes] = []

    def read() -> None:
        assert proc.stderr is not None
        while data := proc.stderr.read1(4096):  # type: ignore[attr-defined]
            chunks.append(data)
            if marker.encode() in b"".join(chunks):
                seen.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    assert seen.wait(timeout), f"{marker!r} never showed: {b''.join(chunks).decode(errors='replace')[-2000:]}"
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    code = proc.wait(timeout)
    reader.join(10)
    return code, b"".join(chunks).decode(errors="replace")


def assert_clean_interrupt(code: int, err: str, out: Path) -> None:
    assert code == 130, err[-2000:]
    assert "wildsplat: interrupted" in err and "Traceback" not in err and "internal error" not in err, err[-2000:]
    left = [p for p in out.rglob("*") if any(is_temporary(part) for part in p.relative_to(out).parts)]
    assert not left, left
    assert not (out / ".wildsplat.lock").exists()


@pytest.fixture(scope="module")
def photos(scene_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    images = tmp_path_factory.mktemp("photos") / "images"
    images.mkdir()
    for k in range(8):
        shutil.copy(scene_dir / "images" / f"view_{k:03d}.png", images)
    return images


@pytest.fixture(scope="module")
def uninterrupted(photos: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("reference") / "run"
    assert main(["sfm", str(photos), "-o", str(out), "--quiet", *SFM]) == 0
    return out


@pytest.mark.parametrize(
    ("marker", "finished"), [("read images", []), ("features", ["ingest"]), ("focal hypotheses", ["ingest"])]
)
@pytest.mark.slow
def test_sfm_interrupted_anywhere_resumes_to_the_same_cameras(
    photos: Path, uninterrupted: Path, tmp_path: Path, marker: str, finished: list[str]
) -> None:
    out = tmp_path / "run"
    code, err = interrupt_when(["sfm", str(photos), "-o", str(out), *SFM], marker)
    assert_clean_interrupt(code, err, out)
    state = RunFolder(out)._state()
    assert sorted(state["stages"]) == finished  # what had finished is kept, nothing more is claimed
    if finished:
        assert (out / "input" / "ingest.json").exists()
    assert main(["sfm", str(photos), "-o", str(out), "--quiet", *SFM]) == 0
    a, b = read_model(uninterrupted / "sparse" / "0"), read_model(out / "sparse" / "0")
    assert sorted(a.images) == sorted(b.images) and len(a.points3D) == len(b.points3D)
    for iid, im in a.images.items():
        assert np.allclose(im.qvec, b.images[iid].qvec, atol=1e-9) and np.allclose(im.tvec, b.images[iid].tvec, atol=1e-9)


TRAIN = ["--iterations", "400", "--init-gaussians", "3000", "--sh-degree", "0", "--workers", "1", "--test-every", "4"]


def training_curve(run: Path) -> list[list[float]]:
    """The report's training curve, from summary.json."""
    return json.loads((run / "summary.json").read_text())["train"]["curve"]


@pytest.mark.slow
def test_training_interrupted_inside_the_kernels_resumes_to_the_same_splats(tmp_path: Path) -> None:
    """SIGINT lands in the middle of the numba kernels of a step: the step finishes, a checkpoint
    is written, and ``--resume`` ends with the splats an uninterrupted run gives."""
    small = SceneConfig(num_views=8, width=96, height=72, focal=80.0)
    interrupted, whole = tmp_path / "interrupted", tmp_path / "whole"
    write_training_run(interrupted, small, num_points=5_000)
    write_training_run(whole, small, num_points=5_000)
    assert main(["train", str(whole), "--quiet", *TRAIN]) == 0
    code, err = interrupt_when(["train", str(interrupted), *TRAIN], "train:", delay=2.0)
    assert_clean_interrupt(code, err, interrupted)
    import torch

    state = torch.load(interrupted / "splats" / "checkpoint.pt", weights_only=False)
    assert 0 < state["iteration"] < 400, state["iteration"]
    assert not (interrupted / "splats" / "point_cloud.ply").exists()
    assert main(["train", str(interrupted), "--resume", "--quiet", "--workers", "1"]) == 0
    a = (whole / "splats" / "point_cloud.ply").read_bytes()
    b = (interrupted / "splats" / "point_cloud.ply").read_bytes()
    assert a == b

    assert training_curve(interrupted) == training_curve(whole) and len(training_curve(whole)) == 40  # every 10 iterations


@pytest.mark.slow
def test_run_interrupted_in_training_continues_from_its_checkpoint(photos: Path, tmp_path: Path) -> None:
    """The whole chain, Ctrl-C during its training, then the same command: every stage before is
    reused, the training resumes from its checkpoint and ends with the splats of an uninterrupted
    run, byte for byte."""
    # 200 iterations: about 8 s of training here, so that the interrupt 2 s into it lands inside it
    # on an idle machine too (60 iterations from the multi-view cloud ended within the 3 s).
    args = ["--method", "own", "--workers", "1", "--max-size", "256", "--iterations", "200"]
    whole, interrupted = tmp_path / "whole", tmp_path / "interrupted"
    assert main(["run", str(photos), "-o", str(whole), "--quiet", *args]) == 0
    code, err = interrupt_when(["run", str(photos), "-o", str(interrupted), *args], "train:", delay=2.0)
    assert_clean_interrupt(code, err, interrupted)
    stages = RunFolder(interrupted)._state()["stages"]
    assert {"ingest", "cameras", "export", "dense", "clean", "train.started"} <= set(stages) and "train" not in stages
    assert (interrupted / "splats" / "checkpoint.pt").exists()
    resumed = subprocess.run(
        [sys.executable, "-m", "wildsplat.cli", "run", str(photos), "-o", str(interrupted), "--quiet", *args],
        capture_output=True,
        text=True,
    )
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    for stage in ("ingest", "cameras", "export", "dense", "clean"):
        assert f"{stage}: reusing" in resumed.stderr
    assert "resuming at iteration" in resumed.stderr
    a = (whole / "splats" / "point_cloud.ply").read_bytes()
    b = (interrupted / "splats" / "point_cloud.ply").read_bytes()
    assert a == b

    assert training_curve(interrupted) == training_curve(whole) and len(training_curve(whole)) == 20  # every 10 iterations


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the drop itself
def test_an_interrupt_that_python_drops_still_ends_the_stage(tmp_path: Path) -> None:
    """A signal handler that raises inside ``__del__`` only gets 'Exception ignored' printed;
    the run must still stop before it marks the stage finished."""
    from wildsplat import interrupt

    class Dropped:
        def __del__(self) -> None:
            interrupt._handler(signal.SIGINT, None)

    previous = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    interrupt.install()
    try:
        Dropped()  # the KeyboardInterrupt raised in __del__ is dropped here
        run = RunFolder(tmp_path / "run")
        with pytest.raises(KeyboardInterrupt):
            run.mark_done("ingest", {})
        interrupt.check()  # raised once, then cleared
    finally:
        signal.signal(signal.SIGINT, previous[0])
        signal.signal(signal.SIGTERM, previous[1])
    assert not run.finished("ingest")
