"""Studio core: quality metrics with known answers, action scripts, panels, videos, and
episodes/warm-up/imagination on the tiny dataset and checkpoint."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from wmgen.errors import WmgenError
from wmgen.sim.config import BEV_CLASSES
from wmgen.studio import quality, render
from wmgen.studio.imagine import parse_action_script

# ----------------------------------------------------------------------------- quality


def test_psnr_known_values():
    a = np.zeros((4, 8, 8, 3))
    assert quality.psnr(a, a) == 100.0  # identical: capped (documented)
    assert quality.psnr(a, a, max_db=None) == math.inf
    b = a + 0.1  # MSE = 0.01 -> 20 dB
    assert quality.psnr(b, a) == pytest.approx(20.0)
    # uint8 input is read as /255: a difference of 255 everywhere is MSE 1 -> 0 dB
    assert quality.psnr(
        np.full((2, 2, 3), 255, np.uint8), np.zeros((2, 2, 3), np.uint8)
    ) == pytest.approx(0.0)
    with pytest.raises(ValueError, match="shapes differ"):
        quality.psnr(a, a[:2])


def test_ssim_identical_and_degraded():
    rng = np.random.default_rng(0)
    img = rng.random((32, 32, 3))
    assert quality.ssim(img, img) == pytest.approx(1.0, abs=1e-9)
    noisy = np.clip(img + rng.normal(0, 0.2, img.shape), 0, 1)
    s_noisy = quality.ssim(noisy, img)
    assert 0.0 < s_noisy < 0.9
    # more noise, lower SSIM; symmetric in its arguments
    noisier = np.clip(img + rng.normal(0, 0.5, img.shape), 0, 1)
    assert quality.ssim(noisier, img) < s_noisy
    assert quality.ssim(img, noisy) == pytest.approx(s_noisy)
    # channels-first input gives the same value
    assert quality.ssim(
        noisy.transpose(2, 0, 1), img.transpose(2, 0, 1), channel_axis=0
    ) == pytest.approx(s_noisy)


def test_ssim_constant_images_known_value():
    # two constant images: sigma = 0, so SSIM = (2*mx*my + C1) / (mx^2 + my^2 + C1)
    x, y = np.full((16, 16, 1), 0.2), np.full((16, 16, 1), 0.6)
    c1 = 0.01**2
    assert quality.ssim(x, y) == pytest.approx((2 * 0.2 * 0.6 + c1) / (0.04 + 0.36 + c1))


def test_bev_iou_known_masks():
    target = np.zeros((4, 4), np.int64)
    target[:, 2:] = 1  # 8 px of class 1, 8 of class 0
    pred = np.zeros((4, 4), np.int64)
    pred[:, 1:] = 1  # 12 px of class 1
    out = quality.bev_iou(pred, target, ["a", "b", "c"])
    assert out["per_class"]["a"] == pytest.approx(4 / 8)
    assert out["per_class"]["b"] == pytest.approx(8 / 12)
    assert out["per_class"]["c"] is None  # absent from both: not in the mean
    assert out["miou"] == pytest.approx((0.5 + 8 / 12) / 2)
    # a class only predicted counts (IoU 0) and lowers the mean
    pred[0, 0] = 2
    out = quality.bev_iou(pred, target, 3)
    assert out["per_class"]["class_2"] == 0.0
    assert quality.bev_iou(target, target, BEV_CLASSES)["miou"] == 1.0


def test_temporal_consistency_known_value():
    real = np.zeros((3, 2, 2))
    real[1] = 0.5
    real[2] = 1.0  # changes by +0.5 per frame
    assert quality.temporal_consistency(real, real) == 0.0
    frozen = np.zeros_like(real)  # a decoder that does not move
    assert quality.temporal_consistency(frozen, real) == pytest.approx(0.5)
    assert quality.temporal_consistency(real + 0.3, real) == pytest.approx(
        0.0
    )  # offset is not flicker
    with pytest.raises(ValueError, match="at least 2 frames"):
        quality.temporal_consistency(real[:1], real[:1])


def test_sharpness_ratio_of_blurred_noisy_and_flat_images():
    rng = np.random.default_rng(0)
    real = rng.random((2, 16, 16, 3))
    assert quality.sharpness(real, real) == pytest.approx(1.0)
    assert quality.sharpness(real * 0.5, real) == pytest.approx(0.25)  # energy is quadratic in contrast
    blurred = (real + np.roll(real, 1, axis=1) + np.roll(real, 1, axis=2) + np.roll(real, (1, 1), axis=(1, 2))) / 4
    assert 0.0 < quality.sharpness(blurred, real) < 0.5
    flat = np.full_like(real, 0.4)
    assert quality.sharpness(flat, real) == 0.0 and quality.sharpness(real, flat) is None
    # a linear ramp has no Laplacian response: the ratio ignores smooth gradients
    ramp = np.broadcast_to(np.linspace(0, 1, 16)[None, None, :, None], real.shape)
    assert quality.sharpness(real + ramp, real) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="shapes differ"):
        quality.sharpness(real[:1], real)


def test_reconstruction_and_mean_metrics():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (3, 1, 16, 16, 3), dtype=np.uint8)
    bev = rng.integers(0, 5, (3, 8, 8))
    m = quality.reconstruction_metrics(rgb, rgb.astype(np.float32) / 255, bev, bev, BEV_CLASSES)
    assert m["psnr_db"] == 100.0 and m["ssim"] == pytest.approx(1.0) and m["bev_miou"] == 1.0
    assert m["temporal_consistency"] == pytest.approx(0.0, abs=1e-7) and m["frames"] == 3
    assert m["sharpness"] == pytest.approx(1.0)
    mean = quality.mean_metrics(
        [{**m, "psnr_db": 20.0}, {**m, "psnr_db": 30.0, "temporal_consistency": None}]
    )
    assert mean["psnr_db"] == 25.0 and mean["frames"] == 6
    assert list(mean["bev_iou"]) == list(BEV_CLASSES)


# ----------------------------------------------------------------------------- action scripts


def test_action_script_parsing_and_application():
    pa = torch.tensor([[0.1, 0.2]])
    s = parse_action_script("push:30@3-5")
    assert torch.allclose(s(2, pa), pa)  # before the push: the policy
    assert s(3, pa)[0, 0].item() == pytest.approx(30 / 45) and s(5, pa)[
        0, 1
    ].item() == pytest.approx(0.2)
    assert torch.allclose(s(6, pa), pa)
    assert s.overrides(4) and not s.overrides(6)
    s = parse_action_script("hold:-90,0.5")  # beyond 45 deg clips to full lock
    assert s(0, pa).tolist() == [[-1.0, 0.5]] and s(100, pa).tolist() == [[-1.0, 0.5]]
    s = parse_action_script("brake@2-6; push:10,1@4")
    assert s(2, pa)[0].tolist() == pytest.approx([0.1, -1.0])
    assert s(4, pa)[0].tolist() == pytest.approx([10 / 45, 1.0])  # later item wins
    assert parse_action_script("brake:0.5@0-")(50, pa)[0, 1].item() == -0.5
    assert parse_action_script("accel:0.3@1")(1, pa)[0, 1].item() == pytest.approx(0.3)
    for spec in ("policy", "", " ; "):
        assert torch.equal(parse_action_script(spec)(0, pa), pa)


@pytest.mark.parametrize(
    "spec, bad",
    [
        ("jump@3", "jump"),
        ("push:abc@3", "abc"),
        ("push:30", "push:30"),
        ("push:30@5-2", "5-2"),
        ("push:30@x", "x"),
        ("accel:2@1", "2"),
        ("hold:10@3", "hold"),
        ("policy:3", "policy"),
        ("brake:-0.5@1", "brake"),
    ],
)
def test_action_script_errors_name_the_token(spec, bad):
    with pytest.raises(WmgenError) as e:
        parse_action_script(spec)
    assert bad in str(e.value)


# ----------------------------------------------------------------------------- render


def test_frame_panel_shapes_and_placeholders():
    rgb = np.zeros((2, 16, 16, 3), np.uint8)  # two cameras, side by side
    bev = np.ones((16, 16), np.uint8)
    p = render.frame_panel(
        rgb,
        torch.rand(2, 3, 16, 16),
        bev,
        bev,
        route=bev,
        policy_action=[0.2, 0.1],
        applied_action=[0.5, -0.3],
        caption="t=3",
        size=64,
    )
    assert p.dtype == np.uint8 and p.ndim == 3 and p.shape[2] == 3
    # 4 tiles of height 64 (+ header), cameras 128 wide, BEVs 64 wide, 3 gaps of 4
    assert p.shape[1] == 128 + 128 + 64 + 64 + 3 * 4
    assert p.shape[0] > 64 + 22
    im = render.frame_panel(None, rgb, None, bev, imagined=True, size=64)
    assert im.shape[1] == p.shape[1]
    # the real tiles are grey placeholders
    assert (im[24:34, 2:12] == render.PLACEHOLDER).all()
    col = render.frame_panel(rgb[0], rgb[0], bev, bev, size=32, layout="column")
    assert col.shape[1] == 32 and col.shape[0] >= 4 * 32
    g = render.grid([col, col, col], columns=3, gap=2)
    assert g.shape == (col.shape[0], 3 * 32 + 4, 3)
    with pytest.raises(ValueError, match="layout"):
        render.frame_panel(rgb, layout="diagonal")


@pytest.mark.parametrize("ext", [".webm", ".mp4"])
def test_video_round_trip(tmp_path, ext):
    frames = np.zeros((6, 48, 63, 3), np.uint8)  # odd width: padded to an even size
    for i in range(6):
        frames[i, :, : 10 * (i + 1)] = (200, 40, 40)
    path = render.write_video(tmp_path / f"clip{ext}", frames, fps=10)
    assert path.is_file() and not list(tmp_path.glob(".*tmp*"))
    back = render.read_video(path)
    assert back.shape[0] == 6 and back.shape[1:] == (48, 64, 3)
    # the bar grows frame by frame and stays red-ish after lossy coding
    red = (back[..., 0].astype(int) - back[..., 2].astype(int)) > 80
    widths = red[:, 24].sum(axis=1)
    assert all(abs(int(w) - 10 * (i + 1)) <= 3 for i, w in enumerate(widths))
    with pytest.raises(WmgenError, match="extension"):
        render.write_video(tmp_path / "clip.avi", frames)


def test_write_png(tmp_path):
    import cv2

    img = np.zeros((10, 12, 3), np.uint8)
    img[..., 0] = 255
    render.write_png(tmp_path / "a.png", img)
    back = cv2.imread(str(tmp_path / "a.png"))[..., ::-1]
    assert np.array_equal(back, img)


# ------------------------------------------------------------------- episodes, imagination


def test_load_recorded_and_batch(tiny_dataset):
    from wmgen.studio.episodes import load_recorded, model_batch

    ep = load_recorded(tiny_dataset, 1)
    t = ep.frames
    assert ep.rgb.shape == (t, 1, 32, 32, 3) and ep.bev.shape == (t, 32, 32)
    assert ep.scenario == "racetrack" and ep.sensors["bev"]["size"] == 32
    b = model_batch(ep, 2, 6)
    assert b["rgb"].shape == (1, 4, 1, 3, 32, 32) and b["rgb"].max() <= 1.0
    assert b["bev"].dtype == torch.int64 and b["route"].shape == (1, 4, 1, 32, 32)
    assert b["speed"].shape == (1, 4, 1) and b["action"].shape == (1, 4, 2)
    assert b["intrinsics"].shape == (1, 1, 3, 3) and b["extrinsics"].shape == (1, 1, 4, 4)
    assert torch.equal(b["action"][0], torch.from_numpy(ep.action[2:6]))
    with pytest.raises(WmgenError, match="not inside"):
        model_batch(ep, 0, t + 1)


def test_load_recorded_errors(tiny_dataset, tmp_path):
    from wmgen.studio.episodes import load_recorded

    with pytest.raises(WmgenError, match=r"drive 7 is out of range.*0\.\.1"):
        load_recorded(tiny_dataset, 7)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_recorded(tmp_path / "nope", 0)
    with pytest.raises(WmgenError, match="not a wmgen dataset"):
        load_recorded(tmp_path, 0)


def test_sensor_mismatch_is_named(tiny_dataset):
    from wmgen.sim.config import SENSOR_PRESETS
    from wmgen.studio.episodes import check_sensors, load_recorded

    ep = load_recorded(tiny_dataset, 0)
    check_sensors(ep, ep.sensors)
    with pytest.raises(WmgenError, match=r"width=32 vs 64.*--preset"):
        check_sensors(ep, SENSOR_PRESETS["small"].to_dict())
    # a checkpoint written before the range scan existed records no "range": it reads the
    # cameras and the BEV, so drives that also carry a scan fit it
    assert ep.sensors.get("range") is not None
    no_scan = {k: v for k, v in ep.sensors.items() if k != "range"}
    check_sensors(ep, no_scan)
    # a model that reads a scan refuses drives with another one
    other = {**ep.sensors, "range": {**ep.sensors["range"], "beams": ep.sensors["range"]["beams"] * 2}}
    with pytest.raises(WmgenError, match="range scan"):
        check_sensors(ep, other)


def test_warm_up_and_imagine(tiny_dataset, tiny_checkpoint):
    from wmgen.training.checkpoint import load_model

    from wmgen.studio.decoding import decode_latents, resolve_decoder
    from wmgen.studio.episodes import load_recorded
    from wmgen.studio.imagine import imagine, warm_up

    model, _ = load_model(tiny_checkpoint)
    ep = load_recorded(tiny_dataset, 0)
    r = warm_up(model, ep, 5)
    latent = model.cfg.latent_dim
    assert r.latents.shape == (1, 5, latent) and r.prior is not None
    # deterministic: the posterior means
    assert torch.equal(warm_up(model, ep, 5).latents, r.latents)
    im = imagine(model, r.final, 4, "push:30@1-2")
    assert im.latents.shape == (1, 4, latent)
    assert im.actions[0, 1, 0].item() == pytest.approx(30 / 45)
    assert torch.allclose(im.actions[0, 0], im.policy_actions[0, 0])
    assert im.actions[0, 2, 1].item() == pytest.approx(im.policy_actions[0, 2, 1].item())
    dec = resolve_decoder(model, "stylegan")
    assert dec is model.decoder
    frames = decode_latents(dec, im.latents, steps=7)  # steps ignored by stylegan
    assert (
        frames.rgb.shape == (1, 4, 1, 3, 32, 32) and 0 <= frames.rgb.min() and frames.rgb.max() <= 1
    )


def test_a_pushed_drive_warms_up_on_the_actions_it_applied(tiny_checkpoint):
    import dataclasses as dc

    from wmgen.training.checkpoint import load_model

    from wmgen.studio.episodes import drive_fresh, model_batch
    from wmgen.studio.imagine import warm_up

    model, meta = load_model(tiny_checkpoint)
    ep = drive_fresh("highway", 5, 8, meta["sensors"], disturb="30@2:3")
    assert ep.disturbed[2:5].all() and not np.allclose(ep.applied_action[2:5], ep.action[2:5])
    batch = model_batch(ep, 0, 8)
    assert torch.equal(batch["applied_action"][0], torch.from_numpy(ep.applied_action))
    r = warm_up(model, ep, 8)
    # the posterior's a*_{t-1} is what the drive executed: relabel the pushed frames with the
    # expert's labels and the warm-up follows the labels instead
    relabelled = dc.replace(ep, applied_action=ep.action.copy())
    assert not torch.allclose(warm_up(model, relabelled, 8).states[:, 3:], r.states[:, 3:])
    obs = model.encode(batch)
    with torch.no_grad():
        expected = model.observe(obs, batch["applied_action"], sample=False)
    assert torch.allclose(expected.states, r.states, atol=1e-6)


def test_resolve_decoder_errors(tiny_checkpoint, tmp_path):
    from wmgen.decoders.base import DecoderSpec
    from wmgen.decoders.registry import build_decoder, save_decoder
    from wmgen.training.checkpoint import load_model

    from wmgen.studio.decoding import resolve_decoder

    model, _ = load_model(tiny_checkpoint)
    with pytest.raises(WmgenError, match="unknown decoder 'nope'.*stylegan"):
        resolve_decoder(model, "nope")
    # a saved decoder of another latent size is refused, one of the right size is loaded
    spec = model.decoder.spec
    wrong = DecoderSpec(**{**spec.to_dict(), "latent_dim": spec.latent_dim + 1})
    save_decoder(build_decoder("stylegan", wrong, model.cfg.decoder_config), tmp_path / "wrong")
    with pytest.raises(WmgenError, match="latent_dim"):
        resolve_decoder(model, "stylegan", tmp_path / "wrong")
    save_decoder(model.decoder, tmp_path / "right")
    loaded = resolve_decoder(model, "stylegan", tmp_path / "right")
    z = torch.randn(1, 2, spec.latent_dim)
    assert torch.allclose(loaded.decode(z).rgb, model.decoder.decode(z).rgb)
    with pytest.raises(FileNotFoundError, match="--decoder-checkpoint"):
        resolve_decoder(model, "stylegan", tmp_path / "missing")


def test_bc_model_cannot_imagine(tiny_checkpoint):
    from wmgen.training.checkpoint import load_model

    from wmgen.studio.imagine import imagine

    model, _ = load_model(tiny_checkpoint)
    state = model.initial(1)
    model.cfg = dataclasses.replace(model.cfg, mode="bc")  # the same weights read as a bc model
    with pytest.raises(WmgenError, match="no prior"):
        imagine(model, state, 3, "policy")


def test_decode_latents_passes_steps_only_where_taken(tiny_checkpoint):
    from wmgen.decoders.base import DecodedFrames
    from wmgen.training.checkpoint import load_model

    from wmgen.studio.decoding import decode_latents

    model, _ = load_model(tiny_checkpoint)
    base = model.decoder
    seen = []

    class Sampler(type(base)):  # a decoder whose decode takes sampling steps, like diffusion's
        def decode(self, z, steps=10):
            seen.append(steps)
            out = base.decode(z)
            return DecodedFrames(out.rgb * 2.0, out.bev_logits)  # out of [0, 1]: must be clamped

    sampler = Sampler(base.spec, base.config)
    z = torch.randn(1, 3, base.spec.latent_dim)
    out = decode_latents(sampler, z, steps=4)
    assert seen == [4] and out.rgb.max() <= 1.0
    decode_latents(sampler, z)  # no steps given: the decoder's own default
    assert seen == [4, 10]
    with pytest.raises(WmgenError, match="latents have shape"):
        decode_latents(base, z[..., :-1])
