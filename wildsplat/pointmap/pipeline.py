"""Method 2: images -> pairs -> pointmaps -> global alignment -> dense cloud, no SfM.

The source (classical stereo, or the DUSt3R network) predicts pointmaps at its own resolution;
the alignment runs on a coarse grid (long side ``align_size``) for speed; the dense cloud comes
from the full-resolution pointmaps, each image's from its most confident pair, carried into
the world by that pair's aligned similarity.
"""

from __future__ import annotations

import logging
import math
import re
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from wildsplat.errors import WildsplatError, check_range
from wildsplat.geometry import umeyama
from wildsplat.pointmap import AlignConfig, PairPointmaps
from wildsplat.pointmap.graph import GraphKind, make_pairs, pairs_by_matches
from wildsplat.pointmap.refine import RefineConfig, refine_poses
from wildsplat.pointmap.stereo import NOT_POSED, StereoConfig, StereoSource
from wildsplat.reconstruction import Camera, DenseCloud, Image, Reconstruction

if TYPE_CHECKING:
    from wildsplat.pointmap.align import Alignment

log = logging.getLogger(__name__)

Source = Literal["stereo", "dust3r"]


AUTO_COMPLETE = 20
"""``graph="auto"`` pairs every image with every other up to this many images."""


@dataclass(frozen=True)
class PointmapConfig:
    source: Source = "stereo"
    """``stereo``: offline dense stereo; ``dust3r``: the network, from a user-supplied checkpoint."""
    graph: str = "auto"
    """complete, swin-K, logwin-K, oneref (-R for reference image R), or (stereo) matches-K: each
    image with the K it shares the most verified matches with, after matching every pair. auto:
    complete up to ``AUTO_COMPLETE`` images, beyond (the complete graph's pairs grow as n^2: fox's
    50 frames would need 12.8 GB) matches-5 with the stereo source and swin-5 with DUSt3R."""
    align: AlignConfig = field(default_factory=AlignConfig)
    """The global alignment's optimisation (iterations, learning rate, schedule)."""
    align_size: int = 128
    """Long side of the grid the alignment runs on (the pointmaps are subsampled to it)."""
    focal: float | None = None
    """Known focal length in pixels of the input images, kept fixed; None: the stereo source
    uses the EXIF prior or estimates one from the fundamental matrices, the alignment of DUSt3R's
    pointmaps estimates one per image."""
    min_confidence: float | None = None
    """Pixels of the dense cloud need more than this confidence; None: 0 for stereo (every
    consistent pixel), 3 for DUSt3R (its demo's default)."""
    min_pair_coverage: float = 0.02
    """A pair whose pixels above ``min_confidence`` cover less of either image is dropped."""
    max_memory_gb: float = 8.0
    """Refuse graphs whose pointmaps and alignment would need more than this."""
    stereo: StereoConfig = field(default_factory=StereoConfig)
    """The stereo source: features, matching, verification and semi-global block matching of each pair."""
    refine: RefineConfig = field(default_factory=RefineConfig)
    """Stereo only: bundle adjustment of the aligned poses on the verified matches, then stereo
    and alignment again along the refined poses."""
    checkpoint: str | None = None
    """DUSt3R weights (.pth, Hugging Face folder or hub id); None reads WILDSPLAT_DUST3R_CHECKPOINT."""
    device: str = "auto"
    """DUSt3R's device: auto (CUDA when available), cpu or cuda."""
    precision: Literal["auto", "float32", "bfloat16"] = "auto"
    """DUSt3R's arithmetic; auto: bfloat16 on CUDA and on CPUs with AMX or AVX-512 BF16, else float32."""

    def __post_init__(self) -> None:
        check_range("align_size", self.align_size, 16)
        check_range("focal", self.focal, 0, low_open=True)
        check_range("min_confidence", self.min_confidence, 0)
        check_range("min_pair_coverage", self.min_pair_coverage, 0, 1)
        check_range("max_memory_gb", self.max_memory_gb, 0, low_open=True)


@dataclass
class PointmapResult:
    reconstruction: Reconstruction
    counts: dict[str, int]
    timings: dict[str, float]
    dropped: dict[str, str]
    """Pairs left out (``"a|b"`` by image name) and why."""
    unconnected: list[str]
    details: dict[str, Any]
    stages: dict[str, dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]]] = field(default_factory=dict)
    """Stereo with refinement: the world-to-camera ``R``, ``t`` by image name that the first
    alignment (``aligned``) and the bundle adjustment (``refined``) gave, before the second pass."""


