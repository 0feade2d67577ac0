"""Benchmark `wmgen view`: action → new decoded frame latency, and memory with many clients.

Run:  .venv/bin/python benchmarks/bench_viewer.py [--checkpoint checkpoints/small-wm]
          [--data DIR] [--decoder-checkpoint DIFFUSION_DIR] [--clients 8] [--duration 120]
Writes benchmarks/results/viewer.json and prints a summary. Target: <= 50 ms with StyleGAN.

      .venv/bin/python benchmarks/bench_viewer.py --browser-latency 30
Measures only what a person feels in a real browser (below) and writes
benchmarks/results/viewer-browser.json and .md. Target: median <= 150 ms, p95 <= 300 ms.

* app level, per decoder: one imagined step under a manual command (prior step + policy),
  decoding the new latent, composing the GUI tiles and encoding them as JPEG — what the
  server does between a button press and sending the frame (median / p95 of ``--steps``);
* end to end through the websocket: a minimal viser protocol client (zstd + msgpack, the
  wire format of ``viser.infra``) presses the "step" button and times until the camera
  image update arrives (no browser rendering in the loop);
* the "truth (simulator)" toggle, off against on, on a fresh highway drive (the simulator
  needs one): at app level (as above, plus the simulator's step, render and the IoU
  readout) and end to end (the client ticks the checkbox over the websocket), the two
  settings alternating sample by sample so that a changing load hits both alike;
* memory: resident set size (RSS) of the server process with ``--clients`` protocol clients
  connected for ``--duration`` seconds, each playing its own episode at 10 Hz (sampled once a
  second), plus ``--browser-pages`` real Chromium pages if asked for (their own memory is
  Chromium's, not counted);
* in the browser (``--browser-latency N``): headless Chromium (software WebGL, as on a machine
  without a GPU) at 1280×800 on a fresh highway drive with the viewer's default decoder. The
  page's own clock times each press: ``performance.now()``, a click on **step**, then the
  camera image's ``src`` changes (a MutationObserver), its ``load`` event fires and one
  ``requestAnimationFrame`` passes — the new frame is on screen. N presses with the 3D scene
  on and N with it off, alternating in blocks of ``BLOCK`` so that a changing load hits both
  alike, ``PAUSE_S`` apart (a person's pace; the scene's redraw after a press is over by then).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import shlex
import sys
import threading
import time
from pathlib import Path

import numpy as np

from wmgen.fileio import atomic_write_json

DIFFUSION_STEPS = 4  # sampling steps of a diffusion decoder (its interactive range: 1-4)
VIEWPORT = (1280, 800)  # the browser measurement's page size [px]
BLOCK = 5  # browser presses per setting before the 3D scene checkbox flips
PAUSE_S = 0.5  # between browser presses
BROWSER_TARGET = {"median_ms": 150, "p95_ms": 300}


def rss_mb(pid: int | str = "self") -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _stats(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {
        "n": len(a),
        "min_ms": float(a.min()),  # the least contended sample: the cost on an idle core
        "median_ms": float(np.median(a)),
        "mean_ms": float(a.mean()),
        "p95_ms": float(np.percentile(a, 95)),
        "max_ms": float(a.max()),
    }


def app_latency(server, steps: int) -> dict:
    """Per decoder: step + decode + tiles + JPEG, with the GUI's sizes and JPEG quality."""
    from wmgen.viewer import frames as fr
    from wmgen.viewer.app import MAX_STEPS, Command, ViewerSession

    cfg = server.cfg
    out = {}
    for name in _timed_decoders(server):
        s = ViewerSession(server.model, server.decoders, server.meta.get("sensors"), cfg.warmup)
        temporal = server.decoders[name].takes_steps
        s.set_decoder(name, DIFFUSION_STEPS if temporal else None)
        if server.drives:
            s.start_recorded(cfg.data, int(server.drives[0]["index"]))
        else:
            s.start_fresh("highway", 0, cfg.fresh_frames)
        parts = {"step": [], "decode": [], "compose_jpeg": [], "total": []}
        for k in range(steps + 3):
            if len(s.state.steps) >= MAX_STEPS - 1:
                s.reset()
            t0 = time.perf_counter()
            s.step(Command("manual", 15.0 if k % 2 else -15.0, 0.0))
            t1 = time.perf_counter()
            f = s.frame()
            t2 = time.perf_counter()
            cam = fr.pair(f["real_rgb"], f["decoded_rgb"], cfg.image_height, "camera", name)
            bev = fr.pair(f["real_bev"], f["decoded_bev"], cfg.image_height, "BEV", name)
            fr.encode_jpeg(cam, cfg.jpeg_quality), fr.encode_jpeg(bev, cfg.jpeg_quality)
            t3 = time.perf_counter()
            if k >= 3:  # the first steps warm up allocators and caches
                for key, v in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t3 - t0)):
                    parts[key].append(1000 * v)
        out[name] = {key: _stats(v) for key, v in parts.items()}
    return out


