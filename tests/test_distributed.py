"""A 2-process DDP training run on CPU (gloo) through torchrun, as on a cluster."""

from __future__ import annotations

import json
import os
import subprocess
import sys


def test_torchrun_two_cpu_processes(tiny_dataset, tmp_path):
    run = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29533",
        "-m", "wmgen.cli", "train", "--data", str(tiny_dataset), "--out", str(run), "--preset", "tiny",
        "--steps", "2", "--batch-size", "1", "--window", "4", "--quiet", "--json",
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    latest = json.loads((run / "latest.json").read_text())
    assert latest["step"] == 2
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 1  # rank 0 logs alone, at the last step
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["world_size"] == 2 and summary["steps"] == 2
