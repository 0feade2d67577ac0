"""The viewer under hostile or careless clients: export names, Origin/Host, the token, the
client cap, a burst of connections, SIGTERM with clients connected.

Every connection goes to 127.0.0.x on a port of this test's own server; each test bounds its
connection count and its time.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import http.client
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from wmgen.errors import WmgenError

pytest.importorskip("viser")
websockets = pytest.importorskip("websockets")

CAMERA = {  # what viser's web client reports first; viser counts a client once it arrives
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


def _encode(obj) -> bytes:
    import msgspec

    return msgspec.msgpack.encode(obj)


class RawClient:
    """A viser client at protocol level (zstd + msgpack, as ``benchmarks/bench_viewer.py``):
    connects, reports a camera, records the text of every message it receives."""

    def __init__(self, url: str, **connect_kwargs) -> None:
        self.url = url.replace("http://", "ws://")
        self.kwargs = connect_kwargs
        self.messages: list[dict] = []
        self.texts: list[str] = []
        self.ws = None
        self._reader = None

    async def open(self, camera: bool = True) -> RawClient:
        import viser

        self.ws = await websockets.connect(
            self.url,
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
            compression=None,
            open_timeout=10,
            close_timeout=1,
            **self.kwargs,
        )
        self._reader = asyncio.create_task(self._read())
        if camera:
            await self.ws.send(_encode(CAMERA))
        return self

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
                self.messages.extend(inner["messages"])
                self.texts.extend(str(m) for m in inner["messages"])
        except Exception:  # noqa: BLE001 - the connection closing ends the reader
            return

    def uuid(self, label: str) -> str:
        """The id of the GUI control labelled ``label``."""
        return next(m["uuid"] for m in self.messages if m.get("props", {}).get("label") == label)

    def saw(self, text: str) -> bool:
        return any(text in t for t in self.texts)

    async def wait_for(self, text: str, timeout: float = 20.0) -> float:
        """Seconds until a received message contains ``text``."""
        t0 = time.perf_counter()
        while not self.saw(text):
            if time.perf_counter() - t0 > timeout:
                raise TimeoutError(f"no message with {text!r} in {timeout} s")
            await asyncio.sleep(0.02)
        return time.perf_counter() - t0

    async def set_value(self, uuid: str, value) -> None:
        """What the web client sends when a control changes (a button group's click too)."""
        await self.ws.send(
            _encode({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}})
        )

    async def close(self) -> None:
        if self.ws is not None:
            await self.ws.close()
        if self._reader is not None:
            await asyncio.wait_for(self._reader, 5)


def _until(pred, timeout: float, what: str, step: float = 0.05) -> float:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"{what}: not within {timeout} s")
        time.sleep(step)
    return time.monotonic() - t0


async def _until_async(pred, timeout: float, what: str) -> float:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"{what}: not within {timeout} s")
        await asyncio.sleep(0.05)
    return time.monotonic() - t0


def _tree(root: Path) -> dict[str, str]:
    """Every file and link under ``root``: relative path -> sha256 (links: their target)."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_symlink():
            out[rel] = "link:" + os.readlink(p)
        elif p.is_file():
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _threads() -> int:
    return len(os.listdir("/proc/self/task"))  # Python and native (torch, zstd) threads alike


def _http_get(host: str, port: int, path: str = "/", headers: dict | None = None):
    conn = http.client.HTTPConnection(host, port, timeout=10)
    try:
        conn.request("GET", path, headers=headers or {})
        r = conn.getresponse()
        return r.status, dict(r.getheaders()), r.read()
    finally:
        conn.close()


@pytest.fixture
def make_server(tiny_checkpoint, tiny_dataset, tmp_path):
    """Start ``ViewerServer``s on free ports (recorded episodes: quick to start); stopped after."""
    from wmgen.viewer.server import ViewConfig, ViewerServer

    servers = []

    def make(**kw):
        kw = {"export_dir": str(tmp_path / "exports"), **kw}
        app = ViewerServer(
            ViewConfig(checkpoint=str(tiny_checkpoint), data=str(tiny_dataset), port=0, **kw)
        )
        app.start()
        servers.append(app)
        return app

    yield make
    for app in servers:
        app.stop()


def _served(app, n: int = 1, timeout: float = 60.0) -> list:
    """The first ``n`` clients' apps once each has its episode on screen."""
    _until(
        lambda: sum(a.frames_sent > 0 for a in list(app.apps.values())) >= n,
        timeout,
        f"{n} clients served",
    )
    return [a for a in app.apps.values() if a.frames_sent > 0][:n]


