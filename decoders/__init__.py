"""Decoders: render latent states (with history) into camera RGB and BEV semantics.

One interface (``wmgen.decoders.base.Decoder``) and a registry by name
(``wmgen.decoders.registry``); each decoder is one sub-package. Installed as
``wmgen.decoders``.
"""

from wmgen.decoders.base import DecodedFrames, Decoder, DecoderSpec
from wmgen.decoders.registry import DECODERS, build_decoder, decoder_class, load_decoder, save_decoder

__all__ = [
    "DECODERS", "DecodedFrames", "Decoder", "DecoderSpec",
    "build_decoder", "decoder_class", "load_decoder", "save_decoder",
]
