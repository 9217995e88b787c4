"""The numba kernels of the plane sweep (``dense.py``), apart and imported where they run, so that
the modules which only read the dense settings (the command line does, at every start) do not load
numba (0.12-0.14 s).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray


@numba.njit(cache=True, nogil=True)
def insert_ncc(
    sums: NDArray[np.float32],
    warped: NDArray[np.float32],
    mean_r: NDArray[np.float32],
    var_r: NDArray[np.float32],
    best: NDArray[np.float32],
) -> None:
    """Each pixel's cross-correlation with one warped source (``sums``: the windows' mean of the
    source, of its square and of its product with the reference), inserted into the pixel's
    descending list of the best ``best.shape[0]`` sources' scores. (numba: the same in numpy
    makes eight temporaries per source and plane, half the sweep's time.)"""
    k, h, w = best.shape
    for y in range(h):
        for x in range(w):
            if warped[y, x] < 0:
                continue  # outside the source image
            ms = sums[y, x, 0]
            vs = max(sums[y, x, 1] - ms * ms, 0.0)
            v = (sums[y, x, 2] - mean_r[y, x] * ms) / np.sqrt(var_r[y, x] * vs + 1e-10)
            for i in range(k):
                if v > best[i, y, x]:
                    v, best[i, y, x] = best[i, y, x], v


@numba.njit(cache=True, nogil=True)
def keep_best_plane(
    best: NDArray[np.float32],
    d: int,
    s0: NDArray[np.float32],
    sm: NDArray[np.float32],
    sp: NDArray[np.float32],
    prev: NDArray[np.float32],
    idx: NDArray[np.int64],
) -> None:
    """Fold plane ``d``'s score (the mean of ``best``) into each pixel's best plane ``idx``, its
    score ``s0`` and its neighbours' scores ``sm`` and ``sp``; ``prev`` holds plane ``d - 1``'s
    scores on entry and plane ``d``'s on return."""
    k, h, w = best.shape
    for y in range(h):
        for x in range(w):
            score = 0.0
            for i in range(k):
                score += best[i, y, x]
            score /= k
            if idx[y, x] == d - 1:
                sp[y, x] = score
            if score > s0[y, x]:
                sm[y, x], s0[y, x], idx[y, x], sp[y, x] = prev[y, x], score, d, -1.0
            prev[y, x] = score


@numba.njit(cache=True, nogil=True, fastmath=True)
def plane_maps(
    a: NDArray[np.float64], c: NDArray[np.float64], inv: float, mx: NDArray[np.float32], my: NDArray[np.float32]
) -> None:
    """Where the plane of inverse depth ``inv`` takes each reference pixel in a source image, for
    ``cv2.remap``: the homography ``A + inv Ks t e3^T Kr^-1`` applied to the pixel ``p`` is
    ``a(p) + inv c`` (``a``: ``A p`` per pixel, ``(3, H, W)``; ``c = Ks t``, since ``e3^T Kr^-1 p = 1``).
    Pixels whose ray is parallel to the source's image plane map outside it. (``cv2.warpPerspective``
    does the same, but rounds a few coordinates differently with the number of threads it splits
    the image over, which made the depth maps depend on the load.)"""
    _, h, w = a.shape
    for y in range(h):
        for x in range(w):  # without branches, so that the loop vectorises (0.56 -> 0.32 ms at 512x384)
            z = a[2, y, x] + inv * c[2]
            ok = z != 0.0
            r = 1.0 / (z if ok else 1.0)
            mx[y, x] = (a[0, y, x] + inv * c[0]) * r if ok else -1.0
            my[y, x] = (a[1, y, x] + inv * c[1]) * r if ok else -1.0
