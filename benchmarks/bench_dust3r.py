"""DUSt3R inference cost at 512x384 on one core, random weights of the published architecture
(ViT-Large encoder, ViT-Base decoder, DPT heads).

    taskset -c 0 .venv/bin/python benchmarks/bench_dust3r.py [--images 10]

"generic": what a plain two-view call costs per ordered pair: both images encoded, one decoder
pass, both heads -- measured with the reference implementation (mini-dust3r) when it is
installed, else with our network called the same way. "ours": ``Dust3rSource.predict`` on a
complete graph of ``--images`` images (each image encoded once, both directions of a pair in
one batch), per ordered pair; in float32 and in bfloat16 (AMX here).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from wildsplat.pointmap.dust3r import Dust3rConfig, Dust3rSource
from wildsplat.pointmap.dust3r_net import Dust3rArch, Dust3rNet
from wildsplat.pointmap.graph import make_pairs


def generic_pair_seconds(net: Dust3rNet) -> tuple[str, float]:
    a, b = torch.rand(1, 3, 384, 512) * 2 - 1, torch.rand(1, 3, 384, 512) * 2 - 1
    try:
        from mini_dust3r.model import AsymmetricCroCo3DStereo

        kw = {**net.arch.to_kwargs(), "patch_embed_cls": "PatchEmbedDust3R", "landscape_only": False}
        ref = AsymmetricCroCo3DStereo(**kw).eval()
        ref.load_state_dict({**net.state_dict(), "mask_token": ref.mask_token.detach()})
        label = "mini-dust3r 0.1.2"

        def call() -> None:
            ref({"img": a, "instance": ["a"]}, {"img": b, "instance": ["b"]})
    except ImportError:
        label = "our network, no caching"

        def call() -> None:
            net(a, b)

    with torch.inference_mode():
        call()  # warm-up
        t0 = time.perf_counter()
        call()
    return label, time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--images", type=int, default=10)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    net = Dust3rNet(Dust3rArch()).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(0.5)  # xavier-scale weights overflow exp() in the heads; timing does not care
    label, generic = generic_pair_seconds(net)
    print(f"generic ({label}): {generic:.2f} s per ordered pair", flush=True)
    rng = np.random.default_rng(0)
    rgbs = [rng.integers(0, 255, (384, 512, 3), dtype=np.uint8) for _ in range(args.images)]
    pairs = make_pairs(args.images)
    rows = []
    for precision in ("float32", "bfloat16"):
        src = Dust3rSource(Dust3rConfig(precision=precision, threads=1), net=net)
        src.predict(rgbs[:2], [(0, 1)], progress=False)  # warm-up
        t0 = time.perf_counter()
        src.predict(rgbs, pairs, progress=False)
        total = time.perf_counter() - t0
        per = total / len(pairs)
        rows.append(
            f"| {precision} | {args.images} | {len(pairs)} | {src.timings['encode']:.1f} | {src.timings['pairs']:.1f} "
            f"| {per:.2f} | {2 * per:.2f} | {generic / per:.1f}x |"
        )
        print(rows[-1], flush=True)
    print("| precision | images | ordered pairs | encoder s | dec.+heads s | s per ordered pair | s per pair | vs generic |")
    print("\n".join(rows))
    assert math.isfinite(generic)


if __name__ == "__main__":
    main()
