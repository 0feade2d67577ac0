"""``wmgen decode`` end to end through ``wmgen.cli.main``: recorded and fresh episodes,
imagined counterfactuals, the files and summary it writes, and its errors (exit 2)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from wmgen.cli import main
from wmgen.sim.config import BEV_CLASSES
from wmgen.studio.render import read_video


@pytest.fixture(scope="module")
def tiny_bc_checkpoint(tiny_dataset, tmp_path_factory):
    from wmgen.training.config import TrainConfig
    from wmgen.training.loop import train

    run = tmp_path_factory.mktemp("tiny_bc") / "run"
    train(
        TrainConfig(
            data=str(tiny_dataset),
            out=str(run),
            preset="tiny",
            mode="bc",
            steps=1,
            batch_size=1,
            window=4,
            progress=False,
        )
    )
    return run


def _run(capsys, *argv) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _check_media(files: dict, frames: int) -> None:
    assert set(files) == {"mp4", "webm", "png"}
    for kind in ("mp4", "webm"):
        video = read_video(files[kind])
        assert video.shape[0] == frames and video.shape[3] == 3 and video.shape[1] > 100
    assert Path(files["png"]).stat().st_size > 1000


def test_decode_recorded_episode(tiny_dataset, tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "dec"
    rc, stdout, err = _run(
        capsys,
        "decode",
        "--checkpoint",
        tiny_checkpoint,
        "--data",
        tiny_dataset,
        "--episodes",
        "0,1",
        "--start",
        "2",
        "--frames",
        "6",
        "--warmup",
        "3",
        "--horizon",
        "4",
        "--imagine",
        "push:30@2-3",
        "--imagine",
        "brake@0-",
        "--out",
        out,
        "--json",
    )
    assert rc == 0, err
    summary = json.loads(stdout)
    assert summary == json.loads((out / "summary.json").read_text())
    assert [e["name"] for e in summary["episodes"]] == ["drive_0000", "drive_0001"]
    ep = summary["episodes"][0]
    rec = ep["reconstruction"]
    assert rec["frames"] == [2, 7]
    _check_media(rec["files"], 6)
    m = rec["metrics"]
    assert 0 < m["psnr_db"] < 100 and -1 <= m["ssim"] <= 1 and 0 <= m["bev_miou"] <= 1
    assert set(m["bev_iou"]) == set(BEV_CLASSES) and m["temporal_consistency"] >= 0
    assert m["decode_fps"] > 0 and m["frames"] == 6
    assert summary["metrics_mean"]["frames"] == 12
    assert [im["script"] for im in ep["imagined"]] == ["push:30@2-3", "brake@0-"]
    for im in ep["imagined"]:
        _check_media(im["files"], 3 + 4)  # warm-up + imagined frames
        assert im["warmup_frames"] == [2, 4]
    trace = json.loads(Path(ep["trace"]).read_text())
    assert len(trace["reconstruction"]) == 6
    push = trace["imagined"][0]["steps"]
    assert [s["scripted"] for s in push] == [False, False, True, True]
    assert push[2]["applied"][0] == pytest.approx(30 / 45, abs=1e-4)
    assert all(s["applied"][1] == -1.0 for s in trace["imagined"][1]["steps"])
    assert not list(out.rglob("*.tmp*"))


def test_decode_fresh_scenario(tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "fresh"
    rc, stdout, err = _run(
        capsys,
        "decode",
        "--checkpoint",
        tiny_checkpoint,
        "--scenario",
        "highway",
        "--seed",
        "4",
        "--frames",
        "5",
        "--warmup",
        "3",
        "--horizon",
        "4",
        "--imagine",
        "push:30@2-3",
        "--out",
        out,
        "--quiet",
    )
    assert rc == 0, err
    assert stdout == ""
    summary = json.loads((out / "summary.json").read_text())
    ep = summary["episodes"][0]
    assert ep["name"] == "highway_seed4" and ep["source"].startswith("fresh:")
    _check_media(ep["reconstruction"]["files"], 5)
    _check_media(ep["imagined"][0]["files"], 7)
    assert (out / "highway_seed4" / "imagine_01_push-30-2-3.webm").is_file()
    assert summary["metrics_mean"]["psnr_db"] == ep["reconstruction"]["metrics"]["psnr_db"]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--decoder", "nope"], "unknown decoder 'nope'; registered decoders: "),
        (["--episodes", "5"], "out of range"),
        (["--episodes", "0", "--imagine", "jump@1"], "unknown action 'jump'"),
        (["--episodes", "0", "--start", "500"], "--start 500"),
        (["--episodes", "x"], "--episodes: 'x'"),
    ],
)
def test_decode_bad_input_exits_2(tiny_dataset, tiny_checkpoint, tmp_path, capsys, extra, message):
    argv = [
        "decode",
        "--checkpoint",
        tiny_checkpoint,
        "--data",
        tiny_dataset,
        "--out",
        tmp_path / "o",
    ]
    if "--episodes" not in extra:
        argv += ["--episodes", "0"]
    rc, _, err = _run(capsys, *argv, *extra)
    assert rc == 2
    last = err.strip().splitlines()[-1]  # after any progress bar: one line
    assert last.startswith("wmgen decode: error:") and message in last


def test_decode_bc_checkpoint_cannot_imagine(tiny_dataset, tiny_bc_checkpoint, tmp_path, capsys):
    base = [
        "decode",
        "--checkpoint",
        tiny_bc_checkpoint,
        "--data",
        tiny_dataset,
        "--episodes",
        "0",
        "--frames",
        "3",
        "--out",
        tmp_path / "bc",
    ]
    rc, _, err = _run(capsys, *base, "--imagine", "policy")
    assert rc == 2 and "behaviour-cloning" in err and "no prior" in err
    assert not (tmp_path / "bc" / "summary.json").exists()
    # reconstructions need no prior: they work with a bc checkpoint
    rc, _, err = _run(capsys, *base, "--quiet")
    assert rc == 0, err


def test_decode_source_and_decoder_errors(
    tiny_dataset, tiny_checkpoint, tmp_path, capsys, monkeypatch
):
    from wmgen.decoders.registry import DECODERS

    base = ["decode", "--checkpoint", tiny_checkpoint, "--out", tmp_path / "o"]
    rc, _, err = _run(capsys, *base)
    assert rc == 2 and "--data DIR --episodes IDS" in err
    rc, _, err = _run(capsys, *base, "--data", tiny_dataset)
    assert rc == 2 and "--episodes" in err
    # a post-hoc decoder (registered, not the model's own) needs its folder
    monkeypatch.setitem(DECODERS, "posthoc", DECODERS["stylegan"])
    rc, _, err = _run(
        capsys, *base, "--data", tiny_dataset, "--episodes", "0", "--decoder", "posthoc"
    )
    assert rc == 2 and "--decoder-checkpoint" in err


def test_decode_sensor_mismatch(tiny_dataset, tmp_path, capsys):
    small = Path(__file__).resolve().parents[1] / "checkpoints" / "small-wm"
    if not (small / "config.json").is_file():
        pytest.skip("the shipped checkpoints/small-wm is not in this checkout")
    rc, _, err = _run(
        capsys,
        "decode",
        "--checkpoint",
        small,
        "--data",
        tiny_dataset,
        "--episodes",
        "0",
        "--out",
        tmp_path / "o",
    )
    assert rc == 2 and "other sensors" in err and "width=32 vs 64" in err


def test_bench_decoders_runs_on_tiny(tiny_dataset, tiny_checkpoint):
    import argparse
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_decoders.py"
    spec = importlib.util.spec_from_file_location("bench_decoders", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    args = argparse.Namespace(
        checkpoint=str(tiny_checkpoint),
        data=str(tiny_dataset),
        episodes="all",
        frames=5,
        stylegan=None,
        diffusion=None,
        steps_diffusion=None,
        threads=1,
        reference_data=str(tiny_dataset),
    )
    res = bench.bench(args)
    sg = res["decoders"]["stylegan"]
    assert res["episodes"] == [0, 1] and sg["mean"]["frames"] == 10 and len(sg["episodes"]) == 2
    assert sg["targets"]["psnr_db"]["target"] == 25.0 and sg["mean"]["decode_fps"] > 0
    ref = res["decoders"][bench.BASELINE]["mean"]
    assert 0 < ref["psnr_db"] < 100 and 0 < ref["bev_miou"] <= 1
    # every row is also scored on the BEV cells the camera sees
    assert all(0 < r["mean"]["bev_miou_in_view"] <= 1 for r in res["decoders"].values())
    assert "BEV mIoU in view" in bench.markdown(res)
    # the constant image: one frame for every frame, so it scores below the per-episode mean
    const = res["decoders"][bench.CONSTANT]["mean"]
    assert 0 < const["psnr_db"] <= ref["psnr_db"] + 1e-6 and const["temporal_consistency"] > 0
    # the mean over every training drive, grouped by (scenario, appearance) and pooled exactly
    sums = bench.training_frame_sums(tiny_dataset)
    assert len(sums) == 2 and {scenario for scenario, _ in sums} == {"highway", "racetrack"}
    mean_rgb, majority = bench.mean_frame(sums)
    assert mean_rgb.shape == (1, 32, 32, 3) and 0 <= mean_rgb.min() and mean_rgb.max() <= 1
    assert majority.shape == (32, 32)
    from wmgen.studio.episodes import load_recorded

    eps = [load_recorded(tiny_dataset, i) for i in (0, 1)]
    pooled = np.concatenate([e.rgb for e in eps]).astype(np.float64) / 255.0
    assert np.allclose(mean_rgb, pooled.mean(0), atol=1e-5)
    # per drive, the group reference is that drive's own scenario + appearance mean: here each
    # group is one drive, so it equals the per-episode mean over all its frames
    group = res["decoders"][bench.GROUP]["episodes"]
    assert [g["reference_group"] for g in group] == [[e.scenario, e.appearance] for e in eps]
    consts = res["decoders"][bench.CONSTANT]["episodes"]
    assert all(g["psnr_db"] > c["psnr_db"] for g, c in zip(group, consts))
    table = bench.markdown(res)
    assert (
        table.count("\n| ") == 5 + 5 and "not met" in table
    )  # two tables (header + 4 rows each); a 2-step model misses the targets
    assert "RGB PSNR (dB) by appearance" in table
    by_app = [ln for ln in table.splitlines() if ln.startswith(f"| {bench.CONSTANT} |")][-1]  # the second table's
    apps = sorted({e.appearance for e in eps})
    assert by_app.count(" (2) |") == len(apps) == 1  # both tiny drives are clear


def test_decode_with_a_posthoc_diffusion_decoder(tiny_dataset, tiny_checkpoint, tmp_path, capsys):
    pytest.importorskip(
        "diffusers", reason="the diffusion decoder needs diffusers (pip install 'wmgen[diffusion]')"
    )
    vae, dec = tmp_path / "vae", tmp_path / "dec"
    assert (
        main(
            [
                "train-vae",
                "--data",
                str(tiny_dataset),
                "--out",
                str(vae),
                "--steps",
                "1",
                "--batch-size",
                "2",
                "--quiet",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "train-decoder",
                "--checkpoint",
                str(tiny_checkpoint),
                "--data",
                str(tiny_dataset),
                "--vae",
                str(vae),
                "--out",
                str(dec),
                "--steps",
                "1",
                "--batch-size",
                "1",
                "--quiet",
            ]
        )
        == 0
    )
    capsys.readouterr()
    base = [
        "decode",
        "--checkpoint",
        tiny_checkpoint,
        "--data",
        tiny_dataset,
        "--episodes",
        "0",
        "--frames",
        "3",
        "--decoder",
        "diffusion",
        "--out",
        tmp_path / "o",
        "--quiet",
    ]
    rc, _, err = _run(capsys, *base)
    assert rc == 2 and "--decoder-checkpoint" in err
    rc, _, err = _run(
        capsys,
        *base,
        "--decoder-checkpoint",
        dec,
        "--steps-diffusion",
        "2",
        "--imagine",
        "push:30@0",
        "--warmup",
        "2",
        "--horizon",
        "2",
    )
    assert rc == 0, err
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    rec = summary["episodes"][0]["reconstruction"]
    _check_media(rec["files"], 3)
    assert summary["decoder"] == "diffusion" and 0 < rec["metrics"]["psnr_db"] < 100
    # the same seed gives the same sampled frames
    first = read_video(rec["files"]["webm"])
    rc, _, err = _run(capsys, *base, "--decoder-checkpoint", dec, "--steps-diffusion", "2", "--overwrite")
    assert rc == 0, err
    assert np.abs(read_video(rec["files"]["webm"]).astype(int) - first.astype(int)).max() <= 2


@pytest.mark.parametrize("name", ["stylegan", "diffusion"])
def test_shipped_posthoc_decoders_belong_to_the_shipped_world_model(name):
    """checkpoints/small-wm-{stylegan,diffusion} load against checkpoints/small-wm (its sha256
    is recorded in them) and decode its latents to the sensors' shapes."""
    import torch

    if name == "diffusion":
        pytest.importorskip("diffusers", reason="the diffusion decoder needs diffusers (pip install 'wmgen[diffusion]')")
    root = Path(__file__).resolve().parents[1] / "checkpoints"
    if not (root / f"small-wm-{name}" / "config.json").is_file():
        pytest.skip(f"checkpoints/small-wm-{name} is not in this checkout")
    from wmgen.decoders import Decoder

    from wmgen.model.world_model import WorldModel

    model = WorldModel.from_pretrained(root / "small-wm")
    decoder = Decoder.from_pretrained(root / f"small-wm-{name}", world_model=root / "small-wm")
    assert decoder.name == name and decoder.spec.latent_dim == model.cfg.latent_dim
    if name == "stylegan":
        out = decoder.decode(torch.randn(1, 2, model.cfg.latent_dim, generator=torch.Generator().manual_seed(0)))
        assert out.rgb.shape == (1, 2, 1, 3, 64, 64) and out.bev_logits.shape == (1, 2, 5, 64, 64)


