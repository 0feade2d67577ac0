"""Real-DINOv2 loading: tiny checkpoints written here in the Hugging Face and official layouts."""

from __future__ import annotations

import pytest
import torch

from wmgen.model.dinov2_weights import load_dinov2_weights
from wmgen.model.vit import IMAGENET_MEAN, IMAGENET_STD, DinoV2ViT, ViTConfig

CFG = ViTConfig(image_size=32, patch_size=8, dim=32, depth=2, heads=2, layerscale_init=0.5)


def _images() -> torch.Tensor:
    return torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(0))


def test_hugging_face_folder_matches_transformers_dinov2(tmp_path):
    transformers = pytest.importorskip("transformers", reason="transformers gives the reference Dinov2Model")
    torch.manual_seed(0)
    hf_cfg = transformers.Dinov2Config(
        hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=128,
        patch_size=8, image_size=32, layerscale_value=0.5,
    )
    ref = transformers.Dinov2Model(hf_cfg).eval()
    with torch.no_grad():  # make every parameter non-trivial, so a mis-mapped key shows
        for p in ref.parameters():
            p.add_(0.05 * torch.randn_like(p))
    ref.save_pretrained(tmp_path / "dinov2-tiny")
    vit = DinoV2ViT(CFG).eval()
    load_dinov2_weights(vit, tmp_path / "dinov2-tiny")
    x = _images()
    mean, std = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    with torch.no_grad():
        expected = ref(pixel_values=(x - mean) / std).last_hidden_state
        got = vit(x)
    assert torch.allclose(got, expected, atol=1e-4), (got - expected).abs().max()


def test_official_pth_layout_round_trips_and_chunked_blocks(tmp_path):
    torch.manual_seed(1)
    src = DinoV2ViT(CFG).eval()
    state = {k: v.clone() for k, v in src.state_dict().items()}
    torch.save(state, tmp_path / "dinov2_tiny_pretrain.pth")
    chunked = {k.replace("blocks.1.", "blocks.0.1.").replace("blocks.0.n", "blocks.0.0.n"): v for k, v in state.items()}
    torch.save(chunked, tmp_path / "chunked.pth")
    x = _images()
    for name in ("dinov2_tiny_pretrain.pth", "chunked.pth"):
        dst = DinoV2ViT(CFG).eval()
        load_dinov2_weights(dst, tmp_path / name)
        with torch.no_grad():
            assert torch.equal(dst(x), src(x)), name


def test_mismatched_checkpoint_names_the_field(tmp_path):
    torch.save(DinoV2ViT(ViTConfig(image_size=32, patch_size=8, dim=48, depth=2, heads=2)).state_dict(),
               tmp_path / "wide.pth")
    with pytest.raises(ValueError, match="encoder.vit.dim"):
        load_dinov2_weights(DinoV2ViT(CFG), tmp_path / "wide.pth")
    with pytest.raises(FileNotFoundError, match="not found"):
        load_dinov2_weights(DinoV2ViT(CFG), tmp_path / "nothing.pth")


def test_encoder_loads_and_freezes_featurizer_from_config(tmp_path):
    from wmgen.model.encoder import EncoderConfig, PerceptionEncoder

    src = DinoV2ViT(CFG)
    torch.save(src.state_dict(), tmp_path / "w.pth")
    enc = PerceptionEncoder(
        EncoderConfig(vit=CFG, dim=32, heads=8, obs_dim=16, featurizer_weights=str(tmp_path / "w.pth"),
                      freeze_featurizer=True), route_size=32,
    )
    assert torch.equal(enc.featurizer.pos_embed, src.pos_embed)
    assert not any(p.requires_grad for p in enc.featurizer.parameters())
