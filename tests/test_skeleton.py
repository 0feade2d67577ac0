"""The training skeleton on a toy step (a linear regression on an in-memory dataset): a run
killed mid-way resumes to the same weights as an uninterrupted one, an existing run is refused
without --resume, latest.json names the newest sound step, a non-finite loss saves nothing."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace

import pytest
import torch
from safetensors.torch import load_file, save_file
from wmgen.training.skeleton import Checkpoint, TrainingError, TrainingRun, TrainingStep, one_cycle


@dataclass(frozen=True)
class ToyConfig:
    out: str
    steps: int = 6
    batch_size: int = 3
    lr: float = 0.05
    seed: int = 0
    checkpoint_every: int = 2
    log_every: int = 1
    keep_checkpoints: int = 2
    resume: bool = False
    progress: bool = False


class ToyData(torch.utils.data.Dataset):
    def __len__(self) -> int:
        return 16

    def __getitem__(self, i: int) -> dict:
        return {"x": torch.tensor([i / 16, 1.0]), "y": torch.tensor(3.0 * i / 16 - 2.0)}


class Killed(Exception):
    """Stands for a kill -9 at a chosen moment."""


class ToyStep(TrainingStep):
    """y ≈ w·x + b; the loss draws noise from the step's generator and from the global torch RNG,
    so an exact resume needs both restored. ``kill_in_step``/``kill_in_write``: the step at
    whose loss / checkpoint writing the run dies; ``nan_at``: the step whose loss is NaN."""

    def __init__(self, cfg: ToyConfig, resume_from, kill_in_step=None, kill_in_write=None, nan_at=None,
                 metrics=None) -> None:
        self.model = torch.nn.Linear(2, 1)
        if resume_from is not None:
            self.model.load_state_dict(load_file(str(resume_from / "model.safetensors")))
        self.params = list(self.model.parameters())
        self.optimizer = torch.optim.Adam(self.params, lr=cfg.lr)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, one_cycle(cfg.steps, 0.3))
        self.kill_in_step, self.kill_in_write, self.nan_at, self.metrics = kill_in_step, kill_in_write, nan_at, metrics

    def loss(self, step):
        if step.done == self.kill_in_step:
            raise Killed
        noise = 0.1 * torch.randn(len(step.indices), generator=step.generator) + 0.01 * torch.rand(())  # (B,)
        mse = (self.model(step.batch["x"]).squeeze(-1) - step.batch["y"] - noise).pow(2).mean()
        if step.done == self.nan_at:
            mse = mse * float("nan")
        return mse, {"mse": mse}

    def checkpoint(self, step) -> Checkpoint:
        def write(folder) -> None:
            save_file({k: v.contiguous() for k, v in self.model.state_dict().items()}, str(folder / "model.safetensors"))
            if step.done == self.kill_in_write:
                raise Killed

        return Checkpoint(write, metrics=self.metrics or {})


def _train(cfg: ToyConfig, **kw) -> dict:
    run = TrainingRun(cfg, desc="toy", required=("model.safetensors",))
    return run.train(ToyData(), lambda resume_from: ToyStep(cfg, resume_from, **kw))


def _metrics(run) -> list[dict]:
    return [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]


def _tree(root) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("kill", [{"kill_in_step": 5}, {"kill_in_write": 4}])
def test_a_run_killed_midway_resumes_to_the_same_weights(tmp_path, kill):
    full = _train(ToyConfig(out=str(tmp_path / "full")))
    cut = ToyConfig(out=str(tmp_path / "cut"))
    with pytest.raises(Killed):
        _train(cut, **kill)
    # the kill left the previous checkpoint pointed to (a half-written step stays a .tmp folder)
    latest = json.loads((tmp_path / "cut" / "latest.json").read_text())
    assert latest == ({"checkpoint": "step_000004", "step": 4} if "kill_in_step" in kill
                      else {"checkpoint": "step_000002", "step": 2})
    resumed = _train(replace(cut, resume=True))
    assert resumed["steps"] == 6 and resumed["steps_this_call"] == 6 - latest["step"]
    a, b = (load_file(str(tmp_path / r / "step_000006" / "model.safetensors")) for r in ("full", "cut"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert resumed["final"] == full["final"]
    strip = [{k: v for k, v in ln.items() if k != "elapsed_s"} for ln in _metrics(tmp_path / "full")]
    assert [{k: v for k, v in ln.items() if k != "elapsed_s"} for ln in _metrics(tmp_path / "cut")] == strip
    assert [ln["step"] for ln in strip] == [1, 2, 3, 4, 5, 6]


def test_an_existing_run_is_refused_without_resume_and_with_changed_settings(tmp_path):
    cfg = ToyConfig(out=str(tmp_path / "run"))
    _train(cfg)
    before = _tree(tmp_path / "run")
    with pytest.raises(FileExistsError, match="--resume"):
        TrainingRun(cfg, desc="toy")
    with pytest.raises(TrainingError, match=r"lr: 0\.05 -> 0\.5"):
        TrainingRun(replace(cfg, resume=True, lr=0.5), desc="toy")
    assert _tree(tmp_path / "run") == before
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        TrainingRun(replace(cfg, out=str(tmp_path / "none"), resume=True), desc="toy")
    # a resume at the last step does nothing and says so
    summary = _train(replace(cfg, resume=True))
    assert summary["steps"] == 6 and summary["steps_this_call"] == 0
    assert summary["checkpoint"] == str(tmp_path / "run" / "step_000006")


def test_latest_names_the_newest_sound_step_and_resume_skips_a_damaged_one(tmp_path, capsys):
    run = tmp_path / "run"
    summary = _train(ToyConfig(out=str(run)))
    assert json.loads((run / "latest.json").read_text()) == {"checkpoint": "step_000006", "step": 6}
    assert sorted(p.name for p in run.glob("step_*")) == ["step_000004", "step_000006"]  # keep_checkpoints=2
    assert json.loads((run / "train_summary.json").read_text()) == summary
    state = json.loads((run / "step_000006" / "training_state.json").read_text())
    assert state["step"] == 6 and state["seed"] == 0
    weights = run / "step_000006" / "model.safetensors"
    raw = bytearray(weights.read_bytes())
    raw[-1] ^= 0xFF  # only the checksum sees it
    weights.write_bytes(bytes(raw))
    resumed = _train(ToyConfig(out=str(run), steps=8, resume=True))  # steps may change on resume
    assert "resuming from step_000004" in capsys.readouterr().err
    assert resumed["steps"] == 8 and resumed["steps_this_call"] == 4
    assert json.loads((run / "latest.json").read_text()) == {"checkpoint": "step_000008", "step": 8}
    assert [ln["step"] for ln in _metrics(run)] == [1, 2, 3, 4, 5, 6, 7, 8]


def test_a_non_finite_loss_stops_without_saving(tmp_path):
    run = tmp_path / "run"
    with pytest.raises(TrainingError, match=r"non-finite loss at step 3: total = nan, mse = nan; .*step_000002"):
        _train(ToyConfig(out=str(run), checkpoint_every=1, keep_checkpoints=5), nan_at=3)
    assert sorted(p.name for p in run.glob("step_*")) == ["step_000001", "step_000002"]
    assert [ln["step"] for ln in _metrics(run)] == [1, 2]
    assert not (run / "train_summary.json").exists()


def test_a_checkpoints_metrics_join_its_line_even_off_log_every(tmp_path):
    run = tmp_path / "run"
    _train(ToyConfig(out=str(run), log_every=4), metrics={"probe": 1.5})
    lines = _metrics(run)
    assert [ln["step"] for ln in lines] == [2, 4, 6] and all(ln["probe"] == 1.5 for ln in lines)
    assert "lr" not in lines[0] and {"lr", "grad_norm", "elapsed_s", "total", "mse"} <= lines[1].keys()


def test_a_failed_build_leaves_no_run_folder(tmp_path):
    cfg = ToyConfig(out=str(tmp_path / "run"))

    def build(resume_from):
        raise ValueError("bad model option")

    with pytest.raises(ValueError, match="bad model option"):
        TrainingRun(cfg, desc="toy").train(ToyData(), build)
    assert not (tmp_path / "run").exists()