@pytest.fixture(scope="module")
def shipped_layout(tiny_checkpoint, tmp_path_factory):
    """A world-model folder with a decoder folder beside it that records it (a shipped decoder)."""
    from wmgen.model.world_model import WorldModel

    root = tmp_path_factory.mktemp("shipped")
    model = WorldModel.from_pretrained(tiny_checkpoint)
    wm = model.save_pretrained(root / "wm", sensors=model.sensors)
    folder = model.decoder.save_pretrained(root / "wm-stylegan", world_model=wm)
    return wm, folder.resolve()


def test_decode_renders_with_the_first_shipped_decoder_unless_told(shipped_layout, tiny_dataset, tmp_path, capsys):
    wm, folder = shipped_layout
    base = ["decode", "--checkpoint", wm, "--data", tiny_dataset, "--episodes", "0", "--frames", "3"]
    rc, stdout, err = _run(capsys, *base, "--out", tmp_path / "a")
    assert rc == 0, err
    assert stdout.startswith(f"decoder: stylegan from {folder}; the first decoder shipped for this world model")
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert (summary["decoder"], summary["decoder_checkpoint"]) == ("stylegan", str(folder))
    assert summary["decoder_choice"]["sha256"] and summary["config"]["decoder"] is None
    # a decoder name alone: the first shipped folder of it
    rc, stdout, err = _run(capsys, *base, "--decoder", "stylegan", "--out", tmp_path / "b", "--json")
    assert rc == 0, err
    assert json.loads(stdout)["decoder_checkpoint"] == str(folder)
    # the joint decoder, asked for
    rc, stdout, err = _run(capsys, *base, "--decoder", "joint", "--out", tmp_path / "c", "--json")
    assert rc == 0, err
    choice = json.loads(stdout)["decoder_choice"]
    assert (choice["label"], choice["name"], choice["folder"]) == ("joint", "stylegan", None)
    # a folder given: its decoder's name is read from it
    rc, stdout, err = _run(capsys, *base, "--decoder-checkpoint", folder, "--out", tmp_path / "d", "--json")
    assert rc == 0, err
    assert json.loads(stdout)["decoder_choice"]["reason"] == "given (--decoder-checkpoint)"
    rc, _, err = _run(capsys, *base, "--decoder", "joint", "--decoder-checkpoint", folder, "--out", tmp_path / "e")
    assert rc == 2 and "drop --decoder-checkpoint" in err


def test_decode_without_a_shipped_decoder_uses_the_joint_one(tiny_dataset, tiny_checkpoint, tmp_path, capsys):
    from wmgen.studio.decode import DecodeConfig

    assert DecodeConfig(out="o", scenario="highway").decoder is None  # the library's default, as the CLI's
    rc, stdout, err = _run(capsys, "decode", "--checkpoint", tiny_checkpoint, "--data", tiny_dataset, "--episodes", "0",
                           "--frames", "2", "--out", tmp_path / "o")
    assert rc == 0, err
    assert stdout.startswith("decoder: joint (stylegan, trained with the world model); no decoder is shipped")
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["decoder"] == "joint"
