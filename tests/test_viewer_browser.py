"""End to end in a real headless Chromium: the viewer's page, its controls, two independent tabs."""

from __future__ import annotations

import contextlib
import os
import shutil
import time
from pathlib import Path

import pytest

CHROMIUM = "/usr/bin/chromium"
# Generous: about 40-60 s on an idle 2-core machine, but software WebGL and a CPU shared with
# training jobs can stall a page for minutes; a slow page is not what this test is about.
TIMEOUT_MS = 180_000
# a quarter of the pixels in the 3D canvas (viser's own URL parameter): far cheaper in software GL
PAGE_QUERY = "/?fixedDpr=0.5"


def _playwright():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright not installed: pip install playwright")
    if not (os.path.isfile(CHROMIUM) or shutil.which("chromium")):
        pytest.skip("chromium not installed: apt-get install chromium")
    return sync_playwright


@contextlib.contextmanager
def _in_chromium(sync_playwright, app):
    """(url, browser): ``app`` started and a headless Chromium launched; both stopped after."""
    url = app.start()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu"])
            try:
                yield url, browser
            finally:
                browser.close()
    finally:
        app.stop()


def _wait_step(page, n: int, timeout: float = TIMEOUT_MS) -> None:
    page.wait_for_function(
        "n => document.body.innerText.includes(`step ${n} /`)", arg=n, timeout=timeout
    )


def _frames(page) -> list[str]:
    """The src of every streamed GUI image (viser shows them as blob: URLs)."""
    return page.eval_on_selector_all(
        "img", "els => els.map(e => e.src).filter(s => s.startsWith('blob:'))"
    )


def _press(page, name: str) -> None:
    """Press a GUI button. A DOM click event, not a synthetic mouse click: Playwright's mouse click
    waits for rendered frames, and software WebGL on a loaded CPU can stall those for tens of
    seconds while the button itself is ready."""
    page.get_by_role("button", name=name, exact=True).dispatch_event("click")


def _digest(page, src: str) -> int:
    """A checksum of the bytes behind a blob: URL, computed in the page."""
    return page.evaluate(
        """async src => { const b = new Uint8Array(await (await fetch(src)).arrayBuffer());
                          let h = 0; for (const x of b) h = (h * 31 + x) >>> 0; return h; }""",
        src,
    )


def test_viewer_in_chromium(tiny_checkpoint, tiny_dataset, tmp_path):
    sync_playwright = _playwright()
    from wmgen.viewer.server import ViewConfig, ViewerServer

    app = ViewerServer(
        ViewConfig(
            checkpoint=str(tiny_checkpoint),
            data=str(tiny_dataset),
            port=0,
            export_dir=str(tmp_path / "exports"),
        )
    )
    with _in_chromium(sync_playwright, app) as (url, browser):
        one = browser.new_page(viewport={"width": 900, "height": 800})
        one.set_default_timeout(TIMEOUT_MS)
        one.goto(url + PAGE_QUERY)
        _wait_step(one, 3, )  # the warm-up (4 real frames) is done
        for name in (
            "◀ left",
            "▶ right",
            "▲ accelerate",
            "▼ brake",
            "push 30° left",
            "push 30° right",
            "▶ play",
            "step",
            "branch here",
            "reset",
        ):
            assert one.get_by_role("button", name=name, exact=True).count() == 1, name
        text = one.inner_text("body")
        for label in (
            "steering °",
            "acceleration",
            "timeline step",
            "decoder",
            "KL(q‖p)",
            "prior std",
        ):
            assert label in text, label
        one.wait_for_function(
            "() => [...document.images].filter(i => i.src.startsWith('blob:')).length >= 2"
        )
        camera_before = _frames(one)[0]
        digest_before = _digest(one, camera_before)

        _press(one, "◀ left")
        _wait_step(one, 4)
        one.wait_for_function(
            "old => ![...document.images].some(i => i.src === old)", arg=camera_before
        )
        camera_after = _frames(one)[0]
        assert camera_after != camera_before
        assert _digest(one, camera_after) != digest_before
        (first,) = app.apps.values()
        assert abs(first.session.state.steps[3].applied[0] - 15 / 45) < 1e-6  # the left tap
        # the status names what was asked and what was applied for the step just made
        text = one.inner_text("body")
        assert "step 3 → 4: asked ◀ left (steering +15°, accel +0.00)" in text, text[:600]
        assert "applied steering +15°, accel +0.00" in text and "policy would steering" in text

        # a second tab gets its own episode: stepping there leaves the first alone
        two = browser.new_page(viewport={"width": 900, "height": 800})
        two.set_default_timeout(TIMEOUT_MS)
        two.goto(url + PAGE_QUERY)
        _wait_step(two, 3, )
        _press(two, "step")
        _wait_step(two, 4)
        _press(two, "step")
        _wait_step(two, 5)
        assert "step 4 /" in one.inner_text("body") and "step 5 /" not in one.inner_text(
            "body"
        )
        assert len(app.apps) == 2
        lengths = sorted(len(a.session.state.steps) for a in app.apps.values())
        assert lengths == [5, 6]

        # export from the page (the Export folder is open from the start): the GUI names the file
        assert one.get_by_role("button", name=".webm", exact=True).is_visible()
        _press(one, ".webm")
        one.wait_for_function(
            "() => document.body.innerText.includes('wrote')"
        )
        written = [p for p in (tmp_path / "exports").iterdir() if p.suffix == ".webm"]
        assert len(written) == 1 and written[0].stat().st_size > 0
        assert written[0].name in one.inner_text("body")

    # the export's bundle, written beside the video, replays the page's timeline frame for frame
    import json

    from wmgen.cli import main

    (bundle,) = [p for p in (tmp_path / "exports").iterdir() if p.name.endswith(".bundle.json")]
    out = tmp_path / "replay"
    assert main(["decode", "--bundle", str(bundle), "--out", str(out), "--quiet"]) == 0
    (row,) = json.loads((out / "summary.json").read_text())["episodes"]
    rep = row["replay"]
    assert rep["frames_compared"] == rep["frames_matched"] > 0 and rep["frames_differ"] == []


