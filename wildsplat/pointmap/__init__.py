"""Pointmaps + global alignment (the DUSt3R pipeline): pair graphs, pairwise pointmaps, alignment.

The types here load without PyTorch, so that the CLI can build configurations cheaply; the
alignment (``align.py``) and the DUSt3R network (``dust3r.py``) import it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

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


@dataclass(frozen=True)
class AlignConfig:
    iterations: int = 300
    lr: float = 0.01
    schedule: Literal["cosine", "linear"] = "cosine"
    focal: float | None = None
    """Known focal length in pixels (fixed); None estimates one per image."""
    threads: int = -1
