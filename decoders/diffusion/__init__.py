"""The latent video-diffusion decoder: a frozen diffusers AutoencoderKL + a spatio-temporal
UNet over its latents, EDM-preconditioned, trained post hoc on a frozen world model's latents
(``wmgen train-vae``, ``wmgen train-decoder``). Needs the ``diffusion`` extra (diffusers)."""

import diffusers  # noqa: F401  (fail here, where the registry names the extra to install)
from wmgen.decoders.diffusion.config import DiffusionConfig
from wmgen.decoders.diffusion.model import DiffusionDecoder, DiffusionStream

CONFIG_CLASS = DiffusionConfig
DECODER_CLASS = DiffusionDecoder

__all__ = [
    "CONFIG_CLASS",
    "DECODER_CLASS",
    "DiffusionConfig",
    "DiffusionDecoder",
    "DiffusionStream",
]
