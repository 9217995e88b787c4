"""The DUSt3R network (Wang et al. 2024): our own code of its architecture.

A ViT encoder with 2D rotary positions (RoPE) shared by both images, two decoders of
cross-attention blocks (one per image, each attending to the other's tokens), and per image a
head (linear or DPT) that regresses a 3D point and a confidence per pixel, both images' points in
the first image's camera frame. Module and parameter names follow the official code so that its
state dicts load with no renaming (``dust3r_checkpoint``); nothing here is imported from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from wildsplat.errors import WildsplatError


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
