"""Reading and writing DUSt3R checkpoints: the official ``.pth`` files (their pickled model
string read as a syntax tree, never evaluated) and the Hugging Face folder layout, into our
network (``dust3r_net``).

The weights are non-commercial (CC BY-NC-SA): the user supplies them, by path, hub folder or
``WILDSPLAT_DUST3R_CHECKPOINT``; nothing is downloaded. ``safetensors`` reads the Hugging Face
layout.
"""

from __future__ import annotations

import argparse
import ast
import json
import math
import os
from pathlib import Path
from typing import Any

import torch

from wildsplat.errors import WildsplatError
from wildsplat.pointmap.dust3r_net import Dust3rArch, Dust3rNet

CHECKPOINT_ENV = "WILDSPLAT_DUST3R_CHECKPOINT"
GET_WEIGHTS = (
    "download DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth from https://github.com/naver/dust3r#checkpoints "
    "(non-commercial licence) and pass --checkpoint PATH or set " + CHECKPOINT_ENV
)
_PRETRAINING_ONLY = ("mask_token",)
"""Checkpoint entries that CroCo pretraining used and inference never reads."""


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
