"""Multi-view tracks: connected components (union-find) of the verified matches of all images."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from wildsplat.sfm.features import Pair
from wildsplat.sfm.verify import TwoView


@dataclass
class Tracks:
    """Observations sorted by track: ``image[k]``, ``keypoint[k]`` belong to ``track[k]``."""

    image: NDArray[np.int64]
    keypoint: NDArray[np.int64]
    track: NDArray[np.int64]
    start: NDArray[np.int64]
    """Observations of track ``t`` are ``start[t]:start[t + 1]``."""
    num_conflicting: int
    """Tracks that had two keypoints in one image; those observations were dropped."""

    @property
    def num_tracks(self) -> int:
        return len(self.start) - 1

    def lengths(self) -> NDArray[np.int64]:
        return np.diff(self.start)


def _endpoints(num_keypoints: list[int], geometries: dict[Pair, TwoView]) -> tuple[NDArray[np.int64], ...]:
    """Every match's two keypoints as global indices (keypoints of all images numbered in a row),
    and where each image's keypoints start."""
    offset = np.concatenate([[0], np.cumsum(num_keypoints)]).astype(np.int64)
    a = np.concatenate([offset[i] + g.matches[:, 0] for (i, _), g in geometries.items()])
    b = np.concatenate([offset[j] + g.matches[:, 1] for (_, j), g in geometries.items()])
    return a, b, offset


def _tracks(node: NDArray[np.int64], comp: NDArray[np.int64], offset: NDArray[np.int64], conflicting: int) -> Tracks:
    """``Tracks`` of the global keypoints ``node`` grouped by their component label ``comp``:
    components with fewer than two observations are dropped."""
    image = np.searchsorted(offset, node, side="right") - 1
    order = np.lexsort((image, comp))
    node, image, comp = node[order], image[order], comp[order]
    _, counts = np.unique(comp, return_counts=True)
    keep_comp = counts >= 2
    keep = np.repeat(keep_comp, counts)
    node, image = node[keep], image[keep]
    counts = counts[keep_comp]
    track = np.repeat(np.arange(len(counts)), counts)
    start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return Tracks(image, node - offset[image], track, start, conflicting)


def _no_tracks() -> Tracks:
    empty = np.zeros(0, np.int64)
    return Tracks(empty, empty, empty, np.zeros(1, np.int64), 0)


def build_tracks(num_keypoints: list[int], geometries: dict[Pair, TwoView]) -> Tracks:
    """Join verified matches transitively into tracks.

    A component that holds two keypoints of one image cannot be a single 3D point; its
    observations in that image are dropped (both: we cannot tell which is right), and the
    track is kept when at least two images remain.
    """
    if not geometries:
        return _no_tracks()
    a, b, offset = _endpoints(num_keypoints, geometries)
    n = int(offset[-1])
    graph = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    used = np.zeros(n, bool)
    used[a] = used[b] = True
    node = np.flatnonzero(used)
    image = np.searchsorted(offset, node, side="right") - 1
    comp = label[node]
    # Drop every observation whose (component, image) occurs more than once.
    key = comp * len(num_keypoints) + image
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    dup = counts[inverse] > 1
    return _tracks(node[~dup], comp[~dup], offset, len(np.unique(comp[dup])))


def consistent_tracks(
    num_keypoints: list[int], geometries: dict[Pair, TwoView], costs: dict[Pair, NDArray[np.float64]]
) -> Tracks:
    """Tracks from matches joined best first (lowest ``costs``, one per match of each pair), where
    a match that would put two keypoints of one image into a track is left out instead of
    dropping the track's observations there (``build_tracks``): many matches per keypoint, as
    pose-guided matching finds, chain into large conflicting components that would lose most
    of their observations. ``num_conflicting`` counts the matches left out."""
    if not geometries:
        return _no_tracks()
    a, b, offset = _endpoints(num_keypoints, geometries)
    order = np.argsort(np.concatenate([costs[p] for p in geometries]), kind="stable")
    image_of = np.searchsorted(offset, np.arange(int(offset[-1])), side="right") - 1
    parent: dict[int, int] = {}
    images: dict[int, set[int]] = {}

    def root(x: int) -> int:
        while parent.get(x, x) != x:
            parent[x] = parent.get(parent[x], parent[x])
            x = parent[x]
        return x

    refused = 0
    for k in order:
        u, v = int(a[k]), int(b[k])
        ru, rv = root(u), root(v)
        if ru == rv:
            continue
        iu, iv = images.get(ru, {int(image_of[u])}), images.get(rv, {int(image_of[v])})
        if iu & iv:
            refused += 1
            continue
        if len(iu) < len(iv):
            ru, rv, iu, iv = rv, ru, iv, iu
        parent.setdefault(ru, ru)
        parent[rv] = ru
        images[ru] = iu | iv
        images.pop(rv, None)
    node = np.array(sorted(parent), np.int64)
    return _tracks(node, np.array([root(int(x)) for x in node], np.int64), offset, refused)
