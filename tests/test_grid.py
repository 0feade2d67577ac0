"""The scene-grid state: its geometry (warp, bicycle, lift, ground lookup, range raster) against
hand-made cases, the grid world model's shapes, the KL's gradient reaching the policy through the
warp, and save → load."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from wmgen.model.grid import GridConfig, GridGeometry, bev_points, bicycle
from wmgen.model.presets import model_preset
from wmgen.model.world_model import WorldModel, WorldModelConfig
from wmgen.sim.config import SENSOR_PRESETS, BEVConfig, CameraConfig

CFG = GridConfig(cell_m=1.0, ahead_m=20.0, behind_m=20.0, side_m=20.0, state_channels=2, history_channels=3)


def _cell(geo: GridGeometry, x: float, y: float) -> tuple[int, int]:
    c = geo.cfg
    return int((c.ahead_m - x) // c.cell_m), int((c.side_m - y) // c.cell_m)


def test_warp_turns_a_straight_line_by_ninety_degrees():
    geo = GridGeometry(CFG)
    grid = torch.zeros(1, 1, CFG.rows, CFG.cols)
    for x in range(3, 15):  # a line straight ahead of the old ego, x = 3..14 m, y = 0
        r, c = _cell(geo, x + 0.5, 0.5)
        grid[0, 0, r, c] = 1.0
    # the ego turns 90° left on the spot: what was ahead is now on its right (−y)
    out = geo.warp(grid, torch.tensor([[0.0, 0.0, math.pi / 2]]))[0, 0]
    for x in range(4, 14):
        r, c = _cell(geo, 0.5, -(x + 0.5))  # old (x, 0.5) → new (0.5, −x)
        assert out[r, c] > 0.99, (x, out[r, c])
    assert out.sum() == pytest.approx(grid.sum(), abs=1.5)
    ahead = out[: CFG.rows // 2 - 1].sum()
    assert ahead < 1e-4  # nothing is left ahead of the new ego


def test_warp_moves_the_world_back_as_the_ego_drives_forward():
    geo = GridGeometry(CFG)
    grid = torch.zeros(1, 1, CFG.rows, CFG.cols)
    r, c = _cell(geo, 10.5, 4.5)
    grid[0, 0, r, c] = 1.0
    out = geo.warp(grid, torch.tensor([[3.0, 1.0, 0.0]]))[0, 0]  # 3 m forward, 1 m left
    r2, c2 = _cell(geo, 7.5, 3.5)
    assert out[r2, c2] == pytest.approx(1.0)
    # differentiable in the motion
    motion = torch.tensor([[2.7, 1.0, 0.0]], requires_grad=True)
    geo.warp(grid, motion)[0, 0, r2, c2].backward()
    assert motion.grad.abs().sum() > 0


def test_bicycle_matches_the_viewer_and_is_differentiable():
    from wmgen.viewer.frames import bicycle_step

    for steer, accel, v in ((0.0, 0.0, 20.0), (0.3, -0.5, 15.0), (-0.7, 1.0, 30.0)):
        pose, speed = bicycle_step(np.zeros(3), v, np.array([steer, accel]))
        motion, nxt = bicycle(torch.tensor([[steer, accel]], dtype=torch.float64), torch.tensor([[v]], dtype=torch.float64))
        assert motion[0].numpy() == pytest.approx(pose, abs=1e-9)
        assert float(nxt) == pytest.approx(speed)
    a = torch.tensor([[0.2, 0.0]], requires_grad=True)
    bicycle(a, torch.tensor([[20.0]]))[0][0, 2].backward()
    assert a.grad[0, 0] > 0  # steering left turns the ego left


def test_lift_and_ground_lookup_agree_with_the_pinhole_camera():
    cam = CameraConfig(width=64, height=64)
    k = torch.tensor(cam.intrinsics(), dtype=torch.float32)
    t = torch.tensor(cam.extrinsics(), dtype=torch.float32)
    geo = GridGeometry(GridConfig(cell_m=2.0, ahead_m=40.0, behind_m=8.0, side_m=16.0, heights=(0.0,)))
    # every ground pixel's point, projected back into the camera, lands on that pixel
    xy, ground = geo.ground_points(k[None], t[None], 64, 64)
    assert not ground[0, :20].any()  # the top rows see the sky or beyond the grid
    assert ground[0, -1].all()  # the bottom row sees the road just ahead
    v, u = 60, 40
    p = torch.tensor([*xy[0, v, u].tolist(), 0.0, 1.0])
    pc = torch.linalg.inv(t) @ p
    pix = k @ pc[:3]
    assert (pix[:2] / pix[2]).tolist() == pytest.approx([u + 0.5, v + 0.5], abs=1e-3)
    # lift: cells straight ahead on the ground project onto the image's central column
    uv, valid = geo.lift_points(k[None, None], t[None, None], 64, 64)
    r, c = 5, 7  # x = 29 m, y = 1 m
    assert valid[0, 0, r, c]
    assert uv[0, 0, r, c, 0].item() == pytest.approx(2 * (32 - 32 / 29 * 0.5) / 64 - 1, abs=0.02)
    assert not valid[0, 0, -1].any()  # the row behind the ego is outside the view


def test_range_raster_marks_the_hit_and_the_free_space_before_it():
    geo = GridGeometry(GridConfig(cell_m=2.0, ahead_m=60.0, behind_m=8.0, side_m=16.0))
    beams = 360
    ranges = torch.full((1, beams), 100.0)
    rates = torch.zeros(1, beams)
    ahead = [358, 359, 0, 1, 2]
    ranges[0, ahead], rates[0, ahead] = 31.0, -5.0  # a car 31 m straight ahead, closing at 5 m/s
    ranges[0, 80] = 9.0  # a car 9 m away, 80° to the left
    out = geo.range_raster(ranges, rates, 100.0)[0]
    r, c = _cell(geo, 31.0, 0.0)
    assert out[0, r, c] == 1 and out[2, r, c] == pytest.approx(-0.5)
    r2, c2 = _cell(geo, 9.0 * math.cos(math.radians(80)), 9.0 * math.sin(math.radians(80)))
    assert out[0, r2, c2] == 1
    assert out[0].sum() == 3  # the car ahead straddles two cells
    assert out[1, _cell(geo, 15.0, 0.0)[0], _cell(geo, 15.0, 0.0)[1]] == 1  # free before the hit
    assert out[1, _cell(geo, 41.0, 0.0)[0], _cell(geo, 41.0, 0.0)[1]] == 0  # unknown behind it


def test_bev_points_invert_the_bev_raster():
    bev = BEVConfig(size=16, resolution=0.5, ego_row=0.75)
    pts = bev_points(bev.size, bev.resolution, bev.ego_row).numpy()
    pix = bev.ego_to_pixel(pts.reshape(-1, 2)).reshape(16, 16, 2)
    cols, rows = np.meshgrid(np.arange(16) + 0.5, np.arange(16) + 0.5)
    assert pix[..., 0] == pytest.approx(cols) and pix[..., 1] == pytest.approx(rows)


# ---------------------------------------------------------------------- the grid world model


def _model(**overrides) -> WorldModel:
    torch.manual_seed(0)
    return WorldModel(model_preset("tiny-bev", SENSOR_PRESETS["tiny"], **overrides))


def _batch(model: WorldModel, b: int = 2, t: int = 4) -> dict:
    c = model.cfg
    sens = SENSOR_PRESETS["tiny"]
    g = torch.Generator().manual_seed(1)
    batch = {
        "rgb": torch.rand(b, t, 1, 3, c.image_size, c.image_size, generator=g),
        "route": torch.zeros(b, t, 1, c.bev_size, c.bev_size),
        "speed": torch.full((b, t, 1), 20.0),
        "action": torch.rand(b, t, 2, generator=g) * 2 - 1,
        "ego_motion": torch.zeros(b, t, 6),
        "bev": torch.randint(0, 5, (b, t, c.bev_size, c.bev_size), generator=g),
        "intrinsics": torch.tensor(sens.cameras[0].intrinsics(), dtype=torch.float32).expand(b, 1, 3, 3),
        "extrinsics": torch.tensor(sens.cameras[0].extrinsics(), dtype=torch.float32).expand(b, 1, 4, 4),
        "range": torch.full((b, t, c.range_beams), c.range_max_m),
        "range_rate": torch.zeros(b, t, c.range_beams),
    }
    batch["applied_action"] = batch["action"]
    batch["ego_motion"][..., 0] = 2.0
    batch["range"][:, :, 0] = 12.0
    return batch


def test_grid_model_shapes_in_training_deployment_and_imagination():
    model = _model()
    c = model.cfg
    assert c.latent == "bev" and c.range_beams == SENSOR_PRESETS["tiny"].range.beams
    g = c.grid
    batch = _batch(model)
    total, terms = model.loss(batch)
    assert torch.isfinite(total) and {"rgb", "bev", "action", "kl"} <= set(terms)
    with torch.no_grad():
        r = model.observe(model.encode(batch), batch["applied_action"], sample=False)
        assert r.states.shape == (2, 4, g.state_channels * g.cells)
        assert r.histories.shape == (2, 4, g.history_channels * g.cells)
        assert r.latents.shape == (2, 4, c.latent_dim) and r.final.speed.shape == (2, 1)
        im = model.imagine(r.final, 3)
        assert im.states.shape == (2, 3, g.state_channels * g.cells) and im.speeds.shape == (2, 3, 1)
        frames = model.decode(im)
        assert frames.rgb.shape == (2, 3, 1, 3, c.image_size, c.image_size)
        assert frames.bev_logits.shape == (2, 3, c.bev_classes, c.bev_size, c.bev_size)
        b0 = {k: (v[:, 0] if k not in ("intrinsics", "extrinsics") else v) for k, v in batch.items()}
        a, state = model.act(model.initial(2), b0["rgb"], b0["rgb"], b0["route"], b0["speed"], b0["ego_motion"],
                             batch["intrinsics"], batch["extrinsics"], b0["range"], b0["range_rate"])
        assert a.shape == (2, 2) and state.history.shape == (2, g.history_channels * g.cells)
    with pytest.raises(ValueError, match="speed"):
        model.imagine(model.initial(2), 2)


def test_the_kl_reaches_the_policy_through_the_warp():
    model = _model()
    # cut the prior's direct view of the action (its broadcast planes): what remains is the warp
    with torch.no_grad():
        cs = model.cfg.grid.history_channels
        model.rssm.prior_head.inp.weight[:, cs: cs + 2] = 0.0
    batch = _batch(model)
    batch["speed"][:] = 25.0
    r = model.observe(model.encode(batch), batch["applied_action"])
    from wmgen.model.rssm import gaussian_kl

    kl = gaussian_kl(r.posterior.detach(), r.prior).mean()
    kl.backward()
    grads = [p.grad.abs().sum() for p in model.policy.parameters() if p.grad is not None]
    assert grads and sum(grads) > 0


def test_the_joint_dynamics_kl_leaves_pushed_transitions_out():
    model = _model(switch_prob=0.0)
    batch = _batch(model, t=5)
    batch["speed"][:] = 25.0

    def kl_into_policy(b: dict) -> float:
        model.zero_grad(set_to_none=True)
        terms = model.loss(b, torch.Generator().manual_seed(0))[1]
        terms["kl"].backward()
        return sum(float(p.grad.abs().sum()) for p in model.policy.parameters() if p.grad is not None)

    assert kl_into_policy(batch) > 0
    # every a_{t-1} pushed: no transition the policy drove is left, so the KL cannot reach it
    pushed = dict(batch, applied_action=batch["action"].clone())
    pushed["applied_action"][..., 0] = torch.where(batch["action"][..., 0] > 0, -0.5, 0.5)
    assert kl_into_policy(pushed) == 0.0
    # one push: the other transitions still train the policy; DART-sized noise changes no mask
    one = dict(batch, applied_action=batch["action"].clone())
    one["applied_action"][:, 1, 0] = -one["applied_action"][:, 1, 0].sign()
    assert kl_into_policy(one) > 0
    noised = dict(batch, applied_action=batch["action"] + 0.05)
    from wmgen.model.world_model import pushed_transitions

    assert not pushed_transitions(noised).any() and pushed_transitions(one)[:, 2].all()
    assert pushed_transitions(one).sum() == 2  # frame 2, of each episode, followed the push


def test_grid_checkpoint_save_load_round_trip(tmp_path):
    from wmgen.training.checkpoint import load_model, save_checkpoint

    model = _model()
    opt = torch.optim.Adam(model.parameters())
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    save_checkpoint(tmp_path / "run", model, opt, sched, 1, {}, {}, sensors=SENSOR_PRESETS["tiny"].to_dict())
    loaded, _ = load_model(tmp_path / "run")
    assert loaded.cfg == model.cfg
    model.eval()  # as loaded: the attention's inference path rounds differently
    batch = _batch(model)
    with torch.no_grad():
        ra = model.observe(model.encode(batch), batch["applied_action"], sample=False)
        rb = loaded.observe(loaded.encode(batch), batch["applied_action"], sample=False)
        assert torch.equal(ra.latents, rb.latents)
        assert torch.equal(model.decode(ra).bev_logits, loaded.decode(rb).bev_logits)


def test_layouts_are_config_and_the_vector_layout_is_unchanged():
    vec = model_preset("tiny", SENSOR_PRESETS["tiny"])
    assert vec.latent == "vector" and vec.latent_dim == vec.rssm.state_dim + vec.rssm.history_dim
    assert model_preset("paper").latent == "vector"
    d = model_preset("tiny-bev", SENSOR_PRESETS["tiny"]).to_dict()
    assert WorldModelConfig.from_dict(d).grid == GridConfig(**{**d["grid"], "heights": tuple(d["grid"]["heights"])})
    old = vec.to_dict()
    for key in ("latent", "grid", "cameras", "range_beams", "range_max_m", "bev_resolution", "bev_ego_row"):
        old.pop(key)
    assert WorldModelConfig.from_dict(old).latent == "vector"  # configs written before the grid load
    with pytest.raises(ValueError, match="model.latent"):
        model_preset("tiny", latent="grid")
    with pytest.raises(ValueError, match="cameras"):
        WorldModel(model_preset("tiny-bev"))  # no sensors: no camera geometry for the lift


def test_a_decoder_that_does_not_take_grids_says_so():
    from wmgen.decoders.base import Decoder

    class VectorOnly(Decoder):
        name = "vector-only"
        layouts = ("vector",)

    spec = _model().decoder_spec()
    assert spec.layout == "bev"
    with pytest.raises(ValueError, match=r"vector-only decoder accepts the state layouts \('vector',\), not 'bev'"):
        VectorOnly(spec, None)


# ---------------------------------------------------------------------- the commands, on a grid checkpoint


@pytest.fixture(scope="module")
def grid_checkpoint(tiny_dataset, tmp_path_factory):
    """A tiny-bev world model with the range-scan head, trained 2 steps on the tiny dataset (which
    records the range scan)."""
    from wmgen.training.config import TrainConfig
    from wmgen.training.loop import train

    run = tmp_path_factory.mktemp("grid_ckpt") / "run"
    train(TrainConfig(data=str(tiny_dataset), out=str(run), preset="tiny-bev", steps=2, batch_size=1, window=4,
                      progress=False, model_overrides={"grid.scan_head": True}))
    return run


def test_grid_checkpoint_drives_decodes_and_is_checked_by_fidelity(grid_checkpoint, tmp_path):
    import json

    from wmgen.cli import main

    assert json.loads((grid_checkpoint / "step_000002" / "config.json").read_text())["model"]["latent"] == "bev"
    common = ["--checkpoint", str(grid_checkpoint), "--quiet"]
    assert main(["eval", *common, "--scenarios", "highway", "--seeds", "1", "--episodes", "1", "--steps", "6",
                 "--disturb", "30@2:2", "--workers", "0", "--out", str(tmp_path / "eval.json")]) == 0
    assert main(["decode", *common, "--scenario", "highway", "--seed", "4", "--frames", "5", "--warmup", "3",
                 "--horizon", "3", "--imagine", "push:30@1-2", "--out", str(tmp_path / "dec")]) == 0
    assert json.loads((tmp_path / "dec" / "summary.json").read_text())
    out = tmp_path / "fid.json"
    assert main(["fidelity", *common, "--scenarios", "highway", "--seeds", "1", "--starts-per-drive", "1",
                 "--plans", "replay,push-left", "--horizons", "0,0.5", "--warmup", "4", "--workers", "0",
                 "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["forks"] == 2 and len(result["fork_records"]) == 2
    # the scan head's imagination is scored against the simulator's scan; the baselines are exact at 0 s
    now, later = (result["summary"]["all"]["horizons"][h] for h in ("0", "0.5"))
    assert now["frozen"]["scan"]["iou"] == 1.0 and now["ego_warp"]["scan"]["iou"] == 1.0
    assert now["frozen"]["scan"]["rate_mae_ms"] == 0.0 and now["model"]["scan"]["return_cells"] > 0
    assert later["model"]["scan"]["n"] == 2 and later["model"]["scan"]["iou"] is not None
    assert "## Range scan in the grid" in out.with_suffix(".md").read_text()


def test_deployment_reuses_the_last_frames_tokens_without_changing_the_action():
    model = _model().eval()
    batch = _batch(model, b=1, t=3)
    k, e = batch["intrinsics"], batch["extrinsics"]

    def step(state, t):
        return model.act(state, batch["rgb"][:, t], batch["rgb"][:, max(t - 1, 0)], batch["route"][:, t],
                         batch["speed"][:, t], batch["ego_motion"][:, t], k, e, batch["range"][:, t],
                         batch["range_rate"][:, t])

    with torch.no_grad():
        cached = model.initial(1)
        for t in range(3):
            a_cached, cached = step(cached, t)
            assert cached.frame_tokens is not None
        fresh = model.initial(1)
        for t in range(3):
            a_fresh, fresh = step(fresh, t)
            fresh.frame_tokens = None  # recomputed from prev_rgb every step
    assert torch.allclose(a_cached, a_fresh, atol=1e-6)


def test_viewer_steers_a_grid_model_and_a_push_turns_the_imagined_world(grid_checkpoint, tiny_dataset):
    from wmgen.training.checkpoint import load_model
    from wmgen.viewer.app import Command, ViewerSession

    model, meta = load_model(grid_checkpoint)
    s = ViewerSession(model, {"stylegan": model.decoder}, meta["sensors"], warmup=4)
    s.start_recorded(tiny_dataset, 0)
    left = s.step(Command("manual", 30.0, 0.0))
    left_bev = s.decoded()[1]
    s.reset()
    right = s.step(Command("manual", -30.0, 0.0))
    assert left.kind == right.kind == "imagined" and np.isfinite(left.kl)
    # the history the next step is conditioned on moved with the ego: the two pushes differ in it
    assert not torch.allclose(left.history, right.history)
    assert left_bev.shape == s.decoded()[1].shape
    # the range scan the state holds beside the recorded one, in the grid's cells
    assert s.has_scan
    g = model.cfg.grid
    sc = s.scan()
    assert sc["decoded_scan"].shape == sc["real_scan"].shape == (g.rows, g.cols, 3)
    assert sc["decoded_scan"].dtype == np.uint8
    s.reset()
    assert s.scan(0)["real_scan"].max() == 255  # the recorded drive's first frame has a return: white


def test_colour_scan_draws_returns_by_their_range_rate():
    from wmgen.viewer.frames import colour_scan

    planes = np.zeros((3, 4, 2), np.float32)
    planes[1] = 1.0  # all free ...
    planes[1, 0] = 0.0  # ... but the far row: unknown
    planes[0, 1, 0], planes[2, 1, 0] = 1.0, -10.0  # a return closing fast
    planes[0, 1, 1], planes[2, 1, 1] = 1.0, 10.0  # one drawing away
    planes[0, 2, 0] = 1.0  # one keeping its distance
    img = colour_scan(planes, ego_cell=(3, 1))
    assert img[0, 0].tolist() == [0, 0, 0] and img[3, 0].tolist() == [70, 70, 70]
    assert img[1, 0].tolist() == [255, 55, 55] and img[1, 1].tolist() == [55, 55, 255]
    assert img[2, 0].tolist() == [255, 255, 255] and img[3, 1].tolist() == [60, 200, 90]


@pytest.mark.parametrize("name, mode", [("small-bev-wm", "wm"), ("small-bev-bc", "bc")])
def test_the_small_bev_preset_is_the_shipped_grid_models_config(name, mode):
    """`wmgen train --preset small-bev` + the policy stage build exactly the shipped grid models."""
    import json
    from dataclasses import replace
    from pathlib import Path

    from wmgen.sim.config import SensorConfig

    path = Path(__file__).resolve().parents[1] / "checkpoints" / name / "config.json"
    if not path.is_file():
        pytest.skip(f"{path} is not in this checkout")
    saved = json.loads(path.read_text())
    shipped = WorldModelConfig.from_dict(saved["model"])
    preset = model_preset("small-bev", SensorConfig.from_dict(saved["sensors"]))
    assert preset.grid.scan_head and preset.grid.policy_route and not preset.grid.posterior_ego
    # checkpoints/README.md: the joint run in `--mode MODE`, then the stage with `--set loss.brake_weight=4
    # --set grid.policy_lead=true`
    assert replace(preset, mode=mode, loss=replace(preset.loss, brake_weight=4.0),
                   grid=replace(preset.grid, policy_lead=True)) == shipped


def test_the_route_raster_moves_with_the_ego():
    from wmgen.model.grid import raster_grid

    bev = BEVConfig(size=32, resolution=1.0, ego_row=0.75)
    geo = GridGeometry(raster_grid(bev.size, bev.resolution, bev.ego_row))
    assert (geo.cfg.rows, geo.cfg.cols) == (32, 32)
    route = torch.zeros(1, 1, 32, 32)
    col = int(bev.ego_to_pixel(np.array([[0.0, 0.0]]))[0, 0])  # the column straight ahead of the ego
    route[0, 0, :, col] = 1.0
    # the ego moves 2 m to the left: the route (which stays in the world) is now 2 m to its right
    out = geo.warp(route, torch.tensor([[0.0, 2.0, 0.0]]))[0, 0]
    assert out[:, col + 2].mean() > 0.95 and out[:, col].max() < 1e-6


def test_a_route_reading_grid_policy_carries_the_route_through_imagination():
    from dataclasses import replace

    cfg = model_preset("tiny-bev", SENSOR_PRESETS["tiny"])
    torch.manual_seed(0)
    model = WorldModel(replace(cfg, grid=replace(cfg.grid, policy_route=True))).eval()
    batch = _batch(model)
    batch["route"][..., 14:18] = 1.0  # a straight route ahead
    with torch.no_grad():
        r = model.observe(model.encode(batch), batch["applied_action"], sample=False)
        assert torch.equal(r.final.route, batch["route"][:, -1]) and r.routes.shape == batch["route"].shape
        left = torch.tensor([[0.3, 0.0]]).expand(2, 3, 2)
        im = model.imagine(r.final, 3, actions=left)
        assert im.routes.shape == (2, 3, 1, model.cfg.bev_size, model.cfg.bev_size)
        assert not torch.allclose(im.routes[:, -1], r.final.route)  # the route turned as the ego steered
        s, h, v = r.states[:, -1], r.histories[:, -1], r.final.speed
        moved = torch.roll(r.final.route, 6, dims=-1)
        assert not torch.allclose(model.policy_action(s, h, v, r.final.route), model.policy_action(s, h, v, moved))
        no_route = replace(r.final, route=None)
        with pytest.raises(ValueError, match="route raster"):
            model.imagine(no_route, 2)


@pytest.mark.parametrize("posterior_ego", [False, True])
def test_an_ego_free_posterior_keeps_the_previous_action_out_of_the_policys_input(posterior_ego):
    """Without ``grid.posterior_ego`` the state the policy reads does not depend on the previous
    actions (it cannot copy the expert's last action); the prior still does. With it, it does."""
    from dataclasses import replace

    cfg = model_preset("tiny-bev", SENSOR_PRESETS["tiny"])
    assert not cfg.grid.posterior_ego  # the grid presets' default
    torch.manual_seed(0)
    model = WorldModel(replace(cfg, grid=replace(cfg.grid, posterior_ego=posterior_ego))).eval()
    batch = _batch(model)
    obs = model.encode(batch)
    with torch.no_grad():
        a = model.observe(obs, batch["applied_action"], sample=False)
        b = model.observe(obs, torch.zeros_like(batch["applied_action"]), sample=False)
        # the speed, and the ego-motion beyond the planar part that warps the history, reach the
        # posterior only through the ego's embeddings
        motion = batch["ego_motion"].clone()
        motion[..., 2:5] = 0.05
        fast = dict(batch, speed=batch["speed"] * 1.5, ego_motion=motion)
        c = model.observe(model.encode(fast), batch["applied_action"], sample=False)
    same_state = torch.equal(a.states, b.states) and torch.equal(a.actions, b.actions)
    assert same_state is not posterior_ego
    assert torch.allclose(a.states, c.states, atol=1e-6) is not posterior_ego
    # the world model still reads the action: its prior (which, observing, reads the policy's)
    h, speed = a.final.history, a.final.speed
    with torch.no_grad():
        left, right = (model.prior_step(h, torch.tensor([[k, 0.0]]).expand(2, 2), speed)[0] for k in (0.5, -0.5))
    assert not torch.allclose(left.mean, right.mean)


def test_the_scan_head_decodes_the_range_planes_and_its_term_reaches_the_state(tmp_path):
    """``grid.scan_head``: a likelihood term for the range scan's planes from s_t. It adds a
    ``scan`` term, its gradient reaches the posterior, it decodes probabilities and m/s from any
    state (imagined too), it falls as the head fits, and it survives save → load."""
    from wmgen.model.grid_rssm import RATE_UNIT
    from wmgen.training.checkpoint import load_model, save_checkpoint

    model = _model(**{"grid.scan_head": True})
    assert _model().scan_head is None
    batch = _batch(model)
    batch["range_rate"][:, :, 0] = -6.0  # the car 12 m ahead closes at 6 m/s
    total, terms = model.loss(batch)
    assert "scan" in terms and torch.isfinite(terms["scan"])
    terms["scan"].backward()
    assert model.rssm.posterior_head.out.weight.grad.abs().sum() > 0
    with torch.no_grad():
        r = model.observe(model.encode(batch), batch["applied_action"], sample=False)
        planes = model.decode_scan(r.states)
        g = model.cfg.grid
        assert planes.shape == (2, 4, 3, g.rows, g.cols)
        assert 0 <= planes[:, :, :2].min() and planes[:, :, :2].max() <= 1
        im = model.imagine(r.final, 2)
        assert model.decode_scan(im.states).shape == (2, 2, 3, g.rows, g.cols)
    # the head alone fits the rate of the return: the term falls, the decoded rate nears -6 m/s
    opt = torch.optim.Adam(model.scan_head.parameters(), lr=1e-2)
    with torch.no_grad():
        obs = model.encode(batch)
        s = model.observe(obs, batch["applied_action"], sample=False).states.flatten(0, 1)
        target = obs.lifted[:, :, model.grid_encoder.scan_channels].flatten(0, 1)
    first = model.scan_head.loss(s, target).item()
    for _ in range(150):
        opt.zero_grad()
        loss = model.scan_head.loss(s, target)
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first
    hit = target[:, 0] > 0
    with torch.no_grad():
        rate = model.scan_head.decode(s)[:, 2][hit]
    assert rate.mean().item() == pytest.approx(-6.0, abs=0.3 * RATE_UNIT)
    opt = torch.optim.Adam(model.parameters())
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    save_checkpoint(tmp_path / "run", model, opt, sched, 1, {}, {}, sensors=SENSOR_PRESETS["tiny"].to_dict())
    loaded, _ = load_model(tmp_path / "run")
    assert loaded.cfg.grid.scan_head and torch.equal(loaded.scan_head.net[0].weight, model.scan_head.net[0].weight)


def test_a_scan_head_without_a_range_scan_is_refused_by_name():
    with pytest.raises(ValueError, match="grid.scan_head.*range_beams = 0"):
        _model(**{"grid.scan_head": True, "range_beams": 0})
    with pytest.raises(ValueError, match="loss.scan_weight"):
        _model(**{"loss.scan_weight": -1.0})


def test_the_lead_readout_finds_the_nearest_return_in_each_lane():
    """``lead_readout``: per corridor (left lane, own lane, right lane) the distance of the nearest
    return ahead, its range rate and how sure, from hand-made scan planes."""
    from wmgen.model.grid import GridConfig, GridGeometry
    from wmgen.model.grid_rssm import RATE_UNIT, lead_readout

    cfg = GridConfig(cell_m=2.0, ahead_m=40.0, behind_m=8.0, side_m=8.0)
    geo = GridGeometry(cfg)
    planes = torch.zeros(3, 3, cfg.rows, cfg.cols)

    def put(n, x, y, p=1.0, rate=0.0):  # a return in the cell holding ego point (x, y)
        r, c = int((cfg.ahead_m - x) // cfg.cell_m), int((cfg.side_m - y) // cfg.cell_m)
        assert geo.centres[r, c].tolist() == pytest.approx([x, y], abs=1.0)
        planes[n, 0, r, c], planes[n, 2, r, c] = p, rate

    put(0, 21.0, 1.0, rate=-5.0)  # own lane: 21 m ahead, closing at 5 m/s
    put(0, 33.0, -1.0, rate=2.0)  # farther in the same lane: hidden behind the first
    put(0, 9.0, 5.0)  # the left lane
    put(0, -5.0, -1.0)  # behind the ego: not ahead
    put(1, 15.0, -3.0, p=0.5)  # drive 1: a half-sure return in the right lane; drive 2: nothing
    f = lead_readout(planes, cfg).view(3, 3, 3)  # drive, corridor (left, own, right), feature
    assert f[0, 1].tolist() == pytest.approx([21.0 / 40.0, -5.0 / RATE_UNIT, 1.0], abs=1e-5)
    assert f[0, 0].tolist() == pytest.approx([9.0 / 40.0, 0.0, 1.0], abs=1e-5)
    assert f[0, 2].tolist() == pytest.approx([1.0, 0.0, 0.0], abs=1e-5)  # nothing: the grid's edge
    assert f[1, 2].tolist() == pytest.approx([(0.5 * 15.0 + 0.5 * 40.0) / 40.0, 0.0, 0.5], abs=1e-5)
    assert f[2].flatten().tolist() == pytest.approx([1.0, 0.0, 0.0] * 3, abs=1e-5)


def test_a_lead_reading_policy_acts_trains_its_readout_and_survives_save_load(tmp_path):
    """``grid.policy_lead``: the policy reads the scan head's nearest return per lane. The action
    depends on it, the policy's loss reaches the scan head through it (posterior and imagined states
    alike), and the config survives save → load; without the scan head it is refused."""
    from wmgen.training.checkpoint import load_model, save_checkpoint

    with pytest.raises(ValueError, match="grid.policy_lead.*scan_head"):
        _model(**{"grid.policy_lead": True})
    model = _model(**{"grid.scan_head": True, "grid.policy_lead": True})
    batch = _batch(model)
    total, terms = model.loss(batch)
    terms["action"].backward()
    assert model.scan_head.net[0].weight.grad.abs().sum() > 0
    assert model.policy.mlp[0].weight.shape[1] == _model(**{"grid.scan_head": True}).policy.mlp[0].weight.shape[1] + 9
    with torch.no_grad():
        r = model.observe(model.encode(batch), batch["applied_action"], sample=False)
        s, h = r.states[:, -1], r.histories[:, -1]
        a = model.policy_action(s, h, r.speeds[:, -1], r.routes[:, -1])
        model.scan_head.net[-1].bias[0] += 20.0  # every cell returns: a car right ahead in every lane
        assert not torch.allclose(model.policy_action(s, h, r.speeds[:, -1], r.routes[:, -1]), a)
        model.scan_head.net[-1].bias[0] -= 20.0
        assert model.imagine(r.final, 2).actions.shape == (2, 2, 2)
    opt = torch.optim.Adam(model.parameters())
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    save_checkpoint(tmp_path / "run", model, opt, sched, 1, {}, {}, sensors=SENSOR_PRESETS["tiny"].to_dict())
    loaded, _ = load_model(tmp_path / "run")
    assert loaded.cfg.grid.policy_lead
    with torch.no_grad():
        assert torch.allclose(loaded.policy_action(s, h, r.speeds[:, -1], r.routes[:, -1]), a, atol=1e-6)


def test_the_policy_stage_can_give_a_trained_model_a_lead_reading_policy(grid_checkpoint, tiny_dataset, tmp_path):
    """The stage trains only the policy, so the policy's architecture may change there: every other
    weight is the joint run's, the new config is saved, and what is not the policy stays refused."""
    from safetensors.torch import load_file
    from wmgen.errors import WmgenError
    from wmgen.model.pretrained import load_world_model
    from wmgen.training.config import TrainConfig
    from wmgen.training.loop import train

    def stage(out, **kw):
        return TrainConfig(data=str(tiny_dataset), out=str(tmp_path / out), stage="policy", init=str(grid_checkpoint),
                           steps=2, batch_size=1, window=4, progress=False, **kw)

    train(stage("lead", model_overrides={"grid.policy_lead": True, "loss.brake_weight": 4.0}))
    model, _ = load_world_model(tmp_path / "lead")
    assert model.cfg.grid.policy_lead and model.cfg.loss.brake_weight == 4.0
    before = load_file(str(grid_checkpoint / "step_000002" / "model.safetensors"))
    after = load_file(str(tmp_path / "lead" / "step_000002" / "model.safetensors"))
    assert {k for k in after if not k.startswith("policy.")} == {k for k in before if not k.startswith("policy.")}
    assert all(torch.equal(before[k], after[k]) for k in after if not k.startswith("policy."))
    with pytest.raises(WmgenError, match="drop --keep-policy"):
        train(stage("kept", model_overrides={"grid.policy_lead": True}, fresh_policy=False))
    with pytest.raises(WmgenError, match="grid.cell_m.*keeps"):
        train(stage("cells", model_overrides={"grid.cell_m": 4.0}))
    assert not (tmp_path / "kept").exists() and not (tmp_path / "cells").exists()
