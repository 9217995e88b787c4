"""The DUSt3R network (Wang et al. 2024), our own inference code, loading the official checkpoints.

Architecture: a ViT encoder with 2D rotary positions (RoPE) shared by both images, two decoders
of cross-attention blocks (one per image, each attending to the other's tokens), and per image a
head (linear or DPT) that regresses a 3D point and a confidence per pixel, both images' points in
the first image's camera frame. Module and parameter names follow the official code so that its
state dicts load with no renaming; nothing here is imported from it.

This part is optional: the weights are non-commercial (CC BY-NC-SA), the user supplies them, and
nothing else in wildsplat needs this module. ``torch`` is the only requirement; ``safetensors``
too for the Hugging Face folder layout.
"""

from __future__ import annotations

import argparse
import ast
import json
import logging
import math
import os
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import nn
from tqdm import tqdm

from wildsplat.errors import WildsplatError
from wildsplat.pointmap import PairPointmaps, SourceFrame

log = logging.getLogger(__name__)

CHECKPOINT_ENV = "WILDSPLAT_DUST3R_CHECKPOINT"
GET_WEIGHTS = (
    "download DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth from https://github.com/naver/dust3r#checkpoints "
    "(non-commercial licence) and pass --checkpoint PATH or set " + CHECKPOINT_ENV
)
_PRETRAINING_ONLY = ("mask_token",)
"""Checkpoint entries that CroCo pretraining used and inference never reads."""


@dataclass(frozen=True)
class Dust3rArch:
    """The architecture, as the checkpoint's own config states it (defaults: ViT-Large encoder,
    ViT-Base decoder, DPT head, the published 512 model)."""

    enc_embed_dim: int = 1024
    enc_depth: int = 24
    enc_num_heads: int = 16
    dec_embed_dim: int = 768
    dec_depth: int = 12
    dec_num_heads: int = 12
    patch_size: int = 16
    mlp_ratio: float = 4.0
    head_type: str = "dpt"
    rope_freq: float = 100.0
    depth_mode: tuple[str, float, float] = ("exp", -math.inf, math.inf)
    conf_mode: tuple[str, float, float] = ("exp", 1.0, math.inf)
    norm_im2_in_dec: bool = True

    @classmethod
    def from_kwargs(cls, kw: dict[str, Any]) -> Dust3rArch:
        """From the constructor arguments of the official model class (``.pth`` args or config.json)."""
        if kw.get("output_mode", "pts3d") != "pts3d":
            raise WildsplatError(f"unsupported DUSt3R output_mode {kw['output_mode']!r} (only pts3d)")
        pos = str(kw.get("pos_embed", "RoPE100"))
        if not pos.startswith("RoPE"):
            raise WildsplatError(f"unsupported DUSt3R positional embedding {pos!r} (only RoPE)")
        if kw.get("patch_embed_cls", "PatchEmbedDust3R") not in ("PatchEmbedDust3R", "ManyAR_PatchEmbed"):
            raise WildsplatError(f"unsupported DUSt3R patch embedding {kw['patch_embed_cls']!r}")
        head = kw.get("head_type", "linear")
        if head not in ("linear", "dpt"):
            raise WildsplatError(f"unsupported DUSt3R head {head!r} (linear or dpt)")
        names = {f.name for f in fields(cls)}
        args: dict[str, Any] = {k: v for k, v in kw.items() if k in names}
        args["head_type"] = head
        args["rope_freq"] = float(pos[len("RoPE") :])
        for mode in ("depth_mode", "conf_mode"):
            if mode in args:
                name, lo, hi = args[mode]
                args[mode] = (str(name), float(lo), float(hi))
        if args.get("depth_mode", cls.depth_mode)[0] not in ("exp", "square", "linear"):
            raise WildsplatError(f"unsupported DUSt3R depth_mode {args['depth_mode']!r}")
        if args.get("conf_mode", cls.conf_mode)[0] not in ("exp", "sigmoid"):
            raise WildsplatError(f"unsupported DUSt3R conf_mode {args['conf_mode']!r}")
        if head == "dpt" and int(args.get("dec_depth", cls.dec_depth)) < 10:
            raise WildsplatError("a DPT head needs a decoder of at least 10 blocks")
        return cls(**args)

    def to_kwargs(self) -> dict[str, Any]:
        """The official constructor arguments (config.json of the Hugging Face layout)."""
        kw: dict[str, Any] = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "rope_freq"}
        kw.update(
            pos_embed=f"RoPE{self.rope_freq:g}",
            output_mode="pts3d",
            patch_embed_cls="PatchEmbedDust3R",
            depth_mode=list(self.depth_mode),
            conf_mode=list(self.conf_mode),
            img_size=[512, 512],
        )
        return kw


