"""A reference-free check of solved cameras: do the photos' own two-view geometries agree?

Registration counts and reprojection errors are computed on the matches a solver kept, so a
model that is wrong in a self-consistent way passes them: COLMAP's global mapper poses all 50
frames of fox at 0.46 px and 75 degrees from the reference (docs/BENCHMARKS.md). This check
does not trust the solver's matches. It matches the registered images afresh (SIFT, ratio
test, every pair up to a budget), fits an essential matrix to each pair with the model's own
intrinsics, and compares that relative pose with the model's: the share of the pair's own inliers
that the model's epipolar geometry explains too. A pair disagrees when the model explains
less than half; or less than 80% when the pair's own pose, which then explains nearly all of its
matches, turns from the model's by more than 5 degrees (a near-planar pair's matches fit more
than one pose: on 10 fox views our SfM posed a frame 72 degrees off, and the model explained 50.5%
of its only checked pair's inliers). An image is contradicted when most of its pairs disagree.

A model passes when the pairs between its other images agree: its contradicted images (a quarter at
most) are then the ones it placed wrong, and the caller leaves them out. On fox, COLMAP's global
mapper once posed one frame of 50 far off (13% ATE over all 50, 0.15% over the 49 others), and
once ten (24%, and 0.15% over the 40 others).

Images in no checked pair (too few matches with any other) are counted, not judged. A pass on
fewer than 1.5 checked pairs per image is not conclusive: sparse views leave too few pairs for a
model that is wrong in a self-consistent way to contradict, so ``compare_models`` asks a second
method's model instead (``cameras.solve_checked``). On 5 evenly spaced fox views, our SfM's 4
images once passed on the 3 pairs of 3 of them and were 41 degrees off, and COLMAP global's 5
passed on 5 pairs between 4 of them, the fifth 64 degrees off.

It also looks for a second rigid motion in each pair: an essential matrix fitted to the
matches that the pair's first one leaves out. A turntable's object turning against its
background, or any part of a capture that moves against the rest, is a motion that no single
set of poses explains, and the first essential matrix (the background's, where it holds the
most matches) would agree with a model posed by the background. Such a capture is flagged
instead of passed, whatever the model. Share of the checked pairs with a second motion (the
defaults below, whole photos): ethiopian_head (a turntable) 8.0%, 6.8% and 10.6% with the
models of our SfM, COLMAP and COLMAP global; fox 0.9-1.8% (21 models), dtu24 1.0%, sceaux 0%.
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wildsplat.errors import check_range
from wildsplat.executor import Executor
from wildsplat.geometry import rotation_angle_deg
from wildsplat.interrupt import cores, thread_map
from wildsplat.metrics import relative_pose_errors
from wildsplat.reconstruction import Image, Reconstruction
from wildsplat.sfm.features import FeatureConfig, Features, MatchConfig, extract_features, match_pairs, seed_opencv
from wildsplat.sfm.verify import relative_pose, sampson_distances

log = logging.getLogger(__name__)

Array = NDArray[np.float64]


@dataclass(frozen=True)
class PoseCheckConfig:
    min_inliers: int = 40
    """Inliers a pair's own essential matrix needs for the pair to be checked (below it the
    matches of a wrong pair can fit a random essential matrix)."""
    max_error_px: float = 2.0
    """Epipolar inlier threshold, for the pair's essential matrix and the model's alike."""
    min_explained: float = 0.5
    """A pair disagrees with the model when the model's epipolar geometry explains less than this
    fraction of what the pair's own essential matrix explains (fox: own SfM 0.4% of 566 pairs below
    0.5, COLMAP global's wrong model 20%)."""
    min_explained_turned: float = 0.8
    """A pair whose own relative rotation is more than ``agree_rotation_deg`` from the model's, and
    whose own pose is decisive (``decisive_share``), also disagrees when the model explains less
    than this fraction of its inliers: the two poses cannot both be right, and where the pair's is
    the wrong one (a near-planar pair, whose matches fit more than one pose) the right model
    explains as much as it or nearly (45 models of fox, dtu24 and ethiopian_head, 2,451 pairs
    right: 0.93 at the least on the decisive pairs so turned; 5 of 29 wrong pairs caught beyond
    ``min_explained``, among them the only pair of a frame of 10 fox views that our SfM posed
    72 degrees off, at 0.505; docs/BENCHMARKS.md)."""
    decisive_share: float = 0.8
    """A pair's own pose is decisive when its inliers are at least this share of its matches; with
    more outliers its essential matrix may be fitted to them (the same pairs: 9 right ones turned
    and explained below 0.8, all at 0.61-0.74 with their own poses 38-112 degrees off; the 5 wrong
    ones caught at 0.86-0.93)."""
    max_disagreeing: float = 0.01
    """The model fails when more than this fraction of the checked pairs between its
    uncontradicted images disagree (right models measured at 0-0.36%: fox, dtu24, sceaux and
    every passing model of the 2026-12-17 bench; a wrong COLMAP global model of fox, 15.6% ATE
    without its 10 contradicted frames, at 2.0% of 409 pairs)."""
    max_contradicted: float = 0.25
    """The model also fails when more than this fraction of its images are contradicted (most of
    their pairs disagree): beyond it the agreeing majority is too small to trust."""
    min_pairs: int = 3
    """With fewer checked pairs the check cannot judge the model, and does not pass it."""
    conclusive_pairs_per_image: float = 1.5
    """A pass is conclusive with at least this many checked pairs between the images it keeps, per
    image; it vouches then for all of the model's images (right models: 16 synthetic views 2.3,
    10 fox views 2.0, ethiopian_head inside its masks 1.9, 5 sceaux views 1.6; passing wrong ones,
    on 5 fox and ethiopian_head views, 1.0, 41 to 177 degrees off; 3 views give at most 1.0)."""
    agree_rotation_deg: float = 5.0
    """Two models agree on an image pair when their relative rotations differ by at most this many
    degrees (right models of 5 and 10 dtu24, fox and sceaux views: at most 4.9 degrees from each
    other and 5.9 from the reference; wrong ones 11-177 degrees, medians over their pairs) and
    ``agree_direction_deg`` holds."""
    agree_direction_deg: float = 10.0
    """Two models that agree on an image pair also put the direction from one camera centre to the
    other within this many degrees (right models: at most 5.8 degrees from each other, 6.4 from the
    reference)."""
    second_motion_inliers: int = 30
    """A pair holds a second motion when the matches its first essential matrix leaves out fit a
    second one with at least this many inliers, ``second_motion_share`` of the first one's, whose
    rotation differs from the first one's by more than ``second_motion_deg``."""
    second_motion_share: float = 0.2
    """A second motion's inliers as a fraction of the first one's, at least."""
    second_motion_deg: float = 2.0
    """Degrees by which a second motion's rotation differs from the first one's, at least."""
    max_second_motion_pairs: float = 0.04
    """A capture with more such pairs among the checked ones has two motions."""
    max_pairs: int = 1500
    """Pairs matched at most (a seeded random sample of all pairs beyond it)."""
    threads: int = -1
    """Threads of the pairs' matching and verification; -1 uses every core."""
    seed: int = 0
    """Seed of the sample of pairs beyond ``max_pairs``."""

    def __post_init__(self) -> None:
        check_range("max_pairs", self.max_pairs, 1)
        check_range("min_inliers", self.min_inliers, 5)
        check_range("max_error_px", self.max_error_px, 0, low_open=True)
        shares = ("min_explained", "min_explained_turned", "decisive_share", "max_disagreeing", "max_contradicted")
        for name in (*shares, "second_motion_share", "max_second_motion_pairs"):
            check_range(name, getattr(self, name), 0, 1)
        check_range("min_pairs", self.min_pairs, 1)
        check_range("conclusive_pairs_per_image", self.conclusive_pairs_per_image, 0)
        check_range("agree_rotation_deg", self.agree_rotation_deg, 0, 180, low_open=True)
        check_range("agree_direction_deg", self.agree_direction_deg, 0, 180, low_open=True)
        check_range("second_motion_inliers", self.second_motion_inliers, 5)
        check_range("second_motion_deg", self.second_motion_deg, 0)


