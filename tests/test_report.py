"""The report's parts that a run's numbers do not pin: the warnings each stage logged, and the note
that replaces the 3D view without the viewer's extra."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import pytest

from wildsplat.io.colmap import read_model
from wildsplat.pipeline import recording_warnings
from wildsplat.report import write_report
from wildsplat.runfolder import open_run
from wildsplat.synthetic import SceneConfig, write_training_run

log = logging.getLogger("wildsplat.test")


def test_a_stage_keeps_the_warnings_of_its_last_run(tmp_path: Path) -> None:
    with open_run(tmp_path / "run") as run:
        with recording_warnings(run, "dense"):
            log.warning("few pairs matched")
            run.mark_done("dense", {"a": 1})
        assert run.summary()["warnings"] == {"dense": ["few pairs matched"]}
        with recording_warnings(run, "dense"):  # reused: nothing ran, the warning still holds
            log.info("dense: reusing the finished stage")
        assert run.summary()["warnings"] == {"dense": ["few pairs matched"]}
        with recording_warnings(run, "dense"):  # ran again, cleanly
            run.mark_done("dense", {"a": 2})
        assert run.summary()["warnings"] == {"dense": []}


def test_the_report_lists_the_warnings_and_says_why_it_has_no_3d_view(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    root = tmp_path / "run"
    write_training_run(root, SceneConfig(num_views=4, width=64, height=48, focal=50.0), num_points=500)
    monkeypatch.setitem(sys.modules, "viser", None)  # the 'view' extra not installed
    summary = {"input": "x", "warnings": {"cameras": ["2 images left out"], "train": []}}
    with open_run(root) as run, run.writing(root / "report.md", root / "report.html", root / "report"):
        write_report(root, summary, read_model(root / "sparse" / "0"), None)
    assert "## Warnings\n\n- cameras: 2 images left out\n" in (root / "report.md").read_text()
    page = (root / "report.html").read_text()
    assert "<li>cameras: 2 images left out</li>" in page
    assert "Not included: the viewer needs the &#x27;view&#x27; extra" in page and "scene-open" not in page