def _tile_spread(page, src: str, tile: int, tiles: int) -> float:
    """Standard deviation of the grey levels of tile ``tile`` (of ``tiles`` side by side) of an
    image, read back from a canvas in the page: ~0 for a flat placeholder, large for a picture."""
    return page.evaluate(
        """async ([src, tile, tiles]) => {
             const img = new Image(); img.src = src; await img.decode();
             const c = document.createElement('canvas'); c.width = img.naturalWidth;
             c.height = img.naturalHeight; const g = c.getContext('2d'); g.drawImage(img, 0, 0);
             const w = Math.floor(c.width / tiles), top = Math.floor(c.height / 4);
             const d = g.getImageData(tile * w + 4, top, w - 8, c.height - top - 4).data;
             let s = 0, s2 = 0, n = 0;
             for (let i = 0; i < d.length; i += 4) {
               const v = (d[i] + d[i + 1] + d[i + 2]) / 3; s += v; s2 += v * v; n++; }
             return Math.sqrt(Math.max(0, s2 / n - (s / n) ** 2)); }""",
        [src, tile, tiles],
    )


def _camera_width(page) -> int:
    return page.evaluate(
        "() => [...document.images].filter(i => i.src.startsWith('blob:'))[0].naturalWidth"
    )


def test_truth_toggle_in_chromium(tiny_checkpoint, tiny_dataset, tmp_path):
    """The truth checkbox: a recorded episode says it has no simulator; a fresh one shows the
    simulator's camera and BEV as a third tile and the IoU readout, following each step."""
    sync_playwright = _playwright()
    from wmgen.viewer.server import ViewConfig, ViewerServer

    app = ViewerServer(
        ViewConfig(
            checkpoint=str(tiny_checkpoint),
            data=str(tiny_dataset),
            port=0,
            export_dir=str(tmp_path / "exports"),
            fresh_frames=12,
        )
    )
    with _in_chromium(sync_playwright, app) as (url, browser):
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.set_default_timeout(TIMEOUT_MS)
        page.goto(url + PAGE_QUERY)
        _wait_step(page, 3)
        page.wait_for_function(
            "() => [...document.images].filter(i => i.src.startsWith('blob:')).length >= 2"
        )
        two_tiles = _camera_width(page)
        (client,) = app.apps.values()
        assert client.gui_truth.value is False  # off by default

        # a recorded episode: a third, empty tile and the reason in the status
        page.get_by_label("truth (simulator)").dispatch_event("click")
        page.wait_for_function(
            "() => document.body.innerText.includes('recorded episode has no simulator')"
        )
        page.wait_for_function(
            "w => [...document.images].filter(i => i.src.startsWith('blob:'))[0]"
            ".naturalWidth > 1.4 * w",
            arg=two_tiles,
        )
        assert _tile_spread(page, _frames(page)[0], 2, 3) < 20

        # a fresh drive: the simulator's frames and the IoU readout
        client.gui_source.value = "fresh"
        assert page.get_by_role("button", name="start episode").is_visible()  # open from the start
        _press(page, "start episode")
        page.wait_for_function(
            "() => document.body.innerText.includes('fresh:highway')"
            " && document.body.innerText.includes('truth (simulator): BEV mIoU')"
        )
        _wait_step(page, 3)
        before = _frames(page)[0]
        _press(page, "◀ left")
        _wait_step(page, 4)
        page.wait_for_function(
            "old => ![...document.images].some(i => i.src === old)", arg=before
        )
        text = page.inner_text("body")
        assert "truth (simulator): BEV mIoU" in text and "vehicle IoU" in text
        camera, bev = _frames(page)[:2]
        # simulated pictures in the third tiles, not flat placeholders
        assert _tile_spread(page, camera, 2, 3) > 20 and _tile_spread(page, bev, 2, 3) > 20
        s = client.session
        assert s.current.t == 4 and s.state.truth.cache.get(s.current.uid) is not None
        page.screenshot(path=str(tmp_path / "truth.png"))


