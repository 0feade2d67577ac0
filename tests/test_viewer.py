"""The viewer's app without a browser: imagination under commands, timeline, export, CLI errors."""

from __future__ import annotations

import math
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


# ----------------------------------------------------------------------------- decoder menu


@pytest.fixture(scope="module")
def decoder_folders(model_meta, tmp_path_factory):
    """(world-model folder, a decoder folder beside it trained for it = shipped, one elsewhere
    = given): random StyleGAN decoders, so that each draws differently."""
    from wmgen.decoders.registry import build_decoder

    model, meta = model_meta
    root = tmp_path_factory.mktemp("menu")
    wm = model.save_pretrained(root / "wm", sensors=meta["sensors"])

    def folder(seed: int, path: Path) -> Path:
        torch.manual_seed(seed)
        dec = build_decoder("stylegan", model.decoder.spec, model.cfg.decoder_config).eval()
        return dec.save_pretrained(path, world_model=wm)

    return (
        wm,
        folder(1, root / "wm-stylegan"),
        folder(2, tmp_path_factory.mktemp("given") / "my-dec"),
    )


def test_decoder_menu_lists_joint_shipped_and_given(decoder_folders):
    from wmgen.viewer.decoder_menu import JOINT_LABEL
    from wmgen.viewer.server import ViewConfig, ViewerServer

    wm, shipped, given = decoder_folders
    app = ViewerServer(ViewConfig(checkpoint=str(wm), decoder_checkpoints=(str(given),), port=0))
    labels = [c.label for c in app.menu]
    assert len(labels) == 3 and labels[2] == JOINT_LABEL
    assert labels[0] == f"stylegan · {given.resolve()}"  # labelled by name and folder
    assert labels[1] == f"stylegan · {shipped.resolve()}"
    assert app.default_decoder == labels[0]  # the given one is shown first
    assert [c.title for c in app.menu] == ["stylegan my-dec", "wm-stylegan", "joint"]
    assert app.decoders[JOINT_LABEL] is app.model.decoder
    # no folder given: the shipped one first; --decoder joint: the joint one
    assert ViewerServer(ViewConfig(checkpoint=str(wm), port=0)).default_decoder == labels[1]
    joint = ViewerServer(ViewConfig(checkpoint=str(wm), decoder="joint", port=0))
    assert joint.default_decoder == JOINT_LABEL
    alone = ViewerServer(ViewConfig(checkpoint=str(wm), shipped_decoders=False, port=0))
    assert [c.label for c in alone.menu] == [JOINT_LABEL] == [alone.default_decoder]
    # a folder given twice (or given and shipped) is listed once
    twice = ViewerServer(
        ViewConfig(checkpoint=str(wm), decoder_checkpoints=(str(shipped), str(shipped)), port=0)
    )
    assert [c.label for c in twice.menu] == labels[1:]


def test_cli_decoder_checkpoint_repeats_and_adds(decoder_folders, monkeypatch):
    from wmgen.viewer import server

    wm, shipped, given = decoder_folders
    seen = []

    class Stop(Exception):
        pass

    def capture(cfg):
        seen.append(cfg)
        raise Stop

    monkeypatch.setattr(server, "ViewerServer", capture)
    with pytest.raises(Stop):
        main(
            [
                "view",
                "--checkpoint",
                str(wm),
                "--decoder-checkpoint",
                str(given),
                "--decoder-checkpoint",
                str(shipped),
            ]
        )
    assert seen[0].decoder_checkpoints == (str(given), str(shipped))
    assert seen[0].decoder is None and seen[0].shipped_decoders


def test_two_decoders_on_one_timeline(model_meta, decoder_folders, tiny_dataset):
    """A/B: the same step through two decoders, each timed; asking for B leaves A chosen."""
    from wmgen.decoders.base import Decoder

    model, meta = model_meta
    other = Decoder.from_pretrained(decoder_folders[2])
    s = ViewerSession(model, {"A": model.decoder, "B": other}, meta["sensors"], titles={"B": "b"})
    s.start_recorded(tiny_dataset, 0)
    s.step()
    a, b = s.frame(decoder="A"), s.frame(decoder="B")
    assert s.state.decoder == "A" and not np.array_equal(a["decoded_rgb"], b["decoded_rgb"])
    assert np.array_equal(a["real_rgb"], b["real_rgb"])
    assert s.ms_per_frame("A") > 0 and s.ms_per_frame("B") > 0
    assert s.titles == {"A": "A", "B": "b"}
    with pytest.raises(ValueError, match="unknown decoder"):
        s.decoded(decoder="C")


def test_tile_titles_are_never_cut():
    import cv2
    from wmgen.viewer.frames import TITLE_SCALE, tile_row, wrap_title

    title = "stylegan · checkpoints/a-rather-long-decoder-folder-name/step_000123"
    lines = wrap_title(title, 160)
    assert len(lines) > 1 and "".join(lines).replace(" ", "") == title.replace("·", "-").replace(
        " ", ""
    )
    for line in lines:
        assert cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, TITLE_SCALE, 1)[0][0] <= 160 - 8
    img = np.zeros((32, 32, 3), np.uint8)
    row = tile_row(
        img, [(img, ["decoded camera", title, "12 ms/frame"]), (img, "joint")], 160, "camera"
    )
    assert row.shape[1] == 3 * 160 + 2 * 4 and row.shape[0] > 160 + 3 * 16


# ----------------------------------------------------------------------------- status, dream-meter