# ----------------------------------------------------------------------------- export names


def test_safe_names_and_no_overwrite(tiny_checkpoint, tiny_dataset, tmp_path, monkeypatch):
    from wmgen.training.checkpoint import load_model
    from wmgen.viewer import export
    from wmgen.viewer.app import ViewerSession

    assert export.safe_stem("../escape_target/pwned") == "escape_target-pwned"
    assert export.safe_stem("..") == "rollout" and export.safe_stem("-x") == "x"
    assert len(export.safe_stem("a" * 500)) == export.MAX_STEM
    model, meta = load_model(tiny_checkpoint)
    s = ViewerSession(model, {"stylegan": model.decoder}, meta["sensors"], warmup=4)
    s.start_recorded(tiny_dataset, 1)
    s.step()
    stem = export.default_stem(s)
    assert stem.startswith(f"{s.state.episode.scenario}-recorded-drive1-"), stem
    with pytest.raises(WmgenError, match="webm"):
        export.export_timeline(s, tmp_path / "exports", "/../../pwned.webm")

    root = tmp_path / "exports"
    root.mkdir()
    (root / "fixed.webm").write_bytes(b"keep me")
    outside = tmp_path / "outside.webm"
    outside.write_bytes(b"outside")
    (root / "fixed-2.webm").symlink_to(outside)  # a planted link must not lead out
    before = _tree(tmp_path)
    monkeypatch.setattr(export, "default_stem", lambda session: "fixed")
    first = export.export_timeline(s, root, ".webm")
    second = export.export_timeline(s, root, ".webm")
    rrd = export.export_timeline(s, root, ".rrd")
    assert (first.name, second.name, rrd.name) == ("fixed-3.webm", "fixed-4.webm", "fixed.rrd")
    after = _tree(tmp_path)
    assert {k: v for k, v in after.items() if k in before} == before  # nothing changed
    assert sorted(set(after) - set(before)) == [
        "exports/fixed-3.webm",
        "exports/fixed-4.webm",
        "exports/fixed.rrd",
    ]  # and no temporary file is left


def test_export_name_from_a_raw_client_stays_inside(make_server, tmp_path):
    """A client that sends its own "button value" as a file name writes nothing outside the
    export folder and overwrites nothing; the export folder only gets the server's name."""
    root = tmp_path / "tree"
    exports = root / "exports"
    (root / "escape_target").mkdir(parents=True)
    (root / "escape_target" / "pwned.webm").write_bytes(b"precious")
    (root / "other.rrd").write_bytes(b"precious too")
    app = make_server(export_dir=str(exports))
    before = _tree(root)

    async def attack() -> None:
        c = await RawClient(app.url).open()
        try:
            (client,) = await asyncio.to_thread(_served, app)
            uuid = client.gui_export._impl.uuid
            for name in (
                "../escape_target/pwned.webm",
                "/../../escape_target/pwned.webm",
                ".webm/../../escape_target/pwned.webm",
                "../other.rrd",
                str(root / "escape_target" / "pwned.webm"),
            ):
                await c.set_value(uuid, name)
            await c.set_value(uuid, ".webm")  # an honest click
            await _until_async(lambda: client.last_export != "", 60, "the honest export")
        finally:
            await c.close()

    asyncio.run(attack())
    _until(lambda: not app.workers, 30, "the worker ended")  # no export still being written
    after = _tree(root)
    assert {k: v for k, v in after.items() if not k.startswith("exports/")} == before
    new = sorted(set(after) - set(before))
    # viser keeps the last value a client sent, so some of the clicks above export too, but
    # only as .webm under the server's own name (each with its episode bundle beside it)
    name = r"exports/highway-recorded-drive0-\d{8}-\d{6}(-\d+)?\.webm(\.bundle\.json)?"
    assert new and all(re.fullmatch(name, n) for n in new), new


# ----------------------------------------------------------------------------- Origin / Host


