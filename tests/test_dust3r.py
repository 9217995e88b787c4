"""Our DUSt3R inference: the official checkpoint layouts, strict loading, and numerical parity
with a published implementation (mini-dust3r, a test-only oracle) on random weights."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest
import torch

from wildsplat.errors import WildsplatError
from wildsplat.pointmap.dust3r import Dust3rConfig, Dust3rSource, prepare_image
from wildsplat.pointmap.dust3r_checkpoint import load_dust3r, parse_model_string, resolve_checkpoint, save_hf, save_pth
from wildsplat.pointmap.dust3r_net import Dust3rArch, Dust3rNet

# Small, but the published structure: RoPE, two decoders, a DPT head on 12 decoder blocks.
TINY = {
    "pos_embed": "RoPE100",
    "img_size": (512, 512),
    "head_type": "dpt",
    "output_mode": "pts3d",
    "depth_mode": ("exp", -math.inf, math.inf),
    "conf_mode": ("exp", 1, math.inf),
    "enc_embed_dim": 64,
    "enc_depth": 3,
    "enc_num_heads": 4,
    "dec_embed_dim": 48,
    "dec_depth": 12,
    "dec_num_heads": 4,
}


def tiny_net(head: str = "dpt", seed: int = 0) -> Dust3rNet:
    torch.manual_seed(seed)
    net = Dust3rNet(Dust3rArch.from_kwargs({**TINY, "head_type": head}))
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn_like(p) * 0.5 / math.sqrt(max(p[0].numel(), 1)))
    return net.eval()


def images(n: int = 2, h: int = 48, w: int = 64) -> torch.Tensor:
    return torch.rand(n, 3, h, w, generator=torch.Generator().manual_seed(1)) * 2 - 1


@pytest.mark.parametrize("layout", ["pth", "hf"])
@pytest.mark.slow
def test_official_layouts_load_with_every_key(tmp_path, layout):
    pytest.importorskip("safetensors")
    net = tiny_net()
    path = tmp_path / "model.pth" if layout == "pth" else tmp_path / "hf"
    (save_pth if layout == "pth" else save_hf)(net, path)
    loaded = load_dust3r(path)
    x = images()
    with torch.no_grad():
        a, b = net(x, x.flip(0)), loaded(x, x.flip(0))
    assert a[0].shape == (2, 48, 64, 3) and a[1].shape == (2, 48, 64) and a[2].shape == (2, 48, 64, 3)
    for u, v in zip(a, b, strict=True):
        assert torch.equal(u, v)
    assert (a[1] >= 1).all()  # confidences are 1 + exp(.)


@pytest.mark.slow
def test_wrong_architecture_and_corrupt_files_are_one_line_errors(tmp_path):
    save_pth(tiny_net(), tmp_path / "ok.pth")
    ckpt = torch.load(tmp_path / "ok.pth", weights_only=False)
    ckpt["args"].model = ckpt["args"].model.replace("dec_depth=12", "dec_depth=13")
    torch.save(ckpt, tmp_path / "deeper.pth")
    with pytest.raises(WildsplatError, match="missing"):
        load_dust3r(tmp_path / "deeper.pth")
    ckpt["args"].model = (
        ckpt["args"].model.replace("dec_depth=13", "dec_depth=12").replace("enc_embed_dim=64", "enc_embed_dim=32")
    )
    torch.save(ckpt, tmp_path / "narrow.pth")
    with pytest.raises(WildsplatError, match="another shape"):
        load_dust3r(tmp_path / "narrow.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(WildsplatError, match="not a readable PyTorch checkpoint"):
        load_dust3r(tmp_path / "junk.pth")
    torch.save({"state": 1}, tmp_path / "other.pth")
    with pytest.raises(WildsplatError, match="not a DUSt3R checkpoint"):
        load_dust3r(tmp_path / "other.pth")
    with pytest.raises(WildsplatError, match="does not exist"):
        load_dust3r(tmp_path / "absent.pth")


def test_model_strings_are_parsed_never_evaluated(monkeypatch, tmp_path):
    kw = parse_model_string("AsymmetricCroCo3DStereo(pos_embed='RoPE100', img_size=(512, 512), depth_mode=('exp', -inf, inf))")
    assert kw["depth_mode"] == ["exp", -math.inf, math.inf] and kw["img_size"] == [512, 512]
    for bad in ("__import__('os').system('true')", "AsymmetricCroCo3DStereo(x=open('f'))", "CroCoNet(enc_depth=1)"):
        with pytest.raises(WildsplatError):
            parse_model_string(bad)
    monkeypatch.delenv("WILDSPLAT_DUST3R_CHECKPOINT", raising=False)
    with pytest.raises(WildsplatError, match="WILDSPLAT_DUST3R_CHECKPOINT"):
        resolve_checkpoint(None)
    weights = tmp_path / "x.pth"
    weights.write_bytes(b"")
    monkeypatch.setenv("WILDSPLAT_DUST3R_CHECKPOINT", str(weights))
    assert resolve_checkpoint(None) == str(weights)
    # A mistyped local path is not taken for a hub id (owner/name), which is.
    assert resolve_checkpoint("naver/DUSt3R_ViT_Large_BaseDecoder_512_dpt") == "naver/DUSt3R_ViT_Large_BaseDecoder_512_dpt"
    for typo in ("weights/dust3r.pth", "./weights/dust3r", str(tmp_path / "missing.pth"), f"{tmp_path.parent}/x"):
        with pytest.raises(WildsplatError, match=f"checkpoint {typo} does not exist"):
            resolve_checkpoint(typo)


def test_preprocessing_sizes_and_portrait_images():
    t, frame = prepare_image(np.zeros((300, 400, 3), np.uint8))
    assert t.shape == (3, 384, 512) and frame.scale == pytest.approx(512 / 400) and frame.corner == (0, 0)
    t, _ = prepare_image(np.zeros((500, 333, 3), np.uint8))
    assert t.shape[1] == 512 and t.shape[2] % 16 == 0 and t.shape[2] <= 512 * 333 / 500
    t, frame = prepare_image(np.full((600, 600, 3), 255, np.uint8))
    assert t.shape == (3, 384, 512) and frame.corner == (0, 64) and float(t.max()) == 1.0
    with pytest.raises(WildsplatError, match="too small"):
        prepare_image(np.zeros((20, 24, 3), np.uint8))


def test_cached_two_direction_inference_equals_separate_forward_passes():
    net = tiny_net()
    rng = np.random.default_rng(0)
    rgbs = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(3)]
    src = Dust3rSource(Dust3rConfig(long_side=64, precision="float32"), net=net)
    pairs = [(0, 1), (1, 0), (0, 2), (2, 0), (1, 2)]
    out = src.predict(rgbs, pairs, progress=False)
    assert [(p.i, p.j) for p in out] == pairs
    x = [prepare_image(im, 64)[0][None] for im in rgbs]
    for p in out:
        with torch.no_grad():
            pts1, conf1, pts2, conf2 = net(x[p.i], x[p.j])
        np.testing.assert_allclose(p.pts_i, pts1[0].numpy(), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(p.pts_j, pts2[0].numpy(), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(p.conf_i, conf1[0].numpy(), rtol=1e-4)
        np.testing.assert_allclose(p.conf_j, conf2[0].numpy(), rtol=1e-4)


@pytest.mark.parametrize("head", ["dpt", "linear"])
@pytest.mark.slow
def test_parity_with_the_reference_implementation(tmp_path, head):
    pytest.importorskip("mini_dust3r", reason="mini-dust3r (test-only oracle) is not installed")
    from mini_dust3r.model import AsymmetricCroCo3DStereo, load_model

    torch.manual_seed(0)
    ref = AsymmetricCroCo3DStereo(patch_embed_cls="PatchEmbedDust3R", landscape_only=False, **{**TINY, "head_type": head}).eval()
    with torch.no_grad():
        for p in ref.parameters():
            p.mul_(0.5)
    ref.save_pretrained(str(tmp_path / "ref"))  # the Hugging Face layout, written by the reference
    ours = load_dust3r(tmp_path / "ref")
    a, b = images(), images().flip(0)
    with torch.no_grad():
        r1, r2 = ref({"img": a, "instance": ["0", "1"]}, {"img": b, "instance": ["2", "3"]})
        p1, c1, p2, c2 = ours(a, b)
    for want, got in ((r1["pts3d"], p1), (r1["conf"], c1), (r2["pts3d_in_other_view"], p2), (r2["conf"], c2)):
        assert float((want - got).abs().max() / want.abs().max()) < 1e-4
    save_pth(ours, tmp_path / "ours.pth")  # and the reference reads our .pth, key for key
    with torch.serialization.safe_globals([argparse.Namespace]):
        back = load_model(str(tmp_path / "ours.pth"), "cpu", verbose=False)
    assert set(back.state_dict()) - set(ours.state_dict()) == {"mask_token"}


@pytest.mark.slow
def test_pipeline_runs_the_network_source_end_to_end(tmp_path, monkeypatch):
    """The pipeline's DUSt3R branch on a tiny random network: cameras at the input size and a
    dense cloud from every image (the poses mean nothing with random weights), no refinement;
    the network runs on the threads the configuration gives."""
    torch_threads = torch.get_num_threads()
    from wildsplat.pointmap import AlignConfig
    from wildsplat.pointmap.pipeline import PointmapConfig, run_pointmaps

    path = tmp_path / "tiny.pth"
    save_pth(tiny_net(), path)
    rng = np.random.default_rng(0)
    rgbs = [rng.integers(0, 255, (300, 400, 3), dtype=np.uint8) for _ in range(3)]
    cfg = PointmapConfig(source="dust3r", checkpoint=str(path), min_confidence=0.0, align=AlignConfig(iterations=10, threads=1))
    threads_seen: list[int] = []
    encode = Dust3rNet.encode

    def counted(self, img):
        threads_seen.append(torch.get_num_threads())
        return encode(self, img)

    monkeypatch.setattr(Dust3rNet, "encode", counted)
    torch.set_num_threads(2)
    try:
        result = run_pointmaps(rgbs, ["a.png", "b.png", "c.png"], cfg, progress=False)
    finally:
        torch.set_num_threads(torch_threads)
    assert threads_seen == [1, 1, 1]  # the workers of the alignment reach the network
    assert result.counts["images_registered"] == 3 and result.counts["pairs_used"] == 6
    cams = list(result.reconstruction.cameras.values())
    assert all((c.width, c.height) == (400, 300) for c in cams)
    assert result.counts["dense_points"] == 3 * 384 * 512  # every pixel of each image's own pair
    assert "refine" not in result.details and result.stages == {}
