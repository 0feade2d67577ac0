"""Decoder registry: pick a decoder by name, build it, save and load it.

A decoder is one sub-package of ``wmgen.decoders`` exposing ``DECODER_CLASS`` and
``CONFIG_CLASS``; registering it is one line in ``DECODERS``. Sub-packages are
imported only when asked for, so a missing optional dependency (diffusers for
``diffusion``) fails with the command that installs it, and only then.

A saved decoder is a folder: ``decoder.json`` (name, spec, config) and
``decoder.safetensors``. Loading never unpickles.
"""

from __future__ import annotations

import importlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

from wmgen.decoders.base import Decoder, DecoderSpec
from wmgen.fileio import atomic_write_json


@dataclass(frozen=True)
class DecoderEntry:
    name: str
    module: str
    extra: str | None  # pip extra that installs its optional dependencies
    description: str


DECODERS: dict[str, DecoderEntry] = {
    "stylegan": DecoderEntry(
        "stylegan", "wmgen.decoders.stylegan", None,
        "StyleGAN-like: learned constant, style-modulated convolutions, multi-scale heads; trained in the ELBO",
    ),
    "diffusion": DecoderEntry(
        "diffusion", "wmgen.decoders.diffusion", "diffusion",
        "latent video diffusion: diffusers AutoencoderKL + spatio-temporal UNet, EDM; trained post hoc",
    ),
}


def _entry(name: str) -> DecoderEntry:
    if name not in DECODERS:
        raise ValueError(f"unknown decoder {name!r}; registered decoders: {', '.join(sorted(DECODERS))}")
    return DECODERS[name]


def decoder_module(name: str):
    entry = _entry(name)
    try:
        return importlib.import_module(entry.module)
    except ImportError as e:
        if entry.extra is None:
            raise
        raise ImportError(
            f"decoder {name!r} needs optional dependencies that are not installed ({e}); "
            f"install them with: pip install 'wmgen[{entry.extra}]'"
        ) from e


def decoder_class(name: str) -> type[Decoder]:
    return decoder_module(name).DECODER_CLASS


def build_decoder(name: str, spec: DecoderSpec, config: dict | None = None) -> Decoder:
    """A fresh decoder; ``config`` overrides fields of the decoder's config dataclass."""
    module = decoder_module(name)
    cfg_cls = module.CONFIG_CLASS
    try:
        cfg = cfg_cls(**(config or {}))
    except TypeError as e:
        raise ValueError(f"decoder {name!r}: bad config {config!r}: {e}") from e
    return module.DECODER_CLASS(spec, cfg)


def decoder_state(decoder: Decoder) -> tuple[dict, dict]:
    """(json-able description, tensors) of a decoder, for checkpoints that embed it."""
    meta = {"name": decoder.name, "spec": decoder.spec.to_dict(), "config": decoder.config_dict()}
    return meta, {k: v.detach().contiguous() for k, v in decoder.state_dict().items()}


def decoder_from_state(meta: dict, tensors: dict) -> Decoder:
    decoder = build_decoder(meta["name"], DecoderSpec(**meta["spec"]), meta["config"])
    decoder.load_state_dict(tensors)
    return decoder


def save_decoder(decoder: Decoder, path: str | os.PathLike) -> Path:
    """Write ``decoder.json`` + ``decoder.safetensors`` into folder ``path`` (atomic per file)."""
    from safetensors.torch import save_file

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    meta, tensors = decoder_state(decoder)
    tmp = path / "decoder.safetensors.tmp"
    save_file(tensors, str(tmp))
    os.replace(tmp, path / "decoder.safetensors")
    atomic_write_json(path / "decoder.json", meta)
    return path


def load_decoder(path: str | os.PathLike) -> Decoder:
    from safetensors.torch import load_file

    path = Path(path)
    meta_path = path / "decoder.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{meta_path}: not a saved decoder folder (decoder.json missing)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{meta_path}: not valid JSON ({e})") from e
    for key in ("name", "spec", "config"):
        if key not in meta:
            raise ValueError(f"{meta_path}: field {key!r} is missing; re-save the decoder with wmgen")
    return decoder_from_state(meta, load_file(str(path / "decoder.safetensors")))
