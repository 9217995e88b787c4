"""Pairwise pointmaps from the DUSt3R network (``dust3r_net``, loaded by ``dust3r_checkpoint``):
its input frames and batched inference, as a pointmap source of the pipeline.

This part is optional: the weights are non-commercial (CC BY-NC-SA), the user supplies them, and
nothing else in wildsplat needs these modules. ``torch`` is the only requirement; ``safetensors``
too for the Hugging Face folder layout.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from numpy.typing import NDArray
from tqdm import tqdm

from wildsplat.errors import WildsplatError
from wildsplat.pointmap import PairPointmaps, SourceFrame
from wildsplat.pointmap.dust3r_checkpoint import load_dust3r, resolve_checkpoint
from wildsplat.pointmap.dust3r_net import Dust3rNet


@dataclass(frozen=True)
class Dust3rConfig:
    checkpoint: str | None = None
    """``.pth`` file, Hugging Face folder or hub id; None reads ``WILDSPLAT_DUST3R_CHECKPOINT``."""
    long_side: int = 512
    """The network's input size: the published 512 models."""
    device: str = "auto"
    """auto: CUDA when available, else CPU."""
    precision: Literal["auto", "float32", "bfloat16"] = "auto"
    """auto: bfloat16 on CUDA and on CPUs with AMX or AVX-512 BF16 (4x faster here, pointmaps
    within about 0.3% of float32's), else float32."""
    threads: int = -1
    """PyTorch threads on the CPU; -1 leaves PyTorch's own."""


def _bf16_ok(device: torch.device) -> bool:
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())


def input_frame(shape: tuple[int, int], long_side: int = 512, patch: int = 16) -> SourceFrame:
    """How the network sees an image of ``shape`` (H, W): long side to ``long_side``, centre crop
    to multiples of ``patch`` (square images to 4:3, as the 512 models were trained)."""
    h, w = shape
    if max(h, w) < 2 * patch:
        raise WildsplatError(f"an image of {w}x{h} pixels is too small for the network (at least {2 * patch} on the long side)")
    scale = long_side / max(h, w)
    nw, nh = max(round(w * scale), patch), max(round(h * scale), patch)
    cw, ch = nw // patch * patch, nh // patch * patch
    if cw == ch and long_side >= 512:
        ch = cw * 3 // 4 // patch * patch
    return SourceFrame(scale, (nw, nh), ((nw - cw) // 2, (nh - ch) // 2), (ch, cw))


def prepare_image(rgb: NDArray[np.uint8], long_side: int = 512, patch: int = 16) -> tuple[torch.Tensor, SourceFrame]:
    """The network input (3, H, W) in [-1, 1] (Lanczos resize and crop of ``input_frame``), and the frame."""
    frame = input_frame((rgb.shape[0], rgb.shape[1]), long_side, patch)
    crop = np.ascontiguousarray(frame.view(rgb))
    return torch.from_numpy(crop).permute(2, 0, 1).float() / 127.5 - 1.0, frame


class Dust3rSource:
    """Pairwise pointmaps from the DUSt3R network: each image is encoded once, and both directions
    of a pair run through the decoders and heads as one batch of two."""

    def __init__(self, cfg: Dust3rConfig = Dust3rConfig(), net: Dust3rNet | None = None) -> None:
        self.cfg = cfg
        device = "cuda" if cfg.device == "auto" and torch.cuda.is_available() else ("cpu" if cfg.device == "auto" else cfg.device)
        self.device = torch.device(device)
        self.net = net.to(self.device).eval() if net is not None else load_dust3r(resolve_checkpoint(cfg.checkpoint), self.device)
        bf16 = cfg.precision == "bfloat16" or (cfg.precision == "auto" and _bf16_ok(self.device))
        self.dtype = torch.bfloat16 if bf16 else torch.float32
        self.timings: dict[str, float] = {}

    def frame(self, shape: tuple[int, int]) -> SourceFrame:
        return input_frame(shape, self.cfg.long_side, self.net.arch.patch_size)

    @torch.inference_mode()
    def predict(
        self, images: list[NDArray[np.uint8]], pairs: list[tuple[int, int]], progress: bool = True
    ) -> list[PairPointmaps]:
        """Pointmaps at the network's input resolution for every ordered pair in ``pairs``."""
        if self.cfg.threads > 0:
            torch.set_num_threads(self.cfg.threads)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.dtype == torch.bfloat16):
            return self._predict(images, pairs, progress)

    def _predict(self, images: list[NDArray[np.uint8]], pairs: list[tuple[int, int]], progress: bool) -> list[PairPointmaps]:
        t0 = time.perf_counter()
        needed = sorted({k for p in pairs for k in p})
        inputs = {k: prepare_image(images[k], self.cfg.long_side, self.net.arch.patch_size)[0] for k in needed}
        cache: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        for k in tqdm(needed, desc="DUSt3R encoder", disable=not progress, leave=False):
            tok, pos = self.net.encode(inputs[k][None].to(self.device))
            cache[k] = (tok, pos)
        self.timings["encode"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        wanted = set(pairs)
        done: dict[tuple[int, int], PairPointmaps] = {}
        unordered = sorted({(min(p), max(p)) for p in pairs})
        for a, b in tqdm(unordered, desc="DUSt3R pairs", disable=not progress, leave=False):
            dirs = [d for d in ((a, b), (b, a)) if d in wanted]
            same = inputs[a].shape == inputs[b].shape
            batches = [dirs] if same else [[d] for d in dirs]
            for batch in batches:
                f1 = torch.cat([cache[i][0] for i, _ in batch])
                p1 = torch.cat([cache[i][1] for i, _ in batch])
                f2 = torch.cat([cache[j][0] for _, j in batch])
                p2 = torch.cat([cache[j][1] for _, j in batch])
                i0, j0 = batch[0]
                hw1 = (int(inputs[i0].shape[1]), int(inputs[i0].shape[2]))
                hw2 = (int(inputs[j0].shape[1]), int(inputs[j0].shape[2]))
                dec1, dec2 = self.net.decode(f1, p1, f2, p2)
                pts1, conf1, pts2, conf2 = (t.float().cpu().numpy() for t in self.net.heads(dec1, dec2, hw1, hw2))
                for n, (i, j) in enumerate(batch):
                    done[(i, j)] = PairPointmaps(i, j, pts1[n], pts2[n], conf1[n], conf2[n])
        self.timings["pairs"] = time.perf_counter() - t0
        return [done[p] for p in pairs]
