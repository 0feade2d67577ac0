"""Collection: deterministic plan, workers, resume, kill -9 safety, shard-range fan-out."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from functools import partial
from pathlib import Path

import pytest

from wmgen.data.collect import SEED_STRIDE, CollectConfig, collect, make_plan, synthetic_drive
from wmgen.data.format import DatasetError, validate_shard
from wmgen.data.info import validate_dataset
from wmgen.data.manifest import Manifest

ARGS = dict(
    episodes=8,
    steps=16,
    drives_per_shard=2,
    scenarios=("highway", "merge"),
    appearances=("clear", "dusk"),
)


def _cfg(out, **kw) -> CollectConfig:
    return CollectConfig(out=str(out), **{**ARGS, "workers": 0, **kw})


def _checksums(out: Path) -> dict[int, str]:
    return {k: s["sha256"] for k, s in Manifest.load(out).shards.items()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict[int, str]:
    """Checksums of an uninterrupted in-process collection of ARGS."""
    out = tmp_path_factory.mktemp("ref") / "ds"
    manifest = collect(_cfg(out), drive_fn=synthetic_drive, progress=False)
    assert manifest.complete
    return _checksums(out)


def test_plan_is_deterministic_round_robin():
    args = _cfg("x").dataset_args()
    plan = make_plan(args)
    assert plan == make_plan(dict(args))
    assert [e["scenario"] for e in plan[:4]] == ["highway", "merge", "highway", "merge"]
    assert [e["appearance"] for e in plan[:4]] == [
        "clear",
        "clear",
        "dusk",
        "dusk",
    ]  # every scenario x appearance
    assert [e["shard"] for e in plan] == [0, 0, 1, 1, 2, 2, 3, 3]
    other = make_plan({**args, "seed": 3})
    assert [e["seed"] for e in other] == [3 * SEED_STRIDE + i for i in range(8)]
    assert not {e["seed"] for e in plan} & {e["seed"] for e in other}


def test_workers_give_the_same_bytes_as_in_process(tmp_path, reference):
    manifest = collect(_cfg(tmp_path / "ds", workers=2), drive_fn=synthetic_drive, progress=False)
    assert manifest.complete and _checksums(tmp_path / "ds") == reference
    assert sorted(p.name for p in (tmp_path / "ds").iterdir()) == ["manifest.json"] + [
        f"shard_00000{k}.h5" for k in range(4)
    ]
    assert validate_dataset(tmp_path / "ds") == []


def test_refuses_non_empty_out_and_changed_arguments(tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "something").write_text("x")
    with pytest.raises(DatasetError, match="not empty.*--resume"):
        collect(_cfg(out), drive_fn=synthetic_drive, progress=False)
    out2 = tmp_path / "ds2"
    collect(_cfg(out2, episodes=2), drive_fn=synthetic_drive, progress=False)
    with pytest.raises(DatasetError, match="not empty"):
        collect(_cfg(out2, episodes=2), drive_fn=synthetic_drive, progress=False)
    with pytest.raises(DatasetError, match=r"different arguments \(steps: on disk 16, given 17"):
        collect(
            _cfg(out2, episodes=2, steps=17, resume=True), drive_fn=synthetic_drive, progress=False
        )


def test_resume_skips_complete_shards_and_redoes_bad_ones(tmp_path, reference):
    out = tmp_path / "ds"
    collect(_cfg(out), drive_fn=synthetic_drive, progress=False)
    (out / "shard_000001.h5").unlink()
    data = bytearray((out / "shard_000002.h5").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (out / "shard_000002.h5").write_bytes(bytes(data))
    (out / "shard_000003.h5.999.tmp").write_bytes(b"half a shard")
    untouched = (out / "shard_000000.h5").stat().st_mtime_ns
    driven = []

    def counting(spec, sensors):
        driven.append(spec.seed)
        return synthetic_drive(spec, sensors)

    manifest = collect(_cfg(out, resume=True), drive_fn=counting, progress=False)
    assert sorted(driven) == [2, 3, 4, 5]  # shards 1 and 2 only
    assert (out / "shard_000000.h5").stat().st_mtime_ns == untouched
    assert manifest.complete and _checksums(out) == reference
    assert not list(out.glob("*.tmp")) and validate_dataset(out) == []
    driven.clear()
    collect(_cfg(out, resume=True), drive_fn=counting, progress=False)
    assert driven == []  # nothing left to do


def _drive_or_die(spec, sensors, die_seed):
    """Module level so that spawned workers can unpickle it."""
    if spec.seed == die_seed:
        os.kill(os.getpid(), signal.SIGKILL)
    return synthetic_drive(spec, sensors)


def test_killed_worker_leaves_only_tmp_and_resume_matches(tmp_path, reference):
    out = tmp_path / "ds"
    with pytest.raises(DatasetError, match="worker died.*--resume"):
        collect(_cfg(out, workers=2), drive_fn=partial(_drive_or_die, die_seed=5), progress=False)
    assert not (out / "shard_000002.h5").exists()  # drive 5 is the 2nd drive of shard 2
    assert list(out.glob("shard_000002.h5.*.tmp")), (
        "the killed worker's partial shard should remain as .tmp"
    )
    for shard in out.glob("shard_*.h5"):
        assert validate_shard(shard) == []  # whatever was renamed into place is whole
    assert any(".tmp" in p for p in validate_dataset(out))
    collect(_cfg(out, workers=2, resume=True), drive_fn=synthetic_drive, progress=False)
    assert _checksums(out) == reference and not list(out.glob("*.tmp"))


SLOW_COLLECT = """
import sys, time
from wmgen.data.collect import CollectConfig, collect, synthetic_drive

