"""Local features and descriptor matching for our own SfM.

SIFT (OpenCV) with RootSIFT descriptors, or ORB as the fast option. Matching keeps a
correspondence when it passes Lowe's ratio test and is the mutual nearest neighbour. Two
matchers give the same kind of answer: a FLANN kd-tree (approximate, for large feature sets)
and an exact brute-force search through one BLAS matrix product, which is faster while
``n1 * n2`` is small (a few thousand features per image, as at 512 px); ``auto`` picks by size.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

import cv2
import numpy as np
from numpy.typing import NDArray
from PIL import Image as PILImage

from wildsplat.errors import WildsplatError, check_range
from wildsplat.executor import Executor
from wildsplat.interrupt import thread_map
from wildsplat.reconstruction import OPENCV_TO_COLMAP_PIXEL

log = logging.getLogger(__name__)

Pair = tuple[int, int]
R = TypeVar("R")


@dataclass(frozen=True)
class FeatureConfig:
    kind: Literal["auto", "sift", "asift", "orb"] = "auto"
    """SIFT with RootSIFT descriptors; ASIFT (SIFT on affinely warped copies of the image, OpenCV's
    AffineFeature), which matches across wide baselines at several times the cost; ORB (binary,
    faster, less accurate). ``auto``: ASIFT up to ``asift_max_images`` images, SIFT beyond."""
    asift_max_images: int = 12
    """``auto`` takes ASIFT up to this many images: beyond, its cost outgrows what it adds to sets whose neighbours are close."""
    asift_max_tilt: int = 2
    """Largest simulated tilt; 2 gives about 8x the features of SIFT and 4-6x the verified matches
    between DTU views 20-40 degrees apart."""
    max_features: int = 8192
    """Feature budget per image (strongest responses kept)."""
    contrast_threshold: float = 0.02
    """SIFT peak threshold; OpenCV's default 0.04 finds about 20% fewer features and COLMAP's
    is lower still."""

    def __post_init__(self) -> None:
        check_range("asift_max_images", self.asift_max_images, 0)
        check_range("asift_max_tilt", self.asift_max_tilt, 1)
        check_range("max_features", self.max_features, 1)
        check_range("contrast_threshold", self.contrast_threshold, 0, low_open=True)


@dataclass(frozen=True)
class MatchConfig:
    ratio: float = 0.75
    """Lowe's ratio test on descriptor distances."""
    mutual: bool = True
    """Keep a match only when it is the nearest neighbour in both directions."""
    matcher: Literal["auto", "flann", "brute"] = "auto"
    """``auto``: exact brute force while n1*n2 <= ``brute_max``, else the FLANN kd-tree."""
    brute_max: int = 4_000_000
    """Largest ``n1 * n2`` (features of the two images) that ``auto`` matches by brute force."""
    flann_checks: int = 32
    """Leaves the kd-tree search visits per query (more: closer to exact, slower)."""
    pairs: Literal["auto", "exhaustive", "sequential", "retrieval"] = "auto"
    """``auto``: exhaustive up to ``exhaustive_max`` images; beyond, sequential with loop candidates
    for a video's frames, retrieval for photos."""
    exhaustive_max: int = 100
    """Most images that ``auto`` matches all pairs of."""
    window: int = 10
    """Sequential pairing: each frame with its next ``window`` frames."""
    loop_candidates: int = 5
    """Sequential pairing: extra pairs per frame with the most similar frames outside the window."""
    retrieval_neighbours: int = 20
    """Retrieval pairing: each image with the images most similar to it by VLAD (hloc's retrieval
    default is 20-50 neighbours): at most ``neighbours * n`` pairs instead of ``n * (n - 1) / 2``."""
    min_matches: int = 15
    """Fewest putative matches for a pair to go on to verification."""

    def __post_init__(self) -> None:
        check_range("ratio", self.ratio, 0, 1, low_open=True)
        check_range("brute_max", self.brute_max, 0)
        check_range("flann_checks", self.flann_checks, 1)
        check_range("exhaustive_max", self.exhaustive_max, 0)
        check_range("window", self.window, 1)
        check_range("loop_candidates", self.loop_candidates, 0)
        check_range("retrieval_neighbours", self.retrieval_neighbours, 1)
        check_range("min_matches", self.min_matches, 1)