def test_token_url_in_chromium(tiny_checkpoint, tiny_dataset, tmp_path):
    """With a non-loopback --host (127.0.0.2 stands for one) the printed URL's token gets the page
    and its websocket served (the token travels on as a cookie); the bare address is refused."""
    import socket

    sync_playwright = _playwright()
    from wmgen.viewer.server import ViewConfig, ViewerServer

    try:
        with socket.socket() as s:
            s.bind(("127.0.0.2", 0))
    except OSError:
        pytest.skip("cannot bind 127.0.0.2 here")
    app = ViewerServer(
        ViewConfig(
            checkpoint=str(tiny_checkpoint),
            data=str(tiny_dataset),
            host="127.0.0.2",
            port=0,
            export_dir=str(tmp_path / "exports"),
        )
    )
    with _in_chromium(sync_playwright, app) as (url, browser):
        assert "?token=" in url
        page = browser.new_page()
        page.set_default_timeout(TIMEOUT_MS)
        page.goto(url + "&fixedDpr=0.5")
        _wait_step(page, 3)
        assert len(app.apps) == 1
        other = browser.new_context().new_page()  # no cookie: a page without the token
        response = other.goto(url.partition("?")[0])
        assert response.status == 403 and "token" in other.inner_text("body")


@pytest.fixture(scope="module")
def given_decoder(tiny_checkpoint, tmp_path_factory):
    """A decoder folder for the tiny world model (random StyleGAN weights: it draws differently
    from the joint decoder)."""
    import torch
    from wmgen.decoders.registry import build_decoder

    from wmgen.model.pretrained import load_world_model

    model, _ = load_world_model(tiny_checkpoint)
    torch.manual_seed(3)
    dec = build_decoder("stylegan", model.decoder.spec, model.cfg.decoder_config).eval()
    return dec.save_pretrained(tmp_path_factory.mktemp("ab") / "ab-dec", world_model=tiny_checkpoint)


def _tile_difference(page, src: str, a: int, b: int, tiles: int) -> float:
    """Mean absolute difference of tiles ``a`` and ``b`` (of ``tiles`` side by side, 4 px apart)
    of an image below their titles, read back from a canvas in the page."""
    return page.evaluate(
        """async ([src, a, b, tiles]) => {
             const img = new Image(); img.src = src; await img.decode();
             const c = document.createElement('canvas'); c.width = img.naturalWidth;
             c.height = img.naturalHeight; const g = c.getContext('2d'); g.drawImage(img, 0, 0);
             const w = Math.floor((c.width - 4 * (tiles - 1)) / tiles), top = Math.floor(c.height / 2);
             const da = g.getImageData(a * (w + 4), top, w, c.height - top).data;
             const db = g.getImageData(b * (w + 4), top, w, c.height - top).data;
             let s = 0; for (let i = 0; i < da.length; i += 4) s += Math.abs(da[i] - db[i]);
             return s / (da.length / 4); }""",
        [src, a, b, tiles],
    )


