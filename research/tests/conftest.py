"""The fixtures of tests/conftest.py (tiny dataset, tiny checkpoint) and its helpers, for research/tests."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parents[2] / "tests"
sys.path.insert(0, str(TESTS))  # tests/ helpers such as _sensor_scenes

_spec = importlib.util.spec_from_file_location("wmgen_tests_conftest", TESTS / "conftest.py")
_shared = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_shared)

tiny_dataset = _shared.tiny_dataset
tiny_checkpoint = _shared.tiny_checkpoint
