"""benchmarks/diagnose_policy.py on the tiny checkpoint: every number is there and finite."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path


def _load():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "diagnose_policy.py"
    spec = importlib.util.spec_from_file_location("diagnose_policy", path)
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