def test_decoders_ab_and_dream_meter_in_chromium(tiny_checkpoint, tiny_dataset, given_decoder, tmp_path):
    """The dropdown lists the given and the joint decoder and shows the given one; A/B draws both
    side by side; observe / imagine switch what a step does and the dream-meter reads the KL;
    clicks that pile up are drawn once."""
    sync_playwright = _playwright()
    from wmgen.viewer.decoder_menu import JOINT_LABEL
    from wmgen.viewer.server import ViewConfig, ViewerServer

    app = ViewerServer(
        ViewConfig(
            checkpoint=str(tiny_checkpoint),
            data=str(tiny_dataset),
            decoder_checkpoints=(str(given_decoder),),
            port=0,
            export_dir=str(tmp_path / "exports"),
        )
    )
    given = f"stylegan · {Path(given_decoder).resolve()}"
    with _in_chromium(sync_playwright, app) as (url, browser):
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.set_default_timeout(TIMEOUT_MS)
        page.goto(url + PAGE_QUERY)
        _wait_step(page, 3)
        (client,) = app.apps.values()
        assert client.gui_decoder.options == (given, JOINT_LABEL)
        assert page.get_by_label("decoder", exact=True).input_value() == given  # shown first
        assert f"shown: {given} (" in page.inner_text("body")

        # A/B: a third tile in the camera and BEV images, the two decoders' pictures differ
        page.wait_for_function(
            "() => [...document.images].filter(i => i.src.startsWith('blob:')).length >= 2"
        )
        two_tiles = _camera_width(page)
        assert client.gui_decoder_b.value == JOINT_LABEL
        page.get_by_label("A/B: two decoders").dispatch_event("click")
        page.wait_for_function(
            "w => [...document.images].filter(i => i.src.startsWith('blob:'))[0]"
            ".naturalWidth > 1.4 * w",
            arg=two_tiles,
        )
        page.wait_for_function("() => document.body.innerText.split('ms/frame').length > 2")
        text = page.inner_text("body")
        assert f"shown: {given} (" in text and f"· {JOINT_LABEL} (" in text
        camera, bev = _frames(page)[:2]
        assert _tile_difference(page, camera, 1, 2, 3) > 1.0
        assert _tile_difference(page, bev, 1, 2, 3) > 1.0
        assert client.shown_decoders() == [given, JOINT_LABEL]

        # observe: a step follows the recording, the meter reads the KL; imagine: the prior again
        _press(page, "observe")
        page.wait_for_function("() => document.body.innerText.includes('mode observe')")
        _press(page, "step")
        _wait_step(page, 4)
        page.wait_for_function(
            "() => document.body.innerText.includes('observed (posterior on the real frame)')"
        )
        text = page.inner_text("body")
        assert "dream-meter · KL(q‖p)" in text and "per state dim" in text
        assert client.session.current.kind == "observed"
        _press(page, "imagine")
        page.wait_for_function("() => document.body.innerText.includes('mode imagine')")
        _press(page, "step")
        _wait_step(page, 5)
        page.wait_for_function("() => document.body.innerText.includes('imagined (prior)')")
        assert client.session.current.kind == "imagined"

        # five clicks while the model is slow (each step 0.3 s, a click every 0.12 s: far enough
        # apart for the page to send each): five steps, drawn fewer times (a newer step
        # supersedes a pending frame, nothing queues up)
        step = client.session.step

        def slow_step(*args, **kwargs):
            time.sleep(0.3)
            return step(*args, **kwargs)

        client.session.step = slow_step
        sent = client.frames_sent
        page.evaluate(
            """async () => { const b = [...document.querySelectorAll('button')]
                 .find(b => b.textContent.trim() === 'step');
               for (let k = 0; k < 5; k++) { b.click(); await new Promise(r => setTimeout(r, 120)); } }"""
        )
        _wait_step(page, 10)
        assert len(client.session.state.steps) == 11
        assert client.frames_sent - sent < 5
        page.screenshot(path=str(tmp_path / "ab.png"))


def test_a_scan_head_models_range_scan_streams_in_chromium(tiny_dataset, tmp_path):
    """A grid model with the range-scan head: the page shows a third picture, the recorded scan
    beside the one the state holds, and it follows a step into imagination."""
    sync_playwright = _playwright()
    from wmgen.training.config import TrainConfig
    from wmgen.training.loop import train
    from wmgen.viewer.server import ViewConfig, ViewerServer

    run = tmp_path / "grid"
    train(TrainConfig(data=str(tiny_dataset), out=str(run), preset="tiny-bev", steps=1, batch_size=1, window=4,
                      progress=False, model_overrides={"grid.scan_head": True}))
    app = ViewerServer(ViewConfig(checkpoint=str(run), data=str(tiny_dataset), port=0,
                                  export_dir=str(tmp_path / "exports")))
    with _in_chromium(sync_playwright, app) as (url, browser):
        page = browser.new_page(viewport={"width": 900, "height": 900})
        page.set_default_timeout(TIMEOUT_MS)
        page.goto(url + PAGE_QUERY)
        _wait_step(page, 3)
        page.wait_for_function("() => [...document.images].filter(i => i.src.startsWith('blob:')).length >= 3")
        assert "range scan" in page.inner_text("body")
        scan_before = _frames(page)[2]
        assert _tile_spread(page, scan_before, 0, 2) > 1.0  # the recorded scan: not a flat tile
        _press(page, "step")
        _wait_step(page, 4)
        page.wait_for_function("old => ![...document.images].some(i => i.src === old)", arg=scan_before)
