"""StyleGAN's appearance code: a decoder that takes the weather and light of a drive from one
real reference frame, trained post hoc, and the commands that hand it that frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from wmgen.decoders import DecoderSpec, build_decoder, load_decoder, save_decoder

from wmgen.cli import main

SPEC = DecoderSpec(latent_dim=8, num_cameras=1, image_height=16, image_width=16, bev_size=8, bev_classes=5)
SMALL = {"style_dim": 16, "base_channels": 16, "min_channels": 8, "equalized_lr": False}


def _decoder(appearance_dim: int, **kw):
    torch.manual_seed(0)
    return build_decoder("stylegan", SPEC, {**SMALL, "appearance_dim": appearance_dim, **kw})


def _colour_drives(n=8, t=3, seed=0):
    """n drives, each one flat colour; the latent is noise that says nothing of the colour."""
    g = torch.Generator().manual_seed(seed)
    colours = torch.rand(n, 3, generator=g)
    rgb = colours[:, None, None, :, None, None].expand(n, t, 1, 3, 16, 16).contiguous()
    reference = (colours[:, None, :, None, None] + 0.05 * torch.randn(n, 1, 3, 16, 16, generator=g)).clamp(0, 1)
    z = torch.randn(n, t, SPEC.latent_dim, generator=g)
    bev = torch.zeros(n, t, 8, 8, dtype=torch.long)
    return z, rgb, bev, reference


def test_the_appearance_code_renders_the_reference_frames_colour():
    """Only the reference frame knows each drive's colour: trained alike, the decoder with an
    appearance code fits the drives far better given the reference than without it, and better
    than a decoder without the code can (which learns the mean colour at best)."""
    z, rgb, bev, ref = _colour_drives()
    errors = {}
    for dim in (4, 0):
        dec = _decoder(dim, appearance_dropout=0.0)
        opt = torch.optim.Adam(dec.parameters(), lr=1e-2)
        for _ in range(80):
            loss, _ = dec.loss(z, rgb, bev, reference=ref)
            opt.zero_grad()
            loss.backward()
            opt.step()
        dec.eval()
        errors[dim] = [float((dec.decode(z, reference=r).rgb - rgb).pow(2).mean()) for r in (ref, None)]
    (with_ref, without_ref), (plain, _) = errors[4], errors[0]
    mean_colour_mse = float((rgb - rgb.mean(0, keepdim=True)).pow(2).mean())
    assert with_ref < 0.3 * mean_colour_mse, errors
    assert with_ref < 0.3 * without_ref and with_ref < 0.3 * plain, errors


def test_appearance_shapes_dropout_errors_and_save_load(tmp_path):
    z, _, _, ref = _colour_drives(n=2)
    dec = _decoder(4, appearance_dropout=0.5).eval()
    alone, given = dec.decode(z).rgb, dec.decode(z, reference=ref).rgb
    assert alone.shape == given.shape == (2, 3, 1, 3, 16, 16) and not torch.equal(alone, given)
    with pytest.raises(ValueError, match=r"reference frame has shape \(1, 1, 3, 16, 16\), expected \(2, 1, 3, 16, 16\)"):
        dec.decode(z, reference=ref[:1])
    # dropout: in the training loss some samples get the unknown-appearance code, never in decode
    unknown = dec.unknown_appearance.expand(64, -1)
    many = ref[:1].expand(64, -1, -1, -1, -1)
    codes = dec.appearance_code(many, 64, torch.Generator().manual_seed(0), dropout=True)
    dropped = (codes == unknown).all(dim=1)
    assert 10 < int(dropped.sum()) < 54
    assert not (dec.appearance_code(many, 64) == unknown).all(dim=1).any()
    save_decoder(dec, tmp_path / "dec")
    loaded = load_decoder(tmp_path / "dec")
    assert loaded.config.appearance_dim == 4
    assert torch.equal(loaded.decode(z, reference=ref).rgb, given)
    # off (the default): no appearance parameters, so earlier checkpoints load unchanged
    assert not any("appearance" in k for k in _decoder(0).state_dict())
    assert dec.uses_reference and not _decoder(0).uses_reference
    with pytest.raises(ValueError, match="appearance_dim must be >= 0"):
        _decoder(-1)


def test_reference_frames_come_from_the_windows_drive(tiny_dataset):
    from wmgen.data.dataset import EpisodeWindowDataset
    from wmgen.studio.episodes import load_recorded

    ds = EpisodeWindowDataset(tiny_dataset, window=4)
    picks = [0, len(ds) - 1]
    refs = ds.reference_frames(picks, seed=3)
    assert refs.shape == (2, 1, 3, 32, 32) and refs.dtype == torch.float32
    assert torch.equal(refs, ds.reference_frames(picks, seed=3))
    for k, i in enumerate(picks):
        drive = int(ds[i]["drive_index"])
        frames = torch.from_numpy(load_recorded(tiny_dataset, drive).rgb).permute(0, 1, 4, 2, 3).float() / 255.0
        assert any(torch.allclose(refs[k], f, atol=1e-6) for f in frames), f"window {i}: not a frame of drive {drive}"
    # over many draws the time varies over the whole drive, not only the window's frames
    times = set()
    for seed in range(20):
        ref = ds.reference_frames([0], seed=seed)[0]
        drive = int(ds[0]["drive_index"])
        frames = torch.from_numpy(load_recorded(tiny_dataset, drive).rgb).permute(0, 1, 4, 2, 3).float() / 255.0
        times |= {t for t, f in enumerate(frames) if torch.allclose(ref, f, atol=1e-6)}
    assert max(times) >= 4


@pytest.fixture(scope="module")
def appearance_decoder(tiny_checkpoint, tiny_dataset, tmp_path_factory):
    """A post-hoc StyleGAN with an appearance code, 2 steps of `wmgen train-decoder`, with the
    reference frames the trainer drew recorded."""
    from wmgen.data.dataset import EpisodeWindowDataset

    drawn = []
    original = EpisodeWindowDataset.reference_frames

    def recording(self, indices, seed):
        out = original(self, indices, seed)
        drawn.append(out)
        return out

    out = tmp_path_factory.mktemp("appearance") / "dec"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(EpisodeWindowDataset, "reference_frames", recording)
        rc = main(["train-decoder", "--checkpoint", str(tiny_checkpoint), "--decoder", "stylegan", "--data",
                   str(tiny_dataset), "--out", str(out), "--steps", "2", "--batch-size", "2", "--quiet",
                   "--set", "style_dim=16", "--set", "base_channels=16", "--set", "appearance_dim=4"])
    assert rc == 0
    return out, drawn


def test_train_decoder_hands_the_decoder_reference_frames(appearance_decoder, tiny_checkpoint):
    from wmgen.training.decoder_train import load_trained_decoder

    out, drawn = appearance_decoder
    assert len(drawn) == 2 and all(r.shape == (2, 1, 3, 32, 32) for r in drawn)
    decoder = load_trained_decoder(out, tiny_checkpoint)
    assert decoder.config.appearance_dim == 4


def test_decode_gives_the_decoder_the_renders_first_real_frame(
    appearance_decoder, tiny_checkpoint, tiny_dataset, tmp_path, monkeypatch
):
    """`wmgen decode` passes the first real frame of the render (``--start``) as the reference,
    for the reconstruction and for imagination; decoders without a reference keyword get none."""
    from wmgen.decoders.stylegan.model import StyleGANDecoder

    from wmgen.studio.decoding import decode_latents, reference_frame
    from wmgen.studio.episodes import load_recorded

    seen = []
    original = StyleGANDecoder.decode

    def recording(self, z, reference=None, **options):
        seen.append(reference)
        return original(self, z, reference=reference, **options)

    monkeypatch.setattr(StyleGANDecoder, "decode", recording)
    out, _ = appearance_decoder
    rc = main(["decode", "--checkpoint", str(tiny_checkpoint), "--data", str(tiny_dataset), "--episodes", "0",
               "--start", "2", "--frames", "6", "--warmup", "3", "--horizon", "2", "--imagine", "policy",
               "--decoder", "stylegan", "--decoder-checkpoint", str(out), "--out", str(tmp_path / "r"), "--quiet"])
    assert rc == 0 and len(seen) == 2
    want = reference_frame(load_recorded(tiny_dataset, 0).rgb[2])[None]
    assert all(torch.equal(r, want) for r in seen)
    assert (tmp_path / "r" / "drive_0000" / "reconstruction.png").is_file()

    class NoReference(torch.nn.Module):  # a decoder whose decode names no reference
        spec = type("S", (), {"latent_dim": 3})()

        def decode(self, z, **options):
            assert "reference" not in options
            return type("D", (), {"rgb": torch.zeros(1), "bev_logits": torch.zeros(1)})()

    decode_latents(NoReference(), torch.zeros(1, 2, 3), reference=want[0])


def test_bench_decoders_scores_an_appearance_decoder_with_and_without_its_reference(
    appearance_decoder, tiny_checkpoint, tiny_dataset
):
    import argparse
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_decoders.py"
    spec = importlib.util.spec_from_file_location("bench_decoders_appearance", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out, _ = appearance_decoder
    args = argparse.Namespace(checkpoint=str(tiny_checkpoint), data=str(tiny_dataset), episodes="0", frames=4,
                              stylegan=str(out), diffusion=None, steps_diffusion=None, threads=1,
                              reference_data=None)
    res = bench.bench(args)
    alone = "stylegan, latent only (no reference frame)"
    assert {"stylegan", alone} <= set(res["decoders"])
    with_ref, without = (np.mean([e["psnr_db"] for e in res["decoders"][k]["episodes"]]) for k in ("stylegan", alone))
    assert with_ref != without  # the two rows decode differently
    assert "targets" in res["decoders"]["stylegan"] and alone in bench.markdown(res)


def test_joint_training_hands_the_decoder_the_windows_first_frame(tiny_dataset, tmp_path, monkeypatch):
    """Inside the ELBO (``wmgen train``) a StyleGAN with an appearance code gets each window's first
    real frame as its reference, and the checkpoint keeps the code."""
    from wmgen.decoders.stylegan.model import StyleGANDecoder
    from wmgen.training.checkpoint import load_model
    from wmgen.training.config import TrainConfig
    from wmgen.training.loop import train

    seen = []
    original = StyleGANDecoder.loss

    def recording(self, z, rgb, bev, reference=None, generator=None):
        seen.append((reference, rgb))
        return original(self, z, rgb, bev, reference=reference, generator=generator)

    monkeypatch.setattr(StyleGANDecoder, "loss", recording)
    run = tmp_path / "joint"
    train(TrainConfig(data=str(tiny_dataset), out=str(run), preset="tiny", steps=1, batch_size=1, window=4,
                      progress=False, model_overrides={"decoder_config.appearance_dim": 4}))
    assert seen and all(ref is not None and ref.shape == (1, 1, 3, 32, 32) for ref, _ in seen)
    # the tiny preset decodes every frame of a 4-frame window, so the first one is rgb[:, 0]
    assert all(rgb.shape[1] == 4 and torch.equal(ref, rgb[:, 0]) for ref, rgb in seen)
    model, _ = load_model(run)
    assert model.decoder.config.appearance_dim == 4 and model.decoder.uses_reference