@dataclass
class PairMatches:
    """Putative matches of the photos, independent of any model (computed once, checked against many)."""

    names: list[str]
    features: list[Features]
    matches: dict[tuple[int, int], NDArray[np.int64]]


@dataclass
class PoseCheck:
    passed: bool
    reason: str
    figures: dict[str, Any] = field(default_factory=dict)
    contradicted: list[str] = field(default_factory=list)
    """Images most of whose pairs disagree: a passing model is right without them."""
    judged: bool = True
    """False when too few pairs could be checked to judge the model either way."""
    two_motions: bool = False
    """Failed because too many pairs hold a second rigid motion (a turntable, say)."""
    conclusive: bool = True
    """A pass with enough checked pairs per image to stand alone
    (``PoseCheckConfig.conclusive_pairs_per_image``)."""

    def as_dict(self) -> dict[str, Any]:
        return {
            "passed": self.passed,
            "judged": self.judged,
            "conclusive": self.passed and self.conclusive,
            "reason": self.reason,
            **self.figures,
            "contradicted_images": self.contradicted,
        }


CHECK_FEATURES = FeatureConfig(kind="sift")
CHECK_MATCHING = MatchConfig()
"""How the check's photos are matched: SIFT at the defaults, ratio test and mutual check."""


def check_pairs(n: int, cfg: PoseCheckConfig) -> list[tuple[int, int]]:
    """The pairs of ``n`` photos that the check matches: all, or ``cfg.max_pairs`` of them drawn with ``cfg.seed``."""
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    if len(pairs) > cfg.max_pairs:
        rng = np.random.default_rng(cfg.seed)
        pairs = sorted(pairs[k] for k in rng.choice(len(pairs), cfg.max_pairs, replace=False))
    return pairs


