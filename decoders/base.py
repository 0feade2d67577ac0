"""The decoder interface every registered decoder implements.

A decoder maps a latent sequence z (B, T, L) — the state s_t concatenated with the
history H_{t-1}, the conditioning of every reconstruction term of the ELBO — to
camera RGB clips and BEV semantics. Two kinds exist:

* joint decoders (``joint = True``, e.g. StyleGAN) are trained inside the ELBO
  with the world model: ``loss`` is differentiable w.r.t. z;
* post-hoc decoders (``joint = False``, e.g. latent diffusion) train afterwards on
  the frozen world model's latent sequences.

Optional keywords a decoder may take (callers pass only those its ``decode``/``loss`` name,
see ``accepts``): ``steps`` and ``generator`` (sampling decoders), ``reference`` (one real
camera frame per sequence, (B, NCAM, 3, H, W) in [0, 1], whose appearance to render).

What a decoder needs and offers, declared on the class so callers never compare names:

* ``layouts``: the state layouts (``DecoderSpec.layout``) it accepts;
* ``takes_steps``: whether ``decode`` samples, with a number of ``steps``;
* ``context_frames``: the frames before t that frame t is conditioned on (0: each frame alone);
* ``streams`` and ``stream()``: one frame per ``push(z_t)``, each after the frames before it;
* ``uses_reference``: whether a reference frame changes what it draws;
* ``pretraining_options`` and ``pretraining()``: its own pre-training step (the diffusion
  decoder's VAE), turned into config overrides and weights for a fresh ``wmgen train-decoder``.

Saved as a folder by ``save_pretrained`` and rebuilt by ``Decoder.from_pretrained``
(``wmgen.decoders.pretrained``).

Value ranges: ``DecodedFrames.rgb`` is in [0, 1] after ``decode`` (raw, unclamped
inside ``forward``); ``bev_logits`` are unnormalised class scores.
"""

from __future__ import annotations

import functools
import inspect
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol

import torch
from torch import nn


@dataclass(frozen=True)
class DecoderSpec:
    """What a decoder must produce; derived from the dataset's sensor config and the model."""

    latent_dim: int  # L = state_dim + history_dim
    num_cameras: int
    image_height: int
    image_width: int
    bev_size: int
    bev_classes: int
    # "vector": z = [s_t, H_t-1]; "bev": z is the flat scene grid [s_t, H_t-1] of
    # (state_channels + history_channels) × rows × cols cells, described by ``grid``
    layout: str = "vector"
    grid: dict | None = None  # the grid's geometry and the cameras (wmgen.model.grid_rssm.grid_layout)

    def __post_init__(self) -> None:
        if self.layout not in ("vector", "bev"):
            raise ValueError(f"decoder spec: layout must be 'vector' or 'bev', got {self.layout!r}")
        if self.layout == "bev" and not self.grid:
            raise ValueError("decoder spec: layout 'bev' needs the grid's geometry (spec.grid)")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class DecodedFrames:
    rgb: torch.Tensor  # (B, T, NCAM, 3, H, W)
    bev_logits: torch.Tensor  # (B, T, C, Hb, Wb)

    @property
    def bev(self) -> torch.Tensor:
        """Class labels (B, T, Hb, Wb), int64."""
        return self.bev_logits.argmax(dim=2)


class DecoderStream(Protocol):
    """Incremental decoding (``Decoder.stream``): ``push(z_t)`` with z_t (B, L) returns that one
    frame as DecodedFrames (B, 1, ...), rgb in [0, 1]; ``fork()`` copies the stream to branch."""

    def push(self, z_t: torch.Tensor) -> DecodedFrames: ...

    def fork(self) -> DecoderStream: ...


@dataclass
class Pretraining:
    """What a decoder's own pre-training step hands a fresh build (``Decoder.pretraining``)."""

    overrides: dict = field(default_factory=dict)  # fields of the decoder's config dataclass
    # submodule name -> its state dict, loaded (strictly) into that submodule after the build
    weights: dict[str, dict[str, torch.Tensor]] = field(default_factory=dict)

    def load_into(self, decoder: Decoder) -> None:
        for name, state in self.weights.items():
            decoder.get_submodule(name).load_state_dict(state)