def test_foreign_origin_and_host_are_refused(make_server):
    app = make_server()
    port = app.port

    async def run() -> None:
        with pytest.raises(websockets.exceptions.InvalidStatus) as e:
            await RawClient(app.url, origin="http://evil.example").open()
        assert e.value.response.status_code == 403
        with pytest.raises(websockets.exceptions.InvalidStatus):  # another local page
            await RawClient(app.url, origin=f"http://127.0.0.1:{port + 1}").open()
        ok = await RawClient(app.url, origin=f"http://127.0.0.1:{port}").open()  # the page itself
        await ok.wait_for("start episode")
        await ok.close()

    asyncio.run(run())
    assert app.guard.refused == 2
    status, _, body = _http_get("127.0.0.1", port, headers={"Host": f"evil.example:{port}"})
    assert status == 403 and b"Host" in body  # a DNS-rebinding page
    status, headers, _ = _http_get("127.0.0.1", port)
    assert status == 200 and headers["X-Frame-Options"] == "DENY"
    status, _, _ = _http_get("127.0.0.1", port, headers={"Host": f"localhost:{port}"})
    assert status == 200


def _can_bind(host: str) -> bool:
    try:
        with socket.socket() as s:
            s.bind((host, 0))
        return True
    except OSError:
        return False


def test_a_non_loopback_host_needs_the_token(make_server):
    host = "127.0.0.2"  # stands for a network address: any --host but 127.0.0.1/localhost/::1
    if not _can_bind(host):
        pytest.skip(f"cannot bind {host} here")
    app = make_server(host=host)
    assert app.token and app.url == f"http://{host}:{app.port}/?token={app.token}"
    bare = f"http://{host}:{app.port}/"

    async def run() -> None:
        for url in (bare, f"{bare}?token=wrong", f"{bare}?token="):
            with pytest.raises(websockets.exceptions.InvalidStatus) as e:
                await RawClient(url).open()
            assert e.value.response.status_code == 403
        ok = await RawClient(app.url).open()
        await ok.wait_for("start episode")
        await ok.close()

    asyncio.run(run())
    assert app.guard.refused == 3
    status, _, body = _http_get(host, app.port)
    assert status == 403 and b"token" in body
    status, headers, _ = _http_get(host, app.port, f"/?token={app.token}")
    assert status == 200
    cookie = headers["Set-Cookie"].split(";")[0]
    assert "HttpOnly" in headers["Set-Cookie"] and "SameSite=Strict" in headers["Set-Cookie"]
    assert (
        _http_get(host, app.port, headers={"Cookie": cookie})[0] == 200
    )  # the page's own requests


# ----------------------------------------------------------------------------- lifecycle


def test_the_ninth_client_is_told_the_viewer_is_full(make_server):
    app = make_server()
    assert app.cfg.max_clients == 8

    async def run() -> None:
        clients = [await RawClient(app.url).open() for _ in range(8)]
        try:
            await asyncio.to_thread(_served, app, 8, 120)
            ninth = await RawClient(app.url).open()
            await ninth.wait_for("This viewer is full")
            assert not ninth.saw("start episode")  # no controls, no episode
            assert len(app.apps) == 8 and app.refused_full == 1
            await ninth.close()
            await clients[0].close()  # a slot frees up: the next client is served
            await _until_async(lambda: len(app.workers) == 7, 5, "the first worker ended")
            tenth = await RawClient(app.url).open()
            await tenth.wait_for("start episode")
            await tenth.close()
        finally:
            for c in clients:
                await c.close()

    asyncio.run(run())
    _until(lambda: not app.workers and not app.apps, 5, "every worker ended")


def test_a_client_gone_during_setup_gets_no_episode(make_server, monkeypatch):
    from wmgen.viewer.app import ViewerSession

    started = []
    real_start = ViewerSession._start
    monkeypatch.setattr(
        ViewerSession, "_start", lambda self, ep: (started.append(1), real_start(self, ep))[1]
    )
    app = make_server()

    async def run() -> None:
        for _ in range(5):  # gone before the GUI settles
            c = await RawClient(app.url).open()
            await c.close()
        c = await RawClient(app.url).open(camera=False)  # never announced itself
        await asyncio.sleep(0.3)
        await c.close()

    asyncio.run(run())
    _until(lambda: not app.workers and not app.apps, 5, "every worker ended")
    assert started == []