def match_photos(
    image_dir: Path,
    names: list[str],
    cfg: PoseCheckConfig = PoseCheckConfig(),
    progress: bool = True,
    mask_dir: Path | None = None,
    executor: Executor | None = None,
) -> PairMatches:
    """SIFT features (inside the masks of ``mask_dir``, when given) and ratio-test matches of
    ``names`` (``check_pairs``), on ``executor`` (None: ``cfg.threads`` here)."""
    executor = executor or Executor(workers=cores(cfg.threads))
    features = extract_features(image_dir, names, CHECK_FEATURES, progress=progress, mask_dir=mask_dir, executor=executor)
    pairs = check_pairs(len(names), cfg)
    return PairMatches(names, features, match_pairs(features, pairs, CHECK_MATCHING, progress=progress, executor=executor))


def photos_of_solver(
    names: list[str],
    features: list[Features],
    matched: list[tuple[int, int]],
    matches: dict[tuple[int, int], NDArray[np.int64]],
    feature_cfg: FeatureConfig,
    match_cfg: MatchConfig,
    cfg: PoseCheckConfig = PoseCheckConfig(),
) -> PairMatches | None:
    """What ``match_photos`` would make, taken from a solver that extracted ``features`` of the
    same images (the same masks) and matched the pairs ``matched`` into ``matches``, when it did so
    with the check's settings and matched every pair the check needs; None otherwise. Our SfM on
    fox's 50 frames makes the same 1,225 pairs' matches that the check made again (25-29 s -> 19 s a run)."""
    if feature_cfg != CHECK_FEATURES or match_cfg != CHECK_MATCHING:
        return None
    wanted = check_pairs(len(names), cfg)
    if not set(wanted) <= set(matched):
        return None
    return PairMatches(names, features, {p: matches[p] for p in wanted if p in matches})