def _timed_decoders(server) -> list[str]:
    """The menu's decoders to time: every one, but a sampling (diffusion) decoder only when
    given with --decoder-checkpoint (a shipped one costs seconds a frame on a CPU)."""
    from wmgen.decoders.pretrained import resolve_decoder_folder

    given = {resolve_decoder_folder(p).resolve() for p in server.cfg.decoder_checkpoints}
    return [c.label for c in server.menu if not c.decoder.takes_steps or c.folder in given]


def _fast_decoder(server) -> str:
    """The decoder the end-to-end figures use: the viewer's default unless it samples, else the
    joint one."""
    from wmgen.viewer.decoder_menu import JOINT_LABEL

    default = server.default_decoder
    return JOINT_LABEL if server.decoders[default].takes_steps else default


def truth_app_latency(server, steps: int) -> dict:
    """StyleGAN, fresh highway drive: step + decode (+ simulator and IoU) + tiles + JPEG, with
    truth off and on (two sessions stepped in turn)."""
    from wmgen.viewer import frames as fr
    from wmgen.viewer.app import MAX_STEPS, Command, ViewerSession
    from wmgen.viewer.truth import readout

    cfg = server.cfg
    sessions = {}
    for setting in ("off", "on"):
        s = ViewerSession(server.model, server.decoders, server.meta.get("sensors"), cfg.warmup)
        s.set_decoder(_fast_decoder(server))
        s.start_fresh("highway", 0, cfg.fresh_frames)
        sessions[setting] = s
    parts = {
        setting: {"step": [], "decode": [], "truth": [], "compose_jpeg": [], "total": []}
        for setting in sessions
    }
    for k in range(steps + 3):
        for setting, s in sessions.items():
            on = setting == "on"
            if len(s.state.steps) >= MAX_STEPS - 1:
                s.reset()
            t0 = time.perf_counter()
            s.step(Command("manual", 15.0 if k % 2 else -15.0, 0.0))
            t1 = time.perf_counter()
            s.decoded()
            t2 = time.perf_counter()
            if on:  # the simulator's step and render, and the readout
                readout(s.truth_agreement(), s.truth())
            t3 = time.perf_counter()
            f = s.frame(truth=on)
            h = cfg.image_height
            name = s.state.decoder
            cam = fr.pair(f["real_rgb"], f["decoded_rgb"], h, "camera", name, f.get("truth_rgb"))
            bev = fr.pair(f["real_bev"], f["decoded_bev"], h, "BEV", name, f.get("truth_bev"))
            fr.encode_jpeg(cam, cfg.jpeg_quality), fr.encode_jpeg(bev, cfg.jpeg_quality)
            t4 = time.perf_counter()
            if k >= 3:  # the first steps warm up allocators and caches
                for key, v in zip(parts[setting], (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0)):
                    parts[setting][key].append(1000 * v)
    return {
        "decoder": _fast_decoder(server),
        "episode": sessions["on"].state.episode.source,
        **{setting: {key: _stats(v) for key, v in p.items()} for setting, p in parts.items()},
    }


def msgspec_encode(obj) -> bytes:
    import msgspec

    return msgspec.msgpack.encode(obj)


