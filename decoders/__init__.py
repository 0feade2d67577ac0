"""Decoders: render latent states (with history) into camera RGB and BEV semantics.

One interface (``wmgen.decoders.base.Decoder``, with its declared capabilities), a registry by
name (``wmgen.decoders.registry``) and folders (``wmgen.decoders.pretrained``:
``Decoder.save_pretrained`` / ``Decoder.from_pretrained``); each decoder is one sub-package.
Installed as ``wmgen.decoders``.
"""

from wmgen.decoders.base import DecodedFrames, Decoder, DecoderSpec, DecoderStream, Pretraining
from wmgen.decoders.registry import DECODERS, build_decoder, decoder_class, load_decoder, save_decoder

__all__ = [
    "DECODERS", "DecodedFrames", "Decoder", "DecoderSpec", "DecoderStream", "Pretraining",
    "build_decoder", "decoder_class", "load_decoder", "save_decoder",
]
