"""Episode bundles: a viewer export writes one, ``wmgen decode --bundle`` renders the export's frames
again bit for bit, ``wmgen report --bundle`` shows the action log, and a bundle that does not fit
(another world model, a damaged field) is refused with the file and the field named."""

from __future__ import annotations

import copy
import json
import math
import re

import numpy as np
import pytest
from wmgen.viewer import export
from wmgen.viewer.app import Command, ViewerSession

from wmgen.cli import main
from wmgen.studio.bundle import (
    BundleError,
    EpisodeBundle,
    bundle_from_viewer,
    load_for_replay,
    replay,
)


@pytest.fixture(scope="module")
def model_meta(tiny_checkpoint):
    from wmgen.model.pretrained import load_world_model

    return load_world_model(tiny_checkpoint)


def _timeline(s: ViewerSession) -> None:
    """Two policy steps, a push (2 steps) with one recovery step, then a manual step from step 6:
    the pushed future is kept as a branch."""
    s.step()
    s.step()
    s.queue_push(30.0, push_steps=2, recovery_steps=1)
    s.run_pending()
    s.scrub(6)
    s.step(Command("manual", -20.0, 0.3))
    s.step()


@pytest.fixture(scope="module")
def exported(model_meta, tiny_dataset, tiny_checkpoint, tmp_path_factory):
    """A recorded episode's timeline exported as .webm with its bundle: (viewer, video, bundle path)."""
    model, meta = model_meta
    s = ViewerSession(model, {"joint": model.decoder}, meta["sensors"], warmup=4)
    s.start_recorded(tiny_dataset, 0)
    _timeline(s)
    root = tmp_path_factory.mktemp("exports")
    video = export.export_timeline(s, root, ".webm", {"checkpoint": str(tiny_checkpoint)})
    return s, video, export.bundle_path(video)


def _run(capsys, *argv) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _edited(path, tmp_path, edit) -> str:
    raw = json.loads(path.read_text())
    edit(raw)
    out = tmp_path / "edited.bundle.json"
    out.write_text(json.dumps(raw))
    return str(out)


def test_export_writes_the_bundle_beside_the_video(exported, tiny_checkpoint):
    s, video, path = exported
    assert path.name == video.name + ".bundle.json" and path.is_file()
    assert not list(path.parent.glob(".*"))  # no temporary file left
    b = EpisodeBundle.load(path)
    assert b.checkpoint.path == str((tiny_checkpoint / "step_000002").resolve())
    assert len(b.checkpoint.sha256) == 64
    assert (b.decoder.label, b.decoder.joint, b.decoder.folder) == ("joint", True, None)
    assert (b.episode.kind, b.episode.drive, b.episode.frames) == ("recorded", 0, s.state.episode.frames)
    assert b.warmup == 4 and len(b.steps) == len(s.state.steps) == 9 and b.cursor == 8
    assert [e.source for e in b.steps] == ["posterior"] * 4 + ["policy", "policy", "push", "manual", "policy"]
    assert [e.kind for e in b.steps] == ["real"] * 4 + ["imagined"] * 5
    # the action applied at step 5 is the push (30° = 30/45), at step 6 the manual -20°, 0.3
    assert b.steps[5].applied_action[0] == pytest.approx(30 / 45) and b.steps[8].applied_action is None
    assert b.steps[6].applied_action == pytest.approx((-20 / 45, 0.3))
    for e, r in zip(b.steps, s.state.steps):
        assert e.applied_action == (None if r.applied is None else tuple(float(x) for x in r.applied))
        assert e.policy_action == tuple(float(x) for x in r.policy_action) and e.frame
    # the branch: the pushed future from step 6 on (the push, then the recovery step)
    (br,) = b.branches
    assert br.at == 6 and [e.source for e in br.steps] == ["push", "push", "policy"]
    assert br.steps[0].applied_action[0] == pytest.approx(30 / 45)
    assert EpisodeBundle.from_json(b.to_json(), "x") == b  # written and read back: every field kept


def test_decode_bundle_reproduces_the_exported_frames(exported, tmp_path, capsys):
    s, _, path = exported
    out = tmp_path / "dec"
    rc, stdout, err = _run(capsys, "decode", "--bundle", path, "--out", out, "--json")
    assert rc == 0, err
    summary = json.loads(stdout)
    assert summary == json.loads((out / "summary.json").read_text())
    assert summary["decoder"] == "joint" and summary["decoder_choice"]["folder"] is None
    (row,) = summary["episodes"]
    rep = row["replay"]
    assert row["name"] == "drive_0000" and rep["steps"] == 9 and rep["branches"] == 1
    assert rep["frames_compared"] == rep["frames_matched"] == 9 and rep["frames_differ"] == []
    frames = np.load(rep["files"]["npz"])
    for i in range(len(s.state.steps)):  # bit for bit the export's frames
        rgb, bev = s.decoded(i)
        np.testing.assert_array_equal(frames["rgb"][i], rgb)
        np.testing.assert_array_equal(frames["bev"][i], bev)
    assert frames["imagined"].tolist() == [False] * 4 + [True] * 5
    from wmgen.studio.render import read_video

    assert read_video(rep["files"]["webm"]).shape[0] == 9
    trace = json.loads((out / "drive_0000" / "trace.json").read_text())
    assert [x["source"] for x in trace["steps"]][-5:] == ["policy", "policy", "push", "manual", "policy"]
    assert trace["branches"] == [{"at": 6, "steps": 2}]
    # the default output says which decoder rendered and that the frames match
    rc, stdout, err = _run(capsys, "decode", "--bundle", path, "--out", out, "--overwrite")
    assert rc == 0, err
    assert stdout.startswith("decoder: joint") and "9 of 9 equal the export's" in stdout