class ProtocolClient:
    """The smallest viser client: connects, decodes the server's frames, presses buttons."""

    def __init__(self, url: str) -> None:
        self.url = url.replace("http://", "ws://")
        self.updates: asyncio.Queue = asyncio.Queue()
        self.ws = None

    async def connect(self) -> None:
        import viser
        import websockets

        self.ws = await websockets.connect(
            self.url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None, compression=None
        )
        self._reader = asyncio.create_task(self._read())
        # viser counts a client as connected once it reports its camera, as the web client does
        await self.ws.send(
            msgspec_encode(
                {
                    "type": "ViewerCameraMessage",
                    "wxyz": (1.0, 0.0, 0.0, 0.0),
                    "position": (-22.0, 0.0, 26.0),
                    "fov": 1.0,
                    "near": 0.01,
                    "far": 1000.0,
                    "image_height": 700,
                    "image_width": 900,
                    "look_at": (8.0, 0.0, 0.0),
                    "up_direction": (0.0, 0.0, 1.0),
                }
            )
        )

    async def _read(self) -> None:
        import msgspec
        import zstandard

        dctx = zstandard.ZstdDecompressor()
        try:
            async for raw in self.ws:
                n_inner = int.from_bytes(raw[:8], "little")
                n_comp = int.from_bytes(raw[8:16], "little")
                inner = msgspec.msgpack.decode(
                    dctx.decompress(raw[16 : 16 + n_comp], max_output_size=n_inner)
                )
                now = time.perf_counter()
                for m in inner["messages"]:
                    if m.get("type") == "GuiUpdateMessage":
                        self.updates.put_nowait((now, m["uuid"]))
        except Exception:  # noqa: BLE001 - the connection closing ends the reader
            return

    async def press(self, uuid: str, value=True) -> None:
        """Press a button (or set a checkbox, ``value``) as the web client does."""
        await self.ws.send(
            msgspec_encode({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}})
        )

    async def wait_update(self, uuid: str, timeout: float = 30.0) -> float:
        end = time.perf_counter() + timeout
        while True:
            t, u = await asyncio.wait_for(self.updates.get(), max(0.01, end - time.perf_counter()))
            if u == uuid:
                return t

    def drain(self) -> None:
        while not self.updates.empty():
            self.updates.get_nowait()

    async def close(self) -> None:
        await self.ws.close()


async def _new_app(server, known: set, timeout: float = 60.0):
    end = time.time() + timeout
    while time.time() < end:
        fresh = [a for cid, a in server.apps.items() if cid not in known]
        if fresh and fresh[0].session.state.episode is not None and fresh[0].frames_sent:
            return fresh[0]
        await asyncio.sleep(0.05)
    raise TimeoutError("the viewer did not set up the new client in time")


async def websocket_latency(server, url: str, steps: int) -> dict:
    client = ProtocolClient(url)
    await client.connect()
    app = await _new_app(server, set())
    app.jobs.put(("set_decoder", _fast_decoder(server)))  # the end-to-end figure is StyleGAN's
    step_id, image_id = app.gui_step._impl.uuid, app.gui_camera._impl.uuid
    ms = []
    for k in range(steps + 3):
        t = await _press_to_frame_ms(client, step_id, image_id)
        if k >= 3:
            ms.append(t)
    await client.close()
    return {"decoder": _fast_decoder(server), **_stats(ms)}


async def _press_to_frame_ms(client, step_id: str, image_id: str) -> float:
    """One press of "step" → the next camera frame [ms], with the message queue drained first."""
    await asyncio.sleep(0.05)
    client.drain()
    t0 = time.perf_counter()
    await client.press(step_id)
    t1 = await client.wait_update(image_id)
    return 1000 * (t1 - t0)


async def truth_websocket_latency(server, url: str, steps: int) -> dict:
    """Press "step" → camera frame with the truth checkbox off and on, alternating, on a fresh
    highway drive (started from code; the checkbox is ticked over the websocket)."""
    known = set(server.apps)
    client = ProtocolClient(url)
    await client.connect()
    app = await _new_app(server, known)
    app.jobs.put(("set_decoder", _fast_decoder(server)))
    app.gui_source.value = "fresh"
    app.gui_scenario.value, app.gui_seed.value = "highway", 0
    sent = app.frames_sent
    app.jobs.put(("start", None))
    end = time.time() + 120
    while app.session.state.truth is None or app.frames_sent <= sent:
        if time.time() > end:
            raise TimeoutError("the fresh episode did not start in time")
        await asyncio.sleep(0.05)
    step_id, image_id = app.gui_step._impl.uuid, app.gui_camera._impl.uuid
    truth_id = app.gui_truth._impl.uuid
    ms, shown = {"off": [], "on": []}, False
    for k in range(steps + 3):
        for setting in ("off", "on"):
            if shown != (setting == "on"):  # tick the checkbox; the frame is sent again
                client.drain()
                shown = setting == "on"
                await client.press(truth_id, shown)
                await client.wait_update(image_id)
            t = await _press_to_frame_ms(client, step_id, image_id)
            if k >= 3:
                ms[setting].append(t)
    source = app.session.state.episode.source  # read before the close frees the client's session
    await client.close()
    return {
        "decoder": _fast_decoder(server),
        "episode": source,
        **{setting: _stats(v) for setting, v in ms.items()},
    }