def _pair_rays(
    rec: Reconstruction, by_name: dict[str, Image], photos: PairMatches, p: tuple[int, int], cfg: PoseCheckConfig
) -> tuple[Array, Array, float, Array, Array]:
    """The matches of pair ``p`` as rays of the model's cameras (``by_name``: its images by name),
    the epipolar threshold in ray units, and the model's relative pose (R, t) from the first image
    to the second."""
    a, b = (by_name[photos.names[k]] for k in p)
    ca, cb = rec.cameras[a.camera_id], rec.cameras[b.camera_id]
    m = photos.matches[p]
    with np.errstate(all="ignore"):  # a strong distortion diverges far out: those rays are dropped
        r1 = ca.pixels_to_rays(photos.features[p[0]].keypoints[m[:, 0]])
        r2 = cb.pixels_to_rays(photos.features[p[1]].keypoints[m[:, 1]])
    finite = np.isfinite(r1).all(1) & np.isfinite(r2).all(1)
    R_model = b.R @ a.R.T
    return r1[finite], r2[finite], cfg.max_error_px / math.sqrt(ca.focal[0] * cb.focal[0]), R_model, b.tvec - R_model @ a.tvec


def _explained(R: Array, t: Array, r1: Array, r2: Array, threshold: float) -> NDArray[np.bool_]:
    """The ray pairs that the relative pose (R, t) explains: on their epipolar lines, or, for a pure
    rotation, where R takes the one ray onto the other."""
    if np.linalg.norm(t) < 1e-12:
        turned = r1 @ R.T
        cos = (turned * r2).sum(1) / (np.linalg.norm(turned, axis=1) * np.linalg.norm(r2, axis=1))
        return np.arccos(np.clip(cos, -1.0, 1.0)) <= threshold
    return np.abs(sampson_distances(R, t, r1, r2)) <= threshold


def _explained_count(
    rec: Reconstruction, by_name: dict[str, Image], photos: PairMatches, p: tuple[int, int], cfg: PoseCheckConfig
) -> int:
    r1, r2, threshold, R, t = _pair_rays(rec, by_name, photos, p, cfg)
    return int(_explained(R, t, r1, r2, threshold).sum())


