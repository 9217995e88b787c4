"""The cameras stage of the main job (``pipeline.run_pipeline``): the camera methods tried in
order and checked (``cameras.solve_checked``), the turntable's motion masks when the whole photos
hold two rigid motions, the run folder's ``cameras/`` and ``summary.json``'s camera figures.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from wildsplat.cameras import CamerasConfig, Prior, solve_checked
from wildsplat.clean import write_masks
from wildsplat.errors import ResultKept
from wildsplat.ingest import VIDEO_SUFFIXES, IngestResult
from wildsplat.io.atomic import atomic_dir
from wildsplat.io.colmap import find_model, read_model, write_model
from wildsplat.io.ply import read_cloud, write_cloud
from wildsplat.masks import TurntableConfig, motion_masks
from wildsplat.metrics import reprojection_stats
from wildsplat.reconstruction import Reconstruction
from wildsplat.runfolder import RunFolder, input_fingerprint
from wildsplat.sfm.colmap import SolverResult

if TYPE_CHECKING:
    pass


log = logging.getLogger(__name__)


def stage_cameras(
    run: RunFolder, ingested: IngestResult, cfg: CamerasConfig, progress: bool = True, turntable: TurntableConfig | None = None
) -> Reconstruction:
    """Cameras by ``cfg.method`` (``cameras.solve_checked``) into ``cameras/`` (a method's dense
    cloud as ``cameras/dense.ply``), with every method's try and pose check in the summary.
    ``auto`` fails when no model passes the check, and keeps the best one in
    ``cameras-failed-check/``. With ``turntable`` (auto masks asked for, none given): when the
    first model's check finds two rigid motions, the object is masked by its motion
    (``masks.motion_masks``, into ``input_masks/``) and the cameras are solved again inside."""
    names = [i.name for i in ingested.images]

    def inputs() -> tuple[dict[str, Any], list[str]]:
        masked = run.input_masks.is_dir()
        return {"config": _cameras_params(cfg), "images": names, "masks": masked}, ["ingest", *(["masks"] if masked else [])]

    params, after = inputs()
    dense_path = run.cameras / "dense.ply"
    if run.is_done("cameras", params, [run.cameras / "images.bin"], after):
        log.info("cameras: reusing the finished stage")
        rec = read_model(run.cameras)
        if dense_path.exists():
            rec.dense = read_cloud(dense_path)
        return rec
    sizes = {i.size for i in ingested.images}
    prior = Prior(
        ingested.focal_priors(),
        Path(ingested.source).suffix.lower() in VIDEO_SUFFIXES,
        next(iter(sizes)) if len(sizes) == 1 else None,
        run.input_masks if run.input_masks.is_dir() else None,
        run.input_features if any(i.feature_size for i in ingested.images) else None,
    )
    turning = turntable is not None and prior.masks is None
    started = time.perf_counter()
    choice = solve_checked(cfg.method, run.input, names, cfg, prior, progress, stop_on_two_motions=turning)
    check_seconds, masking = choice.check_seconds, 0.0
    if turning and choice.check is not None and choice.check.two_motions and choice.photos is not None:
        assert turntable is not None
        figures = choice.check.figures
        why = (
            f"{100 * figures.get('second_motion_pairs_fraction', 0.0):.1f}% of {figures.get('pairs_checked', 0)} photo "
            f"pairs of the {choice.trial.label} model hold a second rigid motion"
        )
        log.warning(
            "cameras: a turntable, it seems (%s): the object is masked by its motion and the cameras solved "
            "again inside the masks",
            why,
        )
        t0 = time.perf_counter()
        moving = motion_masks(choice.photos, [i.size for i in ingested.images], turntable)
        with run.writing(run.input_masks), atomic_dir(run.input_masks) as tmp:
            write_masks(moving, tmp)
        run.mark_done("masks", {"auto": "turntable", "config": turntable}, after=["ingest"])
        masking = time.perf_counter() - t0
        run.update_summary(masks={"source": "auto: turntable (the object's motion)", "why": why}, timings={"masks": masking})
        params, after = inputs()
        prior = replace(prior, masks=run.input_masks)
        choice = solve_checked(cfg.method, run.input, names, replace(cfg, mask_features="always"), prior, progress)
        check_seconds += choice.check_seconds
    rec = choice.result.reconstruction
    passed = choice.trial.eligible
    folder = run.cameras if passed or cfg.method != "auto" else run.failed_cameras
    with run.writing(folder), atomic_dir(folder) as tmp:
        write_model(rec, tmp)
        if rec.dense is not None:
            write_cloud(tmp / "dense.ply", rec.dense)
    result = choice.result
    errors = rec.reprojection_errors()
    summary = {
        # The kept solver's parts, and the stage's whole wall time: every method tried, the pose
        # checks (the bench's column for the stage) and a turntable's second solve; its masking
        # is the masks stage's time, not counted twice.
        "timings": {
            **{f"cameras.{k}": v for k, v in result.timings.items() if k != "total"},
            "cameras.pose_check": check_seconds,
            "cameras.total": time.perf_counter() - started - masking,
        },
        "parameters": {"cameras": cfg},
        "unregistered": result.unregistered,
        "unregistered_why": result.unregistered_why,
        "cameras": {
            **result.details,
            "method": choice.method,
            "why": choice.why,
            "check": None if choice.check is None else choice.check.as_dict(),
            "unconfirmed_images": choice.unconfirmed,
            "tried": [t.as_dict() for t in choice.trials],
        },
        "counts": {
            "images_registered": len(rec.images),
            "sparse_points": len(rec.points3D),
            "mean_track_length": rec.mean_track_length(),
            **({"dense_points": len(rec.dense)} if rec.dense else {}),
        },
        "metrics": {"reprojection": reprojection_stats(errors)},
    }
    run.update_summary(**summary)
    log.info("cameras: %s (%s)", choice.method, choice.why)
    if not passed and cfg.method == "auto":
        raise ResultKept(f"{choice.why}; the best model is kept in {folder} (it failed the check)")
    if result.unregistered:
        log.warning("%d image(s) not registered: %s", len(result.unregistered), _unregistered_lines(result))
    hints = _registration_hints(len(rec.images), len(names), choice.method)
    larger = _larger_features(ingested, choice.trial.masked and prior.large is None, result.details)
    if hints and larger:
        hints.append(larger)
    unconfirmed = choice.unconfirmed
    if passed and choice.check is not None and unconfirmed:
        what = "could not judge" if not choice.check.judged else "is not conclusive about"
        listed = ", ".join(unconfirmed[:5]) + (" ..." if len(unconfirmed) > 5 else "")
        hints.append(
            f"the pose check {what} the {choice.method} model ({choice.check.reason}), and no other method's "
            f"model agrees with {len(unconfirmed)} of its {len(rec.images)} images ({listed}): their cameras "
            "are unconfirmed; more photos, each overlapping its neighbours, let the check judge them"
        )
    elif not passed:
        assert choice.check is not None
        hints.append(
            f"the {choice.method} model failed the pose check ({choice.check.reason}): "
            f"try --method auto or {ALTERNATIVES[choice.method]}"
        )
    for hint in hints:
        log.warning("%s", hint)
    run.update_summary(hints=hints)
    run.mark_done("cameras", params, after)
    return rec


def _unregistered_lines(result: SolverResult, most: int = 10) -> str:
    """The unregistered images with the solver's reason for each, where it has one (``most`` of them;
    summary.json has all)."""
    lines = [
        f"{name} ({result.unregistered_why[name]})" if name in result.unregistered_why else name
        for name in result.unregistered[:most]
    ]
    more = len(result.unregistered) - most
    return "; ".join(lines) + (f"; and {more} more (summary.json: unregistered_why)" if more > 0 else "")


def _cameras_params(cfg: CamerasConfig) -> dict[str, Any]:
    """What the camera stage's result depends on: a chosen method's settings (and the check's),
    all of them for ``auto``; as for every stage, not where its jobs run (Ray's workers compute what
    threads here do) nor on how many threads (``runfolder.PLACEMENT_FIELDS``)."""
    check = cfg.check if cfg.run_check else None
    if cfg.method == "auto":
        return {"method": "auto", "config": cfg}
    if cfg.method == "given":
        assert cfg.poses is not None
        return {
            "method": "given",
            "poses": str(cfg.poses.resolve()),
            "files": input_fingerprint(find_model(cfg.poses) or cfg.poses),
            "config": cfg.triangulate,
            "check": check,
        }
    settings = {"own": cfg.own, "global": cfg.own, "colmap": cfg.colmap, "colmap-global": cfg.colmap, "pointmap": cfg.pointmap}
    return {"method": cfg.method, "config": settings[cfg.method], "check": check, "mask_features": cfg.mask_features}


ALTERNATIVES = {
    "colmap": "--method own (our SfM) or --method colmap-global",
    "colmap-global": "--method own (our SfM)",
    "own": "--method colmap-global, --method global (our global SfM), or --features asift",
    "global": "--method own (our incremental SfM) or --method colmap-global",
    "pointmap": "a denser --graph (matches-10; the default is complete up to 20 images), or --method own",
    "given": "other poses, or --method auto to solve the cameras from the photos",
}


def _registration_hints(registered: int, used: int, method: str) -> list[str]:
    """Fewer than 80% of the images posed: say so, and what to try."""
    if registered >= 0.8 * used:
        return []
    others = ALTERNATIVES[method] + ("" if method == "pointmap" else ", or --method pointmap for few or sparse views")
    return [
        f"only {registered} of {used} images registered ({100 * registered / used:.0f}%): try {others}; "
        f"photos that overlap more (each part of the object in 3 or more) help every method"
    ]


def _larger_features(ingested: IngestResult, masked: bool, details: dict[str, Any]) -> str | None:
    """With features inside the masks of the working images (``masked``, no larger copies: masks
    drawn by the run, or ``--feature-size 0``), where the photos are larger: the suggestion to
    detect them in copies twice the size. On ethiopian_head's 66 photos (1600 px, the object a
    quarter of each) our SfM has 570 keypoints a photo inside the masks at 512 px and registers
    42; from copies at 1024 px, 66 at 0.84% ATE."""
    working = max(max(i.size) for i in ingested.images)
    size = min(2 * working, min(max(i.original_size) for i in ingested.images))
    if not masked or "keypoints_mean" not in details or size <= working:
        return None
    return (
        f"the masks leave {details['keypoints_mean']:.0f} features a photo at {working} px: --feature-size {size} "
        "detects our SfM's features in larger copies of the photos (slower; see docs/BENCHMARKS.md)"
    )