async def memory_with_clients(server, url: str, clients: int, duration: float, play: bool) -> dict:
    base = rss_mb()
    conns, known = [], set(server.apps)
    for _ in range(clients):
        c = ProtocolClient(url)
        await c.connect()
        app = await _new_app(server, known)
        known.add(app.client.client_id)
        conns.append((c, app))
        app.jobs.put(("set_decoder", _fast_decoder(server)))  # memory here, not diffusion CPU
        if play:
            await c.press(app.gui_play._impl.uuid)
    samples, t_end = [], time.time() + duration
    while time.time() < t_end:
        samples.append(rss_mb())
        for c, _ in conns:
            c.drain()
        await asyncio.sleep(1.0)
    steps = [len(app.session.state.steps) for _, app in conns]
    for c, _ in conns:
        await c.close()
    return {
        "clients": clients,
        "duration_s": duration,
        "playing": play,
        "rss_before_mb": base,
        "rss_peak_mb": max(samples),
        "rss_end_mb": samples[-1],
        "rss_per_client_mb": (max(samples) - base) / max(1, clients),
        "timeline_steps_per_client": steps,
    }


def browser_pages(url: str, pages: int):
    """Open ``pages`` Chromium pages on the viewer (kept open until the returned stop())."""
    from playwright.sync_api import sync_playwright

    ready, stop = threading.Event(), threading.Event()

    def run() -> None:
        with sync_playwright() as p:
            b = p.chromium.launch(
                executable_path="/usr/bin/chromium", args=["--no-sandbox", "--disable-gpu"]
            )
            for _ in range(pages):
                b.new_page(viewport={"width": 900, "height": 700}).goto(url)
            ready.set()
            stop.wait()
            b.close()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    ready.wait(timeout=300)
    return lambda: (stop.set(), t.join(timeout=30))


# In the page: press the button named ``name`` and resolve with the ms until the camera image
# (the first streamed <img>) shows a new frame: src changed, load fired, one animation frame.
PRESS_TO_DISPLAY_JS = """async (name) => {
  const camera = () => [...document.images].find(i => i.src.startsWith('blob:'));
  const old = camera().src;
  const button = [...document.querySelectorAll('button')].find(b => b.textContent.trim() === name);
  return await new Promise((resolve, reject) => {
    let t0 = 0;
    const timer = setTimeout(() => { seen.disconnect(); reject(new Error('no new frame in 60 s')); }, 60000);
    const check = () => {
      const img = camera();
      if (!img || img.src === old) return;
      seen.disconnect();
      const shown = () => requestAnimationFrame(() => { clearTimeout(timer); resolve(performance.now() - t0); });
      if (img.complete && img.naturalWidth) shown(); else img.addEventListener('load', shown, {once: true});
    };
    const seen = new MutationObserver(check);
    seen.observe(document.body, {subtree: true, childList: true, attributes: true, attributeFilter: ['src']});
    t0 = performance.now();
    button.click();
  });
}"""