def check_poses(rec: Reconstruction, photos: PairMatches, cfg: PoseCheckConfig = PoseCheckConfig()) -> PoseCheck:
    """Compare the relative poses of ``rec`` with the essential matrices of ``photos``' pairs."""
    by_name = rec.image_by_name()
    todo = [p for p in photos.matches if photos.names[p[0]] in by_name and photos.names[p[1]] in by_name]

    def one(p: tuple[int, int]) -> tuple[float, float, bool, bool] | None:
        """The share of the pair's own inliers the model explains, the rotation between the
        two, whether the pair holds a second motion, and whether the pair disagrees."""
        seed_opencv(*p)
        r1, r2, threshold, R_model, t_model = _pair_rays(rec, by_name, photos, p, cfg)
        pose = relative_pose(r1, r2, threshold)
        if pose is None or pose[2].sum() < cfg.min_inliers:
            return None
        R, t, inl = pose
        left = np.abs(sampson_distances(R, t, r1, r2)) > threshold
        enough = max(cfg.second_motion_inliers, cfg.second_motion_share * inl.sum())
        second = relative_pose(r1[left], r2[left], threshold) if left.sum() >= enough else None
        two = second is not None and second[2].sum() >= enough and rotation_angle_deg(second[0] @ R.T) > cfg.second_motion_deg
        turn = rotation_angle_deg(R @ R_model.T)
        if np.linalg.norm(t_model) < 1e-12:  # the model says pure rotation: only the rotation can be compared
            return float(turn <= 2.0), turn, two, turn > 2.0
        explained = min(float(_explained(R_model, t_model, r1, r2, threshold).sum() / inl.sum()), 1.0)
        decisive = inl.sum() >= cfg.decisive_share * len(r1)
        turned = decisive and turn > cfg.agree_rotation_deg and explained < cfg.min_explained_turned
        return explained, turn, two, explained < cfg.min_explained or turned

    results = thread_map(one, todo, cores(cfg.threads))
    checked = [(p, r) for p, r in zip(todo, results, strict=True) if r is not None]
    two_motions = float(np.mean([r[2] for _, r in checked])) if checked else 0.0
    figures: dict[str, Any] = {
        "pairs_matched": len(todo),
        "pairs_checked": len(checked),
        "second_motion_pairs_fraction": round(two_motions, 4),
    }
    if two_motions > cfg.max_second_motion_pairs:
        reason = (
            f"{100 * two_motions:.1f}% of {len(checked)} image pairs hold a second rigid motion (at most "
            f"{100 * cfg.max_second_motion_pairs:.0f}% may), such as a turntable's object and its background, that "
            "no single set of poses explains; give object masks (--masks DIR, or --masks auto to mask the object by its "
            "motion) so that only the object is matched"
        )
        return PoseCheck(False, reason, figures, two_motions=True)
    if len(checked) < cfg.min_pairs:
        return PoseCheck(
            False,
            f"only {len(checked)} image pairs have {cfg.min_inliers} essential-matrix inliers to check "
            f"the poses with (at least {cfg.min_pairs} needed)",
            figures,
            judged=False,
        )
    explained = np.array([r[0] for _, r in checked])
    rotation = np.array([r[1] for _, r in checked])
    bad = np.array([r[3] for _, r in checked])
    votes: dict[str, list[bool]] = {}
    for (p, _), is_bad in zip(checked, bad, strict=True):
        for k in p:
            votes.setdefault(photos.names[k], []).append(bool(is_bad))
    contradicted = sorted(name for name, v in votes.items() if np.mean(v) > 0.5)
    wrong = set(contradicted)
    among_rest = np.array([not ({photos.names[k] for k in p} & wrong) for p, _ in checked])
    rest_bad = float(bad[among_rest].mean()) if among_rest.any() else 1.0
    figures.update(
        {
            "explained_median": round(float(np.median(explained)), 4),
            "disagreeing_fraction": round(float(bad.mean()), 4),
            "disagreeing_fraction_uncontradicted": round(rest_bad, 4),
            "rotation_difference_deg_median": round(float(np.median(rotation)), 3),
            "images_checked": len(votes),
            "images_unchecked": len(by_name) - len(votes),
            "images_contradicted": len(contradicted),
        }
    )
    listed = f"{', '.join(contradicted[:5])}{' ...' if len(contradicted) > 5 else ''}"
    if len(contradicted) > cfg.max_contradicted * len(votes):
        return PoseCheck(
            False,
            f"{len(contradicted)} of {len(votes)} images are contradicted by most of their pairs: {listed}",
            figures,
            contradicted,
        )
    if rest_bad > cfg.max_disagreeing:
        return PoseCheck(
            False,
            f"{100 * bad.mean():.1f}% of {len(checked)} image pairs disagree with the poses "
            f"({100 * rest_bad:.1f}% of those between uncontradicted images; the poses explain less "
            f"than {100 * cfg.min_explained:.0f}% of their two-view inliers, or less than "
            f"{100 * cfg.min_explained_turned:.0f}% turned more than {cfg.agree_rotation_deg:g} degrees from "
            f"their own; at most {100 * cfg.max_disagreeing:.0f}% may)",
            figures,
            contradicted,
        )
    reason = f"{100 * (1 - rest_bad):.1f}% of {int(among_rest.sum())} image pairs agree with the poses"
    if contradicted:
        reason += f", once the {len(contradicted)} image(s) that most of their pairs contradict are left out: {listed}"
    kept, pairs_kept = len(by_name) - len(contradicted), int(among_rest.sum())
    conclusive = pairs_kept >= cfg.conclusive_pairs_per_image * kept
    if not conclusive:
        reason += f" (not conclusive: {pairs_kept} checked pairs for {kept} images)"
    return PoseCheck(True, reason, figures, contradicted, conclusive=bool(conclusive))


