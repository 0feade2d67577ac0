"""``wmgen train --stage policy``: only the policy learns, on a trained model held fixed; the
dynamics KL reaches it through its action (and, on the grid, the bicycle warp); the stage's
refusals name the fix; a run resumes exactly; old runs without the stage fields still resume."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch
from safetensors.torch import load_file
from wmgen.training.config import TrainConfig
from wmgen.training.loop import TrainingError, train


@pytest.fixture(scope="module", params=["tiny", "tiny-bev"])
def trained(request, tiny_dataset, tmp_path_factory):
    """A joint run of each layout, 2 steps: the model a policy stage starts from."""
    run = tmp_path_factory.mktemp("joint") / "run"
    train(TrainConfig(data=str(tiny_dataset), out=str(run), preset=request.param, steps=2, batch_size=1,
                      window=4, progress=False))
    return run


def _stage(data, out, init, **kw) -> TrainConfig:
    base = dict(data=str(data), out=str(out), stage="policy", init=str(init), steps=4, batch_size=1, window=6,
                checkpoint_every=2, log_every=1, progress=False, seed=3)
    base.update(kw)
    return TrainConfig(**base)


def test_the_policy_stage_changes_the_policy_only_and_writes_a_model_eval_reads(trained, tiny_dataset, tmp_path):
    from wmgen.cli import main

    summary = train(_stage(tiny_dataset, tmp_path / "policy", trained))
    assert summary["steps"] == 4 and {"action", "kl", "kl_raw"} <= set(summary["final"])
    before = load_file(str(trained / "step_000002" / "model.safetensors"))
    after = load_file(str(tmp_path / "policy" / "step_000004" / "model.safetensors"))
    assert before.keys() == after.keys()
    moved = sorted(k for k in before if not torch.equal(before[k], after[k]))
    assert moved and all(k.startswith("policy.") for k in moved)
    assert len(moved) == sum(k.startswith("policy.") for k in before)  # fresh: every policy tensor is new
    prov = json.loads((tmp_path / "policy" / "step_000004" / "provenance.json").read_text())
    assert prov["policy_stage_of"] == str(trained)
    saved = json.loads((tmp_path / "policy" / "train_config.json").read_text())
    assert saved["stage"] == "policy" and saved["window"] == 6
    assert main(["eval", "--checkpoint", str(tmp_path / "policy"), "--scenarios", "highway", "--seeds", "1",
                 "--episodes", "1", "--steps", "4", "--workers", "0", "--quiet",
                 "--out", str(tmp_path / "eval.json")]) == 0
    assert len(json.loads((tmp_path / "eval.json").read_text())["drives"]) == 1


def test_keep_policy_starts_from_the_trained_policy(trained, tiny_dataset, tmp_path):
    init = load_file(str(trained / "step_000002" / "model.safetensors"))
    for name, fresh in (("fresh", True), ("kept", False)):  # one vanishing step: the policy it started from
        train(_stage(tiny_dataset, tmp_path / name, trained, steps=1, fresh_policy=fresh, lr=1e-12))
        after = load_file(str(tmp_path / name / "step_000001" / "model.safetensors"))
        same = [torch.allclose(init[k], after[k], atol=1e-6) for k in init if k.startswith("policy.")]
        assert all(same) if not fresh else not any(same)


def test_the_dynamics_kl_alone_trains_the_policy_through_its_action(trained, tiny_dataset):
    from wmgen.data.dataset import EpisodeWindowDataset
    from wmgen.model.pretrained import load_world_model

    model, _ = load_world_model(trained)
    batch = torch.utils.data.default_collate([EpisodeWindowDataset(tiny_dataset, window=6)[0]])

    def policy_grad(**loss) -> float:
        model.cfg = replace(model.cfg, loss=replace(model.cfg.loss, action_weight=0.0, **loss))
        model.zero_grad(set_to_none=True)
        total, _ = model.policy_loss(batch)
        if not total.requires_grad:
            return 0.0
        total.backward()
        return sum(float(p.grad.abs().sum()) for p in model.policy.parameters() if p.grad is not None)

    assert policy_grad() > 0  # only the KL is left, and it reaches the policy
    assert policy_grad(policy_kl_grad=0.0) == 0.0
    # a pushed transition does not teach the policy the push: every frame pushed, no KL is left
    assert policy_grad(policy_kl_grad=1.0) > 0
    clean = model.policy_loss(batch)[1]["kl_raw"]
    pushed = dict(batch, applied_action=batch["action"].clone())
    pushed["applied_action"][:, :, 0] += 0.6
    assert "kl" not in model.policy_loss(pushed)[1]
    one = dict(batch, applied_action=batch["action"].clone())
    one["applied_action"][:, 2, 0] += 0.6  # one push: the others still count
    assert 0 < model.policy_loss(one)[1]["kl_raw"] and model.policy_loss(one)[1]["kl_raw"] != clean
    model.cfg = replace(model.cfg, mode="bc")
    assert "kl" not in model.policy_loss(batch)[1]


def test_the_policy_stage_resumes_exactly(trained, tiny_dataset, tmp_path):
    import shutil

    full = train(_stage(tiny_dataset, tmp_path / "full", trained))
    train(_stage(tiny_dataset, tmp_path / "cut", trained))
    shutil.rmtree(tmp_path / "cut" / "step_000004")
    (tmp_path / "cut" / "latest.json").write_text(json.dumps({"checkpoint": "step_000002", "step": 2}))
    resumed = train(_stage(tiny_dataset, tmp_path / "cut", trained, resume=True))
    assert resumed["steps_this_call"] == 2
    assert resumed["final"]["total"] == pytest.approx(full["final"]["total"], rel=1e-6)
    a = load_file(str(tmp_path / "full" / "step_000004" / "model.safetensors"))
    b = load_file(str(tmp_path / "cut" / "step_000004" / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_the_policy_stage_refuses_what_it_cannot_do(trained, tiny_dataset, tmp_path):
    from wmgen.errors import WmgenError

    with pytest.raises(ValueError, match="--init"):
        TrainConfig(data=str(tiny_dataset), out=str(tmp_path / "x"), stage="policy")
    with pytest.raises(ValueError, match="--stage policy"):
        TrainConfig(data=str(tiny_dataset), out=str(tmp_path / "x"), init=str(trained))
    with pytest.raises(WmgenError, match="--mode wm"):
        train(_stage(tiny_dataset, tmp_path / "a", trained, mode="bc"))
    with pytest.raises(WmgenError, match="keeps .* world model; only fields starting with loss."):
        train(_stage(tiny_dataset, tmp_path / "b", trained, model_overrides={"switch_prob": 0.5}))
    with pytest.raises(WmgenError, match="recover_weight"):
        train(_stage(tiny_dataset, tmp_path / "c", trained, model_overrides={"loss.recover_weight": 1.0}))
    for name in ("a", "b", "c"):  # refused before the run folder is made
        assert not (tmp_path / name).exists()
    with pytest.raises(TrainingError, match="init"):  # a resume must keep the model it trains on
        train(_stage(tiny_dataset, tmp_path / "d", trained, steps=2))
        train(_stage(tiny_dataset, tmp_path / "d", trained / "step_000002", steps=2, resume=True))


def test_a_run_written_before_the_stage_fields_existed_resumes(tiny_dataset, tmp_path):
    cfg = TrainConfig(data=str(tiny_dataset), out=str(tmp_path / "old"), preset="tiny", steps=2, batch_size=1,
                      window=4, checkpoint_every=1, progress=False)
    train(cfg)
    path = tmp_path / "old" / "train_config.json"
    saved = json.loads(path.read_text())
    for name in ("stage", "init", "fresh_policy"):
        del saved[name]
    path.write_text(json.dumps(saved))
    (tmp_path / "old" / "latest.json").write_text(json.dumps({"checkpoint": "step_000001", "step": 1}))
    import shutil

    shutil.rmtree(tmp_path / "old" / "step_000002")
    assert train(replace(cfg, resume=True))["steps_this_call"] == 1


def test_wmgen_train_stage_policy_from_the_command_line(trained, tiny_dataset, tmp_path, capsys):
    from wmgen.cli import main

    out = tmp_path / "cli"
    args = ["train", "--data", str(tiny_dataset), "--out", str(out), "--stage", "policy", "--init", str(trained),
            "--steps", "2", "--batch-size", "1", "--window", "5", "--quiet"]
    assert main(args) == 0
    assert "trained 2 steps" in capsys.readouterr().out
    saved = json.loads((out / "train_config.json").read_text())
    assert (saved["stage"], saved["init"], saved["fresh_policy"], saved["lr"]) == ("policy", str(trained), True, 3e-4)
    assert main(args) != 0  # an existing run is not overwritten
    assert "--resume" in capsys.readouterr().err


def test_brake_weight_weighs_the_frames_where_the_expert_brakes(trained):
    from wmgen.model.pretrained import load_world_model

    model, _ = load_world_model(trained)
    expert = torch.tensor([[[0.0, 0.5], [0.0, -0.5], [0.1, 0.0], [0.0, -0.2]]])  # frames 1 and 3 brake
    policy = torch.zeros_like(expert)
    err = (policy - expert).abs()  # per frame summed: 0.5, 0.5, 0.1, 0.2
    assert model.action_l1(policy, expert) == pytest.approx(float(err.mean()))  # brake_weight 1: the plain L1
    model.cfg = replace(model.cfg, loss=replace(model.cfg.loss, brake_weight=3.0))
    w = torch.tensor([1.0, 3.0, 1.0, 3.0])[None, :, None]
    assert model.action_l1(policy, expert) == pytest.approx(float((w * err).mean() / w.mean()))
    with pytest.raises(ValueError, match="brake_weight"):
        replace(model.cfg.loss, brake_weight=0.0)