def parse_graph(spec: str, n: int) -> list[tuple[int, int]]:
    """``complete``, ``swin-K``, ``logwin-K``, ``oneref`` or ``oneref-R`` to ordered pairs."""
    m = re.fullmatch(r"(complete|swin|logwin|oneref)(?:-(\d+))?", spec)
    if m is None:
        raise WildsplatError(f"unknown scene graph {spec!r}: use complete, swin-K, logwin-K, oneref[-R] or matches-K")
    kind: GraphKind = m.group(1)  # type: ignore[assignment]
    arg = int(m.group(2)) if m.group(2) else None
    if kind == "oneref":
        return make_pairs(n, kind, ref=arg or 0)
    return make_pairs(n, kind, k=arg or 3)


def estimate_pointmap_memory(num_pairs: int, source_hw: tuple[int, int], align_hw: tuple[int, int]) -> float:
    """Bytes: the full-resolution pointmaps and confidences of every pair (float32, both images)
    plus the alignment's tensors (about 12 float32 values per pair pixel: points, weights, the
    gathered world points, the mapped points and their gradients)."""
    full = num_pairs * 2 * source_hw[0] * source_hw[1] * 4 * 4
    align = num_pairs * 2 * align_hw[0] * align_hw[1] * 4 * 12
    return float(full + align)


def _subsample(p: PairPointmaps, f: int) -> PairPointmaps:
    s = slice(f // 2, None, f)
    return PairPointmaps(
        p.i,
        p.j,
        np.ascontiguousarray(p.pts_i[s, s]),
        np.ascontiguousarray(p.pts_j[s, s]),
        np.ascontiguousarray(p.conf_i[s, s]),
        np.ascontiguousarray(p.conf_j[s, s]),
    )


def _largest_component(n: int, pairs: list[PairPointmaps]) -> NDArray[np.bool_]:
    if not pairs:
        return np.zeros(n, bool)
    rows = [p.i for p in pairs]
    cols = [p.j for p in pairs]
    _, labels = connected_components(coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)), directed=False)
    touched = np.zeros(n, bool)
    touched[rows + cols] = True
    sizes = np.bincount(labels[touched], minlength=labels.max() + 1)
    return touched & (labels == int(np.argmax(sizes)))


@dataclass
class _Graph:
    """The pairs that go into the alignment, their images renumbered ``0..len(images)-1``."""

    pairs: list[PairPointmaps]
    images: list[int]
    """The images of the largest connected part, by input index."""
    dropped: dict[str, str]
    unconnected: list[str]


def _usable_graph(
    predicted: list[PairPointmaps],
    source_dropped: dict[tuple[int, int], str],
    names: list[str],
    min_conf: float,
    min_coverage: float,
    warn: bool,
) -> _Graph:
    """Drop pairs confident on too little of an image, keep the largest connected part; warn of
    both when ``warn``."""
    n = len(names)
    dropped = {f"{names[a]}|{names[b]}": why for (a, b), why in source_dropped.items()}
    kept = []
    for p in predicted:
        cover = min(float((p.conf_i > min_conf).mean()), float((p.conf_j > min_conf).mean()))
        if cover < min_coverage:
            dropped[f"{names[p.i]}|{names[p.j]}"] = f"too little confident overlap ({100 * cover:.1f}% of an image)"
        else:
            kept.append(p)
    firsts = {p.i for p in kept}
    kept = [p for p in kept if p.j in firsts]  # global alignment needs every image first in some pair
    if dropped and warn:
        if len(dropped) <= 10:
            listed = "; ".join(f"{k}: {v}" for k, v in sorted(dropped.items()))
        else:  # by reason, without the details in brackets: the pairs themselves are in summary.json
            reasons = Counter(v.split(" (")[0] for v in dropped.values())
            listed = "; ".join(f"{c} x {r}" for r, c in reasons.most_common()) + " (the pairs: summary.json)"
        log.warning("%d pair(s) dropped from the graph: %s", len(dropped), listed)
    member = _largest_component(n, kept)
    unconnected = [names[k] for k in range(n) if not member[k]]
    if member.sum() < 2:
        raise WildsplatError("no two images share a usable pair of pointmaps: the views do not overlap enough")
    if unconnected and warn:
        log.warning(
            "%d image(s) left out, no chain of usable pairs joins them to the largest group (%d images): %s",
            len(unconnected),
            int(member.sum()),
            ", ".join(unconnected),
        )
    images = [int(k) for k in np.flatnonzero(member)]
    index = {k: m for m, k in enumerate(images)}
    local = [
        PairPointmaps(index[p.i], index[p.j], p.pts_i, p.pts_j, p.conf_i, p.conf_j) for p in kept if member[p.i] and member[p.j]
    ]
    if warn and len(images) > 2 and len({(min(p.i, p.j), max(p.i, p.j)) for p in local}) == len(images) - 1:
        log.warning(
            "the usable pairs form a chain without loops: no pair's relative pose is checked by another, "
            "so an error in one goes unnoticed (more overlapping views help)"
        )
    return _Graph(local, images, dropped, unconnected)


