"""Pointmaps + global alignment (the DUSt3R pipeline): pair graphs, pairwise pointmaps, alignment.

The types here load without PyTorch, so that the CLI can build configurations cheaply; the
alignment (``align.py``) and the DUSt3R inference (``dust3r.py``) import it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from PIL import Image as PILImage

from wildsplat.errors import check_range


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
class SourceFrame:
    """How a pointmap source sees an input image: resized by ``scale`` to ``resized`` (W, H), then
    cropped from ``corner`` (x, y) to ``size`` (H, W). Its pointmaps live on that crop's pixels."""

    scale: float
    resized: tuple[int, int]
    corner: tuple[int, int]
    size: tuple[int, int]

    def view(self, rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """The input image as the source sees it (Lanczos resize, then the crop)."""
        if (rgb.shape[1], rgb.shape[0]) != self.resized:
            rgb = np.asarray(PILImage.fromarray(rgb).resize(self.resized, PILImage.Resampling.LANCZOS))
        (x0, y0), (h, w) = self.corner, self.size
        return rgb[y0 : y0 + h, x0 : x0 + w]


@dataclass(frozen=True)
class AlignConfig:
    iterations: int = 300
    """Adam steps of the global alignment."""
    lr: float = 0.01
    """Adam's learning rate at the start; the schedule takes it down to 1e-6."""
    schedule: Literal["cosine", "linear"] = "cosine"
    """How the learning rate falls over the iterations: half a cosine, or a straight line."""
    focal: float | None = None
    """Known focal length in pixels (fixed); None estimates one per image."""
    threads: int = -1
    """PyTorch threads of the alignment (and of the DUSt3R network, which shares the process's count); -1 leaves PyTorch's own."""

    def __post_init__(self) -> None:
        check_range("iterations", self.iterations, 1)
        check_range("lr", self.lr, 0, low_open=True)
        check_range("focal", self.focal, 0, low_open=True)