def test_status_names_asked_applied_and_policy(session):
    from wmgen.viewer.server import _deg, status_text

    session.step(Command("manual", 15.0, 0.0, label="◀ left"))
    text = status_text(session, playing=False)
    assert "step 3 → 4: **asked** ◀ left (steering +15°, accel +0.00)" in text
    assert "**applied** steering +15°, accel +0.00" in text
    prev = session.state.steps[3].policy_action
    assert f"**policy would** steering {_deg(prev[0])}, accel {prev[1]:+.2f}" in text
    assert _deg(-0.004) == "0°" and _deg(1 / 3) == "+15°" and _deg(-1 / 3) == "-15°"
    session.scrub(2)  # a warm-up step: the drive's own action led into it
    assert "**asked** — (warm-up: the recorded drive)" in status_text(session, playing=False)


def test_observe_follows_the_recording_and_the_meter_reads_kl_then_prior_std(session):
    from wmgen.viewer.server import dream_meter

    st, ep = session.state, session.state.episode
    session.step()  # imagine one step, then observe from there
    for _ in range(3):
        before = session.current
        rec = session.step(Command("observe"))
        assert (rec.kind, rec.source) == ("observed", "observe")
        np.testing.assert_array_equal(before.applied, ep.applied_action[before.t])
        np.testing.assert_allclose(rec.pose, ep.ego_pose[rec.t])
        assert rec.speed == pytest.approx(float(ep.speed[rec.t])) and np.isfinite(rec.kl)
    text, value, colour = dream_meter(rec, "observe", ep.frames)
    assert "KL(q‖p)" in text and "per state dim" in text and "mode **observe**" in text
    assert 0.0 <= value <= 100.0 and colour in ("green", "yellow", "red")
    while session.can_observe():
        session.step(Command("observe"))
    assert session.current.t == ep.frames - 1
    with pytest.raises(WmgenError, match="nothing to observe"):
        session.step(Command("observe"))
    past = session.step()  # imagined past the recording: no KL, the prior's spread instead
    text, value, _ = dream_meter(past, "imagine", ep.frames)
    assert (
        np.isnan(past.kl)
        and "prior std" in text
        and value == pytest.approx(100 * min(1.0, past.prior_std))
    )
    assert [r.kind for r in st.steps].count("observed") == ep.frames - 5


# ----------------------------------------------------------------------------- 3D scene, exports


class _Handle:
    """A scene node handle that records which of its properties were set."""

    def __init__(self) -> None:
        object.__setattr__(self, "sets", [])
        object.__setattr__(self, "values", {})

    def __setattr__(self, name, value) -> None:
        self.sets.append(name)
        self.values[name] = value


class _Scene:
    """A viser scene stand-in: every add_* records its node's name and returns a _Handle."""

    def __init__(self) -> None:
        self.added: list[str] = []
        self.handles: dict[str, _Handle] = {}

    def __getattr__(self, attr):
        if not attr.startswith("add_"):
            raise AttributeError(attr)

        def add(name, *args, **kwargs):
            self.added.append(name)
            self.handles[name] = _Handle()
            return self.handles[name]

        return add


def test_scene_sends_only_what_changed(session):
    from wmgen.viewer.server import SceneView, _bev_config

    scene = _Scene()
    view = SceneView(scene, _bev_config(session.sensors, session.state.episode.bev.shape[1]))
    assert scene.added == ["/grid", "/ego", "/world"]
    bev = session.frame()["decoded_bev"]
    view.update(session, bev)
    assert scene.added[3:] == ["/bev", "/world/recorded", "/world/imagined"]
    h = scene.handles
    for name in h:
        h[name].sets.clear()
    session.scrub(1)  # a scrub: the texture and one transform, the paths stay
    view.update(session, bev)
    assert len(scene.added) == 6 and h["/world/imagined"].sets == [] == h["/world/recorded"].sets
    assert h["/bev"].sets == ["image"] and h["/world"].sets == ["wxyz", "position"]
    session.scrub(3)
    session.step()  # a new step: the timeline's path too
    view.update(session, bev)
    assert h["/world/imagined"].sets == ["points"] and h["/world/recorded"].sets == []
    view.show(False)
    assert all(h[n].sets[-1] == "visible" for n in ("/grid", "/ego", "/world", "/bev"))
    # the world node's transform puts the cursor's pose at the origin, heading along +x
    x, y, yaw = session.current.pose
    w, _, _, z = h["/world"].values["wxyz"]
    angle = 2 * math.atan2(z, w)  # a rotation about z
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    t = np.asarray(h["/world"].values["position"])[:2]
    ahead = np.array([x + 2 * math.cos(yaw), y + 2 * math.sin(yaw)])  # 2 m ahead of the ego
    np.testing.assert_allclose(rot @ [x, y] + t, [0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(rot @ ahead + t, [2.0, 0.0], atol=1e-6)


def test_exports_default_to_a_folder_git_ignores(session, tmp_path, monkeypatch):
    from wmgen.viewer.export import export_timeline
    from wmgen.viewer.server import ViewConfig

    default = ViewConfig().export_dir
    assert Path(default).parts[0] == "out"
    repo = Path(__file__).resolve().parents[1]
    if shutil.which("git") and (repo / ".git").exists():
        ignored = subprocess.run(
            ["git", "check-ignore", "-q", f"{default}/x.webm"], cwd=repo, check=False
        )
        assert ignored.returncode == 0, f"{default} is not covered by .gitignore"
    monkeypatch.chdir(tmp_path)
    path = export_timeline(session, default, ".webm")
    assert path.parent == (tmp_path / default).resolve() and path.stat().st_size > 0
