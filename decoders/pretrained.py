"""A decoder as a folder, diffusers-style: ``Decoder.save_pretrained(folder)`` and
``Decoder.from_pretrained(folder)`` are thin wrappers of ``save_pretrained_decoder`` and
``load_pretrained_decoder`` here. The layout is the world model's (``wmgen.model.pretrained``)::

    FOLDER/config.json        {"kind": "decoder", "format": 1, "name": registered decoder name,
                               "spec": DecoderSpec, "config": the decoder's config dataclass,
                               "world_model": what it was trained on, or null}
    FOLDER/model.safetensors  the weights (the diffusion decoder's VAE inside, under ``vae.``)
    FOLDER/provenance.json    wmgen/torch versions, git commit, data, command

``world_model`` is the fingerprint of the world-model folder the decoder was trained on (path,
sha256 of its model.safetensors, latent_dim, mode): ``from_pretrained(folder, world_model=DIR)``
refuses a decoder trained on another model. A ``wmgen train-decoder`` step folder is a decoder
folder (plus its training state); a run folder resolves through latest.json. Folders of the
earlier layout (decoder.json + decoder.safetensors + world_model.json) load the same way.
Loading reads JSON and safetensors only, never a pickle.

The world model's side (its folder, its fingerprint, provenance) lives in
``wmgen.model.pretrained``, which imports this package: it is imported when asked for.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch
from wmgen.decoders.base import Decoder

from wmgen.errors import WmgenError
from wmgen.fileio import atomic_write_json, latest_step

DECODER_KIND = "decoder"  # config.json "kind" of a decoder folder
DECODER_FORMAT = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
PROVENANCE_FILE = "provenance.json"
# the earlier layout, still read
LEGACY_CONFIG = "decoder.json"
LEGACY_WEIGHTS = "decoder.safetensors"
LEGACY_WORLD_MODEL = "world_model.json"


class DecoderMismatchError(WmgenError, ValueError):
    """A decoder folder was trained on another world model than the one given."""


@dataclass(frozen=True)
class DecoderFolder:
    """What a decoder folder holds, whichever layout wrote it."""

    path: Path
    meta: dict  # {"name", "spec", "config"}: what rebuilds the decoder
    world_model: dict | None  # the fingerprint of the world model it was trained on
    weights: Path  # its safetensors file
    config_file: Path  # the JSON file ``meta`` came from


def _read_json(path: Path) -> dict:
    try:
        meta = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({e}); re-save the decoder with wmgen") from e
    if not isinstance(meta, dict):
        raise ValueError(
            f"{path}: expected a JSON object, got {type(meta).__name__}; re-save the decoder with wmgen"
        )
    return meta


def _kind(path: Path) -> str | None:
    """config.json's "kind" ("world_model" when it has none: the world-model folders written
    before it did), or None without a readable config.json."""
    try:
        meta = json.loads((path / CONFIG_FILE).read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    return meta.get("kind", "world_model") if isinstance(meta, dict) else None


def is_decoder_folder(path: str | os.PathLike) -> bool:
    path = Path(path)
    return _kind(path) == DECODER_KIND or (_kind(path) is None and (path / LEGACY_CONFIG).is_file())


def resolve_decoder_folder(path: str | os.PathLike) -> Path:
    """A decoder folder from a ``wmgen train-decoder`` run (via latest.json) or the folder itself;
    FileNotFoundError naming what is missing otherwise."""
    path = latest_step(path, ValueError, "point at a step_* folder") or Path(path)
    if is_decoder_folder(path):
        return path
    if _kind(path) is not None:
        raise FileNotFoundError(
            f"{path}: {CONFIG_FILE} describes a {_kind(path)!r}, not a decoder; give a decoder folder "
            "(a run written by `wmgen train-decoder` or one of its step_* folders)"
        )
    raise FileNotFoundError(
        f"{path}: not a decoder folder ({CONFIG_FILE} of kind 'decoder', or {LEGACY_CONFIG} of the "
        "earlier layout, missing); give a run written by `wmgen train-decoder` or one of its step_* folders"
    )


def read_decoder_folder(path: str | os.PathLike) -> DecoderFolder:
    """The description of decoder folder ``path`` (``resolve_decoder_folder``); ValueError naming
    the file and field when one is missing."""
    path = resolve_decoder_folder(path)
    if _kind(path) == DECODER_KIND:
        config_file, weights = path / CONFIG_FILE, path / WEIGHTS_FILE
        meta = _read_json(config_file)
        world_model = meta.get("world_model")
    else:  # the earlier layout
        config_file, weights = path / LEGACY_CONFIG, path / LEGACY_WEIGHTS
        meta = _read_json(config_file)
        record = path / LEGACY_WORLD_MODEL
        world_model = _read_json(record) if record.is_file() else None
    for key in ("name", "spec", "config"):
        if key not in meta:
            raise ValueError(f"{config_file}: field {key!r} is missing; re-save the decoder with wmgen")
    if not weights.is_file():
        raise FileNotFoundError(
            f"{weights}: missing, so {path} holds no decoder weights; re-save the decoder with wmgen"
        )
    rebuild = {k: meta[k] for k in ("name", "spec", "config")}
    return DecoderFolder(path, rebuild, world_model, weights, config_file)


# ----------------------------------------------------------------------------- saving


def save_pretrained_decoder(
    decoder: Decoder,
    folder: str | os.PathLike,
    world_model: dict | None = None,
    provenance_info: dict | None = None,
    weights: dict[str, torch.Tensor] | None = None,
) -> Path:
    """Write config.json, model.safetensors and provenance.json into ``folder`` (each atomically).
    ``world_model``: the fingerprint of the world model it was trained on
    (``wmgen.model.pretrained.world_model_fingerprint``); ``weights`` replace entries of the
    decoder's state dict (a trainer's EMA weights); ``provenance_info`` defaults to the current
    wmgen version, git commit and command. Returns the folder."""
    from wmgen.decoders.registry import decoder_state

    from wmgen.model.pretrained import provenance, save_weights

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    meta, tensors = decoder_state(decoder)
    tensors.update({k: v.detach().contiguous() for k, v in (weights or {}).items()})
    save_weights(tensors, folder / WEIGHTS_FILE)
    atomic_write_json(folder / PROVENANCE_FILE, provenance() if provenance_info is None else provenance_info)
    config = {"kind": DECODER_KIND, "format": DECODER_FORMAT, **meta, "world_model": world_model}
    atomic_write_json(folder / CONFIG_FILE, config)  # last: the folder is complete
    return folder


# ----------------------------------------------------------------------------- loading


def world_model_record(folder: str | os.PathLike) -> dict | None:
    """The fingerprint of the world model decoder ``folder`` was trained on; None when it records none."""
    return read_decoder_folder(folder).world_model


def check_decoder_for_model(folder: str | os.PathLike, checkpoint: str | os.PathLike) -> dict:
    """Raise DecoderMismatchError unless decoder ``folder`` was trained on world-model folder
    ``checkpoint``; returns the recorded fingerprint."""
    from wmgen.model.pretrained import world_model_fingerprint

    found = read_decoder_folder(folder)
    folder = found.path
    now = world_model_fingerprint(checkpoint)
    spec_dim = found.meta["spec"]["latent_dim"]
    if spec_dim != now["latent_dim"]:
        raise DecoderMismatchError(
            f"decoder {folder} takes latents of size {spec_dim}, the world model {now['checkpoint']} has "
            f"latent_dim {now['latent_dim']}; train a decoder for it with `wmgen train-decoder --checkpoint "
            f"{now['checkpoint']} ...`"
        )
    rec = found.world_model
    if rec is None:
        missing = (f"{folder / LEGACY_WORLD_MODEL} is missing" if found.config_file.name == LEGACY_CONFIG
                   else f"{found.config_file} records no world model (field 'world_model')")
        raise DecoderMismatchError(
            f"{missing}, so it is unknown which world model decoder {folder} was trained on; use a "
            "decoder written by `wmgen train-decoder`, or save it with save_pretrained(folder, world_model=DIR)"
        )
    if rec.get("model_sha256") != now["model_sha256"]:
        raise DecoderMismatchError(
            f"decoder {folder} was trained on world model {rec.get('checkpoint')} "
            f"(model.safetensors sha256 {str(rec.get('model_sha256'))[:12]}...), not on {now['checkpoint']} "
            f"(sha256 {now['model_sha256'][:12]}...); train a decoder for this model with "
            f"`wmgen train-decoder --checkpoint {now['checkpoint']} ...`"
        )
    return rec


def load_pretrained_decoder(
    folder: str | os.PathLike, world_model: str | os.PathLike | None = None, expect: type[Decoder] = Decoder,
) -> Decoder:
    """The decoder of ``folder`` (either layout; a train-decoder run resolves to its latest step),
    built by the registry from the name in its config, as built (train mode). With ``world_model``
    (a world-model folder) it is first checked to have been trained on that model
    (``check_decoder_for_model``); ``expect``: the class it must be (``from_pretrained``'s)."""
    from safetensors.torch import load_file
    from wmgen.decoders.registry import decoder_from_state

    found = read_decoder_folder(folder)
    if expect is not Decoder and found.meta["name"] != expect.name:
        raise ValueError(
            f"{found.config_file}: holds a {found.meta['name']!r} decoder, not {expect.name!r}; load it with "
            "Decoder.from_pretrained, which builds whichever decoder the folder names"
        )
    if world_model is not None:
        check_decoder_for_model(found.path, world_model)
    return decoder_from_state(found.meta, load_file(str(found.weights)))