def slow(spec, sensors):
    time.sleep(0.1)
    return synthetic_drive(spec, sensors)

if __name__ == "__main__":
    collect(CollectConfig(out=sys.argv[1], workers=2, **{args}), drive_fn=slow, progress=False)
"""


def test_kill_9_of_collect_then_resume_matches(tmp_path):
    args = {**ARGS, "episodes": 16}
    ref = tmp_path / "ref"
    collect(_cfg(ref, episodes=16), drive_fn=synthetic_drive, progress=False)
    script = tmp_path / "slow_collect.py"
    script.write_text(textwrap.dedent(SLOW_COLLECT).replace("{args}", repr(args)))
    out = tmp_path / "ds"
    proc = subprocess.Popen([sys.executable, str(script), str(out)])
    deadline = time.monotonic() + 60
    while not list(out.glob("shard_*.h5")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    time.sleep(0.3)  # workers die with their parent (PR_SET_PDEATHSIG)
    finished = list(out.glob("shard_*.h5"))
    assert 1 <= len(finished) < 8, "kill should land mid-collection"
    for shard in finished:
        assert validate_shard(shard) == [], shard
    collect(_cfg(out, episodes=16, resume=True), drive_fn=synthetic_drive, progress=False)
    assert _checksums(out) == _checksums(ref)
    assert validate_dataset(out) == []


def test_shard_range_fan_out_then_final_resume(tmp_path, reference):
    out = tmp_path / "ds"
    for rng in ("2:4", "0:2"):  # two "machines", same out dir
        manifest = collect(
            _cfg(out, resume=True, shard_range=rng), drive_fn=synthetic_drive, progress=False
        )
    assert sorted(manifest.shards) == [0, 1, 2, 3]
    # the last writer may not see the other's entries on a real cluster: drop one to simulate that
    d = json.loads((out / "manifest.json").read_text())
    d["shards"] = d["shards"][:1]
    (out / "manifest.json").write_text(json.dumps(d))
    driven = []
    manifest = collect(
        _cfg(out, resume=True),
        drive_fn=lambda s, c: driven.append(s) or synthetic_drive(s, c),
        progress=False,
    )
    assert driven == [] and manifest.complete and _checksums(out) == reference


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="preset"):
        CollectConfig(out="x", preset="huge")
    with pytest.raises(ValueError, match="START:END"):
        CollectConfig(out="x", shard_range="3-4")
    with pytest.raises(ValueError, match="episodes"):
        CollectConfig(out="x", episodes=0)
    assert CollectConfig(out="x", shard_range="1:3").shard_range == (1, 3)


def _failing_drive(spec, sensors):
    if spec.seed == 3:
        raise ValueError("the simulator fell over")
    return synthetic_drive(spec, sensors)


@pytest.mark.parametrize("workers", [0, 2])
def test_drive_error_names_the_drive_and_keeps_finished_shards(tmp_path, workers, reference):
    out = tmp_path / "ds"
    with pytest.raises(RuntimeError, match=r"drive 3 \(merge, seed 3, dusk\) of shard 1 failed"):
        collect(_cfg(out, workers=workers), drive_fn=_failing_drive, progress=False)
    assert not (out / "shard_000001.h5").exists() and not list(out.glob("*.tmp"))
    manifest = Manifest.load(out)
    assert 1 not in manifest.shards and manifest.shards.get(0, {}).get("sha256") == reference[0]


def test_range_m_sets_the_scans_reach_and_is_kept_in_the_manifest(tmp_path):
    from wmgen.data.dataset import EpisodeWindowDataset

    out = tmp_path / "ds"
    cfg = CollectConfig(out=str(out), preset="tiny", scenarios=("highway",), episodes=1, steps=8, workers=0,
                        range_m=20)
    manifest = collect(cfg, progress=False)
    assert manifest.sensor_config["range"]["max_range_m"] == 20.0
    assert manifest.collect_args["range_m"] == 20.0
    scan = EpisodeWindowDataset(out, window=8)[0]["range"]
    assert float(scan.max()) <= 20.0 and bool((scan == 20.0).any())  # nothing returns beyond the reach
    with pytest.raises(DatasetError, match="range_m"):  # a resume keeps the reach it started with
        collect(CollectConfig(**{**cfg.__dict__, "range_m": 30, "resume": True}), progress=False)
    with pytest.raises(ValueError, match="range_m"):
        CollectConfig(out="x", range_m=-1)
    assert "range_m" not in CollectConfig(out="x").dataset_args()  # older manifests still resume