def both_checks(whole: PoseCheck, inside: PoseCheck) -> PoseCheck:
    """A model solved from whole photos, judged against them and against the matches inside the
    object masks: the object's own two-view geometry overrules a background that moves
    otherwise (a turntable, where the photos' dominant motion is the background's). The check
    inside the masks counts only when it has enough pairs to judge, and alone when the whole
    photos have too few. A pass is conclusive when either check is (the whole photos of an object
    capture hold more pairs: 37 of the demo's 16 views against 9 inside the masks); not when the
    masks cannot judge (a turntable's whole photos pass by their background)."""
    if not whole.judged and inside.judged:
        return replace(
            inside,
            reason=f"inside the masks: {inside.reason}; whole photos: not judged ({whole.reason})",
            figures={**inside.figures, "whole_photos": whole.figures},
        )
    if not inside.judged:
        # The object's own geometry is unchecked: a turntable's whole photos pass by their background.
        return replace(
            whole,
            reason=f"{whole.reason}; inside the masks: not judged ({inside.reason})",
            figures={**whole.figures, "inside_masks": inside.figures},
            conclusive=False,
        )
    contradicted = set(whole.contradicted) | set(inside.contradicted)
    return PoseCheck(
        whole.passed and inside.passed,
        f"{whole.reason}; inside the masks: {inside.reason}",
        {**whole.figures, "inside_masks": inside.figures},
        sorted(contradicted),
        conclusive=whole.conclusive or inside.conclusive,
    )


@dataclass(frozen=True)
class ModelComparison:
    """Two models of the same photos, image by image: an image agrees when most of its pairs with
    the other shared images have the same relative pose in both (``PoseCheckConfig.agree_rotation_deg``
    and ``agree_direction_deg``); the relative poses need no alignment of the two models. Where
    they disagree, the photos decide: the model whose epipolar geometry explains more of the
    image's matches with the other shared images wins it."""

    other: str
    """The label of the model compared with."""
    agreeing: list[str]
    won: list[str]
    """Images the models disagree on, whose matches this model explains better."""
    lost: list[str]
    """Images the models disagree on, whose matches the other model explains as well or better."""
    rotation_deg_median: float
    direction_deg_median: float

    def as_dict(self) -> dict[str, Any]:
        return {
            "other": self.other,
            "images_shared": len(self.agreeing) + len(self.won) + len(self.lost),
            "images_agreeing": len(self.agreeing),
            "disagreeing_won": self.won,
            "disagreeing_lost": self.lost,
            "rotation_difference_deg_median": round(self.rotation_deg_median, 3),
            "direction_difference_deg_median": round(self.direction_deg_median, 3),
        }


def compare_models(
    a: Reconstruction, b: Reconstruction, other: str, photos: PairMatches, cfg: PoseCheckConfig = PoseCheckConfig()
) -> ModelComparison | None:
    """How ``b`` (labelled ``other``) agrees with ``a`` over the images both pose, the images they
    disagree on settled by the matches of ``photos``; None when they share fewer than two images.
    On 8 synthetic views our SfM placed 3 views 111-122 degrees off and passed the check on 5
    pairs; the pointmap pipeline's model, right, won those 3."""
    A, B = a.image_by_name(), b.image_by_name()
    names = sorted(set(A) & set(B))
    if len(names) < 2:
        return None
    rotation, direction = relative_pose_errors(
        np.stack([A[n].R for n in names]),
        np.stack([A[n].center for n in names]),
        np.stack([B[n].R for n in names]),
        np.stack([B[n].center for n in names]),
    )
    agree = (rotation <= cfg.agree_rotation_deg) & (direction <= cfg.agree_direction_deg)
    votes = np.zeros((len(names), 2))
    for (i, j), ok in zip(itertools.combinations(range(len(names)), 2), agree, strict=True):
        votes[[i, j], int(ok)] += 1
    agreeing = [n for n, (no, yes) in zip(names, votes, strict=True) if yes > no]
    index = {n: k for k, n in enumerate(photos.names)}
    shared = {index[n] for n in names if n in index}
    won: list[str] = []
    lost: list[str] = []
    for name in sorted(set(names) - set(agreeing)):
        pairs = [p for p in photos.matches if index.get(name) in p and set(p) <= shared]
        explained = [sum(_explained_count(model, images, photos, p, cfg) for p in pairs) for model, images in ((a, A), (b, B))]
        (won if explained[0] > explained[1] else lost).append(name)
    return ModelComparison(other, agreeing, won, lost, float(np.median(rotation)), float(np.median(direction)))
