"""The latent video-diffusion decoder on scene-grid latents (``DecoderSpec.layout == "bev"``):
build, loss and its gradient, decode and stream shapes, the per-camera conditioning maps,
save → load, and the config field's error."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F
from wmgen.decoders import build_decoder, load_decoder, save_decoder

from wmgen.model.presets import model_preset
from wmgen.model.world_model import WorldModel
from wmgen.sim.config import SENSOR_PRESETS

CONFIG = {"clip_frames": 4, "context_frames": 2, "grid_channels": 8}


@pytest.fixture(scope="module")
def spec():
    """The tiny grid model's spec (one 32×32 camera, 32×32 BEV), with a second camera looking
    back, so that the per-camera maps are told apart."""
    s = WorldModel(model_preset("tiny-bev", SENSOR_PRESETS["tiny"])).decoder_spec()
    front = s.grid["cameras"][0]
    ext = torch.tensor(front["extrinsics"])
    turn = torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0]))  # 180° about the vertical axis
    back = {"intrinsics": front["intrinsics"], "extrinsics": (turn @ ext).tolist()}
    return dataclasses.replace(s, num_cameras=2, grid={**s.grid, "cameras": [front, back]})


@pytest.fixture
def decoder(spec):
    torch.manual_seed(0)
    return build_decoder("diffusion", spec, CONFIG)


def _data(spec, b=2, t=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(b, t, spec.latent_dim, generator=g)
    rgb = torch.rand(b, t, spec.num_cameras, 3, spec.image_height, spec.image_width, generator=g)
    bev = torch.randint(0, spec.bev_classes, (b, t, spec.bev_size, spec.bev_size), generator=g)
    return z, rgb, bev


def test_loss_is_finite_and_differentiable_in_z(decoder, spec):
    assert decoder.grid is not None and spec.layout == "bev"
    z, rgb, bev = _data(spec)
    z.requires_grad_(True)
    total, terms = decoder.loss(z, rgb, bev, generator=torch.Generator().manual_seed(0))
    assert set(terms) == {"rgb", "bev"} and all(math.isfinite(float(v.detach())) for v in terms.values())
    total.backward()
    assert torch.isfinite(z.grad).all() and z.grad.abs().sum() > 0
    # one step trains the grid trunk, the map, the tokens, the UNet and the aligned BEV head, not the VAE
    before = {n: p.detach().clone() for n, p in decoder.named_parameters()}
    opt = torch.optim.Adam(decoder.trainable_parameters(), lr=1e-3)
    opt.step()
    changed = {n.split(".")[0] for n, p in decoder.named_parameters() if not torch.equal(p, before[n])}
    assert {"grid", "cond_map", "token", "unet", "bev_head"} <= changed and "vae" not in changed


def test_decode_and_stream_shapes(decoder, spec):
    z, _, _ = _data(spec, b=2, t=5)
    h, w, hb = spec.image_height, spec.image_width, spec.bev_size
    out = decoder.decode(z, steps=2)
    assert out.rgb.shape == (2, 5, 2, 3, h, w) and out.bev_logits.shape == (2, 5, spec.bev_classes, hb, hb)
    assert out.rgb.min() >= 0 and out.rgb.max() <= 1
    assert torch.equal(out.rgb, decoder.decode(z, steps=2).rgb)  # generator=None: a fixed seed
    assert torch.equal(decoder.decode(z, steps=1).bev_logits, out.bev_logits)  # BEV: no sampling
    stream = decoder.stream(steps=1, generator=torch.Generator().manual_seed(3))
    frames = [stream.push(z[:, t]) for t in range(4)]
    assert all(f.rgb.shape == (2, 1, 2, 3, h, w) for f in frames)
    assert all(f.bev_logits.shape == (2, 1, spec.bev_classes, hb, hb) for f in frames)
    assert torch.equal(frames[0].bev_logits[:, 0], out.bev_logits[:, 0])
    branch = stream.fork()
    assert torch.equal(stream.push(z[:, 4]).rgb, branch.push(z[:, 4]).rgb)


def test_each_camera_clip_gets_its_own_ground_point_map(decoder, spec):
    z, _, _ = _data(spec, b=2, t=3)
    with torch.no_grad():
        tokens, maps = decoder.conditioning(z)
        assert tokens.shape == (2 * 2, 3, decoder.config.cond_dim)
        assert maps.shape == (2 * 2, 3, decoder.config.cond_channels, *decoder.lat_hw)
        f = decoder.grid.features(z)
        cams = F.adaptive_avg_pool2d(decoder.grid.at_cameras(f), decoder.lat_hw)  # (B·T, NCAM·(G+1), h, w)
        per = cams.shape[1] // 2
        for b in range(2):
            for cam in range(2):
                for t in range(3):
                    want = decoder.cond_map(cams[b * 3 + t, None, cam * per:(cam + 1) * per])[0]
                    assert torch.allclose(maps[b * 2 + cam, t], want, atol=1e-6), (b, cam, t)
        assert not torch.allclose(maps[0], maps[1])  # front and back see different ground


def test_save_load_gives_identical_decode(decoder, spec, tmp_path):
    z, _, _ = _data(spec, b=1, t=6)
    save_decoder(decoder, tmp_path / "dec")
    loaded = load_decoder(tmp_path / "dec")
    assert loaded.config == decoder.config and loaded.spec == decoder.spec and loaded.spec.layout == "bev"
    a = decoder.decode(z, steps=2, generator=torch.Generator().manual_seed(5))
    b = loaded.decode(z, steps=2, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a.rgb, b.rgb) and torch.equal(a.bev_logits, b.bev_logits)


def test_bad_grid_config_and_latents_are_named(spec):
    with pytest.raises(ValueError, match="grid_channels"):
        build_decoder("diffusion", spec, {"grid_channels": 0})
    with pytest.raises(ValueError, match="latent_dim"):
        build_decoder("diffusion", dataclasses.replace(spec, latent_dim=spec.latent_dim + 1), CONFIG)