def test_report_bundle_shows_the_replay_and_the_action_log(exported, tmp_path, capsys):
    s, _, path = exported
    out = tmp_path / "r.html"
    rc, stdout, err = _run(capsys, "report", "--bundle", path, "--out", out, "--quiet")
    assert rc == 0, err
    assert "decoder: joint" in stdout
    report = json.loads(out.with_suffix(".json").read_text())
    assert list(report["sections"]) == ["replay", "provenance"] and report["bundle"] == str(path)
    sec = report["sections"]["replay"]
    assert sec["frames_compared"] == sec["frames_matched"] == 9 and not sec["flags"]
    assert [r["source"] for r in sec["log"]] == ["posterior"] * 4 + ["policy", "policy", "push", "manual", "policy"]
    # each row: the action that led into the step (the push into step 6, the manual step into 7)
    assert sec["log"][6]["steer_deg"] == pytest.approx(30.0) and sec["log"][0]["steer_deg"] is None
    assert sec["log"][7]["steer_deg"] == pytest.approx(-20.0) and sec["log"][7]["accel"] == pytest.approx(0.3)
    assert sec["branches"] == [{"at": 6, "steps": 2, "sources": ["policy", "push"]}]
    assert report["summary"]["headline"]["replay_frames_matched"] == 9
    assert report["drives"][0]["source"] == s.state.episode.source
    html = out.read_text()
    assert "<h3>Action log</h3>" in html and "Branch points" in html and "data:video/webm;base64," in html
    assert not (tmp_path / "r.eval.json").exists()  # no closed-loop run in this mode
    # every number of the action log is the report.json value at its data-key
    for key, text in re.findall(r'data-key="(sections\.replay\.log\.\d+\.\w+)"[^>]*>([^<]*)<', html):
        value = report
        for part in key.split("."):
            value = value[int(part)] if isinstance(value, list) else value[part]
        if value is None:
            assert text == "–"
        elif isinstance(value, bool):
            assert text == ("yes" if value else "no")
        else:
            digits = len(text.split(".")[1]) if "." in text else 0
            assert math.isclose(float(text), value, abs_tol=0.5 * 10**-digits + 1e-9), key


def test_a_bundle_of_another_world_model_is_refused(exported, model_meta, tmp_path, capsys):
    import torch

    _, _, path = exported
    model, meta = model_meta
    other = copy.deepcopy(model)
    with torch.no_grad():
        next(other.parameters()).add_(0.01)
    other.save_pretrained(tmp_path / "other", sensors=meta["sensors"])
    rc, _, err = _run(capsys, "decode", "--bundle", path, "--checkpoint", tmp_path / "other", "--out", tmp_path / "o")
    assert rc == 2 and "field 'checkpoint.sha256'" in err and "pass --checkpoint" in err
    tampered = _edited(path, tmp_path, lambda b: b["checkpoint"].update(sha256="0" * 64))
    for cmd, out in (("decode", tmp_path / "o2"), ("report", tmp_path / "r.html")):
        rc, _, err = _run(capsys, cmd, "--bundle", tampered, "--out", out, "--quiet")
        assert rc == 2 and f"{tampered}: exported with the world model" in err and "000000000000" in err
    assert not (tmp_path / "r.html").exists()


@pytest.mark.parametrize("edit, field", [
    (lambda b: b["steps"][2].update(applied_action="x"), "steps[2].applied_action"),
    (lambda b: b["steps"][5].update(kind="dreamt"), "steps[5].kind"),
    (lambda b: b["steps"][1].update(source="policy"), "steps[1]"),
    (lambda b: b.pop("checkpoint"), "checkpoint"),
    (lambda b: b["episode"].pop("drive"), "episode.drive"),
    (lambda b: b["decoder"].update(joint="yes"), "decoder.joint"),
    (lambda b: b.update(warmup=0), "warmup"),
    (lambda b: b.update(cursor=99), "cursor"),
    (lambda b: b["branches"][0].update(at=-1), "branches[0].at"),
])
def test_a_malformed_bundle_names_the_file_and_field(exported, tmp_path, capsys, edit, field):
    _, _, path = exported
    bad = _edited(path, tmp_path, edit)
    with pytest.raises(BundleError, match=re.escape(f"field '{field}'")):
        EpisodeBundle.load(bad)
    rc, _, err = _run(capsys, "decode", "--bundle", bad, "--out", tmp_path / "o")
    assert rc == 2 and err.startswith(f"wmgen decode: error: {bad}: field '{field}'")