def _align(graph: _Graph, focal: float | None, to_grid: float, factor: int, cfg: AlignConfig, progress: bool) -> Alignment:
    """Global alignment of the graph's pairs on the coarse grid (every ``factor``-th pixel);
    ``focal`` (input pixels, ``to_grid`` converts) is kept fixed when given."""
    from wildsplat.pointmap.align import global_align  # PyTorch loads here, not when the CLI starts

    if focal is not None:
        cfg = replace(cfg, focal=focal * to_grid)
    return global_align([_subsample(p, factor) for p in graph.pairs], len(graph.images), cfg, progress)


def _carry_over(
    refined: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]], aligned: list[str], al: Alignment
) -> dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """Poses of the images the refinement posed but the final alignment could not use (no
    usable pair), carried into the alignment's frame by the similarity that maps the refined
    camera centres onto the aligned ones of the images both have."""
    missing = [name for name in refined if name not in aligned]
    common = [m for m, name in enumerate(aligned) if name in refined]
    if not missing or len(common) < 3:
        return {}
    centre = {name: -R.T @ t for name, (R, t) in refined.items()}
    sim = umeyama(np.stack([centre[aligned[m]] for m in common]), np.stack([-al.R[m].T @ al.t[m] for m in common]))
    out = {}
    for name in missing:
        R = refined[name][0] @ sim.R.T  # a world turned by S turns a world-to-camera rotation by S^T
        out[name] = (R, -R @ sim.apply(centre[name][None])[0])
    return out


def resolve_graph(cfg: PointmapConfig, n: int) -> str:
    """The pair graph for ``n`` images: ``cfg.graph``, with ``auto`` made concrete."""
    if cfg.graph != "auto":
        return cfg.graph
    return "complete" if n <= AUTO_COMPLETE else "matches-5" if cfg.source == "stereo" else "swin-5"


