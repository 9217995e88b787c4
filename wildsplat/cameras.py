"""The camera stage: every camera method behind one call, and the automatic choice between them.

    solve(method, image_dir, names, cfg, prior) -> SolverResult

Our incremental SfM, COLMAP's incremental and global mappers and the pointmap pipeline each
return a ``SolverResult`` (the model, its dense cloud when the method makes one, the images left
out, timings, details). ``solve_checked`` with ``auto`` runs our SfM first and tries the others
only when it registers too few images or its model fails the reference-free check
(``posecheck``) or passes it on too few photo pairs to be conclusive (sparse views); then the
models of different methods vouch for each other's images where their relative poses agree, and
it keeps the model with the most images so vouched for, and records every try. A passing model
loses the images the check contradicts.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from wildsplat.errors import WildsplatError, check_range
from wildsplat.executor import Executor
from wildsplat.ingest import median_focal
from wildsplat.interrupt import cores
from wildsplat.pointmap.pipeline import PointmapConfig, run_pointmaps
from wildsplat.posecheck import (
    ModelComparison,
    PairMatches,
    PoseCheck,
    PoseCheckConfig,
    both_checks,
    check_poses,
    compare_models,
    match_photos,
)
from wildsplat.sfm.colmap import ColmapConfig, SolverResult, run_colmap
from wildsplat.sfm.features import read_image
from wildsplat.sfm.own import OwnSfmConfig, run_own
from wildsplat.triangulate import TriangulateConfig, read_poses, triangulate

log = logging.getLogger(__name__)

Method = Literal["own", "global", "colmap", "colmap-global", "pointmap", "given"]
MethodChoice = Literal["auto", "own", "global", "colmap", "colmap-global", "pointmap", "given"]


@dataclass(frozen=True)
class CamerasConfig:
    method: MethodChoice = "auto"
    """auto: our SfM, then COLMAP's global mapper and the pointmap pipeline (the slowest: ethiopian_head,
    66 images, 618 s against 116 s) while no model has enough images vouched for (by a
    conclusive pass of the pose check, or by another method's model agreeing); or one method;
    ``given``: the poses of the model at ``poses``, with points triangulated."""
    poses: Path | None = None
    """``given``: a COLMAP model folder or a run folder (its ``sparse/0``) that poses the images."""
    triangulate: TriangulateConfig = field(default_factory=TriangulateConfig)
    """``given``: how the points are triangulated at the given poses."""
    own: OwnSfmConfig = field(default_factory=OwnSfmConfig)
    """Our SfM's features, matching, verification and mapper (``own`` and ``global``, and auto's first try)."""
    colmap: ColmapConfig = field(default_factory=ColmapConfig)
    """COLMAP through pycolmap (``colmap`` and ``colmap-global``)."""
    pointmap: PointmapConfig = field(default_factory=PointmapConfig)
    """The pointmap pipeline (``pointmap``, and the hybrid's cameras)."""
    check: PoseCheckConfig = field(default_factory=PoseCheckConfig)
    """The reference-free pose check every model goes through (``run_check``)."""
    run_check: bool = True
    """Check every model against the photos' own two-view geometries (``posecheck``)."""
    auto_min_registered: float = 0.8
    """auto: a model that registers less than this share of the images makes it try the others."""
    mask_features: Literal["auto", "always", "never"] = "auto"
    """With object masks: auto tries a method on the whole photos, then inside the masks when its
    model fails the check (a turntable); always / never."""

    def __post_init__(self) -> None:
        check_range("auto_min_registered", self.auto_min_registered, 0, 1)
        if (self.method == "given") != (self.poses is not None):
            raise WildsplatError("the method 'given' and a poses model go together")


@dataclass(frozen=True)
class Prior:
    """What the ingest knows about the images."""

    focals: dict[str, float] = field(default_factory=dict)
    """EXIF focal per image name, in pixels; images without one are left out."""
    video: bool = False
    size: tuple[int, int] | None = None
    """The common size of all images, or None when they differ."""
    masks: Path | None = None
    """Object masks ``<name>.png`` at the images' size: features (for the solvers and the check)
    only inside them."""
    large: Path | None = None
    """Larger copies of the images that our SfM detects its features in (``IngestConfig.feature_size``)."""

    @property
    def focal(self) -> float | None:
        """The median EXIF focal, for the solvers that take one for every image."""
        return median_focal(self.focals)


@dataclass
class Trial:
    """One method's try, for the log, the summary and the report."""

    method: Method
    masked: bool
    """Features only inside the object masks."""
    seconds: float
    registered: int
    check: PoseCheck | None = None
    error: str | None = None
    comparisons: list[ModelComparison] = field(default_factory=list)
    """How the other methods' models agree with this one (auto, when the check is not conclusive)."""

    @property
    def label(self) -> str:
        return f"{self.method} (features inside the masks)" if self.masked else self.method

    @property
    def eligible(self) -> bool:
        """Passed the check, or none was run, or it could not judge the model."""
        return self.check is None or self.check.passed or not self.check.judged

    @property
    def conclusive(self) -> bool:
        """Passed on enough photo pairs to stand alone, or no check was run."""
        return self.check is None or (self.check.passed and self.check.conclusive)

    def as_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "masked_features": self.masked,
            "seconds": round(self.seconds, 2),
            "registered": self.registered,
            "check": None if self.check is None else self.check.as_dict(),
            "agreement": [c.as_dict() for c in self.comparisons],
            "error": self.error,
        }


