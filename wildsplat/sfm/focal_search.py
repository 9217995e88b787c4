"""Which intrinsics our SfM maps with when the photos do not say (no EXIF focal): the set is
mapped once per focal hypothesis (``focal_hypotheses``, by the incremental engine:
``map_hypotheses``, or the global one: ``global_models``) and ``best_hypothesis`` keeps the model
most starts converge to among those with plausible cameras. Sets too large to map once per focal
take the focal of the rotation cycles instead (``global_mapper.search_focal``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from wildsplat.ingest import default_focal
from wildsplat.sfm.features import Features, camera_sizes
from wildsplat.sfm.global_mapper import global_poses
from wildsplat.sfm.mapper import IncrementalMapper, MapperConfig
from wildsplat.sfm.model import Model, points_seen
from wildsplat.sfm.tracks import Tracks
from wildsplat.sfm.verify import TwoView, estimate_focal

Array = NDArray[np.float64]


def _score(model: Model) -> tuple[int, int]:
    return len(model.registered), int(model.valid.sum())


def _build_models(
    mapper: IncrementalMapper, num_images: int, cfg: MapperConfig, progress: bool, relaxed: bool
) -> tuple[list[Model], Model | None]:
    """Models, largest first, each from the images that earlier ones left out (started from pairs
    that meet the ``relaxed`` thresholds if so); and the first pair that no image joined by PnP (a
    model of two images), None when none."""
    models: list[Model] = []
    seed: Model | None = None
    allowed = np.ones(num_images, bool)
    for _ in range(3 * cfg.max_models):
        if len(models) == cfg.max_models or allowed.sum() < 2:
            break
        model = mapper.build(allowed, progress, relaxed)
        if model is None:
            break
        # A model of two images is a pair that could not grow; its images may join another model.
        if len(model.registered) >= 3 or num_images == 2:
            models.append(model)
            allowed[model.registered] = False
        elif seed is None:
            seed = model
    return sorted(models, key=_score, reverse=True), seed


def initial_intrinsics(
    features: list[Features], camera_of: NDArray[np.int64], geometries: dict[tuple[int, int], TwoView], priors: Array
) -> tuple[Array, list[str]]:
    """SIMPLE_RADIAL parameters per camera (the median of its images' EXIF focal ``priors`` where
    they have one), and where each focal came from."""
    intr, sources = [], []
    for c, (w, h) in enumerate(camera_sizes(features, camera_of).tolist()):
        members = np.flatnonzero(camera_of == c)
        guess = default_focal(w, h)
        known = priors[members][~np.isnan(priors[members])]
        focal, source = (float(np.median(known)) if len(known) else None), "exif"
        if focal is None:
            group = {int(k) for k in members} if len(members) > 1 else None
            same = [g for (i, j), g in geometries.items() if group is None or (i in group and j in group)]
            focal, source = estimate_focal(same, (w / 2, h / 2), guess), "fundamental matrices"
        if focal is None:
            focal, source = guess, "1.2 x max(W, H)"
        intr.append([focal, w / 2, h / 2, 0.0])
        sources.append(source)
    return np.array(intr), sources


def focal_hypotheses(
    features: list[Features], camera_of: NDArray[np.int64], intrinsics: Array, free: NDArray[np.bool_]
) -> list[Array]:
    """``intrinsics`` with the focal of every ``free`` camera set to 0.6 to 3.4 times its long side."""
    sizes = camera_sizes(features, camera_of)
    out = []
    for ratio in (0.6, 0.85, 1.2, 1.7, 2.4, 3.4):
        h = intrinsics.copy()
        h[free, 0] = ratio * sizes[free].max(axis=1)
        out.append(h)
    return out


def corner_distortion(model: Model, features: list[Features], camera_of: NDArray[np.int64]) -> Array:
    """Per camera of ``model``, how far its radial term moves the image corners, as a fraction of
    their distance from the principal point."""
    half = camera_sizes(features, camera_of) / 2
    return np.asarray(model.intrinsics[:, 3] * (half**2).sum(1) / model.intrinsics[:, 0] ** 2)


def same_model(a: Model, b: Model) -> bool:
    """The same images, and focals within 1%: two starts that converged to one model."""
    focals_agree = np.all(np.abs(a.intrinsics[:, 0] / b.intrinsics[:, 0] - 1) < 0.01)
    return sorted(a.registered) == sorted(b.registered) and bool(focals_agree)


def best_hypothesis(models: list[Model], features: list[Features], camera_of: NDArray[np.int64], cfg: MapperConfig) -> int:
    """Index of the hypotheses' model that ranks first: plausible cameras (``max_corner_distortion``),
    then most images, then most hypotheses reaching it (its images and focals within 1%), then
    most points. Few views rarely fix the focal: the right model is the one most starts converge to
    (5 dtu24 views, global engine: two of seven reach the right 4-image model, 0.73% ATE, where a
    model of 493 points reached from one start is 5.1% off)."""

    def key(m: Model) -> tuple[bool, int, int, int]:
        plausible = bool(np.all(np.abs(corner_distortion(m, features, camera_of)) <= cfg.max_corner_distortion))
        return plausible, len(m.registered), sum(same_model(m, o) for o in models), int(m.valid.sum())

    keys = [key(m) for m in models]
    return max(range(len(models)), key=lambda i: keys[i])


def map_hypotheses(
    features: list[Features],
    tracks: Tracks,
    geometries: dict[tuple[int, int], TwoView],
    camera_of: NDArray[np.int64],
    hypotheses: list[Array],
    cfg: MapperConfig,
    progress: bool,
    focal_prior: Array | None = None,
) -> list[Model]:
    """The models (largest first) of the intrinsics hypothesis whose largest model
    ``best_hypothesis`` ranks first, that largest model extended by ``IncrementalMapper.extend``;
    empty when no hypothesis makes a model. ``focal_prior``: per camera, NaN where none
    (``IncrementalMapper``).

    The models of PnP alone pick the hypothesis: counted with the images registered from pairs, a
    wrong model outranks right ones (10 ethiopian_head views: 4 images 7.7% off beat 3 at 0.27%).
    Only where no hypothesis grew beyond a pair do the pairs' extensions compete. Pairs that meet
    only the relaxed thresholds start models when no pair of any hypothesis meets the strict ones."""
    for relaxed in (False, True) if cfg.relaxed_start else (False,):
        found: list[tuple[IncrementalMapper, list[Model], Model | None]] = []
        for intr in tqdm(hypotheses, desc="focal hypotheses", disable=not progress or len(hypotheses) == 1, leave=False):
            mapper = IncrementalMapper(features, tracks, geometries, camera_of, intr, cfg, focal_prior)
            found.append((mapper, *_build_models(mapper, len(features), cfg, progress and len(hypotheses) == 1, relaxed)))
        if any(models or seed is not None for _, models, seed in found):
            break
    grown = [(mapper, models) for mapper, models, _ in found if models]
    if grown:
        mapper, models = grown[best_hypothesis([m[0] for _, m in grown], features, camera_of, cfg)]
        allowed = np.ones(len(features), bool)
        for other in models[1:]:
            allowed[other.registered] = False
        return sorted([mapper.extend(models[0], allowed), *models[1:]], key=_score, reverse=True)
    extended = [mapper.extend(seed, np.ones(len(features), bool)) for mapper, _, seed in found if seed is not None]
    extended = [m for m in extended if len(m.registered) >= 3]
    return [extended[best_hypothesis(extended, features, camera_of, cfg)]] if extended else []


def global_models(
    features: list[Features],
    tracks: Tracks,
    geometries: dict[tuple[int, int], TwoView],
    camera_of: NDArray[np.int64],
    hypotheses: list[Array],
    cfg: MapperConfig,
    progress: bool,
    threads: int,
    focal_prior: Array | None = None,
) -> tuple[list[Model], dict[str, int]]:
    """The global engine's model (a list of one, or empty) of the intrinsics hypothesis that
    ``best_hypothesis`` ranks first: rotation averaging and positioning of the view graph's
    largest component, then the adjustment rounds of ``adjust_given``; and that view graph's counts."""
    found: list[tuple[Model, dict[str, int]]] = []
    errors = (*[e for e in cfg.global_mapper.max_errors if e > cfg.max_error], cfg.max_error)
    for intr in tqdm(hypotheses, desc="focal hypotheses", disable=not progress or len(hypotheses) == 1, leave=False):
        poses = global_poses(features, tracks, geometries, camera_of, intr, cfg.global_mapper, threads)
        if poses is None:
            continue
        mapper = IncrementalMapper(features, tracks, geometries, camera_of, intr, cfg, focal_prior)
        model = mapper.adjust_given(poses.R, poses.t, poses.posed, errors)
        # A posed image whose observations the adjustment rejected has a pose nothing supports:
        # it leaves the model, as one that PnP could not register leaves the incremental one.
        seen = points_seen(model, tracks, len(features), supported=True)
        model.registered = [i for i in model.registered if seen[i] >= cfg.pnp_min_inliers]
        counts = {
            "view_graph_pairs": poses.pairs_used,
            "view_graph_pairs_dropped": poses.pairs_dropped,
            "view_graph_images": int(poses.posed.sum()),
        }
        found.append((model, counts))
    if not found:
        return [], {}
    model, counts = found[best_hypothesis([m for m, _ in found], features, camera_of, cfg)]
    return [model], counts
