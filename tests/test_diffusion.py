"""The latent video-diffusion decoder: EDM math, sampling, autoregression, save/load, the
train-vae and train-decoder commands end to end, and the errors a user meets."""

from __future__ import annotations

import json
import math
import shutil

import pytest
import torch
from wmgen.decoders import DecoderSpec, build_decoder, load_decoder, save_decoder
from wmgen.decoders.diffusion import edm

from wmgen.cli import main

SPEC = DecoderSpec(
    latent_dim=24, num_cameras=2, image_height=32, image_width=32, bev_size=16, bev_classes=5
)


@pytest.fixture
def decoder():
    torch.manual_seed(0)
    return build_decoder("diffusion", SPEC, {"clip_frames": 4, "context_frames": 2})


def _data(b=2, t=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(b, t, SPEC.latent_dim, generator=g)
    rgb = torch.rand(b, t, SPEC.num_cameras, 3, SPEC.image_height, SPEC.image_width, generator=g)
    bev = torch.randint(0, SPEC.bev_classes, (b, t, SPEC.bev_size, SPEC.bev_size), generator=g)
    return z, rgb, bev


# ----------------------------------------------------------------------------- EDM math


def test_preconditioning_limits_and_diffusers_agree():
    from diffusers import EDMEulerScheduler

    sd = 0.7
    sigma = torch.tensor([1e-6, 0.3, 1.0, 5.0, 1e4], dtype=torch.float64)
    c_skip, c_out, c_in, c_noise = edm.edm_coefficients(sigma, sd)
    # sigma -> 0: D(x) = x whatever the network says (identity); sigma -> inf: D = sd * F
    assert c_skip[0] == pytest.approx(1.0, abs=1e-9) and c_out[0] == pytest.approx(0.0, abs=1e-5)
    assert c_skip[-1] == pytest.approx(0.0, abs=1e-6) and c_out[-1] == pytest.approx(sd, rel=1e-6)
    # the network input c_in * (y + sigma n) has unit variance for data of std sd
    assert torch.allclose(c_in * (sigma**2 + sd**2).sqrt(), torch.ones_like(sigma))
    assert torch.allclose(edm.loss_weight(sigma, sd), 1 / c_out**2)
    sched = EDMEulerScheduler(sigma_data=sd)
    x, f = torch.randn(5, 3, dtype=torch.float64), torch.randn(5, 3, dtype=torch.float64)
    for i, s in enumerate(sigma[1:4].tolist()):
        ours = c_skip[i + 1] * x + c_out[i + 1] * f
        assert torch.allclose(sched.precondition_outputs(x, f, s), ours)
        assert torch.allclose(sched.precondition_inputs(x, s), c_in[i + 1] * x)
        assert float(sched.precondition_noise(torch.tensor(s))) == pytest.approx(
            float(c_noise[i + 1])
        )


def test_training_sigmas_are_lognormal_and_the_loss_has_unit_scale():
    g = torch.Generator().manual_seed(0)
    sig = edm.training_sigmas(40_000, -0.4, 1.2, generator=g)
    assert float(sig.log().mean()) == pytest.approx(-0.4, abs=0.03)
    assert float(sig.log().std()) == pytest.approx(1.2, abs=0.03)
    # with F = 0 the weighted loss is 1 in expectation at every sigma (EDM eq. 8)
    sd = 1.0
    for s in (0.05, 1.0, 20.0):
        y = sd * torch.randn(100_000, generator=g, dtype=torch.float64)
        x = y + s * torch.randn(100_000, generator=g, dtype=torch.float64)
        c_skip = edm.edm_coefficients(torch.tensor(s, dtype=torch.float64), sd)[0]
        loss = edm.loss_weight(torch.tensor(s, dtype=torch.float64), sd) * (c_skip * x - y) ** 2
        assert float(loss.mean()) == pytest.approx(1.0, rel=0.03)


# ----------------------------------------------------------------------------- the decoder


def test_shapes_determinism_and_steps(decoder):
    z, _, _ = _data()
    out = decoder.decode(z)
    assert out.rgb.shape == (2, 3, 2, 3, 32, 32) and out.bev_logits.shape == (2, 3, 5, 16, 16)
    assert out.rgb.min() >= 0 and out.rgb.max() <= 1
    assert torch.equal(out.rgb, decoder.decode(z).rgb)  # generator=None: a fixed seed
    a = decoder.decode(z, generator=torch.Generator().manual_seed(1)).rgb
    b = decoder.decode(z, generator=torch.Generator().manual_seed(2)).rgb
    assert not torch.equal(a, b)
    for steps in (1, 2, 8):
        assert torch.isfinite(decoder.decode(z, steps=steps).rgb).all()
    assert torch.equal(decoder.decode(z, steps=1).bev_logits, out.bev_logits)  # BEV: no sampling
    with pytest.raises(ValueError, match="unknown decode options"):
        decoder.decode(z, stpes=2)


def test_autoregressive_decode_beyond_one_clip(decoder, monkeypatch):
    calls = []
    original = decoder.sample_clip

    def spy(tokens, maps, context, steps, generator):
        calls.append((tokens.shape[1], 0 if context is None else context.shape[1]))
        return original(tokens, maps, context, steps, generator)

    monkeypatch.setattr(decoder, "sample_clip", spy)
    z, _, _ = _data(b=1, t=9)
    out = decoder.decode(z, steps=2)
    assert out.rgb.shape[:2] == (1, 9) and torch.isfinite(out.rgb).all()
    # clip 4, context 2: frames 0-3, then (2 context + 2 new) twice, then 2 context + 1 new
    assert calls == [(4, 0), (4, 2), (4, 2), (3, 2)]
    # frames of a clip depend on the context they continue
    tokens, maps = decoder.conditioning(z[:, :3])
    g = torch.Generator()
    ctx = torch.randn(2, 2, decoder.lat_c, *decoder.lat_hw)
    x1 = decoder.sample_clip(tokens, maps, ctx, 2, g.manual_seed(0))
    x2 = decoder.sample_clip(tokens, maps, ctx + 1.0, 2, g.manual_seed(0))
    assert torch.equal(x1[:, :2], ctx) and not torch.allclose(x1[:, 2], x2[:, 2])


def test_a_reference_frame_is_the_first_clips_context(decoder, monkeypatch):
    """``decode(z, reference=frame)``: the VAE latents of the real frame are the context the first
    clip continues from (conditioned on z_0), and are not among the T frames returned."""
    from wmgen.decoders.diffusion.vae import encode_frames

    calls = []
    original = decoder.sample_clip

    def spy(tokens, maps, context, steps, generator):
        calls.append((tokens.shape[1], None if context is None else context.clone()))
        return original(tokens, maps, context, steps, generator)

    monkeypatch.setattr(decoder, "sample_clip", spy)
    z, rgb, _ = _data(b=1, t=5)
    ref = rgb[:, 0]  # (B, NCAM, 3, H, W)
    out = decoder.decode(z, steps=2, generator=torch.Generator().manual_seed(0), reference=ref)
    assert out.rgb.shape[:2] == (1, 5) and decoder.uses_reference
    # clip 4, context 2: the reference + 3 new frames, then 2 context + 2 new
    assert [(f, None if c is None else c.shape[1]) for f, c in calls] == [(4, 1), (4, 2)]
    with torch.no_grad():
        want = encode_frames(decoder.vae, ref.flatten(0, 1))
    assert torch.allclose(calls[0][1][:, 0], want)
    alone = decoder.decode(z, steps=2, generator=torch.Generator().manual_seed(0))
    assert not torch.allclose(alone.rgb, out.rgb)
    # the one-frame-at-a-time stream starts from the same context
    calls.clear()
    stream = decoder.stream(steps=2, generator=torch.Generator().manual_seed(0), reference=ref)
    assert stream.push(z[:, 0]).rgb.shape == (1, 1, 2, 3, 32, 32)
    assert calls[0][0] == 2 and torch.allclose(calls[0][1][:, 0], want)
    with pytest.raises(ValueError, match="reference frame has shape"):
        decoder.decode(z, steps=2, reference=ref[0])


def test_stream_decodes_one_frame_at_a_time(decoder):
    z, _, _ = _data(b=1, t=5)
    stream = decoder.stream(steps=2, generator=torch.Generator().manual_seed(3))
    frames = [stream.push(z[:, t]) for t in range(4)]
    assert all(f.rgb.shape == (1, 1, 2, 3, 32, 32) for f in frames)
    assert stream.lat_ctx.shape[1] == decoder.config.context_frames
    branch = stream.fork()
    assert torch.equal(stream.push(z[:, 4]).rgb, branch.push(z[:, 4]).rgb)


def test_one_training_step_is_finite_and_updates_only_trainable_weights(decoder):
    z, rgb, bev = _data()
    total, terms = decoder.loss(z, rgb, bev, generator=torch.Generator().manual_seed(0))
    assert set(terms) == {"rgb", "bev"} and all(
        math.isfinite(float(v.detach())) for v in terms.values()
    )
    assert float(terms["rgb"].detach()) == pytest.approx(
        1.0, abs=0.7
    )  # EDM weighting: O(1) at init
    before = {n: p.detach().clone() for n, p in decoder.named_parameters()}
    opt = torch.optim.Adam(decoder.trainable_parameters(), lr=1e-3)
    opt.zero_grad()
    total.backward()
    opt.step()
    changed = {n for n, p in decoder.named_parameters() if not torch.equal(p, before[n])}
    assert any(n.startswith("unet.") for n in changed) and any(
        n.startswith("bev_head.") for n in changed
    )
    assert not any(n.startswith("vae.") for n in changed)
    assert all(torch.isfinite(p).all() for p in decoder.parameters())


def test_save_load_gives_identical_decode(decoder, tmp_path):
    z, _, _ = _data(t=6)
    save_decoder(decoder, tmp_path / "dec")
    loaded = load_decoder(tmp_path / "dec")
    assert loaded.config == decoder.config
    a = decoder.decode(z, steps=2, generator=torch.Generator().manual_seed(5))
    b = loaded.decode(z, steps=2, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a.rgb, b.rgb) and torch.equal(a.bev_logits, b.bev_logits)


def test_bad_config_and_sizes_are_named():
    with pytest.raises(ValueError, match="context_frames"):
        build_decoder("diffusion", SPEC, {"clip_frames": 4, "context_frames": 4})
    with pytest.raises(ValueError, match="multiples of 32"):
        build_decoder("diffusion", SPEC, {"unet_channels": [48, 96]})
    odd = DecoderSpec(
        latent_dim=8, num_cameras=1, image_height=36, image_width=36, bev_size=8, bev_classes=5
    )
    with pytest.raises(ValueError, match="divisible by 8"):
        build_decoder("diffusion", odd)


def test_configs_written_before_the_grid_fields_load():
    from pathlib import Path

    from wmgen.decoders.diffusion import DiffusionConfig

    meta = json.loads((Path(__file__).parents[1] / "checkpoints/small-wm-diffusion/config.json").read_text())
    assert "grid_channels" not in meta["config"] and "layout" not in meta["spec"]
    assert DiffusionConfig(**meta["config"]).grid_channels == DiffusionConfig().grid_channels
    with pytest.raises(ValueError, match="diffusion.cond_channels"):
        DiffusionConfig(cond_channels=0)


def test_decoders_command_lists_diffusion_installed(capsys):
    assert main(["decoders", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["diffusion"]["status"] == "installed"


# ----------------------------------------------------------------------------- commands end to end


@pytest.fixture(scope="module")
def tiny_vae(tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("vae") / "vae"
    assert (
        main(
            [
                "train-vae",
                "--data",
                str(tiny_dataset),
                "--out",
                str(out),
                "--steps",
                "3",
                "--batch-size",
                "4",
                "--checkpoint-every",
                "2",
                "--quiet",
            ]
        )
        == 0
    )
    return out


def test_train_vae_writes_a_diffusers_folder_and_resumes(tiny_vae, tiny_dataset, tmp_path):
    from wmgen.decoders.diffusion.vae import load_vae

    assert json.loads((tiny_vae / "latest.json").read_text())["step"] == 3
    vae = load_vae(tiny_vae)
    assert vae.config.scaling_factor != 1.0  # calibrated on the data
    lines = [json.loads(ln) for ln in (tiny_vae / "metrics.jsonl").read_text().splitlines()]
    assert lines[-1]["step"] == 3 and "psnr" in lines[-1] and math.isfinite(lines[-1]["l1"])
    run = tmp_path / "vae"
    shutil.copytree(tiny_vae, run)
    assert (
        main(
            [
                "train-vae",
                "--data",
                str(tiny_dataset),
                "--out",
                str(run),
                "--steps",
                "4",
                "--batch-size",
                "4",
                "--checkpoint-every",
                "2",
                "--resume",
                "--quiet",
            ]
        )
        == 0
    )
    assert json.loads((run / "latest.json").read_text())["step"] == 4
    # a second run into the same --out without --resume is refused
    assert (
        main(
            ["train-vae", "--data", str(tiny_dataset), "--out", str(run), "--steps", "4", "--quiet"]
        )
        == 2
    )


def _train_decoder(ckpt, data, vae, out, steps, *extra):
    return main(
        [
            "train-decoder",
            "--checkpoint",
            str(ckpt),
            "--data",
            str(data),
            "--vae",
            str(vae),
            "--out",
            str(out),
            "--steps",
            str(steps),
            "--batch-size",
            "2",
            "--checkpoint-every",
            "2",
            "--quiet",
            *extra,
        ]
    )


def test_train_decoder_end_to_end_and_exact_resume(
    tiny_checkpoint, tiny_dataset, tiny_vae, tmp_path
):
    from safetensors.torch import load_file
    from wmgen.training.checkpoint import load_model
    from wmgen.training.decoder_train import load_trained_decoder

    assert _train_decoder(tiny_checkpoint, tiny_dataset, tiny_vae, tmp_path / "b", 4) == 0
    # "kill -9" after the step-2 checkpoint, in the middle of writing step 4: then --resume
    shutil.copytree(tmp_path / "b", tmp_path / "a")
    (tmp_path / "a" / "step_000004").rename(tmp_path / "a" / ".step_000004.tmp")
    (tmp_path / "a" / "latest.json").write_text(
        json.dumps({"checkpoint": "step_000002", "step": 2})
    )
    assert (
        _train_decoder(tiny_checkpoint, tiny_dataset, tiny_vae, tmp_path / "a", 4, "--resume") == 0
    )
    wa = load_file(str(tmp_path / "a" / "step_000004" / "model.safetensors"))
    wb = load_file(str(tmp_path / "b" / "step_000004" / "model.safetensors"))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)  # resume is exact
    lines = [json.loads(ln) for ln in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert lines[-1]["step"] == 4 and all(math.isfinite(ln["rgb"]) for ln in lines)
    # the EMA weights are saved, not the raw ones
    raw = load_file(str(tmp_path / "a" / "step_000004" / "training_state.safetensors"))
    key = next(k for k in wa if k.startswith("unet."))
    assert not torch.equal(raw[f"train.{key}"], wa[key])
    assert torch.equal(
        wa["vae.decoder.conv_out.weight"],
        load_file(str(tiny_vae / "step_000003" / "diffusion_pytorch_model.safetensors"))[
            "decoder.conv_out.weight"
        ],
    )
    decoder = load_trained_decoder(tmp_path / "a", tiny_checkpoint)
    model, _ = load_model(tiny_checkpoint)
    assert decoder.spec.latent_dim == model.cfg.latent_dim
    z = torch.randn(1, 7, decoder.spec.latent_dim)
    assert decoder.decode(z, steps=2).rgb.shape[:2] == (1, 7)


def test_clear_errors(tiny_checkpoint, tiny_dataset, tiny_vae, tmp_path, capsys):
    from safetensors.torch import load_file, save_file
    from wmgen.training.checkpoint import resolve_checkpoint
    from wmgen.training.decoder_train import DecoderMismatchError, check_decoder_for_model

    assert (
        _train_decoder(tiny_checkpoint, tiny_dataset, tmp_path / "nowhere", tmp_path / "x", 1) == 2
    )
    assert "does not exist" in capsys.readouterr().err
    # a world-model checkpoint has a config.json, but is no AutoencoderKL
    assert (
        _train_decoder(
            tiny_checkpoint, tiny_dataset, resolve_checkpoint(tiny_checkpoint), tmp_path / "y", 1
        )
        == 2
    )
    assert "not an AutoencoderKL" in capsys.readouterr().err
    assert (
        main(
            [
                "train-decoder",
                "--checkpoint",
                str(tiny_checkpoint),
                "--data",
                str(tiny_dataset),
                "--out",
                str(tmp_path / "z"),
                "--quiet",
            ]
        )
        == 2
    )
    assert "needs --vae" in capsys.readouterr().err
    # a decoder trained on one model refuses another model with the same latent size
    assert _train_decoder(tiny_checkpoint, tiny_dataset, tiny_vae, tmp_path / "dec", 1) == 0
    other = tmp_path / "other"
    shutil.copytree(resolve_checkpoint(tiny_checkpoint), other)
    weights = load_file(str(other / "model.safetensors"))
    name = next(iter(weights))
    weights[name] = weights[name] + 1.0
    save_file(weights, str(other / "model.safetensors"))
    check_decoder_for_model(tmp_path / "dec", tiny_checkpoint)
    with pytest.raises(DecoderMismatchError, match="was trained on world model"):
        check_decoder_for_model(tmp_path / "dec", other)


def test_train_decoder_trains_a_stylegan_decoder_post_hoc(tiny_checkpoint, tiny_dataset, tmp_path):
    from wmgen.training.decoder_train import load_trained_decoder

    out = tmp_path / "sg"
    assert (
        main(
            [
                "train-decoder",
                "--checkpoint",
                str(tiny_checkpoint),
                "--decoder",
                "stylegan",
                "--data",
                str(tiny_dataset),
                "--out",
                str(out),
                "--steps",
                "1",
                "--batch-size",
                "1",
                "--set",
                "style_dim=16",
                "--set",
                "base_channels=16",
                "--quiet",
            ]
        )
        == 0
    )
    decoder = load_trained_decoder(out, tiny_checkpoint)
    assert decoder.name == "stylegan" and decoder.config.style_dim == 16


def test_the_viewer_streams_a_temporal_decoder(tiny_checkpoint, tiny_dataset, monkeypatch):
    """The viewer renders a streaming decoder through ``stream()``: frame by frame the same as one
    stream pushed along the timeline, one push per new step, a bounded number after a change."""
    import numpy as np
    from wmgen.decoders.diffusion import DiffusionStream
    from wmgen.viewer.app import ViewerSession

    from wmgen.model.pretrained import load_world_model
    from wmgen.studio.decoding import reference_frame

    model, meta = load_world_model(tiny_checkpoint)
    torch.manual_seed(0)
    dec = build_decoder("diffusion", model.decoder_spec(), {"clip_frames": 4, "context_frames": 2}).eval()
    s = ViewerSession(model, {"diffusion": dec}, meta["sensors"], warmup=3)
    s.start_recorded(tiny_dataset, 0)
    s.set_decoder("diffusion", steps=1)
    pushes = []
    push = DiffusionStream.push
    monkeypatch.setattr(DiffusionStream, "push", lambda self, z: pushes.append(1) or push(self, z))
    frames = [s.decoded()[0]]  # the warm-up's last step: the stream runs through the warm-up
    for _ in range(3):
        s.step()
        frames.append(s.decoded()[0])
    assert len(pushes) == len(s.state.steps) == 6
    stream = dec.stream(steps=1, reference=reference_frame(s.state.episode.rgb[0])[None])
    want = [(stream.push(r.latent).rgb[0, -1].permute(0, 2, 3, 1) * 255).round().to(torch.uint8).numpy()
            for r in s.state.steps]
    assert all(np.array_equal(a, b) for a, b in zip(frames, want[2:], strict=True))
    pushes.clear()
    s.set_decoder("diffusion", steps=2)  # late in the timeline: a fresh stream context_frames + 1 steps back
    s.decoded()
    assert len(pushes) == dec.context_frames + 2
