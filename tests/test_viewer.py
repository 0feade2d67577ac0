"""The viewer's app without a browser: imagination under commands, timeline, export, CLI errors."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from wmgen.viewer import frames as fr
from wmgen.viewer.app import Command, ViewerSession

from wmgen.cli import main
from wmgen.errors import WmgenError


@pytest.fixture(scope="module")
def model_meta(tiny_checkpoint):
    from wmgen.training.checkpoint import load_model

    return load_model(tiny_checkpoint)


@pytest.fixture
def session(model_meta, tiny_dataset):
    model, meta = model_meta
    s = ViewerSession(model, {"stylegan": model.decoder}, meta["sensors"], warmup=4)
    s.start_recorded(tiny_dataset, 0)
    return s


def test_warm_up_is_real_frames_with_kl(session):
    st = session.state
    assert len(st.steps) == 4 and st.cursor == 3
    assert all(r.kind == "real" for r in st.steps)
    assert all(np.isfinite(r.kl) and r.kl >= 0 for r in st.steps)
    real_rgb, _ = session.real()
    np.testing.assert_array_equal(real_rgb, st.episode.rgb[3])
    f = session.frame()
    assert f["decoded_rgb"].dtype == np.uint8 and f["decoded_rgb"].shape == f["real_rgb"].shape
    assert f["decoded_bev"].shape == f["real_bev"].shape


def test_left_and_right_steering_imagine_different_futures(session):
    left = session.step(Command("manual", 30.0, 0.0))
    left_rgb, _ = session.decoded()
    session.reset()
    right = session.step(Command("manual", -30.0, 0.0))
    right_rgb, _ = session.decoded()
    assert left.t == right.t == 4 and left.kind == "imagined"
    assert not torch.allclose(left.state, right.state)
    assert np.any(left_rgb != right_rgb)
    # the ego path: left turns to +y (left), right to -y
    origin = session.state.steps[3].pose
    ly = fr.to_ego_frame(left.pose[None], origin)[0, 1]
    ry = fr.to_ego_frame(right.pose[None], origin)[0, 1]
    assert ly > 0.05 > -0.05 > ry


def test_policy_step_applies_the_policys_action(session):
    before = session.current
    session.step(Command("policy"))
    np.testing.assert_allclose(before.applied, np.clip(before.policy_action, -1, 1), atol=1e-6)


def test_push_then_policy(session):
    session.queue_push(30.0, push_steps=3, recovery_steps=2)
    assert session.run_pending() == 5
    steps = session.state.steps
    pushed = [r.applied for r in steps[3:6]]
    assert all(abs(a[0] - 30 / 45) < 1e-6 for a in pushed)
    for r in steps[6:8]:
        np.testing.assert_allclose(r.applied, r.policy_action, atol=1e-6)
    assert steps[-1].applied is None and len(steps) == 9


def test_scrub_branch_keeps_history_and_restores(session):
    for _ in range(5):
        session.step()
    old = [r.state.clone() for r in session.state.steps]
    assert session.scrub(6).t == 6
    new = session.step(Command("manual", 45.0, -1.0))
    st = session.state
    assert len(st.steps) == 8 and new.t == 7 and st.cursor == 7
    for a, r in zip(old[:7], st.steps[:7]):
        assert torch.equal(a, r.state)
    assert len(st.branches) == 1 and len(st.branches[0]) == 9
    assert not torch.allclose(old[7], new.state)
    session.restore_branch()
    assert len(st.steps) == 9 and torch.equal(st.steps[7].state, old[7])


def test_reset_and_past_the_recording(session):
    ep_frames = session.state.episode.frames
    for _ in range(ep_frames - 4 + 1):
        session.step()
    last = session.current
    assert last.t == ep_frames  # one step past the last real frame
    assert np.isnan(last.kl) and session.real() == (None, None)
    assert session.frame()["real_rgb"] is None
    session.reset()
    assert len(session.state.steps) == 4 and session.current.t == 3


def test_fresh_episode(model_meta):
    model, meta = model_meta
    s = ViewerSession(model, {"stylegan": model.decoder}, meta["sensors"], warmup=3)
    s.start_fresh("highway", seed=5, steps=6)
    assert s.state.episode.source.startswith("fresh:highway") and s.state.episode.frames >= 3
    s.step()
    assert s.current.kind == "imagined"


def test_export_video_and_rrd(session, tmp_path, monkeypatch):
    import cv2

    for _ in range(3):
        session.step()
    n = len(session.state.steps)
    for suffix in (".webm", ".mp4"):
        path = session.export_video(tmp_path / f"out{suffix}")
        cap = cv2.VideoCapture(str(path))
        count = 0
        while cap.read()[0]:
            count += 1
        cap.release()
        assert count == n, suffix
    rrd = session.export_rrd(tmp_path / "out.rrd")
    assert rrd.read_bytes()[:4] == b"RRF2"
    assert not list(tmp_path.glob(".*tmp*"))  # written atomically: no temp file left
    rerun = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    if Path(rerun).is_file():
        env = {**os.environ, "HOME": str(tmp_path / "home"), "RERUN_ANALYTICS": "0"}
        out = subprocess.run(
            [rerun, "rrd", "verify", str(rrd)],
            capture_output=True,
            text=True,
            check=False,
            timeout=60,
            env=env,
        )
        assert out.returncode == 0, out.stderr


def test_bad_inputs(session, model_meta, tiny_dataset, tmp_path):
    model, meta = model_meta
    with pytest.raises(ValueError, match="outside the timeline"):
        session.scrub(99)
    with pytest.raises(ValueError, match="45"):
        Command("manual", 90.0)
    with pytest.raises(ValueError, match="unknown decoder"):
        session.set_decoder("nope")
    with pytest.raises(WmgenError, match="warm-up"):
        session.scrub(1)
        session.branch()
    with pytest.raises(WmgenError, match="out of range"):
        session.start_recorded(tiny_dataset, 99)
    with pytest.raises(FileNotFoundError):
        session.start_recorded(tmp_path / "missing", 0)
    with pytest.raises(WmgenError, match="webm"):
        session.export_video(tmp_path / "x.gif")
    fresh = ViewerSession(model, {"stylegan": model.decoder}, meta["sensors"])
    with pytest.raises(WmgenError, match="start"):
        fresh.step()
    bc = type("BC", (), {"cfg": type("C", (), {"mode": "bc"})()})()
    with pytest.raises(WmgenError, match="behaviour-cloning"):
        ViewerSession(bc, {"stylegan": model.decoder})


def test_bicycle_model():
    pose, v = fr.bicycle_step(np.zeros(3), 10.0, np.array([0.0, 0.0]))
    np.testing.assert_allclose(pose, [1.0, 0.0, 0.0])
    assert v == 10.0
    pose, v = fr.bicycle_step(np.zeros(3), 10.0, np.array([0.5, 1.0]))
    assert pose[1] > 0 and pose[2] > 0 and v == pytest.approx(10.5)
    _, v = fr.bicycle_step(np.zeros(3), 0.1, np.array([0.0, -1.0]))
    assert v == 0.0  # no reversing


def test_cli_view_errors(tiny_checkpoint, tmp_path, capsys):
    assert main(["view", "--checkpoint", str(tmp_path / "none")]) == 2
    assert "not a wmgen checkpoint" in capsys.readouterr().err
    assert main(["view", "--checkpoint", str(tiny_checkpoint), "--decoder", "nope"]) == 2
    assert "unknown decoder" in capsys.readouterr().err
    assert main(["view", "--checkpoint", str(tiny_checkpoint), "--decoder", "diffusion"]) == 2
    assert "--decoder-checkpoint" in capsys.readouterr().err
    assert (
        main(["view", "--checkpoint", str(tiny_checkpoint), "--data", str(tmp_path / "nodata")])
        == 2
    )
    assert "does not exist" in capsys.readouterr().err
    assert main(["view", "--checkpoint", str(tiny_checkpoint), "--max-clients", "0"]) == 2
    assert "--max-clients must be >= 1" in capsys.readouterr().err
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        assert main(["view", "--checkpoint", str(tiny_checkpoint), "--port", str(port)]) == 2
    err = capsys.readouterr().err
    assert f"port {port}" in err and "--port" in err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_cli_view_stops_on_signal(tiny_checkpoint, tmp_path, sig):
    """`wmgen view` serves, prints its URL, and exits 0 on SIGTERM / Ctrl-C (viser alone ignores
    SIGTERM)."""
    port = _free_port()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HOME": str(tmp_path)}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "wmgen.cli",
            "view",
            "--checkpoint",
            str(tiny_checkpoint),
            "--port",
            str(port),
            "--export-dir",
            str(tmp_path / "exports"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    try:
        deadline, lines = time.time() + 60, []
        while time.time() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if f"http://127.0.0.1:{port}" in line and "open" in line:
                break
            assert line or proc.poll() is None, "".join(lines)
        else:
            pytest.fail("no URL printed:\n" + "".join(lines))
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass  # it is really listening
        proc.send_signal(sig)
        assert proc.wait(timeout=20) == 0
        assert "stopped" in proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_switching_decoders_changes_frames(model_meta, tiny_dataset):
    """A second decoder in the dropdown renders the same latents differently (cached apart)."""
    from wmgen.decoders.registry import build_decoder

    model, meta = model_meta
    torch.manual_seed(1)
    other = build_decoder("stylegan", model.decoder.spec, model.cfg.decoder_config).eval()
    s = ViewerSession(model, {"stylegan": model.decoder, "other": other}, meta["sensors"])
    s.start_recorded(tiny_dataset, 1)
    s.step()
    a, _ = s.decoded()
    s.set_decoder("other")
    b, _ = s.decoded()
    s.set_decoder("stylegan")
    assert np.array_equal(s.decoded()[0], a) and not np.array_equal(a, b)
    with pytest.raises(ValueError, match="steps"):
        s.set_decoder("other", steps=0)


@pytest.fixture
def fresh(model_meta):
    model, meta = model_meta
    s = ViewerSession(model, {"stylegan": model.decoder}, meta["sensors"], warmup=3)
    s.start_fresh("highway", seed=3, steps=12)
    assert s.state.episode.frames == 12  # the expert neither crashed nor left the road
    return s


def _expert(ep, t: int) -> Command:
    """A manual command that applies exactly the action the drive applied at frame t."""
    a = ep.applied_action[t]
    return Command("manual", float(a[0]) * 45.0, float(a[1]))


def test_truth_under_the_expert_actions_is_the_drive(fresh):
    ep = fresh.state.episode
    for i in range(3):  # warm-up steps: the drive's own frames
        np.testing.assert_array_equal(fresh.truth(i).rgb, ep.rgb[i])
    for t in range(2, ep.frames - 1):
        rec = fresh.step(_expert(ep, t))
        np.testing.assert_array_equal(fresh.state.steps[-2].applied, ep.applied_action[t])
        sim = fresh.truth()
        assert rec.t == t + 1
        np.testing.assert_array_equal(sim.rgb, ep.rgb[t + 1])
        np.testing.assert_array_equal(sim.bev, ep.bev[t + 1])
        np.testing.assert_array_equal(sim.route, ep.route[t + 1])
        assert not sim.crashed and sim.on_road
    assert fresh.state.truth.replays == 1  # one fork, stepped along with the imagination
    f = fresh.frame(truth=True)
    assert f["truth_rgb"].shape == f["decoded_rgb"].shape
    assert f["truth_bev"].shape == f["decoded_bev"].shape
    agreement = fresh.truth_agreement()
    assert 0.0 <= agreement.miou <= 1.0


def test_truth_follows_a_new_branch(fresh):
    ep = fresh.state.episode
    fresh.state.truth.checkpoint_every = 2  # replays below start from kept forks too
    for t in range(2, 7):
        fresh.step(_expert(ep, t))
        fresh.truth()
    kept = fresh.truth(5).rgb
    fresh.scrub(4)  # t = 4: two imagined steps from the last real step (t = 2)
    rec = fresh.step(Command("manual", 45.0, -1.0))
    assert rec.t == 5 and len(fresh.state.branches) == 1
    np.testing.assert_array_equal(fresh.truth(4).rgb, ep.rgb[4])  # before the branch: unchanged
    swerved = fresh.truth()
    assert not np.array_equal(swerved.rgb, ep.rgb[5]) and not np.array_equal(swerved.bev, ep.bev[5])
    # the same as a fork of its own from the last real frame under the same actions
    forks = fresh.state.truth.forks
    world, rng = forks.fork(2)
    for k in range(2, 5):
        world.step(fresh.state.steps[k].applied)
        obs = fresh.state.truth.suite.render(world.scene_state(), ep.appearance, rng)
    np.testing.assert_array_equal(swerved.rgb, obs["rgb"])
    np.testing.assert_array_equal(swerved.bev, obs["bev"])
    fresh.step(Command("policy"))
    fresh.truth()
    # the old future again: its truth is the drive's own frames
    fresh.restore_branch()
    fresh.state.truth.cache.clear()  # make it replay rather than read the cache
    replays, simulated = fresh.state.truth.replays, fresh.state.truth.simulated
    np.testing.assert_array_equal(fresh.truth().rgb, ep.rgb[7])  # from the fork kept at t = 6
    np.testing.assert_array_equal(fresh.truth(5).rgb, kept)  # from the fork kept at t = 4
    assert fresh.state.truth.replays == replays + 2
    assert fresh.state.truth.simulated == simulated + 2  # one step each, not five
    fresh.reset()
    fresh.step(_expert(ep, 2))
    np.testing.assert_array_equal(fresh.truth().bev, ep.bev[3])


def test_recorded_episode_has_no_truth(session):
    assert not session.has_truth
    with pytest.raises(WmgenError, match="recorded episode has no simulator"):
        session.truth()
    session.step()
    f = session.frame(truth=True)
    assert f["truth_rgb"] is None and f["truth_bev"] is None


def test_truth_readout():
    from wmgen.viewer.truth import TruthFrame, bev_agreement, readout

    road = np.ones((8, 8), np.uint8)
    same = bev_agreement(road, road)
    assert same.miou == 1.0 and same.vehicle_iou is None
    car = road.copy()
    car[2:4, 2:4] = 3  # a vehicle only in the decoded raster
    other = bev_agreement(car, road)
    assert other.vehicle_iou == 0.0 and other.miou == pytest.approx((60 / 64 + 0.0) / 2)
    frame = TruthFrame(np.zeros((1, 4, 4, 3), np.uint8), road, road * 0, crashed=True, on_road=True)
    assert "no vehicle" in readout(same, frame) and "CRASH" in readout(same, frame)
    assert "vehicle IoU 0.00" in readout(other, frame)