def test_a_burst_of_connections_leaves_nothing_behind(make_server):
    app = make_server()

    # a first client, served and gone, so that the idle figures include what one client loads once
    async def warm() -> None:
        c = await RawClient(app.url).open()
        await asyncio.to_thread(_served, app)
        await c.close()

    asyncio.run(warm())
    _until(lambda: not app.workers, 10, "the warm-up client's worker ended")
    time.sleep(0.5)
    idle_mb, idle_threads = _rss_mb(), _threads()

    async def burst(n: int = 100, width: int = 20) -> None:
        async def one(k: int) -> None:
            try:
                c = await RawClient(app.url).open()
                await asyncio.sleep(0.01 * (k % 5))  # some leave at once, some a moment later
                await c.close()
            except (OSError, websockets.exceptions.WebSocketException):
                pass  # a connection the server dropped in the crowd is still one of the burst

        for start in range(0, n, width):
            await asyncio.gather(*(one(k) for k in range(start, start + width)))

    t0 = time.monotonic()
    asyncio.run(asyncio.wait_for(burst(), 60))
    burst_s = time.monotonic() - t0
    peak_mb, peak_threads = _rss_mb(), _threads()
    settle_s = _until(
        lambda: _threads() <= idle_threads + 10 and _rss_mb() <= idle_mb + 200 and not app.workers,
        10,
        "threads and memory back near idle",
        step=0.1,
    )
    after_mb, after_threads = _rss_mb(), _threads()

    async def normal() -> tuple[float, float]:
        c = await RawClient(app.url).open()
        try:
            gui_s = await c.wait_for("start episode", timeout=2.0)
            t = time.perf_counter()
            await asyncio.to_thread(_served, app, 1, 30)
            return gui_s, gui_s + time.perf_counter() - t
        finally:
            await c.close()

    gui_s, frame_s = asyncio.run(normal())
    print(
        f"\nburst of 100 in {burst_s:.1f} s: RSS idle {idle_mb:.0f} MB, after the burst "
        f"{peak_mb:.0f} MB, settled {after_mb:.0f} MB after {settle_s:.1f} s; threads idle "
        f"{idle_threads}, after the burst {peak_threads}, settled {after_threads}; a normal client: "
        f"GUI in {gui_s:.2f} s, first frame in {frame_s:.2f} s"
    )
    assert gui_s < 2.0


# ----------------------------------------------------------------------------- SIGTERM


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_sigterm_with_clients_connected_exits_fast(tiny_checkpoint, tiny_dataset, tmp_path):
    port = _free_port()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HOME": str(tmp_path)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "wmgen.cli", "view", "--checkpoint", str(tiny_checkpoint),
         "--data", str(tiny_dataset), "--port", str(port), "--export-dir", str(tmp_path / "x")],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )  # fmt: skip
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    try:
        _until(lambda: any("open http://" in ln for ln in lines) or proc.poll() is not None,
               90, "the URL printed")  # fmt: skip
        assert proc.poll() is None, "".join(lines)
        url = f"http://127.0.0.1:{port}"
        elapsed = {}

        async def run() -> None:
            clients = [await RawClient(url).open() for _ in range(4)]
            for c in clients:
                await c.wait_for("step 3**", 60)  # each has its episode on screen
            # whatever the workers are doing: one plays, two drive a fresh episode with the
            # expert (torch and the simulator mid-call), one idles, a fifth is connecting
            await clients[0].set_value(clients[0].uuid("▶ play"), True)
            for c in clients[1:3]:
                await c.set_value(c.uuid("source"), "fresh")
                await c.set_value(c.uuid("start episode"), True)
            await clients[1].wait_for("starting the episode", 30)
            late = asyncio.create_task(RawClient(url).open())
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            rc = await asyncio.to_thread(proc.wait, 10)
            elapsed["s"], elapsed["rc"] = time.monotonic() - t0, rc
            late.cancel()
            for c in clients:
                with contextlib.suppress(Exception):  # the server is gone: closing may fail
                    await c.close()

        asyncio.run(run())
        print(f"\nSIGTERM with 4 clients connected (busy): exit in {elapsed['s']:.2f} s")
        assert elapsed["rc"] == 0, "".join(lines)
        assert elapsed["s"] <= 3.0
        reader.join(5)
        assert any("stopped" in ln for ln in lines)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