def solve(
    method: Method,
    image_dir: Path,
    names: list[str],
    cfg: CamerasConfig = CamerasConfig(),
    prior: Prior = Prior(),
    progress: bool = True,
    photos: Callable[[], PairMatches] | None = None,
) -> SolverResult:
    """Cameras for ``names`` in ``image_dir`` by one ``method``; ``photos``: the pose check's
    matches of these photos (inside ``prior.masks``), for our SfM's check between its attempts."""
    if method == "given":
        assert cfg.poses is not None
        t0 = time.perf_counter()
        given = read_poses(cfg.poses, image_dir, names)
        points = triangulate(given, image_dir, cfg.triangulate, progress)
        timings = {**points.timings, "total": time.perf_counter() - t0}
        unposed = sorted(set(names) - {im.name for im in given.images.values()})
        return SolverResult(
            points.reconstruction,
            unposed,
            timings,
            details={"triangulation": points.counts},
            unregistered_why=dict.fromkeys(unposed, f"{cfg.poses.name} has no pose for it"),
        )
    if method in ("own", "global"):
        own = cfg.own if method == "own" else replace(cfg.own, mapper=replace(cfg.own.mapper, engine="global"))
        return run_own(
            image_dir,
            names,
            own,
            prior.focals,
            prior.video,
            progress,
            prior.masks,
            prior.large,
            cfg.check if cfg.run_check else None,
            photos,
        )
    if method in ("colmap", "colmap-global"):
        colmap = replace(cfg.colmap, mapper="global" if method == "colmap-global" else "incremental")
        return run_colmap(image_dir, names, colmap, prior.focal, prior.size, prior.masks)
    images = [read_image(image_dir / n) for n in names]
    result = run_pointmaps(images, names, cfg.pointmap, prior.focal, progress)
    details = {**result.details, "counts": result.counts, "dropped_pairs": result.dropped}
    why = dict.fromkeys(result.unconnected, "no chain of usable pointmap pairs joins it to the largest group of images")
    return SolverResult(result.reconstruction, result.unconnected, result.timings, details=details, unregistered_why=why)


@dataclass
class Choice:
    result: SolverResult
    trial: Trial
    trials: list[Trial]
    why: str
    photos: PairMatches | None = None
    """The pose check's matches of the whole photos, when it made them."""
    vouched: list[str] = field(default_factory=list)
    """The kept model's images that its conclusive check or another method's model vouches for."""
    seconds: float = 0.0
    """Wall time of the whole choice: every try, the pose checks and the comparisons of models."""

    @property
    def check_seconds(self) -> float:
        """The part of ``seconds`` outside the tries: the pose check's photo matches (when no
        solver made them), the checks and the comparisons."""
        return max(self.seconds - sum(t.seconds for t in self.trials), 0.0)

    @property
    def method(self) -> Method:
        return self.trial.method

    @property
    def check(self) -> PoseCheck | None:
        return self.trial.check

    @property
    def unconfirmed(self) -> list[str]:
        """The kept model's images that nothing vouches for."""
        return sorted(set(self.result.reconstruction.image_by_name()) - set(self.vouched))


def candidates(method: MethodChoice, cfg: CamerasConfig, masks: bool) -> list[tuple[Method, bool]]:
    """The tries of ``method`` in order: ``(method, features inside the masks)``. With masks and
    ``mask_features="auto"`` a method runs on the whole photos first and inside the masks when that
    model fails (the background carries matches that help an object capture; a turntable's
    background moves against the object and is solvable only inside the masks)."""
    methods: list[Method] = ["own", "colmap-global", "pointmap"] if method == "auto" else [method]
    out: list[tuple[Method, bool]] = []
    for m in methods:
        maskable = masks and m not in ("pointmap", "given")  # these match whole images
        if not maskable or cfg.mask_features != "always":
            out.append((m, False))
        if maskable and cfg.mask_features != "never":
            out.append((m, True))
    return out