# ---------------------------------------------------------------------------------------------
# The network


def _rope(x: torch.Tensor, pos: torch.Tensor, freq: float) -> torch.Tensor:
    """2D rotary embedding: the first half of each head's channels rotates with the token's row,
    the second half with its column. ``x``: (B, heads, N, D); ``pos``: (B, N, 2) as (y, x)."""
    d = x.shape[-1] // 2
    inv = 1.0 / (freq ** (torch.arange(0, d, 2, device=x.device, dtype=torch.float32) / d))
    out = []
    for axis, part in enumerate(x.split(d, dim=-1)):
        ang = pos[:, None, :, axis].to(torch.float32)[..., None] * inv  # (B, 1, N, d/2)
        cos, sin = torch.cos(ang).to(x.dtype), torch.sin(ang).to(x.dtype)
        a, b = part[..., : d // 2], part[..., d // 2 :]
        out.append(torch.cat([a * cos - b * sin, b * cos + a * sin], dim=-1))
    return torch.cat(out, dim=-1)


class _Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class _SelfAttention(nn.Module):
    def __init__(self, dim: int, heads: int, freq: float) -> None:
        super().__init__()
        self.heads, self.freq = heads, freq
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(_rope(q, pos, self.freq), _rope(k, pos, self.freq), v)
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class _CrossAttention(nn.Module):
    def __init__(self, dim: int, heads: int, freq: float) -> None:
        super().__init__()
        self.heads, self.freq = heads, freq
        self.projq = nn.Linear(dim, dim)
        self.projk = nn.Linear(dim, dim)
        self.projv = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, mem: torch.Tensor, xpos: torch.Tensor, mpos: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        M = mem.shape[1]

        def split(t: torch.Tensor, n: int) -> torch.Tensor:
            return t.reshape(B, n, self.heads, C // self.heads).transpose(1, 2)

        q = _rope(split(self.projq(x), N), xpos, self.freq)
        k = _rope(split(self.projk(mem), M), mpos, self.freq)
        out = F.scaled_dot_product_attention(q, k, split(self.projv(mem), M))
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


def _norm(dim: int) -> nn.LayerNorm:
    return nn.LayerNorm(dim, eps=1e-6)


class _EncoderBlock(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float, freq: float) -> None:
        super().__init__()
        self.norm1 = _norm(dim)
        self.attn = _SelfAttention(dim, heads, freq)
        self.norm2 = _norm(dim)
        self.mlp = _Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), pos)
        return x + self.mlp(self.norm2(x))


class _DecoderBlock(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float, freq: float, norm_mem: bool) -> None:
        super().__init__()
        self.norm1 = _norm(dim)
        self.attn = _SelfAttention(dim, heads, freq)
        self.cross_attn = _CrossAttention(dim, heads, freq)
        self.norm2 = _norm(dim)
        self.norm3 = _norm(dim)
        self.mlp = _Mlp(dim, int(dim * mlp_ratio))
        self.norm_y: nn.Module = _norm(dim) if norm_mem else nn.Identity()

    def forward(self, x: torch.Tensor, mem: torch.Tensor, xpos: torch.Tensor, mpos: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), xpos)
        x = x + self.cross_attn(self.norm2(x), self.norm_y(mem), xpos, mpos)
        return x + self.mlp(self.norm3(x))


