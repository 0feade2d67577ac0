"""The StyleGAN-like decoder, trained jointly inside the ELBO."""

from wmgen.decoders.stylegan.config import StyleGANConfig
from wmgen.decoders.stylegan.model import StyleGANDecoder

CONFIG_CLASS = StyleGANConfig
DECODER_CLASS = StyleGANDecoder

__all__ = ["CONFIG_CLASS", "DECODER_CLASS", "StyleGANConfig", "StyleGANDecoder"]