def solve_checked(
    method: MethodChoice,
    image_dir: Path,
    names: list[str],
    cfg: CamerasConfig = CamerasConfig(),
    prior: Prior = Prior(),
    progress: bool = True,
    stop_on_two_motions: bool = False,
) -> Choice:
    """``solve`` with the pose check over the ``candidates`` of ``method``, in order, until the
    best model so far has images vouched for (for ``auto``: ``auto_min_registered`` of them). A
    conclusive pass vouches for all of a model's images; a model that passes on too few
    pairs, or that the check cannot judge, has the images vouched for on which another method's
    model agrees with it (``compare_models``): on 5 fox
    views a pass of our SfM 41 degrees off, on 10 dtu24 views its pass with 9 images where the
    pointmap pipeline, agreeing, posed all 10. The best model (``_best``) is kept, else the best
    failing one with its check (the caller decides: ``auto`` fails the stage, a chosen method
    warns). Raises when no try gives a model.
    A model is checked against the photos it was solved from (matches inside the masks for a
    try with features inside them, whole photos otherwise) and, with masks, against the matches
    inside them too: on ethiopian_head (a turntable) COLMAP's global mapper once posed the
    whole photos by their background, 48% ATE and 133 degrees off, and all 340 checked pairs of
    whole photos agreed; 19.5% of the 123 pairs inside the masks did not. ``stop_on_two_motions``:
    return the first model whose check finds two rigid motions, for the caller to mask the object."""
    started = time.perf_counter()
    photos: dict[bool, PairMatches] = {}

    def matched(masked: bool) -> PairMatches:
        if masked not in photos:
            t0 = time.perf_counter()
            photos[masked] = match_photos(
                image_dir,
                names,
                cfg.check,
                progress,
                prior.masks if masked else None,
                Executor(cfg.own.executor, cores(cfg.check.threads)),
            )
            log.info("pose check: %d image pairs matched in %.1f s", len(photos[masked].matches), time.perf_counter() - t0)
        return photos[masked]

    def checked(trial: Trial, result: SolverResult) -> SolverResult:
        """The check's verdict on ``trial``, and the model without the images it contradicts
        when it passes."""
        if not cfg.run_check:
            return result
        if result.photos is not None:
            photos.setdefault(trial.masked, result.photos)
        check = check_poses(result.reconstruction, matched(trial.masked), cfg.check)
        if prior.masks is not None and not trial.masked:
            check = both_checks(check, check_poses(result.reconstruction, matched(True), cfg.check))
        trial.check = check
        log.info("pose check of %s: %s", trial.label, check.reason)
        if not check.passed or not check.contradicted:
            return result
        log.warning(
            "cameras: %s left out %d image(s) whose poses most of their photo pairs contradict: %s",
            trial.label,
            len(check.contradicted),
            ", ".join(check.contradicted),
        )
        left_out = dict.fromkeys(check.contradicted, "left out by the pose check: most of its photo pairs contradict its pose")
        return replace(
            result,
            reconstruction=result.reconstruction.without_images(check.contradicted),
            unregistered=sorted(result.unregistered + check.contradicted),
            unregistered_why={**result.unregistered_why, **left_out},
        )

    wanted = cfg.auto_min_registered * len(names) if method == "auto" else 0
    trials: list[Trial] = []
    found: list[tuple[Trial, SolverResult]] = []
    for m, masked in candidates(method, cfg, prior.masks is not None):
        t0 = time.perf_counter()
        trial = Trial(m, masked, 0.0, 0)
        log.info("cameras: trying %s", trial.label)
        try:
            result = solve(
                m,
                image_dir,
                names,
                cfg,
                replace(prior, masks=prior.masks if masked else None),
                progress,
                functools.partial(matched, masked),
            )
        except WildsplatError as exc:
            trial.seconds, trial.error = time.perf_counter() - t0, str(exc)
            trials.append(trial)
            log.info("cameras: %s gave no model: %s", trial.label, exc)
            continue
        trial.seconds = time.perf_counter() - t0
        result = checked(trial, result)
        trial.registered = len(result.reconstruction.images)
        trials.append(trial)
        found.append((trial, result))
        if stop_on_two_motions and trial.check is not None and trial.check.two_motions:
            why = f"{trial.label}: {trial.check.reason}"
            return Choice(result, trial, trials, why, photos.get(False), seconds=time.perf_counter() - started)
        if cfg.run_check:
            _compare_new(found, matched(prior.masks is not None), cfg.check)
        best = _best(found)
        vouched, disputed = _standing(*best)
        if best[0].eligible and len(vouched) >= max(wanted, 1) and not disputed:
            why = _why_kept(best, trials, len(names))
            return Choice(best[1], best[0], trials, why, photos.get(False), vouched, time.perf_counter() - started)
    if not found:
        raise WildsplatError("no camera method gave a model: " + "; ".join(_trial_line(t) for t in trials))
    best_trial, best_result = _best(found)
    if best_trial.eligible:
        why = _why_kept((best_trial, best_result), trials, len(names))
    else:
        why = "no model passed the pose check: " + "; ".join(_trial_line(t) for t in trials)
    vouched = _standing(best_trial, best_result)[0]
    return Choice(best_result, best_trial, trials, why, photos.get(False), vouched, time.perf_counter() - started)


