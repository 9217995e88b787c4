"""Pointmaps + global alignment (the DUSt3R pipeline): pair graphs, pairwise pointmaps, alignment."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass
class PairPointmaps:
    """What a pointmap source returns for the ordered pair (i, j): both images' points in camera
    i's frame (``H x W x 3``, up to one unknown scale per pair) and per-pixel confidences."""

    i: int
    j: int
    pts_i: NDArray[np.float32]
    pts_j: NDArray[np.float32]
    conf_i: NDArray[np.float32]
    conf_j: NDArray[np.float32]
