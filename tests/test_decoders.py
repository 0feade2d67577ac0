"""Every registered decoder: shapes, a training step, save -> load identical, decoding imagination."""

from __future__ import annotations

import pytest
import torch

from wmgen.decoders import DECODERS, DecoderSpec, build_decoder, load_decoder, save_decoder
from wmgen.decoders.registry import decoder_class

SPEC = DecoderSpec(latent_dim=24, num_cameras=2, image_height=32, image_width=32, bev_size=16, bev_classes=5)
SMALL = {"stylegan": {"style_dim": 16, "base_channels": 16, "min_channels": 8}}


@pytest.fixture(params=sorted(DECODERS))
def decoder(request):
    torch.manual_seed(0)
    return build_decoder(request.param, SPEC, SMALL.get(request.param))


def _targets(b=2, t=3):
    g = torch.Generator().manual_seed(1)
    rgb = torch.rand(b, t, SPEC.num_cameras, 3, SPEC.image_height, SPEC.image_width, generator=g)
    bev = torch.randint(0, SPEC.bev_classes, (b, t, SPEC.bev_size, SPEC.bev_size), generator=g)
    return torch.randn(b, t, SPEC.latent_dim, generator=g), rgb, bev


def test_shapes_and_value_range(decoder):
    z, _, _ = _targets()
    out = decoder.decode(z)
    assert out.rgb.shape == (2, 3, 2, 3, 32, 32)
    assert out.bev_logits.shape == (2, 3, 5, 16, 16) and out.bev.shape == (2, 3, 16, 16)
    assert out.rgb.min() >= 0 and out.rgb.max() <= 1


def test_one_training_step_lowers_the_loss(decoder):
    z, rgb, bev = _targets()
    opt = torch.optim.Adam(decoder.parameters(), lr=1e-2)
    before, terms = decoder.loss(z, rgb, bev)
    assert {"rgb", "bev"} <= set(terms)
    for _ in range(5):
        loss, _ = decoder.loss(z, rgb, bev)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after, _ = decoder.loss(z, rgb, bev)
    assert after < before


def test_save_load_is_identical(decoder, tmp_path):
    z, _, _ = _targets()
    save_decoder(decoder, tmp_path / "dec")
    loaded = load_decoder(tmp_path / "dec")
    assert type(loaded) is type(decoder) and loaded.spec == decoder.spec
    assert torch.equal(loaded.decode(z).rgb, decoder.decode(z).rgb)


def test_decodes_an_imagined_rollout():
    from test_model import fake_batch, tiny_config
    from wmgen.model.world_model import WorldModel

    torch.manual_seed(0)
    model = WorldModel(tiny_config()).eval()
    batch = fake_batch()
    with torch.no_grad():
        roll = model.observe(model.encode(batch), batch["action"], sample=False)
        imagined = model.imagine(roll.final, horizon=6, actions=lambda k, a: a.clamp(-0.2, 0.2))
    out = model.decode(imagined)
    assert out.rgb.shape[:2] == (2, 6) and torch.isfinite(out.rgb).all()


def test_unknown_decoder_lists_the_known_ones(tmp_path):
    with pytest.raises(ValueError, match="registered decoders: .*stylegan"):
        decoder_class("nope")
    with pytest.raises(FileNotFoundError, match="decoder.json"):
        load_decoder(tmp_path)


def test_modulated_conv_equals_stylegan2_per_sample_weights():
    import torch.nn.functional as F

    from wmgen.decoders.stylegan.model import ModulatedConv2d

    torch.manual_seed(0)
    conv = ModulatedConv2d(8, 6, 3, style_dim=5)
    x, w = torch.randn(4, 8, 9, 9), torch.randn(4, 5)
    style = conv.affine(w)
    weight = conv.scale * conv.weight[None] * style[:, None, :, None, None]  # (N, Cout, Cin, k, k)
    weight = weight * torch.rsqrt(weight.pow(2).sum(dim=(2, 3, 4), keepdim=True) + 1e-8)
    ref = F.conv2d(x.reshape(1, 32, 9, 9), weight.reshape(24, 8, 3, 3), padding=1, groups=4)
    ref = ref.reshape(4, 6, 9, 9) + conv.bias[None, :, None, None]
    assert torch.allclose(conv(x, w), ref, atol=1e-5)


def test_stylegan_spatial_input_and_skip():
    """spatial_input makes the first layer's grid depend on z; skip makes every scale's output
    a residual over the upsampled coarser one. Both train."""
    import torch.nn.functional as F

    z, rgb, bev = _targets()
    torch.manual_seed(0)
    dec = build_decoder("stylegan", SPEC, {**SMALL["stylegan"], "spatial_input": True, "skip": True})
    branch = dec.bev_branch
    w = dec.mapping(z.flatten(0, 1))
    grid = branch.base(w).view(-1, *branch.const.shape[1:])
    assert not torch.allclose(grid[0], grid[1])  # the grid differs between latents
    x = branch.const + grid
    outs, expected = branch(w), []
    for block, head in zip(branch.blocks, branch.heads):
        x = block(x, w)
        y = head(x, w)
        if expected:
            y = y + F.interpolate(expected[-1], size=y.shape[-2:], mode="bilinear", align_corners=False)
        expected.append(y)
    assert len(outs) == len(expected) > 1
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(outs, expected))
    plain = build_decoder("stylegan", SPEC, SMALL["stylegan"])
    assert plain.bev_branch.base is None and not plain.bev_branch.skip
    opt = torch.optim.Adam(dec.parameters(), lr=1e-2)
    before, _ = dec.loss(z, rgb, bev)
    for _ in range(5):
        loss, _ = dec.loss(z, rgb, bev)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert dec.loss(z, rgb, bev)[0] < before


def test_stylegan_without_equalized_lr_starts_the_same_and_learns_faster():
    """equalized_lr=False stores the He-scaled weights: the same function at the same seed,
    but one Adam step of the same lr moves the output further (a layer changes ~lr/scale,
    not ~lr, relative to its size)."""
    z, rgb, bev = _targets()
    decs = {}
    for eq in (True, False):
        torch.manual_seed(0)
        decs[eq] = build_decoder("stylegan", SPEC, {**SMALL["stylegan"], "equalized_lr": eq})
    conv = decs[False].rgb_branch.blocks[0].conv1
    assert conv.scale == 1.0 and decs[True].rgb_branch.blocks[0].conv1.scale < 1.0
    with torch.no_grad():
        start = {eq: d(z).rgb.clone() for eq, d in decs.items()}
    assert torch.allclose(start[True], start[False], atol=1e-5)
    moved = {}
    for eq, dec in decs.items():
        opt = torch.optim.Adam(dec.parameters(), lr=1e-3)
        loss, _ = dec.loss(z, rgb, bev)
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            moved[eq] = float((dec(z).rgb - start[eq]).abs().mean())
    assert moved[False] > 1.5 * moved[True]  # measured: 2.0x at this size
    # and the field round-trips through a checkpoint's config
    assert build_decoder("stylegan", SPEC, {**SMALL["stylegan"], "equalized_lr": False}).config.equalized_lr is False