def _compare_new(found: list[tuple[Trial, SolverResult]], photos: PairMatches, cfg: PoseCheckConfig) -> None:
    """The last model of ``found`` compared with each earlier eligible model of another method, both
    ways, for those whose check is not conclusive (``Trial.comparisons`` stay in the order tried);
    ``photos`` (inside the masks, when there are masks: the object is what matters) settle the
    images two models disagree on."""
    new, new_result = found[-1]
    if not new.eligible:
        return
    for old, old_result in found[:-1]:
        if old.method == new.method or not old.eligible:
            continue
        for trial, mine, other, theirs in ((old, old_result, new, new_result), (new, new_result, old, old_result)):
            if not trial.conclusive:
                c = compare_models(mine.reconstruction, theirs.reconstruction, other.label, photos, cfg)
                if c is not None:
                    trial.comparisons.append(c)


def _standing(trial: Trial, result: SolverResult) -> tuple[list[str], set[str]]:
    """The images vouched for: all of a conclusive pass (or of a model not checked), else those on
    which another method's model agrees with this one or loses to it on the photos; and the
    images disputed: lost to another model and vouched for by none."""
    if trial.conclusive:
        return sorted(result.reconstruction.image_by_name()), set()
    vouched = {n for c in trial.comparisons for n in c.agreeing + c.won}
    return sorted(vouched), {n for c in trial.comparisons for n in c.lost} - vouched


def _best(found: list[tuple[Trial, SolverResult]]) -> tuple[Trial, SolverResult]:
    """Eligible models first; then the most images vouched for; then the fewest disputed; then
    passed over not judged, the most images, the fewest disagreeing photo pairs, the earliest tried."""

    def rank(k: int) -> tuple[Any, ...]:
        trial, result = found[k]
        vouched, disputed = _standing(trial, result)
        passed = trial.check is None or trial.check.passed
        return trial.eligible, len(vouched), -len(disputed), passed, trial.registered, -_disagreeing(trial), -k

    return found[max(range(len(found)), key=rank)]


def _why_kept(kept: tuple[Trial, SolverResult], trials: list[Trial], total: int) -> str:
    trial, result = kept
    if trial.check is None:
        why = f"{trial.label} registered {trial.registered} of {total} images"
    elif trial.conclusive:
        why = f"{trial.label} registered {trial.registered} of {total} images and passed the pose check ({trial.check.reason})"
    else:
        verdict = "passed the pose check" if trial.check.passed else "could not be judged by the pose check"
        why = f"{trial.label} registered {trial.registered} of {total} images and {verdict} ({trial.check.reason})"
        vouched = len(_standing(trial, result)[0])
        if vouched:
            why += f"; {vouched} of its images are vouched for by another method's model ({_comparison_lines(trial)})"
        else:
            why += "; no other method's model agrees with it: its cameras are unconfirmed"
    others = [t for t in trials if t is not trial]
    if others:
        why += "; other tries: " + "; ".join(_trial_line(t) for t in others)
    return why


def _disagreeing(trial: Trial) -> float:
    return 0.0 if trial.check is None else float(trial.check.figures.get("disagreeing_fraction", 1.0))


def _comparison_lines(trial: Trial) -> str:
    lines = []
    for c in trial.comparisons:
        line = f"{c.other}: agrees on {len(c.agreeing)} of {len(c.agreeing) + len(c.won) + len(c.lost)} shared"
        if c.won or c.lost:
            line += f", the photos favour this model on {len(c.won)} of the other {len(c.won) + len(c.lost)}"
        lines.append(f"{line}, relative rotations {c.rotation_deg_median:.1f} deg apart (median)")
    return "; ".join(lines)


def _trial_line(t: Trial) -> str:
    if t.error is not None:
        return f"{t.label}: no model ({t.error})"
    verdict = "" if t.check is None else "passed" if t.check.passed else "failed" if t.check.judged else "could not judge it"
    check = "" if t.check is None else f", check {verdict}: {t.check.reason}"
    return f"{t.label}: {t.registered} images in {t.seconds:.0f} s{check}"
