"""Load real DINOv2 weights from a local path into ``DinoV2ViT`` (no download, ever).

Accepted sources:
* a Hugging Face folder (e.g. a cached ``facebook/dinov2-small`` snapshot): ``config.json``
  + ``model.safetensors`` (or ``pytorch_model.bin``); both the classic key names
  (``attention.attention.query``) and transformers ≥ 5's (``attention.q_proj``);
* the official release file (``dinov2_vits14_pretrain.pth``), including block-chunked
  (``blocks.0.3.*``) state dicts;
* a ``.safetensors`` file in either layout.

``.pth``/``.bin`` files are read with ``torch.load(weights_only=True)``: tensors only,
no code is unpickled. SwiGLU (ViT-g) and register-token variants are refused with a
message: their architecture differs from ``DinoV2ViT``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import torch

from wmgen.model.vit import DinoV2ViT

_HF_LAYER = re.compile(r"^encoder\.layer\.(\d+)\.(.+)$")
_HF_RENAMES = {  # module path inside a layer -> ours (the leaf weight/bias/lambda1 follows)
    "norm1": "norm1", "norm2": "norm2", "mlp.fc1": "mlp.fc1", "mlp.fc2": "mlp.fc2",
    "attention.output.dense": "attn.proj", "attention.o_proj": "attn.proj",
}
_HF_LAYERSCALE = {"layer_scale1": "ls1.gamma", "layer_scale2": "ls2.gamma"}
_HF_QKV = {  # transformers < 5 and >= 5 spell the projections differently
    "attention.attention.query": "q", "attention.attention.key": "k", "attention.attention.value": "v",
    "attention.q_proj": "q", "attention.k_proj": "k", "attention.v_proj": "v",
}


def _read_state(path: Path) -> dict[str, torch.Tensor]:
    if path.is_dir():
        for name in ("model.safetensors", "pytorch_model.bin"):
            if (path / name).is_file():
                return _read_state(path / name)
        raise FileNotFoundError(f"{path}: no model.safetensors or pytorch_model.bin in this DINOv2 folder")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: DINOv2 weights not found (give a Hugging Face folder or a .pth file)")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    state = torch.load(str(path), map_location="cpu", weights_only=True)
    for key in ("model", "state_dict", "teacher"):  # training checkpoints nest the weights
        if isinstance(state, dict) and key in state and isinstance(state[key], dict):
            state = state[key]
    if not isinstance(state, dict):
        raise ValueError(f"{path}: expected a state dict of tensors, got {type(state).__name__}")
    return state


def _from_hf(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out: dict[str, torch.Tensor] = {}
    qkv: dict[tuple[int, str], dict[str, torch.Tensor]] = {}
    for key, value in state.items():
        key = key.removeprefix("dinov2.")
        if key == "embeddings.cls_token":
            out["cls_token"] = value
        elif key == "embeddings.mask_token":
            out["mask_token"] = value.reshape(1, -1)
        elif key == "embeddings.position_embeddings":
            out["pos_embed"] = value
        elif key.startswith("embeddings.patch_embeddings.projection."):
            out["patch_embed.proj." + key.rsplit(".", 1)[1]] = value
        elif key.startswith("layernorm."):
            out["norm." + key.rsplit(".", 1)[1]] = value
        elif key == "embeddings.register_tokens":
            raise ValueError("DINOv2 with register tokens is not supported by wmgen's featurizer")
        elif m := _HF_LAYER.match(key):
            layer, rest = int(m.group(1)), m.group(2)
            module, leaf = rest.rsplit(".", 1)
            if module in _HF_QKV:
                qkv.setdefault((layer, leaf), {})[_HF_QKV[module]] = value
            elif module in _HF_RENAMES:
                out[f"blocks.{layer}.{_HF_RENAMES[module]}.{leaf}"] = value
            elif module in _HF_LAYERSCALE:
                out[f"blocks.{layer}.{_HF_LAYERSCALE[module]}"] = value
            elif module.startswith("mlp.weights_"):
                raise ValueError("SwiGLU DINOv2 (ViT-g) is not supported by wmgen's featurizer")
            else:
                raise ValueError(f"unexpected key {key!r} in Hugging Face DINOv2 weights")
        # pooler / head keys of task models are ignored
    for (layer, leaf), parts in qkv.items():
        if set(parts) != {"q", "k", "v"}:
            raise ValueError(f"layer {layer}: incomplete query/key/value {leaf} in DINOv2 weights")
        out[f"blocks.{layer}.attn.qkv.{leaf}"] = torch.cat([parts["q"], parts["k"], parts["v"]], dim=0)
    return out


def _from_official(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out = {}
    for key, value in state.items():
        key = re.sub(r"^blocks\.\d+\.(\d+)\.", r"blocks.\1.", key)  # block-chunked checkpoints
        if key.startswith("register_tokens"):
            raise ValueError("DINOv2 with register tokens is not supported by wmgen's featurizer")
        if key.startswith("head"):
            continue
        out[key] = value
    if "mask_token" in out:
        out["mask_token"] = out["mask_token"].reshape(1, -1)
    return out


def load_dinov2_weights(vit: DinoV2ViT, path: str | Path) -> None:
    """Copy DINOv2 weights from ``path`` into ``vit``; shape mismatches name the config field."""
    path = Path(path).expanduser()
    raw = _read_state(path)
    state = _from_hf(raw) if any(k.removeprefix("dinov2.").startswith(("embeddings.", "encoder.")) for k in raw) \
        else _from_official(raw)
    cfg = vit.cfg
    if path.is_dir() and (path / "config.json").is_file():
        hf = json.loads((path / "config.json").read_text())
        if hf.get("patch_size", cfg.patch_size) != cfg.patch_size:
            raise ValueError(f"{path}: patch_size {hf['patch_size']} but encoder.vit.patch_size = {cfg.patch_size}")
    own = vit.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise ValueError(
            f"{path}: weights do not fit encoder.vit (depth {cfg.depth}): missing {missing[:4]}, "
            f"unexpected {unexpected[:4]}; set encoder.vit.depth/dim/heads to the checkpoint's"
        )
    for key, value in state.items():
        if value.shape != own[key].shape:
            hint = "encoder.vit.pos_grid" if key == "pos_embed" else "encoder.vit.dim / patch_size"
            raise ValueError(
                f"{path}: {key} has shape {tuple(value.shape)}, the model {tuple(own[key].shape)}; set {hint} "
                f"to the checkpoint's (DINOv2 releases: patch 14, pos_grid 37; ViT-S dim 384, B 768, L 1024)"
            )
    vit.load_state_dict(state)