class _PatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)

    def forward(self, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.proj(img)
        B, _, h, w = x.shape
        ys, xs = torch.meshgrid(torch.arange(h, device=img.device), torch.arange(w, device=img.device), indexing="ij")
        pos = torch.stack([ys.reshape(-1), xs.reshape(-1)], -1)[None].expand(B, -1, -1)
        return x.flatten(2).transpose(1, 2), pos


def _regress(out: torch.Tensor, arch: Dust3rArch) -> tuple[torch.Tensor, torch.Tensor]:
    """Head output (B, 4, H, W) to points (B, H, W, 3) and confidences (B, H, W)."""
    fmap = out.permute(0, 2, 3, 1).float()
    xyz = fmap[..., :3]
    mode, lo, hi = arch.depth_mode
    if mode != "linear":
        d = xyz.norm(dim=-1, keepdim=True)
        xyz = xyz / d.clamp(min=1e-8) * (torch.expm1(d) if mode == "exp" else d.square())
    elif math.isfinite(lo) or math.isfinite(hi):
        xyz = xyz.clamp(lo, hi)
    cmode, clo, chi = arch.conf_mode
    c = fmap[..., 3]
    conf = clo + c.exp().clamp(max=chi - clo) if cmode == "exp" else (chi - clo) * torch.sigmoid(c) + clo
    return xyz, conf


class _LinearHead(nn.Module):
    def __init__(self, arch: Dust3rArch) -> None:
        super().__init__()
        self.patch = arch.patch_size
        self.proj = nn.Linear(arch.dec_embed_dim, 4 * arch.patch_size**2)

    def forward(self, tokens: list[torch.Tensor], hw: tuple[int, int]) -> torch.Tensor:
        x = self.proj(tokens[-1])
        B = x.shape[0]
        x = x.transpose(1, 2).reshape(B, -1, hw[0] // self.patch, hw[1] // self.patch)
        return F.pixel_shuffle(x, self.patch)


class _ResidualConv(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c, c, 3, padding=1)
        self.conv2 = nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


def _upsample2(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class _Fusion(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.out_conv = nn.Conv2d(c, c, 1)
        self.resConfUnit1 = _ResidualConv(c)
        self.resConfUnit2 = _ResidualConv(c)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None) -> torch.Tensor:
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        return self.out_conv(_upsample2(self.resConfUnit2(x)))


class _Upsample(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _upsample2(x)


class _Scratch(nn.Module):
    """DPT's projection and fusion layers. The official module holds each projection under two
    names (``layerK_rn`` and ``layer_rn.K-1``); both are kept so that state dicts match."""

    def __init__(self, dims: tuple[int, ...], c: int) -> None:
        super().__init__()
        self.layer1_rn = nn.Conv2d(dims[0], c, 3, padding=1, bias=False)
        self.layer2_rn = nn.Conv2d(dims[1], c, 3, padding=1, bias=False)
        self.layer3_rn = nn.Conv2d(dims[2], c, 3, padding=1, bias=False)
        self.layer4_rn = nn.Conv2d(dims[3], c, 3, padding=1, bias=False)
        self.layer_rn = nn.ModuleList([self.layer1_rn, self.layer2_rn, self.layer3_rn, self.layer4_rn])
        self.refinenet1 = _Fusion(c)
        self.refinenet2 = _Fusion(c)
        self.refinenet3 = _Fusion(c)
        self.refinenet4 = _Fusion(c)


class _DptAdapter(nn.Module):
    """DPT (Ranftl et al. 2021) over four decoder depths: reassemble at 1/4, 1/8, 1/16, 1/32 of the
    image, fuse coarse to fine, regress at full resolution."""

    LAYER_DIMS = (96, 192, 384, 768)
    FEATURES = 256

    def __init__(self, arch: Dust3rArch) -> None:
        super().__init__()
        L = arch.dec_depth
        self.hooks = (0, L * 2 // 4, L * 3 // 4, L)
        dims = (arch.enc_embed_dim, arch.dec_embed_dim, arch.dec_embed_dim, arch.dec_embed_dim)
        c, ld = self.FEATURES, self.LAYER_DIMS
        self.patch = arch.patch_size
        self.scratch = _Scratch(ld, c)
        self.head = nn.Sequential(
            nn.Conv2d(c, c // 2, 3, padding=1), _Upsample(), nn.Conv2d(c // 2, 128, 3, padding=1), nn.ReLU(), nn.Conv2d(128, 4, 1)
        )
        self.act_postprocess = nn.ModuleList(
            [
                nn.Sequential(nn.Conv2d(dims[0], ld[0], 1), nn.ConvTranspose2d(ld[0], ld[0], 4, stride=4)),
                nn.Sequential(nn.Conv2d(dims[1], ld[1], 1), nn.ConvTranspose2d(ld[1], ld[1], 2, stride=2)),
                nn.Sequential(nn.Conv2d(dims[2], ld[2], 1)),
                nn.Sequential(nn.Conv2d(dims[3], ld[3], 1), nn.Conv2d(ld[3], ld[3], 3, stride=2, padding=1)),
            ]
        )

    def forward(self, tokens: list[torch.Tensor], hw: tuple[int, int]) -> torch.Tensor:
        gh, gw = hw[0] // self.patch, hw[1] // self.patch
        maps = []
        for k, hook in enumerate(self.hooks):
            t = tokens[hook]
            grid = t.transpose(1, 2).reshape(t.shape[0], t.shape[2], gh, gw)
            maps.append(self.scratch.layer_rn[k](self.act_postprocess[k](grid)))
        s = self.scratch
        p4 = s.refinenet4(maps[3])[:, :, : maps[2].shape[2], : maps[2].shape[3]]  # odd grids: crop the 1/32 level
        p3 = s.refinenet3(p4, maps[2])
        p2 = s.refinenet2(p3, maps[1])
        return self.head(s.refinenet1(p2, maps[0]))


class _DptHead(nn.Module):
    def __init__(self, arch: Dust3rArch) -> None:
        super().__init__()
        self.dpt = _DptAdapter(arch)

    def forward(self, tokens: list[torch.Tensor], hw: tuple[int, int]) -> torch.Tensor:
        return self.dpt(tokens, hw)


class Dust3rNet(nn.Module):
    """DUSt3R's asymmetric two-view network, inference only."""

    def __init__(self, arch: Dust3rArch) -> None:
        super().__init__()
        self.arch = arch
        f = arch.rope_freq
        self.patch_embed = _PatchEmbed(arch.patch_size, arch.enc_embed_dim)
        self.enc_blocks = nn.ModuleList(
            [_EncoderBlock(arch.enc_embed_dim, arch.enc_num_heads, arch.mlp_ratio, f) for _ in range(arch.enc_depth)]
        )
        self.enc_norm = _norm(arch.enc_embed_dim)
        self.decoder_embed = nn.Linear(arch.enc_embed_dim, arch.dec_embed_dim)
        d, h, m = arch.dec_embed_dim, arch.dec_num_heads, arch.mlp_ratio
        self.dec_blocks = nn.ModuleList([_DecoderBlock(d, h, m, f, arch.norm_im2_in_dec) for _ in range(arch.dec_depth)])
        self.dec_blocks2 = nn.ModuleList([_DecoderBlock(d, h, m, f, arch.norm_im2_in_dec) for _ in range(arch.dec_depth)])
        self.dec_norm = _norm(d)
        head = _DptHead if arch.head_type == "dpt" else _LinearHead
        self.downstream_head1 = head(arch)
        self.downstream_head2 = head(arch)

    def encode(self, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, H, W) in [-1, 1] to tokens (B, N, C) and their (y, x) grid positions."""
        x, pos = self.patch_embed(img)
        for blk in self.enc_blocks:
            x = blk(x, pos)
        return self.enc_norm(x), pos

    def decode(
        self, f1: torch.Tensor, p1: torch.Tensor, f2: torch.Tensor, p2: torch.Tensor
    ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Both decoders, each block reading the other image's previous state; per image the
        encoder tokens followed by every block's output (the last normalised), as the DPT reads them."""
        out1, out2 = [f1], [f2]
        x1, x2 = self.decoder_embed(f1), self.decoder_embed(f2)
        for blk1, blk2 in zip(self.dec_blocks, self.dec_blocks2, strict=True):
            x1, x2 = blk1(x1, x2, p1, p2), blk2(x2, x1, p2, p1)
            out1.append(x1)
            out2.append(x2)
        out1[-1], out2[-1] = self.dec_norm(out1[-1]), self.dec_norm(out2[-1])
        return out1, out2

    def heads(
        self, dec1: list[torch.Tensor], dec2: list[torch.Tensor], hw1: tuple[int, int], hw2: tuple[int, int]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Points of both images in the first image's frame, and their confidences."""
        pts1, conf1 = _regress(self.downstream_head1(dec1, hw1), self.arch)
        pts2, conf2 = _regress(self.downstream_head2(dec2, hw2), self.arch)
        return pts1, conf1, pts2, conf2

    def forward(self, img1: torch.Tensor, img2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        f1, p1 = self.encode(img1)
        f2, p2 = self.encode(img2)
        dec1, dec2 = self.decode(f1, p1, f2, p2)
        return self.heads(dec1, dec2, (img1.shape[2], img1.shape[3]), (img2.shape[2], img2.shape[3]))


# ---------------------------------------------------------------------------------------------
# Checkpoints


def _literal(node: ast.expr) -> Any:
    """A constant, tuple or list from the model string, with ``inf`` allowed; nothing is executed."""
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, ast.Name) and node.id == "inf":
        return math.inf
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
        value = _literal(node.operand)
        return -value if isinstance(node.op, ast.USub) else value
    if isinstance(node, ast.Tuple | ast.List):
        return [_literal(e) for e in node.elts]
    raise WildsplatError(f"unexpected expression in the checkpoint's model string: {ast.dump(node)[:80]}")


def parse_model_string(text: str) -> dict[str, Any]:
    """Keyword arguments of ``AsymmetricCroCo3DStereo(...)``, the ``args.model`` of official ``.pth``
    files, read as a syntax tree: the string is never evaluated."""
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise WildsplatError(f"the checkpoint's model string is not a constructor call: {text[:80]!r}") from exc
    call = tree.body
    if not isinstance(call, ast.Call) or not isinstance(call.func, ast.Name) or call.func.id != "AsymmetricCroCo3DStereo":
        raise WildsplatError(f"the checkpoint is not a DUSt3R model (AsymmetricCroCo3DStereo): {text[:80]!r}")
    if call.args:
        raise WildsplatError("the checkpoint's model string has positional arguments; expected keywords only")
    return {kw.arg: _literal(kw.value) for kw in call.keywords if kw.arg is not None}


def _read_pth(path: Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    try:
        # The official files pickle an argparse.Namespace next to the weights; that one class is
        # allowed, everything else stays refused by the weights-only unpickler.
        with torch.serialization.safe_globals([argparse.Namespace]):
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated or foreign files
        raise WildsplatError(f"{path} is not a readable PyTorch checkpoint ({type(exc).__name__}: {str(exc)[:120]})") from exc
    if not isinstance(ckpt, dict) or "model" not in ckpt or "args" not in ckpt:
        raise WildsplatError(f"{path} is not a DUSt3R checkpoint: expected a dict with 'args' and 'model'")
    args = ckpt["args"]
    model = getattr(args, "model", None) if not isinstance(args, dict) else args.get("model")
    if not isinstance(model, str):
        raise WildsplatError(f"{path}: the checkpoint's args have no model string")
    return parse_model_string(model), ckpt["model"]


def _read_hf(folder: Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    config, weights = folder / "config.json", folder / "model.safetensors"
    for p in (config, weights):
        if not p.is_file():
            raise WildsplatError(f"{folder} is not a Hugging Face DUSt3R folder: {p.name} is missing")
    try:
        from safetensors.torch import load_file
    except ImportError as exc:
        raise WildsplatError("reading model.safetensors needs the safetensors package: pip install safetensors") from exc
    try:
        kw = json.loads(config.read_text())
        state = load_file(str(weights))
    except Exception as exc:  # json and safetensors raise their own types for corrupt files
        raise WildsplatError(f"{folder}: cannot read the checkpoint ({type(exc).__name__}: {str(exc)[:120]})") from exc
    if not isinstance(kw, dict):
        raise WildsplatError(f"{config} is not a JSON object of model arguments")
    return kw, state


def _hub_folder(repo_id: str) -> Path:
    """A Hugging Face hub id, fetched when the user is online and has huggingface_hub."""
    try:
        from huggingface_hub import snapshot_download
    except ImportError as exc:
        raise WildsplatError(f"{repo_id!r} is not a local file or folder; {GET_WEIGHTS}") from exc
    try:
        return Path(snapshot_download(repo_id, allow_patterns=["config.json", "model.safetensors"]))
    except Exception as exc:  # offline, unknown repo, ...: one message that says what to do
        raise WildsplatError(f"cannot fetch {repo_id!r} from the Hugging Face hub ({type(exc).__name__}); {GET_WEIGHTS}") from exc


def resolve_checkpoint(checkpoint: str | Path | None) -> str | Path:
    """The ``--checkpoint`` value, else the environment variable; a clear error without either."""
    value = checkpoint if checkpoint is not None else os.environ.get(CHECKPOINT_ENV)
    if not value:
        raise WildsplatError(f"the DUSt3R source needs its weights: {GET_WEIGHTS}")
    if not Path(value).exists() and not is_hub_id(str(value)):
        raise WildsplatError(f"checkpoint {value} does not exist; {GET_WEIGHTS}")
    return value


def is_hub_id(value: str) -> bool:
    """``owner/name`` as the Hugging Face hub spells it; a path with a file suffix, or whose first
    part is a local folder, is a mistyped local path instead."""
    owner, _, name = value.partition("/")
    return (
        value.count("/") == 1
        and bool(owner)
        and bool(name)
        and not value.startswith((".", "~"))
        and Path(name).suffix.lower() not in (".pth", ".pt", ".bin", ".safetensors", ".ckpt")
        and not Path(owner).is_dir()
    )


def load_dust3r(checkpoint: str | Path, device: str | torch.device = "cpu") -> Dust3rNet:
    """The network from an official ``.pth`` file, a Hugging Face folder (config.json +
    model.safetensors) or, online, a hub id such as ``naver/DUSt3R_ViT_Large_BaseDecoder_512_dpt``.
    Every parameter must be present and nothing else: any mismatch is an error naming the keys."""
    path = Path(checkpoint)
    if path.is_file():
        kw, state = _read_pth(path)
    elif path.is_dir():
        kw, state = _read_hf(path)
    elif is_hub_id(str(checkpoint)):
        kw, state = _read_hf(_hub_folder(str(checkpoint)))
    else:
        raise WildsplatError(f"checkpoint {checkpoint} does not exist; {GET_WEIGHTS}")
    net = Dust3rNet(Dust3rArch.from_kwargs(kw))
    load_state(net, state)
    return net.eval().to(device)


def load_state(net: Dust3rNet, state: dict[str, torch.Tensor]) -> None:
    """Strict load that understands the official file's aliases: a tensor held under two names
    (DPT's ``layerK_rn`` and ``layer_rn.K-1``) may be stored once, as safetensors does."""
    state = {k: v for k, v in state.items() if k not in _PRETRAINING_ONLY}
    own = net.state_dict()
    groups: dict[int, list[str]] = {}
    for k, v in own.items():
        groups.setdefault(v.data_ptr(), []).append(k)
    missing = [names[0] for names in groups.values() if not any(n in state for n in names)]
    unexpected = [k for k in state if k not in own]
    wrong = [k for k, v in state.items() if k in own and tuple(v.shape) != tuple(own[k].shape)]
    if missing or unexpected or wrong:
        parts = [
            f"{len(x)} {what} (e.g. {', '.join(x[:3])})"
            for x, what in ((missing, "missing"), (unexpected, "unexpected"), (wrong, "of another shape"))
            if x
        ]
        raise WildsplatError("the checkpoint does not match its stated DUSt3R architecture: " + "; ".join(parts))
    full = {}
    for names in groups.values():
        value = next(state[n] for n in names if n in state)
        for n in names:
            full[n] = value
    net.load_state_dict(full, strict=True)


def save_pth(net: Dust3rNet, path: Path) -> None:
    """The official ``.pth`` layout: ``{'args': Namespace(model=...), 'model': state_dict}``."""
    kw = net.arch.to_kwargs()
    text = "AsymmetricCroCo3DStereo(" + ", ".join(f"{k}={_py_literal(v)}" for k, v in kw.items()) + ")"
    torch.save({"args": argparse.Namespace(model=text), "model": net.state_dict()}, path)


def save_hf(net: Dust3rNet, folder: Path) -> None:
    """The Hugging Face layout: config.json with the constructor arguments + model.safetensors."""
    from safetensors.torch import save_model

    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(json.dumps(net.arch.to_kwargs(), indent=2))
    save_model(net, str(folder / "model.safetensors"))


def _py_literal(v: Any) -> str:
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    if isinstance(v, list | tuple):
        return "(" + ", ".join(_py_literal(e) for e in v) + ("," if len(v) == 1 else "") + ")"
    return repr(v)


# ---------------------------------------------------------------------------------------------
# Inference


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
