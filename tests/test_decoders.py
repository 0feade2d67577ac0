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


def test_stylegan_data_prior_starts_at_the_data_mean(tmp_path):
    """data_prior: after init_from_data the decoder's output is the data's mean frame and its
    BEV the per-cell majority class, whatever z; it saves and loads like any parameter, and
    without the option init_from_data changes nothing."""
    from wmgen.decoders.base import frame_statistics

    g = torch.Generator().manual_seed(3)
    layout = torch.randint(0, SPEC.bev_classes, (SPEC.bev_size, SPEC.bev_size), generator=g)

    def bev(t):  # each cell shows its layout class in ~70 % of the frames, a random one otherwise
        noise = torch.randint(0, SPEC.bev_classes, (t, SPEC.bev_size, SPEC.bev_size), generator=g)
        return torch.where(torch.rand(t, SPEC.bev_size, SPEC.bev_size, generator=g) < 0.6, layout, noise)

    windows = [
        {"rgb": torch.rand(4, SPEC.num_cameras, 3, SPEC.image_height, SPEC.image_width, generator=g) ** 2,
         "bev": bev(4)}
        for _ in range(3)
    ]
    rgb_mean, bev_freq = frame_statistics(windows, SPEC.bev_classes)
    frames = torch.cat([w["rgb"] for w in windows])
    assert torch.allclose(rgb_mean, frames.mean(0), atol=1e-6)
    assert torch.allclose(bev_freq.sum(0), torch.ones(SPEC.bev_size, SPEC.bev_size))

    z, _, _ = _targets()
    torch.manual_seed(0)
    plain = build_decoder("stylegan", SPEC, SMALL["stylegan"])
    before = {k: v.clone() for k, v in plain.state_dict().items()}
    assert not plain.uses_data_statistics and plain.init_from_data(rgb_mean, bev_freq) is False
    assert all(torch.equal(before[k], v) for k, v in plain.state_dict().items())
    assert not any("prior" in k for k in before)  # old checkpoints keep loading

    torch.manual_seed(0)
    dec = build_decoder("stylegan", SPEC, {**SMALL["stylegan"], "data_prior": True, "skip": True})
    assert dec.uses_data_statistics and dec.init_from_data(rgb_mean, bev_freq) is True
    out = dec.decode(z)
    err = {"with": float((out.rgb - rgb_mean).pow(2).mean()), "without": float((plain.decode(z).rgb - rgb_mean).pow(2).mean())}
    assert err["with"] < 0.05 * err["without"], err  # measured: 1.4 %
    assert float((out.bev == bev_freq.argmax(0)).float().mean()) > 0.95
    # every supervised scale starts at the pooled mean, so the multi-scale loss starts low too
    targets = (rgb_mean.expand(2, 3, *rgb_mean.shape), torch.randint(0, 5, (2, 3, 16, 16), generator=g))
    assert dec.loss(z, *targets)[1]["rgb"] < 0.05 * plain.loss(z, *targets)[1]["rgb"]
    path = save_decoder(dec, tmp_path / "dec")
    again = load_decoder(path)
    assert again.config.data_prior and torch.equal(again.decode(z).rgb, out.rgb)
    with pytest.raises(ValueError, match="BEV frequencies"):
        dec.init_from_data(rgb_mean, bev_freq[:, :8])


def _mean_frame_errors(model, decoder, data):
    """(decoder's RGB MSE, the data's mean frame's RGB MSE) on the posterior latents of ``data``."""
    from torch.utils.data import default_collate

    from wmgen.data.dataset import EpisodeWindowDataset

    ds = EpisodeWindowDataset(data, window=4, stride=4)
    batch = default_collate([ds[i] for i in range(len(ds))])
    with torch.no_grad():
        z = model.observe(model.encode(batch), batch["applied_action"], sample=False).latents
    rgb = decoder.decode(z).rgb
    return float((rgb - batch["rgb"]).pow(2).mean()), float((batch["rgb"].mean((0, 1)) - batch["rgb"]).pow(2).mean())


def test_trainers_start_a_data_prior_decoder_at_the_mean_frame(tiny_checkpoint, tiny_dataset, tmp_path):
    """Both trainers hand the decoder the data's statistics before the first step: after one
    step a data_prior StyleGAN renders about the mean frame (post hoc and jointly), one without
    it is far off."""
    from wmgen.training.checkpoint import load_model
    from wmgen.training.config import TrainConfig
    from wmgen.training.decoder_train import load_trained_decoder
    from wmgen.training.loop import train

    from wmgen.cli import main

    model, _ = load_model(tiny_checkpoint)
    errors = {}
    for prior in (True, False):
        out = tmp_path / f"posthoc-{prior}"
        args = ["train-decoder", "--checkpoint", str(tiny_checkpoint), "--decoder", "stylegan", "--data",
                str(tiny_dataset), "--out", str(out), "--steps", "1", "--batch-size", "1", "--quiet"]
        assert main(args + (["--set", "data_prior=true"] if prior else [])) == 0
        errors[prior] = _mean_frame_errors(model, load_trained_decoder(out, tiny_checkpoint), tiny_dataset)
    (with_prior, constant), (without, _) = errors[True], errors[False]
    assert with_prior < 1.5 * constant and without > 10 * constant, errors

    run = tmp_path / "joint"
    train(TrainConfig(data=str(tiny_dataset), out=str(run), preset="tiny", steps=1, batch_size=1, window=4,
                      progress=False, model_overrides={"decoder_config.data_prior": True}))
    joint, _ = load_model(run)
    assert joint.decoder.config.data_prior
    mse, constant = _mean_frame_errors(joint, joint.decoder, tiny_dataset)
    assert mse < 1.5 * constant, (mse, constant)


def test_declared_capabilities_of_the_built_in_decoders():
    """What each decoder needs and offers is declared on it (callers never compare names)."""
    from wmgen.decoders.registry import prepare_pretraining

    stylegan = build_decoder("stylegan", SPEC, SMALL["stylegan"])
    assert (stylegan.joint, stylegan.streams, stylegan.context_frames, stylegan.uses_reference) == (True, False, 0, False)
    assert stylegan.layouts == ("vector", "bev") and stylegan.pretraining_options == () and not stylegan.takes_steps
    assert build_decoder("stylegan", SPEC, {**SMALL["stylegan"], "appearance_dim": 4}).uses_reference
    with pytest.raises(NotImplementedError, match="does not stream"):
        stylegan.stream()
    assert prepare_pretraining("stylegan", {"vae": None}).overrides == {}
    pytest.importorskip("diffusers", reason="the diffusion decoder needs diffusers (pip install 'wmgen[diffusion]')")
    with pytest.raises(ValueError, match="--vae is only for --decoder diffusion, not 'stylegan'"):
        prepare_pretraining("stylegan", {"vae": "runs/vae"})
    diffusion = build_decoder("diffusion", SPEC, {"clip_frames": 4, "context_frames": 3})
    assert (diffusion.joint, diffusion.streams, diffusion.context_frames, diffusion.uses_reference) == (False, True, 3, True)
    assert diffusion.layouts == ("vector", "bev") and diffusion.pretraining_options == ("vae",) and diffusion.takes_steps
    assert diffusion.stream(steps=1).push(torch.randn(1, SPEC.latent_dim)).rgb.shape[:2] == (1, 1)
    with pytest.raises(ValueError, match="--decoder diffusion needs --vae VAE"):
        prepare_pretraining("diffusion", {"vae": None})
