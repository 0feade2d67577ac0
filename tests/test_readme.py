"""The README's first-screen Python example runs as written on the shipped checkpoints."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_the_readme_python_example_runs(monkeypatch):
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "README.md has no ```python example"
    example = blocks[0]
    for folder in re.findall(r'"(checkpoints/[^"]+)"', example):
        if not (ROOT / folder).is_dir():
            pytest.skip(f"{folder} is not in this checkout")
    monkeypatch.chdir(ROOT)
    scope: dict = {}
    exec(compile(example, "README.md", "exec"), scope)
    frames, future = scope["frames"], scope["future"]
    assert frames.rgb.shape[:2] == (1, 20) and frames.bev_logits.shape[:3] == (1, 20, 5)
    # the script pushed 30° left for the first three imagined steps, then the policy drove
    assert future.actions[0, :3, 0].tolist() == pytest.approx([30 / 45] * 3)