def run_pointmaps(
    images: list[NDArray[np.uint8]],
    names: list[str],
    cfg: PointmapConfig = PointmapConfig(),
    focal_prior: float | None = None,
    progress: bool = True,
) -> PointmapResult:
    """Cameras (PINHOLE, at the images' size) and a dense coloured cloud from ``images``."""
    n = len(images)
    if n < 2:
        raise WildsplatError(f"the pointmap pipeline needs at least 2 images, got {n}")
    if len({im.shape for im in images}) > 1:
        raise WildsplatError("the pointmap pipeline needs images of one size; resize them or use 'wildsplat sfm'")
    h, w = images[0].shape[:2]
    cfg = replace(cfg, graph=resolve_graph(cfg, n))
    by_matches = re.fullmatch(r"matches(?:-(\d+))?", cfg.graph)
    if by_matches and cfg.source != "stereo":
        raise WildsplatError("--graph matches-K picks pairs by verified feature matches: it needs --source stereo")
    pairs = [] if by_matches else parse_graph(cfg.graph, n)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    source: Any
    if cfg.source == "dust3r":
        from wildsplat.pointmap.dust3r import Dust3rConfig, Dust3rSource  # torch-heavy and optional

        # PyTorch's thread count is the process's: the network takes the alignment's (--workers).
        net_cfg = Dust3rConfig(checkpoint=cfg.checkpoint, device=cfg.device, precision=cfg.precision, threads=cfg.align.threads)
        source = Dust3rSource(net_cfg)
    else:
        source = StereoSource(cfg.stereo, cfg.focal or focal_prior)
    timings["load"] = time.perf_counter() - t0
    if by_matches:  # timed as the source's matching
        source.match(images, make_pairs(n, "complete"), progress)
        counts = {p: g.num_inliers for p, g in source.geometries.items()}
        pairs = pairs_by_matches(n, counts, int(by_matches.group(1) or 5))
        if not pairs:
            raise WildsplatError(f"no two of the {n} images share verified matches: the views do not overlap")
    frame = source.frame((h, w))
    scale, (x0, y0), (sh, sw) = frame.scale, frame.corner, frame.size
    factor = max(1, math.ceil(max(sh, sw) / cfg.align_size))
    ah, aw = len(range(factor // 2, sh, factor)), len(range(factor // 2, sw, factor))
    need = estimate_pointmap_memory(len(pairs), (sh, sw), (ah, aw))
    if need > cfg.max_memory_gb * 2**30:
        raise WildsplatError(
            f"{len(pairs)} pairs would need about {need / 2**30:.1f} GB (limit {cfg.max_memory_gb:g} GB): "
            "use a sparser graph (--graph matches-5, swin-3 or logwin-3) or a smaller --align-size"
        )
    predicted = source.predict(images, pairs, progress)
    min_conf = cfg.min_confidence if cfg.min_confidence is not None else (3.0 if cfg.source == "dust3r" else 0.0)
    # The stereo source triangulated with its focal length: the alignment keeps it.
    known = source.focal if cfg.source == "stereo" else cfg.focal
    refine = cfg.source == "stereo" and cfg.refine.enabled
    graph = _usable_graph(predicted, getattr(source, "dropped", {}), names, min_conf, cfg.min_pair_coverage, not refine)
    al = _align(graph, known, scale / factor, factor, cfg.align, progress)
    details: dict[str, Any] = {}
    stages: dict[str, dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]]] = {}
    if refine:
        fixed = cfg.focal is not None  # an EXIF prior is a start, refined like the rest
        try:
            aligned = {k: (al.R[m], al.t[m]) for m, k in enumerate(graph.images)}
            refined = refine_poses(source.features, source.geometries, aligned, source.focal, not fixed, cfg.refine)
        except WildsplatError as exc:
            log.warning("pose refinement skipped, the aligned poses stand: %s", exc)
            graph = _usable_graph(predicted, source.dropped, names, min_conf, cfg.min_pair_coverage, True)
        else:
            details["refine"] = refined.stats
            stages = {
                "aligned": {names[k]: p for k, p in aligned.items()},
                "refined": {names[k]: p for k, p in refined.poses.items()},
            }
            timings["refine"] = refined.stats["seconds"]
            source.focal = refined.focal
            first = al.timings
            del predicted, graph  # the first pass's pointmaps (fox, 50 images: peak 6.8 GB with them, 5.8 without)
            first_dropped = source.dropped
            predicted = source.predict(images, pairs, progress, refined.poses)
            for p, why in source.dropped.items():  # the first pass knows why those images have no pose
                if why == NOT_POSED and p in first_dropped:
                    source.dropped[p] = first_dropped[p]
            graph = _usable_graph(predicted, source.dropped, names, min_conf, cfg.min_pair_coverage, True)
            al = _align(graph, source.focal, scale / factor, factor, cfg.align, progress)
            al.timings = {k: first[k] + al.timings[k] for k in al.timings}
    timings.update({f"pointmaps.{k}": v for k, v in source.timings.items()})
    timings.update({f"align.{k}": v for k, v in al.timings.items()})
    local, cams = graph.pairs, graph.images
    t0 = time.perf_counter()
    rec = Reconstruction()
    xyz, rgb, conf = [], [], []
    cx, cy = (x0 + sw / 2) / scale, (y0 + sh / 2) / scale
    extra = _carry_over(stages.get("refined", {}), [names[k] for k in cams], al)
    for name, (R, t) in extra.items():  # posed by the refinement, in no usable pair: no points
        cid = len(cams) + len(rec.cameras) + 1
        assert source.focal is not None
        rec.cameras[cid] = Camera(cid, "PINHOLE", w, h, np.array([source.focal, source.focal, cx, cy]))
        rec.images[cid] = Image.from_Rt(cid, name, cid, R, t)
    for m, k in enumerate(cams):
        f = float(al.focals[m]) * factor / scale
        rec.cameras[m + 1] = Camera(m + 1, "PINHOLE", w, h, np.array([f, f, cx, cy]))
        rec.images[m + 1] = Image.from_Rt(m + 1, names[k], m + 1, al.R[m], al.t[m])
        own = al.own[m]
        s, R, t = al.edges[own]
        keep = (local[own].conf_i > min_conf) & np.isfinite(local[own].pts_i).all(-1)
        xyz.append((s * local[own].pts_i[keep].astype(np.float64) @ R.T + t).astype(np.float32))
        rgb.append(frame.view(images[k])[keep])
        conf.append(local[own].conf_i[keep])
    rec.dense = DenseCloud(np.concatenate(xyz), np.concatenate(rgb), np.concatenate(conf).astype(np.float32))
    timings["dense"] = time.perf_counter() - t0
    counts = {
        "pairs_requested": len(pairs),
        "pairs_used": len(local),
        "pairs_dropped": len(pairs) - len(local),
        "images_registered": len(rec.images),
        "pointmap_pixels": int(sum(p.conf_i.size + p.conf_j.size for p in predicted)),
        "dense_points": len(rec.dense),
    }
    details.update(source=cfg.source, align_grid=[aw, ah], source_grid=[sw, sh], final_loss=al.losses[-1] if al.losses else None)
    if cfg.source == "stereo":
        details["focal_px"] = source.focal
        details["focal_source"] = source.focal_source
    if extra:
        details["posed_without_pointmaps"] = sorted(extra)
        log.warning(
            "%d image(s) posed by the refinement but in no usable pair (no dense points from them): %s",
            len(extra),
            ", ".join(sorted(extra)),
        )
    unconnected = [name for name in graph.unconnected if name not in extra]
    return PointmapResult(rec, counts, timings, graph.dropped, unconnected, details, stages)