class Decoder(nn.Module):
    """Base class. Subclasses set ``name`` and ``joint`` and implement ``forward`` and ``loss``;
    the other class attributes and properties below declare what else they do."""

    name: ClassVar[str] = ""
    joint: ClassVar[bool] = True  # trained inside the ELBO with the world model; False: post hoc
    layouts: ClassVar[tuple[str, ...]] = ("vector",)  # the state layouts (DecoderSpec.layout) it accepts
    streams: ClassVar[bool] = False  # ``stream()`` decodes one frame per push, after the frames before
    # train-decoder options its own pre-training step reads (``pretraining``), e.g. ("vae",)
    pretraining_options: ClassVar[tuple[str, ...]] = ()

    def __init__(self, spec: DecoderSpec, config: Any) -> None:
        super().__init__()
        if spec.layout not in self.layouts:
            raise ValueError(f"the {self.name} decoder accepts the state layouts {self.layouts}, not "
                             f"{spec.layout!r}: pick a decoder that does (wmgen decoders list them)")
        self.spec = spec
        self.config = config

    def forward(self, z: torch.Tensor) -> DecodedFrames:  # pragma: no cover - interface
        raise NotImplementedError

    def loss(
        self, z: torch.Tensor, rgb: torch.Tensor, bev: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:  # pragma: no cover - interface
        """Reconstruction loss against targets rgb (B, T, NCAM, 3, H, W) in [0, 1] and
        bev (B, T, Hb, Wb) int64: returns (total, {term: value})."""
        raise NotImplementedError

    @torch.no_grad()
    def decode(self, z: torch.Tensor, **options: Any) -> DecodedFrames:
        """Inference: frames for a latent sequence, rgb clamped to [0, 1]."""
        out = self.forward(z)
        return DecodedFrames(out.rgb.clamp(0.0, 1.0), out.bev_logits)

    @property
    def takes_steps(self) -> bool:
        """Whether ``decode`` takes sampling ``steps`` (a sampling decoder; a UI offers the count)."""
        return accepts(self.decode, "steps")

    @property
    def context_frames(self) -> int:
        """The frames before t that frame t is conditioned on, besides the history inside z_t:
        a caller decoding one frame at a time without ``stream`` passes the last
        ``context_frames + 1`` latents. Default 0: each frame decodes alone."""
        return 0

    def stream(
        self, steps: int | None = None, generator: torch.Generator | None = None,
        reference: torch.Tensor | None = None,
    ) -> DecoderStream:
        """A ``DecoderStream`` (decoders with ``streams``): ``steps`` and ``generator`` as for
        ``decode``; ``reference`` (B, NCAM, 3, H, W) in [0, 1], a real frame the first push continues."""
        raise NotImplementedError(
            f"the {self.name} decoder does not stream (streams = False); decode the last "
            f"context_frames + 1 = {self.context_frames + 1} latents with decode()"
        )

    @classmethod
    def pretraining(cls, options: dict[str, Any]) -> Pretraining:
        """For a fresh ``wmgen train-decoder``: turn the given options its pre-training step
        reads (``pretraining_options``, e.g. {"vae": folder}) into config overrides and weights
        (``wmgen.decoders.registry.prepare_pretraining`` refuses the options it does not read).
        Default: no such step, nothing to add."""
        return Pretraining()

    @property
    def uses_reference(self) -> bool:
        """Whether a ``reference`` frame given to ``decode`` changes what it draws (the decoder's
        appearance comes partly from it). Default: it takes none."""
        return False

    def check_reference(self, reference: torch.Tensor, batch: int) -> None:
        """ValueError unless ``reference`` is one camera frame per sequence, (batch, NCAM, 3, H, W)."""
        s = self.spec
        want = (batch, s.num_cameras, 3, s.image_height, s.image_width)
        if tuple(reference.shape) != want:
            raise ValueError(
                f"{self.name}: reference frame has shape {tuple(reference.shape)}, expected {want} "
                "(one real camera frame per sequence, values in [0, 1])"
            )

    @property
    def uses_data_statistics(self) -> bool:
        """Whether ``init_from_data`` wants the training data's statistics before the first step."""
        return False

    def init_from_data(self, rgb_mean: torch.Tensor, bev_freq: torch.Tensor) -> bool:
        """Start from the training data's statistics (see ``frame_statistics``) before the first
        step; returns whether the decoder used them. Default: it does not."""
        return False

    def config_dict(self) -> dict:
        return asdict(self.config)

    # ------------------------------------------------------------------ folders

    def save_pretrained(
        self, folder: str | os.PathLike, world_model: str | os.PathLike | None = None,
        provenance: dict | None = None,
    ) -> Path:
        """Write config.json + model.safetensors + provenance.json into ``folder``; with
        ``world_model`` (the world-model folder it was trained on) its fingerprint is recorded, so
        ``from_pretrained`` can refuse another model. Returns the folder."""
        from wmgen.decoders.pretrained import save_pretrained_decoder

        fingerprint = None
        if world_model is not None:
            from wmgen.model.pretrained import world_model_fingerprint

            fingerprint = world_model_fingerprint(world_model)
        return save_pretrained_decoder(self, folder, fingerprint, provenance)

    @classmethod
    def from_pretrained(
        cls, folder: str | os.PathLike, world_model: str | os.PathLike | None = None,
    ) -> Decoder:
        """The decoder saved in ``folder`` (either layout, or a train-decoder run), in eval mode,
        built by the registry from the name in its config; on a subclass the folder must hold
        that decoder. With ``world_model`` (a world-model folder): refused unless trained on it."""
        from wmgen.decoders.pretrained import load_pretrained_decoder

        return load_pretrained_decoder(folder, world_model, expect=cls).eval()


def accepts(method: Callable, option: str) -> bool:
    """Whether a decoder's ``decode``/``loss`` names the keyword ``option`` (e.g. ``steps``,
    ``generator``, ``reference``); a bare ``**options`` does not count. Cached per function
    (the world model asks every training step)."""
    return _names(getattr(method, "__func__", method), option)


@functools.lru_cache(maxsize=256)
def _names(function: Callable, option: str) -> bool:
    try:
        return option in inspect.signature(function).parameters
    except (TypeError, ValueError):
        return False


@torch.no_grad()
def frame_statistics(windows, bev_classes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean RGB frame (NCAM, 3, H, W), frequency of each BEV class per cell (C, Hb, Wb)) over
    the frames of ``windows``: dataset items with ``rgb`` (T, NCAM, 3, H, W) in [0, 1] and
    ``bev`` (T, Hb, Wb) class ids."""
    rgb_sum, counts, frames = None, None, 0
    for item in windows:
        rgb, bev = item["rgb"].double(), item["bev"].long()
        hot = torch.stack([(bev == c).sum(0) for c in range(bev_classes)]).double()  # (C, Hb, Wb)
        rgb_sum = rgb.sum(0) if rgb_sum is None else rgb_sum + rgb.sum(0)
        counts = hot if counts is None else counts + hot
        frames += rgb.shape[0]
    if not frames:
        raise ValueError("frame_statistics: no frames given")
    return (rgb_sum / frames).float(), (counts / frames).float()


def init_decoder_from_dataset(decoder: Decoder, dataset, windows: int = 64) -> bool:
    """Before a fresh training's first step: hand ``decoder`` the frame statistics of up to
    ``windows`` windows spread evenly over ``dataset`` if it asks for them (reads nothing
    otherwise). Returns whether it used them."""
    if not decoder.uses_data_statistics or len(dataset) == 0:
        return False
    n = min(windows, len(dataset))
    picks = sorted({round(i * (len(dataset) - 1) / max(n - 1, 1)) for i in range(n)})
    rgb_mean, bev_freq = frame_statistics((dataset[i] for i in picks), decoder.spec.bev_classes)
    return decoder.init_from_data(rgb_mean, bev_freq)
