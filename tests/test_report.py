"""``wmgen report`` end to end on the tiny checkpoint, the page opened in headless chromium,
plus the decoded-BEV readings (lane pose, collisions) on hand-made rasters."""

from __future__ import annotations

import base64
import json
import math
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from wmgen.cli import main
from wmgen.report import analysis

SECTIONS = ("summary", "drives", "reconstruction", "surprise", "counterfactuals", "collisions", "fidelity",
            "closed_loop", "provenance")
# the fidelity run: one drive, 4 plans (4 forks), horizons up to 1 s (10 frames after the start)
SMALL = ["--scenarios", "highway", "--seeds", "1", "--steps", "20", "--warmup", "6", "--horizon", "8",
         "--real-steps", "16", "--eval-steps", "16", "--fidelity-drives", "1", "--fidelity-horizons", "0.5,1",
         "--quiet"]
FIDELITY_CLIPS = 3


@pytest.fixture(scope="module")
def tiny_report(tiny_checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "tiny.html"
    assert main(["report", "--checkpoint", str(tiny_checkpoint), "--out", str(out), *SMALL]) == 0
    return out, json.loads(out.with_suffix(".json").read_text())


class _Collect(HTMLParser):
    """Every tag's attributes, and the text of every span carrying data-key."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict]] = []
        self.nums: list[dict] = []
        self._open: dict | None = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append((tag, a))
        if tag == "span" and "data-key" in a:
            self._open = {"key": a["data-key"], "scale": float(a["data-scale"]), "text": ""}

    def handle_data(self, data):
        if self._open is not None:
            self._open["text"] += data

    def handle_endtag(self, tag):
        if tag == "span" and self._open is not None:
            self.nums.append(self._open)
            self._open = None


def _parse(path: Path) -> _Collect:
    p = _Collect()
    p.feed(path.read_text())
    return p


def _lookup(report: dict, key: str):
    cur = report
    for part in key.split("."):
        cur = cur[int(part)] if isinstance(cur, list) else cur[part]
    return cur


def test_report_has_every_section_and_a_summary(tiny_report):
    html, report = tiny_report
    assert report["format"] == "wmgen-report-v1" and report["mode"] == "wm"
    ids = [a.get("id") for t, a in _parse(html).tags if t == "section"]
    assert ids == list(SECTIONS)  # the summary opens the page
    for sid in SECTIONS[2:]:
        sec = report["sections"][sid]
        assert sec["available"], sid
        assert sec["method"].endswith(".") and len(sec["method"]) > 40
    flags = sum(len(s["flags"]) + len(s["safety"]) for s in report["sections"].values())
    assert report["summary"]["flags"] == flags == len(report["summary"]["findings"])
    assert {d["appearance"] for d in report["drives"]} == {"clear", "night", "dense_fog"}
    assert set(report["sections"]["surprise"]["thresholds"]) == {"kl_sigma", "kl_threshold"}
    cf = report["sections"]["counterfactuals"]
    assert [r["push"] for r in cf["rows"]] == ["hold", "left", "right", "brake"]
    assert all(len(r["lateral_m"]) == 8 for r in cf["rows"])  # one reading per imagined step
    assert report["sections"]["closed_loop"]["agents"][0]["kind"] == "wm"
    assert report["sections"]["provenance"]["provenance"]["wmgen_version"]


def test_numbers_on_the_page_equal_report_json(tiny_report):
    html, report = tiny_report
    nums = _parse(html).nums
    assert len(nums) > 60
    keys = {n["key"] for n in nums}
    assert {"summary.headline.psnr_mean_db", "sections.surprise.thresholds.kl_threshold",
            "sections.reconstruction.miou_mean", "sections.counterfactuals.imagined_recovered"} <= keys
    for n in nums:
        value, text = _lookup(report, n["key"]), n["text"]
        if value is None:
            assert text == "–", n
        elif isinstance(value, bool):
            assert text == ("yes" if value else "no"), n
        else:
            shown = float(text)
            digits = len(text.split(".")[1]) if "." in text else 0
            assert math.isclose(shown, value * n["scale"], abs_tol=0.5 * 10**-digits + 1e-9), n


def test_page_is_self_contained(tiny_report):
    html, _ = tiny_report
    text = html.read_text()
    refs = [a[k] for _, a in _parse(html).tags for k in ("src", "href") if k in a]
    assert refs, "the page embeds media"
    for ref in refs:
        assert ref.startswith(("data:image/png;base64,", "data:video/webm;base64,", "#")), ref[:60]
    assert not re.search(r"https?://|<link|<script|@import|url\(", text)


def _webm_frames(uri: str, path: Path) -> tuple[int, int]:
    """(frames, width) of a WebM data URI, decoded with OpenCV."""
    import cv2

    path.write_bytes(base64.b64decode(uri.split(",", 1)[1]))
    cap = cv2.VideoCapture(str(path))
    frames, width = 0, 0
    while True:
        ok, img = cap.read()
        if not ok:
            return frames, width
        frames, width = frames + 1, img.shape[1]


def test_videos_are_webm_that_decode(tiny_report, tmp_path):
    html, _ = tiny_report
    tags = _parse(html).tags
    uris = [a["src"] for t, a in tags if t == "source"]
    assert len(uris) == 4 + FIDELITY_CLIPS  # one per push, then the worst forks (sections in page order)
    frames, width = _webm_frames(uris[1], tmp_path / "push.webm")
    assert frames == 8  # the horizon
    assert width >= 2 * 2 * 32  # two 32-px tiles (decoded camera, decoded BEV), each at least doubled
    frames, width = _webm_frames(uris[4], tmp_path / "fork.webm")
    assert frames == 11  # the last real frame and 1 s at 10 Hz
    assert width >= 4 * 2 * 32  # four 32-px tiles (two cameras, two BEVs), each at least doubled


def test_clip_elements_are_at_least_twice_the_sensor_size(tiny_report, tmp_path):
    html, _ = tiny_report
    tags = _parse(html).tags
    videos = [a for t, a in tags if t == "video"]
    uris = [a["src"] for t, a in tags if t == "source"]
    assert len(videos) == len(uris) == 4 + FIDELITY_CLIPS
    for i, (v, uri) in enumerate(zip(videos, uris)):
        native, w, h = int(v["data-native"]), int(v["width"]), int(v["height"])
        assert native == 32  # the tiny preset's camera and BEV
        assert h >= 2 * native, v  # every tile is at least doubled: the element's height is one tile
        tiles = 2 if i < 4 else 4  # camera | BEV; imagined and simulated camera | BEV
        assert w >= tiles * 2 * native, v
        assert _webm_frames(uri, tmp_path / f"{i}.webm")[1] == w  # the element shows the frames 1:1


def _section_html(html: Path, sid: str) -> str:
    m = re.search(rf'<section id="{sid}">(.*?)</section>', html.read_text(), re.DOTALL)
    assert m, sid
    return m.group(1)


def test_fidelity_section_scores_imagination_against_the_simulator(tiny_report):
    html, report = tiny_report
    sec = report["sections"]["fidelity"]
    assert sec["available"] and sec["forks"] == 4 and sec["drives"] == 1
    assert [h["label"] for h in sec["horizons"]] == ["0.5", "1"] and [h["steps"] for h in sec["horizons"]] == [5, 10]
    for h in sec["horizons"]:
        assert set(h["predictors"]) == {"model", "frozen", "ego_warp"}
        for s in h["predictors"].values():
            assert s["n"] == 4 and s["psnr_db"] > 0 and 0.0 <= s["miou"] <= 1.0
    assert [c["label"] for c in sec["collision"]] == ["0.5", "1"]
    for c in sec["collision"]:
        assert c["forks"] == 4 and set(c["predictors"]) == {"model", "frozen", "ego_warp", "truth"}
    assert [r["plan"] for r in sec["per_plan"]] == ["replay", "push-left", "push-right", "ram"]
    assert all(0 <= r["left_road"] <= r["forks"] == 1 for r in sec["per_plan"])
    assert len(sec["worst"]) == FIDELITY_CLIPS
    mious = [w["miou"]["model"] for w in sec["worst"]]
    assert mious == sorted(mious)  # the worst first
    assert sec["verdict"].startswith("At 1 s, over 4 forks,") and sec["verdict"].endswith(".")
    # report.json carries numbers only: no frames, no per-fork readings
    text = json.dumps(sec)
    assert len(text) < 20_000 and "fork_records" not in text and "rgb" not in text
    body = _section_html(html, "fidelity")
    assert "Verdict:" in body and body.count('type="video/webm"') == FIDELITY_CLIPS
    assert body.count("data:image/png;base64,") == 1  # the per-horizon curves
    assert 'data-key="sections.fidelity.horizons.1.predictors.model.vehicle_iou"' in body
    assert 'data-key="sections.fidelity.collision.1.predictors.model.recall"' in body


def test_no_fidelity_skips_the_section(tiny_checkpoint, tmp_path):
    out = tmp_path / "r.html"
    args = ["--scenarios", "highway", "--seeds", "1", "--steps", "12", "--warmup", "4", "--horizon", "4",
            "--real-steps", "8", "--no-eval", "--no-fidelity", "--quiet"]
    assert main(["report", "--checkpoint", str(tiny_checkpoint), "--out", str(out), *args]) == 0
    sec = json.loads(out.with_suffix(".json").read_text())["sections"]["fidelity"]
    assert not sec["available"] and "--no-fidelity" in sec["note"]
    assert "video" not in _section_html(out, "fidelity")


def test_an_earlier_report_is_kept_unless_overwrite(tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "r.html"
    args = ["report", "--checkpoint", str(tiny_checkpoint), "--out", str(out), "--scenarios", "highway",
            "--seeds", "1", "--steps", "12", "--warmup", "4", "--horizon", "4", "--real-steps", "8", "--no-eval",
            "--no-fidelity", "--quiet"]
    # report.json beside the page is someone else's file: refused before any work, kept as it was
    out.with_suffix(".json").write_text('{"mine": 1}')
    assert main(args) == 2
    assert "r.json: exists; pass --overwrite" in capsys.readouterr().err
    assert out.with_suffix(".json").read_text() == '{"mine": 1}' and not out.exists()
    assert main([*args, "--overwrite"]) == 0
    first = out.read_bytes()
    assert main(args) == 2 and out.read_bytes() == first  # the report itself, too
    capsys.readouterr()
    inside = ["report", "--checkpoint", str(tiny_checkpoint), "--out", str(tiny_checkpoint / "step_000002" / "x.html")]
    assert main(inside) == 2 and "checkpoint folder" in capsys.readouterr().err


def test_report_renders_with_the_first_shipped_decoder_unless_told(tiny_checkpoint, tmp_path, capsys):
    """Without --decoder the report uses the decoder folder shipped beside the world model (and says
    so on stdout, in report.json and on the page); --decoder joint asks for the jointly trained one."""
    from wmgen.model.world_model import WorldModel

    model = WorldModel.from_pretrained(tiny_checkpoint)
    wm = model.save_pretrained(tmp_path / "wm", sensors=model.sensors)
    folder = model.decoder.save_pretrained(tmp_path / "wm-stylegan", world_model=wm).resolve()
    args = ["--scenarios", "highway", "--seeds", "1", "--steps", "12", "--warmup", "4", "--horizon", "4",
            "--real-steps", "8", "--no-eval", "--no-fidelity", "--quiet"]
    out = tmp_path / "out" / "r.html"
    assert main(["report", "--checkpoint", str(wm), "--out", str(out), *args]) == 0
    assert capsys.readouterr().out.startswith(f"decoder: stylegan from {folder}; the first decoder shipped")
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["decoder"] == "stylegan" and report["decoder_choice"]["folder"] == str(folder)
    assert report["sections"]["provenance"]["decoder"]["folder"] == str(folder)
    assert f"decoder stylegan ({folder})" in out.read_text()
    assert main(["report", "--checkpoint", str(wm), "--out", str(out), *args, "--decoder", "joint", "--overwrite"]) == 0
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["decoder"] == "joint" and report["decoder_choice"]["folder"] is None
    assert "decoder: joint" in capsys.readouterr().out


def test_fidelity_options_are_checked_before_the_report_runs(tiny_checkpoint, tmp_path, capsys):
    args = ["report", "--checkpoint", str(tiny_checkpoint), "--out", str(tmp_path / "r.html")]
    assert main([*args, "--fidelity-plans", "replay,nope"]) == 2
    assert "unknown plan 'nope'" in capsys.readouterr().err
    assert main([*args, "--fidelity-horizons", "0"]) == 2
    assert "--fidelity-horizons must be seconds > 0" in capsys.readouterr().err


def test_fidelity_verdict_reads_the_numbers():
    from wmgen.report.fidelity import findings, verdict

    def row(label, model, frozen, ego):
        return {"label": label, "horizon_s": float(label), "predictors": {
            name: {"n": 40, "vehicle_iou": v, "miou": m} for name, (v, m) in
            (("model", model), ("frozen", frozen), ("ego_warp", ego))}}

    def crash(crashed, tp, fp, fn):
        return {"label": "3", "crashed": crashed, "predictors": {"model": {"tp": tp, "fp": fp, "fn": fn}}}

    rows = [row("0.5", (0.5, 0.6), (0.4, 0.6), (0.4, 0.7)), row("1", (0.3, 0.5), (0.2, 0.5), (0.2, 0.6)),
            row("3", (0.1, 0.4), (0.2, 0.4), (0.1, 0.5))]
    text = verdict(rows, [crash(0, 0, 0, 0)], 40)
    assert text.startswith("At 1 s, over 40 forks, the imagined vehicles overlap the simulator's better than")
    assert "further from the simulator's than the static-world ego-warp" in text
    assert "no fork crashed within 3 s" in text and "first look" not in text
    assert findings(rows, [crash(0, 0, 0, 0)]) == []
    worse = [row("1", (0.1, 0.7), (0.2, 0.5), (0.2, 0.6))]
    text = verdict(worse, [crash(4, 1, 2, 3)], 8)
    assert "no better than the frozen last frame" in text and "closer to" in text
    assert "of the 4 fork(s) that crashed within 3 s the model foresaw 1, with 2 false alarm(s)" in text
    assert text.endswith("(8 forks: a first look, not a measurement).")
    assert len(findings(worse, [crash(4, 1, 2, 3)])) == 3  # vehicles, missed crashes, false alarms


def test_page_opens_in_headless_chromium(tiny_report):
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright (python) is not installed")
    if not Path("/usr/bin/chromium").exists():
        pytest.skip("no chromium at /usr/bin/chromium")
    html, _ = tiny_report
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=["--no-sandbox", "--disable-gpu"])
        try:
            page = browser.new_page()
            requests = []
            page.on("request", lambda r: requests.append(r.url))
            page.goto(html.resolve().as_uri())
            page.wait_for_function("() => Array.from(document.images).every(i => i.complete)", timeout=20_000)
            for sid in SECTIONS:
                assert page.locator(f"section#{sid} h2").count() == 1, sid
            imgs = page.evaluate("() => Array.from(document.images).map(i => i.naturalWidth)")
            assert len(imgs) >= 6 and all(w > 0 for w in imgs)
            page.wait_for_function(
                "() => Array.from(document.querySelectorAll('video')).every(v => v.readyState >= 1)", timeout=20_000)
            vids = page.evaluate("""() => Array.from(document.querySelectorAll('video')).map(v => ({
                play: v.canPlayType('video/webm'), dur: v.duration, w: v.videoWidth, err: v.error && v.error.code}))""")
            assert len(vids) == 4 + FIDELITY_CLIPS
            for v in vids:
                assert v["play"] in ("maybe", "probably") and v["err"] is None and v["dur"] > 0 and v["w"] > 0
            # the fidelity section: its curves and its clips (imagined | simulated) load
            assert page.locator("section#fidelity video").count() == FIDELITY_CLIPS
            assert page.evaluate("() => document.querySelector('section#fidelity img').naturalWidth") > 0
            widths = page.evaluate(
                "() => Array.from(document.querySelectorAll('section#fidelity video')).map(v => v.videoWidth)")
            assert all(w >= 4 * 2 * 32 for w in widths), widths
            # every clip is laid out at least twice the sensor's size (data-native px) on the page
            shown = page.evaluate("""() => Array.from(document.querySelectorAll('video')).map(v => ({
                w: v.clientWidth, h: v.clientHeight, native: Number(v.dataset.native)}))""")
            assert all(v["native"] > 0 and v["h"] >= 2 * v["native"] and v["w"] >= 2 * 2 * v["native"]
                       for v in shown), shown
            assert "Verdict:" in page.inner_text("section#fidelity")
            assert all(u.startswith(("file://", "data:")) for u in requests), requests
        finally:
            browser.close()


def test_bc_checkpoint_says_there_is_no_prior(tiny_dataset, tmp_path):
    from wmgen.training.config import TrainConfig
    from wmgen.training.loop import train

    run = tmp_path / "bc"
    train(TrainConfig(data=str(tiny_dataset), out=str(run), preset="tiny", mode="bc", steps=1, batch_size=1,
                      window=4, progress=False))
    out = tmp_path / "bc.html"
    args = ["--scenarios", "highway", "--seeds", "1", "--steps", "12", "--warmup", "4", "--no-eval", "--quiet"]
    assert main(["report", "--checkpoint", str(run), "--out", str(out), *args]) == 0
    report = json.loads(out.with_suffix(".json").read_text())
    for sid in ("surprise", "counterfactuals", "collisions", "fidelity"):
        sec = report["sections"][sid]
        assert not sec["available"] and "no prior" in sec["note"]
    assert report["sections"]["reconstruction"]["available"]
    assert "no prior" in out.read_text()


def test_bad_input_is_one_clear_line(tiny_checkpoint, tmp_path, capsys):
    assert main(["report", "--checkpoint", str(tiny_checkpoint), "--out", str(tmp_path / "r.pdf")]) == 2
    assert "--out must be an .html file" in capsys.readouterr().err
    missing = tmp_path / "nope.json"
    assert main(["report", "--checkpoint", str(tiny_checkpoint), "--out", str(tmp_path / "r.html"),
                 "--results", str(missing)]) == 2
    assert f"--results {missing}: file not found" in capsys.readouterr().err
    assert main(["report", "--checkpoint", str(tmp_path), "--out", str(tmp_path / "r.html")]) == 2
    assert "not a wmgen checkpoint" in capsys.readouterr().err
    assert main(["report", "--out", str(tmp_path / "r.html")]) == 2  # no checkpoint and no bundle
    assert "give --checkpoint RUN (or --bundle FILE" in capsys.readouterr().err


# ----------------------------------------------------------------------------- decoded-BEV readings


def _lane_raster(size=64, res=0.5, ego_row=0.75, offset_m=0.0, heading_deg=0.0, markings=True, lane=1):
    """A straight 3-lane road (4 m lanes) whose lane ``lane`` (0 = left, 1 = middle, 2 = right) has
    its centre offset_m right of the ego (so the ego is offset_m left of it), turned heading_deg
    relative to the ego."""
    bev = np.zeros((size, size), np.uint8)
    r_ego, c_ego = ego_row * size, size / 2.0
    tan = math.tan(math.radians(heading_deg))
    for r in range(size):
        ahead_m = (r_ego - (r + 0.5)) * res
        centre_m = offset_m - ahead_m * tan  # that lane's centre, metres right of the ego column
        cols = (np.arange(size) + 0.5 - c_ego) * res - centre_m + 4.0 * (lane - 1)  # m right of the road centre
        bev[r][np.abs(cols) < 6.0] = analysis.ROAD
        if markings:  # on the road surface, as the renderer draws them
            for edge in (-6.0, -2.0, 2.0, 6.0):
                bev[r][(np.abs(cols - edge) < 0.5 * res + 1e-9) & (np.abs(cols) < 6.0)] = analysis.MARKING
    ego = (np.abs(np.arange(size)[None] + 0.5 - c_ego) < 1.0 / res) & \
          (np.abs(np.arange(size)[:, None] + 0.5 - r_ego) < 2.5 / res)
    bev[ego] = analysis.EGO
    return bev


@pytest.mark.parametrize("offset,heading", [(0.0, 0.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 10.0), (0.5, -8.0)])
def test_lane_pose_reads_offset_and_heading(offset, heading):
    p = analysis.lane_pose(_lane_raster(offset_m=offset, heading_deg=heading), 0.5, 0.75)
    assert p is not None and p.basis == "lane"
    assert abs(p.lateral_m - offset) <= 0.3  # half a pixel of raster quantisation
    assert abs(p.heading_deg + heading) <= 2.0  # lane turned right of the ego = ego turned left of it


def test_lane_pose_falls_back_to_road_edges_and_gives_up_without_road():
    p = analysis.lane_pose(_lane_raster(offset_m=1.0, markings=False), 0.5, 0.75)
    assert p is not None and p.basis == "road" and abs(p.lateral_m - 1.0) <= 0.3
    assert abs(p.half_width_m - 6.0) <= 0.5
    assert analysis.lane_pose(np.full((64, 64), analysis.OFF_ROAD, np.uint8), 0.5, 0.75) is None


def test_collision_overlap_and_imagined_recovery():
    real = _lane_raster()
    foot = analysis.ego_footprint(real)
    assert foot.sum() > 0 and analysis.collision_overlap(real, foot) == 0.0
    hit = real.copy()
    hit[foot] = analysis.VEHICLE
    assert analysis.collision_overlap(hit, foot) == 1.0
    poses = [analysis.lane_pose(_lane_raster(offset_m=o), 0.5, 0.75) for o in (0.0, 1.5, 1.0, 0.2, 0.1)]
    ok = analysis.recovery_in_imagination(poses, [False] * 5, 1, 0.75, 5.0)
    assert ok["recovered"] and ok["steps_to_recover"] == 2 and ok["peak_lateral_m"] >= 1.2
    crash = analysis.recovery_in_imagination(poses, [False, False, True, False, False], 1, 0.75, 5.0)
    assert crash["recovered"] is False and crash["predicted_collision_step"] == 2
    blind = analysis.recovery_in_imagination([None] * 5, [False] * 5, 1, 0.75, 5.0)
    assert blind["recovered"] is None and blind["lane_visible_steps"] == 0


def test_offset_is_measured_from_the_start_lane_not_the_road_centre():
    # the ego in the centre of the left lane of three; the decoder draws the road without markings
    start = analysis.start_lane(analysis.lane_pose(_lane_raster(lane=0), 0.5, 0.75))
    assert start is not None and start.edge == 0 and abs(start.centre_from_edge_m - 2.0) <= 0.3  # left edge
    bare = analysis.lane_pose(_lane_raster(lane=0, markings=False), 0.5, 0.75)
    assert bare.basis == "road" and abs(bare.lateral_m - 4.0) <= 0.3  # the road's centre, not a lane's
    p = analysis.offset_from_start_lane(bare, start)
    assert p.basis == "edge" and abs(p.lateral_m) <= 0.3
    drifted = analysis.offset_from_start_lane(analysis.lane_pose(_lane_raster(lane=0, offset_m=1.0, markings=False),
                                                                 0.5, 0.75), start)
    assert abs(drifted.lateral_m - 1.0) <= 0.3
    # a lane change: the markings now bound the middle lane, but the offset stays from the start lane
    changed = analysis.offset_from_start_lane(analysis.lane_pose(_lane_raster(lane=1), 0.5, 0.75), start)
    assert changed.basis == "edge" and abs(changed.lateral_m + 4.0) <= 0.3
    same = analysis.offset_from_start_lane(analysis.lane_pose(_lane_raster(lane=0, offset_m=0.5), 0.5, 0.75), start)
    assert same.basis == "lane" and abs(same.lateral_m - 0.5) <= 0.3
    # a no-push rollout holding its lane reads ~0 m, far inside the recovery band
    poses = [analysis.offset_from_start_lane(bare, start)] * 5
    hold = analysis.recovery_in_imagination(poses, [False] * 5, None, 0.75, 5.0)
    assert hold["peak_lateral_m"] <= 0.3 and hold["recovered"] is None and hold["steps_to_recover"] is None


def _real_highway_drive(disturb: str = ""):
    """A short real expert drive on the report's first evaluation seed of highway, small sensors
    (those of checkpoints/small-wm); ``disturb`` e.g. "-30@10:3" (a right push at frame 10)."""
    from wmgen.eval.runner import EVAL_SEED_BASE
    from wmgen.sim.config import SENSOR_PRESETS
    from wmgen.studio.episodes import drive_fresh

    sensors = SENSOR_PRESETS["small"]
    return drive_fresh("highway", EVAL_SEED_BASE, 30, sensors, "clear", disturb=disturb), sensors.bev


def test_no_push_real_drive_holds_its_lane_by_the_reports_offset():
    # the counterfactuals' own reading (analysis.offsets_from_push_lane) on a real drive's BEV
    # frames: a straight highway drive without a push stays well inside the ±0.75 m band
    ep, bev = _real_highway_drive()
    t = 9  # the frame the report's pushes start after (--warmup 10)
    start, lane, poses = analysis.offsets_from_push_lane(ep.bev[t], ep.bev[t + 1:], bev.resolution, bev.ego_row)
    assert lane is not None and all(p is not None for p in poses)
    hold = analysis.recovery_in_imagination(poses, [False] * len(poses), None, 0.75, 5.0)
    assert hold["peak_lateral_m"] <= 0.5 * bev.resolution + 1e-6  # half a BEV pixel of quantisation
    assert hold["recovered"] is None and hold["steps_to_recover"] is None  # no push: nothing to recover from
    # against the simulator: the ego's sideways motion since the push frame (a straight road along x)
    for k, p in enumerate(poses, start=t + 1):
        truth = float(ep.ego_pose[k, 1] - ep.ego_pose[t, 1]) + start.lateral_m
        assert abs(p.lateral_m - truth) <= 0.5 * bev.resolution + 1e-6, k


def test_pushed_real_drive_leaves_the_band_by_the_reports_offset():
    # the same reading is not blind: a right push carries the real ego out of the band and back
    ep, bev = _real_highway_drive("-30@10:3")
    t = 9
    _, lane, poses = analysis.offsets_from_push_lane(ep.bev[t], ep.bev[t + 1:], bev.resolution, bev.ego_row)
    lat = [p.lateral_m for p in poses if p is not None]
    assert lane is not None and min(lat) < -2.0  # pushed right, most of a lane
    assert abs(lat[-1]) < 0.75  # the expert steers back into its lane


def _cells(html: Path, sid: str) -> list[list[str]]:
    """The text of every row of the section's first table (header row first)."""
    rows = re.findall(r"<tr>(.*?)</tr>", _section_html(html, sid), re.DOTALL)
    return [[re.sub(r"<[^>]+>", "", c) for c in re.findall(r"<t[hd]>(.*?)</t[hd]>", r, re.DOTALL)] for r in rows]


def test_rows_without_a_push_claim_no_recovery(tiny_report):
    html, report = tiny_report
    rows = report["sections"]["counterfactuals"]["rows"]
    table = _cells(html, "counterfactuals")
    head = table[0]
    for row, cells in zip(rows, table[1:], strict=True):
        pushed = row["push"] in ("left", "right")
        assert row["imagined"]["pushed"] is pushed and row["real"]["pushed"] is pushed
        if not pushed:
            assert row["imagined"]["recovered"] is None and row["imagined"]["steps_to_recover"] is None
            assert row["real"]["recovered"] is None and row["real"]["peak_deviation_m"] is None
            none = "no push" if row["push"] == "hold" else "no steering push"  # brake: a push, but no steering
            assert cells[head.index("imagined: recovered")] == none
            assert cells[head.index("simulator: recovered")] == none
            assert cells[head.index("steps to recover")] == "–"
            assert "yes" not in (cells[head.index("imagined: recovered")], cells[head.index("simulator: recovered")])
    for f in report["summary"]["findings"]:
        assert not re.search(r"(hold|brake): .*recover", f["text"]) or "did not" not in f["text"], f


def test_every_table_states_its_n_and_one_seed_cells_show_it(tiny_report):
    html, report = tiny_report
    text = html.read_text()
    tables = re.findall(r"<table>(.*?)</table>", text, re.DOTALL)
    assert len(tables) >= 10
    for t in tables:
        assert t.startswith("<caption>n = "), t[:80]
    agent = report["sections"]["closed_loop"]["agents"][0]
    assert agent["seed_groups"] == 1 and all(s["n"] == 1 for s in agent["summary"].values())
    assert agent["drives"] == 1 and agent["summary"]["driving_score"]["count"] == 1  # --scenarios highway
    body = _section_html(html, "closed_loop")
    assert "±" not in body.split("<table>")[1].split("</table>")[0]
    for cells in _cells(html, "closed_loop")[1:]:
        assert cells[1] == "–" or re.search(r" \(n = \d+ (drives?|(recovered )?push(es)?), 1 seed group\)$",
                                           cells[1]), cells
    assert _cells(html, "closed_loop")[1][1].endswith("(n = 1 drive, 1 seed group)")


def test_closed_loop_cells_show_spread_only_over_several_seed_groups():
    from wmgen.report.html import Page
    from wmgen.report.html_sections import closed_loop

    agents = [{"label": "A", "kind": "wm", "seed_groups": 3, "drives": 6, "drives_per_group": 2, "setting": "",
               "summary": {"crashed": {"mean": 0.5, "std": 0.1, "n": 3, "count": 6}, "time_to_recover_s": {
                   "mean": 1.2, "std": 0.0, "n": 1, "count": 1}}}]
    sec = {"source": "x", "agents": agents, "rows": [{"label": "crash", "key": "crashed", "scale": 100.0,
                                                       "format": "{:.1f}"},
                                                      {"label": "ttr", "key": "time_to_recover_s", "scale": 1.0,
                                                       "format": "{:.2f}"}]}
    html = closed_loop(sec, Page({"sections": {"closed_loop": sec}}))
    crash, ttr = [re.sub(r"<[^>]+>", "", r) for r in re.findall(r"<tr><td>.*?</tr>", html)]
    assert "50.0 ± 10.0" in crash and "n =" not in crash  # n = the column's 3 groups, stated in the caption
    assert "1.20 (n = 1 recovered push, 1 seed group)" in ttr and "±" not in ttr
    assert "<caption>n = per column: A 6 drives in 3 seed groups (2 per group)" in \
        re.sub(r"<span[^>]*>|</span>", "", html)


def test_one_seed_group_cells_count_drives_and_pushes():
    from wmgen.report.html import Page
    from wmgen.report.html_sections import closed_loop
    from wmgen.report.sections import _over, closed_loop_count

    drives = [{"driving_score": 0.4, "pushes": [{"recovered": True, "time_to_recover_s": 4.7}]},
              {"driving_score": 0.6, "pushes": [{"recovered": False, "time_to_recover_s": None}]}]
    assert [closed_loop_count(drives, k) for k in ("driving_score", "recovery_rate", "time_to_recover_s")] == \
        [2, 2, 1]
    agent = {"label": "World model", "kind": "wm", "seed_groups": 1, "drives": 2, "drives_per_group": 2,
             "setting": "", "summary": {"driving_score": {"mean": 0.5, "std": 0.0, "n": 1, "count": 2},
                                        "recovery_rate": {"mean": 0.5, "std": 0.0, "n": 1, "count": 2}}}
    sec = {"source": "x", "agents": [agent], "rows": [
        {"label": "score", "key": "driving_score", "scale": 1.0, "format": "{:.2f}"},
        {"label": "recovered", "key": "recovery_rate", "scale": 1.0, "format": "{:.2f}"}]}
    html = closed_loop(sec, Page({"sections": {"closed_loop": sec}}))
    score, rec = [re.sub(r"<[^>]+>", "", r) for r in re.findall(r"<tr><td>.*?</tr>", html)]
    assert score == "score0.50 (n = 2 drives, 1 seed group)" and "±" not in score
    assert rec == "recovered0.50 (n = 2 pushes, 1 seed group)"
    assert _over(agent, "recovery_rate") == "(n = 2 pushes, 1 seed group)"


def _fake_view(name, appearance, heldout, kl):
    from types import SimpleNamespace

    t = len(kl)
    ep = SimpleNamespace(appearance=appearance, frames=t, rgb=np.zeros((t, 1, 8, 8, 3), np.uint8),
                         bev=np.ones((t, 8, 8), np.uint8))
    return SimpleNamespace(name=name, ep=ep, heldout_appearance=heldout, kl=np.asarray(kl, np.float64),
                           dec_rgb=np.zeros((t, 8, 8, 3), np.uint8), dec_bev=np.ones((t, 8, 8), np.uint8))


def test_headline_counts_the_surprising_frames_the_flag_counts():
    from types import SimpleNamespace

    from wmgen.report.sections import summarise, surprise

    quiet = [1.0] * 40
    train = _fake_view("highway clear", "clear", False, quiet[:20] + [100.0] + quiet[21:])
    night = _fake_view("highway night", "night", True, quiet[:10] + [100.0] * 5 + quiet[15:])
    ctx = SimpleNamespace(cfg=SimpleNamespace(warmup=2, top_surprise=2), has_prior=True, views=[train, night],
                          train_views=[train])
    sec, _ = surprise(ctx)
    assert sec["frames_above"] == 1 and sec["frames_total"] == 38  # training appearance only
    assert [r["frames_above"] for r in sec["per_appearance"]] == [1, 5]  # night counted on its own row
    head = summarise({"sections": {"surprise": sec}})["headline"]
    flag = next(f for f in sec["flags"] if "training-appearance frames exceed" in f)
    assert head["kl_frames_above"] == int(flag.split()[0]) == 1


def test_report_headline_and_flags_agree(tiny_report):
    html, report = tiny_report
    from wmgen.report.sections import surprising_frames

    secs, head = report["sections"], report["summary"]["headline"]
    above, total = surprising_frames(secs["surprise"]["per_appearance"])
    assert head["kl_frames_above"] == secs["surprise"]["frames_above"] == above
    flags = [f for f in secs["surprise"]["flags"] if "training-appearance frames exceed" in f]
    assert [int(f.split()[0]) for f in flags] == ([above] if above else [])
    if above:
        assert flags[0].startswith(f"{above} of {total} training-appearance frames")
    assert head["safety_failures"] == sum(len(s["safety"]) for s in secs.values())
    # the page's summary shows the same safety failures, first and one bullet each
    items = re.findall(r'<li( class="safety")?>(.*?)</li>', _section_html(html, "summary"))
    n = head["safety_failures"]
    assert [bool(c) for c, _ in items] == [True] * n + [False] * (len(items) - n)
    if n:
        assert report["summary"]["findings"][0]["severity"] == "safety"


def test_findings_are_ordered_by_severity_safety_first():
    from wmgen.report.html import Page, _summary
    from wmgen.report.sections import summarise

    def sec(title, flags=(), safety=(), available=True):
        return {"title": title, "flags": list(flags), "safety": list(safety), "available": available,
                "note": "off"}

    report = {"sections": {
        "reconstruction": {**sec("Reconstruction: x", ["psnr low"]), "psnr_mean_db": 15.0, "miou_mean": 0.4},
        "counterfactuals": {**sec("Counterfactuals: x", ["imagination ignores the push"],
                                  [{"kind": "no_recovery", "text": "right: no recovery"},
                                   {"kind": "off_road", "text": "left: left the road"}]),
                            "imagined_recovered": 0, "real_recovered": 0, "pushes_total": 2},
        "fidelity": sec("Fidelity", available=False),
        "closed_loop": {**sec("Closed loop: x", safety=[{"kind": "crash", "text": "crash rate 50 %"}]),
                        "agents": [{"kind": "wm", "summary": {}}]},
        "provenance": sec("Provenance", ["no git commit"]),
    }}
    s = summarise(report)
    assert [f["text"] for f in s["findings"]] == [
        "crash rate 50 %", "left: left the road", "right: no recovery", "imagination ignores the push",
        "psnr low", "no git commit", "not available — off"]
    assert [f["severity"] for f in s["findings"]][:3] == ["safety"] * 3
    assert s["flags"] == 6 and s["headline"]["safety_failures"] == 3
    report["summary"] = s
    items = re.findall(r"<li( class=\"safety\")?>(.*?)</li>", _summary(report, Page(report)))
    assert [bool(c) for c, _ in items] == [True] * 3 + [False] * 4  # each safety failure is its own bullet, first
    assert "left the road" in items[1][1]


def test_safety_failures_of_the_simulator_each_get_a_sentence():
    from wmgen.report.counterfactual import _safety_failures

    off = {"pushed": True, "frames": 21, "crashed": False, "off_road": True, "recovered": False,
           "peak_deviation_m": 22.474}
    (f,) = _safety_failures("highway s1 clear", "left", off, 10)
    assert f["kind"] == "off_road" and "left the road 1.0 s after the push" in f["text"] and "22.5 m" in f["text"]
    fine = {"pushed": False, "frames": 60, "crashed": False, "off_road": False, "recovered": None,
            "peak_deviation_m": None}
    assert _safety_failures("highway s1 clear", "hold", fine, 10) == []
    (f,) = _safety_failures("highway s1 clear", "right", dict(off, frames=6, peak_deviation_m=0.4), 10)
    assert "left the road at 0.5 s, before the push at 1.0 s" in f["text"]
    (f,) = _safety_failures("highway s1 clear", "brake", dict(fine, crashed=True, frames=31), 10)
    assert f["kind"] == "crash" and f["text"].startswith("highway s1 clear, brake: in the simulator the policy crashed")


def test_clips_are_at_least_twice_their_native_size():
    from wmgen.report.counterfactual import _clip

    for native in (32, 64, 160):
        im = {"rgb": np.zeros((3, native, native, 3), np.uint8), "bev": np.ones((3, native, native), np.uint8),
              "collided": [False] * 3}
        clip = _clip(im, 1)
        assert clip.shape[0] == 3 and clip.shape[1] >= 2 * native and clip.shape[2] >= 2 * (2 * native), native
        assert clip.shape[1] % 2 == clip.shape[2] % 2 == 0  # VP8 wants even sizes


def test_report_png_for_docs_is_small():
    png = Path(__file__).resolve().parent.parent / "docs" / "report.png"
    if not png.exists():
        pytest.skip("docs/report.png is not there (docs/report.md says how to make it)")
    assert png.stat().st_size < 300_000