def browser_latency(server, url: str, samples: int) -> dict:
    """Press **step** → the new camera frame on screen, timed in Chromium (module docstring),
    with the 3D scene on and off."""
    from playwright.sync_api import sync_playwright

    ms: dict[str, list[float]] = {"scene_on": [], "scene_off": []}
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path="/usr/bin/chromium", args=["--no-sandbox", "--disable-gpu"]
        )
        try:
            page = browser.new_page(viewport={"width": VIEWPORT[0], "height": VIEWPORT[1]})
            page.set_default_timeout(300_000)
            page.goto(url)
            page.wait_for_function("() => document.body.innerText.includes('step 3 /')")
            page.wait_for_function(
                "() => [...document.images].filter(i => i.src.startsWith('blob:')).length >= 2"
            )
            (app,) = server.apps.values()
            time.sleep(1.0)
            scene_on, k = True, 0
            while min(len(v) for v in ms.values()) < samples:
                if k and k % BLOCK == 0:  # flip the 3D scene checkbox as a person would
                    scene_on = not scene_on
                    page.get_by_label("3D scene").dispatch_event("click")
                    end = time.time() + 60
                    while app.scene.visible != scene_on and time.time() < end:
                        time.sleep(0.05)
                    time.sleep(1.0)
                if len(app.session.state.steps) > 550:  # stay inside the timeline's cap
                    page.get_by_role("button", name="reset", exact=True).dispatch_event("click")
                    time.sleep(2.0)
                time.sleep(PAUSE_S)
                t = float(page.evaluate(PRESS_TO_DISPLAY_JS, "step"))
                if k >= 3:  # the first presses warm up the page and the model
                    ms["scene_on" if scene_on else "scene_off"].append(t)
                k += 1
            decoder = app.session.state.decoder
        finally:
            browser.close()
    return {
        "viewport": list(VIEWPORT),
        "decoder": decoder,
        "pause_s": PAUSE_S,
        "block": BLOCK,
        **{setting: _stats(v[:samples]) for setting, v in ms.items()},
        "samples_ms": {setting: v[:samples] for setting, v in ms.items()},
    }


def write_browser_results(result: dict, out: Path) -> None:
    """``out`` (.json) and its table beside it (.md)."""
    atomic_write_json(out, result)
    b = result["browser_latency"]
    load = result["loadavg_start"][0], result["loadavg_end"][0]
    idle = "idle" if result["machine_idle"] else "NOT idle"
    rows = [
        f"| 3D scene {'on' if key == 'scene_on' else 'off'} | {b[key]['n']} | "
        f"**{b[key]['median_ms']:.0f} ms** | {b[key]['p95_ms']:.0f} ms | {b[key]['min_ms']:.0f} ms |"
        for key in ("scene_on", "scene_off")
    ]
    setup = (
        f"Headless Chromium (software WebGL) at {b['viewport'][0]}×{b['viewport'][1]}, "
        f"`{result['checkpoint']}`, decoder `{b['decoder']}`, a fresh highway drive; presses of "
        f"**step** {b['pause_s']} s apart, the 3D scene on and off in alternating blocks of "
        f"{b['block']}. Timed in the page: click → the camera image's `src` changes → `load` → "
        "one `requestAnimationFrame`."
    )
    note = f" ({result['note']})" if result.get("note") else ""
    machine = (
        f"Machine: {result['cpu_count']} CPU cores, torch with {result['torch_threads']} "
        f"thread(s); load average {load[0]:.1f} at the start, {load[1]:.1f} at the end: "
        f"**{idle}**{note}."
    )
    target = (
        f"Target (idle machine, StyleGAN): median ≤ {BROWSER_TARGET['median_ms']} ms, "
        f"p95 ≤ {BROWSER_TARGET['p95_ms']} ms."
    )
    lines = [
        "# `wmgen view` in the browser: press → new camera frame on screen",
        "",
        setup,
        "",
        machine,
        "",
        "| setting | n | median | p95 | min |",
        "|---|---|---|---|---|",
        *rows,
        "",
        target,
        "",
        f"Regenerate: `{result['command']}`",
        "",
    ]
    from wmgen.fileio import atomic_write_text

    atomic_write_text(out.with_suffix(".md"), "\n".join(lines))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default="checkpoints/small-wm")
    ap.add_argument(
        "--data",
        default=None,
        help="dataset for recorded episodes (default: a fresh highway drive)",
    )
    ap.add_argument(
        "--decoder-checkpoint", default=None, help="a diffusion decoder folder to time as well"
    )
    ap.add_argument("--steps", type=int, default=50, help="latency samples per measurement")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument(
        "--duration", type=float, default=120.0, help="seconds the clients stay connected"
    )
    ap.add_argument("--no-play", action="store_true", help="clients stay idle instead of playing")
    ap.add_argument(
        "--browser-pages", type=int, default=0, help="also open this many Chromium pages"
    )
    ap.add_argument("--out", default="benchmarks/results/viewer.json")
    ap.add_argument(
        "--browser-latency",
        type=int,
        default=0,
        metavar="N",
        help="only the browser measurement: N presses with the 3D scene on and N with it off",
    )
    ap.add_argument("--browser-out", default="benchmarks/results/viewer-browser.json")
    ap.add_argument("--note", default="", help="a remark on the machine written with the results")
    args = ap.parse_args(argv)

    import torch
    from wmgen.viewer.server import ViewConfig, ViewerServer

    cfg = ViewConfig(
        checkpoint=args.checkpoint,
        data=args.data,
        port=0,
        export_dir="/tmp/wmgen-bench-exports",
        decoder_checkpoints=(args.decoder_checkpoint,) if args.decoder_checkpoint else (),
    )
    server = ViewerServer(cfg)
    if args.browser_latency:
        return _browser_main(server, args, argv)
    result = {
        "checkpoint": args.checkpoint,
        "data": args.data,
        "torch_threads": torch.get_num_threads(),
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "loadavg_start": os.getloadavg(),
        "target_stylegan_ms": 50,
        "app_latency": app_latency(server, args.steps),
        "truth_app_latency": truth_app_latency(server, args.steps),
    }
    url = server.start()
    stop_pages = browser_pages(url, args.browser_pages) if args.browser_pages else None
    try:
        result["websocket_latency"] = asyncio.run(websocket_latency(server, url, args.steps))
        result["truth_websocket_latency"] = asyncio.run(
            truth_websocket_latency(server, url, args.steps)
        )
        result["memory"] = asyncio.run(
            memory_with_clients(server, url, args.clients, args.duration, not args.no_play)
        )
        result["memory"]["browser_pages"] = args.browser_pages
    finally:
        if stop_pages:
            stop_pages()
        server.stop()
    result["loadavg_end"] = os.getloadavg()
    atomic_write_json(Path(args.out), result)
    for name, r in result["app_latency"].items():
        print(
            f"app latency [{name}]: median {r['total']['median_ms']:.1f} ms, "
            f"p95 {r['total']['p95_ms']:.1f} ms "
            f"(step {r['step']['median_ms']:.1f}, decode {r['decode']['median_ms']:.1f}, "
            f"tiles+JPEG {r['compose_jpeg']['median_ms']:.1f})"
        )
    w = result["websocket_latency"]
    print(
        f"websocket press -> camera frame [{w['decoder']}]: "
        f"median {w['median_ms']:.1f} ms, "
        f"p95 {w['p95_ms']:.1f} ms"
    )
    ta, tw = result["truth_app_latency"], result["truth_websocket_latency"]
    for setting in ("off", "on"):
        r = ta[setting]
        print(
            f"truth {setting} [{ta['episode']}]: app median {r['total']['median_ms']:.1f} ms "
            f"(simulator + IoU {r['truth']['median_ms']:.1f}), websocket median "
            f"{tw[setting]['median_ms']:.1f} ms, p95 {tw[setting]['p95_ms']:.1f} ms"
        )
    m = result["memory"]
    print(
        f"RSS with {m['clients']} clients for {m['duration_s']:.0f} s: "
        f"peak {m['rss_peak_mb']:.0f} MB "
        f"(before {m['rss_before_mb']:.0f} MB, {m['rss_per_client_mb']:.1f} MB per client)"
    )
    print(f"wrote {args.out}")
    return 0


