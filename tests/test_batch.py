"""ModelBatch: the layout the dataset and the studio give, and observing a real drive on the
actions it applied (not the expert's labels) wherever a drive is warmed up."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wmgen.data.batch import ModelBatch, applied_actions

REQUIRED = {"rgb", "bev", "route", "speed", "action", "applied_action", "ego_motion", "intrinsics", "extrinsics"}
PUSH = "30@2:3"  # 30° left at frames 2, 3, 4
FRAMES = 8


@pytest.fixture(scope="module")
def pushed():
    """A tiny seeded world model (untrained) and a fresh highway drive pushed at frames 2-4."""
    from wmgen.model.presets import model_preset
    from wmgen.model.world_model import WorldModel
    from wmgen.sim.config import SENSOR_PRESETS
    from wmgen.studio.episodes import drive_fresh

    sensors = SENSOR_PRESETS["tiny"]
    torch.manual_seed(0)
    model = WorldModel(model_preset("tiny", sensors)).eval()
    ep = drive_fresh("highway", 5, FRAMES, sensors, disturb=PUSH)
    assert ep.frames == FRAMES and ep.disturbed[2:5].all() and not ep.disturbed[:2].any()
    assert not np.allclose(ep.applied_action[2:5], ep.action[2:5])  # the push is not the label
    return model, ep


def test_model_batch_keys_are_the_type():
    assert ModelBatch.__required_keys__ == REQUIRED
    assert ModelBatch.__optional_keys__ == {"range", "range_rate", "drive_index", "start"}


def test_dataset_and_studio_batches_have_the_typed_keys(pushed, tmp_path):
    from torch.utils.data import DataLoader

    from wmgen.data.collect import CollectConfig, collect
    from wmgen.data.dataset import EpisodeWindowDataset
    from wmgen.data.synthetic import synthetic_drive
    from wmgen.studio.episodes import model_batch

    keys = set(ModelBatch.__annotations__)
    studio = model_batch(pushed[1])
    assert REQUIRED <= set(studio) <= keys
    assert studio["applied_action"].shape == (1, FRAMES, 2) and studio["applied_action"].dtype == torch.float32

    collect(CollectConfig(out=str(tmp_path / "ds"), preset="tiny", scenarios=("highway",), appearances=("clear",),
                          episodes=2, steps=6, workers=0, drives_per_shard=2), drive_fn=synthetic_drive, progress=False)
    batch = next(iter(DataLoader(EpisodeWindowDataset(tmp_path / "ds", window=4), batch_size=2)))
    assert REQUIRED <= set(batch) <= keys
    assert batch["applied_action"].shape == (2, 4, 2) and batch["drive_index"].shape == (2,)


def test_applied_actions_refuses_the_labels_in_their_place():
    labels = {"action": torch.zeros(1, 3, 2)}
    with pytest.raises(KeyError, match="no 'applied_action'.*not the expert's labels"):
        applied_actions(labels)
    batch = {**labels, "applied_action": torch.ones(1, 3, 2)}
    assert applied_actions(batch) is batch["applied_action"]


def _observe(model, batch, actions):
    with torch.no_grad():
        return model.observe(model.encode(batch), actions, sample=False)


def test_a_pushed_drive_warms_up_on_what_was_applied(pushed):
    from wmgen.studio.episodes import model_batch
    from wmgen.studio.imagine import warm_up

    model, ep = pushed
    batch = model_batch(ep)
    applied = _observe(model, batch, batch["applied_action"])
    label = _observe(model, batch, batch["action"])
    # the posterior at frame t sees a_{t-1}: up to frame 2 both agree, after the push they part
    assert torch.allclose(applied.states[:, :3], label.states[:, :3])
    assert not torch.allclose(applied.states[:, 3:], label.states[:, 3:], atol=1e-4)

    r = warm_up(model, ep, FRAMES)
    assert torch.allclose(r.states, applied.states, atol=1e-6)
    assert not torch.allclose(r.states[:, 3:], label.states[:, 3:], atol=1e-4)


def test_the_viewer_warms_up_on_what_was_applied(pushed):
    from wmgen.viewer.app import ViewerSession

    from wmgen.studio.episodes import model_batch

    model, ep = pushed
    batch = model_batch(ep)
    applied = _observe(model, batch, batch["applied_action"])
    session = ViewerSession(model, {"stylegan": model.decoder}, warmup=FRAMES)
    session._start(ep)
    states = torch.stack([step.state for step in session.state.steps], 1)  # (1, FRAMES, S)
    assert torch.allclose(states, applied.states, atol=1e-6)


def test_training_reconstructions_observe_what_was_applied(pushed, tmp_path):
    from wmgen.training.visualize import ReconstructionLogger

    from wmgen.studio.episodes import model_batch

    model, ep = pushed
    batch = model_batch(ep)
    seen = []
    observe = model.observe

    def spy(obs, actions, *args, **kwargs):
        seen.append(actions)
        return observe(obs, actions, *args, **kwargs)

    model.observe = spy
    logger = ReconstructionLogger(str(tmp_path / "train.rrd"))
    try:
        logger.log(model, batch, step=1)
        with pytest.raises(KeyError, match="applied_action"):
            logger.log(model, {k: v for k, v in batch.items() if k != "applied_action"}, step=2)
    finally:
        logger.close()
        del model.observe  # back to the class's method
    assert len(seen) == 1 and torch.equal(seen[0], batch["applied_action"])
