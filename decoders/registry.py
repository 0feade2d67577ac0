"""Decoder registry: pick a decoder by name, build it, save and load it.

A decoder is one sub-package of ``wmgen.decoders`` exposing ``DECODER_CLASS`` and
``CONFIG_CLASS``; registering it is one line in ``DECODERS``. Sub-packages are
imported only when asked for, so a missing optional dependency (diffusers for
``diffusion``) fails with the command that installs it, and only then.

A saved decoder is a folder (``wmgen.decoders.pretrained``): ``config.json`` (kind, name,
spec, config, the world model it was trained on), ``model.safetensors`` and ``provenance.json``;
``save_decoder``/``load_decoder`` are ``Decoder.save_pretrained``/``from_pretrained`` without
the world-model binding. Loading never unpickles.
"""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass
from pathlib import Path

from wmgen.decoders.base import Decoder, DecoderSpec, Pretraining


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
    """Write a decoder folder (config.json + model.safetensors + provenance.json) into ``path``."""
    from wmgen.decoders.pretrained import save_pretrained_decoder

    return save_pretrained_decoder(decoder, path)


def load_decoder(path: str | os.PathLike) -> Decoder:
    """The decoder of folder ``path`` (either layout), as built (train mode)."""
    from wmgen.decoders.pretrained import load_pretrained_decoder

    return load_pretrained_decoder(path)


def decoders_taking(option: str) -> list[str]:
    """The installed registered decoders whose pre-training step reads train-decoder ``option``."""
    names = []
    for name in sorted(DECODERS):
        try:
            cls = decoder_class(name)
        except ImportError:
            continue
        if option in cls.pretraining_options:
            names.append(name)
    return names


def prepare_pretraining(name: str, options: dict) -> Pretraining:
    """What decoder ``name``'s own pre-training step hands a fresh build (``Decoder.pretraining``),
    from the train-decoder ``options`` that were given (None = not given, e.g. {"vae": None}).
    ValueError for an option the decoder has no step for, naming the decoders that take it."""
    cls = decoder_class(name)
    given = {k: v for k, v in options.items() if v is not None}
    for option in sorted(given):
        if option not in cls.pretraining_options:
            takers = ", ".join(decoders_taking(option)) or "none of the installed ones"
            raise ValueError(f"--{option} is only for --decoder {takers}, not {name!r}")
    return cls.pretraining(given)
