"""Scene graphs: which ordered image pairs a pointmap source is asked for (both directions)."""

from __future__ import annotations

from typing import Literal

from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import minimum_spanning_tree

from wildsplat.errors import WildsplatError

GraphKind = Literal["complete", "swin", "logwin", "oneref"]


def make_pairs(n: int, kind: GraphKind = "complete", k: int = 3, ref: int = 0) -> list[tuple[int, int]]:
    """Symmetric ordered pairs over ``n`` images.

    ``complete``: all pairs (the default up to about 12 images); ``swin``: each image with the
    next ``k`` in a cyclic window; ``logwin``: offsets 1, 2, 4, ... below ``2^k``; ``oneref``:
    every image with image ``ref``.
    """
    if n < 2:
        raise WildsplatError(f"a scene graph needs at least 2 images, got {n}")
    edges: set[tuple[int, int]] = set()
    if kind == "complete":
        edges = {(i, j) for i in range(n) for j in range(i + 1, n)}
    elif kind == "swin":
        edges = {(min(i, (i + d) % n), max(i, (i + d) % n)) for i in range(n) for d in range(1, k + 1) if (i + d) % n != i}
    elif kind == "logwin":
        offsets = [2**e for e in range(k) if 2**e < n]
        edges = {(min(i, (i + d) % n), max(i, (i + d) % n)) for i in range(n) for d in offsets if (i + d) % n != i}
    elif kind == "oneref":
        if not 0 <= ref < n:
            raise WildsplatError(f"reference image {ref} is not among the {n} images")
        edges = {(min(ref, j), max(ref, j)) for j in range(n) if j != ref}
    else:
        raise WildsplatError(f"unknown scene graph {kind!r}")
    return sorted(edges | {(j, i) for i, j in edges})


def strongest_partners(n: int, counts: dict[tuple[int, int], int], k: int) -> set[tuple[int, int]]:
    """Unordered pairs: each of the ``n`` images with the ``k`` it shares the largest positive
    ``counts`` with (matches, points; by unordered pair ``(i, j)``, ``i < j``)."""
    edges: set[tuple[int, int]] = set()
    for i in range(n):
        mine = sorted(((c, p) for p, c in counts.items() if i in p and c > 0), reverse=True)
        edges |= {p for _, p in mine[:k]}
    return edges


def pairs_by_matches(n: int, matches: dict[tuple[int, int], int], k: int) -> list[tuple[int, int]]:
    """Symmetric ordered pairs: each image with the ``k`` images it shares the most verified
    matches with (``matches`` by unordered pair), plus a maximum spanning tree over those counts
    so that every image the matches reach stays joined. For photo sets in no useful order and
    for videos that come back to a view, where a window over the file order misses the pairs."""
    if n < 2:
        raise WildsplatError(f"a scene graph needs at least 2 images, got {n}")
    edges = strongest_partners(n, matches, k)
    if matches:
        rows, cols = zip(*matches, strict=True)
        weight = [-float(c) for c in matches.values()]  # scipy finds minimum trees
        tree = minimum_spanning_tree(coo_matrix((weight, (rows, cols)), shape=(n, n))).tocoo()
        edges |= {(int(min(a, b)), int(max(a, b))) for a, b in zip(tree.row, tree.col, strict=True)}
    return sorted(edges | {(j, i) for i, j in edges})
