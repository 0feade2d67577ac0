"""World-model and decoder folders: save_pretrained -> from_pretrained bit for bit, a decoder
bound to the world model it was trained on, the earlier layouts, and inference (eval, studio,
report, viewer) loading checkpoints without importing wmgen.training."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from wmgen.decoders import DECODERS, Decoder, build_decoder
from wmgen.decoders.pretrained import DecoderMismatchError

from wmgen.fileio import file_sha256
from wmgen.model.presets import model_preset
from wmgen.model.pretrained import CheckpointError, load_world_model, world_model_fingerprint
from wmgen.model.world_model import WorldModel
from wmgen.sim.config import SENSOR_PRESETS, SensorConfig

ROOT = Path(__file__).resolve().parents[1]
SENSORS = SENSOR_PRESETS["tiny"]
TINY = {  # decoder configs small enough to build in well under a second
    "stylegan": {"style_dim": 16, "base_channels": 16, "min_channels": 8, "appearance_dim": 4},
    "diffusion": {"clip_frames": 4, "context_frames": 2},
}


def _model(preset: str = "tiny", seed: int = 0) -> WorldModel:
    torch.manual_seed(seed)
    return WorldModel(model_preset(preset, SENSORS)).eval()


def _batch(model: WorldModel, b: int = 1, t: int = 3) -> dict:
    """A seeded batch of the tiny sensors, valid for both state layouts."""
    c, cam = model.cfg, SENSORS.cameras[0]
    g = torch.Generator().manual_seed(1)
    batch = {
        "rgb": torch.rand(b, t, 1, 3, c.image_size, c.image_size, generator=g),
        "route": torch.zeros(b, t, 1, c.bev_size, c.bev_size),
        "speed": torch.full((b, t, 1), 20.0),
        "action": torch.rand(b, t, 2, generator=g) * 2 - 1,
        "ego_motion": torch.zeros(b, t, 6),
        "bev": torch.randint(0, 5, (b, t, c.bev_size, c.bev_size), generator=g),
        "intrinsics": torch.tensor(cam.intrinsics(), dtype=torch.float32).expand(b, 1, 3, 3),
        "extrinsics": torch.tensor(cam.extrinsics(), dtype=torch.float32).expand(b, 1, 4, 4),
        "range": torch.full((b, t, c.range_beams), c.range_max_m),
        "range_rate": torch.zeros(b, t, c.range_beams),
    }
    batch["applied_action"] = batch["action"]
    batch["ego_motion"][..., 0] = 2.0
    return batch


@torch.no_grad()
def _outputs(model: WorldModel) -> list[torch.Tensor]:
    """The loss terms, posterior latents, an imagined rollout and its frames, all seeded."""
    batch = _batch(model)
    total, terms = model.loss(batch, generator=torch.Generator().manual_seed(0))
    roll = model.observe(model.encode(batch), batch["applied_action"], sample=False)
    imagined = model.imagine(roll.final, horizon=2)
    frames = model.decode(imagined)
    return [total, *terms.values(), roll.latents, imagined.latents, frames.rgb, frames.bev_logits]


def _same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return len(a) == len(b) and all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def _decoder(name: str, model: WorldModel) -> Decoder:
    if name == "diffusion":
        pytest.importorskip("diffusers", reason="the diffusion decoder needs diffusers (pip install 'wmgen[diffusion]')")
    torch.manual_seed(0)
    return build_decoder(name, model.decoder_spec(), TINY[name]).eval()


def _decoded(decoder: Decoder, latent_dim: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(2)
    z = torch.randn(1, 3, latent_dim, generator=g)
    ref = torch.rand(1, 1, 3, 32, 32, generator=g)
    kw = {"steps": 2, "generator": torch.Generator().manual_seed(3)} if decoder.name == "diffusion" else {}
    out = decoder.decode(z, reference=ref, **kw)
    return [out.rgb, out.bev_logits]


# ----------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("preset", ["tiny", "tiny-bev"])
def test_world_model_round_trip_is_bit_identical(preset, tmp_path):
    model = _model(preset)
    folder = model.save_pretrained(tmp_path / "wm", sensors=SENSORS)
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors", "provenance.json"]
    config = json.loads((folder / "config.json").read_text())
    assert config["kind"] == "world_model" and config["model"]["latent"] == model.cfg.latent
    loaded = WorldModel.from_pretrained(folder)
    assert not loaded.training and loaded.cfg == model.cfg
    assert loaded.state_dict().keys() == model.state_dict().keys()
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in model.state_dict().items())
    assert _same(_outputs(model), _outputs(loaded))
    _, meta = load_world_model(folder)
    assert SensorConfig.from_dict(meta["sensors"]) == SENSORS and meta["path"] == str(folder)
    assert meta["provenance"]["wmgen_version"]


@pytest.mark.parametrize("name", sorted(DECODERS))
def test_decoder_round_trip_is_bit_identical(name, tmp_path):
    model = _model()
    wm = model.save_pretrained(tmp_path / "wm", sensors=SENSORS)
    decoder = _decoder(name, model)
    folder = decoder.save_pretrained(tmp_path / "dec", world_model=wm)
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors", "provenance.json"]
    config = json.loads((folder / "config.json").read_text())
    assert (config["kind"], config["name"]) == ("decoder", name)
    assert config["world_model"]["model_sha256"] == file_sha256(wm / "model.safetensors")
    loaded = Decoder.from_pretrained(folder, world_model=wm)
    assert type(loaded) is type(decoder) and not loaded.training and loaded.spec == decoder.spec
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in decoder.state_dict().items())
    assert _same(_decoded(decoder, model.cfg.latent_dim), _decoded(loaded, model.cfg.latent_dim))
    # on a decoder's own class: that decoder only
    assert type(type(decoder).from_pretrained(folder)) is type(decoder)
    from wmgen.decoders.registry import decoder_class

    other = next(n for n in sorted(DECODERS) if n != name)
    try:
        other_class = decoder_class(other)
    except ImportError:  # its optional dependency is not installed
        return
    with pytest.raises(ValueError, match=f"holds a '{name}' decoder, not '{other}'"):
        other_class.from_pretrained(folder)


def test_a_decoder_refuses_another_world_model(tmp_path):
    model = _model()
    wm = model.save_pretrained(tmp_path / "wm", sensors=SENSORS)
    same_size = _model(seed=1).save_pretrained(tmp_path / "other")  # same latent size, other weights
    grid = _model("tiny-bev").save_pretrained(tmp_path / "grid")  # another latent size
    folder = _decoder("stylegan", model).save_pretrained(tmp_path / "dec", world_model=wm)
    Decoder.from_pretrained(folder, world_model=wm)
    with pytest.raises(DecoderMismatchError, match="was trained on world model .*; train a decoder for this model"):
        Decoder.from_pretrained(folder, world_model=same_size)
    with pytest.raises(DecoderMismatchError, match="takes latents of size 48, the world model .* has latent_dim 960"):
        Decoder.from_pretrained(folder, world_model=grid)
    loose = _decoder("stylegan", model).save_pretrained(tmp_path / "loose")  # no world model recorded
    assert json.loads((loose / "config.json").read_text())["world_model"] is None
    with pytest.raises(DecoderMismatchError, match="config.json records no world model"):
        Decoder.from_pretrained(loose, world_model=wm)
    # one layout, two kinds: each loader names the other's folder
    with pytest.raises(CheckpointError, match="a decoder folder .*--decoder-checkpoint"):
        WorldModel.from_pretrained(folder)
    with pytest.raises(FileNotFoundError, match="describes a 'world_model', not a decoder"):
        Decoder.from_pretrained(wm)


# ----------------------------------------------------------------------------- the earlier layouts


def test_folders_of_the_earlier_layouts_still_load(tmp_path):
    from wmgen.decoders.registry import decoder_state

    model = _model()
    # a world-model step folder whose config.json has no "kind", inside a run (latest.json)
    step = tmp_path / "run" / "step_000001"
    step.mkdir(parents=True)
    (step / "config.json").write_text(json.dumps({"format": 1, "model": model.cfg.to_dict(), "sensors": None}))
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(step / "model.safetensors"))
    (tmp_path / "run" / "latest.json").write_text(json.dumps({"checkpoint": "step_000001", "step": 1}))
    loaded = WorldModel.from_pretrained(tmp_path / "run")
    assert _same(_outputs(model), _outputs(loaded))
    # a decoder folder of decoder.json + decoder.safetensors + world_model.json
    decoder = _decoder("stylegan", model)
    old = tmp_path / "old-dec"
    old.mkdir()
    meta, tensors = decoder_state(decoder)
    (old / "decoder.json").write_text(json.dumps(meta))
    save_file(tensors, str(old / "decoder.safetensors"))
    (old / "world_model.json").write_text(json.dumps(world_model_fingerprint(tmp_path / "run")))
    again = Decoder.from_pretrained(old, world_model=tmp_path / "run")
    assert _same(_decoded(decoder, model.cfg.latent_dim), _decoded(again, model.cfg.latent_dim))
    with pytest.raises(DecoderMismatchError, match="was trained on world model"):
        Decoder.from_pretrained(old, world_model=_model(seed=1).save_pretrained(tmp_path / "other"))
    (old / "world_model.json").unlink()
    with pytest.raises(DecoderMismatchError, match="world_model.json is missing, so it is unknown"):
        Decoder.from_pretrained(old, world_model=tmp_path / "run")
    # the training package's names keep working on both layouts
    from wmgen.training.checkpoint import load_model
    from wmgen.training.decoder_train import load_trained_decoder

    assert _same(_outputs(load_model(tmp_path / "run")[0]), _outputs(model))
    assert load_trained_decoder(old).name == "stylegan"


@pytest.mark.parametrize("name", ["stylegan", "diffusion"])
def test_the_shipped_decoders_are_in_the_new_layout(name):
    folder = ROOT / "checkpoints" / f"small-wm-{name}"
    if not (folder / "model.safetensors").is_file():
        pytest.skip(f"checkpoints/small-wm-{name} is not in this checkout")
    assert not any((folder / f).exists() for f in ("decoder.json", "decoder.safetensors", "world_model.json"))
    config = json.loads((folder / "config.json").read_text())
    assert (config["kind"], config["name"]) == ("decoder", name)
    assert config["world_model"]["model_sha256"] == file_sha256(ROOT / "checkpoints" / "small-wm" / "model.safetensors")


def test_train_decoder_writes_the_new_layout_and_resumes_an_old_one(tiny_checkpoint, tiny_dataset, tmp_path):
    """A train-decoder run killed after a step folder of the earlier layout resumes from it, exactly."""
    from wmgen.cli import main

    def run(out, *extra):
        return main(["train-decoder", "--checkpoint", str(tiny_checkpoint), "--decoder", "stylegan", "--data",
                     str(tiny_dataset), "--out", str(out), "--steps", "2", "--batch-size", "1",
                     "--checkpoint-every", "1", "--set", "style_dim=16", "--set", "base_channels=16", "--quiet",
                     *extra])

    assert run(tmp_path / "b") == 0
    step = tmp_path / "b" / "step_000002"
    assert {"config.json", "model.safetensors", "provenance.json"} <= {p.name for p in step.iterdir()}
    assert json.loads((step / "config.json").read_text())["world_model"]["checkpoint"] == str(
        tiny_checkpoint / "step_000002")
    # the same run as the earlier layout wrote it, stopped after step 1
    import shutil

    a = tmp_path / "a"
    shutil.copytree(tmp_path / "b", a)
    shutil.rmtree(a / "step_000002")
    (a / "latest.json").write_text(json.dumps({"checkpoint": "step_000001", "step": 1}))
    old = a / "step_000001"
    config = json.loads((old / "config.json").read_text())
    (old / "world_model.json").write_text(json.dumps(config.pop("world_model")))
    (old / "decoder.json").write_text(json.dumps({k: config[k] for k in ("name", "spec", "config")}))
    (old / "model.safetensors").rename(old / "decoder.safetensors")
    (old / "config.json").unlink()
    names = sorted(p.name for p in old.iterdir() if p.name != "checksums.json")
    (old / "checksums.json").write_text(json.dumps({n: file_sha256(old / n) for n in names}))
    assert run(a, "--resume") == 0
    wa, wb = (load_file(str(r / "step_000002" / "model.safetensors")) for r in (a, tmp_path / "b"))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


# ----------------------------------------------------------------------------- inference without training


INFERENCE = ("wmgen/eval", "wmgen/studio", "wmgen/report", "viewer")


def test_inference_code_never_imports_training():
    offenders = [
        f"{p.relative_to(ROOT)}:{i}"
        for d in INFERENCE for p in sorted((ROOT / d).rglob("*.py"))
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if "wmgen.training" in line or line.lstrip().startswith(("from training", "import training"))
    ]
    assert not offenders, offenders


def test_eval_studio_report_and_viewer_load_checkpoints_without_the_training_package(
    tiny_checkpoint, tiny_dataset, tmp_path,
):
    from wmgen.model.pretrained import load_world_model as load

    model, _ = load(tiny_checkpoint)
    decoder_dir = model.decoder.save_pretrained(tmp_path / "dec", world_model=tiny_checkpoint)
    script = textwrap.dedent("""
        import sys

        ckpt, decoder_dir, data = sys.argv[1:4]
        import wmgen.eval.runner, wmgen.report, wmgen.report.builder, wmgen.studio.decode, wmgen.viewer.server
        from wmgen.eval.agents import ModelAgent
        from wmgen.studio.decoding import resolve_decoder
        from wmgen.viewer.app import ViewerSession

        agent = ModelAgent(ckpt)  # what `wmgen eval` drives
        decoder = resolve_decoder(agent.model, "stylegan", decoder_dir, model_checkpoint=ckpt)  # studio, report
        session = ViewerSession(agent.model, {"stylegan": decoder}, agent.meta["sensors"], warmup=2)
        session.start_recorded(data, 0)
        rgb, bev = session.decoded()
        assert rgb.ndim == 4 and bev.ndim == 2
        training = sorted(m for m in sys.modules if m.startswith("wmgen.training"))
        assert not training, training
        print("ok")
    """)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", script, str(tiny_checkpoint), str(decoder_dir), str(tiny_dataset)],
                         capture_output=True, text=True, timeout=300, env=env, check=False)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-3000:]
