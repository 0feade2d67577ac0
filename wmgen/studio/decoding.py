"""Pick the decoder that renders a world model's latents, and decode with it.

``resolve_decoder(model, name, checkpoint)``:

* the model's own decoder name (``stylegan`` for every shipped checkpoint) without a
  checkpoint folder = ``model.decoder``, the one trained jointly in the ELBO;
* any registered name with a folder (``wmgen train-decoder`` writes one; ``Decoder.from_pretrained``
  loads it) = that decoder, loaded and checked against the model
  (its latent size and output geometry must match);
* a post-hoc decoder (e.g. ``diffusion``) without a folder is an error naming the flag.

``shipped_decoders(checkpoint)`` lists the decoder folders trained for a world-model folder, best
first: those its ``decoders.json`` names, else every sibling folder that records this world model;
the studio commands render with the first one unless told otherwise.

``decode_latents(decoder, latents, steps, reference=...)`` returns ``DecodedFrames`` (rgb
(B, T, NCAM, 3, H, W) in [0, 1], bev_logits (B, T, C, Hb, Wb)); ``steps`` (sampling steps)
reaches decoders whose ``decode`` takes it (diffusion) and is ignored by the others;
``reference`` (``reference_frame(episode.rgb[t0])``: the first real frame of the render)
gives decoders with an appearance code the drive's weather and light.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from wmgen.decoders.base import DecodedFrames, Decoder, accepts
from wmgen.errors import WmgenError


def registered_decoders() -> list[str]:
    from wmgen.decoders.registry import DECODERS

    return sorted(DECODERS)


def resolve_decoder(
    model,
    name: str = "stylegan",
    checkpoint: str | os.PathLike | None = None,
    model_checkpoint: str | os.PathLike | None = None,
) -> Decoder:
    """The decoder called ``name`` for ``model`` (see the module docstring); eval mode.

    ``checkpoint`` may be a decoder folder or a ``wmgen train-decoder`` run (resolved through
    its latest.json). With ``model_checkpoint`` (the world model's folder) a decoder that
    records the world model it was trained on (config.json's ``world_model``) is checked to be
    that one, weights and all.
    """
    names = registered_decoders()
    if name not in names:
        raise WmgenError(f"unknown decoder {name!r}; registered decoders: {', '.join(names)}")
    if checkpoint is None:
        if name == model.cfg.decoder:
            return model.decoder.eval()
        raise WmgenError(
            f"decoder {name!r} is not part of this checkpoint (its jointly trained decoder is "
            f"{model.cfg.decoder!r}); pass --decoder-checkpoint DIR, a folder written by "
            f"`wmgen train-decoder --decoder {name}` for this world model"
        )
    from wmgen.decoders.pretrained import resolve_decoder_folder, world_model_record

    path = Path(checkpoint)
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: decoder folder does not exist (--decoder-checkpoint)")
    path = resolve_decoder_folder(path)
    # a decoder that records its world model is checked against it; one saved on its own is not
    bound = model_checkpoint is not None and world_model_record(path) is not None
    decoder = Decoder.from_pretrained(path, world_model=model_checkpoint if bound else None)
    if decoder.name != name:
        raise WmgenError(
            f"{path}: holds a {decoder.name!r} decoder, not {name!r}; pass --decoder "
            f"{decoder.name} "
            "or another --decoder-checkpoint"
        )
    check_decoder_fits(decoder, model, str(path))
    return decoder.eval()


DECODERS_MANIFEST = "decoders.json"  # in a world-model folder: {"decoders": [folder, ...]}, best first


def shipped_decoders(checkpoint: str | os.PathLike) -> list[Path]:
    """The decoder folders trained for the world model in ``checkpoint``, best first.

    With ``<checkpoint>/decoders.json`` — ``{"decoders": ["../small-wm-stylegan", ...]}``, paths
    relative to the checkpoint folder, in the order to prefer them — its folders, each checked to
    have been trained on this world model (a mismatch is an error naming the manifest). Without it,
    every sibling folder of ``checkpoint`` whose decoder records this world model's weights, by name.
    """
    import json

    from wmgen.decoders.pretrained import check_decoder_for_model, is_decoder_folder, world_model_record

    folder = Path(checkpoint)
    manifest = folder / DECODERS_MANIFEST
    if manifest.is_file():
        try:
            listed = json.loads(manifest.read_text())["decoders"]
        except (ValueError, KeyError, TypeError) as e:
            raise WmgenError(f"{manifest}: expected {{\"decoders\": [folder, ...]}} ({e}); fix or delete it") from None
        if not isinstance(listed, list) or not all(isinstance(p, str) for p in listed):
            raise WmgenError(f"{manifest}: field 'decoders' must be a list of folder paths")
        found = []
        for rel in listed:
            path = (folder / rel).resolve()
            if not is_decoder_folder(path):
                raise WmgenError(f"{manifest}: {rel!r} is not a decoder folder ({path}); fix the list")
            check_decoder_for_model(path, folder)
            found.append(path)
        return found
    found = []
    for sibling in sorted(p for p in folder.resolve().parent.iterdir() if p.is_dir() and p != folder.resolve()):
        if not is_decoder_folder(sibling) or world_model_record(sibling) is None:
            continue
        try:
            check_decoder_for_model(sibling, folder)
        except ValueError:
            continue  # trained for another world model
        found.append(sibling)
    return found


def check_decoder_fits(decoder: Decoder, model, where: str = "the decoder") -> None:
    """WmgenError when a decoder was trained for another model (latent size or geometry)."""
    spec, cfg = decoder.spec, model.cfg
    if spec.latent_dim != cfg.latent_dim:
        raise WmgenError(
            f"{where}: decoder latent_dim {spec.latent_dim} does not match the world model's "
            f"{cfg.latent_dim} (state {cfg.state_dim} + history {cfg.history_dim}); "
            "it was trained on another checkpoint: retrain it with `wmgen train-decoder` on this "
            "one"
        )
    want = (cfg.num_cameras, cfg.image_size, cfg.image_size, cfg.bev_size, cfg.bev_classes)
    got = (spec.num_cameras, spec.image_height, spec.image_width, spec.bev_size, spec.bev_classes)
    if want != got:
        raise WmgenError(
            f"{where}: decoder output (cameras, H, W, BEV size, classes) = {got}, the world model "
            f"is built for {want}; retrain the decoder on this checkpoint"
        )


def reference_frame(rgb) -> torch.Tensor:
    """A recorded camera frame (NCAM, H, W, 3) uint8, as episodes hold them, → the ``reference``
    that ``decode_latents`` takes: (NCAM, 3, H, W) float in [0, 1]."""
    frame = torch.as_tensor(rgb)
    if frame.ndim != 4 or frame.shape[-1] != 3:
        raise ValueError(f"reference_frame: expected (NCAM, H, W, 3) uint8, got shape {tuple(frame.shape)}")
    return frame.permute(0, 3, 1, 2).float() / 255.0


def decode_latents(
    decoder: Decoder,
    latents: torch.Tensor,
    steps: int | None = None,
    generator: torch.Generator | None = None,
    reference: torch.Tensor | None = None,
) -> DecodedFrames:
    """Decode z (B, T, L) → ``DecodedFrames`` (rgb in [0, 1]). ``steps`` (sampling steps) and
    ``generator`` (a seeded torch.Generator, for repeatable samples) reach only decoders whose
    ``decode`` takes them (diffusion); deterministic decoders ignore them. ``reference`` (B,
    NCAM, 3, H, W) in [0, 1], or (NCAM, 3, H, W) for B = 1: a real camera frame of each
    sequence's drive whose appearance to render, for decoders that take one (StyleGAN with
    ``appearance_dim`` > 0); others ignore it."""
    if latents.ndim != 3 or latents.shape[-1] != decoder.spec.latent_dim:
        raise WmgenError(
            f"latents have shape {tuple(latents.shape)}, the decoder expects (B, T, "
            f"{decoder.spec.latent_dim})"
        )
    options: dict = {}
    if steps is not None and accepts(decoder.decode, "steps"):
        options["steps"] = int(steps)
    if generator is not None and accepts(decoder.decode, "generator"):
        options["generator"] = generator
    if reference is not None and accepts(decoder.decode, "reference"):
        options["reference"] = reference[None] if reference.ndim == 4 else reference
    with torch.no_grad():
        out = decoder.decode(latents, **options)
    return DecodedFrames(out.rgb.clamp(0.0, 1.0), out.bev_logits)