def test_unreadable_and_newer_bundles(tmp_path, exported):
    _, _, path = exported
    text = tmp_path / "t.bundle.json"
    text.write_text("{not json")
    with pytest.raises(BundleError, match=f"{text}: not a JSON bundle"):
        EpisodeBundle.load(text)
    newer = _edited(path, tmp_path, lambda b: b.update(version=99))
    with pytest.raises(BundleError, match="field 'version': 99 is newer"):
        EpisodeBundle.load(newer)
    with pytest.raises(FileNotFoundError, match="bundle file not found"):
        EpisodeBundle.load(tmp_path / "missing.json")


def test_decode_bundle_refuses_options_of_its_own_episode(exported, tmp_path, capsys):
    _, _, path = exported
    rc, _, err = _run(capsys, "decode", "--bundle", path, "--scenario", "highway", "--imagine", "policy",
                      "--out", tmp_path / "o")
    assert rc == 2 and "--bundle replays the bundle's own episode and actions; drop --scenario, --imagine" in err


def test_export_without_a_checkpoint_writes_no_bundle(exported, tmp_path):
    s, _, _ = exported
    video = export.export_timeline(s, tmp_path, ".webm")
    assert [p.name for p in tmp_path.iterdir()] == [video.name]


def test_a_fresh_drive_replays_and_an_observed_step_too(model_meta):
    """A fresh episode is driven again by the expert: the same frames, the same decoded timeline."""
    model, meta = model_meta
    s = ViewerSession(model, {"joint": model.decoder}, meta["sensors"], warmup=3)
    s.start_fresh("highway", seed=5, steps=8)
    s.step(Command("observe"))
    s.queue_push(-30.0, push_steps=1, recovery_steps=1)
    s.run_pending()
    ck = meta["path"]
    b = EpisodeBundle.from_json(bundle_from_viewer(s, ck).to_json(), "fresh")
    assert (b.episode.kind, b.episode.scenario, b.episode.seed, b.episode.steps) == ("fresh", "highway", 5, 8)
    assert [e.kind for e in b.steps[3:]] == ["observed", "imagined", "imagined"]
    m, meta2, decoder, _, compare = load_for_replay(b)
    rep = replay(b, m, decoder, meta2["sensors"])
    try:
        assert compare and rep.compared == rep.matched == len(s.state.steps) == 6
        for i in range(6):
            np.testing.assert_array_equal(rep.rgb[i], s.decoded(i)[0])
    finally:
        rep.close()
        s.close()


def test_a_shipped_decoder_is_named_by_folder_and_checked(model_meta, tiny_dataset, tmp_path, capsys):
    """A viewer rendering with a decoder folder shipped beside its world model: the bundle names the
    folder and its weights' sha256; replaying loads it, and a folder whose weights changed is refused."""
    from wmgen.decoders import Decoder

    from wmgen.fileio import file_sha256

    model, meta = model_meta
    wm = model.save_pretrained(tmp_path / "wm", sensors=meta["sensors"])
    folder = model.decoder.save_pretrained(tmp_path / "wm-stylegan", world_model=wm)
    s = ViewerSession(model, {"sg": Decoder.from_pretrained(folder, world_model=wm).eval()}, meta["sensors"], warmup=4)
    s.start_recorded(tiny_dataset, 1)
    s.step()
    video = export.export_timeline(s, tmp_path / "exports", ".mp4", {"checkpoint": str(wm)})
    path = export.bundle_path(video)
    b = EpisodeBundle.load(path)
    assert (b.decoder.label, b.decoder.name, b.decoder.joint) == ("sg", "stylegan", False)
    assert b.decoder.folder == str(folder.resolve()) and b.decoder.sha256 == file_sha256(folder / "model.safetensors")
    rc, stdout, err = _run(capsys, "decode", "--bundle", path, "--out", tmp_path / "dec")
    assert rc == 0, err
    assert f"decoder: stylegan from {folder.resolve()}" in stdout and "5 of 5 equal the export's" in stdout
    # the joint decoder asked for instead: rendered, not compared
    rc, stdout, err = _run(capsys, "decode", "--bundle", path, "--decoder", "joint", "--out", tmp_path / "dec",
                           "--overwrite")
    assert rc == 0, err
    assert "decoded frames: not compared: the decoder (joint) is not the bundle's (sg)" in stdout
    tampered = _edited(path, tmp_path, lambda d: d["decoder"].update(sha256="f" * 64))
    rc, _, err = _run(capsys, "decode", "--bundle", tampered, "--out", tmp_path / "o")
    assert rc == 2 and "field 'decoder.sha256'" in err