@dataclass
class Features:
    keypoints: NDArray[np.float64]
    """``(N, 2)`` in COLMAP pixels."""
    descriptors: NDArray[np.float32] | NDArray[np.uint8]
    colors: NDArray[np.uint8]
    """``(N, 3)`` RGB at each keypoint."""
    size: tuple[int, int]


def camera_sizes(features: list[Features], camera_of: NDArray[np.int64]) -> NDArray[np.int64]:
    """``(cameras, 2)`` width and height of each camera: its first image's (on the features of
    ``model.on_camera_centres``, every image's)."""
    return np.array([features[int(np.flatnonzero(camera_of == c)[0])].size for c in range(int(camera_of.max()) + 1)])


def read_image(path: Path) -> NDArray[np.uint8]:
    """RGB image; a one-line error when the file is not an image."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise WildsplatError(f"cannot read image {path}")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def _detect(rgb: NDArray[np.uint8], kind: str, cfg: FeatureConfig, mask: NDArray[np.uint8] | None = None) -> Features:
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    detector: cv2.Feature2D
    if kind == "orb":
        detector = cv2.ORB.create(nfeatures=cfg.max_features)
    else:
        detector = cv2.SIFT.create(nfeatures=cfg.max_features, contrastThreshold=cfg.contrast_threshold)
        if kind == "asift":
            detector = cv2.AffineFeature.create(detector, maxTilt=cfg.asift_max_tilt, minTilt=0)
    kps, desc = detector.detectAndCompute(gray, mask)
    if desc is None or not kps:
        h, w = gray.shape
        dim, dtype = (32, np.uint8) if kind == "orb" else (128, np.float32)
        return Features(np.zeros((0, 2)), np.zeros((0, dim), dtype), np.zeros((0, 3), np.uint8), (w, h))  # type: ignore[arg-type]
    xy = np.array([k.pt for k in kps], dtype=np.float64)
    if kind != "orb":
        # RootSIFT (Arandjelovic & Zisserman 2012): L1-normalise then square-root, so that the
        # Euclidean distance compares descriptors like the Hellinger kernel.
        desc = np.sqrt(desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-7)).astype(np.float32)
    h, w = gray.shape
    ij = np.clip(np.round(xy).astype(int), 0, [w - 1, h - 1])
    colors = rgb[ij[:, 1], ij[:, 0]]
    return Features(xy + OPENCV_TO_COLMAP_PIXEL, np.asarray(desc), colors, (w, h))


def extract_features(
    image_dir: Path,
    names: list[str],
    cfg: FeatureConfig = FeatureConfig(),
    threads: int = 1,
    progress: bool = True,
    mask_dir: Path | None = None,
    large_dir: Path | None = None,
    executor: Executor | None = None,
) -> list[Features]:
    """Features of the images ``image_dir / name``, each read in the job that detects on it;
    only inside ``mask_dir / <name>.png`` (COLMAP's convention, non-zero = keep) where it exists.

    ``large_dir``: where it holds a larger copy of an image (``IngestConfig.feature_size``), the
    features are detected in that copy (the mask scaled up to it) and their keypoints scaled to
    the image in ``image_dir``. ``executor``: where the jobs run (None: ``threads`` threads here;
    a Ray cluster's workers must see these folders under the same paths)."""
    kind = _kind(cfg, len(names))
    jobs = [(image_dir, name, kind, cfg, mask_dir, large_dir) for name in names]
    return (executor or Executor(workers=threads)).map(_features_job, jobs, "features", progress)


def _features_job(
    image_dir: Path, name: str, kind: str, cfg: FeatureConfig, mask_dir: Path | None, large_dir: Path | None
) -> Features:
    mask = None if mask_dir is None else read_mask(mask_dir / f"{name}.png")
    large = None if large_dir is None else large_dir / name
    if large is None or not large.exists():
        return _detect(read_image(image_dir / name), kind, cfg, mask)
    with PILImage.open(image_dir / name) as working:
        size = working.size
    rgb = read_image(large)
    if mask is not None:
        mask = np.asarray(cv2.resize(mask, (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_NEAREST), np.uint8)
    found = _detect(rgb, kind, cfg, mask)
    # COLMAP pixels have their origin at the image corner, so a resize scales them.
    scale = np.array(size, dtype=np.float64) / found.size
    return Features(found.keypoints * scale, found.descriptors, found.colors, size)


def read_mask(path: Path) -> NDArray[np.uint8] | None:
    """A feature mask (255 inside, 0 outside) from a mask file, or None when there is none."""
    if not path.exists():
        return None
    raw = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if raw is None:
        raise WildsplatError(f"mask {path} is not a readable image")
    return np.where(raw > 0, 255, 0).astype(np.uint8)


def detect_features(
    images: list[NDArray[np.uint8]],
    cfg: FeatureConfig = FeatureConfig(),
    threads: int = 1,
    progress: bool = True,
    executor: Executor | None = None,
) -> list[Features]:
    """Features of RGB images already in memory; on ``executor`` (None: ``threads`` threads here)."""
    kind = _kind(cfg, len(images))
    return (executor or Executor(workers=threads)).map(_detect, [(im, kind, cfg) for im in images], "features", progress)


def _kind(cfg: FeatureConfig, n: int) -> str:
    """The detector for a set of ``n`` images."""
    if cfg.kind == "auto":
        return "asift" if n <= cfg.asift_max_images else "sift"
    return cfg.kind


def _ratio_mutual_brute(d1: NDArray[np.float32], d2: NDArray[np.float32], cfg: MatchConfig) -> NDArray[np.int64]:
    from wildsplat.sfm import match_kernels

    # Unit-norm descriptors: squared distance = 2 - 2 * similarity.
    first, s_a, s_b, col_row = match_kernels.nearest_two(d1 @ d2.T)
    rows = np.arange(len(d1))
    dist1 = np.sqrt(np.maximum(2 - 2 * s_a, 0))
    dist2 = np.sqrt(np.maximum(2 - 2 * s_b, 0))
    keep = dist1 < cfg.ratio * dist2
    if cfg.mutual:
        keep &= col_row[first] == rows
    return np.stack([rows[keep], first[keep]], axis=1)


class Matcher:
    """Matches pairs of images; FLANN indices are built once per image and reused."""

    def __init__(self, features: Mapping[int, Features] | Sequence[Features], cfg: MatchConfig) -> None:
        self.features = features
        self.cfg = cfg
        self._index: dict[int, cv2.flann.Index] = {}

    def flann(self, i: int) -> cv2.flann.Index:
        if i not in self._index:
            desc = self.features[i].descriptors
            params: dict[str, bool | int | float | str]
            if desc.dtype == np.uint8:
                params = {"algorithm": 6, "table_number": 6, "key_size": 12, "multi_probe_level": 1}
            else:
                params = {"algorithm": 1, "trees": 4}
            self._index[i] = cv2.flann.Index(desc, params)
        return self._index[i]

    def _knn(self, query: int, train: int) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        idx, dist = self.flann(train).knnSearch(self.features[query].descriptors, 2, params={"checks": self.cfg.flann_checks})
        return idx.astype(np.int64), dist.astype(np.float64)

    def uses_flann(self, i: int, j: int) -> bool:
        d1, d2 = self.features[i].descriptors, self.features[j].descriptors
        if d1.dtype == np.uint8 or self.cfg.matcher == "flann":
            return True
        return self.cfg.matcher == "auto" and len(d1) * len(d2) > self.cfg.brute_max

    def match(self, i: int, j: int) -> NDArray[np.int64]:
        """``(M, 2)`` keypoint indices ``(in i, in j)``."""
        d1, d2 = self.features[i].descriptors, self.features[j].descriptors
        if len(d1) < 2 or len(d2) < 2:
            return np.zeros((0, 2), np.int64)
        if not self.uses_flann(i, j):
            return _ratio_mutual_brute(d1, d2, self.cfg)  # type: ignore[arg-type]
        idx12, dist12 = self._knn(i, j)
        # The kd-tree reports squared L2 distances; the LSH index for ORB reports Hamming distances.
        ratio = self.cfg.ratio**2 if d1.dtype == np.float32 else self.cfg.ratio
        keep = dist12[:, 0] < ratio * dist12[:, 1]
        rows = np.flatnonzero(keep)
        cols = idx12[rows, 0]
        if self.cfg.mutual:
            idx21, _ = self._knn(j, i)
            back = idx21[cols, 0] == rows
            rows, cols = rows[back], cols[back]
        return np.stack([rows, cols], axis=1)


def _vlad(features: list[Features], clusters: int = 32, seed: int = 0) -> NDArray[np.float64]:
    """A VLAD global descriptor per image, for finding loop-closure candidates in a video."""
    rng = np.random.default_rng(seed)
    sample = np.concatenate([f.descriptors[rng.permutation(len(f.descriptors))[:300]] for f in features]).astype(np.float32)
    if len(sample) < clusters:
        return np.zeros((len(features), 1))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 1e-3)
    cv2.setRNGSeed(seed)
    _, _, centers = cv2.kmeans(sample, clusters, None, criteria, 1, cv2.KMEANS_PP_CENTERS)  # type: ignore[call-overload]
    out = np.zeros((len(features), clusters * sample.shape[1]))
    for n, f in enumerate(features):
        d = f.descriptors.astype(np.float32)
        if not len(d):
            continue
        nearest = np.argmin(((d[:, None, :] - centers[None]) ** 2).sum(-1), axis=1)
        v = np.zeros_like(centers)
        np.add.at(v, nearest, d - centers[nearest])
        v = np.sign(v) * np.sqrt(np.abs(v))  # power normalisation against bursty features
        out[n] = v.ravel() / max(float(np.linalg.norm(v)), 1e-12)
    return out


def select_pairs(features: list[Features], cfg: MatchConfig, video: bool = False) -> list[Pair]:
    """Image pairs to match: all pairs; for video frames a window plus loop candidates; or each
    image with its most similar images (retrieval)."""
    n = len(features)
    mode = cfg.pairs
    if mode == "auto":
        mode = "exhaustive" if n <= cfg.exhaustive_max else "sequential" if video else "retrieval"
    if mode == "exhaustive":
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    if mode == "retrieval":
        return retrieval_pairs(_vlad(features), cfg.retrieval_neighbours)
    pairs = {(i, j) for i in range(n) for j in range(i + 1, min(i + 1 + cfg.window, n))}
    if cfg.loop_candidates > 0 and n > cfg.window + 1:
        g = _vlad(features)
        sim = g @ g.T
        for i in range(n):
            far = [j for j in np.argsort(-sim[i]) if abs(int(j) - i) > cfg.window]
            pairs |= {(min(i, int(j)), max(i, int(j))) for j in far[: cfg.loop_candidates]}
    return sorted(pairs)


def retrieval_pairs(descriptors: NDArray[np.float64], neighbours: int) -> list[Pair]:
    """Each image paired with the ``neighbours`` images whose global ``descriptors`` (unit rows)
    are most similar to its own; a pair found from both sides counts once."""
    sim = descriptors @ descriptors.T
    np.fill_diagonal(sim, -np.inf)
    k = min(neighbours, len(sim) - 1)
    if k <= 0:
        return []
    # A stable sort, so that ties (images without descriptors) pair in name order.
    nearest = np.argsort(-sim, axis=1, kind="stable")[:, :k]
    return sorted({(min(i, int(j)), max(i, int(j))) for i in range(len(sim)) for j in nearest[i]})


def seed_opencv(*key: int) -> None:
    """Seed OpenCV's random generator from ``key`` (an image or a pair). It is per thread and
    drives FLANN's randomised trees and USAC's samples: seeding each job makes the results
    independent of the thread count and of what ran before in the process."""
    seed = 0
    for k in key:
        seed = seed * 1_000_003 + k + 1
    cv2.setRNGSeed(seed % 2**31)


def _match(matcher: Matcher, p: Pair) -> NDArray[np.int64]:
    seed_opencv(*p)
    return matcher.match(*p)


def match_pairs(
    features: list[Features],
    pairs: list[Pair],
    cfg: MatchConfig = MatchConfig(),
    threads: int = 1,
    progress: bool = True,
    executor: Executor | None = None,
) -> dict[Pair, NDArray[np.int64]]:
    """Putative matches of every pair with at least ``cfg.min_matches``; on ``executor`` (None:
    ``threads`` threads here)."""
    executor = executor or Executor(workers=threads)
    if executor.distributed:
        results = map_pair_chunks(executor, _match_chunk, pairs, features, lambda chunk: (cfg, chunk), "matching", progress)
    else:
        matcher = _matcher(features, pairs, cfg)
        results = thread_map(lambda p: _match(matcher, p), pairs, executor.workers, "matching", progress)
    return {p: m for p, m in zip(pairs, results, strict=True) if len(m) >= cfg.min_matches}


def _matcher(features: Mapping[int, Features] | Sequence[Features], pairs: list[Pair], cfg: MatchConfig) -> Matcher:
    matcher = Matcher(features, cfg)
    for i in sorted({k for p in pairs if matcher.uses_flann(*p) for k in p}):
        seed_opencv(i)
        matcher.flann(i)  # built up front: building indices from several threads is not safe
    return matcher


def _match_chunk(cfg: MatchConfig, pairs: list[Pair], *features: Features) -> list[NDArray[np.int64]]:
    matcher = _matcher(dict(zip(chunk_images(pairs), features, strict=True)), pairs, cfg)
    return [_match(matcher, p) for p in pairs]


def chunk_images(pairs: list[Pair]) -> list[int]:
    """The images a chunk of pairs touches, in order: the features its job receives."""
    return sorted({k for p in pairs for k in p})


def map_pair_chunks(
    executor: Executor,
    fn: Callable[..., list[R]],
    pairs: list[Pair],
    features: list[Features],
    args: Callable[[list[Pair]], tuple[Any, ...]],
    desc: str | None = None,
    progress: bool = False,
) -> list[R]:
    """``fn(*args(chunk), *features of chunk_images(chunk))`` for each chunk of ``pairs``
    (``pair_chunks``) on ``executor``, each call giving one result per pair of its chunk; the
    results in the order of ``pairs``. Every image's features go to the executor once."""
    chunks = pair_chunks(pairs)
    shared = [executor.put(f) for f in features]
    jobs = [(*args(chunk), *(shared[k] for k in chunk_images(chunk))) for chunk in chunks]
    found = executor.map(fn, jobs, desc, progress)
    by_pair = {p: r for chunk, rs in zip(chunks, found, strict=True) for p, r in zip(chunk, rs, strict=True)}
    return [by_pair[p] for p in pairs]


def pair_chunks(pairs: list[Pair], block: int = 8) -> list[list[Pair]]:
    """Pairs grouped by the blocks of ``block`` consecutive images their two images fall in: a
    job per group sends each image's features once per block of partners instead of once per
    pair (exhaustive pairs of 50 images: 28 jobs of 28-64 pairs)."""
    groups: dict[tuple[int, int], list[Pair]] = {}
    for i, j in pairs:
        groups.setdefault((i // block, j // block), []).append((i, j))
    return [groups[key] for key in sorted(groups)]