def _browser_main(server, args, argv) -> int:
    import torch

    load_start = os.getloadavg()
    url = server.start()
    try:
        latency = browser_latency(server, url, args.browser_latency)
    finally:
        server.stop()
    load_end = os.getloadavg()
    cpus = os.cpu_count() or 1
    result = {
        "checkpoint": args.checkpoint,
        "torch_threads": torch.get_num_threads(),
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": cpus,
        "loadavg_start": load_start,
        "loadavg_end": load_end,
        # idle: the 1-minute load average below a quarter of the cores, at the start and the end
        "machine_idle": max(load_start[0], load_end[0]) < 0.25 * cpus,
        "note": args.note,
        "target": BROWSER_TARGET,
        "command": "OMP_NUM_THREADS=1 python benchmarks/bench_viewer.py "
        + shlex.join(sys.argv[1:] if argv is None else argv),
        "browser_latency": latency,
    }
    write_browser_results(result, Path(args.browser_out))
    for key in ("scene_on", "scene_off"):
        r = latency[key]
        print(
            f"browser, {key.replace('_', ' ')}: median {r['median_ms']:.0f} ms, "
            f"p95 {r['p95_ms']:.0f} ms (n = {r['n']})"
        )
    print(f"load average {load_start[0]:.1f} -> {load_end[0]:.1f}; wrote {args.browser_out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
