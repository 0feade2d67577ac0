"""The diagnostic scripts in benchmarks/ on the tiny checkpoint: diagnose_policy.py (every
number there and finite) and decoder_figure.py (the picture is written, one row per decoder)."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path


def _load(name: str = "diagnose_policy"):
    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_diagnose_policy_with_gradient_sources(tiny_checkpoint, tiny_dataset, tmp_path):
    out = tmp_path / "diag.json"
    rc = _load().main([str(tiny_checkpoint), "--data", str(tiny_dataset), "--batches", "2", "--batch-size", "2",
                       "--grad-sources", "--out", str(out)])
    assert rc == 0
    (r,) = json.loads(out.read_text())["results"]
    assert r["mode"] == "wm" and r["windows"] == 4
    assert all(math.isfinite(v) for v in r["action_l1"].values())
    grads = r["gradient_norms"]
    assert {"rgb", "bev", "action", "kl"} <= set(grads)
    assert grads["action"]["policy"] > 0 and grads["action"]["decoder"] == 0.0  # the action term skips the decoder
    assert grads["kl"]["prior"] > 0 and grads["kl"]["decoder"] == 0.0  # nor does the KL


def test_decoder_figure(tiny_checkpoint, tiny_dataset, tmp_path):
    import cv2

    out = tmp_path / "fig.png"
    fig = _load("decoder_figure")
    assert fig.main(["--checkpoint", str(tiny_checkpoint), "--data", str(tiny_dataset), "--frames", "0,2",
                     "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    # rows: real camera, stylegan RGB, real BEV, stylegan BEV, + the footer; 2 frames across
    assert img.shape == (4 * (fig.TILE + fig.LABEL) + fig.LABEL, 2 * fig.TILE, 3)
    assert not (tmp_path / ".fig.png.tmp").exists()


def test_decoder_capacity_runs_every_variant(tiny_dataset, tmp_path):
    out = tmp_path / "cap.json"
    cap = _load("decoder_capacity")
    assert cap.main(["--data", str(tiny_dataset), "--frames", "4", "--steps", "2", "--batch-size", "2",
                     "--latent-dim", "8", "--config", '{"style_dim": 8, "base_channels": 8, "min_channels": 8}',
                     "--out", str(out)]) == 0
    res = json.loads(out.read_text())["results"]
    assert set(res) == set(cap.VARIANTS)
    assert all(math.isfinite(r["psnr_db"]) and 0 <= r["bev_accuracy"] <= 1 for r in res.values())
